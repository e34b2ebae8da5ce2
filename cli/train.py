"""``mg train exp.yaml [key=value ...] [--resume RUN]``: the PerceiverIO policy with ManiGaussian's Gaussian world model."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from ._common import StageNotBuilt, guarded


def register(app: typer.Typer) -> None:
    app.command("train", help="Train the PerAct-style policy with ManiGaussian's Gaussian world model (mg train exp.yaml key=value ...).")(
        train
    )


def ensure_demos(exp) -> None:
    """Training demos present, or made now by the demo stage (the function ``mg generate-demos`` runs), or a clear error."""
    import tempfile

    from mgwarp.config import dump_yaml
    from mgwarp.data.dataset import find_episodes

    try:
        find_episodes(exp.data.root, "train", exp.tasks, exp.data.train_episodes)
        return
    except FileNotFoundError as e:
        try:
            from .demos import generate_demos
            from mgwarp.tasks.demos import generate_one  # noqa: F401  (the demo stage exists)
        except ImportError:
            raise StageNotBuilt(f"mg train: {e}. (The demo generation stage, issue #4, is not built yet; nothing was trained.)") from None
        print(f"mg train: {e}; generating them now", file=sys.stderr)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "experiment.yaml"
        cfg.write_text(dump_yaml(exp))  # the resolved experiment, overrides included
        generate_demos(config=cfg, tasks=",".join(exp.tasks), episodes=exp.data.train_episodes, split="train",
                       out=Path(exp.data.root), seed=exp.data.seed, workers=exp.data.workers, cameras=None)
    find_episodes(exp.data.root, "train", exp.tasks, exp.data.train_episodes)


@guarded("train")
def train(
    experiment: str = typer.Argument(..., help="Experiment YAML file, or a shipped name (quick, manigaussian)."),
    overrides: list[str] = typer.Argument(None, help="Dotted overrides, e.g. optim.lr=1e-4 tasks=[open_drawer,slide_block]."),
    resume: Path = typer.Option(None, "--resume", help="Continue this run directory (its config.yaml; overrides still apply)."),
) -> None:
    from mgwarp.config import load_experiment
    from mgwarp.runs import create_run_dir, open_run_dir

    if resume is not None:
        run = open_run_dir(resume)
        if not (run / "checkpoints" / "last.safetensors").is_file():
            raise FileNotFoundError(f"--resume: {run} has no checkpoint yet (expected {run / 'checkpoints' / 'last.safetensors'})")
        exp = load_experiment(run / "config.yaml", overrides or [])
    else:
        exp = load_experiment(experiment, overrides or [])
    ensure_demos(exp)

    from mgwarp.training.trainer import Trainer

    if resume is None:
        run = create_run_dir(exp, ["mg", "train", experiment, *(overrides or [])])
    trainer = Trainer(exp, run, resume=resume is not None)
    print(f"mg train: run {run} on {trainer.device}, step {trainer.step} of {exp.train.steps}, {len(trainer.dataset)} samples", file=sys.stderr)
    summary = trainer.run()
    if summary["status"] == "interrupted":
        print(f"mg train: interrupted at step {summary['step']}; checkpoint written. Continue with: mg train {experiment} --resume {run}", file=sys.stderr)
        raise typer.Exit(130)
    print(f"mg train: finished {summary['step']} steps; checkpoints in {run / 'checkpoints'}, logs in {run / 'metrics.csv'}")
