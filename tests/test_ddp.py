"""Multi-process training (DDP, issue #8) on CPU with gloo and 2 processes under torchrun.

One torchrun launch of this file (``__main__`` below) runs three DDP jobs in the same 2 worker processes; pytest compares what
they write with one-process runs of the same effective batch (per-process batch 1 x 2 ranks vs batch 2 in one process):

- A: a fresh DDP run across the L_dyna warm-up boundary (``find_unused_parameters`` on): ranks hold identical parameters (and
  buffers but BatchNorm's running statistics, per rank on CPU) after steps 3 and 6; loss per step and final weights match the one-process run within a tolerance (see
  ``LOSS_RTOL``) that is far below the spread between the two ranks' own losses (so a wrong shard would fail);
- B: DDP resumed from a one-process checkpoint after the warm-up (``find_unused_parameters`` off: every parameter must get a
  gradient, DDP raises otherwise);
- C: DDP resumed from A's own step-3 checkpoint: bit-equal to A (CPU, gloo);
then a one-process run resumed from A's DDP checkpoint. The demos have supervision views on even frames only, so some samples
have no current (or next) view and the global masked render means are exercised.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mgwarp.config import load_experiment
from mgwarp.data.store import find_episodes
from mgwarp.data.dataset import DemoDataset, StepSampler, collate

TASKS = ["open_drawer", "slide_block"]
TINY = [
    "model.voxel_size=10",
    "model.patch_size=5",
    "model.encoder_channels=[4,4]",
    "model.feature_dim=8",
    "model.num_latents=8",
    "model.latent_dim=16",
    "model.self_attention_layers=1",
    "model.attention_heads=1",
    "model.regressor_width=16",
    "model.regressor_blocks=1",
    "data.image_size=16",
    "data.supervision_views=3",
    "data.train_episodes=1",
    "data.val_episodes=0",
    "train.workers=0",
    "tasks=[open_drawer,slide_block]",
]
COMMON = [
    "train.steps=6",
    "train.log_every=1",
    "train.checkpoint_every=3",
    "train.preview_every=3",
    "train.dyna_warmup=2",
    "loss.geo=0.5",
    "loss.sem=0.1",
    "loss.dyna=0.5",
    "model.dropout=0.0",
    "optim.warmup_steps=2",
    "train.keep_checkpoints=5",
    "train.augment.enabled=true",
]
# Per-rank BatchNorm statistics (torch's SyncBatchNorm is CUDA-only) are the one difference from the one-process run (step 0
# starts from identical weights, so its gap is BatchNorm alone). Measured on these fixture scenes: total loss within 0.2 %,
# render terms within 0.3 %, while the two ranks' own render terms differ by tens of percent (different samples and views;
# a wrong shard, or per-rank instead of global masked means, would miss by a factor up to 2).
LOSS_RTOL = 0.01
RENDER_RTOL = 0.01
# LAMB's normalised updates turn the small BatchNorm-caused gradient differences into comparable weight differences: measured
# ||A - S|| / ||S_6 - S_3|| = 0.2 after 6 steps (A: DDP, S: one process) with the old heads, 0.83-0.86 with the official-code
# encoder (two BatchNorm'd convs per scale) and heads. This bound only catches gross divergence (a wrong shard diverges more);
# the loss checks above are the fine ones, and rank identity and resume exactness are exact.
PARAM_RTOL = 1.2


def write_demos(root: Path) -> None:
    """Fixture episodes with supervision views on even frames only (some samples lack a current or a next view)."""
    from mgwarp.data.episode import write_episode
    from mgwarp.data.fixture import make_episode

    for t in TASKS:
        ep = make_episode(t, 0, image_size=16)
        keep = np.arange(0, len(ep.view_frames), 2)
        ep = dataclasses.replace(ep, view_frames=ep.view_frames[keep], view_rgb=ep.view_rgb[keep], view_depth=ep.view_depth[keep])
        write_episode(root / "train" / t / "episode_0000.h5", ep)


def experiment(demos: Path, runs: Path, *extra: str):
    return load_experiment("quick", TINY + COMMON + [f"data.root={demos}", f"run_root={runs}", *extra])


def _state(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return {k: v for k, v in load_file(str(path)).items() if k.startswith("model.")}


def _rows(run: Path) -> list[dict]:
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def _copy_run_at(src: Path, dst: Path, step: int) -> Path:
    """A run directory whose last checkpoint is ``src``'s step ``step`` (what an interrupted run leaves)."""
    (dst / "checkpoints").mkdir(parents=True)
    for name in ("config.yaml", "metrics.csv"):
        shutil.copy(src / name, dst / name)
    ck = src / "checkpoints" / f"step_{step:07d}.safetensors"
    shutil.copy(ck, dst / "checkpoints" / ck.name)
    shutil.copy(ck, dst / "checkpoints" / "last.safetensors")
    return dst


# ------------------------------------------------------------------------------------------------------ no processes needed
def test_sampler_gives_each_rank_its_slice_of_the_global_batch(tmp_path):
    write_demos(tmp_path)
    ds = DemoDataset(find_episodes(tmp_path, "train", TASKS, 1), 10, 25, 16)
    one = StepSampler(ds, 4, seed=3, start=0, stop=6)
    ranks = [StepSampler(ds, 2, seed=3, start=0, stop=6, rank=r, world_size=2) for r in range(2)]
    for s, (b0, b1, full) in enumerate(zip(*ranks, one)):
        assert b0 + b1 == full and len(b0) == 2  # the global batch is the one-process batch of the effective size
        assert ranks[1].global_batch(s) == full and ranks[1].batch(s) == full[2:]
    assert list(StepSampler(ds, 2, 3, 0, 6)) == [b[:2] for b in one]  # world size 1: the batch as before
    with pytest.raises(ValueError, match="rank"):
        StepSampler(ds, 2, 3, 0, 6, rank=2, world_size=2)
    assert ds.action(full[0][0]).shape == (9,)


def test_rank_slices_get_the_augmentation_of_the_global_batch(tmp_path):
    """prepare_batch on rank 1's slice (replaying rank 0's draws) equals the second half of the one-process global batch."""
    from mgwarp.training.batch import FrozenEncoders, prepare_batch

    write_demos(tmp_path)
    exp = experiment(tmp_path, tmp_path / "runs", "loss.sem=0", "train.augment.translation=0.2")
    ds = DemoDataset(find_episodes(tmp_path, "train", TASKS, 1), exp.data.sample_every, exp.eval.max_steps, 16)
    frozen = FrozenEncoders(exp, torch.device("cpu"))
    w = {"geo": 0.5, "sem": 0.0, "dyna": 0.5}
    moved = 0
    for step in range(3):
        items = StepSampler(ds, 4, exp.train.seed, 0, 3).global_batch(step)
        g_in, g_lab, _ = prepare_batch(collate([ds[i] for i in items]), exp, step, frozen, "cpu", w)
        skip = [ds.action(i[0]) for i in items[:2]]
        r_in, r_lab, _ = prepare_batch(collate([ds[i] for i in items[2:]]), exp, step, frozen, "cpu", w, skip_actions=skip)
        n_in, _, _ = prepare_batch(collate([ds[i] for i in items[2:]]), exp, step, frozen, "cpu", w)  # without the replay
        assert torch.allclose(r_in["points"], g_in["points"][2:], atol=1e-6) and torch.equal(r_in["action"], g_in["action"][2:])
        assert torch.equal(r_lab["trans"], g_lab["trans"][2:])
        moved += not torch.allclose(n_in["action"], g_in["action"][2:])
    assert moved > 0  # the replay matters: without it the slice draws rank 0's transforms


def test_gpus_option_errors_exit_2(tmp_path):
    from mgwarp.cli.app import app

    r = CliRunner().invoke(app, ["train", "quick", f"run_root={tmp_path}", "--gpus", "0"])
    assert r.exit_code == 2 and "--gpus" in r.stderr and "at least 1" in r.stderr
    if torch.cuda.device_count() < 2:
        r = CliRunner().invoke(app, ["train", "quick", "device=cuda", f"run_root={tmp_path}", "--gpus", "2"])
        assert r.exit_code == 2 and "--gpus" in r.stderr, r.stderr
    assert not (tmp_path / "quick").exists()


# ------------------------------------------------------------------------------------------------------ 2 processes
def _torchrun(args: list[str], timeout: int = 300) -> subprocess.CompletedProcess:
    env = dict(
        os.environ,
        OMP_NUM_THREADS="1",
        PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")]),
    )
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", *args]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-8000:]
    return r


@pytest.fixture(scope="module")
def ddp_runs(tmp_path_factory):
    """The one-process reference S (batch 2) and the three DDP jobs (batch 1 x 2 ranks) of one torchrun launch."""
    from mgwarp.runs import create_run_dir_at
    from mgwarp.training.trainer import Trainer

    tmp = tmp_path_factory.mktemp("ddp")
    demos = tmp / "demos"
    write_demos(demos)
    single = experiment(demos, tmp / "runs", "train.batch_size=2")
    S = create_run_dir_at(tmp / "S", single, ["test"])
    tr = Trainer(single, S)
    assert tr.run()["status"] == "finished"
    B = _copy_run_at(S, tmp / "B", 3)  # DDP resumes a one-process checkpoint
    _torchrun([__file__, str(demos), str(tmp)])
    return {"tmp": tmp, "demos": demos, "S": S, "B": B, "A": tmp / "A", "C": tmp / "C"}


def _params(path: Path) -> dict[str, torch.Tensor]:
    return {k: v for k, v in _state(path).items() if v.is_floating_point() and "running_" not in k}


def _rel(a: dict, b: dict, a0: dict, b0: dict | None = None) -> float:
    """||a - b|| / ||b - b0||: how far apart two runs end, relative to how far the reference moved."""
    num = sum(float((a[k] - b[k]).norm() ** 2) for k in b) ** 0.5
    return num / sum(float((b[k] - a0[k]).norm() ** 2) for k in b) ** 0.5


def test_ddp_ranks_stay_identical_and_match_one_process(ddp_runs):
    tmp, S, A = ddp_runs["tmp"], ddp_runs["S"], ddp_runs["A"]
    info = json.loads((tmp / "jobs.json").read_text())
    assert info["A"]["find_unused"] is True and info["B"]["find_unused"] is False  # only the warm-up needs it
    # identical replicas: every parameter and buffer, after steps 3 and 6 of A, after B and C
    for job, steps in (("A", (3, 6)), ("B", (6,)), ("C", (6,))):
        for step in steps:
            r0, r1 = (_state(tmp / f"{job}_rank{r}_step{step}.safetensors") for r in range(2))
            assert r0.keys() == r1.keys()
            for k in r0:  # BatchNorm running statistics are each rank's own until DDP broadcasts rank 0's at the next forward
                assert "running_" in k or torch.equal(r0[k], r1[k]), (job, step, k)
            assert any("running_" in k and not torch.equal(r0[k], r1[k]) for k in r0)  # per-rank statistics on CPU (no SyncBN)
    # only rank 0 wrote: one metrics.csv with one row per step, checkpoints, previews
    assert [r["step"] for r in _rows(A)] == [str(i) for i in range(1, 7)]
    assert sorted(p.name for p in (A / "checkpoints").glob("step_*")) == ["step_0000003.safetensors", "step_0000006.safetensors"]
    assert [p.name for p in (A / "previews").iterdir()] == ["step_0000006.png"]  # rank 0's step-3 sample has no next view
    # logged terms = mean of the ranks' terms; they match the one-process run's global-batch terms
    rows_A, rows_S = _rows(A), _rows(S)
    assert rows_A[0]["dyna"] == "" and rows_A[2]["dyna"] != ""  # L_dyna joins after the warm-up, under DDP too
    spreads = []
    for key, rtol in (("loss", LOSS_RTOL), ("act", LOSS_RTOL), ("geo", RENDER_RTOL), ("sem", RENDER_RTOL), ("dyna", RENDER_RTOL)):
        steps = [i for i, r in enumerate(rows_S) if r[key] != ""]
        logged = np.array([float(rows_A[i][key]) for i in steps])
        ref = np.array([float(rows_S[i][key]) for i in steps])
        ranks = np.array([[info["A"]["terms"][r][i][key] for i in steps] for r in range(2)])
        assert np.allclose(logged, ranks.mean(0), rtol=1e-5), key
        assert np.allclose(logged, ref, rtol=rtol), (key, logged, ref)
        if key in ("geo", "sem", "dyna"):
            spreads.append(np.mean(np.abs(ranks[0] - ranks[1]) / np.maximum(ref, 1e-6)))
    assert min(spreads) > 10 * RENDER_RTOL, spreads  # the ranks' own terms are far apart: the comparison can fail
    s3, s6 = _params(S / "checkpoints" / "step_0000003.safetensors"), _params(S / "checkpoints" / "last.safetensors")
    a6 = _params(A / "checkpoints" / "last.safetensors")
    assert _rel(a6, s6, s3) < PARAM_RTOL
    # B: DDP from the one-process step-3 checkpoint ends near S (3 steps from the same weights)
    assert _rel(_params(ddp_runs["B"] / "checkpoints" / "last.safetensors"), s6, s3) < PARAM_RTOL


def test_ddp_resume_is_exact_and_one_process_resumes_a_ddp_checkpoint(ddp_runs):
    from mgwarp.checkpoint import load_checkpoint
    from mgwarp.training.trainer import Trainer

    A, C, S = ddp_runs["A"], ddp_runs["C"], ddp_runs["S"]
    a, c = _state(A / "checkpoints" / "last.safetensors"), _state(C / "checkpoints" / "last.safetensors")
    for k in a:
        assert torch.equal(a[k], c[k]), k  # DDP interrupted at 3 and resumed == uninterrupted DDP, bit for bit
    ra, rc = _rows(A), _rows(C)
    assert [r["step"] for r in rc] == [str(i) for i in range(1, 7)]
    assert all(x[k] == y[k] for x, y in zip(ra, rc) for k in ("loss", "act", "geo", "sem", "dyna", "lr"))
    # one process continues A's DDP step-3 checkpoint
    exp = load_experiment(A / "config.yaml", ["train.batch_size=2"])
    D = _copy_run_at(A, ddp_runs["tmp"] / "D", 3)
    tr = Trainer(exp, D, resume=True)
    assert tr.step == 3 and not tr.dist.enabled and tr.net is tr.model
    a3 = _state(A / "checkpoints" / "step_0000003.safetensors")
    for k, v in tr.model.state_dict().items():
        assert torch.equal(v, a3[f"model.{k}"]), k
    assert tr.run()["status"] == "finished" and tr.step == 6
    s3, s6 = _params(S / "checkpoints" / "step_0000003.safetensors"), _params(S / "checkpoints" / "last.safetensors")
    d = {f"model.{k}": v for k, v in tr.model.state_dict().items()}
    assert _rel(d, s6, s3) < PARAM_RTOL  # batch 2 in one process from A's weights: near the one-process run
    net = torch.nn.Linear(2, 2)
    with pytest.raises(ValueError, match="does not match"):
        load_checkpoint(A / "checkpoints" / "last.safetensors", net)


def test_mg_train_gpus_2_launches_torchrun(tmp_path):
    """`mg train --gpus 2` on CPU: torchrun, gloo, one run directory made by rank 0, then --resume under 2 processes."""
    write_demos(tmp_path / "demos")
    runs = tmp_path / "runs"
    ov = TINY + [
        f"data.root={tmp_path / 'demos'}",
        f"run_root={runs}",
        "train.steps=2",
        "train.log_every=1",
        "train.checkpoint_every=2",
        "train.preview_every=100",
        "loss.sem=0",
        "train.batch_size=1",
        "device=cpu",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run(
        [sys.executable, "-m", "mgwarp.cli", "train", "quick", *ov, "--gpus", "2"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-6000:]
    made = list((runs / "quick").iterdir())
    assert len(made) == 1, made  # rank 1 used rank 0's directory
    run = made[0]
    assert "2 processes (DDP, gloo)" in r.stderr and "finished 2 steps" in r.stdout
    assert [x["step"] for x in _rows(run)] == ["1", "2"] and (run / "checkpoints" / "step_0000002.safetensors").is_file()
    r = subprocess.run(
        [sys.executable, "-m", "mgwarp.cli", "train", "quick", "train.steps=3", "--resume", str(run), "--gpus", "2"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-6000:]
    assert [x["step"] for x in _rows(run)] == ["1", "2", "3"] and len(list((runs / "quick").iterdir())) == 1


# ------------------------------------------------------------------------------------------------------ the torchrun workers
def _worker(demos: Path, tmp: Path) -> None:
    """Each rank: jobs A (fresh), B (resume the one-process checkpoint), C (resume A at step 3); writes per-rank states."""
    from mgwarp.runs import create_run_dir_at
    from mgwarp.training import distributed
    from safetensors.torch import save_file

    from mgwarp.training.trainer import Trainer

    torch.set_num_threads(1)
    info, dev = distributed.setup("cpu")
    rank = info.rank
    exp = experiment(demos, tmp / "runs", "train.batch_size=1")
    out: dict = {}

    def job(name: str, run: Path, resume: bool) -> None:
        tr = Trainer(exp, run, resume=resume)
        terms = []
        step_fn = tr.train_step
        tr.train_step = lambda b, s: (lambda t: (terms.append({k: float(v) for k, v in t.items()}), t)[1])(step_fn(b, s))

        def hook(trainer, step):
            if step % 3 == 0:  # each rank's own replica (rank 0 also writes the run's checkpoint)
                sd = {f"model.{k}": v.detach().clone().contiguous() for k, v in trainer.model.state_dict().items()}
                save_file(sd, str(tmp / f"{name}_rank{rank}_step{step}.safetensors"))

        assert tr.run(hook)["status"] == "finished"
        (tmp / f"{name}_rank{rank}_terms.json").write_text(json.dumps(terms))
        distributed.barrier(info)
        out[name] = {
            "find_unused": tr.find_unused,
            "terms": [json.loads((tmp / f"{name}_rank{r}_terms.json").read_text()) for r in range(2)],
        }

    made = str(create_run_dir_at(tmp / "A", exp, ["test"])) if info.is_main else None
    job("A", Path(distributed.broadcast_str(made, info, dev)), False)
    job("B", tmp / "B", True)
    if info.is_main:
        _copy_run_at(tmp / "A", tmp / "C", 3)
    distributed.barrier(info)
    job("C", tmp / "C", True)
    if info.is_main:
        (tmp / "jobs.json").write_text(json.dumps(out))
    distributed.cleanup()


if __name__ == "__main__":
    _worker(Path(sys.argv[1]), Path(sys.argv[2]))
