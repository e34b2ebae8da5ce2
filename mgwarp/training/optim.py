"""LAMB (``torch_optimizer.Lamb``, ManiGaussian's settings) or Adam, and the learning-rate schedule (linear warm-up, then cosine to 0)."""

from __future__ import annotations

import math

import torch

from mgwarp.config import OptimConfig


def make_optimizer(params, cfg: OptimConfig) -> torch.optim.Optimizer:
    if len(cfg.betas) != 2 or not all(0 <= b < 1 for b in cfg.betas):
        raise ValueError(f"optim.betas: expected two values in [0, 1), got {cfg.betas}")
    if cfg.lr <= 0:
        raise ValueError(f"optim.lr: expected > 0, got {cfg.lr}")
    if cfg.name == "lamb":
        try:
            import torch_optimizer
        except ImportError:
            raise ValueError("optim.name: lamb needs the torch-optimizer package (pip install torch-optimizer)") from None
        return torch_optimizer.Lamb(params, lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps, weight_decay=cfg.weight_decay)
    if cfg.name == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps, weight_decay=cfg.weight_decay)
    raise ValueError(f"optim.name: expected lamb or adam, got {cfg.name!r}")


def lr_factor(step: int, total: int, warmup: int, schedule: str) -> float:
    """Multiplier of the base rate at ``step`` (0-based): (step + 1) / warmup during warm-up, then cosine from 1 to 0 at ``total``."""
    if schedule == "constant":
        return 1.0
    if schedule != "cosine":
        raise ValueError(f"optim.schedule: expected cosine or constant, got {schedule!r}")
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / span)))


class _Factor:
    def __init__(self, total: int, warmup: int, schedule: str):
        self.total, self.warmup, self.schedule = total, warmup, schedule

    def __call__(self, step: int) -> float:
        return lr_factor(step, self.total, self.warmup, self.schedule)


def make_scheduler(opt: torch.optim.Optimizer, cfg: OptimConfig, total_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    if cfg.warmup_steps < 0:
        raise ValueError(f"optim.warmup_steps: expected >= 0, got {cfg.warmup_steps}")
    return torch.optim.lr_scheduler.LambdaLR(opt, _Factor(total_steps, cfg.warmup_steps, cfg.schedule))
