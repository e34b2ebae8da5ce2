"""Batched closed-loop evaluation (eval.batch_worlds): episodes as worlds of BatchSim models, here on Warp's CPU device.

A policy trained for two steps plans into the table at its first step, so no physics would run. The tests wrap the real
policy (its forward still runs, under the batch's lock) and return the stored expert's keyframe action for the episode's
instruction and step instead: a deterministic function of the policy's inputs that drives full slide_block episodes. The
test split itself is built batched (data.batch_worlds=2 through ensure_demos).
"""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mgwarp.config import ConfigError, load_experiment
from mgwarp.data.fixture import write_fixture_demos
from mgwarp.runs import create_run_dir
from tiny import TINY_MODEL

TASK = "slide_block"  # short experts (test_batch.py uses them too)
MAX_STEPS = 5
TINY = TINY_MODEL + [
    "data.image_size=16",
    "data.supervision_views=2",
    "data.train_episodes=1",
    "data.batch_worlds=2",
    "train.workers=0",
    "train.batch_size=2",
    "train.steps=1",
    "train.checkpoint_every=1",
    f"tasks=[{TASK}]",
    "eval.episodes=2",
    f"eval.max_steps={MAX_STEPS}",
    "device=cpu",
]


class Replay:
    """Policy.act replaced: the real forward runs, then the expert's action for (instruction, step) is returned. Records
    every front image it is shown, by (instruction, step), to check what the batched renders show."""

    def __init__(self, monkeypatch, experts: dict[str, np.ndarray]):
        from mgwarp.observation import time_feature
        from mgwarp.evaluation.policy import Policy

        real = Policy.act
        self.seen: dict[tuple[str, int], np.ndarray] = {}
        steps = {round(time_feature(k, MAX_STEPS), 5): k for k in range(MAX_STEPS)}

        def act(policy, frames, proprio, instruction):
            real(policy, frames, proprio, instruction)
            step = steps[round(float(proprio[3]), 5)]
            self.seen[(instruction, step)] = np.asarray(frames["front"]["rgb"])[0].copy()
            actions = experts[instruction]
            return actions[min(step, len(actions) - 1)].astype(np.float64)

        monkeypatch.setattr(Policy, "act", act)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from mgwarp.evaluation.episodes import stored_test_episodes
    from mgwarp.training.trainer import Trainer

    root = tmp_path_factory.mktemp("eval_batch")
    write_fixture_demos(root / "data", [TASK], episodes=1, image_size=16, views=2)  # training data only
    exp = load_experiment("quick", TINY + [f"data.root={root / 'data'}", f"run_root={root / 'runs'}"])
    run = create_run_dir(exp, ["test"])
    assert Trainer(exp, run).run()["status"] == "finished"
    specs = stored_test_episodes(exp, [TASK], 2)  # the test split, built as batched worlds (data.batch_worlds=2)
    from mgwarp.data.store import find_episodes
    from mgwarp.data.episode import read_episode

    eps = [read_episode(p, images=False) for p in find_episodes(exp.data.root, "test", [TASK], 2)[TASK]]
    experts = {e.instruction: e.actions for e in eps}
    assert len(experts) == 2, "the replay needs one instruction per test episode"
    return run, specs, experts


def _strip(records):
    out = []
    for r in records:
        r = dict(r)
        r.pop("seconds", None)  # run_batched's records hold it; episodes.jsonl does not (timing.jsonl)
        r.pop("video", None)
        out.append(r)
    return out


def test_batched_eval_tables_and_independence_of_grouping(trained, monkeypatch):
    from mgwarp.evaluation.evaluate import evaluate
    from mgwarp.evaluation.policy import Policy
    from mgwarp.evaluation.rollout import run_batched, run_episode

    run, specs, experts = trained
    replay = Replay(monkeypatch, experts)
    summary, out = evaluate(run, batch_worlds=2, video=True)
    for name in ("episodes.jsonl", "summary.json", "success.md", "success.csv"):
        assert (out / name).is_file()
    both = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [(r["task"], r["index"]) for r in both] == [(TASK, 0), (TASK, 1)]
    assert all(r["steps"] > 1 for r in both), [r["reason"] for r in both]  # the physics ran past the first step
    assert any(r["success"] for r in both), [r["reason"] for r in both]
    assert summary["tasks"][TASK] == 50.0 * sum(r["success"] for r in both)
    for r in both:
        assert (out / "videos" / f"{TASK}_{r['index']:04d}.gif").read_bytes()[:3] == b"GIF"
    seen_both = dict(replay.seen)

    # Renders follow the batched physics: the arm has moved between steps.
    for instr in experts:
        assert not np.array_equal(seen_both[(instr, 0)], seen_both[(instr, 1)])

    # Other grouping and order: one world per wave, the episodes reversed. Same records, same images.
    policy = Policy(run, "last", "cpu")
    replay.seen.clear()
    alone = run_batched(policy, specs[::-1], MAX_STEPS, 1)[::-1]
    assert _strip(alone) == _strip(both)
    assert set(replay.seen) == set(seen_both) and all(np.array_equal(replay.seen[k], seen_both[k]) for k in seen_both)

    # The unbatched path (CPU MuJoCo) renders the same scene at reset: the first images agree up to a few pixels.
    replay.seen.clear()
    instr = run_episode(policy, specs[0], MAX_STEPS)["instruction"]
    assert np.mean(np.any(replay.seen[(instr, 0)] != seen_both[(instr, 0)], -1)) < 0.05


def test_a_batch_failure_fails_only_its_episode(trained, monkeypatch):
    """A world that overflows aborts its whole batch; the wave is rerun one world at a time, so only that episode fails."""
    import mgwarp.evaluation.rollout as ev
    import mgwarp.tasks.sim.batch as batch
    from mgwarp.evaluation.policy import Policy
    from mgwarp.tasks.sim.base import SETTLE_START_FRAMES

    run, specs, experts = trained
    Replay(monkeypatch, experts)
    policy = Policy(run, "last", "cpu")
    clean = ev.run_batched(policy, specs, MAX_STEPS, 2)

    current = threading.local()
    real_run_episode, real_init, real_collect = ev.run_episode, batch.WorldView.__init__, batch._Group.collect

    def run_episode(policy, spec, *a, **k):
        current.spec = spec
        return real_run_episode(policy, spec, *a, **k)

    def init(self, *a, **k):
        real_init(self, *a, **k)
        self.poisoned = getattr(current, "spec", None) is specs[1]  # WorldViews are made on their episode's thread

    def collect(self):
        real_collect(self)
        for w, v in enumerate(self.views):
            if v.poisoned and v.frames_stepped > SETTLE_START_FRAMES + 3:  # mid-step, after the reset
                raise RuntimeError(f"mujoco_warp buffer overflow (test) in world {w}")

    monkeypatch.setattr(ev, "run_episode", run_episode)
    monkeypatch.setattr(batch.WorldView, "__init__", init)
    monkeypatch.setattr(batch._Group, "collect", collect)
    recs = ev.run_batched(policy, specs, MAX_STEPS, 2)
    assert _strip(recs[:1]) == _strip(clean[:1])
    assert not recs[1]["success"] and recs[1]["reason"].startswith("physics error: RuntimeError: batch aborted")
    assert "overflow (test) in world 0" in recs[1]["reason"]  # raised when it ran alone
    assert clean[1]["reason"] != recs[1]["reason"]


def test_batch_worlds_errors(trained):
    from mgwarp.cli.app import app

    run, _, _ = trained
    with pytest.raises(ConfigError, match=r"eval.batch_worlds: expected 0 .* got -1"):
        load_experiment("quick", ["eval.batch_worlds=-1"])
    with pytest.raises(ConfigError, match=r"data.batch_worlds: expected 0 .* got -2"):
        load_experiment("quick", ["data.batch_worlds=-2"])
    r = CliRunner().invoke(app, ["eval", str(run), "--batch-worlds", "-1"])
    assert r.exit_code == 2 and "--batch-worlds: expected 0" in r.stderr


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA test: batched eval worlds on the GPU")
def test_cuda_batched_eval_independent_of_grouping(trained, monkeypatch):
    from mgwarp.evaluation.policy import Policy
    from mgwarp.evaluation.rollout import run_batched

    run, specs, experts = trained
    Replay(monkeypatch, experts)
    policy = Policy(run, "last", "cuda")
    both = run_batched(policy, specs, MAX_STEPS, 2)
    alone = run_batched(policy, specs[::-1], MAX_STEPS, 1)[::-1]
    assert all(r["steps"] > 1 for r in both), [r["reason"] for r in both]
    assert _strip(alone) == _strip(both)
