"""torch.distributed plumbing for ``mg train``: one process per GPU under torchrun (NCCL on CUDA, gloo on CPU).

Single-process runs go through the same functions with world size 1, so the trainer has one code path.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def from_env() -> DistInfo:
    """Rank and world size as torchrun sets them (RANK, WORLD_SIZE, LOCAL_RANK); a plain process is rank 0 of 1."""
    try:
        return DistInfo(int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0)))
    except ValueError as e:
        raise ValueError(f"RANK/WORLD_SIZE/LOCAL_RANK: expected integers from torchrun, got {e}") from None


def setup(device: str) -> tuple[DistInfo, torch.device]:
    """Join the process group when launched by torchrun and pick this rank's device.

    ``device`` is the experiment's device key (auto | cpu | cuda | cuda:N). Under torchrun with CUDA, rank r uses
    cuda:LOCAL_RANK and NCCL; on CPU, gloo.
    """
    info = from_env()
    want_cuda = device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())
    if want_cuda and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} asked for CUDA but torch sees no GPU")
    if info.enabled:
        if want_cuda:
            torch.cuda.set_device(info.local_rank)
            dev = torch.device("cuda", info.local_rank)
        else:
            dev = torch.device("cpu")
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if want_cuda else "gloo")
        return info, dev
    if want_cuda:
        return info, torch.device(device if device.startswith("cuda") else "cuda")
    return info, torch.device("cpu")


def cleanup() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def mean_across(values: dict[str, float], info: DistInfo, device: torch.device) -> dict[str, float]:
    """Average scalar metrics over ranks (for logging from rank 0); a no-op in one process."""
    if not info.enabled or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    t /= info.world_size
    return dict(zip(keys, t.tolist()))


def torchrun_command(nproc: int, argv: list[str]) -> list[str]:
    """The command ``mg train --gpus N`` runs: torchrun over ``python -m mgwarp.cli`` with the same arguments."""
    if nproc < 1:
        raise ValueError(f"--gpus: expected at least 1, got {nproc}")
    exe = shutil.which("torchrun")
    head = [exe] if exe else [sys.executable, "-m", "torch.distributed.run"]
    return head + ["--standalone", f"--nproc_per_node={nproc}", "-m", "mgwarp.cli"] + argv


def launch(nproc: int, argv: list[str]) -> int:
    """Run ``mg`` under torchrun with ``nproc`` processes and return its exit code."""
    env = dict(os.environ)
    env.setdefault("NCCL_NVLS_ENABLE", "0")  # NVLink multicast off, as the lent machines require
    env.setdefault("OMP_NUM_THREADS", "1")
    return subprocess.call(torchrun_command(nproc, argv), env=env)
