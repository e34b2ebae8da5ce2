"""Representation model q: a shallow 3D UNet over the 10-channel voxel grid (GNFactor's ``MultiLayer3DEncoderShallow``, which
ManiGaussian reuses).

Stem Conv3d(10 -> c0) at D^3, then per further entry of ``channels`` a stride-2 and a stride-1 3^3 conv (8, 16, 16, 32, 32, 64,
64 channels for [8, 16, 32, 64] at D = 100: 100 -> 50 -> 25 -> 13), transposed convolutions back up with additive skips, each
conv followed by BatchNorm and LeakyReLU (slope 0.01, InPlaceABN's default in the official code); then a plain 1x1 Conv3d to
``feature_dim`` channels at D^3, linear (no norm, no activation) as in the official code.
"""

from __future__ import annotations

import torch
from torch import nn

from mgwarp.kernels.voxelize import NUM_CHANNELS


SLOPE = 0.01


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm3d(cout), nn.LeakyReLU(SLOPE, inplace=True))


class _Up(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1, bias=False)
        self.post = nn.Sequential(nn.BatchNorm3d(cout), nn.LeakyReLU(SLOPE, inplace=True))

    def forward(self, x: torch.Tensor, size) -> torch.Tensor:
        return self.post(self.conv(x, output_size=list(size)))


class UNet3D(nn.Module):
    def __init__(self, channels: list[int], feature_dim: int, in_channels: int = NUM_CHANNELS):
        super().__init__()
        if len(channels) < 1 or any(c < 1 for c in channels):
            raise ValueError(f"model.encoder_channels: expected a non-empty list of positive widths, got {channels}")
        if feature_dim < 1:
            raise ValueError(f"model.feature_dim: expected >= 1, got {feature_dim}")
        self.in_channels = in_channels
        self.stem = _block(in_channels, channels[0])
        self.down = nn.ModuleList(
            [
                nn.Sequential(_block(channels[i - 1], channels[i], stride=2), _block(channels[i], channels[i]))
                for i in range(1, len(channels))
            ]
        )
        self.up = nn.ModuleList([_Up(channels[i], channels[i - 1]) for i in range(len(channels) - 1, 0, -1)])
        self.out = nn.Conv3d(channels[0], feature_dim, 1)
        self.feature_dim = feature_dim

    def forward(self, voxels: torch.Tensor) -> torch.Tensor:
        """[B, 10, D, D, D] -> [B, feature_dim, D, D, D]."""
        if voxels.ndim != 5 or voxels.shape[1] != self.in_channels:
            raise ValueError(f"voxels: expected [B, {self.in_channels}, D, D, D], got {list(voxels.shape)}")
        skips = [self.stem(voxels)]
        for d in self.down:
            skips.append(d(skips[-1]))
        x = skips.pop()
        for u in self.up:
            skip = skips.pop()
            x = u(x, skip.shape[2:]) + skip
        return self.out(x)


__all__ = ["SLOPE", "UNet3D"]
