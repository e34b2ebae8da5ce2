"""Warp kernels behind mgwarp's hot paths. Torch tensors in and out; runs on Warp's ``cpu`` and ``cuda`` devices.

The package's face is this module (and its submodules camera, lifting, voxelize, rasterize); ``_bridge`` (torch <-> Warp
arrays, streams) and ``_torch_ref`` (the kernels' torch references, for tests and benchmarks) are its insides.
"""

from ._bridge import check_float_tensor, upload
from ._bridge import init as init_warp
from .camera import intrinsics_from_fov, invert_rigid, look_at, project
from .lifting import LiftResult, lift_points
from .voxelize import CHANNELS

__all__ = [
    "CHANNELS", "LiftResult", "check_float_tensor", "init_warp", "intrinsics_from_fov", "invert_rigid", "lift_points", "look_at",
    "project", "upload",
]
