"""The ManiGaussian agent: representation model q, PerceiverIO action decoder, Gaussian regressor g and deformation predictor p.

One :meth:`ManiGaussianAgent.forward` returns the action logits and, only when asked (the loss weights decide), the current
Gaussians and their render into a supervision view (RGB, plus the semantic map when L_sem is on), and the deformed future Gaussians
and their render into a view of the next keyframe. A branch that is not asked for is not computed at all: with every world-model
weight at 0 the agent is exactly the PerceiverIO policy over the 3D encoder.

The frozen language encoder and semantic teacher live outside this module (:mod:`mgwarp.models.language`,
:mod:`mgwarp.models.semantic`); their outputs are inputs here, so checkpoints hold only trained weights.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mgwarp.schema import Experiment
from mgwarp.models.actions import rotation_bins
from mgwarp.timing import NO_TIMER

from .encoder import UNet3D
from .gaussians import DeformationPredictor, GaussianRegressor, Gaussians
from .perceiver import PerceiverIOPolicy

PROPRIO_DIM = 4  # gripper open, two finger positions, time


@dataclass
class Branches:
    """Which world-model branches a forward pass computes."""

    current: bool = False  # regress current Gaussians and render them (L_geo)
    semantic: bool = False  # also render their semantic features (L_sem)
    future: bool = False  # deform them with the action and render the next keyframe view (L_dyna)

    @classmethod
    def from_weights(cls, geo: float, sem: float, dyna: float) -> Branches:
        """The branches the loss weights need (L_dyna's weight is 0 during the deformation predictor's warm-up)."""
        return cls(current=geo > 0 or sem > 0, semantic=sem > 0, future=dyna > 0)


class ManiGaussianAgent(nn.Module):
    def __init__(self, exp: Experiment, language_dim: int):
        super().__init__()
        m = exp.model
        self.exp = exp
        self.encoder = UNet3D(m.encoder_channels, m.feature_dim)
        self.policy = PerceiverIOPolicy(
            voxel_size=m.voxel_size,
            feature_dim=m.feature_dim,
            language_dim=language_dim,
            language_tokens=m.language_tokens,
            patch_size=m.patch_size,
            num_latents=m.num_latents,
            latent_dim=m.latent_dim,
            layers=m.self_attention_layers,
            heads=m.attention_heads,
            dropout=m.dropout,
            rotation_bins=rotation_bins(m.rotation_resolution),
            proprio_dim=PROPRIO_DIM,
            translation_offset=m.translation_offset,
            language_tiling=m.language_tiling,
            language_film=m.language_film,
        )
        self.regressor = GaussianRegressor(
            m.feature_dim, m.regressor_width, m.regressor_blocks, m.sh_degree, m.semantic_channels, m.max_scale
        )
        self.deformation = DeformationPredictor(m.feature_dim, self.regressor.param_dim, m.regressor_width, m.regressor_blocks)
        self.register_buffer("bounds", torch.tensor(exp.data.bounds, dtype=torch.float32), persistent=False)

    def render(self, g: Gaussians, viewmats: torch.Tensor, Ks: torch.Tensor, semantic: bool):
        """Render B scenes into their own views: viewmats [B,C,4,4], Ks [B,C,3,3] -> mgwarp.splatting.RenderResult [B,C,H,W,...]."""
        # Imported here, through the module (tests count its rasterize calls): the splatting kernels need Warp, which a run
        # with the Gaussian losses off never imports (MGWARP_KERNELS=torch, mgwarp/kernels/_backend.py)
        import mgwarp.splatting as splat

        r = self.exp.render
        size = self.exp.data.image_size
        B, C = viewmats.shape[:2]
        bg = torch.tensor(r.background, dtype=torch.float32, device=viewmats.device).expand(B, C, 3)
        feats = F.normalize(g.semantic.float(), dim=-1, eps=1e-8) if semantic else None  # per-Gaussian unit features
        return splat.rasterize(
            g.means.float(),
            g.quats.float(),
            g.scales.float(),
            g.opacities.float(),
            sh=g.sh.float(),
            features=feats,
            viewmats=viewmats.float(),
            Ks=Ks.float(),
            width=size,
            height=size,
            near=r.near,
            far=r.far,
            background=bg,
        )

    def forward(self, inputs: dict, branches: Branches = Branches(), timer=NO_TIMER) -> dict:
        """inputs: voxels [B,10,D,D,D], proprio [B,4], lang [B,L,E]; with branches also points [B,N,3], valid [B,N],
        cur_viewmat/cur_K [B,C,4,4]/[B,C,3,3]; for the future branch action [B,8], next_viewmat/next_K (without them the
        future Gaussians are made but not rendered: ``mg view --gaussians``).
        Returns logits (trans [B,D^3], rot [B,3,bins], grip [B,2], collide [B,2]) and, per branch, gaussians/render/...
        """
        with timer("encoder"):
            volume = self.encoder(inputs["voxels"])
        with timer("decoder"):
            out = dict(self.policy(volume, inputs["proprio"], inputs["lang"]))
        if branches.current or branches.future:
            out.update(
                self.world_model(
                    volume,
                    inputs["points"],
                    inputs["valid"],
                    action=inputs["action"] if branches.future else None,
                    views=(inputs["cur_viewmat"], inputs["cur_K"]) if branches.current else None,
                    future_views=(inputs["next_viewmat"], inputs["next_K"])
                    if branches.future and "next_viewmat" in inputs
                    else None,
                    semantic=branches.semantic,
                    timer=timer,
                )
            )
        return out

    def world_model(
        self,
        volume: torch.Tensor,
        points: torch.Tensor,
        valid: torch.Tensor,
        action: torch.Tensor | None = None,
        views: tuple[torch.Tensor, torch.Tensor] | None = None,
        future_views: tuple[torch.Tensor, torch.Tensor] | None = None,
        semantic: bool = False,
        timer=NO_TIMER,
    ) -> dict:
        """The Gaussian world model on a representation volume [B,C,D,D,D] (:attr:`encoder`'s output): the current Gaussians
        regressed at the front camera's points [B,N,3] (``valid`` [B,N]) -> ``gaussians``; rendered into ``views``
        (viewmats [B,C,4,4], Ks [B,C,3,3]; with the semantic features when ``semantic``) -> ``render``; deformed with
        ``action`` [B,8] (xyz, quaternion x, y, z, w, open) -> ``future_gaussians``, rendered into ``future_views`` ->
        ``future_render``. Training, the trainer's previews, ``mg render`` and ``mg view --gaussians`` all run it."""
        with timer("regressor"):
            g, latent, pe = self.regressor(volume, points, valid, self.bounds)
        out = {"gaussians": g}
        if views is not None:
            with timer("render"):
                out["render"] = self.render(g, *views, semantic)
        if action is not None:
            with timer("deformation"):
                fut = self.deformation(g, latent, pe, action)
            out["future_gaussians"] = fut
            if future_views is not None:
                with timer("render"):
                    out["future_render"] = self.render(fut, *future_views, False)
        return out


__all__ = ["Branches", "ManiGaussianAgent", "PROPRIO_DIM"]
