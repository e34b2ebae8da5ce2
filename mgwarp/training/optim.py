"""LAMB (ManiGaussian's: ``torch_optimizer.Lamb``'s update, re-written without host syncs) or Adam, and the learning-rate schedule
(linear warm-up, then cosine to 0)."""

from __future__ import annotations

import math

import torch

from mgwarp.schema import OptimConfig


class Lamb(torch.optim.Optimizer):
    """``torch_optimizer.Lamb`` (0.3.0, ``debias=False``, ``adam=False``; what ManiGaussian trains with), same update and state
    keys, with the per-parameter work batched by ``torch._foreach_*`` and the trust ratio kept on the device.

    torch_optimizer's step reads each parameter's norms back to the host (``if weight_norm == 0``, a tensor ``alpha``): two
    CUDA syncs per parameter tensor, about 45 ms a step for this model on an H100. Here nothing leaves the device.
    tests/test_train.py compares both on random problems.
    """

    def __init__(
        self,
        params,
        lr: float = 1e-3,
        betas=(0.9, 0.999),
        eps: float = 1e-6,
        weight_decay: float = 0.0,
        clamp_value: float = 10.0,
    ):
        for key, v, ok in [
            ("lr", lr, lr > 0),
            ("eps", eps, eps >= 0),
            ("weight_decay", weight_decay, weight_decay >= 0),
            ("clamp_value", clamp_value, clamp_value >= 0),
            ("betas", betas, len(betas) == 2 and all(0 <= b < 1 for b in betas)),
        ]:
            if not ok:
                raise ValueError(f"Lamb {key}: got {v}")
        self.clamp_value = clamp_value
        super().__init__(params, dict(lr=lr, betas=tuple(betas), eps=eps, weight_decay=weight_decay))

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            if any(p.grad.is_sparse for p in params):
                raise RuntimeError("Lamb does not support sparse gradients")
            grads = [p.grad for p in params]
            for p in params:
                st = self.state[p]
                if not st:
                    st["step"] = 0
                    st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                st["step"] += 1
            m = [self.state[p]["exp_avg"] for p in params]
            v = [self.state[p]["exp_avg_sq"] for p in params]
            beta1, beta2 = group["betas"]
            torch._foreach_mul_(m, beta1)
            torch._foreach_add_(m, grads, alpha=1 - beta1)
            torch._foreach_mul_(v, beta2)
            torch._foreach_addcmul_(v, grads, grads, value=1 - beta2)
            denom = torch._foreach_sqrt(v)
            torch._foreach_add_(denom, group["eps"])
            upd = torch._foreach_div(m, denom)
            if group["weight_decay"] != 0:
                torch._foreach_add_(upd, params, alpha=group["weight_decay"])
            w_norm = torch.stack(torch._foreach_norm(params)).clamp(0, self.clamp_value)
            u_norm = torch.stack(torch._foreach_norm(upd))
            trust = torch.where((w_norm == 0) | (u_norm == 0), torch.ones_like(w_norm), w_norm / u_norm)
            scale = (trust * -group["lr"]).unbind()
            # p += (-lr * trust) * update, one fused multiply-add per tensor as torch_optimizer's add_(alpha=...)
            torch._foreach_addcmul_(params, upd, [s.expand_as(u) for s, u in zip(scale, upd)])
        return loss


def zero_missing_grads(module: torch.nn.Module) -> None:
    """Give ``module``'s parameters that got no gradient a zero one. The deformation predictor during its warm-up: the
    official code runs the branch with lambda_dyna = 0 (its graph exists, its gradients are zeros), so LAMB still steps it
    with the weight-decay term alone, p <- (1 - lr) p while |p| <= 10 (x0.22 over the paper's 3,000 steps); a branch
    that is not computed would have no gradient and no step (docs/fidelity.md)."""
    for p in module.parameters():
        if p.requires_grad and p.grad is None:
            p.grad = torch.zeros_like(p)


def make_optimizer(params, cfg: OptimConfig) -> torch.optim.Optimizer:
    """The optimizer of ``optim`` (its values were range-checked when the experiment loaded, :func:`mgwarp.config.validate`)."""
    if cfg.name == "lamb":
        return Lamb(params, lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps, weight_decay=cfg.weight_decay)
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
    return torch.optim.lr_scheduler.LambdaLR(opt, _Factor(total_steps, cfg.warmup_steps, cfg.schedule))


__all__ = ["Lamb", "lr_factor", "make_optimizer", "make_scheduler", "zero_missing_grads"]
