"""Run directories: ``<run_root>/<name>/<timestamp>/`` with the resolved config, the command line and the git revision.

An existing run directory is never overwritten; ``--resume RUN`` continues one.
"""

from __future__ import annotations

import datetime as _dt
import json
import shlex
import subprocess
import sys
from pathlib import Path

from .config import ConfigError, Experiment, absolute_paths, dump_yaml
from .io import atomic_write_text

TRAINED = "trained.json"  # how a run's training ended (status, step); written by mgwarp.stages.train
CONFIG = "config.yaml"  # the resolved experiment the run was made with (absolute paths)
METRICS = "metrics.csv"  # the trainer's log rows (mgwarp.training.logs)
EVAL = "eval"  # one folder per evaluation (mgwarp.evaluation.evaluate.eval_dir)
CHECKPOINTS = "checkpoints"  # the checkpoint files (their names: mgwarp.checkpoint)


def config_path(run: str | Path) -> Path:
    """A run's config.yaml."""
    return Path(run) / CONFIG


def metrics_path(run: str | Path) -> Path:
    """A run's metrics.csv."""
    return Path(run) / METRICS


def eval_root(run: str | Path) -> Path:
    """The folder of a run's evaluations."""
    return Path(run) / EVAL


def checkpoints_dir(run: str | Path) -> Path:
    """The folder of a run's checkpoints."""
    return Path(run) / CHECKPOINTS


def git_revision(cwd: str | Path | None = None) -> str:
    """``<sha>[-dirty]`` of the checkout mgwarp runs from, or 'unknown' outside git."""
    cwd = cwd or Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10)
        if sha.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd, capture_output=True, text=True, timeout=10
        )
        return sha.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def create_run_dir(exp: Experiment, argv: list[str] | None = None, now: _dt.datetime | None = None) -> Path:
    """Make a fresh run directory and record config.yaml, command.txt and git.txt in it."""
    now = now or _dt.datetime.now()
    base = Path(exp.run_root) / exp.name
    stamp = now.strftime("%Y%m%d-%H%M%S")
    run = base / stamp
    k = 1
    while run.exists():  # two runs in one second get distinct directories, never a shared one
        run = base / f"{stamp}-{k}"
        k += 1
    return create_run_dir_at(run, exp, argv)


def create_run_dir_at(run: Path, exp: Experiment, argv: list[str] | None = None) -> Path:
    """Make run directory ``run`` (which must not exist yet) and record config.yaml, command.txt and git.txt in it."""
    run = Path(run)
    run.mkdir(parents=True)  # FileExistsError for an existing run: never overwritten
    atomic_write_text(config_path(run), dump_yaml(absolute_paths(exp)))  # absolute: usable from any directory
    atomic_write_text(run / "command.txt", shlex.join(argv if argv is not None else sys.argv) + "\n")
    atomic_write_text(run / "git.txt", git_revision() + "\n")
    return run


def open_run_dir(path: str | Path) -> Path:
    """An existing run directory to resume; it must hold the config.yaml written when it was created."""
    run = Path(path)
    if not config_path(run).is_file():
        raise ConfigError(f"--resume: {run} is not a run directory (expected {config_path(run)})")
    return run


def latest_run(exp: Experiment) -> Path | None:
    base = Path(exp.run_root) / exp.name
    if not base.is_dir():
        return None
    runs = sorted((p for p in base.iterdir() if config_path(p).is_file()), key=lambda p: p.name)
    return runs[-1] if runs else None


def write_trained(run: Path, status: str, step: int) -> None:
    """Record that ``run``'s training ran its course (``status``: finished, or its time budget) at ``step``."""
    atomic_write_text(Path(run) / TRAINED, json.dumps({"status": status, "step": int(step)}) + "\n")


def read_trained(run: Path) -> dict | None:
    """{status, step} of :func:`write_trained`, or None (never recorded, or unreadable: then the run is trained again)."""
    try:
        d = json.loads((Path(run) / TRAINED).read_text())
        return {"status": str(d["status"]), "step": int(d["step"])}
    except (OSError, ValueError, KeyError, TypeError):
        return None


__all__ = [
    "CHECKPOINTS",
    "checkpoints_dir",
    "CONFIG",
    "config_path",
    "create_run_dir",
    "create_run_dir_at",
    "EVAL",
    "eval_root",
    "git_revision",
    "latest_run",
    "METRICS",
    "metrics_path",
    "open_run_dir",
    "read_trained",
    "TRAINED",
    "write_trained",
]
