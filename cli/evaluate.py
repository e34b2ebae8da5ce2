"""``mg eval``, ``mg ablate`` and ``mg render``: closed-loop evaluation, the paper's ablation table, Fig. 5 renders."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import guarded, not_built


def register(app: typer.Typer) -> None:
    app.command("eval", help="Run a trained policy closed-loop in Newton on the stored test episodes; write success tables.")(evaluate)
    app.command("ablate", help="Train and evaluate the loss variants of the paper's Table 2 and print the table.")(ablate)
    app.command("render", help="Ground truth | current render | predicted future render for keyframes of a demo, with PSNR.")(render)


@guarded("eval")
def evaluate(
    run: Path = typer.Argument(..., help="Run directory written by mg train."),
    ckpt: str = typer.Option("last", "--ckpt", help="last, best, or a step number."),
    tasks: str = typer.Option(None, "--tasks", help="Comma-separated tasks (default: the run's tasks)."),
    episodes: int = typer.Option(None, "--episodes", help="Episodes per task (default: the config's eval.episodes)."),
    max_steps: int = typer.Option(None, "--max-steps", help="Keyframe steps per episode (default: eval.max_steps)."),
    seed: int = typer.Option(None, "--seed", help="Evaluation seed (default: eval.seed)."),
    workers: int = typer.Option(None, "--workers", help="Parallel workers."),
    video: bool = typer.Option(False, "--video", help="Write a video per episode."),
) -> None:
    not_built("eval", "closed-loop evaluation", 7)


@guarded("ablate")
def ablate(
    losses: str = typer.Option("geo,sem,dyna", "--losses", help="Loss terms to ablate, comma-separated."),
    config: str = typer.Option("manigaussian", "--config", help="Experiment YAML file or shipped name."),
    seeds: str = typer.Option("0", "--seeds", help="Comma-separated training seeds."),
    workers: int = typer.Option(1, "--workers", help="Variants trained at once."),
    backend: str = typer.Option("local", "--backend", help="local or ray."),
) -> None:
    not_built("ablate", "ablation", 7)


@guarded("render")
def render(
    run: Path = typer.Argument(..., help="Run directory written by mg train."),
    episode: Path = typer.Option(..., "--episode", help="Episode HDF5 file."),
    views: str = typer.Option(None, "--views", help="Comma-separated supervision view indices."),
    out: Path = typer.Option(None, "--out", help="Output directory."),
) -> None:
    not_built("render", "render", 7)
