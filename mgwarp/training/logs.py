"""``metrics.csv`` of a run (and TensorBoard events when ``tensorboard`` is importable): one row per ``train.log_every``
steps with the interval means of the loss terms and accuracies, ``val_*`` columns at validation steps."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import torch

from mgwarp.runs import metrics_path

from .metrics import ACCURACY_TERMS
from .validation import VAL_COLUMNS

LOG_TERMS = ["loss", "act", "trans", "rot", "grip", "collide", "offset", "geo", "sem", "dyna", *ACCURACY_TERMS]


class MetricsLog:
    """metrics.csv (+ TensorBoard when importable); a resumed run drops rows past its checkpoint."""

    def __init__(self, run_dir: Path, resume_step: int | None):
        self.path = metrics_path(run_dir)
        self.fields = ["step", "lr", *LOG_TERMS, "it_per_s", "wall_s", *(f"val_{k}" for k in VAL_COLUMNS)]
        rows = []
        if resume_step is not None and self.path.is_file():
            with open(self.path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, self.fields)
            w.writeheader()
            w.writerows(rows)
        self.tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tensorboard"))
        except Exception:  # tensorboard not installed: CSV only
            self.tb = None

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.fields).writerow({k: row.get(k, "") for k in self.fields})
        if self.tb is not None:
            for k in ["lr", *LOG_TERMS, "it_per_s"]:
                if row.get(k, "") != "":
                    self.tb.add_scalar(f"train/{k}", float(row[k]), int(row["step"]))
            for k in VAL_COLUMNS:
                if row.get(f"val_{k}", "") not in ("", "nan"):
                    self.tb.add_scalar(f"val/{k}", float(row[f"val_{k}"]), int(row["step"]))
            self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def read_terms(pending: list[tuple[int, dict]]) -> list[dict[str, float]]:
    """[(step, train_step's terms)] -> the terms as floats (one device-to-host copy for all). Raises FloatingPointError
    naming the first step whose loss is not finite (its update has been applied; no checkpoint is written after it)."""
    if not pending:
        return []
    flat = torch.stack([v.float().reshape(()) for _, t in pending for v in t.values()]).cpu().tolist()
    out, i = [], 0
    for step, t in pending:
        vals = dict(zip(t.keys(), flat[i : i + len(t)]))
        i += len(t)
        if not math.isfinite(vals["loss"]):
            raise FloatingPointError(f"step {step}: the loss is {vals['loss']} ({vals})")
        out.append(vals)
    return out


def interval_row(step: int, lr: float, it_s: float, wall_s: float, means: dict[str, float], val: dict | None) -> dict:
    """A metrics.csv row: the interval's means of the terms, ``val``'s columns at validation steps; ``wall_s`` counts from
    the moment this process began training."""
    row = {"step": step, "lr": lr, "it_per_s": f"{it_s:.4f}", "wall_s": f"{wall_s:.3f}"}
    row.update({k: f"{v:.6g}" for k, v in means.items()})
    return row | (val or {})


def progress_text(means: dict[str, float]) -> str:
    """The progress bar's terms: the losses a run has and its action accuracy."""
    shown = " ".join(f"{k}={means[k]:.4g}" for k in ("loss", "act", "geo", "sem", "dyna") if k in means)
    return shown + f" action acc={100 * means['acc_action']:.0f}%"


def progress_bar(console=None, enabled: bool = True):
    """rich's training bar (on stderr unless ``console`` is given): steps, it/s, time left and the interval's terms."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("[bold]train[/]"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[terms]}"),
        console=console or Console(stderr=True),
        transient=False,
        disable=not enabled,
    )


__all__ = ["LOG_TERMS", "MetricsLog", "interval_row", "progress_bar", "progress_text", "read_terms"]
