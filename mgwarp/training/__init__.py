"""Losses, optimiser, schedule, augmentation, a step's batch, validation, logs, previews, DDP and the training loop."""

# the package's modules (imported on use: they pull torch, Warp or Newton)
__all__ = ["augment", "batch", "distributed", "logs", "losses", "metrics", "optim", "preview", "runtime", "trainer", "validation"]
