"""Closed-loop evaluation of a run: its options checked, its episodes chosen (:mod:`.episodes`), rolled out
(:mod:`.rollout`) with its policy (:mod:`.policy`), and the results written; several base seeds pooled.

An episode ends on success, on a planning failure (a failure, with its reason), on a physics error (a failure, logged), on
a non-finite policy output (a failure with reason ``non-finite policy output``; warned once per process) or after
``max_steps`` keyframe steps (``--max-steps`` caps the episode only: the proprioception's time channel is always scaled by
the run's own ``eval.max_steps``, the horizon the policy was trained with). Everything is deterministic: episodes reset from their stored (variation, seed), the
policy runs in eval mode with one torch thread in every process (the episode loop here and each worker), CPU physics is
bit-for-bit repeatable, and worker processes only split the episode list. So ``episodes.jsonl`` is byte for byte the same
for a repeat and for any ``eval.workers``; the one measured quantity, each episode's wall time, goes to ``timing.jsonl``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mgwarp.config import load_experiment
from mgwarp.device import warp_device
from mgwarp.io import atomic_write_text, check_writable
from mgwarp.runs import config_path, eval_root

from . import tables
from .episodes import SPLITS, seed_experiment, stored_episodes
from .policy import Policy
from .rollout import run_batched, run_episode, run_workers, torch_threads

MAX_SEED = 2**31 - 1  # eval.seed's range (mgwarp.config)


def _check_int(name: str, value, lo: int, hi: int | None = None, what: str = "") -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo or (hi is not None and value > hi):
        bound = f"an integer from {lo} to {hi}" if hi is not None else f"an integer >= {lo}"
        raise ValueError(f"{name}: expected {bound}{what}, got {value!r}")


def check_eval_args(
    episodes=None, max_steps=None, workers=None, seed=None, batch_worlds=None, split: str = "test", seeds=None
) -> None:
    """Every option of ``mg eval`` that can be checked without the run: one ValueError naming the option, what it got
    and what it expects, before any policy is loaded or episode built."""
    if split not in SPLITS:
        raise ValueError(f"--split: expected one of {', '.join(SPLITS)}, got {split!r}")
    for name, v, lo in (("--episodes", episodes, 1), ("--max-steps", max_steps, 1), ("--workers", workers, 1)):
        if v is not None:
            _check_int(name, v, lo)
    if batch_worlds is not None and (
        isinstance(batch_worlds, bool) or not isinstance(batch_worlds, (int, np.integer)) or batch_worlds < 0
    ):  # worded as mgwarp.tasks.sim.batch.check_worlds, without Newton
        raise ValueError(f"--batch-worlds: expected 0 (no batched worlds) or a positive number of worlds, got {batch_worlds!r}")
    if seed is not None and seeds is not None:
        raise ValueError(f"--seed/--seeds: expected one of them, got --seed {seed} and --seeds {','.join(map(str, seeds))}")
    for name, v in (("--seed", seed), ("--seeds", seeds)):
        if v is not None and split != "test":
            raise ValueError(
                f"{name}: base seeds choose test episodes; expected --split test, got --split {split} (the "
                f"{split} episodes are the training demos' own)"
            )
    if seed is not None:
        _check_int("--seed", seed, 0, MAX_SEED)
    if seeds is not None:
        if not seeds or len(set(seeds)) != len(seeds):
            raise ValueError(f"--seeds: expected distinct base seeds, got {list(seeds)}")
        for v in seeds:
            _check_int("--seeds", v, 0, MAX_SEED, " for each seed")


def parse_seeds(text: str) -> list[int]:
    """``--seeds 4242,4243`` -> [4242, 4243] (checked by :func:`check_eval_args`)."""
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--seeds: expected comma-separated integers from 0 to {MAX_SEED}, got {text!r}") from None
    if not seeds:
        raise ValueError(f"--seeds: expected comma-separated integers from 0 to {MAX_SEED}, got {text!r}")
    check_eval_args(seeds=seeds)
    return seeds


def eval_dir(run_dir: Path, ckpt: str, split: str = "test", seed: int | None = None, run_seed: int | None = None) -> Path:
    """Where an evaluation's files go: ``eval/<ckpt>`` (test episodes of the run's eval.seed), ``eval/<ckpt>-seed<N>``
    (those of another base seed N), ``eval/<ckpt>-train`` or ``eval/<ckpt>-val``."""
    if split != "test":
        return eval_root(run_dir) / f"{ckpt}-{split}"
    return eval_root(run_dir) / (ckpt if seed is None or seed == run_seed else f"{ckpt}-seed{seed}")


def write_results(out_dir: Path, records: list[dict], summary: dict) -> None:
    """episodes.jsonl (the records without their wall time: deterministic), timing.jsonl (task, index, seconds per
    episode), summary.json, success.md/.csv (:mod:`~mgwarp.evaluation.tables`); each file written temp-then-rename."""
    episodes = [{k: v for k, v in r.items() if k != "seconds"} for r in records]
    timing = [{"task": r["task"], "index": r["index"], "seconds": r["seconds"]} for r in records if "seconds" in r]
    atomic_write_text(out_dir / "episodes.jsonl", "".join(json.dumps(r) + "\n" for r in episodes))
    atomic_write_text(out_dir / "timing.jsonl", "".join(json.dumps(r) + "\n" for r in timing))
    atomic_write_text(out_dir / "summary.json", tables.to_json(summary))
    rows, cols = tables.summary_rows(summary)
    atomic_write_text(out_dir / "success.md", tables.summary_markdown(summary))
    atomic_write_text(out_dir / "success.csv", tables.to_csv(rows, cols))


def evaluate(
    run_dir: str | Path,
    ckpt: str = "last",
    tasks: list[str] | None = None,
    episodes: int | None = None,
    max_steps: int | None = None,
    workers: int | None = None,
    video: bool | None = None,
    device: str | None = None,
    seed: int | None = None,
    progress=None,
    batch_worlds: int | None = None,
    split: str = "test",
) -> tuple[dict, Path]:
    """Evaluate a run's checkpoint; writes :func:`eval_dir`'s directory (episodes.jsonl, timing.jsonl, summary.json,
    success.md/.csv: :func:`write_results`) and returns (summary, that directory). ``progress(done, total)`` is called
    after each episode (batched: each wave). ``split``: which episodes (:func:`stored_episodes`); ``episodes`` (default
    eval.episodes for test, every training/validation demo for train/val) caps them per task.

    ``seed`` (test split only; default the run's eval.seed): the base seed of the test episodes. Another seed's split is
    built (when missing or short) under ``<data.root>/test-seed<seed>/`` (:func:`seed_experiment`) and its results go to
    ``eval/<ckpt>-seed<seed>``, so the run's own ``eval/<ckpt>`` is never overwritten by them.

    ``batch_worlds`` (default ``eval.batch_worlds``) 0: episodes on CPU MuJoCo, split over ``workers`` processes (each with
    its own copy of the policy on the policy's device, a GPU included); K > 0: waves of K episodes as batched mujoco_warp worlds on the policy's device
    (:func:`run_batched`; ``workers`` unused)."""
    check_eval_args(episodes, max_steps, workers, seed, batch_worlds, split)  # before anything is read or loaded
    run_dir = Path(run_dir)
    exp = load_experiment(config_path(run_dir))
    tasks = tasks or exp.tasks
    seed = seed if seed is not None else exp.eval.seed
    episodes = episodes if episodes is not None else (exp.eval.episodes if split == "test" else 10**9)
    max_steps = max_steps if max_steps is not None else exp.eval.max_steps
    workers = workers if workers is not None else exp.eval.workers
    batch_worlds = batch_worlds if batch_worlds is not None else exp.eval.batch_worlds
    video = exp.eval.video if video is None else video
    from mgwarp.tasks import list_tasks
    from mgwarp.tasks.sim.batch import check_device, check_worlds

    unknown = [t for t in tasks if t not in list_tasks()]
    if unknown:
        raise ValueError(f"--tasks: expected names from {', '.join(list_tasks())}, got {', '.join(map(repr, unknown))}")
    check_worlds(batch_worlds)
    out_dir = eval_dir(run_dir, ckpt, split, seed, exp.eval.seed)
    check_writable(out_dir, "RUN")  # before any episode is run
    video_dir = out_dir / "videos" if video else None
    policy = Policy(run_dir, ckpt, device or exp.device, exp)  # load once here: a bad checkpoint fails before any physics
    if batch_worlds:
        check_device(warp_device(policy.device), "--device")  # so does a device Warp cannot batch worlds on
    episode_exp = seed_experiment(exp, seed) if split == "test" else exp
    specs = stored_episodes(episode_exp, tasks, episodes, split, config=str(config_path(run_dir)))
    records: list[dict] = []
    if batch_worlds:
        with torch_threads(1):
            records = run_batched(policy, specs, max_steps, batch_worlds, video_dir, progress)
    elif workers == 1:
        with torch_threads(1):
            for s in specs:
                records.append(run_episode(policy, s, max_steps, video_dir))
                if progress:
                    progress(len(records), len(specs))
    else:
        records = run_workers(run_dir, ckpt, specs, max_steps, workers, str(policy.device), video_dir, progress)
    order = {(s.task, s.index): i for i, s in enumerate(specs)}
    records.sort(key=lambda r: order[(r["task"], r["index"])])
    summary = tables.summarize(records)
    summary.update(run=str(run_dir), checkpoint=str(policy.path), checkpoint_step=policy.step, max_steps=max_steps, split=split)
    if split == "test":
        summary.update(seed=seed, test_split=str(Path(episode_exp.data.root) / "test"))
    write_results(out_dir, records, summary)
    return summary, out_dir


def seeds_dir(run_dir: Path, ckpt: str, seeds: list[int]) -> Path:
    """Where :func:`evaluate_seeds` writes the pooled results: ``eval/<ckpt>-seeds-<a>-<b>-...``."""
    return eval_root(run_dir) / f"{ckpt}-seeds-{'-'.join(map(str, seeds))}"


def evaluate_seeds(
    run_dir: str | Path,
    seeds: list[int],
    ckpt: str = "last",
    tasks: list[str] | None = None,
    episodes: int | None = None,
    max_steps: int | None = None,
    workers: int | None = None,
    video: bool | None = None,
    device: str | None = None,
    progress=None,
    batch_worlds: int | None = None,
) -> tuple[dict, Path, list[tuple[int, dict, Path]]]:
    """:func:`evaluate` on the test split of each base seed (each in its own :func:`eval_dir`), then the counts pooled
    over all of them (per task: the successes and episodes of every seed summed; categories and the Average from those,
    as :func:`~mgwarp.evaluation.tables.count_stats`), written to :func:`seeds_dir` (summary.json with ``per_seed``,
    success.md with one column per seed, success.csv). ``progress(seed, done, total)``.

    Returns (pooled summary, its directory, [(seed, summary, directory)])."""
    check_eval_args(episodes, max_steps, workers, None, batch_worlds, "test", seeds)
    run_dir = Path(run_dir)
    pooled_dir = seeds_dir(run_dir, ckpt, seeds)
    check_writable(pooled_dir, "RUN")
    results, records = [], []
    for sd in seeds:
        summary, out = evaluate(
            run_dir,
            ckpt,
            tasks,
            episodes,
            max_steps,
            workers,
            video,
            device,
            sd,
            progress=(lambda d, n, sd=sd: progress(sd, d, n)) if progress else None,
            batch_worlds=batch_worlds,
        )
        results.append((sd, summary, out))
        records += tables.read_records(out / "episodes.jsonl")
    pooled = tables.summarize(records)
    first = results[0][1]
    pooled.update(
        run=str(run_dir),
        checkpoint=first["checkpoint"],
        checkpoint_step=first["checkpoint_step"],
        max_steps=first["max_steps"],
        split="test",
        seeds=list(seeds),
        per_seed=[{"seed": sd, "dir": str(out), "test_split": s["test_split"], "stats": s["stats"]} for sd, s, out in results],
    )
    atomic_write_text(pooled_dir / "summary.json", tables.to_json(pooled))
    atomic_write_text(pooled_dir / "success.md", seeds_markdown(pooled))
    atomic_write_text(pooled_dir / "success.csv", seeds_csv(pooled))
    return pooled, pooled_dir, results


def _seed_cells(pooled: dict) -> list[tuple[str, list[str]]]:
    """(row name, [successes/episodes of each seed]) for the tasks, categories and Average of a pooled summary."""
    out = []
    for name, key in (
        [(t, ("tasks", t)) for t in pooled["stats"]["tasks"]]
        + [(f"[{c}]", ("categories", c)) for c in pooled["stats"]["categories"]]
        + [("Average", ("average", None))]
    ):
        cells = []
        for ps in pooled["per_seed"]:
            st = ps["stats"][key[0]] if key[1] is None else ps["stats"][key[0]].get(key[1])
            cells.append(f"{st['successes']}/{st['episodes']}" if st else "")
        out.append((name, cells))
    return out


def seeds_markdown(pooled: dict) -> str:
    """The pooled table of :func:`evaluate_seeds`: each seed's successes/episodes, then the pooled count, rate, interval."""
    seeds = [ps["seed"] for ps in pooled["per_seed"]]
    head = ["name", *(f"seed {sd}" for sd in seeds), "pooled", "success %", f"{tables.CONFIDENCE} interval"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(" --- " for _ in head) + "|"]
    for (name, cells), (_, count, pct, ci) in zip(_seed_cells(pooled), tables.text_rows(pooled)):
        lines.append("| " + " | ".join([name, *cells, count, pct, ci]) + " |")
    return (
        "\n".join(lines)
        + "\n\nPooled over the test splits of base seeds "
        + ", ".join(map(str, seeds))
        + ". "
        + tables.INTERVAL_NOTE
        + "\n"
    )


def seeds_csv(pooled: dict) -> str:
    rows, cols = tables.summary_rows(pooled)
    seeds = [ps["seed"] for ps in pooled["per_seed"]]
    for row, (_, cells) in zip(rows, _seed_cells(pooled)):
        for sd, c in zip(seeds, cells):
            k, n = c.split("/") if c else ("", "")
            row[f"seed {sd} successes"], row[f"seed {sd} episodes"] = k, n
    extra = [f"seed {sd} {w}" for sd in seeds for w in ("successes", "episodes")]
    return tables.to_csv(rows, cols + extra)


__all__ = ["check_eval_args", "eval_dir", "evaluate", "evaluate_seeds", "MAX_SEED", "parse_seeds", "seeds_dir", "write_results"]
