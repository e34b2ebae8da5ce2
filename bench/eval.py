"""Closed-loop evaluation throughput: episodes per minute and seconds per keyframe step, split reset / observe / policy /
physics, for a checkpoint of the given experiment.

    python bench/eval.py [--config quick] [--device cpu|cuda] [--episodes 2] [--max-steps 5] [--batch-worlds K]
                         [--replay-expert] [--compare] [key=value ...]

It trains a checkpoint for ``--train-steps`` steps on fixture demos (speed does not depend on what the policy learned),
builds the Newton test split in a temporary directory, and evaluates every task of the experiment. An untrained policy
often ends episodes early with a planning failure, so the per-step time is the comparable number; episodes/min at
``--max-steps`` is extrapolated from it and printed beside the measured rate.

``--batch-worlds K``: the episodes run as mg eval --batch-worlds K runs them (waves of K threads, physics as batched
mujoco_warp worlds on --device); the stage times are then sums over the episode threads (they overlap), so wall time and
episodes/min are the comparable numbers. ``--compare`` also runs the one-by-one path (CPU MuJoCo) on the same episodes.
``--replay-expert``: the policy's forward still runs every step, but the action executed is the stored expert's keyframe
action of that episode and step, so episodes run their full physics (an untrained policy mostly stops at step 1, and a
batch of episodes that never step measures no batched physics); the success rate printed is then the replay's.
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
    ap.add_argument("--batch-worlds", type=int, default=0, help="0: episodes one by one; K > 0: waves of K batched worlds")
    ap.add_argument("--compare", action="store_true", help="with --batch-worlds: also time the one-by-one path")
    ap.add_argument("--replay-expert", action="store_true", help="execute the stored expert actions (policy forward still runs)")
    a = ap.parse_args()
    if a.batch_worlds < 0:
        ap.error(f"--batch-worlds: expected 0 (one by one) or a positive number of worlds, got {a.batch_worlds}")
    if a.compare and not a.batch_worlds:
        ap.error("--compare: expected --batch-worlds K > 0 to compare the one-by-one path with")

    from mgwarp.config import load_experiment
    from mgwarp.data.fixture import write_fixture_demos
    from mgwarp.evaluation.episodes import stored_test_episodes
    from mgwarp.evaluation.policy import Policy
    from mgwarp.runs import create_run_dir
    from mgwarp.training.trainer import Trainer

    tmp = Path(tempfile.mkdtemp(prefix="mgwarp-bench-eval-"))
    base = load_experiment(a.config, a.overrides)
    write_fixture_demos(tmp / "data", base.tasks, episodes=1, image_size=base.data.image_size, views=base.data.supervision_views)
    exp = load_experiment(
        a.config,
        a.overrides
        + [
            f"data.root={tmp / 'data'}",
            f"run_root={tmp / 'runs'}",
            "data.train_episodes=1",
            f"train.steps={a.train_steps}",
            f"train.checkpoint_every={a.train_steps}",
            f"device={a.device}",
            f"eval.episodes={a.episodes}",
            "train.workers=0",
            "data.val_episodes=0",
        ],
    )
    run = create_run_dir(exp, ["bench/eval.py"])
    Trainer(exp, run).run()
    specs = stored_test_episodes(exp, exp.tasks, a.episodes)
    policy = Policy(run, "last", a.device)
    if a.replay_expert:
        policy = ExpertReplay(policy, exp, a.max_steps)
    name = torch.cuda.get_device_name() if a.device.startswith("cuda") else f"cpu ({torch.get_num_threads()} threads)"
    print(
        f"bench/eval.py config={a.config} device={name} image={exp.data.image_size}px voxels={exp.model.voxel_size}^3"
        + (" (expert actions replayed)" if a.replay_expert else "")
    )
    results = {}
    for worlds in [0] if not a.batch_worlds else [a.batch_worlds, 0] if a.compare else [a.batch_worlds]:
        results[worlds] = measure(policy, specs, a.max_steps, worlds)
    if a.compare:
        (wb, sb, _), (w1, s1, _) = results[a.batch_worlds], results[0]
        print(
            f"batched ({a.batch_worlds} worlds) vs one by one: {w1 / wb:.2f}x faster wall"
            + ("; same successes" if sb == s1 else f"; successes differ: {sb} batched, {s1} one by one (other physics engine)")
        )


def measure(policy, specs, max_steps: int, worlds: int):
    from mgwarp.evaluation import rollout as ev

    t0 = time.perf_counter()  # untimed warm-up: Warp compiles (or loads) the kernels of this path on first use
    if worlds:
        ev.run_batched(policy, specs[:1], max_steps, 1)
    else:
        ev.run_episode(policy, specs[0], max_steps)
    print(f"warm-up (one episode, kernels compiled or loaded): {time.perf_counter() - t0:.1f} s")
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    if worlds:
        records = ev.run_batched(policy, specs, max_steps, worlds, timing=timing)
    else:
        records = [ev.run_episode(policy, s, max_steps, timing=timing) for s in specs]
    wall = time.perf_counter() - t0
    steps, episodes = sum(r["steps"] for r in records), len(records)
    successes = sum(r["success"] for r in records)
    how = f"{worlds} batched worlds (mujoco_warp on the policy's device)" if worlds else "one by one (CPU MuJoCo)"
    print(f"{how}: {episodes} episodes, {steps} keyframe steps, {successes} successes in {wall:.1f} s")
    for k in ("reset", "observe", "policy", "physics", "wait"):
        print(f"  {k:<8} {timing.get(k, 0.0):8.2f} s" + (" (summed over episode threads)" if worlds else ""))
    print(f"episodes/min measured: {60 * episodes / wall:.2f}; keyframe steps/s: {steps / wall:.2f}")
    if not worlds:
        per_step = (wall - timing.get("reset", 0.0)) / max(steps, 1)
        per_reset = timing.get("reset", 0.0) / max(episodes, 1)
        print(
            f"seconds per keyframe step: {per_step:.3f}; per reset: {per_reset:.2f}; "
            f"episodes/min at {max_steps} steps per episode: {60 / (per_reset + max_steps * per_step):.2f}"
        )
    return wall, successes, records


class ExpertReplay:
    """A Policy whose act runs the real forward, then returns the stored expert's keyframe action of the episode being
    run (known per thread: run_episode is wrapped to note its spec) at the step read from the proprio time channel."""

    def __init__(self, policy, exp, max_steps: int):
        import threading

        from mgwarp.data.store import find_episodes

        from mgwarp.observation import time_feature
        from mgwarp.data.episode import read_episode
        from mgwarp.evaluation import rollout as ev

        self.policy, self.exp, self.cameras, self.device = policy, policy.exp, policy.cameras, policy.device
        files = find_episodes(exp.data.root, "test", exp.tasks, exp.eval.episodes)
        self.actions = {(t, i): read_episode(p, images=False).actions for t, ps in files.items() for i, p in enumerate(ps)}
        self.steps = {round(time_feature(k, max_steps), 5): k for k in range(max_steps)}
        self.current = threading.local()
        real = ev.run_episode

        def run_episode(policy, spec, *args, **kw):
            self.current.spec = spec
            return real(policy, spec, *args, **kw)

        ev.run_episode = run_episode  # run_batched and measure() call it through the module

    def act(self, frames, proprio, instruction):
        self.policy.act(frames, proprio, instruction)
        spec = self.current.spec
        actions = self.actions[(spec.task, spec.index)]
        return actions[min(self.steps[round(float(proprio[3]), 5)], len(actions) - 1)].astype("float64")


if __name__ == "__main__":
    main()
