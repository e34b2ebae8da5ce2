"""mg ablate: Table 2 variants trained and evaluated, an interrupted sweep resumed without retraining finished variants."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from mgwarp.data.fixture import write_fixture_demos
from mgwarp.evaluation import ablate as ab
from tiny import TINY_MODEL

TINY = TINY_MODEL + [
    "data.image_size=16", "data.supervision_views=2", "data.train_episodes=1", "data.test_episodes=1",
    "train.workers=0", "train.batch_size=2", "train.steps=2", "train.checkpoint_every=1", "tasks=[open_drawer]",
    "eval.episodes=1", "eval.max_steps=2", "loss.sem=0.0",
]


def test_variant_overrides_and_bad_options():
    from mgwarp.config import load_experiment

    exp = load_experiment("quick")
    assert ab.variant_overrides(exp, ("geo",), ["geo", "dyna"], 3) == [f"loss.geo={exp.loss.geo}", "loss.dyna=0.0", "train.seed=3"]
    with pytest.raises(ValueError, match="--losses"):
        ab.parse_losses("geo,color")
    with pytest.raises(ValueError, match="--seeds"):
        ab.parse_seeds("0,x")
    with pytest.raises(ValueError, match="loss.sem"):
        ab.plan("quick", ["loss.sem=0"], ["geo", "sem"], [0])


def test_sweep_interrupted_then_resumed(tmp_path, monkeypatch):
    from mgwarp.training import trainer as tr

    write_fixture_demos(tmp_path / "data", ["open_drawer"], episodes=1, image_size=16, views=2)
    ov = TINY + [f"data.root={tmp_path / 'data'}", f"run_root={tmp_path / 'runs'}"]
    real_step = tr.Trainer.train_step

    def interrupting(self, batch, step):  # the second variant is "killed" after its first checkpoint
        if self.exp.loss.geo > 0 and step == 1:
            raise KeyboardInterrupt("killed")
        return real_step(self, batch, step)

    monkeypatch.setattr(tr.Trainer, "train_step", interrupting)
    with pytest.raises(KeyboardInterrupt):
        ab.run_sweep("quick", ov, ["geo"], [0])
    root = tmp_path / "runs" / "quick" / "ablate-geo"
    first = ab.summary_path(root / "none-s0")
    assert first.is_file() and not ab.summary_path(root / "geo-s0").exists()
    assert (root / "geo-s0" / "checkpoints" / "step_0000001.safetensors").is_file()
    stamp = first.stat().st_mtime_ns
    ckpt_none = (root / "none-s0" / "checkpoints" / "last.safetensors").stat().st_mtime_ns

    monkeypatch.setattr(tr.Trainer, "train_step", real_step)
    from mgwarp.cli.app import app

    r = CliRunner().invoke(app, ["ablate", *ov, "--config", "quick", "--losses", "geo", "--seeds", "0"])
    assert r.exit_code == 0, r.output + (r.stderr or "")
    assert first.stat().st_mtime_ns == stamp and (root / "none-s0" / "checkpoints" / "last.safetensors").stat().st_mtime_ns == ckpt_none
    geo = json.loads(ab.summary_path(root / "geo-s0").read_text())
    assert geo["checkpoint_step"] == 2
    md = (root / "table2.md").read_text()
    assert "| none |" in md and "| geo |" in md and (root / "table2.png").read_bytes()[:4] == b"\x89PNG"
    rows = json.loads((root / "table2.json").read_text())
    assert [x["variant"] for x in rows] == ["none", "geo"] and rows[1]["geo"] is True and len(rows[1]["Average"]) == 2
    assert "Table 2" in r.output
