"""mgwarp: ManiGaussian (ECCV 2024) on NVIDIA Warp and Newton."""

__version__ = "0.1.0"
