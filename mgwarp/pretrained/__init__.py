"""Policies shipped with mgwarp, so that a first run can show a policy that works before the user has trained one.

Each lives in a folder of this package: ``config.yaml`` (the experiment it was trained with, as its run recorded it, paths
made relative), ``policy.safetensors`` (the weights alone, :func:`mgwarp.checkpoint.export_weights`) and ``card.json``
(the command that reproduces it, the git revision, steps, minutes and the success it measured; optionally ``quickstart``:
the tasks and episode count ``mg quickstart`` evaluates it on, and what that subset measured). :func:`install_run` turns
one into an ordinary run directory that ``mg eval`` reads; nothing is downloaded. ``QUICKSTART`` is the one the
quickstart shows.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from mgwarp.config import absolute_paths, dump_yaml, load_experiment
from mgwarp.io import atomic_write_text
from mgwarp.runs import checkpoints_dir, config_path

HERE = Path(__file__).resolve().parent
POLICIES = ("cpu_learn_turn_tap", "cpu_multi_gpu12k")
QUICKSTART = "cpu_multi_gpu12k"  # three tasks, 9/10 on the quickstart's turn_tap episodes (cpu_learn_turn_tap: 7/10)


def _folder(name: str) -> Path:
    if name not in POLICIES:
        raise ValueError(f"pretrained policy: expected one of {', '.join(POLICIES)}, got {name!r}")
    return HERE / name


def card(name: str) -> dict:
    """What the shipped policy is: its card.json."""
    return json.loads((_folder(name) / "card.json").read_text())


def install_run(name: str, run_dir: str | Path, data_root: str | Path, overrides: list[str] | None = None) -> Path:
    """A run directory for the shipped policy ``name`` (config.yaml with ``data.root`` = ``data_root`` and ``overrides``,
    e.g. the quickstart's tasks and episode count; the weights as ``checkpoints/last.safetensors``), made once; the
    weights' checksum is verified when they are read (:func:`mgwarp.checkpoint.read_checkpoint`), so a damaged copy is
    refused, not used."""
    from mgwarp.checkpoint import LAST, read_checkpoint

    src, run = _folder(name), Path(run_dir)
    exp = load_experiment(
        config_path(src), [f"data.root={Path(data_root).resolve()}", f"run_root={run.parent.resolve()}", *(overrides or [])]
    )
    weights = checkpoints_dir(run) / LAST
    read_checkpoint(src / "policy.safetensors")  # the shipped file itself is intact
    if not weights.is_file() or weights.read_bytes() != (src / "policy.safetensors").read_bytes():
        weights.parent.mkdir(parents=True, exist_ok=True)
        tmp = weights.with_suffix(".tmp")
        shutil.copyfile(src / "policy.safetensors", tmp)
        tmp.replace(weights)
    atomic_write_text(config_path(run), dump_yaml(absolute_paths(exp)))
    atomic_write_text(run / "card.json", json.dumps(card(name), indent=2) + "\n")
    return run


def quickstart_overrides(name: str) -> list[str]:
    """The overrides that restrict the shipped policy ``name`` to its card's quickstart subset (none without one)."""
    q = card(name).get("quickstart")
    return [] if q is None else [f"tasks=[{','.join(q['tasks'])}]", f"eval.episodes={int(q['episodes'])}"]


__all__ = ["POLICIES", "QUICKSTART", "card", "install_run", "quickstart_overrides"]
