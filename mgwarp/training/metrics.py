"""Per-head accuracies of the policy's predicted action against its labels, and PSNR of renders: what ``mg train`` logs to
show learning (training batches and validation passes alike).

For a batch of logits and the labels of :func:`~mgwarp.models.actions.encode_action` (each a batch mean in [0, 1]):

- ``acc_trans``: the argmax voxel is the label's voxel; ``acc_trans_1vox``: it is within one voxel on every axis (the 27
  voxels around the label's); ``acc_trans_2cm``: the two voxels' centres are at most 2 cm apart (Euclidean; per axis the
  voxel pitch of ``bounds``, so at 100^3 over 1 m, 1 cm voxels, this is about two voxels, at coarse grids only exact);
- ``acc_rot_x|y|z``: that Euler axis's argmax bin is the label's; ``acc_rot_x|y|z_1bin``: within +-1 bin, circularly (bin 0 and
  the last bin are neighbours: -180 and +175 degrees at 5 degrees per bin);
- ``acc_grip``, ``acc_collide``: the two-class heads' argmax is the label;
- ``acc_action``: the whole action is right to within what execution tolerates: translation within one voxel, every rotation
  axis within +-1 bin and the gripper exact (ignore-collisions is left out: it changes the motion planner's path, not the goal).
  Validation picks the ``best`` checkpoint by it.
- ``acc_rot_sym``: the predicted orientation is within two bins' angle (10 degrees at 5-degree bins, geodesic) of the label's
  or of the label turned 180 degrees about the gripper's approach axis (its local z): a parallel gripper is the same grasp
  either way, and the per-axis Euler bins of the two differ on every axis, so ``acc_rot_z`` counts a right grasp as wrong;
  ``acc_action_sym``: ``acc_action`` with ``acc_rot_sym`` for the rotation.

Everything stays on the logits' device (no host sync); the trainer reads the values at its log steps.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from mgwarp.models.actions import ActionSpace

ACCURACY_TERMS = [
    "acc_trans",
    "acc_trans_1vox",
    "acc_trans_2cm",
    "acc_rot_x",
    "acc_rot_y",
    "acc_rot_z",
    "acc_rot_x_1bin",
    "acc_rot_y_1bin",
    "acc_rot_z_1bin",
    "acc_grip",
    "acc_collide",
    "acc_action",
    "acc_rot_sym",
    "acc_action_sym",
]
SYM_TOLERANCE_BINS = 2.0  # acc_rot_sym's geodesic tolerance, in rotation bins
AXES = "xyz"


def _bins_to_matrix(bins: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Euler bins [B, 3] -> rotation matrices [B, 3, 3]: angles ``bin * res - 180`` degrees, extrinsic xyz,
    ``R = Rz(c) Ry(b) Rx(a)`` (:func:`mgwarp.geometry.euler_xyz_to_matrix`, in torch)."""
    e = torch.deg2rad(bins.double() * (360.0 / n_bins) - 180.0)
    ca, cb, cc = e.cos().unbind(-1)
    sa, sb, sc = e.sin().unbind(-1)
    rows = [
        torch.stack([cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa], -1),
        torch.stack([sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa], -1),
        torch.stack([-sb, cb * sa, cb * ca], -1),
    ]
    return torch.stack(rows, -2)


def symmetric_rotation_error(pred_bins: torch.Tensor, true_bins: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Geodesic angle (degrees) [B] between the predicted orientation and the nearer of the label's and the label turned
    180 degrees about its own z axis (the parallel gripper's symmetry)."""
    P, T = _bins_to_matrix(pred_bins, n_bins), _bins_to_matrix(true_bins, n_bins)
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=T.dtype, device=T.device))
    errs = []
    for target in (T, T @ flip):  # T @ Rz(pi): the same grasp, fingers swapped
        cos = ((P.transpose(-1, -2) @ target).diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
        errs.append(torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0))))
    return torch.minimum(*errs)


def _voxel_index(flat: torch.Tensor, D: int) -> torch.Tensor:
    """Flat translation classes [B] -> (ix, iy, iz) [B, 3], the layout of :func:`~mgwarp.models.actions.encode_action`."""
    return torch.stack([flat // (D * D), (flat // D) % D, flat % D], -1)


@torch.no_grad()
def action_accuracy(out: dict, labels: dict, space: ActionSpace, reduce: bool = True) -> dict[str, torch.Tensor]:
    """Batch-mean accuracies (0-dim float tensors; per sample [B] with ``reduce=False``) of the logits in ``out`` against
    ``labels`` (see the module docstring), in the action space ``space`` (its bounds give the 2 cm metric's voxel pitch)."""
    trans = out["trans"].detach().reshape(out["trans"].shape[0], -1)
    B, N = trans.shape
    D = round(N ** (1 / 3))
    if D**3 != N:
        raise ValueError(f"trans logits: expected D^3 classes, got {N}")
    if D != space.voxel_size:
        raise ValueError(f"trans logits: expected {space.voxel_size}^3 classes (the action space's grid), got {N}")
    b = np.asarray(space.bounds, np.float64)
    pitch = (torch.as_tensor(b[3:] - b[:3]) / D).float()
    pred_i, true_i = _voxel_index(trans.argmax(1), D), _voxel_index(labels["trans"], D)
    dv = (pred_i - true_i).abs()
    dist = ((pred_i - true_i).float() * pitch.to(trans.device)).norm(dim=-1)
    res: dict[str, torch.Tensor] = {}
    res["acc_trans"] = (dv.amax(-1) == 0).float()
    one_vox = dv.amax(-1) <= 1
    res["acc_trans_1vox"] = one_vox.float()
    res["acc_trans_2cm"] = (dist <= 0.02 + 1e-6).float()
    rot = out["rot"].detach()
    bins = rot.shape[-1]
    rot_ok = torch.ones(B, dtype=torch.bool, device=trans.device)
    for i, ax in enumerate(AXES):
        d = (rot[:, i].argmax(-1) - labels["rot"][:, i]).abs()
        d = torch.minimum(d, bins - d)  # circular: the first and last bins are neighbours
        res[f"acc_rot_{ax}"] = (d == 0).float()
        res[f"acc_rot_{ax}_1bin"] = (d <= 1).float()
        rot_ok &= d <= 1
    grip_ok = out["grip"].detach().argmax(-1) == labels["grip"]
    res["acc_grip"] = grip_ok.float()
    res["acc_collide"] = (out["collide"].detach().argmax(-1) == labels["collide"]).float()
    res["acc_action"] = (one_vox & rot_ok & grip_ok).float()
    sym_ok = symmetric_rotation_error(rot.argmax(-1), labels["rot"], bins) <= SYM_TOLERANCE_BINS * 360.0 / bins + 1e-6
    res["acc_rot_sym"] = sym_ok.float()
    res["acc_action_sym"] = (one_vox & sym_ok & grip_ok).float()
    return {k: v.mean() for k, v in res.items()} if reduce else res


def per_sample_psnr(render: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """PSNR (dB) per sample of renders [B, H, W, 3] (clipped to [0, 1]) against targets [B, H, W, 3] in [0, 1]; 100 dB for an
    exact match (as :func:`mgwarp.evaluation.episode_renders.psnr`)."""
    mse = ((render.detach().float().clamp(0, 1) - target.float()) ** 2).flatten(1).mean(1)
    return torch.where(mse < 1e-10, torch.full_like(mse, 100.0), -10.0 * torch.log10(mse.clamp(min=1e-10)))


def fmt_pct(x: float) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.0f}%"


__all__ = ["ACCURACY_TERMS", "SYM_TOLERANCE_BINS", "action_accuracy", "fmt_pct", "per_sample_psnr", "symmetric_rotation_error"]
