"""The pipeline's stages, one function each, that ``mg train``, ``mg quickstart`` and ``mg ablate`` all call (LeRobot's
one ``train(cfg)`` per stage): :func:`demos` -> a run directory (:func:`run_directory`) -> :func:`train` -> evaluation
(:func:`mgwarp.evaluation.evaluate.evaluate`, the evaluation stage itself). Each takes the experiment its command loaded
once. Whether a run starts, resumes or is already trained is decided here alone (:func:`train`)."""

from __future__ import annotations

from pathlib import Path

from mgwarp.config import absolute_paths, load_experiment
from mgwarp.schema import Experiment, train_split_episodes
from mgwarp.data.store import find_episodes, missing_episodes, refuse_corrupt, verify_split
from mgwarp.runs import config_path, create_run_dir, create_run_dir_at, latest_run, read_trained, write_trained


def demos(exp: Experiment, split: str = "train", *, refuse: str | None = None, log=print) -> None:
    """The experiment's ``split`` demos on disk and sound (the train split's count includes the validation demos).

    Stored files are verified first (sizes, checksums, values; cached by mtime). ``refuse`` (the command that rebuilds
    them): a corrupt or incomplete file is an error naming it and that command (``mg train`` never repairs data behind the
    user's back); without it they are rebuilt. Missing demos are made by the demo stage (:mod:`mgwarp.tasks.demos.record`, the
    code behind ``mg generate-demos``), imported only then: it loads Newton and Warp."""
    n = train_split_episodes(exp) if split == "train" else exp.eval.episodes
    root = Path(exp.data.root)
    bad = verify_split(root, split, exp.tasks, n)
    if refuse is not None:
        refuse_corrupt(bad, refuse)
    if bad or missing_episodes(root, split, exp.tasks, n):
        from mgwarp.tasks.demos.record import ensure_demos

        ensure_demos(exp, split, log=log, refuse=refuse)
    find_episodes(root, split, exp.tasks, n)


def run_directory(exp: Experiment, argv: list[str], *, at: Path | None = None, reuse_latest: bool = False) -> Path:
    """The directory a command trains in. ``at``: that one (``mg ablate``'s variants), made when missing. ``reuse_latest``
    (``mg quickstart``): the latest run of this experiment when its config is this one, never one with other settings.
    Otherwise a new ``<run_root>/<name>/<timestamp>/``."""
    if at is not None:
        return Path(at) if Path(at).exists() else create_run_dir_at(Path(at), exp, argv)
    if reuse_latest:
        run = latest_run(exp)
        if run is not None and absolute_paths(load_experiment(config_path(run))) == absolute_paths(exp):
            return run
    return create_run_dir(exp, argv)


def train(exp: Experiment, run: Path, *, again: bool = False, on_start=None) -> dict:
    """Train ``run`` to ``train.steps``, its time budget or Ctrl-C: from its newest good checkpoint when it has one (the
    trainer says which bad ones it passed over), else from step 0. A run that already ended (at ``train.steps``, or at its
    budget: ``trained.json``) is not trained again unless ``again`` (``mg train --resume``: continue it, with a new
    budget). ``on_start(trainer)`` runs before the first step. Returns :meth:`Trainer.run`'s summary (``status``
    ``finished``, ``time budget (N min) reached`` or ``interrupted``), or the stored one of a run already trained."""
    from mgwarp.checkpoint import resume_step  # torch: imported by a stage that trains, not by its callers' checks

    step = resume_step(run, log=lambda m: None)
    done = read_trained(run)
    if step >= exp.train.steps or (done is not None and done["step"] == step and not again):
        return {
            "status": done["status"] if done is not None and step < exp.train.steps else "finished",
            "step": step,
            "run_dir": str(run),
            "trained_before": True,
        }
    from mgwarp.training.trainer import Trainer

    trainer = Trainer(exp, run, resume=step > 0)
    if on_start is not None:
        on_start(trainer)
    summary = trainer.run()
    if summary["status"] != "interrupted" and trainer.dist.is_main:
        write_trained(run, summary["status"], summary["step"])
    return summary


def ended(summary: dict) -> bool:
    """Whether a :func:`train` summary is of a run that ran its course (all its steps, or its whole time budget)."""
    return summary["status"] == "finished" or summary["status"].startswith("time budget")


__all__ = ["demos", "ended", "run_directory", "train"]
