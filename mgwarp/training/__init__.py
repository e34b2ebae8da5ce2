"""Losses, optimiser, schedule, augmentation, validation, DDP and the training loop."""

# the package's modules (imported on use: they pull torch, Warp or Newton)
__all__ = ["augment", "distributed", "losses", "metrics", "optim", "trainer", "validation"]
