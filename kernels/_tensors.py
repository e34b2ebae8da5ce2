"""Torch-only helpers of the kernel modules (no Warp): argument checks and host-to-device uploads."""

from __future__ import annotations

import torch


def upload(x, dev, dtype=torch.float32) -> torch.Tensor:
    """A small host array/tensor as a contiguous tensor on ``dev`` (``dtype`` None keeps its own) without a sync.

    A blocking host-to-device copy waits for the whole CUDA stream, so a few per step keep the GPU queue empty; this
    copies through pinned memory, non-blocking (torch keeps the pinned buffer alive until the copy has run)."""
    t = torch.as_tensor(x).detach()
    if dtype is not None:
        t = t.to(dtype)
    dev = torch.device(dev)
    if dev.type != "cuda" or t.device.type != "cpu":
        return t.to(dev).contiguous()
    return t.contiguous().pin_memory().to(dev, non_blocking=True)


def check_float_tensor(t, name: str, last_dims: tuple | None = None, ndim: int | None = None) -> torch.Tensor:
    """Raise ValueError naming ``name`` unless t is a floating torch tensor of the expected shape."""
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got dtype {t.dtype}")
    if ndim is not None and t.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimensions, got shape {list(t.shape)}")
    if last_dims is not None and tuple(t.shape[t.ndim - len(last_dims) :]) != tuple(last_dims):
        want = ", ".join(["..."] + [str(d) for d in last_dims])
        raise ValueError(f"{name}: expected shape [{want}], got {list(t.shape)}")
    return t


__all__ = ["check_float_tensor", "upload"]
