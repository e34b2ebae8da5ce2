"""Closed-loop evaluation, result tables, the action-space ceiling (replay), renders and the viewer."""

# the package's modules (imported on use: they pull torch, Warp or Newton)
__all__ = ["compare", "episode_renders", "evaluate", "replay", "stats", "tables", "viewer"]
