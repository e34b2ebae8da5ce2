"""Per-stage wall-clock timing (CUDA-synchronised) for the benchmark and the trainer's stage split."""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict

import torch


class StageTimer:
    """``with timer("encoder"): ...`` accumulates seconds per stage; on CUDA it synchronises around each stage."""

    def __init__(self, device: torch.device | str | None = None, enabled: bool = True):
        self.cuda = device is not None and torch.device(device).type == "cuda"
        self.enabled = enabled
        self.totals: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)

    @contextlib.contextmanager
    def __call__(self, stage: str):
        if not self.enabled:
            with torch.profiler.record_function(stage):  # a named range for bench/train_step.py --profile (cheap otherwise)
                yield
            return
        if self.cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self.cuda:
                torch.cuda.synchronize()
            self.totals[stage] += time.perf_counter() - t0
            self.counts[stage] += 1

    def reset(self) -> None:
        self.totals.clear()
        self.counts.clear()


class _NoTimer:
    @contextlib.contextmanager
    def __call__(self, stage: str):
        yield


NO_TIMER = _NoTimer()


class TimeBudget:
    """A wall-clock budget of ``minutes`` from now (0: none), and the step it is projected to end at (the trainer's
    ``train.max_minutes``: the cosine schedule's horizon follows it)."""

    def __init__(self, minutes: float, start_step: int):
        self.seconds, self.start_step = 60.0 * minutes, start_step
        self.t0 = time.perf_counter()

    @property
    def enabled(self) -> bool:
        return self.seconds > 0

    def spent(self) -> bool:
        return self.enabled and time.perf_counter() - self.t0 >= self.seconds

    def horizon(self, done: int, now: float) -> float:
        """The step the budget ends at, at the wall rate since this process began."""
        el = now - self.t0
        return done + (done - self.start_step) / max(el, 1e-9) * max(self.seconds - el, 0.0)


__all__ = ["TimeBudget", "NO_TIMER", "StageTimer"]
