"""The scene-group experiment of docs/results.md (issue 16, runs P1, P2, R3): `mg` with train-split demos in groups that
share one scene, each group recorded under every variation of the task, so the instruction and not the scene decides the
target. Not a shipped option: it patches two functions for this process only.

- ``tasks.base.episode_rng`` ignores the variation, so (variation, seed) pairs with one seed share a scene;
- ``tasks.demos.plan_episode`` gives train-split episode k the variation k mod V and the seed of group k // V.

    python bench/scene_groups.py generate-demos --config configs/cpu_learn.yaml --split train --episodes 22 --workers 1 --out DIR
    python bench/scene_groups.py eval RUN --ckpt last --split train --workers 1   # the training seeds' own scenes

Every process that rebuilds such a training scene needs the patch (so ``--workers 1``: worker processes would not carry
it). The test split and plain ``mg eval RUN`` are unaffected: their scenes are drawn as usual.
"""

from __future__ import annotations

import sys

import numpy as np

import mgwarp.tasks.base as base
import mgwarp.tasks.demos as demos

_plan = demos.plan_episode
_episode_rng = base.episode_rng


def _scene_rng(task_name: str, variation: int, seed: int) -> np.random.Generator:
    return _episode_rng(task_name, 0, seed)  # every variation draws variation 0's scene


def _grouped_plan(task_name: str, base_seed: int, index: int, attempt: int, split: str = "train") -> tuple[int, int]:
    if split != "train":
        return _plan(task_name, base_seed, index, attempt, split)
    v = demos.get_task(task_name).variation_count
    return index % v, demos.derive_seed(base_seed, task_name, index // v, attempt, split)


if __name__ == "__main__":
    base.episode_rng = _scene_rng
    demos.plan_episode = _grouped_plan
    from mgwarp.cli.app import main

    sys.argv = ["mg"] + sys.argv[1:]
    main()
