"""Demo generation throughput: demos per minute per task, time split into physics / rendering / writing.

    python bench/demos.py [--episodes 3] [--image-size 128] [--views 20] [--tasks open_drawer,...]
    python bench/demos.py --batch-worlds 64 --device cuda --episodes 20 [--mixed] [--compare [--compare-episodes 3]]

Runs each task's expert for a few episodes exactly as ``mg generate-demos`` does (front RGB-D every frame, supervision
views at keyframes and every 10th frame), writes the HDF5 files to a temporary directory and prints a Markdown table.

Modes: the default is ``mg generate-demos``'s CPU path in one process (CPU MuJoCo, one episode at a time; worker
processes multiply it by the cores). ``--batch-worlds K`` runs each task's episodes as batched worlds (waves of up to K
episodes, one mujoco_warp model per scene structure) on ``--device``, as ``mg generate-demos --batch-worlds K`` does;
physics per demo is then the wave's wall time shared among its episodes. ``--compare`` also measures the CPU path in the
same run (``--compare-episodes`` per task) and adds the speed ratio. A final row covers all tasks together. ``--mixed``
runs all tasks' episodes in one call (the full-train-set case); per-task rows then share its wall time by demo count.
The first episode of each mode pays the Warp/MuJoCo kernel loads; it is run once untimed as warm-up.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from mgwarp.tasks import list_tasks
from mgwarp.data.store import episode_path
from mgwarp.tasks.demos.record import generate_batched, generate_one
from mgwarp.tasks.sim.scene import SCENE_BOUNDS


def _job(root: Path, task: str, k: int, a) -> dict:
    return {
        "task": task,
        "index": k,
        "base_seed": 0,
        "split": "train",
        "path": str(episode_path(root, "train", task, k)),
        "image_size": a.image_size,
        "views": a.views,
        "cameras": ["front"],
        "sample_every": 10,
        "bounds": list(SCENE_BOUNDS),
    }


def _check(task: str, reports: list[dict]) -> None:
    bad = [r for r in reports if not r["ok"]]
    if bad:
        raise SystemExit(f"{task}: {len(bad)} episode(s) failed after retries: {[r['failures'] for r in bad]}")


def _row(reports: list[dict], wall: float) -> dict:
    n = len(reports)
    ph, re, wr = (sum(r["timing"][i] for r in reports) / n for i in range(3))
    return {
        "n": n,
        "rate": 60 * n / wall,
        "s": wall / n,
        "ph": ph,
        "re": re,
        "wr": wr,
        "frames": sum(r["frames"] for r in reports) / n,
    }


def cpu_mode(tasks: list[str], episodes: int, a, root: Path) -> dict:
    generate_one(_job(root, tasks[0], 999, a))  # warm-up: kernel loads
    rows = {}
    for t in tasks:
        t0 = time.perf_counter()
        reports = [generate_one(_job(root, t, k, a)) for k in range(episodes)]
        _check(t, reports)
        rows[t] = _row(reports, time.perf_counter() - t0)
    return rows


def batch_mode(tasks: list[str], episodes: int, a, root: Path) -> tuple[dict, dict]:
    graph = not a.no_graph
    generate_batched([_job(root, tasks[0], 999, a), _job(root, tasks[0], 998, a)], 2, a.device, graph=graph)  # warm-up
    rows, stats = {}, {}
    if a.mixed:  # all tasks' jobs in one call, task-major, as mg generate-demos --batch-worlds runs them
        s = {}
        t0 = time.perf_counter()
        reports = generate_batched(
            [_job(root, t, k, a) for t in tasks for k in range(episodes)], a.batch_worlds, a.device, stats=s, graph=graph
        )
        wall = time.perf_counter() - t0
        for t in tasks:
            mine = [r for r in reports if Path(r["path"]).parent.name == t]
            _check(t, mine)
            rows[t] = _row(mine, wall * len(mine) / len(reports))  # wall time shared by demo count: rates are only the mean
        stats["all"] = s
        return rows, stats
    for t in tasks:
        s = {}
        t0 = time.perf_counter()
        reports = generate_batched([_job(root, t, k, a) for k in range(episodes)], a.batch_worlds, a.device, stats=s, graph=graph)
        _check(t, reports)
        rows[t] = _row(reports, time.perf_counter() - t0)
        stats[t] = s
    return rows, stats


def _total(rows: dict) -> dict:
    n = sum(r["n"] for r in rows.values())
    wall = sum(r["s"] * r["n"] for r in rows.values())
    w = lambda key: sum(r[key] * r["n"] for r in rows.values()) / n
    return {"n": n, "rate": 60 * n / wall, "s": wall / n, "ph": w("ph"), "re": w("re"), "wr": w("wr"), "frames": w("frames")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=3, help="episodes per task")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--tasks", default="all")
    ap.add_argument("--batch-worlds", type=int, default=0, help="0: the CPU path; K: batched worlds, waves of up to K episodes")
    ap.add_argument("--device", default="cuda", help="Warp device of --batch-worlds (cuda, cuda:N, cpu)")
    ap.add_argument(
        "--no-graph",
        action="store_true",
        help="with --batch-worlds: launch each substep's kernels from Python "
        "instead of replaying a captured graph per frame (CUDA graph; recorded launches on the CPU)",
    )
    ap.add_argument(
        "--mixed",
        action="store_true",
        help="with --batch-worlds: one run over all tasks (waves may mix tasks), "
        "as mg generate-demos does; only the 'all' row's rate is measured",
    )
    ap.add_argument("--compare", action="store_true", help="with --batch-worlds: also time the CPU path and print the ratio")
    ap.add_argument("--compare-episodes", type=int, default=3, help="episodes per task of the --compare CPU run")
    a = ap.parse_args()
    tasks = list_tasks() if a.tasks == "all" else a.tasks.split(",")
    if a.episodes < 1 or a.compare_episodes < 1:
        raise SystemExit(f"--episodes / --compare-episodes: expected at least 1, got {a.episodes} / {a.compare_episodes}")
    if a.batch_worlds < 0:
        raise SystemExit(f"--batch-worlds: expected 0 (the CPU path) or a positive number of worlds, got {a.batch_worlds}")
    if a.batch_worlds:
        from mgwarp.tasks.sim.batch import check_device

        try:
            check_device(a.device, "--device")
        except ValueError as e:
            raise SystemExit(str(e)) from None
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        if not a.batch_worlds:
            rows, stats, base, mode = cpu_mode(tasks, a.episodes, a, root), {}, {}, "cpu"
        else:
            rows, stats = batch_mode(tasks, a.episodes, a, root / "batched")
            base = cpu_mode(tasks, a.compare_episodes, a, root / "cpu") if a.compare else {}
            mode = (
                f"{a.batch_worlds} worlds {a.device}"
                + (", no graph replay" if a.no_graph else "")
                + (", all tasks in one run" if a.mixed else "")
            )
    print(
        f"{a.image_size}px, {a.views} supervision views, {a.episodes} episode(s) per task, mode: {mode}"
        + (f"; CPU path: {a.compare_episodes} episode(s) per task, one process" if base else "")
    )
    head = "| task | demos/min | s/demo | physics s | rendering s | writing s | frames/demo |"
    head += " waves | step ms/frame |" if stats else ""
    head += " CPU demos/min | speed-up |" if base else ""
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for t in tasks + ["all"]:
        r = rows[t] if t != "all" else _total(rows)
        shared = a.batch_worlds and a.mixed and t != "all"  # one run for all tasks: no per-task wall time
        rate = "-" if shared else f"{r['rate']:.1f}"
        per = "-" if shared else f"{r['s']:.2f}"
        line = f"| {t} | {rate} | {per} | {r['ph']:.2f} | {r['re']:.2f} | {r['wr']:.2f} | {r['frames']:.0f} |"
        if stats:
            s = (
                stats.get(t)
                if t != "all" or "all" in stats
                else {k: sum(x[k] for x in stats.values()) for k in ("waves", "frames", "step")}
            )
            line += f" {s['waves']} | {1000 * s['step'] / max(s['frames'], 1):.1f} |" if s else " | |"
        if base:
            b = base[t] if t != "all" else _total(base)
            ratio = "-" if shared else f"{r['rate'] / b['rate']:.2f}x"
            line += f" {b['rate']:.1f} | {ratio} |"
        print(line)


if __name__ == "__main__":
    main()
