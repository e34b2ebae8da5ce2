"""Nothing corrupt is used: damaged demo files (truncated, bit-flipped, empty, wrong type, bad values) and checkpoints are
found and reported in one line naming the file; bad output directories fail before compute; pool workers die with their parent."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mgwarp.cli.app import app
from mgwarp.data.episode import EpisodeError, check_episode_file, read_episode
from mgwarp.data.fixture import write_fixture_demos
from mgwarp.data.store import check_demos, episode_problems, verify_split, write_index
from tiny import TINY_MODEL

TASKS = ["open_drawer", "slide_block"]
TINY = TINY_MODEL + [
    "data.image_size=16",
    "data.supervision_views=3",
    "data.train_episodes=2",
    "train.workers=0",
    "train.batch_size=2",
    "tasks=[open_drawer,slide_block]",
    "train.steps=2",
    "train.checkpoint_every=1",
]


@pytest.fixture
def demos(tmp_path):
    root = tmp_path / "data"
    write_fixture_demos(root, TASKS, episodes=2, image_size=16, views=3)
    write_index(root, "train", 0)
    return root


def _flip(path: Path, offset: int) -> None:
    b = bytearray(path.read_bytes())
    b[offset] ^= 0x10
    path.write_bytes(bytes(b))


def _set(path: Path, name: str, index, value) -> None:
    with h5py.File(path, "r+") as f:
        d = f[name][()]
        d[index] = value
        f[name][...] = d


def test_damaged_files_are_named_with_the_field(demos):
    d = demos / "train"
    ep = [
        d / "open_drawer/episode_0000.h5",
        d / "open_drawer/episode_0001.h5",
        d / "slide_block/episode_0000.h5",
        d / "slide_block/episode_0001.h5",
    ]
    assert all(check_episode_file(p) is None for p in ep) and verify_split(demos, "train", TASKS, 2) == {}
    size = ep[0].stat().st_size
    ep[0].write_bytes(ep[0].read_bytes()[: size // 2])  # truncated
    _flip(ep[1], ep[1].stat().st_size // 2)  # one flipped bit: only the index's checksum can tell
    ep[2].write_bytes(b"")  # empty
    ep[3].write_text("not an episode\n")  # wrong type
    bad = verify_split(demos, "train", TASKS, 2)
    assert set(bad) == set(ep)
    assert "truncated" in bad[ep[0]] or "size" in bad[ep[0]]
    assert "sha256" in bad[ep[1]] or "size" in bad[ep[1]]
    assert "size" in bad[ep[2]] or "empty" in bad[ep[2]]
    for p in (ep[0], ep[2], ep[3]):  # read_episode: one line naming the file
        with pytest.raises(EpisodeError) as e:
            read_episode(p)
        assert str(e.value).startswith(f"{p}: ") and "\n" not in str(e.value)
    assert "empty file" in check_episode_file(ep[2]) and "not a readable HDF5" in check_episode_file(ep[3])


@pytest.mark.parametrize(
    "field, index, value, match",
    [
        ("keyframes/action", (1, 5), 1.9e38, r"episode.actions\[1, 3:7\]: expected a unit quaternion"),
        ("state/gripper_pose", (3, 0), np.nan, r"episode.gripper_pose\[3, 0\]: expected a finite number, got nan"),
        ("state/gripper_pose", (2, 1), 250.0, r"episode.gripper_pose\[2, 1\]: expected a position within"),
        ("state/joint_velocities", (0, 0), np.inf, r"episode.joint_velocities\[0, 0\]: expected a finite number"),
        ("views/K", (0, 0, 0), np.nan, r"episode.view_K\[0, 0, 0\]"),
    ],
)
def test_bad_values_are_refused_on_read(demos, field, index, value, match):
    p = demos / "train/slide_block/episode_0001.h5"
    _set(p, field, index, value)
    with pytest.raises(EpisodeError, match=f"^{p}: {match}"):
        read_episode(p)
    with pytest.raises(EpisodeError, match=match):
        read_episode(p, images=False)
    assert check_episode_file(p) is not None


def test_missing_dataset_and_attribute(demos):
    p = demos / "train/open_drawer/episode_0000.h5"
    with h5py.File(p, "r+") as f:
        del f["views/K"]
    with pytest.raises(EpisodeError, match=r"missing dataset /views/K"):
        read_episode(p)
    q = demos / "train/open_drawer/episode_0001.h5"
    with h5py.File(q, "r+") as f:
        del f.attrs["instruction"]
    assert "missing attribute(s) instruction" in check_episode_file(q)


def test_verification_is_cached_by_size_and_mtime(demos, monkeypatch):
    import mgwarp.data.store as D

    files = sorted((demos / "train").glob("*/*.h5"))
    assert episode_problems(demos, "train", files) == {}
    monkeypatch.setattr(D, "check_episode_file", lambda *a, **k: pytest.fail("a cached file was opened again"))
    assert episode_problems(demos, "train", files) == {}
    monkeypatch.setattr(D, "check_episode_file", lambda *a, **k: "checked")
    os.utime(files[0], ns=(time.time_ns(), time.time_ns() + 10**9))  # a changed mtime: checked again
    assert episode_problems(demos, "train", files) == {files[0]: "checked"}


def test_check_demos_cli(demos):
    runner = CliRunner()
    r = runner.invoke(app, ["check-demos", str(demos)])
    assert r.exit_code == 0 and "4 of 4 episode(s) ok" in r.output, r.output
    victim = demos / "train/slide_block/episode_0000.h5"
    _flip(victim, victim.stat().st_size - 100)
    (demos / "train/open_drawer/episode_0001.h5").unlink()
    r = runner.invoke(app, ["check-demos", str(demos), "--deep"])
    assert r.exit_code == 1
    assert f"CORRUPT {victim}: " in r.output and "MISSING" in r.output and "2 of 3 episode(s) ok" in r.output
    assert check_demos(demos)["train"]["bad"].keys() == {victim}


def test_write_index_never_blesses_a_corrupt_file(demos):
    victim = demos / "train/open_drawer/episode_0001.h5"
    _flip(victim, victim.stat().st_size // 2)
    lines = []
    write_index(demos, "train", 0, log=lines.append)
    files = [e["file"] for e in json.loads((demos / "train/index.json").read_text())["episodes"]]
    assert "open_drawer/episode_0001.h5" not in files and len(files) == 3
    assert len(lines) == 1 and str(victim) in lines[0] and "sha256" in lines[0]


def test_train_refuses_a_corrupt_demo_before_any_work(demos, tmp_path):
    victim = demos / "train/slide_block/episode_0001.h5"
    _set(victim, "keyframes/action", (0, 4), 1.9e38)  # not in the cache nor matching the index: checked again
    r = CliRunner().invoke(app, ["train", "quick", *TINY, f"data.root={demos}", f"run_root={tmp_path / 'runs'}"])
    lines = r.stderr.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1, r.stderr
    assert f"corrupt demo {victim}" in lines[0] and "mg generate-demos --config quick" in lines[0]
    assert not (tmp_path / "runs").exists()


def test_unwritable_outputs_fail_before_compute(demos, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = CliRunner().invoke(app, ["train", "quick", *TINY, f"data.root={demos}", f"run_root={blocker}/runs"])
    assert r.exit_code == 2 and "run_root:" in r.stderr and "is a file" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = CliRunner().invoke(app, ["generate-demos", "--tasks", "slide_block", "--episodes", "1", "--out", "/proc/mgwarp-test"])
    assert r.exit_code == 2 and "--out: /proc/mgwarp-test/train is not writable" in r.stderr, r.stderr


# ------------------------------------------------------------------------------------------------ checkpoints


def _save(run, step, weight=None):
    from mgwarp.checkpoint import save_checkpoint

    torch.manual_seed(step)
    model = torch.nn.Linear(3, 2)
    if weight is not None:
        with torch.no_grad():
            model.weight.fill_(weight)
    opt = torch.optim.Adam(model.parameters())
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    return save_checkpoint(run, step, model, opt, sched, keep=5), model


def test_damaged_checkpoints_are_one_line_errors(tmp_path):
    from mgwarp.checkpoint import CheckpointError, read_checkpoint

    path, model = _save(tmp_path, 1)
    tensors, meta = read_checkpoint(path)
    assert len(meta["tensors_sha256"]) == 64 and torch.equal(tensors["model.weight"], model.weight.detach())
    blob = path.read_bytes()
    cases = {
        "empty.safetensors": (b"", "empty file"),
        "truncated.safetensors": (blob[: len(blob) - 10], "truncated"),
        "header.safetensors": (blob[:20], "truncated or not a safetensors"),
        "text.safetensors": (b'{"not": "a checkpoint"} and some more text', "truncated or not a safetensors"),
    }
    flipped = bytearray(blob)
    flipped[-3] ^= 0x01  # a bit of the last tensor's data
    cases["flipped.safetensors"] = (bytes(flipped), "tensor checksum mismatch")
    for name, (data, match) in cases.items():
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(CheckpointError) as e:
            read_checkpoint(p)
        assert str(e.value).startswith(f"{p}: ") and match in str(e.value) and "\n" not in str(e.value), (name, e.value)
    nan_path, _ = _save(tmp_path / "nan", 1, weight=float("nan"))
    with pytest.raises(CheckpointError, match="non-finite value"):
        read_checkpoint(nan_path)


def test_resume_falls_back_to_the_newest_good_checkpoint(tmp_path):
    from mgwarp.checkpoint import CheckpointError, resume_checkpoint

    for s in (1, 2, 3):
        _save(tmp_path, s)
    ck = tmp_path / "checkpoints"
    assert resume_checkpoint(tmp_path) == ck / "last.safetensors"
    (ck / "last.safetensors").write_bytes(b"")
    said = []
    assert resume_checkpoint(tmp_path, log=said.append) == ck / "step_0000003.safetensors"
    assert len(said) == 1 and "last.safetensors: empty file" in said[0] and "step_0000003" in said[0]
    (ck / "step_0000003.safetensors").write_bytes((ck / "step_0000003.safetensors").read_bytes()[:-4])
    assert resume_checkpoint(tmp_path, log=said.append) == ck / "step_0000002.safetensors"
    for p in ck.glob("*.safetensors"):
        p.write_bytes(b"")
    with pytest.raises(CheckpointError, match="no usable checkpoint"):
        resume_checkpoint(tmp_path)


def test_trainer_resume_with_a_bad_last_uses_the_newest_good(demos, tmp_path, capsys):
    from mgwarp.config import load_experiment
    from mgwarp.runs import create_run_dir
    from mgwarp.training.trainer import Trainer

    exp = load_experiment("quick", TINY + [f"data.root={demos}", f"run_root={tmp_path / 'runs'}"])
    run = create_run_dir(exp, ["test"])
    assert Trainer(exp, run).run()["status"] == "finished"
    last = run / "checkpoints" / "last.safetensors"
    last.write_bytes(last.read_bytes()[:100])
    capsys.readouterr()
    t = Trainer(exp, run, resume=True)
    assert t.step == 2
    err = capsys.readouterr().err
    assert "resume:" in err and "last.safetensors: truncated" in err and "step_0000002.safetensors" in err


# ------------------------------------------------------------------------------------------------ processes

_POOL_PARENT = r"""
import sys, time
from mgwarp.procs import worker_pool
if __name__ == "__main__":
    kind = sys.argv[1]
    if kind == "pool":
        pool = worker_pool(2)
        pool.map_async(time.sleep, [600, 600])
    else:
        from mgwarp.procs import worker_executor
        ex = worker_executor(2)
        futs = [ex.submit(time.sleep, 600) for _ in range(2)]
    print("ready", flush=True)
    time.sleep(600)
"""


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _kill_parent_and_wait(proc: subprocess.Popen, want: int) -> list[int]:
    deadline = time.time() + 120
    workers = []
    while time.time() < deadline:
        workers = [
            c for c in _children(proc.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes().decode(errors="replace")
        ]
        if len(workers) >= want:
            break
        time.sleep(0.2)
    assert len(workers) >= want, "the workers never started"
    time.sleep(1.0)  # past their initializer
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 15
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.2)
    return [w for w in workers if _alive(w)]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("kind", ["pool", "executor"])
def test_pool_workers_die_with_a_killed_parent(tmp_path, kind):
    """The pools of generate-demos / eval --workers (pool) and ablate --workers (executor): kill -9 the parent, no worker survives."""
    script = tmp_path / "parent.py"
    script.write_text(_POOL_PARENT)
    proc = subprocess.Popen([sys.executable, str(script), kind], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    survivors = _kill_parent_and_wait(proc, 2)
    for w in survivors:
        os.kill(w, signal.SIGKILL)
    assert survivors == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_generate_demos_workers_die_with_a_killed_parent(tmp_path):
    cfg = tmp_path / "exp.yaml"
    cfg.write_text("tasks: [slide_block]\ndata:\n  image_size: 16\n  supervision_views: 1\n")
    cmd = [
        sys.executable,
        "-m",
        "mgwarp.cli",
        "generate-demos",
        "--config",
        str(cfg),
        "--episodes",
        "4",
        "--workers",
        "2",
        "--out",
        str(tmp_path / "data"),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    survivors = _kill_parent_and_wait(proc, 2)
    for w in survivors:
        os.kill(w, signal.SIGKILL)
    assert survivors == []


def test_cuda_driver_notice_only_in_mg_info(tmp_path):
    """On a machine without the CUDA driver Warp prints a warning at start; only mg info reports it (as a table row)."""
    import warp as wp

    env = {**os.environ, "COLUMNS": "200"}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mgwarp.cli",
            "generate-demos",
            "--tasks",
            "slide_block",
            "--split",
            "val",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "mg generate-demos: error: --split: expected train or test, got 'val'"
    ]
    r = subprocess.run([sys.executable, "-m", "mgwarp.cli", "info"], capture_output=True, text=True, env=env)
    assert r.returncode == 0 and "Warp CUDA warning" not in r.stderr
    assert ("not available: Warp could not find or load the NVIDIA CUDA driver" in r.stdout) != wp.is_cuda_available()
