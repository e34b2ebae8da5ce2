"""Losses, optimiser, schedule, checkpoints and the training loop."""
