"""The demo store: where episodes live on disk and what is known about them, the one owner of the layout.

    <root>/<split>/<task>/episode_XXXX.h5     one demonstration (format: :mod:`mgwarp.data.episode`)
    <root>/<split>/index.json                 {"split", "base_seed", "instructions_per_scene", "scene_draw", "episodes":
                                              [{task, file, index, variation, seed, instruction, frames, keyframes, bytes,
                                              sha256}, ...]}
    <root>/<split>/.verified.json             {file: [bytes, mtime_ns, sha256]} of files that passed the integrity check

Splits are ``train`` (the training and validation demos) and ``test`` (the stored evaluation episodes). Episode k of a task is
``episode_{k:04d}.h5``; a stage takes episodes 0 .. n-1 (sorted by name). The split's base seed (the one the episodes' seeds
derive from, :func:`mgwarp.tasks.demos.record.derive_seed`) is recorded in index.json.

Integrity: :func:`verify_split` checks every stored episode a stage will use (cached per file by size and mtime in
``.verified.json``, so a second start costs a stat per file); ``mg train`` and ``mg eval`` refuse a corrupt one
(:func:`refuse_corrupt`), ``mg check-demos`` reports a whole dataset (:func:`check_demos`).

NumPy, h5py and the episode format only: the task layer writes through this module.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from mgwarp.data.episode import check_episode_file, file_sha256, read_episode
from mgwarp.io import atomic_write_text

INDEX = "index.json"
EPISODE_GLOB = "episode_*.h5"
SPLITS = ("train", "test")


def split_dir(root: str | Path, split: str) -> Path:
    return Path(root) / split


def episode_path(root: str | Path, split: str, task: str, index: int) -> Path:
    return split_dir(root, split) / task / f"episode_{index:04d}.h5"


def episode_index(path: str | Path) -> int:
    """k of ``.../episode_{k:04d}.h5``."""
    return int(Path(path).stem.split("_")[1])


def find_episodes(root: str | Path, split: str, tasks: list[str], per_task: int) -> dict[str, list[Path]]:
    """The first ``per_task`` episodes (sorted by name) of each task under ``<root>/<split>/<task>/``; a split short of them
    raises FileNotFoundError saying how many were found and how to make them."""
    out, missing = {}, []
    for t in tasks:
        files = sorted((split_dir(root, split) / t).glob(EPISODE_GLOB))
        if len(files) < per_task:
            missing.append(f"{t}: {len(files)} of {per_task}")
        out[t] = files[:per_task]
    if missing:
        raise FileNotFoundError(
            f"demos missing under {split_dir(root, split)} ({'; '.join(missing)} episodes found); make them with "
            f"`mg generate-demos --config EXP.yaml --split {split}` (data.root, tasks and data.train_episodes set where and how many)"
        )
    return out


def read_index(root: Path, split: str) -> tuple[dict[str, dict], str | None]:
    """({file relative to the split: entry}, None) from ``<root>/<split>/index.json``; ({}, why) when it is absent or unreadable."""
    p = split_dir(root, split) / INDEX
    if not p.is_file():
        return {}, None
    try:
        data = json.loads(p.read_text())
        return {e["file"]: e for e in data["episodes"]}, None
    except (ValueError, KeyError, TypeError) as e:
        return {}, f"{p} is unreadable ({type(e).__name__}); checksums cannot be checked until it is rebuilt"


def write_index(
    root: Path, split: str, base_seed: int | None = None, fresh=(), log=print, scene_group: int = 1, scene_draw: int | None = None
) -> Path:
    """Rebuild ``<root>/<split>/index.json`` from the episode files present (sizes and checksums included), with the split's
    base seed, scene grouping (``data.instructions_per_scene``) and the version of the scene draw its episodes were made
    with (:data:`mgwarp.tasks.sim.base.SCENE_DRAW`). ``fresh``: files just written by this process (trusted). Any other file
    that no longer matches its old index entry, or fails :func:`~mgwarp.data.episode.check_episode_file`, is left out of
    the index with one line saying so, so
    the checksum of a corrupted file is never recorded as good."""
    d = split_dir(root, split)
    old, _ = read_index(root, split)
    fresh = {str(Path(f)) for f in fresh}
    entries: list[dict[str, Any]] = []
    for p in sorted(d.glob(f"*/{EPISODE_GLOB}")):
        rel = str(p.relative_to(d))
        prev = old.get(rel)
        if str(p) not in fresh:
            why = check_episode_file(p, *((prev.get("sha256"), prev.get("bytes")) if prev else (None, None)))
            if why:
                log(f"index: leaving out {p}: {why} (`mg generate-demos` with the same settings rebuilds it)")
                continue
        ep = read_episode(p, images=False)
        entries.append(
            {
                "task": ep.task,
                "file": rel,
                "index": episode_index(p),
                "variation": ep.variation,
                "seed": ep.seed,
                "instruction": ep.instruction,
                "frames": ep.num_frames,
                "keyframes": int(len(ep.keyframes)),
                "bytes": p.stat().st_size,
                "sha256": file_sha256(p),
            }
        )
    out = d / INDEX
    head = {"split": split, "base_seed": base_seed, "instructions_per_scene": int(scene_group)}
    if scene_draw is not None:
        head["scene_draw"] = int(scene_draw)
    atomic_write_text(out, json.dumps(head | {"episodes": entries}, indent=1))
    _cache_store(d, {e["file"]: e["sha256"] for e in entries})
    return out


# ------------------------------------------------------------------------------------------------ integrity

CACHE = ".verified.json"  # {file: [bytes, mtime_ns, sha256]} of files that passed the check


def _cache_load(d: Path) -> dict:
    try:
        return json.loads((d / CACHE).read_text())
    except (OSError, ValueError):
        return {}


def _cache_store(d: Path, good: dict[str, str]) -> None:
    """Record files (relative name -> sha256) as verified at their current size and mtime; a read-only dataset is fine."""
    cache = _cache_load(d)
    for rel, sha in good.items():
        try:
            st = (d / rel).stat()
        except OSError:
            continue
        cache[rel] = [st.st_size, st.st_mtime_ns, sha]
    try:
        atomic_write_text(d / CACHE, json.dumps(cache))
    except OSError:
        pass


def episode_problems(root: Path, split: str, paths, deep: bool = False) -> dict[Path, str]:
    """{path: why} for every existing file of ``paths`` that is not a complete, uncorrupted episode (see
    :func:`~mgwarp.data.episode.check_episode_file`, with the size and sha256 index.json lists for it). A file whose size,
    mtime and checksum match the last successful check is not opened again (unless ``deep``)."""
    d = split_dir(root, split)
    index, _ = read_index(root, split)
    cache = _cache_load(d)
    bad, good = {}, {}
    for p in paths:
        p = Path(p)
        if not p.is_file():
            continue
        rel = str(p.relative_to(d))
        entry = index.get(rel, {})
        st = p.stat()
        hit = cache.get(rel)
        if not deep and hit and hit[:2] == [st.st_size, st.st_mtime_ns] and entry.get("sha256", hit[2]) == hit[2]:
            continue
        sha = file_sha256(p)
        why = None
        if entry.get("bytes") is not None and entry["bytes"] != st.st_size:
            why = f"size {st.st_size} bytes, index.json says {entry['bytes']}"
        elif entry.get("sha256") is not None and entry["sha256"] != sha:
            why = "contents do not match the sha256 in index.json (corrupt)"
        else:
            why = check_episode_file(p, deep=deep)
        if why:
            bad[p] = why
        else:
            good[rel] = sha
    if good:
        _cache_store(d, good)
    return bad


def verify_split(root: Path, split: str, tasks: list[str], episodes: int) -> dict[Path, str]:
    """{path: why} for the corrupt or incomplete files among episodes 0..episodes-1 of ``tasks`` (missing ones are not listed)."""
    return episode_problems(root, split, [episode_path(root, split, t, k) for t in tasks for k in range(episodes)])


class CorruptDemosError(ValueError):
    """A stage refused to start on a corrupt demo file; the message names it and the command that rebuilds it."""


def refuse_corrupt(bad: dict[Path, str], rebuild: str) -> None:
    if bad:
        (p, why), more = next(iter(bad.items())), len(bad) - 1
        raise CorruptDemosError(
            f"corrupt demo {p}: {why}"
            + (f" (and {more} more)" if more else "")
            + f"; rebuild with `{rebuild}` (it rebuilds every corrupt or incomplete file)"
        )


def check_demos(root: Path, deep: bool = False) -> dict:
    """Verify a whole dataset (every split under ``root``): {split: {"files": n, "bad": {path: why}, "index": note or None,
    "unindexed": [paths], "missing": [paths listed in index.json but absent]}}."""
    out = {}
    root = Path(root)
    splits = sorted(p.name for p in root.iterdir() if p.is_dir() and (any(p.glob(f"*/{EPISODE_GLOB}")) or (p / INDEX).is_file()))
    if not splits:
        raise FileNotFoundError(
            f"no demos under {root} (expected {root}/<split>/<task>/episode_XXXX.h5, as mg generate-demos writes)"
        )
    for split in splits:
        d = split_dir(root, split)
        files = sorted(d.glob(f"*/{EPISODE_GLOB}"))
        index, note = read_index(root, split)
        if not index and note is None and files:
            note = f"{d / INDEX} is missing; checksums cannot be checked"
        rels = {str(p.relative_to(d)) for p in files}
        out[split] = {
            "files": len(files),
            "bad": episode_problems(root, split, files, deep=deep),
            "index": note,
            "unindexed": [str(d / r) for r in sorted(rels - set(index))] if index else [],
            "missing": [str(d / r) for r in sorted(set(index) - rels)],
        }
    return out


def split_settings(root: Path, split: str) -> dict | None:
    """What a split's index.json records of how its episodes were made: ``base_seed``, ``instructions_per_scene`` and
    ``scene_draw`` (1 each for an index written before those keys existed), or None when there is no readable index."""
    p = split_dir(root, split) / INDEX
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
        return {
            "base_seed": data.get("base_seed"),
            "instructions_per_scene": data.get("instructions_per_scene", 1),
            "scene_draw": data.get("scene_draw", 1),
        }
    except (ValueError, AttributeError):
        return None


def split_base_seed(root: Path, split: str) -> int | None:
    """The base seed recorded in a split's index.json, or None when there is none (or it is unreadable)."""
    settings = split_settings(root, split)
    return None if settings is None else settings["base_seed"]


def missing_episodes(root: Path, split: str, tasks: list[str], episodes: int) -> int:
    """How many of episodes 0..episodes-1 of each task are not on disk yet."""
    return sum(not episode_path(root, split, t, k).is_file() for t in tasks for k in range(episodes))


__all__ = [
    "EPISODE_GLOB",
    "INDEX",
    "SPLITS",
    "CorruptDemosError",
    "check_demos",
    "episode_index",
    "episode_path",
    "episode_problems",
    "find_episodes",
    "missing_episodes",
    "read_index",
    "refuse_corrupt",
    "split_base_seed",
    "split_dir",
    "split_settings",
    "verify_split",
    "write_index",
]
