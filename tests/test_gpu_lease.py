"""Issue 29, training on a leased GPU without Warp or the text model: precomputed language features (equal to the live
encoder's, refused when they do not match), the torch path of lifting + voxelization (no Warp imported, the same losses as
the Warp path), and bench/gpu_lease.sh dry-run on the CPU: two "leases" of a few steps each, the second resuming from the
checkpoint the first returned, landed here and equal to the uninterrupted run."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mgwarp.config import load_experiment
from mgwarp.data.fixture import write_fixture_demos
from tiny import TINY_MODEL

ROOT = Path(__file__).resolve().parents[1]
WORDS = ["open", "drawer", "slide", "block", "0", "1", "2", "3", "the", "top"]
TINY = [m for m in TINY_MODEL if not m.startswith("data.val_episodes")] + [
    "data.image_size=16",
    "data.supervision_views=2",
    "data.train_episodes=2",
    "data.val_episodes=1",
    "tasks=[open_drawer]",
    "train.workers=0",
    "train.batch_size=2",
    "train.steps=8",
    "train.checkpoint_every=4",
    "train.val_every=4",
    "train.log_every=1",
    "loss.geo=0.0",
    "loss.sem=0.0",
    "loss.dyna=0.0",
]


@pytest.fixture(scope="module")
def encoder(tmp_path_factory) -> str:
    """A tiny BERT text encoder saved on disk with its own small vocabulary: ``hf:DIR`` (no download, ~0.1 MB)."""
    pytest.importorskip("transformers")
    from mgwarp.models.language import _offline_transformers

    transformers = _offline_transformers()  # Hugging Face's `kernels` package, not the checkout's kernels/ (on sys.path here)
    d = tmp_path_factory.mktemp("lm")
    (d / "vocab.txt").write_text("\n".join(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", *WORDS]) + "\n")
    transformers.BertTokenizer(str(d / "vocab.txt")).save_pretrained(d)
    cfg = transformers.BertConfig(
        vocab_size=5 + len(WORDS),
        hidden_size=16,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=32,
        max_position_embeddings=80,
    )
    torch.manual_seed(0)
    transformers.BertModel(cfg).save_pretrained(d)
    return f"hf:{d}"


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("demos")
    write_fixture_demos(root, ["open_drawer"], episodes=3, image_size=16, views=2)  # 2 training + 1 validation demo
    return root


def _lease_module():
    spec = importlib.util.spec_from_file_location("gpu_lease", ROOT / "bench" / "gpu_lease.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_language_features_equal_the_live_encoder_and_refuse_a_mismatch(encoder, tmp_path):
    from mgwarp.models.language import LanguageFeatures, make_frozen_language, make_language_encoder, write_language_features

    texts = ["open the top drawer", "slide the block 2", "open drawer 0"]
    path = write_language_features(tmp_path / "f.safetensors", make_language_encoder(encoder, 77), encoder, texts + texts[:1])
    feats = make_frozen_language(encoder, 77, str(path))
    live = make_language_encoder(encoder, 77)  # a fresh encoder: nothing cached from the writer
    assert isinstance(feats, LanguageFeatures) and feats.dim == live.dim == 16 and feats.instructions == sorted(texts)
    assert torch.equal(feats.encode(texts), live.encode(texts)) and feats.encode(texts).dtype == torch.float32
    with pytest.raises(ValueError, match=r"^model.language_features: .* lacks the instruction 'push the button'"):
        feats.encode(["push the button"])
    with pytest.raises(ValueError, match=r"written for encoder .* with 77 tokens, but the run uses .*language_tokens=20"):
        LanguageFeatures(path, encoder, 20)
    with pytest.raises(ValueError, match=r"but the run uses model.language_encoder='all-minilm-l6-v2'"):
        LanguageFeatures(path, "all-minilm-l6-v2", 77)
    bad = bytearray(path.read_bytes())
    bad[-3] ^= 0x55  # one feature byte
    (tmp_path / "bad.safetensors").write_bytes(bytes(bad))
    with pytest.raises(ValueError, match="checksum mismatch") as e:
        LanguageFeatures(tmp_path / "bad.safetensors", encoder, 77)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="not a language-features file"):
        (tmp_path / "junk.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}      ")
        LanguageFeatures(tmp_path / "junk.safetensors", encoder, 77)
    # the encoder's files changed since the features were computed (the check runs where the encoder is present)
    cfg = Path(encoder[3:]) / "tokenizer_config.json"
    original = cfg.read_text()
    try:
        cfg.write_text(original.replace("}", ', "note": "edited"}', 1))
        with pytest.raises(ValueError, match="computed with other files of"):
            LanguageFeatures(path, encoder, 77)
    finally:
        cfg.write_text(original)


def test_training_with_features_and_torch_kernels_imports_no_warp_newton_or_transformers(encoder, demos, tmp_path):
    """mg train's import path under MGWARP_KERNELS=torch with model.language_features: a training step runs, and neither
    Warp, Newton, MuJoCo nor transformers is imported (the device's image has none of the first three)."""
    lease = _lease_module()
    sys.path.insert(0, str(ROOT / "bench"))
    import language_features

    feats = tmp_path / "f.safetensors"
    ov = TINY + [f"data.root={demos}", f"run_root={tmp_path / 'runs'}", f"model.language_encoder={encoder}"]
    assert language_features.main(["--out", str(feats), "quick", *ov]) == 0
    code = (
        "import json, sys\n"
        "import mgwarp.cli.app, mgwarp.cli.train\n"
        "from mgwarp.config import load_experiment\n"
        "from mgwarp.kernels import BACKEND\n"
        "from mgwarp.training.trainer import Trainer\n"
        f"exp = load_experiment('quick', {ov + [f'model.language_features={feats}', 'train.steps=1']!r})\n"
        f"s = Trainer(exp, {str(tmp_path / 'run')!r}).run()\n"
        "try:\n    import mgwarp.splatting\n    render = 'imported'\nexcept ImportError as e:\n    render = str(e)\n"
        "print(json.dumps({'backend': BACKEND, 'step': s['step'], 'render': render,"
        " 'mods': [m for m in ('warp', 'newton', 'mujoco', 'transformers') if m in sys.modules]}))\n"
    )
    (tmp_path / "run").mkdir()
    env = dict(os.environ, MGWARP_KERNELS="torch", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["backend"] == "torch" and got["step"] == 1 and got["mods"] == [], got
    assert "Gaussian splatting" in got["render"] and "needs Warp" in got["render"], got
    assert lease.checkpoint_step(tmp_path / "run" / "checkpoints" / "last.safetensors") == 1
    # and a Gaussian loss under the torch kernels is one clear line before any step
    r = subprocess.run(
        [sys.executable, "-c", code.replace("'train.steps=1'", "'train.steps=1', 'loss.geo=0.01'")],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode != 0 and "the Gaussian losses render with Warp's splatting kernels" in r.stderr


def test_torch_kernels_give_the_warp_losses(encoder, demos, tmp_path, monkeypatch):
    """Three training steps (augmentation on) through the Warp kernels and through their torch references from the same
    initialisation: voxel grids and losses agree to float32 rounding (measured on the CPU: identical)."""
    pytest.importorskip("warp")
    import mgwarp.kernels.lifting as lifting
    import mgwarp.kernels.voxelize as voxelize
    from mgwarp.data.dataset import StepSampler, make_loader
    from mgwarp.training.trainer import Trainer

    if not lifting.USE_WARP:
        pytest.skip("the kernels run on torch in this process (MGWARP_KERNELS=torch)")
    exp = load_experiment(
        "quick",
        TINY + [f"data.root={demos}", f"run_root={tmp_path}", f"model.language_encoder={encoder}", "train.augment.enabled=true"],
    )

    def steps(torch_path: bool, n: int = 3):
        with monkeypatch.context() as m:
            if torch_path:
                m.setattr(lifting, "USE_WARP", False)
                m.setattr(voxelize, "USE_WARP", False)
            tr = Trainer(exp, tmp_path / f"run_{torch_path}")
            it = iter(make_loader(tr.dataset, StepSampler(tr.dataset, 2, exp.train.seed, 0, n, 0, 1), 0))
            out = []
            for s in range(n):
                terms = tr.train_step(next(it), s)
                out.append((float(terms["loss"]), tr._last[0]["voxels"].clone(), tr._last[0]["points"].clone()))
            return out, {k: v.clone() for k, v in tr.model.state_dict().items()}

    (wa, wsd), (ta, tsd) = steps(False), steps(True)
    for (lw, vw, pw), (lt, vt, pt) in zip(wa, ta):
        torch.testing.assert_close(pt, pw, rtol=0, atol=1e-6)
        assert (vt[:, 9] != vw[:, 9]).sum() == 0  # the same occupied voxels
        torch.testing.assert_close(vt, vw, rtol=0, atol=1e-6)
        assert abs(lt - lw) <= 1e-5 * max(1.0, abs(lw)), (lt, lw)
    for k in wsd:
        torch.testing.assert_close(tsd[k], wsd[k], rtol=1e-5, atol=1e-6)


def test_two_leases_dry_run_resume_and_land(encoder, demos, tmp_path, monkeypatch):
    """bench/gpu_lease.sh end to end on the CPU: stage here; two device calls (fresh machines: nothing but the carried stage
    directory survives; the torch kernels; $OUT a temp dir) of 3 and 2 steps, each landed here; the run directory ends at
    step 5 = 3 + 2 with its metrics rows and both leases' summaries, equal to the uninterrupted run's weights."""
    lease = _lease_module()
    stage = tmp_path / "stage"
    monkeypatch.setenv("LEASE_STAGE", str(stage))
    ov = TINY + [f"data.root={demos}", f"run_root={tmp_path / 'runs'}", f"model.language_encoder={encoder}"]
    assert lease.main(["stage", "quick", *ov]) == 0
    manifest = json.loads((stage / "lease.json").read_text())
    run = Path(manifest["run"])
    assert sorted(p.name for p in stage.iterdir()) == ["demos.tar.gz", "language.safetensors", "lease.json", "run"]
    assert (run / "config.yaml").is_file() and manifest["episodes_per_task"] == 3
    with pytest.raises(SystemExit, match="already holds the stage"):
        lease.main(["stage", "quick", *ov])

    def device_call(k: int, steps: int) -> Path:
        out, home = tmp_path / f"out{k}", tmp_path / f"machine{k}"  # a fresh machine per lease
        env = dict(
            os.environ,
            HOME=str(home),
            OUT=str(out),
            LEASE_STAGE=str(stage),
            LEASE_STEPS=str(steps),
            MGWARP_KERNELS="torch",
            PYTHON=sys.executable,
            OMP_NUM_THREADS="1",
        )
        r = subprocess.run(
            ["bash", "bench/gpu_lease.sh", "train", "5"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
        )
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        last = r.stdout.strip().splitlines()[-1]
        assert last.startswith("lease summary:") and "imported: no warp/newton/mujoco/transformers" in last, r.stdout[-2000:]
        assert {p.name for p in out.iterdir()} <= {
            "last.safetensors",
            "best.safetensors",
            "metrics.csv",
            "summary.json",
            "train.log",
        }
        return out

    out1 = device_call(1, 3)
    s1 = json.loads((out1 / "summary.json").read_text())
    assert (s1["start_step"], s1["end_step"], s1["last_step"], s1["kernels"]) == (0, 3, 3, "torch") and s1[
        "stopped"
    ] == "LEASE_STEPS=3"
    assert lease.main(["land", str(out1)]) == 0
    assert lease.checkpoint_step(run / "checkpoints" / "last.safetensors") == 3
    out2 = device_call(2, 2)
    s2 = json.loads((out2 / "summary.json").read_text())
    assert (s2["start_step"], s2["end_step"]) == (3, 5)
    assert (out2 / "best.safetensors").is_file()  # the validation pass at step 4 scored a best
    assert lease.main(["land", str(out2)]) == 0
    with pytest.raises(SystemExit, match="older than the run's step"):
        lease.main(["land", str(out1)])
    assert lease.checkpoint_step(run / "checkpoints" / "last.safetensors") == 5
    assert lease.checkpoint_step(stage / "back" / "last.safetensors") == 5
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows if r["loss"]] == [1, 2, 3, 4, 5]
    assert [json.loads(x)["end_step"] for x in (run / "leases.jsonl").read_text().splitlines()] == [3, 5]
    assert lease.main(["status"]) == 0

    # a call ended by SIGTERM (what a limit may send): the trainer finishes its step, the checkpoint reaches $OUT
    out3 = tmp_path / "out3"
    env = dict(
        os.environ,
        HOME=str(tmp_path / "machine3"),
        OUT=str(out3),
        LEASE_STAGE=str(stage),
        MGWARP_KERNELS="torch",
        LEASE_OVERRIDES="train.steps=1000000",
        OMP_NUM_THREADS="1",
    )
    p = subprocess.Popen(
        [sys.executable, str(ROOT / "bench" / "gpu_lease.py"), "train", "5"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    for line in p.stdout:
        if line.startswith("lease: run "):
            break
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    tail = p.communicate(timeout=120)[0]
    assert p.returncode == 0, tail[-2000:]
    s3 = json.loads((out3 / "summary.json").read_text())
    assert s3["stopped"] == "signal SIGTERM" and s3["start_step"] == 5 and s3["last_step"] == s3["end_step"] > 5, s3

    # the uninterrupted run of the same experiment, here, through the torch kernels: the same weights
    from mgwarp.checkpoint import read_checkpoint
    from mgwarp.training.trainer import Trainer
    import mgwarp.kernels.lifting as lifting
    import mgwarp.kernels.voxelize as voxelize

    monkeypatch.setattr(lifting, "USE_WARP", False)
    monkeypatch.setattr(voxelize, "USE_WARP", False)
    exp = load_experiment(run / "config.yaml", [f"model.language_features={stage / 'language.safetensors'}", "train.steps=8"])
    (tmp_path / "straight").mkdir()
    tr = Trainer(exp, tmp_path / "straight")
    tr.run(lambda t, step: setattr(t, "_stop", step >= 5))
    mine, _ = read_checkpoint(tmp_path / "straight" / "checkpoints" / "last.safetensors")
    landed, _ = read_checkpoint(run / "checkpoints" / "last.safetensors")
    for k in mine:
        if k.startswith("model."):
            assert torch.equal(mine[k], landed[k]), k
