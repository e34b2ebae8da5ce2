"""``mg train exp.yaml [key=value ...] [--resume RUN] [--gpus N]``: the PerceiverIO policy with ManiGaussian's Gaussian world model.

``--gpus N`` (N > 1) launches ``torchrun --standalone --nproc_per_node=N -m mgwarp.cli train ...`` with the same arguments: one
process per GPU (per CPU process with gloo when the experiment's device is cpu), ``train.batch_size`` per process, so the
effective batch is N times it. Running that torchrun line directly works the same. Rank 0 makes the run directory and tells
the other ranks its path (a broadcast string); it alone writes logs, previews and checkpoints.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from ._common import guarded, start_warp


def register(app: typer.Typer) -> None:
    app.command(
        "train", help="Train the PerAct-style policy with ManiGaussian's Gaussian world model (mg train exp.yaml key=value ...)."
    )(train)


def ensure_demos(exp, config: str) -> None:
    """The demo stage for training (:func:`mgwarp.stages.demos`): a corrupt stored file is refused, naming it and the
    command that rebuilds it (exit 2); missing ones are made."""
    from mgwarp import stages

    stages.demos(
        exp,
        "train",
        refuse=f"mg generate-demos --config {config} --out {exp.data.root} --split train",
        log=lambda m: print(f"mg train: {m}", file=sys.stderr),
    )


def check_outputs(exp, run: Path | None) -> None:
    """Where the run writes (its directory, or run_root for a new one) must be writable, before any demo or step."""
    from mgwarp.io import check_writable
    from mgwarp.runs import checkpoints_dir

    if run is not None:
        check_writable(checkpoints_dir(run), "--resume")
    else:
        check_writable(Path(exp.run_root) / exp.name, "run_root")


@guarded("train")
def train(
    experiment: str = typer.Argument(..., help="Experiment YAML file, or a shipped name (quick, manigaussian)."),
    overrides: list[str] = typer.Argument(None, help="Dotted overrides, e.g. optim.lr=1e-4 tasks=[open_drawer,slide_block]."),
    resume: Path = typer.Option(None, "--resume", help="Continue this run directory (its config.yaml; overrides still apply)."),
    gpus: int = typer.Option(
        None,
        "--gpus",
        help="Train with N processes under torchrun (DDP, one GPU each; gloo processes when device=cpu). "
        "train.batch_size is per process: the effective batch is N times it.",
    ),
) -> None:
    # Everything checkable without Warp or torch comes first (config and mgwarp.runs import neither): a bad experiment
    # file or override is one line in a fraction of a second.
    from mgwarp.config import load_experiment
    from mgwarp.runs import config_path, open_run_dir

    if gpus is not None and gpus < 1:
        raise ValueError(f"--gpus: expected at least 1, got {gpus}")
    if resume is not None:
        run = open_run_dir(resume)
        exp = load_experiment(config_path(run), overrides or [])
        config = str(config_path(run))
    else:
        exp = load_experiment(experiment, overrides or [])
        config = experiment
    check_outputs(exp, run if resume is not None else None)

    from mgwarp.kernels import BACKEND

    if BACKEND == "warp":  # MGWARP_KERNELS=torch (or no warp-lang): training imports neither Warp nor Newton
        start_warp()
    from mgwarp.checkpoint import LAST, checkpoint_candidates
    from mgwarp.runs import checkpoints_dir, metrics_path
    from mgwarp.training import distributed

    if resume is not None and not checkpoint_candidates(run):
        raise FileNotFoundError(f"--resume: {run} has no checkpoint yet (expected {checkpoints_dir(run) / LAST})")
    info = distributed.from_env()
    if gpus is not None and info.enabled and gpus != info.world_size:
        raise ValueError(
            f"--gpus {gpus}: already running under torchrun with WORLD_SIZE={info.world_size}; drop --gpus or make them equal"
        )

    if gpus is not None and gpus > 1 and not info.enabled:  # the launcher: check, make the demos once, then torchrun
        distributed.check_gpus(gpus, exp.device)
        ensure_demos(exp, config)
        argv = ["train", experiment, *(overrides or [])] + (["--resume", str(resume)] if resume is not None else [])
        print(f"mg train: launching {gpus} processes: {' '.join(distributed.torchrun_command(gpus, argv))}", file=sys.stderr)
        rc = distributed.launch(gpus, argv)
        if rc != 0:
            raise typer.Exit(rc)
        return

    info, device = distributed.setup(exp.device)
    try:
        if info.is_main:
            ensure_demos(exp, config)
        distributed.barrier(info)  # the other ranks wait for demos rank 0 may be generating

        from mgwarp import stages
        from mgwarp.data.dataset import sampling_summary

        if resume is None:
            made = str(stages.run_directory(exp, ["mg", "train", experiment, *(overrides or [])])) if info.is_main else None
            run = Path(distributed.broadcast_str(made, info, device))

        def header(trainer) -> None:
            if not info.is_main:
                return
            procs = f" x {info.world_size} processes (DDP, {'NCCL' if device.type == 'cuda' else 'gloo'})" if info.enabled else ""
            print(
                f"mg train: run {run} on {trainer.device}{procs}, step {trainer.step} of {exp.train.steps}, {len(trainer.dataset)} samples",
                file=sys.stderr,
            )
            for line in sampling_summary(
                trainer.dataset, exp.train.batch_size, exp.train.steps, info.world_size, exp.data.task_weights
            ):
                print(f"mg train: {line}", file=sys.stderr)
            v = trainer.validator
            print(
                "mg train: "
                + (
                    f"validation every {exp.train.val_every} steps on {len(v)} keyframe samples of {exp.data.val_episodes} "
                    f"held-out demo(s) per task (train split episodes {exp.data.train_episodes}.."
                    f"{exp.data.train_episodes + exp.data.val_episodes - 1}); checkpoints/best.safetensors is the best"
                    if v is not None
                    else "no validation (train.val_every or data.val_episodes is 0): --ckpt best is the last"
                ),
                file=sys.stderr,
            )

        summary = stages.train(exp, run, again=True, on_start=header)
    finally:
        distributed.cleanup()
    if summary["status"] == "interrupted":
        if info.is_main:
            print(
                f"mg train: interrupted at step {summary['step']}; checkpoint written. Continue with: mg train {experiment} --resume {run}"
                + (f" --gpus {info.world_size}" if info.enabled else ""),
                file=sys.stderr,
            )
        raise typer.Exit(130)
    if info.is_main and summary["status"].startswith("time budget"):
        print(
            f"mg train: {summary['status']} at step {summary['step']} of {exp.train.steps}; checkpoint written. "
            f"Continue with: mg train {experiment} --resume {run}",
            file=sys.stderr,
        )
    if info.is_main:
        print(f"mg train: finished {summary['step']} steps; checkpoints in {checkpoints_dir(run)}, logs in {metrics_path(run)}")
