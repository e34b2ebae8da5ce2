"""Closed-loop evaluation throughput: episodes per minute and seconds per keyframe step, split reset / observe / policy /
physics, for a checkpoint of the given experiment.

    python bench/eval.py [--config quick] [--device cpu|cuda] [--episodes 2] [--max-steps 5] [key=value ...]

It trains a checkpoint for ``--train-steps`` steps on fixture demos (speed does not depend on what the policy learned),
builds the Newton test split in a temporary directory, and evaluates every task of the experiment. An untrained policy
often ends episodes early with a planning failure, so the per-step time is the comparable number; episodes/min at
``--max-steps`` is extrapolated from it and printed beside the measured rate.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("overrides", nargs="*")
    ap.add_argument("--config", default="quick")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--max-steps", type=int, default=5)
    ap.add_argument("--train-steps", type=int, default=1)
    a = ap.parse_args()

    from mgwarp.config import load_experiment
    from mgwarp.data.fixture import write_fixture_demos
    from mgwarp.evaluation.evaluate import Policy, run_episode, stored_test_episodes
    from mgwarp.runs import create_run_dir
    from mgwarp.training.trainer import Trainer

    tmp = Path(tempfile.mkdtemp(prefix="mgwarp-bench-eval-"))
    base = load_experiment(a.config, a.overrides)
    write_fixture_demos(tmp / "data", base.tasks, episodes=1, image_size=base.data.image_size, views=base.data.supervision_views)
    exp = load_experiment(a.config, a.overrides + [
        f"data.root={tmp / 'data'}", f"run_root={tmp / 'runs'}", "data.train_episodes=1", f"train.steps={a.train_steps}",
        f"train.checkpoint_every={a.train_steps}", f"device={a.device}", f"data.test_episodes={a.episodes}", "train.workers=0",
    ])
    run = create_run_dir(exp, ["bench/eval.py"])
    Trainer(exp, run).run()
    specs = stored_test_episodes(exp, exp.tasks, a.episodes)
    policy = Policy(run, "last", a.device)
    timing: dict[str, float] = {}
    steps, episodes = 0, 0
    t0 = time.perf_counter()
    for s in specs:
        rec = run_episode(policy, s, a.max_steps, timing=timing)
        steps += rec["steps"]
        episodes += 1
    wall = time.perf_counter() - t0
    name = torch.cuda.get_device_name() if a.device == "cuda" else f"cpu ({torch.get_num_threads()} threads)"
    per_step = (wall - timing.get("reset", 0.0)) / max(steps, 1)
    per_reset = timing.get("reset", 0.0) / max(episodes, 1)
    print(f"bench/eval.py config={a.config} device={name} image={exp.data.image_size}px voxels={exp.model.voxel_size}^3")
    print(f"{episodes} episodes, {steps} keyframe steps in {wall:.1f} s")
    for k in ("reset", "observe", "policy", "physics"):
        print(f"  {k:<8} {timing.get(k, 0.0):8.2f} s")
    print(f"seconds per keyframe step: {per_step:.3f}; per reset: {per_reset:.2f}")
    print(f"episodes/min measured: {60 * episodes / wall:.2f}; at {a.max_steps} steps per episode: {60 / (per_reset + a.max_steps * per_step):.2f}")


if __name__ == "__main__":
    main()
