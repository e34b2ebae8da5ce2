"""Demo generation throughput: demos per minute per task, time split into physics / rendering / writing.

    python bench/demos.py [--episodes 3] [--image-size 128] [--views 20] [--tasks open_drawer,...]

Runs each task's expert for a few episodes exactly as ``mg generate-demos`` does (front RGB-D every frame, supervision
views at keyframes and every 10th frame), writes the HDF5 files to a temporary directory and prints a Markdown table.
The first episode of the run pays the Warp/MuJoCo kernel loads; it is run once untimed as warm-up.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from mgwarp.tasks import list_tasks
from mgwarp.tasks.demos import episode_path, generate_one


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--tasks", default="all")
    a = ap.parse_args()
    tasks = list_tasks() if a.tasks == "all" else a.tasks.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        job = lambda t, k: {"task": t, "index": k, "base_seed": 0, "split": "train", "path": str(episode_path(Path(tmp), "train", t, k)),
                            "image_size": a.image_size, "views": a.views, "cameras": ["front"], "sample_every": 10}
        generate_one(job(tasks[0], 999))  # warm-up: kernel loads
        print(f"| task | demos/min | s/demo | physics s | rendering s | writing s | frames/demo |")
        print(f"|---|---|---|---|---|---|---|")
        for t in tasks:
            t0 = time.perf_counter()
            ph = re = wr = 0.0
            frames = 0
            for k in range(a.episodes):
                r = generate_one(job(t, k))
                if not r["ok"]:
                    raise SystemExit(f"{t} episode {k} failed: {r['failures']}")
                ph, re, wr = ph + r["timing"][0], re + r["timing"][1], wr + r["timing"][2]
                frames += r["frames"]
            dt = time.perf_counter() - t0
            n = a.episodes
            print(f"| {t} | {60 * n / dt:.1f} | {dt / n:.2f} | {ph / n:.2f} | {re / n:.2f} | {wr / n:.2f} | {frames / n:.0f} |")


if __name__ == "__main__":
    main()
