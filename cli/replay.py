"""``mg replay``: the action-space ceiling — expert keyframe actions executed raw and through the policy's decode path."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ._common import guarded


def register(app: typer.Typer) -> None:
    app.command(
        "replay",
        help="Execute demos' keyframe actions closed-loop, raw and encoded -> decoded as a perfect policy "
        "would output them (the action-space ceiling); a table per task and JSON.",
    )(replay)


def parse_seeds(text: str) -> list[int]:
    """'1000-1024' or '5,7,9' -> seeds; one line naming --seeds when malformed."""
    try:
        seeds: list[int] = []
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                seeds.extend(range(a, b + 1))
            elif part:
                seeds.append(int(part))
    except ValueError:
        seeds = []
    if not seeds or min(seeds) < 0:
        raise ValueError(f"--seeds: expected non-negative seeds as 'A-B' or 'a,b,c', got {text!r}")
    return seeds


@guarded("replay")
def replay(
    config: str = typer.Option(
        "manigaussian",
        "--config",
        help="Experiment (YAML path or shipped name): its grid, bounds, rotation resolution, eval.max_steps and data.root.",
    ),
    split: str = typer.Option("train", "--split", help="Stored demos to replay: train or test."),
    tasks: str = typer.Option(None, "--tasks", help="Comma-separated tasks or 'all' (default: the experiment's)."),
    episodes: int = typer.Option(None, "--episodes", help="Stored demos per task (default: all of the split's)."),
    seeds: str = typer.Option(
        None,
        "--seeds",
        help="Instead of stored demos: fresh expert runs on these seeds ('A-B' or "
        "'a,b,c'; variation = seed mod the variation count), recorded without rendering.",
    ),
    mode: str = typer.Option("both", "--mode", help="raw, decoded or both."),
    max_steps: int = typer.Option(None, "--max-steps", help="Keyframe steps per episode (default: eval.max_steps)."),
    workers: int = typer.Option(1, "--workers", help="Worker processes."),
    out: Path = typer.Option(None, "--out", help="JSON file (default: <data.root>/replay_<split or fresh>.json)."),
) -> None:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
    from rich.table import Table

    from mgwarp.config import load_experiment
    from mgwarp.evaluation.replay import fresh_jobs, run_replays, stored_jobs, summarize
    from mgwarp.io import atomic_write_text
    from mgwarp.tasks import list_tasks

    from .demos import _parse_tasks

    exp = load_experiment(config)
    modes = {"both": ("raw", "decoded"), "raw": ("raw",), "decoded": ("decoded",)}.get(mode)
    if modes is None:
        raise ValueError(f"--mode: expected raw, decoded or both, got {mode!r}")
    if split not in ("train", "test"):
        raise ValueError(f"--split: expected train or test, got {split!r}")
    for name, v in (("--episodes", episodes), ("--max-steps", max_steps), ("--workers", workers)):
        if v is not None and v < 1:
            raise ValueError(f"{name}: expected >= 1, got {v}")
    task_names = _parse_tasks(tasks, list_tasks()) if tasks else list(exp.tasks)
    if seeds is not None:
        jobs, source = fresh_jobs(task_names, parse_seeds(seeds)), "fresh"
    else:
        root = Path(exp.data.root) / split
        if not root.is_dir():
            raise FileNotFoundError(
                f"--split: no demos under {root} (mg generate-demos --config {config} --split {split}, "
                f"or --seeds for fresh expert runs)"
            )
        jobs, source = stored_jobs(exp, split, task_names, episodes if episodes is not None else 10**9), split
    out = Path(out) if out is not None else Path(exp.data.root) / f"replay_{source}.json"
    console = Console()
    with Progress(
        TextColumn("[bold]replay[/]"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), console=console
    ) as bar:
        tid = bar.add_task("replay", total=len(jobs))
        records = run_replays(jobs, exp, modes, max_steps, workers, progress=lambda d, n: bar.update(tid, completed=d, total=n))
    summary = summarize(records, modes)
    steps = max_steps if max_steps is not None else exp.eval.max_steps
    table = Table(
        title=f"action-space ceiling — {source} episodes, {exp.model.voxel_size}^3 voxels, "
        f"{exp.model.rotation_resolution:g} deg bins, {steps} steps"
    )
    for c in ["task", "episodes", "keyframes (mean/max)", *(f"{m} %" for m in modes)]:
        table.add_column(c, justify="left" if c == "task" else "right")
    if len(modes) == 2:
        table.add_column("decoded diverges at (keyframe: count)")
    table.add_column(f"why {modes[-1]} failed")
    for t, row in summary.items():
        cells = [
            t,
            f"{row['episodes']}" + (f" (+{row['expert_failures']} expert failed)" if row["expert_failures"] else ""),
            f"{row['keyframes_mean']}/{row['keyframes_max']}",
            *(f"{row[f'{m}_success']}" for m in modes),
        ]
        if len(modes) == 2:
            cells.append(", ".join(f"{k}: {v}" for k, v in sorted(row["decoded_diverges_at"].items())) or "-")
        cells.append("; ".join(f"{k} ({v})" for k, v in row[f"{modes[-1]}_failures"].items()) or "-")
        table.add_row(*cells)
    console.print(table)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        out,
        json.dumps(
            {
                "config": str(config),
                "source": source,
                "max_steps": steps,
                "voxel_size": exp.model.voxel_size,
                "rotation_resolution": exp.model.rotation_resolution,
                "bounds": list(exp.data.bounds),
                "summary": summary,
                "episodes": records,
            },
            indent=1,
        ),
    )
    console.print(f"per-episode records: {out}")
