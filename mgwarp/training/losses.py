"""ManiGaussian's objective (paper §3.4): L = L_act + λ_geo L_geo + λ_sem L_sem + λ_dyna L_dyna.

- L_act: cross-entropy over the D^3 translation classes + each of the 3 Euler-bin heads + gripper open + ignore collisions, each
  with weight 1 (summed, batch-mean); with model.translation_offset (not in the paper) also the L1 error, in voxels, of the
  predicted offset within the label's voxel.
- L_geo: MSE between the render of the current Gaussians into a random supervision view and that view's image (RGB in [0, 1]).
- L_sem: 1 - cosine similarity, per pixel, between the rendered semantic map and the teacher's PCA-reduced map of that view.
- L_dyna: MSE between the render of the deformed Gaussians into a random view of the next keyframe and that image.

Render losses average over the samples that have a supervision view (``mask``); a batch with none gives an exact 0 that is still
connected to the graph.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def action_loss(out: dict, labels: dict) -> dict[str, torch.Tensor]:
    trans = F.cross_entropy(out["trans"].float(), labels["trans"])
    rot = sum(F.cross_entropy(out["rot"][:, i].float(), labels["rot"][:, i]) for i in range(3))
    grip = F.cross_entropy(out["grip"].float(), labels["grip"])
    collide = F.cross_entropy(out["collide"].float(), labels["collide"])
    terms = {"act": trans + rot + grip + collide, "trans": trans, "rot": rot, "grip": grip, "collide": collide}
    if "trans_offset" in out:  # model.translation_offset: L1 (voxels, summed over x/y/z) of the offset at the label's voxel
        at = labels["trans"][:, None, None].expand(-1, 3, 1)
        terms["offset"] = (out["trans_offset"].float().gather(2, at)[..., 0] - labels["trans_offset"]).abs().sum(1).mean()
        terms["act"] = terms["act"] + terms["offset"]
    return terms


def _masked_mean(per_sample: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(per_sample.dtype)
    return (per_sample * m).sum() / m.sum().clamp(min=1.0)


def rgb_loss(render_rgb: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """render_rgb [B,1,H,W,3], target [B,H,W,3] in [0, 1], mask [B] bool -> MSE over the masked samples."""
    per = ((render_rgb[:, 0].float() - target.float()) ** 2).flatten(1).mean(1)
    return _masked_mean(per, mask)


def semantic_loss(render_features: torch.Tensor, teacher: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """render_features [B,1,H,W,F], teacher [B,F,H,W], mask [B] -> mean over pixels of 1 - cos."""
    pred = render_features[:, 0].float()
    tgt = teacher.permute(0, 2, 3, 1).float()
    per = (1.0 - F.cosine_similarity(pred, tgt, dim=-1, eps=1e-8)).flatten(1).mean(1)
    return _masked_mean(per, mask)


def total_loss(out: dict, labels: dict, targets: dict, weights: dict[str, float]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """weights: geo, sem, dyna (0 for terms whose branch was not computed). Returns (total, terms)."""
    terms = action_loss(out, labels)
    total = terms["act"]
    if weights.get("geo", 0) > 0:
        terms["geo"] = rgb_loss(out["render"].rgb, targets["cur_rgb"], targets["has_cur"])
        total = total + weights["geo"] * terms["geo"]
    if weights.get("sem", 0) > 0:
        terms["sem"] = semantic_loss(out["render"].features, targets["teacher"], targets["has_cur"])
        total = total + weights["sem"] * terms["sem"]
    if weights.get("dyna", 0) > 0:
        terms["dyna"] = rgb_loss(out["future_render"].rgb, targets["next_rgb"], targets["has_next"])
        total = total + weights["dyna"] * terms["dyna"]
    terms["loss"] = total
    return total, terms


__all__ = ["action_loss", "rgb_loss", "semantic_loss", "total_loss"]
