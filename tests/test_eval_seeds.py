"""mg eval on other base seeds (the split built beside the run's, integrity-checked, results in their own directory),
several seeds pooled, one-line option errors, and determinism: episodes.jsonl byte for byte over repeats and worker counts.

What is compared: episodes.jsonl whole. It holds only what an episode's inputs determine (spec, instruction, actions,
success, reason, steps); each episode's wall time, the one measured quantity, is written to timing.jsonl instead, and the
episode loop runs with one torch thread in every process (mgwarp.evaluation.rollout.torch_threads), as the workers do.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from mgwarp.config import load_experiment
from tiny import train_tiny_run


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return train_tiny_run(tmp_path_factory.mktemp("eval_seeds"), ["eval.seed=7"])


def _invoke(*args):
    from mgwarp.cli.app import app

    return CliRunner().invoke(app, list(map(str, args)))


def test_option_errors_are_one_line_before_any_work(tmp_path):
    """Checked before the run is even opened: the run directory here does not exist."""
    missing = tmp_path / "no-run"
    for args, want in [
        (["--seed", "-1"], "--seed: expected an integer from 0 to 2147483647, got -1"),
        (["--seeds", "1,x"], "--seeds: expected comma-separated integers from 0 to 2147483647, got '1,x'"),
        (["--seeds", ","], "--seeds: expected comma-separated integers"),
        (["--seeds", "3,3"], "--seeds: expected distinct base seeds, got [3, 3]"),
        (["--seeds", "3,-4"], "--seeds: expected an integer from 0 to 2147483647 for each seed, got -4"),
        (["--seed", "1", "--seeds", "2,3"], "--seed/--seeds: expected one of them, got --seed 1 and --seeds 2,3"),
        (
            ["--split", "train", "--seed", "3"],
            "--seed: base seeds choose test episodes; expected --split test, got --split train",
        ),
        (["--split", "bogus"], "--split: expected one of test, train, val, got 'bogus'"),
        (["--episodes", "0"], "--episodes: expected an integer >= 1, got 0"),
        (["--max-steps", "0"], "--max-steps: expected an integer >= 1, got 0"),
        (["--workers", "0"], "--workers: expected an integer >= 1, got 0"),
        (["--batch-worlds", "-1"], "--batch-worlds: expected 0 (no batched worlds) or a positive number of worlds, got -1"),
    ]:
        r = _invoke("eval", missing, *args)
        assert r.exit_code == 2, (args, r.output)
        assert r.stderr.strip() == f"mg eval: error: {want}" or want in r.stderr, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_unknown_task_is_refused_before_the_policy_loads(run):
    r = _invoke("eval", run, "--tasks", "open_drawer,nope")
    assert r.exit_code == 2 and "--tasks: expected names from" in r.stderr and "got 'nope'" in r.stderr, r.stderr


def test_another_seed_builds_its_split_beside_the_runs_and_keeps_eval_last(run):
    from mgwarp.data.store import split_base_seed
    from mgwarp.evaluation.episodes import seed_split_root
    from mgwarp.evaluation.evaluate import evaluate

    exp = load_experiment(run / "config.yaml")
    root = Path(exp.data.root)
    summary, last = evaluate(run)  # the run's own seed: data.root/test, eval/last
    assert last == run / "eval" / "last" and summary["seed"] == 7 and split_base_seed(root, "test") == 7
    stamp = (last / "episodes.jsonl").stat().st_mtime_ns
    r = _invoke("eval", run, "--seed", "4242")
    assert r.exit_code == 0, r.output + (r.stderr or "")
    split = seed_split_root(root, 4242)
    assert split == root / "test-seed4242" and (split / "test" / "open_drawer" / "episode_0000.h5").is_file()
    assert split_base_seed(split, "test") == 4242 and split_base_seed(root, "test") == 7
    out = run / "eval" / "last-seed4242"
    s = json.loads((out / "summary.json").read_text())
    assert s["seed"] == 4242 and s["test_split"] == str(split / "test") and s["stats"]["average"]["episodes"] == 1
    assert (last / "episodes.jsonl").stat().st_mtime_ns == stamp  # eval/last untouched
    ours = json.loads((last / "episodes.jsonl").read_text())
    theirs = json.loads((out / "episodes.jsonl").read_text())
    assert ours["seed"] != theirs["seed"]  # other episodes
    assert "base seed 4242" in r.output and "/1" in r.output and "Wilson" in r.output

    # --episodes 2 extends that split, as any split is extended
    summary2, out2 = evaluate(run, seed=4242, episodes=2)
    assert out2 == out and summary2["episodes"] == 2 and (split / "test" / "open_drawer" / "episode_0001.h5").is_file()

    # a corrupt episode of it is refused with the command that rebuilds it
    victim = split / "test" / "open_drawer" / "episode_0000.h5"
    saved = victim.read_bytes()
    try:
        victim.write_bytes(saved[: len(saved) // 3])
        r = _invoke("eval", run, "--seed", "4242")
        assert r.exit_code == 2 and f"corrupt demo {victim}" in r.stderr, r.stderr
        assert f"--out {split} --split test --seed 4242" in r.stderr
    finally:
        victim.write_bytes(saved)


def test_seeds_are_evaluated_each_and_pooled(run):
    r = _invoke("eval", run, "--seeds", "7,4243")
    assert r.exit_code == 0, r.output + (r.stderr or "")
    pooled_dir = run / "eval" / "last-seeds-7-4243"
    p = json.loads((pooled_dir / "summary.json").read_text())
    assert p["seeds"] == [7, 4243] and [x["seed"] for x in p["per_seed"]] == [7, 4243]
    assert [Path(x["dir"]).name for x in p["per_seed"]] == ["last", "last-seed4243"]
    per = [json.loads((Path(x["dir"]) / "summary.json").read_text()) for x in p["per_seed"]]
    k = sum(s["stats"]["tasks"]["open_drawer"]["successes"] for s in per)
    assert p["stats"]["tasks"]["open_drawer"]["successes"] == k and p["stats"]["tasks"]["open_drawer"]["episodes"] == 2
    md = (pooled_dir / "success.md").read_text()
    assert "| name | seed 7 | seed 4243 | pooled | success % | 95 % interval |" in md and "| open_drawer |" in md
    assert f"| {k}/2 |" in md
    csv = (pooled_dir / "success.csv").read_text().splitlines()
    assert csv[0].endswith("seed 7 successes,seed 7 episodes,seed 4243 successes,seed 4243 episodes")
    assert "pooled over base seeds 7, 4243" in r.output


def test_episodes_jsonl_is_byte_identical_over_repeats_and_workers(run):
    """One checkpoint evaluated twice with one worker (the calling process at 2 torch threads: the episode loop sets its
    own) and once with two worker processes: episodes.jsonl the same bytes each time."""
    from mgwarp.evaluation.evaluate import evaluate

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        _, out = evaluate(run, episodes=2, workers=1)
        first = (out / "episodes.jsonl").read_bytes()
        assert torch.get_num_threads() == 2  # restored after the episodes
    finally:
        torch.set_num_threads(threads)
    assert len(first.splitlines()) == 2 and b"seconds" not in first
    evaluate(run, episodes=2, workers=1)
    assert (out / "episodes.jsonl").read_bytes() == first
    evaluate(run, episodes=2, workers=2)
    assert (out / "episodes.jsonl").read_bytes() == first
    timing = [json.loads(x) for x in (out / "timing.jsonl").read_text().splitlines()]
    assert [t["index"] for t in timing] == [0, 1] and all(t["seconds"] > 0 for t in timing)
