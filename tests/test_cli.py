"""The mg command line: real help, one-line errors with exit code 2, the quickstart pipeline."""

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from mgwarp.cli.app import app

runner = CliRunner()


def test_help_lists_every_verb():
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0
    for verb in ["generate-demos", "train", "eval", "ablate", "render", "inspect", "info", "quickstart"]:
        assert verb in r.output


@pytest.mark.parametrize(
    "verb,option",
    [
        ("train", "--resume"),
        ("eval", "--max-steps"),
        ("ablate", "--losses"),
        ("generate-demos", "--episodes"),
        ("inspect", "--out"),
        ("render", "--episode"),
    ],
)
def test_verb_help_shows_real_options(verb, option):
    r = runner.invoke(app, [verb, "--help"])
    assert r.exit_code == 0 and option in r.output


def test_info_reports_versions_and_cache():
    r = runner.invoke(app, ["info"])
    assert r.exit_code == 0, r.output
    assert "warp-lang" in r.output and "1.19.0" in r.output and "kernel cache" in r.output


def test_bad_config_key_exits_2_with_one_line():
    r = runner.invoke(app, ["train", "quick", "optim.lrr=1"])
    assert r.exit_code == 2
    assert "unknown key 'optim.lrr'" in r.stderr and "did you mean 'optim.lr'" in r.stderr
    assert "Traceback" not in r.output + r.stderr


def test_missing_experiment_file_exits_2():
    r = runner.invoke(app, ["train", "does_not_exist.yaml"])
    assert r.exit_code == 2 and "experiment file not found" in r.stderr


def test_debug_shows_traceback():
    r = subprocess.run(
        [sys.executable, "-m", "mgwarp.cli", "--debug", "train", "quick", "optim.lrr=1"], capture_output=True, text=True
    )
    assert r.returncode != 0 and "Traceback" in r.stderr and "ConfigError" in r.stderr


def test_quickstart_runs_the_pipeline_and_resumes(tmp_path):
    """generate -> train -> eval at toy size; a second call reuses the demos and the finished run."""
    ov = [
        f"data.root={tmp_path / 'data'}",
        f"run_root={tmp_path / 'runs'}",
        "tasks=[open_drawer]",
        "data.train_episodes=1",
        "data.image_size=16",
        "data.supervision_views=2",
        "model.voxel_size=10",
        "model.encoder_channels=[4,4]",
        "model.feature_dim=8",
        "model.num_latents=8",
        "model.latent_dim=16",
        "model.regressor_width=16",
        "model.regressor_blocks=1",
        "train.steps=2",
        "eval.episodes=1",
        "eval.max_steps=2",
        "loss.sem=0",
    ]
    r = runner.invoke(app, ["quickstart", "--no-pretrained", *ov])  # the shipped policy's step: tests/test_pretrained.py
    assert r.exit_code == 0, r.output + (r.stderr or "")
    runs = list((tmp_path / "runs" / "quick").glob("2*"))
    assert len(runs) == 1 and (runs[0] / "eval" / "last" / "success.md").is_file()
    assert (tmp_path / "runs" / "quick" / "voxels.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Average" in r.output and "/1" in r.output and "Wilson" in r.output  # counts and intervals
    r = runner.invoke(app, ["quickstart", "--no-pretrained", *ov])
    assert r.exit_code == 0 and "already trained (2 steps)" in r.output
    assert len(list((tmp_path / "runs" / "quick").glob("2*"))) == 1
    r = runner.invoke(app, ["quickstart", "train.steps=x"])
    assert r.exit_code == 2 and "train.steps" in r.stderr
