"""Checkpoints: one safetensors file per save (model, optimizer and RNG tensors; step, scheduler and optimizer scalars as JSON
metadata), written atomically (temporary name + rename). ``<run>/checkpoints/step_XXXXXXX.safetensors`` keeps the last K;
``last.safetensors`` is always the newest; ``best.safetensors`` (written by validation, :func:`save_best`) is the step that
scored best on the validation demos, its scores in the metadata key ``val``. Nothing is pickled.

Integrity: the metadata holds ``tensors_sha256``, a SHA-256 over every tensor's name, dtype, shape and bytes. Reading verifies
it, and an empty, truncated, foreign or mismatched file raises :class:`CheckpointError` (one line naming the file); a model
whose weights are not all finite is refused. :func:`resume_checkpoint` picks the newest good checkpoint of a run (``last``
first), saying which bad ones it passed over.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from mgwarp.io import atomic_write_bytes
from mgwarp.runs import checkpoints_dir

FORMAT = "mgwarp-checkpoint-1"
LAST, BEST = "last.safetensors", "best.safetensors"  # in the run's checkpoints_dir (mgwarp.runs)


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message is one line naming it."""


def tensors_sha256(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over (name, dtype, shape, bytes) of every tensor, in name order: independent of the file layout."""
    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k].detach().cpu().contiguous()
        h.update(f"{k}|{str(t.dtype)}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy())  # a view: no copy of the bytes
    return h.hexdigest()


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
        "tensors_sha256": tensors_sha256(tensors),
        **(extra_meta or {}),
    }
    return st_save(tensors, metadata=meta)


def save_checkpoint(run_dir: str | Path, step: int, model: torch.nn.Module, optimizer, scheduler, keep: int) -> Path:
    """Write step_<step> and last; drop step files beyond the newest ``keep``."""
    ckdir = checkpoints_dir(run_dir)
    blob = _blob(step, model, optimizer, scheduler)
    path = ckdir / f"step_{step:07d}.safetensors"
    atomic_write_bytes(path, blob)
    atomic_write_bytes(ckdir / LAST, blob)
    steps = sorted(ckdir.glob("step_*.safetensors"))
    for old in steps[: max(0, len(steps) - max(1, keep))]:
        old.unlink(missing_ok=True)
    return path


def save_best(run_dir: str | Path, step: int, model: torch.nn.Module, optimizer, scheduler, val: dict) -> Path:
    """Write ``best.safetensors`` (a complete checkpoint) with the validation scores ``val`` in its metadata."""
    path = checkpoints_dir(run_dir) / BEST
    atomic_write_bytes(path, _blob(step, model, optimizer, scheduler, {"val": json.dumps(val)}))
    return path


def read_best(run_dir: str | Path) -> tuple[int, dict] | None:
    """(step, validation scores) of the run's best checkpoint, or None when it has none."""
    path = checkpoints_dir(run_dir) / BEST
    if not path.is_file():
        return None
    _, meta = read_checkpoint(path)
    return int(meta["step"]), json.loads(meta.get("val", "{}"))


def read_checkpoint(path: str | Path, verify: bool = True) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(tensors, metadata) of a checkpoint, checked: CheckpointError for an empty, truncated, foreign or corrupt file (its
    ``tensors_sha256`` recomputed when ``verify``) or non-finite model weights."""
    from safetensors import SafetensorError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    data = path.read_bytes()
    if not data:
        raise CheckpointError(f"{path}: empty file (0 bytes), expected a safetensors checkpoint")
    n = int.from_bytes(data[:8], "little") if len(data) >= 8 else -1
    if n < 2 or 8 + n > len(data):
        raise CheckpointError(
            f"{path}: truncated or not a safetensors file ({len(data)} bytes; its header needs {8 + max(n, 0)})"
        )
    try:
        header = json.loads(data[8 : 8 + n])
    except (ValueError, UnicodeDecodeError):
        raise CheckpointError(f"{path}: corrupt safetensors header (not valid JSON)") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: corrupt safetensors header (not a mapping)")
    meta = header.get("__metadata__") or {}
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: expected an mgwarp checkpoint ({FORMAT}), got format {meta.get('format')!r}")
    ends = [
        v["data_offsets"][1] for k, v in header.items() if k != "__metadata__" and isinstance(v, dict) and "data_offsets" in v
    ]
    if 8 + n + max(ends, default=0) > len(data):
        raise CheckpointError(f"{path}: truncated ({len(data)} bytes, the header describes {8 + n + max(ends, default=0)})")
    try:
        tensors = st_load(data)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: unreadable safetensors data ({' '.join(str(e).split())})") from None
    for key in ("step", "optimizer", "scheduler"):
        if key not in meta:
            raise CheckpointError(f"{path}: metadata lacks {key!r} (an incomplete or foreign checkpoint)")
    want = meta.get("tensors_sha256")
    if verify and want is not None and tensors_sha256(tensors) != want:
        raise CheckpointError(f"{path}: tensor checksum mismatch (the file is corrupt; its tensors_sha256 does not match)")
    for k, v in tensors.items():
        if k.startswith("model.") and v.is_floating_point() and not bool(torch.isfinite(v).all()):
            bad = int((~torch.isfinite(v)).sum())
            raise CheckpointError(f"{path}: {bad} non-finite value(s) in weight {k[6:]}; refusing to use this checkpoint")
    return tensors, meta


def checkpoint_path(run_dir: str | Path, ckpt: str, validated: bool = True) -> Path:
    """``last``, ``best`` (the best validation pass's, :mod:`mgwarp.training.validation`; the last for a run trained without
    validation, ``validated`` False) or a step number -> that checkpoint file of the run."""
    d = checkpoints_dir(run_dir)
    if ckpt == "last" or (ckpt == "best" and not validated):
        p = d / LAST
    elif ckpt == "best":
        p = d / BEST
        if not p.is_file() and (d / LAST).is_file():
            raise FileNotFoundError(
                f"checkpoint not found: {p} (no validation pass has run yet: one runs every train.val_every "
                f"steps and at the end; use --ckpt last)"
            )
    elif ckpt.isdigit():
        p = d / f"step_{int(ckpt):07d}.safetensors"
    else:
        raise ValueError(f"--ckpt: expected last, best or a step number, got {ckpt!r}")
    if not p.is_file():
        have = sorted(x.name for x in d.glob("*.safetensors")) if d.is_dir() else []
        raise FileNotFoundError(f"checkpoint not found: {p} (available: {', '.join(have) or 'none'})")
    return p


def checkpoint_candidates(run_dir: str | Path) -> list[Path]:
    """A run's checkpoints, newest first: last, then step_* by decreasing step."""
    ckdir = checkpoints_dir(run_dir)
    steps = sorted(ckdir.glob("step_*.safetensors"), reverse=True)
    last = ckdir / LAST
    return ([last] if last.is_file() else []) + steps


def resume_checkpoint(run_dir: str | Path, log=print) -> Path | None:
    """The newest checkpoint of a run that reads and verifies (``last`` first, then step files, newest first); each bad one
    passed over gets one ``log`` line naming it and why. None when the run has no checkpoint file; CheckpointError when it
    has some and none is good."""
    bad = []
    for p in checkpoint_candidates(run_dir):
        try:
            read_checkpoint(p)
        except CheckpointError as e:
            bad.append(str(e))
            continue
        if bad:
            log(f"{'; '.join(bad)}; resuming from the newest good checkpoint, {p}")
        return p
    if bad:
        raise CheckpointError(f"no usable checkpoint in {Path(run_dir) / 'checkpoints'}: {'; '.join(bad)}")
    return None


def resume_step(run_dir: str | Path, log=print) -> int:
    """The step a run resumes at: that of its newest good checkpoint (:func:`resume_checkpoint`), 0 when it has none."""
    ck = resume_checkpoint(run_dir, log=log)
    return int(read_checkpoint(ck)[1]["step"]) if ck is not None else 0


def export_weights(src: str | Path, dst: str | Path, extra_meta: dict | None = None) -> Path:
    """A checkpoint's model weights alone (no optimizer, RNG or scheduler state: a third of the size), in the checkpoint
    format with its own checksum, for a policy to ship or share; :func:`load_checkpoint` reads it without an optimizer."""
    tensors, meta = read_checkpoint(src)
    model = {k: v for k, v in tensors.items() if k.startswith("model.")}
    out = {
        "format": FORMAT,
        "step": meta["step"],
        "optimizer": json.dumps({"scalars": {}, "param_groups": []}),
        "scheduler": "{}",
        "weights_only": "1",
        "tensors_sha256": tensors_sha256(model),
        **(extra_meta or {}),
    }
    atomic_write_bytes(Path(dst), st_save(model, metadata=out))
    return Path(dst)


def load_checkpoint(path: str | Path, model: torch.nn.Module, optimizer=None, scheduler=None, restore_rng: bool = True) -> int:
    """Restore model (strict), optimizer, scheduler and RNG from ``path``; returns the step it was saved at."""
    tensors, meta = read_checkpoint(path)
    msd = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    own = model.state_dict()
    missing, unexpected = [k for k in own if k not in msd], [k for k in msd if k not in own]
    shape = [f"{k} {list(v.shape)} vs {list(own[k].shape)}" for k, v in msd.items() if k in own and v.shape != own[k].shape]
    if missing or unexpected or shape:  # checked here: load_state_dict reports a size mismatch as a multi-line traceback
        raise ValueError(
            f"{path}: checkpoint does not match the model (missing {missing[:5]}, unexpected {unexpected[:5]}, shape "
            f"{shape[:3]}); was it made with another model config or an older mgwarp architecture?"
        )
    model.load_state_dict(msd)
    if meta.get("weights_only") == "1" and (optimizer is not None or scheduler is not None or restore_rng):
        raise CheckpointError(
            f"{path}: a weights-only checkpoint (export_weights) holds no optimizer, scheduler or RNG state to resume"
        )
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


__all__ = [
    "BEST",
    "checkpoint_candidates",
    "checkpoint_path",
    "CheckpointError",
    "export_weights",
    "FORMAT",
    "LAST",
    "load_checkpoint",
    "read_best",
    "read_checkpoint",
    "resume_checkpoint",
    "resume_step",
    "save_best",
    "save_checkpoint",
    "tensors_sha256",
]
