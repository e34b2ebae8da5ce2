"""Warp kernels behind mgwarp's hot paths. Torch tensors in and out; runs on Warp's ``cpu`` and ``cuda`` devices.

The package's face is this module (and its submodules camera, lifting, voxelize, rasterize); ``_bridge`` (torch <-> Warp
arrays, streams), ``_tensors`` (torch-only checks and uploads), ``_backend`` (Warp or torch), ``_torch_ref`` (the
kernels' torch references, for tests and benchmarks) and the rasterizer's ``_raster_constants`` (its numbers),
``_raster_device`` (its ``@wp.func`` pieces), ``_raster_project`` and ``_raster_blend`` (its kernels) are its insides;
``rasterize`` is the rasterizer's host side.

``MGWARP_KERNELS=torch`` (or a machine without warp-lang) runs lifting and voxelization on their torch references and never
imports Warp (:mod:`._backend`); :data:`BACKEND` says which is in use.
"""

from ._backend import BACKEND
from ._tensors import check_float_tensor, upload
from .camera import invert_rigid, project
from .lifting import LiftResult, lift_points
from .voxelize import CHANNELS


def init_warp() -> None:
    """Initialise Warp once (imports it)."""
    from ._bridge import init

    init()


__all__ = [
    "BACKEND",
    "CHANNELS",
    "LiftResult",
    "check_float_tensor",
    "init_warp",
    "invert_rigid",
    "lift_points",
    "project",
    "upload",
]
