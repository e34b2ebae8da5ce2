"""Closed-loop evaluation of a tiny trained checkpoint in Newton: tables written, two evals identical, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mgwarp.config import load_experiment
from tiny import train_tiny_run


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    return train_tiny_run(tmp_path_factory.mktemp("eval"))


def _records(out_dir):
    recs = [json.loads(line) for line in (out_dir / "episodes.jsonl").read_text().splitlines()]
    for r in recs:
        assert "seconds" not in r  # wall time: timing.jsonl
        r.pop("video", None)  # the video path exists only with --video
    return recs


def test_eval_writes_tables_and_repeats_exactly(trained_run):
    from mgwarp.evaluation.evaluate import evaluate

    summary, out = evaluate(trained_run, video=True)  # builds the missing Newton test split first
    assert (trained_run.parent.parent.parent / "data" / "test" / "open_drawer" / "episode_0000.h5").is_file()
    for name in ("episodes.jsonl", "timing.jsonl", "summary.json", "success.md", "success.csv"):
        assert (out / name).is_file()
    recs = _records(out)
    timing = [json.loads(line) for line in (out / "timing.jsonl").read_text().splitlines()]
    assert [(t["task"], t["index"]) for t in timing] == [("open_drawer", 0)] and timing[0]["seconds"] > 0
    assert len(recs) == 1 and recs[0]["task"] == "open_drawer" and recs[0]["category"] == "Occlusion"
    assert 1 <= recs[0]["steps"] <= 2 and recs[0]["reason"]
    assert all(len(a) == 9 for a in recs[0]["actions"])
    assert summary["checkpoint_step"] == 2 and set(summary["tasks"]) == {"open_drawer"}
    k = int(recs[0]["success"])
    st = summary["stats"]["tasks"]["open_drawer"]
    assert (st["successes"], st["episodes"]) == (k, 1) and st["lo"] < st["hi"]
    assert f"| Average | {k}/1 |" in (out / "success.md").read_text()
    assert (out / "videos" / "open_drawer_0000.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    first = _records(out)
    summary2, _ = evaluate(trained_run, video=False)
    assert _records(out) == first and summary2["average"] == summary["average"]


def test_mg_view_replays_an_eval_record_to_its_outcome(trained_run):
    """mg view's replay of a record mg eval wrote (its actions through the same execute_step, in a scene with the run's
    data.bounds) ends as the evaluation did."""
    from mgwarp.evaluation.evaluate import evaluate
    from mgwarp.evaluation.viewer.scene import load_eval_episode

    _, out = evaluate(trained_run, video=False)
    r = load_eval_episode(out, 0)
    assert r.outcome["matches"], r.outcome
    assert len(r.steps) == r.outcome["recorded"]["steps"] >= 1


def test_eval_cli_and_errors(trained_run):
    from mgwarp.cli.app import app

    r = CliRunner().invoke(app, ["eval", str(trained_run), "--ckpt", "99"])
    assert r.exit_code == 2 and "checkpoint not found" in r.stderr and "step_0000002" in r.stderr
    r = CliRunner().invoke(app, ["eval", str(trained_run.parent)])
    assert r.exit_code == 2 and "not a run directory" in r.stderr
    r = CliRunner().invoke(app, ["eval", str(trained_run), "--ckpt", "best"])
    assert r.exit_code == 0, r.output + r.stderr
    assert "Average" in r.output


def test_max_steps_caps_the_episode_not_the_time_feature(trained_run, monkeypatch):
    """--max-steps N caps the episode; the proprioception's time channel stays scaled by the run's eval.max_steps (2 here),
    the horizon training used. The policy is replaced by the stored expert (a planning-safe action per step)."""
    from mgwarp.data.store import find_episodes
    from mgwarp.observation import time_feature
    from mgwarp.data.episode import read_episode
    from mgwarp.evaluation.episodes import stored_test_episodes
    from mgwarp.evaluation.policy import Policy
    from mgwarp.evaluation.rollout import run_episode

    policy = Policy(trained_run, "last")
    assert policy.exp.eval.max_steps == 2
    spec = stored_test_episodes(policy.exp, ["open_drawer"], 1)[0]
    expert = read_episode(find_episodes(policy.exp.data.root, "test", ["open_drawer"], 1)["open_drawer"][0], images=False).actions
    seen = []

    def act(self, frames, proprio, instruction):
        seen.append(float(proprio[3]))
        return expert[min(len(seen) - 1, len(expert) - 1)].astype(np.float64)

    monkeypatch.setattr(Policy, "act", act)
    rec = run_episode(policy, spec, 4)
    assert rec["steps"] == len(seen) >= 3  # open_drawer's expert needs more than two keyframes: the cap of 4 is used
    assert seen == [time_feature(k, 2) for k in range(len(seen))] == [1.0, -1.0, -1.0, -1.0][: len(seen)]
    assert seen[1] != time_feature(1, 4)  # what scaling by --max-steps gave


def test_non_finite_policy_output_fails_the_episode_and_warns_once(trained_run, monkeypatch):
    import warnings

    import torch

    from mgwarp.evaluation import policy as P
    from mgwarp.evaluation.episodes import EpisodeSpec
    from mgwarp.evaluation.rollout import run_episode

    policy = P.Policy(trained_run, "last", "cpu")
    forward = policy.model.forward

    def nan_logits(batch):
        out = dict(forward(batch))
        out["rot"] = torch.full_like(out["rot"], float("nan"))
        return out

    monkeypatch.setattr(policy.model, "forward", nan_logits)
    monkeypatch.setattr(P, "_warned_non_finite", False)
    spec = EpisodeSpec("open_drawer", 0, 0, 5)
    with pytest.warns(RuntimeWarning, match="non-finite policy output"):
        rec = run_episode(policy, spec, 2)
    assert rec["success"] is False and rec["reason"] == "non-finite policy output" and rec["steps"] == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once: the second episode only records it
        assert run_episode(policy, spec, 2)["reason"] == "non-finite policy output"


def test_eval_refuses_a_corrupt_checkpoint_and_a_corrupt_test_demo(trained_run, tmp_path):
    import shutil

    from mgwarp.cli.app import app

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    last = run / "checkpoints" / "last.safetensors"
    last.write_bytes(last.read_bytes()[:-8])
    r = CliRunner().invoke(app, ["eval", str(run)])
    assert r.exit_code == 2 and f"{last}: truncated" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    # the run's config.yaml holds absolute paths: the test split is the shared one (built by the first test, or now)
    from mgwarp.evaluation.episodes import stored_test_episodes

    exp = load_experiment(run / "config.yaml")
    stored_test_episodes(exp, exp.tasks, 1)
    victim = Path(exp.data.root) / "test" / "open_drawer" / "episode_0000.h5"
    saved = victim.read_bytes()
    try:
        victim.write_bytes(saved[: len(saved) // 3])
        r = CliRunner().invoke(app, ["eval", str(run), "--ckpt", "1"])
        assert r.exit_code == 2 and f"corrupt demo {victim}" in r.stderr and "mg generate-demos" in r.stderr, r.stderr
    finally:
        victim.write_bytes(saved)
