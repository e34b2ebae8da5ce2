"""Device names, the one parser: the experiment's ``device`` key (``auto | cpu | cuda | cuda:N``) -> a torch device, whether
it means CUDA, and a torch device's Warp name.

torch is imported inside the functions that need it: :mod:`mgwarp.config` checks names here at load time, and the config
must stay importable without torch (the task layer reads it).
"""

from __future__ import annotations

DEVICE_NAMES = "auto, cpu, cuda or cuda:N"


def is_device_name(name: str) -> bool:
    """Whether ``name`` is a device key: auto, cpu, cuda or cuda:N."""
    return name in ("auto", "cpu", "cuda") or (name.startswith("cuda:") and name[5:].isdigit())


def wants_cuda(name: str) -> bool:
    """Whether the device key ``name`` runs on CUDA here: cuda, cuda:N, or auto when torch sees a GPU."""
    import torch

    return name.startswith("cuda") or (name == "auto" and torch.cuda.is_available())


def resolve_device(name: str):
    """The device key -> ``torch.device``; auto: CUDA when torch sees it, else the CPU. Refuses CUDA that is not there."""
    import torch

    if not is_device_name(name):
        raise ValueError(f"device: expected {DEVICE_NAMES}, got {name!r}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError(f"device: {name!r} asked for, but torch sees no CUDA device (use device=cpu or auto)")
    return torch.device(name)


def warp_device(device, what: str = "--batch-worlds") -> str:
    """The Warp device name of a torch device (batched worlds run where the policy runs)."""
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        return f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
    if device.type == "cpu":
        return "cpu"
    raise ValueError(f"{what}: batched worlds run on cpu or cuda devices, got the policy's device {device}")


__all__ = ["DEVICE_NAMES", "is_device_name", "resolve_device", "wants_cuda", "warp_device"]
