"""torch.distributed plumbing for ``mg train``: one process per GPU under torchrun (NCCL on CUDA, gloo on CPU).

``mg train exp.yaml --gpus N`` re-runs itself as ``torchrun --standalone --nproc_per_node=N -m mgwarp.cli train exp.yaml ...``
(:func:`launch`, with ``NCCL_NVLS_ENABLE=0``); each process reads its rank from torchrun's environment (:func:`from_env`) and
joins the group in :func:`setup`. Single-process runs go through the same functions with world size 1 and do no collective.
Nothing is pickled between ranks: strings (the run directory) travel as byte tensors (:func:`broadcast_str`).

**What the trainer does under DDP** (:class:`~mgwarp.training.trainer.Trainer`): each rank trains the same model wrapped in
:class:`torch.nn.parallel.DistributedDataParallel` on its own device (cuda:LOCAL_RANK with NCCL; CPU with gloo) and its slice of
each step's global batch (:class:`~mgwarp.data.dataset.StepSampler`): the effective batch is ``train.batch_size`` (per process) x
world size, and the gradients DDP averages are those of the global batch's loss:

- L_act is a batch mean over equal slices, so the mean of the ranks' losses is the global batch mean.
- The render losses are means over the samples that have a supervision view; each rank's term is rescaled by
  ``n_rank * W / n_global`` (counts all-reduced each step), so the ranks' mean is the global batch's masked mean.
- The augmentation transform of global sample g is the one a single process draws for it (rank r replays the draws of the
  samples before its slice).
- BatchNorm (3D encoder): on CUDA the layers become :class:`torch.nn.SyncBatchNorm`, so statistics are over the global batch as
  in one process. torch's SyncBatchNorm is CUDA-only, so on CPU/gloo statistics are per rank (per-rank batch); the only
  difference from a one-process run of the same effective batch (tested within a tolerance).
- Parameters without a gradient (the deformation predictor during ``train.dyna_warmup``, branches whose lambda is 0):
  ``find_unused_parameters`` is on only when some step of the run leaves a parameter unused (off for a run, or resumed run,
  that starts after the warm-up with every lambda > 0).
- Dropout: each rank reseeds torch's RNG at every step from (seed, step, rank), so ranks drop different units and a resumed
  DDP run repeats its uninterrupted masks.
- Rank 0 alone writes metrics.csv (terms averaged over ranks), previews and checkpoints; a checkpoint holds the unwrapped
  module's state dict (SyncBatchNorm keys equal BatchNorm's), so DDP and one-process runs resume from each other. Ctrl-C:
  torchrun forwards SIGINT to every rank; the ranks agree (all-reduce) to stop after the same step.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from mgwarp.device import wants_cuda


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
        return DistInfo(
            int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))
        )
    except ValueError as e:
        raise ValueError(f"RANK/WORLD_SIZE/LOCAL_RANK: expected integers from torchrun, got {e}") from None


def setup(device: str) -> tuple[DistInfo, torch.device]:
    """Join the process group when launched by torchrun and pick this rank's device.

    ``device`` is the experiment's device key (auto | cpu | cuda | cuda:N). Under torchrun with CUDA, rank r uses
    cuda:LOCAL_RANK and NCCL; on CPU, gloo. Joining twice is a no-op.
    """
    info = from_env()
    want_cuda = wants_cuda(device)
    if want_cuda and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} asked for CUDA but torch sees no GPU")
    if info.enabled:
        if want_cuda:
            n = torch.cuda.device_count()
            if info.local_rank >= n:
                raise ValueError(
                    f"--gpus/--nproc_per_node: local rank {info.local_rank} needs cuda:{info.local_rank}, but torch sees {n} GPU(s)"
                )
            torch.cuda.set_device(info.local_rank)
            dev = torch.device("cuda", info.local_rank)
        else:
            dev = torch.device("cpu")
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if want_cuda else "gloo")
        if dist.get_world_size() != info.world_size:
            raise ValueError(f"WORLD_SIZE={info.world_size} but the process group has {dist.get_world_size()} ranks")
        return info, dev
    if want_cuda:
        return info, torch.device(device if device.startswith("cuda") else "cuda")
    return info, torch.device("cpu")


def check_gpus(nproc: int, device: str) -> None:
    """``mg train --gpus N`` before launching: N >= 1, and N GPUs present when the experiment runs on CUDA."""
    if nproc < 1:
        raise ValueError(f"--gpus: expected at least 1, got {nproc}")
    if wants_cuda(device):
        n = torch.cuda.device_count()
        if n < nproc:
            raise ValueError(f"--gpus {nproc}: device={device!r} needs {nproc} GPUs (one process each), but torch sees {n}")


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


def broadcast_str(text: str | None, info: DistInfo, device: torch.device) -> str | None:
    """Rank 0's ``text`` on every rank (UTF-8 bytes in a tensor; no pickling). One process: ``text`` itself."""
    if not info.enabled:
        return text
    data = (text or "").encode() if info.is_main else b""
    n = torch.tensor([len(data)], dtype=torch.int64, device=device)
    dist.broadcast(n, 0)
    buf = torch.zeros(int(n), dtype=torch.uint8, device=device)
    if info.is_main and len(data):
        buf.copy_(torch.frombuffer(bytearray(data), dtype=torch.uint8))
    dist.broadcast(buf, 0)
    return bytes(buf.cpu().tolist()).decode()


def any_across(flag: bool, info: DistInfo, device: torch.device) -> bool:
    """True on every rank if ``flag`` is True on any (so all ranks stop at the same step)."""
    if not info.enabled:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def sum_across(values: list[float], info: DistInfo, device: torch.device) -> list[float]:
    """Element-wise sum over ranks (e.g. how many samples of the global batch have a supervision view)."""
    if not info.enabled:
        return list(values)
    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


def torchrun_command(nproc: int, argv: list[str]) -> list[str]:
    """The command ``mg train --gpus N`` runs: torchrun over ``python -m mgwarp.cli`` with the same arguments."""
    if nproc < 1:
        raise ValueError(f"--gpus: expected at least 1, got {nproc}")
    # torchrun's module under this interpreter (a `torchrun` on PATH may belong to another environment)
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}", "-m", "mgwarp.cli"] + argv


def launch(nproc: int, argv: list[str]) -> int:
    """Run ``mg`` under torchrun with ``nproc`` processes and return its exit code.

    On Ctrl-C torchrun forwards one SIGINT to each worker (they run in their own sessions) and SIGKILLs them 30 s later; the
    trainer's ranks agree to stop after the current step and rank 0 checkpoints. This process keeps waiting for torchrun.
    """
    env = dict(os.environ)
    env.setdefault("NCCL_NVLS_ENABLE", "0")  # NVLink multicast off, as the lent machines require
    env.setdefault("OMP_NUM_THREADS", "1")
    proc = subprocess.Popen(torchrun_command(nproc, argv), env=env)
    interrupted = False
    while True:
        try:
            rc = proc.wait()
            return (
                130 if interrupted and rc != 0 else rc
            )  # torchrun itself exits 1 on SIGINT; say "interrupted" as one process does
        except KeyboardInterrupt:
            interrupted = True


def all_parameters_used(loss, dyna_warmup: int, step: int) -> bool:
    """Whether every step from ``step`` on gives every agent parameter a gradient: all three world-model lambdas of
    ``loss`` (the experiment's LossConfig) > 0 and the deformation warm-up over (else DDP needs ``find_unused_parameters``)."""
    return loss.geo > 0 and loss.sem > 0 and loss.dyna > 0 and step >= dyna_warmup


def step_seed(seed: int, step: int, rank: int) -> int:
    """torch's seed for rank ``rank`` at ``step`` of a DDP run (dropout masks)."""
    return int(np.random.SeedSequence([seed, step, 2, rank]).generate_state(1, np.uint64)[0] >> 1)


def global_render_means(total, terms: dict, targets: dict, weights: dict, info: DistInfo, device: torch.device):
    """(total, terms) with this rank's masked render means rescaled so that their mean over ranks is the global batch's
    masked mean (each by ``n_rank * W / n_global``, the counts of samples with a supervision view all-reduced)."""
    keys = [k for k in ("geo", "sem", "dyna") if k in terms]
    if not keys:
        return total, terms
    local = [float(targets["has_cur"].sum()), float(targets["has_next"].sum())]
    glob = sum_across(local, info, device)
    W = info.world_size
    total = terms["act"]
    for k in keys:
        i = 1 if k == "dyna" else 0
        terms[k] = terms[k] * (local[i] * W / max(glob[i], 1.0))
        total = total + weights[k] * terms[k]
    terms["loss"] = total
    return total, terms


def actions_before_slice(sampler, dataset, info: DistInfo, step: int) -> list:
    """Rank r > 0 with augmentation: the actions of global samples 0 .. r*b-1 of ``step`` (their transform draws come
    before this rank's)."""
    items = sampler.global_batch(step)[: info.rank * sampler.batch_size]
    return [dataset.action(idx) for idx, _, _ in items]


__all__ = [
    "actions_before_slice",
    "all_parameters_used",
    "any_across",
    "barrier",
    "broadcast_str",
    "check_gpus",
    "cleanup",
    "DistInfo",
    "from_env",
    "global_render_means",
    "launch",
    "mean_across",
    "setup",
    "step_seed",
    "sum_across",
    "torchrun_command",
]
