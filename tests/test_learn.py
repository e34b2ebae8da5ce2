"""End to end, a policy must learn: trained on two Newton demos of open_drawer, a tiny model reproduces their keyframe labels
and then opens the drawer closed-loop in those demos' own (variation, seed) episodes (``mg eval --split train``).

The test checks that labels, voxelization, the heads, decoding and execution agree: a swapped or flipped axis, an off-by-one
keyframe or a wrong quaternion order leaves the labels learnable but the decoded actions wrong, and the drawer stays shut
(a flipped voxel axis in the label planted in mgwarp/models/actions.py made it fail; see the commit that added this test).

Preconditions checked first, so a failure is the learner's: the demos' own keyframe actions, encoded to labels and decoded
back (voxel centres at this grid, nearest rotation bins), open the drawer when replayed through TaskEnv.step.

Also here: the validation pass (held-out demos, accuracies, ``best`` checkpoint) and ``mg train``'s sampling summary.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from mgwarp.config import load_experiment
from mgwarp.models.actions import ActionSpace
from mgwarp.runs import create_run_dir

TASK = "open_drawer"
DEMOS = 2
BASE_SEED = 1  # its episodes 0 and 1 are variations 0 and 2 (different drawers, different instructions)
# Grid 20^3 over a 0.6 m box around the drawers (3 cm voxels). Over the full 1 m scene box, 20^3 (5 cm voxels) is the
# coarsest grid whose decoded expert labels still open these drawers, but the policy then replays them with up to 2.5 cm
# error per axis, and a model fitted to two demos does not reproduce them from states that far off (measured: both
# episodes failed after 100 % label accuracy). The offset head (model.translation_offset) puts the replayed targets back
# inside their voxels, as configs/cpu_learn.yaml does; with the joint-target ramp's demos 500 steps left one of the 8
# translation labels unlearnt (7/8 within a voxel), and 700 learnt them all on CI's machine but, on a 2-core AMD EPYC
# (other float rounding, the same at the landed 2f76ce6), left acc_rot_x at 0.75 in eval mode; 1,000 pass there, with margin
# for other machines. 32 px front camera, no supervision views.
LEARN = [
    f"tasks=[{TASK}]",
    "device=cpu",
    f"data.seed={BASE_SEED}",
    "data.image_size=32",
    "data.supervision_views=0",
    f"data.train_episodes={DEMOS}",
    "data.val_episodes=0",
    "data.sample_every=1000",  # one walk per demo from frame 0: the keyframe samples eval meets
    "data.bounds=[-0.05,-0.25,0.6,0.55,0.35,1.2]",
    "model.voxel_size=20",
    "model.patch_size=5",
    "model.encoder_channels=[8,8]",
    "model.feature_dim=16",
    "model.num_latents=32",
    "model.latent_dim=64",
    "model.self_attention_layers=1",
    "model.attention_heads=2",
    "model.dropout=0.0",
    "model.regressor_width=16",
    "model.regressor_blocks=1",
    "model.translation_offset=true",
    "model.language_film=true",  # with the official sigma-1 init the instruction's tokens alone left one demo's drawer unread
    "loss.geo=0",
    "loss.sem=0",
    "loss.dyna=0",
    "train.augment.enabled=false",
    "optim.lr=3e-3",
    "optim.schedule=constant",
    "optim.warmup_steps=1",
    "train.batch_size=4",
    "train.workers=0",
    "train.steps=1000",
    "train.log_every=25",
    "train.checkpoint_every=1000",
    "train.preview_every=100000",
    "train.val_every=0",
    "eval.max_steps=6",
    "eval.workers=1",
]


def test_symmetric_rotation_accuracy_accepts_the_flipped_grasp():
    """acc_rot_sym: the label turned 180 degrees about the gripper's approach axis (local z) is the same grasp; its per-axis
    bins differ, so acc_rot_z calls it wrong. A 90-degree turn, or a 15-degree error, is wrong either way."""
    from mgwarp.geometry import euler_xyz_to_matrix, matrix_to_quat
    from mgwarp.models.actions import quat_to_discrete_euler
    from mgwarp.training.metrics import _bins_to_matrix, action_accuracy, symmetric_rotation_error

    rng = np.random.default_rng(3)
    bins = torch.as_tensor(rng.integers(0, 72, (20, 3)))
    ref = euler_xyz_to_matrix(np.radians(bins.numpy() * 5.0 - 180.0))
    assert np.allclose(_bins_to_matrix(bins, 72).numpy(), ref, atol=1e-12)  # the torch twin of mgwarp.geometry's
    R = euler_xyz_to_matrix(np.radians([170.0, 10.0, 35.0]))  # a downward-ish grasp
    turn = lambda deg: R @ euler_xyz_to_matrix(np.radians([0.0, 0.0, deg]))  # noqa: E731 (about the tip's own z)
    label = torch.as_tensor(quat_to_discrete_euler(matrix_to_quat(R), 5.0))[None]
    cand = torch.stack([torch.as_tensor(quat_to_discrete_euler(matrix_to_quat(turn(d)), 5.0)) for d in (0.0, 180.0, 90.0, 15.0)])
    err = symmetric_rotation_error(cand, label.expand(4, 3), 72)
    assert err[0] < 1e-4 and err[1] < 5.0 and abs(float(err[2]) - 90.0) < 5.0 and abs(float(err[3]) - 15.0) < 5.0
    rot = torch.zeros(4, 3, 72)
    rot.scatter_(2, cand[:, :, None], 1.0)
    D = 4
    trans = torch.zeros(4, D**3)
    trans[:, 0] = 1.0
    labels = {
        "trans": torch.zeros(4, dtype=torch.long),
        "rot": label.expand(4, 3),
        "grip": torch.zeros(4, dtype=torch.long),
        "collide": torch.zeros(4, dtype=torch.long),
    }
    out = {"trans": trans, "rot": rot, "grip": torch.tensor([[1.0, 0.0]] * 4), "collide": torch.tensor([[1.0, 0.0]] * 4)}
    acc = action_accuracy(out, labels, ActionSpace((0, 0, 0, 1, 1, 1), D, 5.0), reduce=False)
    assert acc["acc_rot_sym"].tolist() == [1, 1, 0, 0] and acc["acc_action_sym"].tolist() == [1, 1, 0, 0]
    assert acc["acc_rot_z"].tolist()[1] == 0 and acc["acc_action"].tolist() == [1, 0, 0, 0]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Two open_drawer demos (train split) as mg generate-demos makes them."""
    from mgwarp.tasks.demos.record import generate

    root = tmp_path_factory.mktemp("learn") / "data"
    reports = generate([TASK], DEMOS, "train", root, BASE_SEED, 1, 32, 0, ["front"], 1000)
    assert len(reports) == DEMOS and all(r.get("ok", True) for r in reports), reports
    return root


def _exp(demos, tmp_path, *extra):
    return load_experiment(None, LEARN + [f"data.root={demos}", f"run_root={tmp_path / 'runs'}", *extra])


def test_decoded_expert_labels_succeed_when_replayed(demos, tmp_path):
    """Precondition of the learning test: what a perfect learner would output (the labels, decoded) solves the episodes."""
    from mgwarp.data.episode import read_episode
    from mgwarp.tasks import TaskEnv, get_task
    from mgwarp.models.actions import discrete_euler_to_quat, encode_action, voxel_center

    exp = _exp(demos, tmp_path)
    for p in sorted((demos / "train" / TASK).glob("*.h5")):
        ep = read_episode(p)
        env = TaskEnv(get_task(TASK), record=False)
        env.reset(ep.variation, ep.seed)
        for a in ep.actions:
            e = encode_action(a, exp.data.bounds, exp.model.voxel_size, exp.model.rotation_resolution)
            dec = np.concatenate(
                [
                    voxel_center(e["trans_index"], exp.data.bounds, exp.model.voxel_size),
                    discrete_euler_to_quat(e["rot"], exp.model.rotation_resolution),
                    [e["grip"], e["collide"]],
                ]
            )
            assert env.step(dec).ok, p
        assert env.success(), f"{p}: the decoded expert labels do not open the drawer"


def test_tiny_policy_reproduces_its_demos_then_succeeds_closed_loop(demos, tmp_path):
    from mgwarp.evaluation.evaluate import evaluate
    from mgwarp.training.trainer import Trainer
    from mgwarp.training.validation import Validator, split_train_val

    torch.set_num_threads(1)
    exp = _exp(demos, tmp_path)
    run = create_run_dir(exp, ["test"])
    tr = Trainer(exp, run)
    assert tr.run()["status"] == "finished"
    # The keyframe labels of the training samples, unaugmented, in eval mode (the validation pass on the training demos).
    train_eps, _ = split_train_val(exp)
    m = Validator(exp, train_eps, tr.frozen, tr.device).run(tr.model, {})
    assert m["samples"] == len(tr.dataset)
    for k in ("acc_trans_1vox", "acc_rot_x", "acc_rot_y", "acc_rot_z", "acc_grip"):
        assert m[k] == 1.0, (k, m)
    summary, out = evaluate(run, "last", split="train")
    recs = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert out.name == "last-train" and summary["split"] == "train" and len(recs) == DEMOS
    assert all(r["success"] for r in recs), [(r["reason"], r["actions"]) for r in recs]


# ------------------------------------------------------------------------------------------------ accuracies, validation


def test_action_accuracy_heads():
    from mgwarp.training.metrics import action_accuracy

    D, nb = 10, 72
    bounds = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]  # 10 cm voxels
    flat = lambda i, j, k: (i * D + j) * D + k  # noqa: E731
    pred = [(3, 4, 5), (3, 4, 6), (4, 5, 6), (3, 4, 7)]  # exact, 1 voxel (z), 1 voxel (all axes), 2 voxels
    trans = torch.full((4, D**3), -5.0)
    for b, p in enumerate(pred):
        trans[b, flat(*p)] = 5.0
    rot = torch.zeros(4, 3, nb)
    label_rot = torch.tensor([[0, 10, 71]] * 4)
    got = [[0, 10, 71], [71, 11, 0], [1, 12, 70], [36, 10, 71]]  # exact; +-1 circular (0 <-> 71); 2 bins off on y; 36 off on x
    for b, g in enumerate(got):
        for ax in range(3):
            rot[b, ax, g[ax]] = 1.0
    grip = torch.tensor([[0.0, 1.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    collide = torch.tensor([[1.0, 0.0]] * 4)
    labels = {
        "trans": torch.tensor([flat(3, 4, 5)] * 4),
        "rot": label_rot,
        "grip": torch.tensor([1, 1, 1, 1]),
        "collide": torch.tensor([0, 0, 1, 0]),
    }
    acc = action_accuracy(
        {"trans": trans, "rot": rot, "grip": grip, "collide": collide}, labels, ActionSpace(bounds, D, 5.0), reduce=False
    )
    assert acc["acc_trans"].tolist() == [1, 0, 0, 0] and acc["acc_trans_1vox"].tolist() == [1, 1, 1, 0]
    assert acc["acc_trans_2cm"].tolist() == [1, 0, 0, 0]  # 10 cm voxels: only the exact voxel is within 2 cm
    assert acc["acc_rot_x"].tolist() == [1, 0, 0, 0] and acc["acc_rot_x_1bin"].tolist() == [1, 1, 1, 0]
    assert acc["acc_rot_z_1bin"].tolist() == [1, 1, 1, 1] and acc["acc_rot_y_1bin"].tolist() == [1, 1, 0, 1]
    assert acc["acc_grip"].tolist() == [1, 1, 0, 1] and acc["acc_collide"].tolist() == [1, 1, 0, 1]
    assert acc["acc_action"].tolist() == [1, 1, 0, 0]
    fine = action_accuracy(
        {"trans": trans, "rot": rot, "grip": grip, "collide": collide}, labels, ActionSpace((0, 0, 0, 0.1, 0.1, 0.1), D, 5.0)
    )
    with pytest.raises(ValueError, match="expected 8\\^3 classes"):  # logits of another grid than the space's
        action_accuracy({"trans": trans, "rot": rot, "grip": grip, "collide": collide}, labels, ActionSpace(bounds, 8, 5.0))
    assert float(fine["acc_trans_2cm"]) == 1.0  # 1 cm voxels: one voxel off on all axes is 1.7 cm, two voxels 2 cm (inclusive)
    assert float(fine["acc_action"]) == 0.5


@pytest.fixture(scope="module")
def fixture_demos(tmp_path_factory):
    from mgwarp.data.fixture import write_fixture_demos

    root = tmp_path_factory.mktemp("val")
    write_fixture_demos(root, ["open_drawer", "slide_block"], episodes=3, image_size=16, views=2)
    return root


def _tiny(fixture_demos, tmp_path, *extra):
    from tiny import TINY_MODEL

    return load_experiment(
        "quick",
        TINY_MODEL
        + [
            "data.image_size=16",
            "data.supervision_views=2",
            "data.train_episodes=2",
            "data.val_episodes=1",
            "train.workers=0",
            "tasks=[open_drawer,slide_block]",
            f"data.root={fixture_demos}",
            f"run_root={tmp_path / 'runs'}",
            "train.steps=6",
            "train.val_every=2",
            "train.log_every=3",
            "train.checkpoint_every=3",
            "train.preview_every=1000",
            "train.dyna_warmup=0",
            "loss.geo=1.0",
            "loss.sem=0.0",
            "loss.dyna=1.0",
            *extra,
        ],
    )


def test_validation_pass_rows_and_best_checkpoint(fixture_demos, tmp_path):
    from mgwarp.checkpoint import checkpoint_path
    from mgwarp.checkpoint import read_best
    from mgwarp.training.trainer import Trainer
    from mgwarp.training.validation import score

    exp = _tiny(fixture_demos, tmp_path)
    run = create_run_dir(exp, ["test"])
    tr = Trainer(exp, run)
    train_files = set(tr.dataset.files)
    assert {p.split("/")[-1] for p in train_files} == {"episode_0000.h5", "episode_0001.h5"}
    assert set(tr.validator.dataset.files) == {str(fixture_demos / "train" / t / "episode_0002.h5") for t in exp.tasks}
    assert len(tr.validator) == 4  # the fixture's 2 keyframes x 2 tasks, one walk each
    seen = []
    real = tr.validator.run
    tr.validator.run = lambda model, w: seen.append(real(model, w)) or seen[-1]
    assert tr.run()["status"] == "finished"
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    val_rows = [r for r in rows if r["val_act"] != ""]
    assert [r["step"] for r in rows] == ["2", "3", "4", "6"]  # validation at 2, 4, 6; log at 3, 6 (step 6: one row for both)
    assert [r["step"] for r in val_rows] == ["2", "4", "6"] and rows[1]["val_act"] == "" and rows[0]["loss"] == ""
    for r in val_rows:
        assert 0 <= float(r["val_acc_action"]) <= 1 and 0 < float(r["val_psnr"]) < 100 and 0 < float(r["val_psnr_next"]) < 100
        assert float(r["val_act"]) > 0
    for r in rows:
        if r["loss"]:
            assert 0 <= float(r["acc_trans"]) <= 1 and float(r["acc_trans_1vox"]) >= float(r["acc_trans"])
    scores = [score(m) for m in seen]
    best_step = [2, 4, 6][max(range(3), key=lambda i: (scores[i], -i))]  # the first of equal best scores is kept
    step, meta = read_best(run)
    assert step == best_step and abs(meta["act"] - seen[[2, 4, 6].index(best_step)]["act"]) < 1e-6
    assert checkpoint_path(run, "best").name == "best.safetensors"
    assert checkpoint_path(run, "best", validated=False).name == "last.safetensors"


def test_validation_off_and_config_checks(fixture_demos, tmp_path):
    from mgwarp.config import ConfigError
    from mgwarp.schema import train_split_episodes
    from mgwarp.training.trainer import Trainer

    exp = _tiny(fixture_demos, tmp_path, "train.val_every=0")
    assert Trainer(exp, create_run_dir(exp, ["test"])).validator is None and train_split_episodes(exp) == 2
    assert train_split_episodes(_tiny(fixture_demos, tmp_path)) == 3
    for bad in ("train.val_every=-1", "data.val_episodes=-2"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            _tiny(fixture_demos, tmp_path, bad)
    with pytest.raises(FileNotFoundError, match="demos missing"):  # val demos are required: 3 + 2 > 3 on disk
        Trainer(_tiny(fixture_demos, tmp_path, "data.val_episodes=2"), tmp_path / "r")


def test_eval_splits_pick_the_training_and_validation_demos(fixture_demos, tmp_path):
    from mgwarp.evaluation.episodes import stored_episodes

    exp = _tiny(fixture_demos, tmp_path)
    tasks = exp.tasks
    assert [(s.task, s.index) for s in stored_episodes(exp, tasks, None, "train")] == [(t, i) for t in tasks for i in (0, 1)]
    assert [(s.task, s.index) for s in stored_episodes(exp, tasks, 1, "train")] == [(t, 0) for t in tasks]
    val = stored_episodes(exp, tasks, None, "val")
    assert [(s.task, s.index) for s in val] == [(t, 2) for t in tasks] and val[0].seed == 2  # the fixture's seed = its index
    with pytest.raises(ValueError, match="--split: expected one of test, train, val"):
        stored_episodes(exp, tasks, None, "dev")
    with pytest.raises(ValueError, match="no validation demos"):
        stored_episodes(_tiny(fixture_demos, tmp_path, "data.val_episodes=0"), tasks, None, "val")


def test_sampling_summary_per_task(fixture_demos):
    from mgwarp.data.store import find_episodes
    from mgwarp.data.dataset import DemoDataset, sampling_summary

    ds = DemoDataset(find_episodes(fixture_demos, "train", ["open_drawer", "slide_block"], 2), 10, 25, 16)
    n = [len(i) for i in ds.task_samples]
    lines = sampling_summary(ds, 2, 100)
    assert lines[0] == f"training samples per task: open_drawer {n[0]} (2 demos), slide_block {n[1]} (2 demos); {sum(n)} in all"
    assert "each task 1/2 of every batch" in lines[1] and f"over 100 steps: open_drawer {100 * 2 / (2 * n[0]):.1f}" in lines[1]


def test_task_weights_set_each_tasks_share_and_uniform_keeps_the_old_draws(fixture_demos):
    """data.task_weights: the tasks' shares of the batches follow the weights (normalised); without weights the sampler
    draws exactly what the uniform sampler always drew (a task index, then a sample of it, then two views), so runs
    made before the option keep their numbers."""
    import numpy as np

    from mgwarp.data.dataset import DemoDataset, StepSampler, sampling_summary
    from mgwarp.data.store import find_episodes

    ds = DemoDataset(find_episodes(fixture_demos, "train", ["open_drawer", "slide_block"], 2), 10, 25, 16)
    task_of = {int(i): t for t, ids in enumerate(ds.task_samples) for i in ids}
    uniform = StepSampler(ds, 4, 7, 0, 50)
    for step in (0, 13):
        rng = np.random.default_rng([7, step])
        old = []
        for _ in range(4):
            ids = ds.task_samples[int(rng.integers(len(ds.task_samples)))]
            idx = int(ids[rng.integers(len(ids))])
            views = max(1, ds.views_of(idx))
            old.append((idx, int(rng.integers(views)), int(rng.integers(views))))
        assert uniform.batch(step) == old
    weighted = StepSampler(ds, 4, 7, 0, 2000, task_weights=[3.0, 1.0])
    share = np.mean([task_of[i] == 0 for s in range(2000) for i, _, _ in weighted.batch(s)])
    assert abs(share - 0.75) < 0.02, share
    assert "task shares of every batch open_drawer 0.75, slide_block 0.25" in sampling_summary(ds, 2, 100, 1, [3, 1])[1]
    with pytest.raises(ValueError, match="data.task_weights"):
        StepSampler(ds, 4, 7, 0, 10, task_weights=[1.0])
