"""``previews/step_XXXXXXX.png``: one supervision view of the next keyframe, its image, the current keyframe's Gaussians
rendered there, and the Gaussians the world model predicts for the next keyframe (captioned panels)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mgwarp.viz import save_png, tile, upscale

PREVIEW_PANELS = ("ground truth (next)", "current render", "predicted next")


@torch.no_grad()
def save_preview(model: torch.nn.Module, inputs: dict, targets: dict, out: dict, image_size: int, path: Path) -> Path | None:
    """The preview of the first sample of a training batch that has a view of its next keyframe (None when none has, or
    the step rendered no Gaussians).

    The model runs in eval mode (BatchNorm's running statistics untouched; under DDP, SyncBatchNorm does not wait for the
    other ranks), then goes back to its mode."""
    has = targets["has_next"].nonzero()
    if len(has) == 0 or "gaussians" not in out:
        return None
    b = int(has[0, 0])
    sel = lambda x: x[b : b + 1]  # noqa: E731
    view = (sel(inputs["next_viewmat"]), sel(inputs["next_K"]))
    was_training = model.training
    model.eval()
    try:
        wm = model.world_model(
            model.encoder(sel(inputs["voxels"])),
            sel(inputs["points"]),
            sel(inputs["valid"]),
            sel(inputs["action"]),
            views=view,
            future_views=view,
        )
    finally:
        model.train(was_training)
    imgs = [targets["next_rgb"][b], wm["render"].rgb[0, 0], wm["future_render"].rgb[0, 0]]
    h = max(128, image_size)
    sheet = tile([upscale(np.clip(x.float().cpu().numpy(), 0, 1), h) for x in imgs], labels=list(PREVIEW_PANELS))
    return save_png(path, sheet)


__all__ = ["PREVIEW_PANELS", "save_preview"]
