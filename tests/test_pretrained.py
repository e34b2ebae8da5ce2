"""The policies shipped in mgwarp.pretrained (the quickstart's step 4): they load into today's model, their files are
verified, and closed-loop the quickstart's one still succeeds on its card's 10 test episodes, so it cannot rot when the
model changes."""

from __future__ import annotations

import io
import json

import pytest
import torch
from rich.console import Console

from mgwarp.checkpoint import CheckpointError, load_checkpoint, read_checkpoint
from mgwarp.config import load_experiment
from mgwarp.pretrained import HERE, POLICIES, QUICKSTART, card, install_run, quickstart_overrides

NAME = "cpu_learn_turn_tap"


@pytest.mark.parametrize("name", POLICIES)
def test_shipped_weights_load_strictly_into_todays_model(name):
    from mgwarp.models.agent import ManiGaussianAgent
    from mgwarp.models.language import make_language_encoder

    exp = load_experiment(HERE / name / "config.yaml")
    info = card(name)
    for key in ("what", "command", "measured", "git", "steps", "data_root", "test_successes", "test_episodes"):
        assert key in info, key
    tensors, meta = read_checkpoint(HERE / name / "policy.safetensors")  # checksum verified
    assert meta["weights_only"] == "1" and int(meta["step"]) == info["steps"] and not any(k.startswith("optim.") for k in tensors)
    lang = make_language_encoder(exp.model.language_encoder, exp.model.language_tokens)
    model = ManiGaussianAgent(exp, lang.dim)
    assert load_checkpoint(HERE / name / "policy.safetensors", model, restore_rng=False) == info["steps"]  # strict
    with pytest.raises(CheckpointError, match="weights-only"):
        load_checkpoint(HERE / name / "policy.safetensors", model, torch.optim.Adam(model.parameters()))


def test_a_damaged_copy_is_refused(tmp_path):
    run = install_run(NAME, tmp_path / "runs" / "pretrained" / NAME, tmp_path / "data")
    weights = run / "checkpoints" / "last.safetensors"
    assert weights.read_bytes() == (HERE / NAME / "policy.safetensors").read_bytes()
    assert json.loads((run / "card.json").read_text()) == card(NAME)
    exp = load_experiment(run / "config.yaml")
    assert exp.data.root == str((tmp_path / "data").resolve()) and exp.tasks == ["turn_tap"]
    blob = bytearray(weights.read_bytes())
    blob[-5] ^= 0xFF
    weights.write_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match="checksum"):
        read_checkpoint(weights)
    install_run(NAME, run, tmp_path / "data")  # installing again restores the shipped bytes
    read_checkpoint(weights)
    with pytest.raises(ValueError, match="pretrained policy"):
        install_run("nope", tmp_path / "x", tmp_path / "data")
    assert set(POLICIES) == {NAME, "cpu_multi_gpu12k"} and QUICKSTART in POLICIES
    # the quickstart's subset: its card's tasks and episode count, the rest of its config as trained
    q = card(QUICKSTART)["quickstart"]
    sub = load_experiment(
        install_run(QUICKSTART, tmp_path / "q", tmp_path / "data", quickstart_overrides(QUICKSTART)) / "config.yaml"
    )
    assert sub.tasks == q["tasks"] == ["turn_tap"] and sub.eval.episodes == q["episodes"] == 10
    assert load_experiment(HERE / QUICKSTART / "config.yaml").tasks == ["open_drawer", "meat_off_grill", "turn_tap"]


def test_the_quickstart_step_shows_the_shipped_policy_succeeding(tmp_path):
    """mg quickstart's step 4 on a fresh data root: it builds the shipped policy's quickstart episodes (the first 10
    turn_tap test episodes of base seed 0), evaluates it and gets at least 7 of 10 (its card's number, 9, is what it got
    where it was measured; another CPU's float rounding may flip an episode, so that is not asserted)."""
    from mgwarp.cli.info import shipped_policy

    exp = load_experiment("quick", [f"data.root={tmp_path / 'data' / 'quick'}", f"run_root={tmp_path / 'runs'}"])
    out = io.StringIO()
    summary = shipped_policy(exp, Console(file=out, width=1000))  # wide: the card's lines unwrapped
    info = card(QUICKSTART)
    k = summary["stats"]["tasks"]["turn_tap"]
    assert list(summary["stats"]["tasks"]) == ["turn_tap"]
    assert k["episodes"] == info["quickstart"]["episodes"] == 10
    assert k["successes"] >= 7, (k, out.getvalue())
    assert info["command"] in out.getvalue()
