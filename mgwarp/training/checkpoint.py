"""Checkpoints: one safetensors file per save (model, optimizer and RNG tensors; step, scheduler and optimizer scalars as JSON
metadata), written atomically (temporary name + rename). ``<run>/checkpoints/step_XXXXXXX.safetensors`` keeps the last K;
``last.safetensors`` is always the newest; ``best.safetensors`` (written by validation, :func:`save_best`) is the step that
scored best on the validation demos, its scores in the metadata key ``val``. Nothing is pickled.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from mgwarp.io import atomic_write_bytes

FORMAT = "mgwarp-checkpoint-1"


def _split_optimizer(sd: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optim.{pid}.{k}"] = v
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"scalars": scalars, "param_groups": sd["param_groups"]}


def _join_optimizer(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict = {}
    for key, v in tensors.items():
        if key.startswith("optim."):
            _, pid, k = key.split(".", 2)
            state.setdefault(int(pid), {})[k] = v
    for key, v in meta["scalars"].items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    return {"state": state, "param_groups": meta["param_groups"]}


def _blob(step: int, model: torch.nn.Module, optimizer, scheduler, extra_meta: dict | None = None) -> bytes:
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    opt_t, opt_meta = _split_optimizer(optimizer.state_dict())
    tensors.update({k: v.detach().cpu().contiguous() for k, v in opt_t.items()})
    tensors["rng.torch"] = torch.get_rng_state()
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    meta = {
        "format": FORMAT,
        "step": str(step),
        "optimizer": json.dumps(opt_meta),
        "scheduler": json.dumps(scheduler.state_dict()),
        **(extra_meta or {}),
    }
    return st_save(tensors, metadata=meta)


def save_checkpoint(run_dir: str | Path, step: int, model: torch.nn.Module, optimizer, scheduler, keep: int) -> Path:
    """Write step_<step> and last; drop step files beyond the newest ``keep``."""
    ckdir = Path(run_dir) / "checkpoints"
    blob = _blob(step, model, optimizer, scheduler)
    path = ckdir / f"step_{step:07d}.safetensors"
    atomic_write_bytes(path, blob)
    atomic_write_bytes(ckdir / "last.safetensors", blob)
    steps = sorted(ckdir.glob("step_*.safetensors"))
    for old in steps[: max(0, len(steps) - max(1, keep))]:
        old.unlink(missing_ok=True)
    return path


def save_best(run_dir: str | Path, step: int, model: torch.nn.Module, optimizer, scheduler, val: dict) -> Path:
    """Write ``best.safetensors`` (a complete checkpoint) with the validation scores ``val`` in its metadata."""
    path = Path(run_dir) / "checkpoints" / "best.safetensors"
    atomic_write_bytes(path, _blob(step, model, optimizer, scheduler, {"val": json.dumps(val)}))
    return path


def read_best(run_dir: str | Path) -> tuple[int, dict] | None:
    """(step, validation scores) of the run's best checkpoint, or None when it has none."""
    path = Path(run_dir) / "checkpoints" / "best.safetensors"
    if not path.is_file():
        return None
    _, meta = read_checkpoint(path)
    return int(meta["step"]), json.loads(meta.get("val", "{}"))


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    data = path.read_bytes()

    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    meta = header.get("__metadata__", {})
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: expected an mgwarp checkpoint ({FORMAT}), got format {meta.get('format')!r}")
    return st_load(data), meta


def load_checkpoint(path: str | Path, model: torch.nn.Module, optimizer=None, scheduler=None, restore_rng: bool = True) -> int:
    """Restore model (strict), optimizer, scheduler and RNG from ``path``; returns the step it was saved at."""
    tensors, meta = read_checkpoint(path)
    msd = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    own = model.state_dict()
    missing, unexpected = [k for k in own if k not in msd], [k for k in msd if k not in own]
    shape = [f"{k} {list(v.shape)} vs {list(own[k].shape)}" for k, v in msd.items() if k in own and v.shape != own[k].shape]
    if missing or unexpected or shape:  # checked here: load_state_dict reports a size mismatch as a multi-line traceback
        raise ValueError(f"{path}: checkpoint does not match the model (missing {missing[:5]}, unexpected {unexpected[:5]}, shape "
                         f"{shape[:3]}); was it made with another model config or an older mgwarp architecture?")
    model.load_state_dict(msd)
    if optimizer is not None:
        sd = _join_optimizer(tensors, json.loads(meta["optimizer"]))
        optimizer.load_state_dict(sd)
    if scheduler is not None:
        scheduler.load_state_dict(json.loads(meta["scheduler"]))
    if restore_rng:
        torch.set_rng_state(tensors["rng.torch"])
        if torch.cuda.is_available():
            cuda = [tensors[k] for k in sorted(k for k in tensors if k.startswith("rng.cuda."))]
            if len(cuda) == torch.cuda.device_count():
                torch.cuda.set_rng_state_all(cuda)
    return int(meta["step"])
