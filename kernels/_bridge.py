"""Torch <-> Warp plumbing shared by the kernel modules: zero-copy views, device mapping, argument checks."""

from __future__ import annotations

import os

import torch
import warp as wp

from warp._src.types import array_t as _array_t  # the launch descriptor wp.from_torch(return_ctype=True) builds

_initialized = False

# Quiet by default, for every Warp user in the process (kernels, Newton tasks, workers): warnings only, no init banner
# or per-module load lines. MGWARP_WARP_VERBOSE=1 restores them.
if not os.environ.get("MGWARP_WARP_VERBOSE"):
    wp.config.log_level = 30


def init() -> None:
    """Initialise Warp once."""
    global _initialized
    if not _initialized:
        wp.init()
        _initialized = True


_devices: dict = {}


def device_of(t: torch.Tensor) -> wp.context.Device:
    d = _devices.get(t.device)
    if d is None:
        init()
        d = _devices[t.device] = wp.device_from_torch(t.device)
    return d


def stream_of(t: torch.Tensor):
    """Warp stream for torch's current CUDA stream (so Warp kernels order with torch ops), None on CPU."""
    if t.device.type != "cuda":
        return None
    return wp.stream_from_torch(torch.cuda.current_stream(t.device))


def to_wp(t: torch.Tensor, dtype=None) -> wp.array:
    """Zero-copy Warp view of a contiguous torch tensor (detached: gradients are bridged by hand)."""
    init()
    t = t.detach()
    if not t.is_contiguous():
        t = t.contiguous()
    return wp.from_torch(t, dtype=dtype, requires_grad=False)


class CachedLaunch:
    """One kernel's launch recorded once per device and re-issued with new arguments.

    ``wp.launch`` type-checks and packs every argument on every call (~50 us of Python for a kernel with ten arguments
    on a GPU host); here arguments are array descriptors (:func:`to_ctype`) and plain scalars assigned into the recorded
    launch, in the kernel's parameter order."""

    def __init__(self, kernel):
        self.kernel = kernel
        self._cmds: dict = {}

    def __call__(self, dim, args: list, like: torch.Tensor) -> None:
        dev = device_of(like)
        cmd = self._cmds.get(dev.alias)
        if cmd is None:
            cmd = self._cmds[dev.alias] = wp.launch(self.kernel, dim=dim, inputs=args, device=dev, record_cmd=True)
        else:
            cmd.set_dim(dim)
            for i, a in enumerate(args):
                cmd.set_param_at_index_from_ctype(i, a)
        cmd.launch(stream=stream_of(like))


def to_ctype(t: torch.Tensor, dtype=None):
    """A bare Warp array descriptor of a contiguous tensor for one launch, built directly (``wp.from_torch(...,
    return_ctype=True)`` costs several times more). ``dtype``: a Warp vector/matrix type consuming the trailing
    dimensions, or None for the tensor's scalar type. It holds no reference: ``t`` must stay referenced by the caller
    until the launch is queued."""
    if not t.is_contiguous():
        raise ValueError("to_ctype: expected a contiguous tensor (a temporary copy would be freed before the launch)")
    inner = len(dtype._shape_) if dtype is not None and hasattr(dtype, "_shape_") else 0
    nd = t.ndim - inner
    if inner and tuple(t.shape[nd:]) != tuple(dtype._shape_):
        raise ValueError(f"to_ctype: expected trailing dimensions {tuple(dtype._shape_)}, got shape {tuple(t.shape)}")
    esz = t.element_size()
    if nd == 0:
        return _array_t(t.data_ptr(), 0, 1, (1,), (esz,))
    return _array_t(t.data_ptr(), 0, nd, tuple(t.shape[:nd]), tuple(st * esz for st in t.stride()[:nd]))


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
    if last_dims is not None and tuple(t.shape[t.ndim - len(last_dims):]) != tuple(last_dims):
        want = ", ".join(["..."] + [str(d) for d in last_dims])
        raise ValueError(f"{name}: expected shape [{want}], got {list(t.shape)}")
    return t
