"""``mg generate-demos`` and ``mg inspect``: Newton tasks -> expert demonstrations on disk (HDF5)."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import guarded, not_built


def register(app: typer.Typer) -> None:
    app.command("generate-demos", help="Build tasks in Newton and record expert demonstrations (one HDF5 file per episode).")(
        generate_demos
    )
    app.command("inspect", help="Contact sheet of a demo's keyframes (front + supervision views, depth) and a text summary.")(inspect)


@guarded("generate-demos")
def generate_demos(
    config: Path = typer.Option(None, "--config", help="Experiment YAML; its data and tasks sections give the defaults below."),
    tasks: str = typer.Option(None, "--tasks", help="Comma-separated task names, or 'all'."),
    episodes: int = typer.Option(None, "--episodes", help="Episodes per task."),
    split: str = typer.Option("train", "--split", help="train or test."),
    out: Path = typer.Option(None, "--out", help="Dataset root directory."),
    seed: int = typer.Option(None, "--seed", help="Base seed; episode k of a task uses a seed derived from it."),
    workers: int = typer.Option(None, "--workers", help="Worker processes."),
    cameras: str = typer.Option(None, "--cameras", help="Extra input cameras (left_shoulder,right_shoulder,wrist)."),
) -> None:
    not_built("generate-demos", "task physics / demo generation", 4)


@guarded("inspect")
def inspect(
    file: Path = typer.Argument(..., help="An episode HDF5 file written by mg generate-demos."),
    out: Path = typer.Option(None, "--out", help="Where to write the contact sheet PNG."),
) -> None:
    not_built("inspect", "task physics / demo generation", 4)
