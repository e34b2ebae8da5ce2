"""What the policy sees: one observation (an episode frame, a training batch or a live frame of the simulator) -> the agent's
inputs, with the proprioception (gripper, fingers, the time channel). The one pipeline behind training, validation, ``mg eval``,
``mg render``, ``mg view --gaussians`` and ``mg info``; the training dataset builds its samples' proprioception with it too.

For each input camera, in :func:`~mgwarp.rig.camera_order` (front first): RGB uint8 -> [-1, 1] (as ManiGaussian),
forward depth (metres) lifted to world points through K and the inverse of the world-to-camera ``viewmat``; every camera's
points are fused into one cloud per sample (concatenated, front first, as PerAct fuses its cameras) and voxelized over
``data.bounds`` into the D^3 grid; the proprioception and the instruction's language embedding come along. The Gaussian
regressor's ``points``/``valid`` (one per pixel) are the front camera's alone.

A frame is a mapping ``{camera: {"rgb": [B,H,W,3] uint8, "depth": [B,H,W] metres, "K": [B,3,3], "viewmat": [B,4,4]}}``
(numpy or torch, on the host); :func:`batch_frames`, :func:`episode_frames` and :func:`live_frames` build one.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import torch

from mgwarp.rig import camera_order
from mgwarp.data.episode import Episode
from mgwarp.kernels import invert_rigid, lift_points, upload
from mgwarp.kernels.voxelize import voxelize

FINGER_MAX = 0.04  # metres; finger positions are clipped to [0, 0.04] in the proprioception


def time_feature(step: int, max_steps: int) -> float:
    if max_steps < 2:
        raise ValueError(f"eval.max_steps: expected >= 2 for the proprioception's time channel, got {max_steps}")
    return float(np.clip((1.0 - step / (max_steps - 1)) * 2.0 - 1.0, -1.0, 1.0))


def proprioception(gripper_open: float, fingers, step: int, max_steps: int) -> np.ndarray:
    """[4]: gripper open, two finger positions clipped to [0, 0.04] m, the walk step scaled to [-1, 1]."""
    f = np.clip(np.asarray(fingers, np.float64), 0.0, FINGER_MAX)
    return np.array([float(gripper_open), f[0], f[1], time_feature(step, max_steps)], np.float32)


FRAME_KEYS = ("rgb", "depth", "K", "viewmat")


def rgb_to_unit(rgb: torch.Tensor) -> torch.Tensor:
    """uint8 RGB -> float in [-1, 1], ManiGaussian's colour range for the voxel grid and the Gaussians' inputs."""
    return rgb.float() / 127.5 - 1.0


def batch_frames(batch: Mapping, cameras) -> dict[str, dict]:
    """The frame of a collated dataset batch (``<camera>_rgb`` ... keys, :class:`~mgwarp.data.dataset.DemoDataset`)."""
    return {c: {k: batch[f"{c}_{k}"] for k in FRAME_KEYS} for c in camera_order(cameras)}


def episode_frames(ep: Episode, frame: int, cameras) -> dict[str, dict]:
    """Frame ``frame`` of a stored episode's input cameras, as a batch of one."""
    out = {}
    for c in camera_order(cameras):
        if c not in ep.cameras:
            raise ValueError(f"episode: the run's input camera {c!r} is not in this episode (it has {sorted(ep.cameras)})")
        cam = ep.cameras[c]
        vm = cam.viewmat[frame] if cam.viewmat.ndim == 3 else cam.viewmat  # the wrist camera moves: [T, 4, 4]
        out[c] = {
            "rgb": cam.rgb[frame][None],
            "depth": np.asarray(cam.depth[frame], np.float32)[None],
            "K": np.asarray(cam.K, np.float32)[None],
            "viewmat": np.asarray(vm, np.float32)[None],
        }
    return out


def live_frames(images: Mapping[str, tuple]) -> dict[str, dict]:
    """{camera: (rgb [H,W,3] uint8, depth [H,W] metres, K [3,3], viewmat [4,4])} of one live frame -> a frame (batch of one).
    The depth should be as a stored demo gives it back (:func:`~mgwarp.data.episode.as_stored_depth`)."""
    return {
        c: {
            "rgb": np.asarray(rgb)[None],
            "depth": np.asarray(depth, np.float32)[None],
            "K": np.asarray(K, np.float32)[None],
            "viewmat": np.asarray(vm, np.float32)[None],
        }
        for c, (rgb, depth, K, vm) in images.items()
    }


def episode_proprio(ep: Episode, frame: int, step: int, max_steps: int) -> np.ndarray:
    """The proprioception [4] at ``frame`` of a stored episode, ``step`` being the walk step (the time channel)."""
    return proprioception(float(ep.gripper_open[frame]), ep.finger_positions[frame], step, max_steps)


def policy_inputs(
    frames: Mapping[str, Mapping],
    proprio,
    lang: torch.Tensor,
    cameras,
    bounds,
    voxel_size: int,
    device,
    transform: Callable[[torch.Tensor, int], torch.Tensor] | None = None,
) -> dict[str, torch.Tensor]:
    """A frame (see the module docstring) + proprioception [B,4] + language embeddings [B,L,E] -> the agent's inputs on
    ``device``: :func:`observe`'s ``voxels``, ``points`` and ``valid``, with ``proprio`` and ``lang``."""
    dev = torch.device(device)
    return observe(frames, cameras, bounds, voxel_size, dev, transform) | {
        "proprio": upload(proprio, dev),
        "lang": upload(lang, dev, None),
    }


def observe(
    frames: Mapping[str, Mapping],
    cameras,
    bounds,
    voxel_size: int,
    device,
    transform: Callable[[torch.Tensor, int], torch.Tensor] | None = None,
) -> dict[str, torch.Tensor]:
    """A frame -> ``voxels`` [B,10,D,D,D] (every input camera fused), ``points`` [B,H*W,3] and ``valid`` [B,H*W] (the front
    camera's, for the Gaussian regressor) on ``device``.

    ``cameras``: the run's ``data.input_cameras`` (every one must be in ``frames``). ``transform(points [N,3], b)``: applied
    to sample b's points of every camera before fusing (training's SE(3) augmentation); the returned ``points`` are the
    transformed front points.
    """
    dev = torch.device(device)
    order = camera_order(cameras)
    missing = [c for c in order if c not in frames]
    if missing:
        raise ValueError(f"frames: expected the input cameras {order}, missing {missing}")
    lifted = []
    for c in order:
        f = frames[c]
        K = torch.as_tensor(np.asarray(f["K"]) if not isinstance(f["K"], torch.Tensor) else f["K"], dtype=torch.float32)
        lifted.append(
            lift_points(
                upload(f["depth"], dev),
                K,
                invert_rigid(upload(f["viewmat"], dev)),  # host K: checked there, no sync
                rgb=rgb_to_unit(upload(f["rgb"], dev, None)),  # images cross as uint8, become float on the device
            )
        )
    pts = [x.points for x in lifted]
    if transform is not None:
        B = pts[0].shape[0]
        pts = [torch.stack([transform(p[b], b) for b in range(B)]) for p in pts]
    fused = torch.cat(pts, 1) if len(pts) > 1 else pts[0]
    colors = torch.cat([x.colors for x in lifted], 1) if len(lifted) > 1 else lifted[0].colors
    valid = torch.cat([x.valid for x in lifted], 1) if len(lifted) > 1 else lifted[0].valid
    return {"voxels": voxelize(fused, colors, bounds, voxel_size, valid=valid), "points": pts[0], "valid": lifted[0].valid}


__all__ = [
    "FINGER_MAX",
    "FRAME_KEYS",
    "batch_frames",
    "episode_frames",
    "episode_proprio",
    "live_frames",
    "observe",
    "policy_inputs",
    "proprioception",
    "rgb_to_unit",
    "time_feature",
]
