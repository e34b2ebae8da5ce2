"""Torch <-> Warp plumbing shared by the Warp kernel modules: zero-copy views, device mapping, launches (the argument checks
and uploads, which need no Warp, are in ``_tensors``)."""

from __future__ import annotations

import os

import torch
import warp as wp

from warp._src.types import array_t as _array_t  # the launch descriptor wp.from_torch(return_ctype=True) builds

from ._tensors import check_float_tensor, upload  # noqa: F401  (torch only: they live where Warp is not needed)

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


def device_of(t: torch.Tensor) -> wp.Device:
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
