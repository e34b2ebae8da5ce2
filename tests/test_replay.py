"""mg replay: the decode path a perfect policy executes, divergence, and one fresh expert replayed end to end."""

import numpy as np
import pytest
from typer.testing import CliRunner

from mgwarp.cli.app import app
from mgwarp.config import load_experiment
from mgwarp.models.actions import ActionSpace
from mgwarp.evaluation.replay import divergence, fresh_jobs, quantize, run_replays, summarize
from mgwarp.models.actions import encode_action

SPACE = ActionSpace((-0.3, -0.5, 0.6, 0.7, 0.5, 1.6), 100, 5.0)


def test_quantize_is_the_labels_decoded():
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.normal(size=4)
        a = np.array(
            [*rng.uniform(SPACE.bounds[:3], SPACE.bounds[3:]), *(q / np.linalg.norm(q)), rng.integers(2), rng.integers(2)]
        )
        d = quantize(a, SPACE)
        assert np.all(np.abs(d[:3] - a[:3]) <= 0.005 + 1e-6)
        assert d[7] == a[7] and d[8] == a[8]
        lab, back = encode_action(a, SPACE.bounds, 100, 5.0), encode_action(d, SPACE.bounds, 100, 5.0)
        assert all(np.array_equal(lab[k], back[k]) for k in lab if k != "trans_offset")  # decoded actions: the same classes
        assert np.abs(back["trans_offset"]).max() < 1e-4  # ... at their voxels' centres
        assert np.array_equal(quantize(d, SPACE), d)
        exact = quantize(a, ActionSpace(SPACE.bounds, 100, 5.0, translation_offset=True))  # the offset head's labels decoded
        assert np.abs(exact[:3] - a[:3]).max() < 1e-5 and np.array_equal(exact[3:], d[3:])


def test_divergence():
    objs = [np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3))]
    raw = {"steps": 3, "objects": objs}
    assert divergence(raw, {"steps": 3, "objects": [o + 0.002 for o in objs]}) is None
    moved = [objs[0], objs[1] + [[0, 0.02, 0], [0, 0, 0]], objs[2]]
    assert divergence(raw, {"steps": 3, "objects": moved}) == 1
    assert divergence(raw, {"steps": 2, "objects": objs[:2]}) == 2  # the decoded replay ended early


def test_fresh_expert_replays_raw_and_decoded():
    exp = load_experiment("manigaussian")
    recs = run_replays(fresh_jobs(["turn_tap"], [3]), exp)
    (r,) = recs
    assert r["raw"]["success"], r  # the keyframes the heuristic keeps reproduce the expert's outcome
    assert r["keyframes"] >= 2 and 0 < r["decoded"]["max_translation_error_m"] <= 0.005 * np.sqrt(3) + 1e-4
    s = summarize(recs)["turn_tap"]
    assert s["episodes"] == 1 and s["raw_success"] == 100.0


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--seeds", "5-2"], "--seeds"),
        (["--mode", "best"], "--mode"),
        (["--split", "val"], "--split"),
        (["--workers", "0"], "--workers"),
    ],
)
def test_cli_rejects_bad_input(args, needle, tmp_path):
    res = CliRunner().invoke(app, ["replay", "--config", "quick", "--out", str(tmp_path / "r.json"), *args])
    assert res.exit_code == 2 and needle in res.output and len(res.output.strip().splitlines()) == 1, res.output
