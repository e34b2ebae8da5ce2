"""mg ablate: Table 2 variants trained and evaluated, an interrupted sweep resumed without retraining finished variants."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from mgwarp.data.fixture import write_fixture_demos
from mgwarp import ablate as ab
from tiny import TINY_MODEL

TINY = TINY_MODEL + [
    "data.image_size=16",
    "data.supervision_views=2",
    "data.train_episodes=1",
    "train.workers=0",
    "train.batch_size=2",
    "train.steps=2",
    "train.checkpoint_every=1",
    "tasks=[open_drawer]",
    "eval.episodes=1",
    "eval.max_steps=2",
    "loss.sem=0.0",
]


def test_variant_overrides_and_bad_options():
    from mgwarp.config import load_experiment

    exp = load_experiment("quick")
    assert ab.variant_overrides(exp, ("geo",), ["geo", "dyna"], 3) == [
        f"loss.geo={exp.loss.geo}",
        "loss.dyna=0.0",
        "train.seed=3",
    ]
    with pytest.raises(ValueError, match="--losses"):
        ab.parse_losses("geo,color")
    with pytest.raises(ValueError, match="--seeds"):
        ab.parse_seeds("0,x")
    with pytest.raises(ValueError, match="loss.sem"):
        ab.plan("quick", ["loss.sem=0"], ["geo", "sem"], [0])
    with pytest.raises(ValueError, match="--address"):
        ab.run_sweep("quick", [], ["geo"], [0], address="auto")


def test_ray_task_resources():
    """Ray tasks share the cluster's CPUs (torch threads = the task's CPUs) and, for CUDA, its GPUs; no ray needed."""
    assert ab.ray_resources("cpu", 2, {"CPU": 16.0, "GPU": 8.0}, [16.0]) == {"num_cpus": 8}
    assert ab.ray_resources("auto", 3, {"CPU": 2.0}, [2.0]) == {"num_cpus": 1}
    assert ab.ray_resources("auto", 2, {"CPU": 64.0, "GPU": 8.0}, [32.0, 32.0]) == {"num_cpus": 32, "num_gpus": 1}
    assert ab.ray_resources("cuda", 4, {"CPU": 16.0, "GPU": 1.0}, [16.0]) == {"num_cpus": 4, "num_gpus": 0.25}
    with pytest.raises(ValueError, match="no GPU"):
        ab.ray_resources("cuda", 1, {"CPU": 4.0}, [4.0])
    assert ab.ray_resources("cuda:0", 1, {"CPU": 4.0, "GPU": 2.0}, [4.0]) == {"num_cpus": 4, "num_gpus": 1}
    with pytest.raises(ValueError, match="pins a GPU"):
        ab.ray_resources("cuda:1", 1, {"CPU": 4.0, "GPU": 2.0}, [4.0])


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
    rows, _ = ab.run_sweep("quick", ov, ["geo"], [0], variants=["none"])  # only the finished row: nothing is trained
    assert not ab.summary_path(root / "geo-s0").exists() and [r["seeds"] for r in rows] == [1, 0]
    from mgwarp.cli.app import app

    r = CliRunner().invoke(app, ["ablate", *ov, "--config", "quick", "--losses", "geo", "--seeds", "0"])
    assert r.exit_code == 0, r.output + (r.stderr or "")
    assert (
        first.stat().st_mtime_ns == stamp
        and (root / "none-s0" / "checkpoints" / "last.safetensors").stat().st_mtime_ns == ckpt_none
    )
    geo = json.loads(ab.summary_path(root / "geo-s0").read_text())
    assert geo["checkpoint_step"] == 2
    md = (root / "table2.md").read_text()
    assert "| none |" in md and "| geo |" in md and (root / "table2.png").read_bytes()[:4] == b"\x89PNG"
    rows = json.loads((root / "table2.json").read_text())
    assert [x["variant"] for x in rows] == ["none", "geo"] and rows[1]["geo"] is True and len(rows[1]["Average"]) == 2
    k = geo["stats"]["average"]["successes"]
    assert rows[1]["pooled"]["Average"]["successes"] == k and rows[1]["pooled"]["Average"]["episodes"] == 1
    pooled_md = md.split("Pooled over the seeds")[1]
    geo_line = next(line for line in pooled_md.splitlines() if line.startswith("| geo |"))
    assert f"| {k}/1  {100.0 * k:.1f} % [" in geo_line and "Wilson 95 %" in pooled_md  # the Occlusion and Average cells
    assert "Average successes" in (root / "table2.csv").read_text().splitlines()[0]
    assert "Table 2" in r.output


def _csv_rows(path, drop=("it_per_s", "wall_s")):
    import csv

    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


def test_ray_backend_on_a_local_cluster(tmp_path):
    """--backend ray on a real local Ray cluster (2 CPUs, 127.0.0.1): a variant whose task fails (a corrupt checkpoint to resume)
    is reported and the other finishes; the rerun after the fix retrains nothing finished, and gives the local backend's run
    directories, metrics, episodes and table. Skipped where ray is not installed (pip install -e '.[ray]')."""
    import math
    import shutil

    ray = pytest.importorskip("ray")
    from mgwarp.cli.app import app

    write_fixture_demos(tmp_path / "data", ["open_drawer"], episodes=1, image_size=16, views=2)
    base = TINY + [f"data.root={tmp_path / 'data'}"]
    _, local = ab.run_sweep("quick", base + [f"run_root={tmp_path / 'local'}"], ["geo"], [0])  # also makes the test demos
    ov = base + [f"run_root={tmp_path / 'ray'}"]
    args = ["ablate", *ov, "--config", "quick", "--losses", "geo", "--seeds", "0", "--backend", "ray", "--workers", "2"]
    root = tmp_path / "ray" / "quick" / "ablate-geo"
    bad = root / "geo-s0" / "checkpoints" / "last.safetensors"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not a checkpoint")  # the geo variant's task fails when it tries to resume from it
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1")
    try:
        assert ray.cluster_resources()["CPU"] == 2
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 1, r.output
        assert "variant geo seed 0 failed" in r.output and "1 variant(s) failed" in r.output
        assert ab.summary_path(root / "none-s0").is_file() and not ab.summary_path(root / "geo-s0").exists()
        partial = json.loads((root / "table2.json").read_text())
        assert [x["seeds"] for x in partial] == [1, 0]
        stamp = ab.summary_path(root / "none-s0").stat().st_mtime_ns

        shutil.rmtree(root / "geo-s0")  # the fix; the rerun resumes the sweep
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 0, r.output + (r.stderr or "")
    finally:
        ray.shutdown()
    assert ab.summary_path(root / "none-s0").stat().st_mtime_ns == stamp  # finished: read back, not retrained
    assert "Table 2" in r.output and (root / "table2.md").is_file() and (root / "table2.csv").is_file()
    assert (root / "table2.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((root / "table2.json").read_text()) == json.loads((local / "table2.json").read_text())
    for v in ("none", "geo"):
        run, ref = root / f"{v}-s0", local / f"{v}-s0"
        assert (run / "config.yaml").is_file() and (run / "checkpoints" / "last.safetensors").is_file()
        rows = _csv_rows(run / "metrics.csv")
        assert rows and all(math.isfinite(float(x)) for row in rows for x in row.values() if x)
        assert rows == _csv_rows(ref / "metrics.csv")
        got, want = (json.loads(ab.summary_path(d).read_text()) for d in (run, ref))
        assert got["checkpoint_step"] == 2
        assert all(got[k] == want[k] for k in ("tasks", "categories", "average"))
        episodes = [
            [{k: e[k] for k in e if k != "seconds"} for e in map(json.loads, p.read_text().splitlines())]
            for p in (run / "eval" / "last" / "episodes.jsonl", ref / "eval" / "last" / "episodes.jsonl")
        ]
        assert episodes[0] and episodes[0] == episodes[1]  # same actions, success and failure reasons


def test_local_workers_match_sequential(tmp_path):
    """--workers 2 (variants in spawned processes) gives the sequential sweep's metrics and table, with the trainer's own
    data-loader workers running inside each variant's process (a daemonic pool refused those children)."""
    write_fixture_demos(tmp_path / "data", ["open_drawer"], episodes=1, image_size=16, views=2)
    base = [o for o in TINY if not o.startswith("train.workers=")] + ["train.workers=1", f"data.root={tmp_path / 'data'}"]
    _, seq = ab.run_sweep("quick", base + [f"run_root={tmp_path / 'seq'}"], ["geo"], [0])
    _, par = ab.run_sweep("quick", base + [f"run_root={tmp_path / 'par'}"], ["geo"], [0], workers=2)
    assert json.loads((par / "table2.json").read_text()) == json.loads((seq / "table2.json").read_text())
    for v in ("none", "geo"):
        assert _csv_rows(par / f"{v}-s0" / "metrics.csv") == _csv_rows(seq / f"{v}-s0" / "metrics.csv")


def test_variants_are_rows_of_the_table():
    assert ab.parse_variants(None, ["geo", "sem"]) is None
    assert ab.parse_variants("none, geo+sem", ["geo", "sem"]) == ["none", "geo+sem"]
    for bad in ["", "geo+dyna", "none,none", "sem"]:
        with pytest.raises(ValueError, match="--variants: expected distinct names from none, geo, geo\\+sem"):
            ab.parse_variants(bad, ["geo", "sem"])
