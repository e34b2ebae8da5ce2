"""Warp kernels behind mgwarp's hot paths. Torch tensors in and out; runs on Warp's ``cpu`` and ``cuda`` devices."""

from ._bridge import upload
from .camera import intrinsics_from_fov, invert_rigid, look_at, project
from .lifting import LiftResult, lift_points
from .voxelize import CHANNELS

__all__ = ["CHANNELS", "LiftResult", "intrinsics_from_fov", "invert_rigid", "lift_points", "look_at", "project", "upload"]
