"""mgwarp: ManiGaussian (ECCV 2024) on NVIDIA Warp and Newton.

The layers, lowest first (a module imports only its own layer and those before it; docs/architecture.md draws them,
tests/test_layers.py checks them): config, io, geometry, device, timing, procs | kernels, viz, synthetic | data.episode,
data.store, data.fixture | tasks | data.dataset | render, checkpoint, runs | models | training, evaluation (neither imports
the other) | ablate | cli.
"""

__version__ = "0.1.0"

# the subpackages and modules (none imported here: each pulls what it needs)
__all__ = [
    "ablate",
    "checkpoint",
    "cli",
    "config",
    "configs",
    "data",
    "device",
    "evaluation",
    "geometry",
    "io",
    "kernels",
    "models",
    "procs",
    "render",
    "runs",
    "synthetic",
    "tasks",
    "timing",
    "training",
    "viz",
]
