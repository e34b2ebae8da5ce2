"""Training-step throughput of the full ManiGaussian model (all branches on: L_act + L_geo + L_sem + L_dyna), split by stage.

    python bench/train_step.py [--config quick|manigaussian|FILE] [--device cpu|cuda] [--steps 10] [--warmup 3]
                               [--data DIR] [--precision fp32|tf32|bf16] [--profile N] [key=value ...]

Without ``--data`` it writes fixture episodes (mgwarp.data.fixture: ray-cast synthetic scenes in the real HDF5 format, at the config's
image size and view count) to a temporary directory; with ``--data`` it reads demos made by ``mg generate-demos``. After ``--warmup``
steps (Warp kernel compilation, cuDNN autotuning, teacher cache fill) it times ``--steps`` steps: it/s from wall time, and per-stage
mean milliseconds from CUDA-synchronised stage timers (data = waiting for the loader; prepare = lifting, SE(3) augmentation,
voxelization, action labels, language and teacher lookups; encoder; decoder; regressor; render = current + future renders;
deformation; backward; optimizer). The stage timers synchronise, so the stage sum is slightly slower than an untimed step: the it/s
line comes from a second, untimed pass. The window ends after the last timed step, before the trainer's final checkpoint (one
extra step runs after it). Peak memory: CUDA max allocated on GPU; the process's peak RSS on CPU. ``--profile N``: a third pass
profiles N steps with torch.profiler and prints the ops (and the stage ranges) by device time.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import torch

from mgwarp.config import load_experiment
from mgwarp.data.fixture import write_fixture_demos
from mgwarp.runs import create_run_dir
from mgwarp.training.trainer import Trainer

STAGES = ["data", "prepare", "encoder", "decoder", "regressor", "render", "deformation", "backward", "optimizer"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="quick")
    ap.add_argument("--device", default=None)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--data", default=None)
    ap.add_argument("--precision", default=None)
    ap.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    ap.add_argument("--profile", type=int, default=0, help="profile this many steps after the timed passes")
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="mgwarp-bench-"))
    base = load_experiment(a.config, a.overrides)
    extra = [
        f"run_root={tmp / 'runs'}",
        "train.dyna_warmup=0",
        "train.checkpoint_every=1000000",
        "train.preview_every=1000000",
        "train.log_every=1000000",
        "data.val_episodes=0",
    ]  # steps only: no validation passes
    if a.device:
        extra.append(f"device={a.device}")
    if a.precision:
        extra.append(f"train.precision={a.precision}")
    if a.data is None:
        per = 2
        write_fixture_demos(
            tmp / "demos", base.tasks, episodes=per, image_size=base.data.image_size, views=base.data.supervision_views
        )
        extra += [f"data.root={tmp / 'demos'}", f"data.train_episodes={per}"]
    else:
        extra.append(f"data.root={a.data}")

    results = {}
    for mode in ("timed", "untimed") + (("profile",) if a.profile > 0 else ()):
        end = a.warmup + (a.profile if mode == "profile" else a.steps)
        # one step past the window: the trainer's checkpoint at its last step falls outside the measurement
        exp = load_experiment(a.config, a.overrides + extra + [f"train.steps={end + 1}"])
        tr = Trainer(exp, create_run_dir(exp, sys.argv))
        tr.timer.enabled = mode == "timed"
        marks = {}
        prof = None

        def hook(trainer, step):
            nonlocal prof
            if step == a.warmup:
                trainer.timer.reset()
                if trainer.device.type == "cuda":
                    torch.cuda.synchronize()
                    torch.cuda.reset_peak_memory_stats()
                if mode == "profile":
                    acts = [torch.profiler.ProfilerActivity.CPU] + (
                        [torch.profiler.ProfilerActivity.CUDA] if trainer.device.type == "cuda" else []
                    )
                    prof = torch.profiler.profile(activities=acts)
                    prof.__enter__()
                marks["t0"] = time.perf_counter()
            if step == end:
                if trainer.device.type == "cuda":
                    torch.cuda.synchronize()
                marks["t1"] = time.perf_counter()
                if prof is not None:
                    prof.__exit__(None, None, None)

        tr.run(hook=hook)
        it_s = (end - a.warmup) / (marks["t1"] - marks["t0"])
        if mode == "timed":
            results["stages_ms"] = {k: 1e3 * tr.timer.totals.get(k, 0.0) / a.steps for k in STAGES}
            results["timed_it_per_s"] = it_s
        elif mode == "untimed":
            results["it_per_s"] = it_s
            if tr.device.type == "cuda":
                results["peak_memory_gib"] = torch.cuda.max_memory_allocated() / 2**30
                results["device"] = torch.cuda.get_device_name(tr.device)
            else:
                results["peak_memory_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
                results["device"] = f"cpu ({torch.get_num_threads()} threads)"
        else:
            key = "self_cuda_time_total" if tr.device.type == "cuda" else "self_cpu_time_total"
            table = prof.key_averages().table(sort_by=key, row_limit=45)
            print(f"profile of {a.profile} steps (after {a.warmup} warm-up), by {key}:\n{table}")
            if a.json:
                Path(a.json).with_suffix(".profile.txt").write_text(table)
        m = exp.model
        results["config"] = {
            "name": a.config,
            "voxel_size": m.voxel_size,
            "batch_size": exp.train.batch_size,
            "image_size": exp.data.image_size,
            "gaussians_per_sample": exp.data.image_size**2,
            "num_latents": m.num_latents,
            "latent_dim": m.latent_dim,
            "precision": exp.train.precision,
            "steps": a.steps,
            "warmup": a.warmup,
        }
        del tr
    print(f"\nbench/train_step.py  config={a.config}  device={results['device']}  batch={results['config']['batch_size']}")
    print(f"{'stage':<12}{'ms/step':>10}")
    for k, v in results["stages_ms"].items():
        print(f"{k:<12}{v:>10.1f}")
    print(f"{'sum':<12}{sum(results['stages_ms'].values()):>10.1f}")
    print(
        f"it/s {results['it_per_s']:.3f} (untimed pass; {results['timed_it_per_s']:.3f} with stage timers)  peak memory {results['peak_memory_gib']:.2f} GiB"
    )
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
