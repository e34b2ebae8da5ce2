"""The ``mg`` command line (``mgwarp.cli.app:main``); each module registers its verbs."""

# the package's modules (imported on use: they pull torch, Warp or Newton)
__all__ = ["app", "demos", "evaluate", "info", "replay", "train", "view"]
