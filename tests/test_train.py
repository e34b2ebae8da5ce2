"""Dataset construction, schedule, checkpoints, a short overfit, resume determinism and an interrupted + resumed run."""

from __future__ import annotations

import csv
import os
import signal

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mgwarp.config import load_experiment
from mgwarp.data.store import find_episodes
from mgwarp.data.dataset import DemoDataset, StepSampler, build_samples
from mgwarp.observation import proprioception
from mgwarp.data.episode import read_episode
from mgwarp.data.fixture import write_fixture_demos
from mgwarp.runs import create_run_dir
from tiny import TINY_MODEL

TASKS = ["open_drawer", "slide_block"]
TINY = TINY_MODEL + [
    "data.image_size=16",
    "data.supervision_views=3",
    "data.train_episodes=1",
    "train.workers=0",
    "train.batch_size=2",
    "tasks=[open_drawer,slide_block]",
]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    write_fixture_demos(root, TASKS, episodes=1, image_size=16)
    return root


def exp_for(demos, tmp_path, *extra):
    return load_experiment("quick", TINY + [f"data.root={demos}", f"run_root={tmp_path / 'runs'}", *extra])


def test_sample_construction_official_walk():
    # keyframes 12, 25, 39 in a 40-frame demo; starts 0, 10, 20, 30
    s = build_samples(np.array([12, 25, 39]), 40, 10)
    assert s[:3] == [(0, 0, 12, 0), (12, 1, 25, 1), (25, 2, 38, 2)]  # the last keyframe's next obs is the frame before it
    assert s[3:6] == [(10, 0, 12, 0), (12, 1, 25, 1), (25, 2, 38, 2)]
    assert s[6:] == [(20, 1, 25, 0), (25, 2, 38, 1), (30, 2, 38, 0)]
    p = proprioception(1.0, [0.05, -0.01], 0, 25)
    assert np.allclose(p, [1.0, 0.04, 0.0, 1.0]) and np.isclose(proprioception(0.0, [0, 0], 24, 25)[3], -1.0)


def test_dataset_items_and_sampler(demos):
    ds = DemoDataset(find_episodes(demos, "train", TASKS, 1), 10, 25, 16)
    assert len(ds.task_samples) == 2 and len(ds) == sum(len(t) for t in ds.task_samples)
    s = StepSampler(ds, 2, seed=0, start=0, stop=5)
    batches = list(s)
    assert len(batches) == 5 and batches == list(StepSampler(ds, 2, 0, 0, 5))  # deterministic per step
    assert batches[3] == StepSampler(ds, 2, 0, 3, 5).batch(3)  # ... and independent of where iteration started
    it = ds[batches[0][0]]
    assert it["front_rgb"].shape == (16, 16, 3) and it["front_rgb"].dtype == np.uint8 and it["front_depth"].max() > 0.5
    assert it["cur_rgb"].shape == (16, 16, 3) and bool(it["has_cur"]) and it["action"].shape == (9,)
    assert it["proprio"].shape == (4,) and isinstance(it["instruction"], str)
    ref = ds.samples[batches[0][0][0]]
    assert np.allclose(it["action"][:3], read_episode(ds.files[ref.episode]).actions[ref.keyframe][:3])
    # the views drawn are the files' (write_fixture_demos records 3 per frame), whatever data.supervision_views says
    drawn = {v for b in list(StepSampler(ds, 2, 0, 0, 200)) for _, vc, vn in b for v in (vc, vn)}
    assert drawn == {0, 1, 2} and all(ds.views_of(i) == 3 for i in range(len(ds)))
    with pytest.raises(IndexError, match="has 3 views"):
        ds[(0, 3, 0)]


def test_missing_demos_run_the_demo_stage_then_say_how_to_make_them(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="mg generate-demos"):
        find_episodes(tmp_path, "train", TASKS, 2)
    import mgwarp.tasks.demos.record as demos_lib
    from mgwarp.cli.app import app

    calls = []

    def fake_generate(
        tasks, episodes, split, root, base_seed, *args, **kw
    ):  # stands in for the Newton demo stage; writes nothing
        calls.append({"tasks": tasks, "episodes": episodes, "split": split, "root": root, "seed": base_seed})
        return []

    monkeypatch.setattr(demos_lib, "generate", fake_generate)
    r = CliRunner().invoke(app, ["train", "quick", f"data.root={tmp_path}", f"run_root={tmp_path / 'runs'}"])
    assert len(calls) == 1 and calls[0]["split"] == "train" and calls[0]["tasks"] == ["open_drawer", "slide_block"]
    assert (
        calls[0]["episodes"] == 3 and str(calls[0]["root"]) == str(tmp_path) and calls[0]["seed"] == 0
    )  # 2 training + 1 validation
    assert r.exit_code == 2 and "demos missing" in r.stderr and "generate-demos" in r.stderr
    assert not (tmp_path / "runs").exists()  # no run directory for a run that never started


def test_lr_schedule():
    from mgwarp.schema import OptimConfig
    from mgwarp.training.optim import lr_factor, make_optimizer, make_scheduler

    assert lr_factor(0, 100, 10, "cosine") == pytest.approx(0.1) and lr_factor(9, 100, 10, "cosine") == pytest.approx(1.0)
    assert lr_factor(55, 100, 10, "cosine") == pytest.approx(0.5) and lr_factor(100, 100, 10, "cosine") == pytest.approx(0.0)
    assert lr_factor(50, 100, 10, "constant") == 1.0
    p = torch.nn.Parameter(torch.zeros(3))
    opt = make_optimizer([p], OptimConfig())
    assert type(opt).__name__ == "Lamb" and opt.defaults["lr"] == 5e-4 and opt.defaults["weight_decay"] == 1e-6
    sch = make_scheduler(opt, OptimConfig(warmup_steps=4), 20)
    assert opt.param_groups[0]["lr"] == pytest.approx(5e-4 / 4)
    with pytest.raises(ValueError, match="optim.betas: expected a list of 2 numbers"):  # refused at load, before any work
        load_experiment("quick", ["optim.betas=[0.9]"])
    del sch


def test_lamb_matches_torch_optimizer():
    """mgwarp's sync-free Lamb against torch_optimizer.Lamb (ManiGaussian's): same trajectory, including a zero parameter
    (trust ratio 1), a parameter without a gradient (untouched), a weight norm over the clamp, and a state_dict round trip."""
    torch_optimizer = pytest.importorskip("torch_optimizer")
    from mgwarp.training.optim import Lamb

    def problem():
        g = torch.Generator().manual_seed(3)
        ps = [
            torch.nn.Parameter(torch.randn(5, 4, generator=g)),
            torch.nn.Parameter(torch.zeros(4)),
            torch.nn.Parameter(torch.randn(3, generator=g) * 40.0),
            torch.nn.Parameter(torch.randn(2, generator=g)),
        ]
        return ps

    def loss(ps, x):
        return ((x @ ps[0] + ps[1]).tanh().sum(0) * ps[2][:1]).square().sum() + ps[2].square().sum() * 1e-3

    ref, ours = problem(), problem()
    o_ref = torch_optimizer.Lamb(ref, lr=1e-2, weight_decay=1e-2)
    o_ours = Lamb(ours, lr=1e-2, weight_decay=1e-2)
    g = torch.Generator().manual_seed(4)
    for i in range(30):
        x = torch.randn(6, 5, generator=g)
        for ps, o in ((ref, o_ref), (ours, o_ours)):
            o.zero_grad(set_to_none=True)
            loss(ps, x).backward()  # ps[3] gets no gradient
            o.step()
        if i == 10:  # state round trip mid-run: the continuation is unchanged
            sd = o_ours.state_dict()
            o_ours = Lamb(ours, lr=1e-2, weight_decay=1e-2)
            o_ours.load_state_dict(sd)
    for a, b in zip(ref, ours):
        torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-7)
    assert torch.equal(ours[3], problem()[3])  # no gradient: never moved
    assert not torch.equal(ours[1], problem()[1])  # zero at the start: moved (trust ratio 1)
    with pytest.raises(ValueError, match="lr"):
        Lamb(ours, lr=0)


def test_checkpoint_round_trip_and_keep(demos, tmp_path):
    from mgwarp.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
    from mgwarp.training.optim import make_optimizer, make_scheduler

    exp = exp_for(demos, tmp_path)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    opt = make_optimizer(net.parameters(), exp.optim)
    sch = make_scheduler(opt, exp.optim, 10)
    for _ in range(3):
        net(torch.randn(5, 3)).square().sum().backward()
        opt.step()
        sch.step()
    for step in (1, 2, 3, 4):
        save_checkpoint(tmp_path, step, net, opt, sch, keep=2)
    files = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert files == ["last.safetensors", "step_0000003.safetensors", "step_0000004.safetensors"]  # no temporary leftovers
    rng_before = torch.get_rng_state()
    torch.rand(10)
    net2 = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    opt2 = make_optimizer(net2.parameters(), exp.optim)
    sch2 = make_scheduler(opt2, exp.optim, 10)
    assert load_checkpoint(tmp_path / "checkpoints" / "last.safetensors", net2, opt2, sch2) == 4
    assert torch.equal(torch.get_rng_state(), rng_before)
    for a, b in zip(net.state_dict().values(), net2.state_dict().values()):
        assert torch.equal(a, b)
    assert sch2.last_epoch == sch.last_epoch and opt2.state_dict()["state"][0]["step"] == opt.state_dict()["state"][0]["step"]
    assert torch.equal(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    with pytest.raises(ValueError, match="does not match the model"):
        load_checkpoint(tmp_path / "checkpoints" / "last.safetensors", torch.nn.Linear(2, 2))
    (tmp_path / "x.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}      ")
    with pytest.raises(ValueError, match="expected an mgwarp checkpoint"):
        read_checkpoint(tmp_path / "x.safetensors")


def _rows(run):
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_short_overfit_drives_action_and_geometry_losses_down(demos, tmp_path):
    from mgwarp.training.trainer import Trainer

    exp = exp_for(
        demos,
        tmp_path,
        "train.steps=100",
        "optim.lr=3e-3",
        "optim.schedule=constant",
        "train.augment.enabled=false",
        "loss.geo=1.0",
        "loss.sem=0.0",
        "loss.dyna=0.0",
        "train.log_every=1",
        "train.checkpoint_every=1000",
        "train.preview_every=1000",
    )
    run = create_run_dir(exp, ["test"])
    tr = Trainer(exp, run)
    assert tr.run()["status"] == "finished"
    rows = _rows(run)
    act = np.array([float(r["act"]) for r in rows])
    geo = np.array([float(r["geo"]) for r in rows])
    assert len(rows) == 100 and np.isfinite(act).all() and np.isfinite(geo).all()
    assert act[-5:].mean() < 0.5 * act[:5].mean(), act
    assert geo[-5:].mean() < 0.6 * geo[:5].mean(), geo


def test_non_finite_loss_stops_before_any_checkpoint(demos, tmp_path, monkeypatch):
    """The loss is read at log steps (no sync per step): a NaN at step 2 (0-based) is raised at the next read, naming step 2,
    and no checkpoint is written after it; logging every 4 steps, the run stops at step 4, before the checkpoint of step 4."""
    from mgwarp.training import trainer as tr

    real = tr.total_loss

    def poisoned(out, labels, targets, weights):
        total, terms = real(out, labels, targets, weights)
        if calls.append(1) or len(calls) == 3:
            total = total * float("nan")
            terms["loss"] = total
        return total, terms

    calls: list = []
    monkeypatch.setattr(tr, "total_loss", poisoned)
    exp = exp_for(demos, tmp_path, "train.steps=8", "train.log_every=4", "train.checkpoint_every=4", "train.preview_every=1000")
    run = create_run_dir(exp, ["test"])
    with pytest.raises(FloatingPointError, match="step 2: the loss is nan"):
        tr.Trainer(exp, run).run()
    assert len(calls) == 4 and not list((run / "checkpoints").glob("*.safetensors"))
    from mgwarp.training.logs import read_terms

    terms = read_terms([(0, {"loss": torch.tensor(1.5), "act": torch.tensor(2.0)}), (1, {"loss": torch.tensor(0.5)})])
    assert terms == [{"loss": 1.5, "act": 2.0}, {"loss": 0.5}]


def test_compiled_training_matches_eager(tmp_path):
    """train.compile=true (torch.compile of the encoder and the policy, in place): the same weights after 3 steps as eager,
    within float rounding of fused kernels, under the same parameter names (checkpoints are interchangeable)."""
    from mgwarp.training.trainer import Trainer

    write_fixture_demos(tmp_path / "d", ["open_drawer"], episodes=1, image_size=16, views=2)
    common = TINY_MODEL + [
        "data.image_size=16",
        "data.supervision_views=2",
        "data.train_episodes=1",
        "train.workers=0",
        "tasks=[open_drawer]",
        f"data.root={tmp_path / 'd'}",
        f"run_root={tmp_path / 'runs'}",
        "train.steps=3",
        "model.dropout=0.0",
        "train.preview_every=1000",
    ]
    from torch._inductor import config as inductor_config

    states = []
    for flag in ("false", "true"):
        exp = load_experiment("quick", common + [f"train.compile={flag}"])
        tr = Trainer(exp, create_run_dir(exp, ["test"]))
        # One C++ module per compiled graph instead of one per fused kernel (the same generated kernels): on a cold
        # inductor cache, as on a fresh CI machine, the compiled run takes 62 CPU-seconds instead of 118 (docs/benchmarks.md).
        with inductor_config.patch(cpp_wrapper=True):
            assert tr.run()["status"] == "finished"
        states.append(_final_state(tr))
    eager, compiled = states
    assert eager.keys() == compiled.keys()
    for k in eager:
        torch.testing.assert_close(compiled[k].float(), eager[k].float(), rtol=1e-4, atol=1e-5, msg=k)


def _final_state(tr):
    return {k: v.clone() for k, v in tr.model.state_dict().items()}


def test_preview_panels_are_captioned(demos, tmp_path):
    """previews/*.png: the three panels side by side, each under a dark strip holding its caption (light text)."""
    from PIL import Image

    from mgwarp.training.preview import PREVIEW_PANELS
    from mgwarp.training.trainer import Trainer
    from mgwarp.viz import caption

    exp = exp_for(
        demos,
        tmp_path,
        "train.steps=2",
        "train.log_every=1",
        "train.checkpoint_every=1000",
        "train.preview_every=1",
        "loss.geo=0.5",
        "loss.sem=0",
        "loss.dyna=0.5",
        "train.dyna_warmup=0",
    )
    tr = Trainer(exp, create_run_dir(exp, ["test"]))
    tr.run()
    pngs = sorted((tr.run_dir / "previews").glob("step_*.png"))
    assert pngs, "no sample of either step had a next keyframe"
    img = np.asarray(Image.open(pngs[-1]), dtype=np.float64) / 255.0
    h, pad, strip = 128, 4, caption(np.zeros((1, 8, 3)), "").shape[0] - 1
    assert len(PREVIEW_PANELS) == 3 and img.shape == (strip + h, 3 * h + 2 * pad, 3)
    for i in range(3):
        band = img[:strip, i * (h + pad) : i * (h + pad) + h]
        assert band.max() > 0.7 and (band < 0.1).mean() > 0.5, i  # some text on a mostly dark strip

    small = np.full((8, 20, 3), 0.5)
    out = caption(small, "a caption far wider than twenty pixels")
    assert out.shape == (strip + 8, 20, 3) and np.array_equal(out[strip:], small)  # cut to fit; the picture untouched


def test_interrupted_and_resumed_run_matches_uninterrupted(demos, tmp_path):
    """SIGINT after step 3 of 6: the run checkpoints and stops; --resume finishes it; weights, optimizer and logs equal a straight run."""
    from mgwarp.training.trainer import Trainer

    common = [
        "train.steps=6",
        "train.log_every=1",
        "train.checkpoint_every=4",
        "train.preview_every=3",
        "train.dyna_warmup=2",
        "loss.geo=0.5",
        "loss.sem=0.1",
        "loss.dyna=0.5",
        "model.dropout=0.1",
        "optim.warmup_steps=2",
    ]
    exp = exp_for(demos, tmp_path, *common)
    straight_dir = create_run_dir(exp, ["test"])
    straight = Trainer(exp, straight_dir)
    straight.run()

    run = create_run_dir(exp, ["test"])
    first = Trainer(exp, run)

    def interrupt(trainer, step):
        if step == 3:
            os.kill(os.getpid(), signal.SIGINT)  # what Ctrl-C sends; the trainer finishes the step, checkpoints, stops

    out = first.run(hook=interrupt)
    assert out["status"] == "interrupted" and out["step"] == 3
    assert (run / "checkpoints" / "step_0000003.safetensors").is_file()
    assert (run / "previews" / "step_0000003.png").is_file()
    del first

    from mgwarp.cli.app import app

    r = CliRunner().invoke(app, ["train", "ignored.yaml", "train.workers=1", "--resume", str(run)])  # workers change nothing
    assert r.exit_code == 0, r.output + r.stderr
    resumed = Trainer(exp, run, resume=True)
    assert resumed.step == 6
    a, b = _final_state(straight), _final_state(resumed)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k  # bit-exact on CPU
    sa, sb = straight.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    for pid in sa:
        for k, v in sa[pid].items():
            assert torch.equal(torch.as_tensor(v), torch.as_tensor(sb[pid][k])), (pid, k)
    ra, rb = _rows(straight_dir), _rows(run)
    assert [r["step"] for r in rb] == [str(i) for i in range(1, 7)]
    for x, y in zip(ra, rb):
        assert all(x[k] == y[k] for k in ("loss", "act", "geo", "sem", "dyna", "lr")), (x, y)
    assert ra[0]["dyna"] == "" and ra[2]["dyna"] != ""  # L_dyna off during the deformation warm-up


def test_time_budget_stops_checkpoints_and_ends_the_schedule(demos, tmp_path, monkeypatch):
    """train.max_minutes=1 with a clock that moves 10 s per training step: the run stops after step 6 (of 100), writes its
    checkpoint there, and the cosine schedule's horizon is the budget's end (step 6), so the last logged LR is 0."""
    import time as _time

    from mgwarp.training import trainer as tr
    from mgwarp.checkpoint import load_checkpoint

    clock = [1000.0]
    real_step = tr.Trainer.train_step

    def timed_step(self, batch, step):
        clock[0] += 10.0
        return real_step(self, batch, step)

    monkeypatch.setattr(tr.Trainer, "train_step", timed_step)
    monkeypatch.setattr(_time, "perf_counter", lambda: clock[0])
    exp = exp_for(
        demos,
        tmp_path,
        "train.steps=100",
        "train.max_minutes=1",
        "train.log_every=1",
        "optim.warmup_steps=0",
        "optim.schedule=cosine",
        "train.checkpoint_every=1000",
        "train.preview_every=1000",
    )
    run = create_run_dir(exp, ["test"])
    t = tr.Trainer(exp, run)
    summary = t.run()
    assert summary["status"].startswith("time budget") and summary["step"] == 6
    assert t.scheduler.lr_lambdas[0].total == 6
    lrs = [float(r["lr"]) for r in _rows(run) if r.get("lr")]
    assert len(lrs) == 6 and lrs[-1] == pytest.approx(0.0, abs=1e-12) and all(a > b for a, b in zip(lrs[1:], lrs[2:])), lrs
    fresh = tr.Trainer(exp, create_run_dir(exp, ["test"]))
    assert load_checkpoint(run / "checkpoints" / "last.safetensors", fresh.model, fresh.optimizer, fresh.scheduler) == 6


def test_the_deformation_warm_up_steps_with_zero_gradients_as_the_official_lamb():
    """During L_dyna's warm-up the official branch runs at lambda 0: zero gradients, so LAMB's step is its weight-decay term
    alone, normalised by the trust ratio: p <- (1 - lr) p (while |p| <= 10). zero_missing_grads gives those zeros and
    leaves computed gradients alone."""
    from mgwarp.training.optim import Lamb, zero_missing_grads

    torch.manual_seed(0)
    lin, other = torch.nn.Linear(4, 3), torch.nn.Linear(2, 2)
    before = [p.detach().clone() for p in lin.parameters()]
    other(torch.randn(1, 2)).sum().backward()
    grads = [p.grad.clone() for p in other.parameters()]
    zero_missing_grads(lin)
    zero_missing_grads(other)
    assert all(torch.equal(p.grad, torch.zeros_like(p)) for p in lin.parameters())
    assert all(torch.equal(p.grad, g) for p, g in zip(other.parameters(), grads))
    opt = Lamb(lin.parameters(), lr=1e-2, weight_decay=1e-6)
    for _ in range(3):
        opt.step()
    for p, p0 in zip(lin.parameters(), before):
        torch.testing.assert_close(p.detach(), (1 - 1e-2) ** 3 * p0)
