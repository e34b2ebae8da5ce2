"""The episodes an evaluation runs, read through the demo store: the stored test split of a base seed (built when missing
or short, integrity-checked like every split) or the training / validation demos' own (variation, seed)."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

from mgwarp.schema import Experiment
from mgwarp.data.episode import EpisodeFile
from mgwarp.data.store import find_episodes, split_base_seed

# mgwarp.tasks (Newton) is imported where a split must be built or checked: reading specs of a stored split needs none.

SPLITS = ("test", "train", "val")


@dataclass
class EpisodeSpec:
    task: str
    index: int
    variation: int
    seed: int


# ------------------------------------------------------------------------------------------------ test episodes


def stored_test_episodes(
    exp: Experiment, tasks: list[str], episodes: int, generate: bool = True, config: str = "RUN/config.yaml"
) -> list[EpisodeSpec]:
    """(task, index, variation, seed) of the first ``episodes`` stored test episodes per task.

    When the test split is missing or short, it is produced first through the demo generation code (as
    ``mg generate-demos --split test`` would), so ``mg eval`` runs on a fresh checkout.
    """
    from mgwarp.tasks.demos.record import ensure_demos  # Newton: imported when episodes are needed

    stored = split_base_seed(Path(exp.data.root), "test")
    if stored is not None and stored != exp.eval.seed:
        raise ValueError(
            f"--seed: the test split under {Path(exp.data.root) / 'test'} was built with base seed {stored}, "
            f"not eval.seed={exp.eval.seed}; mg eval builds and evaluates the split of that seed beside it, under "
            f"{seed_split_root(Path(exp.data.root), exp.eval.seed)} (seed_experiment)"
        )
    if generate:  # a corrupt stored test episode is refused here, naming it and the command that rebuilds it
        ensure_demos(
            exp,
            "test",
            tasks,
            episodes,
            refuse=f"mg generate-demos --config {config} --out {exp.data.root} --split test --seed {exp.eval.seed}",
        )
    files = find_episodes(exp.data.root, "test", tasks, episodes)
    specs = []
    for t in tasks:
        for i, p in enumerate(files[t]):
            with EpisodeFile(p) as f:
                specs.append(EpisodeSpec(t, i, f.variation, f.seed))
    return specs


def seed_split_root(root: Path, seed: int) -> Path:
    """Where the test episodes of base seed ``seed`` live for a run whose data root is ``root``: a data root of its own,
    ``<root>/test-seed<seed>/`` (holding the split ``test/`` as mg generate-demos --out writes it), beside the run's
    train/ and test/ splits."""
    return Path(root) / f"test-seed{seed}"


def seed_experiment(exp: Experiment, seed: int) -> Experiment:
    """A copy of ``exp`` whose test split is the one of base seed ``seed`` (eval.seed = seed): the run's own
    ``data.root/test`` when that split was built with ``seed`` (or records no seed and ``seed`` is the run's eval.seed),
    else :func:`seed_split_root`'s. That split is made, integrity-checked, extended and refused exactly as the run's own
    (:func:`stored_test_episodes`: the store's index.json records its base seed)."""
    root = Path(exp.data.root)
    stored = split_base_seed(root, "test")
    out = copy.deepcopy(exp)
    out.eval.seed = int(seed)
    if not (stored == seed or (stored is None and seed == exp.eval.seed)):
        out.data.root = str(seed_split_root(root, seed))
    return out


def stored_episodes(
    exp: Experiment, tasks: list[str], episodes: int | None, split: str = "test", config: str = "RUN/config.yaml"
) -> list[EpisodeSpec]:
    """The episodes ``mg eval --split`` runs: ``test`` the stored test episodes (:func:`stored_test_episodes`); ``train`` the
    training demos' own (variation, seed), episodes 0 .. data.train_episodes-1 of the train split (can the policy do what it
    was shown?); ``val`` the held-out validation demos', the next data.val_episodes. ``episodes`` caps the count per task
    (None: all of that split's). The train and val demos must exist (the run trained on them)."""
    if split not in SPLITS:
        raise ValueError(f"--split: expected one of {', '.join(SPLITS)}, got {split!r}")
    if split == "test":
        return stored_test_episodes(exp, tasks, episodes if episodes is not None else exp.eval.episodes, config=config)
    n, m = exp.data.train_episodes, exp.data.val_episodes
    lo, hi = (0, n) if split == "train" else (n, n + m)
    if hi == lo:
        raise ValueError("--split val: the run has no validation demos (data.val_episodes=0)")
    hi = min(hi, lo + episodes) if episodes is not None else hi
    from mgwarp.tasks.demos.record import check_scene_draw  # Newton: imported when episodes are needed

    check_scene_draw(exp.data.root, "train", f"evaluated with --split {split}")
    files = find_episodes(exp.data.root, "train", tasks, hi)
    specs = []
    for t in tasks:
        for i, p in enumerate(files[t][lo:hi], start=lo):
            with EpisodeFile(p) as f:
                specs.append(EpisodeSpec(t, i, f.variation, f.seed))
    return specs


__all__ = ["EpisodeSpec", "seed_experiment", "seed_split_root", "SPLITS", "stored_episodes", "stored_test_episodes"]
