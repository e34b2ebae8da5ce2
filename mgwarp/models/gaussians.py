"""Gaussian regressor g and deformation predictor p of the Gaussian world model (ManiGaussian eqs. 2-3).

**Regressor.** One Gaussian per front-camera pixel. For the pixel's lifted world point x: the representation volume sampled
trilinearly at x (``F.grid_sample`` over voxel centres, zero padding, so points outside the bounds read zero features) and a NeRF
positional encoding of x in the bounds' unit cube [0, 1]^3 (the input and sin/cos at 1.5 * 2^k, k = 0..5: 39 values, the
official ``freq_factor`` 1.5) go through a residual MLP trunk
(Linear 39 -> W and ``blocks`` residual blocks of W with ReLU; the latent enters through a Linear into the first 3 blocks). Heads:
offset 3 (centre = x + offset), opacity 1 (sigmoid, initial bias -2), scale 3 (exp, clamped <= ``max_scale``, initial 0.02 m),
rotation 4 (normalised quaternion w, x, y, z), colour as SH coefficients ((d+1)^2 x 3, 12 for degree 1) and a semantic feature.

*Pixels without a valid depth get no Gaussian weight* (no 3D point): their opacity is multiplied by 0, so they add nothing to
any render (the renderer skips alpha < 1/255) and receive no image gradient; shapes stay fixed (no host sync). Points outside the
bounds keep their Gaussian, as in the official code (zero volume features there, the trunk still sees their position).

*Initialisation* (the official ``ResnetFC``): Kaiming-normal (fan-in) input, latent and block-input layers, each block's
second layer zero (blocks start as the identity), zero biases.

**Deformation predictor.** The same trunk shape, inputs: the point latent (gradients reach the encoder), the detached current Gaussian
parameters, the positional encoding and the 8-d action (next keyframe position, quaternion x y z w, gripper open). Output
Δμ (3) and Δr (4); the future Gaussians are θ(t+1) = (μ.detach() + Δμ, normalize(r.detach() + Δr)) with colour, scale, opacity and
semantic feature carried over detached (paper eq. 3). Its last layer starts at zero, so the initial future equals the present
(the official one is Kaiming-normal: docs/fidelity.md); during the warm-up the trainer gives the branch zero gradients, as
the official graph does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

PE_FREQUENCIES = 6
PE_FREQ_FACTOR = 1.5  # the official PositionalEncoding's freq_factor (M.yaml), on coordinates in [0, 1]
LATENT_BLOCKS = 3  # the latent is injected into the first 3 residual blocks


@dataclass
class Gaussians:
    """A batch of Gaussian sets, N per scene: means [B,N,3], quats [B,N,4] (w,x,y,z, unit), scales [B,N,3] (metres),
    opacities [B,N], sh [B,N,(d+1)^2,3], semantic [B,N,F]."""

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    sh: torch.Tensor
    semantic: torch.Tensor

    def flat_params(self) -> torch.Tensor:
        """[B, N, 11 + 3(d+1)^2 + F]: every parameter per Gaussian, in field order."""
        B, N = self.opacities.shape
        return torch.cat(
            [self.means, self.quats, self.scales, self.opacities[..., None], self.sh.reshape(B, N, -1), self.semantic], -1
        )

    def detach(self) -> Gaussians:
        return Gaussians(*(getattr(self, f.name).detach() for f in fields(self)))


def normalize_to_bounds(points: torch.Tensor, bounds: torch.Tensor) -> torch.Tensor:
    """World points [B,N,3] -> [-1, 1]^3 over bounds [6] (-1/1 at the faces of the box)."""
    lo, hi = bounds[:3], bounds[3:]
    return 2.0 * (points - lo) / (hi - lo) - 1.0


def positional_encoding(x: torch.Tensor, frequencies: int = PE_FREQUENCIES, factor: float = PE_FREQ_FACTOR) -> torch.Tensor:
    """NeRF encoding [..., 3] -> [..., 3 + 6 * frequencies]: x, then sin and cos of factor * 2^k * x (the official layout:
    per k the three sines, then the three cosines)."""
    out = [x]
    for k in range(frequencies):
        f = factor * 2.0**k
        out += [torch.sin(f * x), torch.cos(f * x)]
    return torch.cat(out, -1)


def sample_volume(volume: torch.Tensor, points_n: torch.Tensor) -> torch.Tensor:
    """Trilinear samples of volume [B,C,D,D,D] (axes x, y, z) at normalised points [B,N,3] -> [B,N,C]; zero outside."""
    # grid_sample's last coordinate indexes the last axis: (z, y, x) order; align_corners=False puts -1/1 on the box faces.
    grid = points_n.flip(-1)[:, :, None, None, :].to(volume.dtype)
    s = F.grid_sample(volume, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # [B,C,N,1,1]
    return s[..., 0, 0].transpose(1, 2)


class ResidualTrunk(nn.Module):
    """Linear(in -> W), ``blocks`` residual blocks of W (ReLU), a latent added through Linears into the first 3, Linear(W -> out)."""

    def __init__(self, in_dim: int, latent_dim: int, width: int, blocks: int, out_dim: int):
        super().__init__()
        if width < 1 or blocks < 1:
            raise ValueError(f"model.regressor_width / model.regressor_blocks: expected >= 1, got {width} / {blocks}")
        self.inp = nn.Linear(in_dim, width)
        self.lat = nn.ModuleList([nn.Linear(latent_dim, width) for _ in range(min(LATENT_BLOCKS, blocks))])
        self.blocks = nn.ModuleList(
            [nn.Sequential(nn.ReLU(), nn.Linear(width, width), nn.ReLU(), nn.Linear(width, width)) for _ in range(blocks)]
        )
        self.out = nn.Sequential(nn.ReLU(), nn.Linear(width, out_dim))
        # the official ResnetFC's init: Kaiming-normal fan-in layers, each block's second layer zero, zero biases
        for layer in [self.inp, *self.lat, *(b[1] for b in self.blocks), self.out[-1]]:
            nn.init.kaiming_normal_(layer.weight, a=0, mode="fan_in")
            nn.init.zeros_(layer.bias)
        for b in self.blocks:
            nn.init.zeros_(b[3].weight)
            nn.init.zeros_(b[3].bias)

    def forward(self, x: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
        h = self.inp(x)
        for i, blk in enumerate(self.blocks):
            if i < len(self.lat):
                h = h + self.lat[i](latent)
            h = h + blk(h)
        return self.out(h)


class GaussianRegressor(nn.Module):
    def __init__(self, feature_dim: int, width: int, blocks: int, sh_degree: int, semantic_channels: int, max_scale: float):
        super().__init__()
        if max_scale <= 0:
            raise ValueError(f"model.max_scale: expected > 0 metres, got {max_scale}")
        self.sh_coeffs = (sh_degree + 1) ** 2
        self.semantic_channels = semantic_channels
        self.max_scale = max_scale
        self.pe_dim = 3 + 6 * PE_FREQUENCIES
        self.split = [3, 1, 3, 4, 3 * self.sh_coeffs, semantic_channels]
        self.trunk = ResidualTrunk(self.pe_dim, feature_dim, width, blocks, sum(self.split))
        last = self.trunk.out[-1]
        nn.init.normal_(last.weight, std=1e-3)
        with torch.no_grad():
            b = torch.zeros(sum(self.split))
            o = 3
            b[o] = -2.0  # opacity: sigmoid(-2) ~ 0.12
            b[o + 1 : o + 4] = math.log(min(0.02, max_scale))  # scale 2 cm
            b[o + 4] = 1.0  # identity rotation (w = 1)
            last.bias.copy_(b)

    @property
    def param_dim(self) -> int:
        return 11 + 3 * self.sh_coeffs + self.semantic_channels

    def forward(self, volume: torch.Tensor, points: torch.Tensor, valid: torch.Tensor, bounds: torch.Tensor):
        """volume [B,C,D^3 grid], lifted points [B,N,3], valid [B,N] -> (Gaussians, latent [B,N,C], encoding [B,N,39])."""
        pn = normalize_to_bounds(points, bounds)
        latent = sample_volume(volume, pn)
        pe = positional_encoding((pn + 1.0) / 2.0)  # the official canonical coordinates: [0, 1] over the bounds
        raw = self.trunk(pe, latent)
        off, op, sc, rot, sh, sem = raw.split(self.split, -1)
        B, N = valid.shape
        g = Gaussians(
            means=points + off,
            quats=F.normalize(rot, dim=-1, eps=1e-8),
            scales=torch.exp(sc).clamp(max=self.max_scale),
            opacities=torch.sigmoid(op[..., 0]) * valid.to(op.dtype),
            sh=sh.reshape(B, N, self.sh_coeffs, 3),
            semantic=sem,
        )
        return g, latent, pe


class DeformationPredictor(nn.Module):
    ACTION_DIM = 8  # xyz, quaternion (x, y, z, w), gripper open

    def __init__(self, feature_dim: int, gaussian_dim: int, width: int, blocks: int):
        super().__init__()
        self.trunk = ResidualTrunk(3 + 6 * PE_FREQUENCIES + gaussian_dim + self.ACTION_DIM, feature_dim, width, blocks, 7)
        # zero, not the official Kaiming layer: that one moves the Gaussians by a median 2 m at the paper's sizes, out of every
        # view, until LAMB's 3,000 zero-gradient steps have decayed it; with Adam or a short warm-up L_dyna would start blind
        last = self.trunk.out[-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def forward(self, gaussians: Gaussians, latent: torch.Tensor, pe: torch.Tensor, action: torch.Tensor) -> Gaussians:
        """Current Gaussians, point latent [B,N,C], encoding [B,N,39], action [B,8] -> future Gaussians (paper eq. 3)."""
        g = gaussians.detach()
        B, N = g.opacities.shape
        if action.shape != (B, self.ACTION_DIM):
            raise ValueError(f"action: expected [{B}, {self.ACTION_DIM}] (xyz, quat xyzw, open), got {list(action.shape)}")
        x = torch.cat([pe, g.flat_params(), action[:, None, :].expand(B, N, -1).to(pe.dtype)], -1)
        d = self.trunk(x, latent)
        return Gaussians(
            means=g.means + d[..., :3],
            quats=F.normalize(g.quats + d[..., 3:], dim=-1, eps=1e-8),
            scales=g.scales,
            opacities=g.opacities,
            sh=g.sh,
            semantic=g.semantic,
        )


__all__ = [
    "DeformationPredictor",
    "GaussianRegressor",
    "Gaussians",
    "LATENT_BLOCKS",
    "normalize_to_bounds",
    "PE_FREQUENCIES",
    "positional_encoding",
    "ResidualTrunk",
    "sample_volume",
]
