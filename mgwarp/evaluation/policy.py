"""The trained policy in closed loop: a run's checkpoint on one device, one frame of its input cameras + proprioception +
instruction -> the RLBench action [9], built as training builds its inputs; non-finite logits raise instead of acting."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mgwarp.checkpoint import checkpoint_path, load_checkpoint
from mgwarp.config import load_experiment
from mgwarp.schema import Experiment, validation_enabled
from mgwarp.device import resolve_device
from mgwarp.models.actions import ActionSpace
from mgwarp.models.agent import ManiGaussianAgent
from mgwarp.models.language import make_language_encoder
from mgwarp.observation import policy_inputs
from mgwarp.rig import camera_order
from mgwarp.runs import config_path

NON_FINITE = "non-finite policy output"


class NonFinitePolicyOutput(ArithmeticError):
    """The policy's logits held NaN or inf: the episode fails with reason NON_FINITE instead of acting on garbage."""


_warned_non_finite = False


def warn_non_finite(where: str) -> None:
    global _warned_non_finite
    if not _warned_non_finite:
        _warned_non_finite = True
        import warnings

        warnings.warn(
            f"{NON_FINITE} ({where}): the episode is marked failed with reason {NON_FINITE!r}; "
            "further occurrences are only recorded in episodes.jsonl",
            RuntimeWarning,
            stacklevel=2,
        )


class Policy:
    """A trained agent on one device: RGB-D of its input cameras + proprio + instruction -> RLBench action [9].

    ``cameras``: the experiment's input cameras in order (front first, :func:`~mgwarp.rig.camera_order`); :meth:`act`
    takes one frame of them and builds the inputs as training does (:func:`mgwarp.observation.policy_inputs`).
    """

    def __init__(self, run_dir: Path, ckpt: str, device: str = "cpu", exp: Experiment | None = None):
        self.exp = exp if exp is not None else load_experiment(config_path(run_dir))  # exp: the caller's, loaded once
        self.device = resolve_device(device)
        self.path = checkpoint_path(run_dir, ckpt, validation_enabled(self.exp))
        self.language = make_language_encoder(self.exp.model.language_encoder, self.exp.model.language_tokens)
        self.model = ManiGaussianAgent(self.exp, self.language.dim).to(self.device)
        self.step = load_checkpoint(self.path, self.model, restore_rng=False)
        self.model.eval()
        self.cameras = camera_order(self.exp.data.input_cameras)
        self.space = ActionSpace.of(self.exp)  # what the logits decode through
        self._lang: dict[str, torch.Tensor] = {}

    def lang(self, instruction: str) -> torch.Tensor:
        """The instruction's language embedding [1, L, E] on the policy's device (cached per instruction)."""
        if instruction not in self._lang:
            self._lang[instruction] = self.language.encode([instruction]).to(self.device)
        return self._lang[instruction]

    def inputs(self, frames: dict, proprio: np.ndarray, instruction: str) -> dict:
        """One frame of the input cameras (:mod:`mgwarp.observation`) + proprio [4] + instruction -> the agent's inputs."""
        exp = self.exp
        return policy_inputs(
            frames,
            np.asarray(proprio, np.float32)[None],
            self.lang(instruction),
            self.cameras,
            exp.data.bounds,
            exp.model.voxel_size,
            self.device,
        )

    @torch.no_grad()
    def act(self, frames: dict, proprio: np.ndarray, instruction: str) -> np.ndarray:
        """One frame of the input cameras (:func:`~mgwarp.observation.live_frames`,
        :func:`~mgwarp.observation.episode_frames`) + proprio [4] + instruction -> RLBench action [9]."""
        out = self.model(self.inputs(frames, proprio, instruction))
        bad = [k for k in ("trans", "rot", "grip", "collide") if not bool(torch.isfinite(out[k]).all())]
        if bad:
            raise NonFinitePolicyOutput(f"{', '.join(bad)} logits of checkpoint {self.path}")
        return self.space.predicted(out)


__all__ = ["NON_FINITE", "NonFinitePolicyOutput", "Policy", "warn_non_finite"]
