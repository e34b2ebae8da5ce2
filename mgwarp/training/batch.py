"""A training step's inputs: the frozen encoders, the loss weights of a step, and :func:`prepare_batch` (collated dataset
items -> augmented agent inputs, action labels and render targets). Shared by the training loop and the validation pass."""

from __future__ import annotations

import numpy as np
import torch

from mgwarp.schema import Experiment
from mgwarp.kernels import upload
from mgwarp.models.actions import ActionSpace
from mgwarp.models.language import make_frozen_language
from mgwarp.observation import batch_frames, policy_inputs
from mgwarp.models.semantic import TeacherCache, make_teacher
from mgwarp.timing import NO_TIMER

from .augment import sample_transform, transform_action, transform_points, transform_viewmat


def loss_weights(exp: Experiment, step: int) -> dict[str, float]:
    """The λ of each render term at ``step``; L_dyna is 0 during the deformation predictor's warm-up."""
    return {"geo": exp.loss.geo, "sem": exp.loss.sem, "dyna": exp.loss.dyna if step >= exp.train.dyna_warmup else 0.0}


class FrozenEncoders:
    """The frozen language encoder (always; its precomputed features when ``model.language_features`` names a file) and
    semantic teacher (only when L_sem is on), with their caches."""

    def __init__(self, exp: Experiment, device: torch.device):
        m = exp.model
        self.language = make_frozen_language(m.language_encoder, m.language_tokens, m.language_features)
        self.teacher = None
        if exp.loss.sem > 0:
            self.teacher = TeacherCache(make_teacher(exp.model.semantic_teacher).to(device), exp.model.semantic_channels)


def prepare_batch(
    batch: dict,
    exp: Experiment,
    step: int,
    frozen: FrozenEncoders,
    device,
    weights: dict,
    timer=NO_TIMER,
    skip_actions=(),
    augment: bool = True,
):
    """Collated dataset items -> (agent inputs, action labels, render targets) on ``device``, augmented when enabled (and
    ``augment``: validation passes False).

    ``skip_actions``: the actions of the global batch's samples before this batch (DDP rank r > 0); their augmentation draws
    are replayed and discarded first, so each sample gets the transform a single process would draw for it.

    The observation becomes the agent's inputs through :func:`mgwarp.observation.policy_inputs` (every camera of
    ``data.input_cameras`` fused into the voxel grid), each sample's points moved by its augmentation transform.
    """
    with timer("prepare"):
        B = len(batch["instruction"])
        dev = torch.device(device)
        aug = exp.train.augment
        augment = augment and aug.enabled
        rng = np.random.default_rng([exp.train.seed, step, 1])
        if augment:
            for a in skip_actions:
                sample_transform(rng, np.asarray(a)[:3], exp.data.bounds, aug)
        transforms, actions, cur_vm, next_vm = [], [], [], []
        for b in range(B):
            a = batch["action"][b].numpy()
            T = sample_transform(rng, a[:3], exp.data.bounds, aug) if augment else np.eye(4)
            transforms.append(T)
            actions.append(transform_action(a, T))
            cur_vm.append(transform_viewmat(batch["cur_viewmat"][b].numpy(), T))
            next_vm.append(transform_viewmat(batch["next_viewmat"][b].numpy(), T))
        inputs = policy_inputs(
            batch_frames(batch, exp.data.input_cameras),
            batch["proprio"],
            frozen.language.encode(batch["instruction"]),
            exp.data.input_cameras,
            exp.data.bounds,
            exp.model.voxel_size,
            dev,
            transform=lambda p, b: transform_points(p, transforms[b]),
        )
        space = ActionSpace.of(exp)
        enc = [space.encode(a) for a in actions]
        labels = {
            k: upload(np.stack([e[k] for e in enc]), dev, None) for k in ("trans", "trans_offset", "rot", "grip", "collide")
        }
        act = np.stack(actions)
        f32 = lambda x: upload(np.asarray(x), dev)  # noqa: E731
        inputs |= {
            "cur_viewmat": f32(np.stack(cur_vm))[:, None],
            "cur_K": upload(batch["cur_K"], dev)[:, None],
            "next_viewmat": f32(np.stack(next_vm))[:, None],
            "next_K": upload(batch["next_K"], dev)[:, None],
            "action": f32(np.concatenate([act[:, :7], act[:, 7:8]], 1)),
        }
        targets = {
            "cur_rgb": upload(batch["cur_rgb"], dev, None).float() / 255.0,
            "next_rgb": upload(batch["next_rgb"], dev, None).float() / 255.0,
            "has_cur": upload(batch["has_cur"], dev, None),
            "has_next": upload(batch["has_next"], dev, None),
        }
        if weights.get("sem", 0) > 0:
            assert frozen.teacher is not None  # FrozenEncoders makes it whenever L_sem is on
            keys = [tuple(int(x) for x in k) for k in batch["cur_key"]]
            targets["teacher"] = frozen.teacher.get(keys, targets["cur_rgb"])
    return inputs, labels, targets


__all__ = ["FrozenEncoders", "loss_weights", "prepare_batch"]
