"""``mg train exp.yaml [key=value ...]``: the policy with the Gaussian world model."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import guarded, not_built


def register(app: typer.Typer) -> None:
    app.command("train", help="Train the PerAct-style policy with ManiGaussian's Gaussian world model (mg train exp.yaml key=value ...).")(
        train
    )


@guarded("train")
def train(
    experiment: str = typer.Argument(..., help="Experiment YAML file, or a shipped name (quick, manigaussian)."),
    overrides: list[str] = typer.Argument(None, help="Dotted overrides, e.g. optim.lr=1e-4 tasks=[open_drawer,slide_block]."),
    resume: Path = typer.Option(None, "--resume", help="Continue this run directory instead of starting a new one."),
) -> None:
    from mgwarp.config import load_experiment

    load_experiment(experiment, overrides or [])  # bad files and keys are reported even before the stage exists
    not_built("train", "model + training", 6)
