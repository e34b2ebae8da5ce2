"""Demos on disk: the episode format (episode), where episodes live and what is known about them (store), the training
dataset (dataset) and synthetic fixture episodes for tests (fixture)."""

# the package's modules (imported on use: they pull torch, Warp or Newton)
__all__ = ["dataset", "episode", "fixture", "store"]
