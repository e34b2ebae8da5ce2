"""The training loop behind ``mg train``: data -> lifting/augmentation/voxelization -> agent -> losses -> optimizer step.

Per step s (0-based): the :class:`~mgwarp.data.dataset.StepSampler` batch of step s made agent inputs, action labels and
render targets by :func:`mgwarp.training.batch.prepare_batch` (its own SE(3) augmentation per sample); the agent's
forward with the branches the loss weights ask for (L_dyna and the deformation predictor stay off for the first
``train.dyna_warmup`` steps, with zero gradients then, as the official branch at lambda 0); the loss; backward; the
optimizer and schedule step. After each step, in order (:meth:`Trainer._after_step`): the time budget, the log row,
validation, the preview, the checkpoint, the test hook, stopping.

Outputs in the run directory: ``metrics.csv`` (:mod:`~mgwarp.training.logs`), with ``val_*`` columns from the validation
pass every ``train.val_every`` steps and at the end (:mod:`~mgwarp.training.validation`; the best pass is
``checkpoints/best.safetensors``); ``previews/`` every ``train.preview_every`` steps (:mod:`~mgwarp.training.preview`);
``checkpoints/`` every ``train.checkpoint_every`` steps and at the end. Ctrl-C finishes the current step, writes a
checkpoint and stops (a second Ctrl-C aborts at once); ``--resume`` continues from ``checkpoints/last.safetensors`` and,
on CPU, reproduces the uninterrupted run exactly. Under torchrun (``mg train --gpus N``) each rank trains a DDP-wrapped
copy on its slice of every global batch: :mod:`~mgwarp.training.distributed` says how the result equals one process's.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mgwarp.checkpoint import LAST, load_checkpoint, read_best, resume_checkpoint, save_best, save_checkpoint
from mgwarp.schema import Experiment
from mgwarp.runs import checkpoints_dir
from mgwarp.data.dataset import DemoDataset, StepSampler, make_loader
from mgwarp.device import resolve_device
from mgwarp.models.actions import ActionSpace
from mgwarp.models.agent import Branches, ManiGaussianAgent
from mgwarp.timing import StageTimer, TimeBudget

from . import distributed
from .batch import FrozenEncoders, loss_weights, prepare_batch
from .logs import MetricsLog, interval_row, progress_bar, progress_text, read_terms
from .losses import total_loss
from .metrics import action_accuracy
from .optim import make_optimizer, make_scheduler, zero_missing_grads
from .preview import save_preview
from .runtime import configure_torch
from .validation import VAL_COLUMNS, Validator, score, summary_line, training_episodes


@dataclass
class _Loop:
    """What one :meth:`Trainer.run` carries from step to step."""

    budget: TimeBudget
    progress: Any  # rich's Progress (or mgwarp.training.logs' quiet stand-in)
    logs: MetricsLog | None
    bar: int = 0
    pending: list = field(default_factory=list)  # this interval's (step, terms), still on the device
    interval: dict = field(default_factory=dict)  # this interval's terms, read
    t_interval: float = 0.0
    it_s: float = float("nan")
    status: str = "finished"
    loader: Any = None


class Trainer:
    def __init__(self, exp: Experiment, run_dir: str | Path, resume: bool = False, device: str | None = None, console=None):
        self.exp = exp
        self.run_dir = Path(run_dir)
        self.device = resolve_device(device or exp.device)
        self.dist = distributed.from_env()
        if self.dist.enabled:  # under torchrun: join the group; rank r's device is cuda:LOCAL_RANK (or the CPU)
            self.dist, self.device = distributed.setup(device or exp.device)
        t = exp.train
        configure_torch(exp, self.device)
        episodes, val_episodes = training_episodes(exp)
        self.dataset = DemoDataset(
            episodes, exp.data.sample_every, exp.eval.max_steps, exp.data.image_size, exp.data.input_cameras
        )
        self.frozen = FrozenEncoders(exp, self.device)
        # rank 0 alone validates (it writes the best checkpoint); validation runs the unwrapped module in eval mode
        self.validator = Validator(exp, val_episodes, self.frozen, self.device) if val_episodes and self.dist.is_main else None
        if hasattr(self.frozen.language, "require"):  # precomputed features: every instruction of the demos, checked now
            self.frozen.language.require(
                self.dataset.instructions + (self.validator.dataset.instructions if self.validator else [])
            )
        torch.manual_seed(exp.train.seed)  # after the frozen encoders: the agent's initialisation depends on the seed only
        self.model = ManiGaussianAgent(exp, self.frozen.language.dim).to(self.device)
        if t.compile:
            # in place (nn.Module.compile): parameter names, and so checkpoints, are those of the eager model. The Warp
            # parts (lifting, voxelization, splatting) stay eager; the 100^3 convolutions and the PerceiverIO get fused.
            self.model.encoder.compile()
            self.model.policy.compile()
        if self.dist.enabled and self.device.type == "cuda":
            self.model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.model)  # global-batch statistics, as one process
        self.optimizer = make_optimizer(self.model.parameters(), exp.optim)
        self.scheduler = make_scheduler(self.optimizer, exp.optim, t.steps)
        self.step = 0
        if resume:
            ck = resume_checkpoint(
                self.run_dir, log=lambda m: print(f"resume: {m}", file=sys.stderr) if self.dist.is_main else None
            )
            self.step = load_checkpoint(ck or checkpoints_dir(self.run_dir) / LAST, self.model, self.optimizer, self.scheduler)
        self.net = self.model  # what the forward goes through: the module itself, or its DDP wrapper
        self.find_unused = False
        if self.dist.enabled:
            self.find_unused = not distributed.all_parameters_used(exp.loss, t.dyna_warmup, self.step)
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=self.find_unused,
            )
        self.sampler: StepSampler | None = None
        self.best: tuple[int, tuple] | None = None  # (step, score) of checkpoints/best.safetensors
        prev = read_best(self.run_dir) if resume and self.validator is not None else None
        if prev is not None and prev[0] <= self.step and "acc_action" in prev[1]:  # one past the checkpoint: a lost future
            self.best = (prev[0], score(prev[1]))
        self.last_val: dict | None = None
        self.timer = StageTimer(self.device)
        self.console = console
        self._stop = False

    # ------------------------------------------------------------------------------------------------------ one step
    def train_step(self, batch: dict, step: int) -> dict[str, float]:
        exp, timer = self.exp, self.timer
        weights = loss_weights(exp, step)
        branches = Branches.from_weights(weights["geo"], weights["sem"], weights["dyna"])
        self.model.train()
        skip: tuple | list = ()
        if self.dist.enabled:
            torch.manual_seed(distributed.step_seed(exp.train.seed, step, self.dist.rank))  # dropout: per rank, per step
            if exp.train.augment.enabled and self.dist.rank > 0 and self.sampler is not None:
                skip = distributed.actions_before_slice(self.sampler, self.dataset, self.dist, step)
        inputs, labels, targets = prepare_batch(batch, exp, step, self.frozen, self.device, weights, timer, skip)
        amp = torch.autocast("cuda", dtype=torch.bfloat16) if exp.train.precision == "bf16" else contextlib.nullcontext()
        with amp:
            out = self.net(inputs, branches, timer)
            total, terms = total_loss(out, labels, targets, weights)
        if self.dist.enabled:
            total, terms = distributed.global_render_means(total, terms, targets, weights, self.dist, self.device)
        with timer("backward"):
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            if exp.loss.dyna > 0 and weights["dyna"] == 0:  # the deformation predictor's warm-up: zero gradients, as the official
                zero_missing_grads(self.model.deformation)
        with timer("optimizer"):
            self.optimizer.step()
            self.scheduler.step()
        terms.update(action_accuracy(out, labels, ActionSpace.of(exp)))
        self._last = (inputs, targets, out)
        # Detached device scalars: reading them here would be a host sync per step and keep the GPU's queue empty while
        # the next batch is prepared. run() reads them at its log steps (read_terms), where a non-finite loss is raised.
        return {k: v.detach() for k, v in terms.items()}

    # ------------------------------------------------------------------------------------------------------ previews
    def preview(self, step: int) -> Path | None:
        """previews/step_XXXXXXX.png of the last training batch (:func:`mgwarp.training.preview.save_preview`)."""
        inputs, targets, out = self._last
        return save_preview(
            self.model, inputs, targets, out, self.exp.data.image_size, self.run_dir / "previews" / f"step_{step:07d}.png"
        )

    # ------------------------------------------------------------------------------------------------------ validation
    def validate(self, step: int, console=None) -> dict:
        """A validation pass (:mod:`mgwarp.training.validation`) after ``step``; writes ``best`` when it scores best so far."""
        assert self.validator is not None  # the loop validates only where a validator was made
        m = self.validator.run(self.model, loss_weights(self.exp, step))
        s = score(m)
        is_best = self.best is None or s > self.best[1]
        if is_best:
            keep = {k: m[k] for k in VAL_COLUMNS} | {"per_task": m["per_task"]}
            save_best(self.run_dir, step, self.model, self.optimizer, self.scheduler, keep)
            self.best = (step, s)
        m["best"] = is_best
        self.last_val = m
        if console is not None:
            console.print(summary_line(step, m, is_best), soft_wrap=True)
        return m

    # ------------------------------------------------------------------------------------------------------ the loop
    def _on_sigint(self, signum, frame):
        if self._stop:
            raise KeyboardInterrupt
        self._stop = True

    def run(self, hook=None) -> dict:
        """Train from ``self.step`` to ``train.steps`` (or the time budget, or Ctrl-C). ``hook(trainer, step)`` runs after
        each step (tests). Returns a summary."""
        loop = self._start_loop()
        old = signal.signal(signal.SIGINT, self._on_sigint) if threading.current_thread() is threading.main_thread() else None
        try:
            with loop.progress:
                loop.bar = loop.progress.add_task("train", total=self.exp.train.steps, completed=self.step, rate="", terms="")
                batches = iter(loop.loader)
                for step in range(self.step, self.exp.train.steps):
                    with self.timer("data"):
                        batch = next(batches)
                    loop.pending.append((step, self.train_step(batch, step)))
                    self.step = step + 1
                    if self._after_step(loop, hook):
                        break
            distributed.barrier(self.dist)  # every rank returns after rank 0's last checkpoint is written
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)
            if loop.logs is not None:
                loop.logs.close()
        return {
            "status": loop.status,
            "step": self.step,
            "it_per_s": loop.it_s,
            "run_dir": str(self.run_dir),
            "val": self.last_val,
            "best_step": self.best[0] if self.best else None,
        }

    def _start_loop(self) -> _Loop:
        t, info = self.exp.train, self.dist
        logs = MetricsLog(self.run_dir, self.step if self.step > 0 else None) if info.is_main else None
        self.sampler = StepSampler(
            self.dataset, t.batch_size, t.seed, self.step, t.steps, info.rank, info.world_size, self.exp.data.task_weights
        )
        loader = make_loader(self.dataset, self.sampler, t.workers)
        budget = TimeBudget(t.max_minutes, self.step)
        return _Loop(budget, progress_bar(self.console, info.is_main), logs, t_interval=budget.t0, loader=loader)

    def _drain(self, loop: _Loop) -> None:
        """Read the pending terms (a sync), raising on a non-finite loss."""
        for terms in read_terms(loop.pending):
            for k, v in terms.items():
                loop.interval.setdefault(k, []).append(v)
        loop.pending.clear()

    def _after_step(self, loop: _Loop, hook) -> bool:
        """Everything after step ``self.step``'s update, in order: the budget, logs, validation, previews, checkpoints, the
        hook, stopping. True when the run stops here (``loop.status`` says why)."""
        t, info, done = self.exp.train, self.dist, self.step
        main = info.is_main
        out_of_time = loop.budget.spent()
        if loop.budget.enabled and info.enabled:  # every rank stops at the same step
            out_of_time = distributed.any_across(out_of_time, info, self.device)
        last = done == t.steps or out_of_time
        saving = main and (done % t.checkpoint_every == 0 or last)
        if done % t.log_every == 0 or last or saving or self._stop:
            self._drain(loop)  # before any checkpoint: none is written after a non-finite loss
        val = None
        if self.validator is not None and (done % t.val_every == 0 or last):
            t_val = time.perf_counter()
            val = self.validate(done, loop.progress.console)
            loop.t_interval += time.perf_counter() - t_val  # it/s counts training steps only
            val = {f"val_{k}": f"{val[k]:.6g}" for k in VAL_COLUMNS}
        if done % t.log_every == 0 or last:
            self._log(loop, val)
        elif val is not None:
            assert loop.logs is not None  # validation runs on the main process, which logs
            loop.logs.write({"step": done, **val})
        loop.progress.update(loop.bar, completed=done)
        if main and done % t.preview_every == 0:
            self.preview(done)
        if saving:
            save_checkpoint(self.run_dir, done, self.model, self.optimizer, self.scheduler, t.keep_checkpoints)
        if hook is not None:
            hook(self, done)
        if info.enabled:
            self._stop = distributed.any_across(self._stop, info, self.device)  # all ranks stop at one step
        if out_of_time and not self._stop:
            loop.status = f"time budget ({t.max_minutes:g} min) reached"
            return True
        if self._stop:
            self._drain(loop)  # (under DDP the stop may have come from another rank just now)
            if main and done % t.checkpoint_every and not last:
                save_checkpoint(self.run_dir, done, self.model, self.optimizer, self.scheduler, t.keep_checkpoints)
            loop.status = "interrupted"
            return True
        return False

    def _log(self, loop: _Loop, val: dict | None) -> None:
        """A metrics.csv row of the interval's means (and ``val``), the progress bar's numbers, the schedule's horizon."""
        info, done, budget = self.dist, self.step, loop.budget
        now = time.perf_counter()
        loop.it_s = len(loop.interval["loss"]) / max(now - loop.t_interval, 1e-9)
        means: dict[str, float] = {k: float(np.mean(v)) for k, v in loop.interval.items()}
        if budget.enabled:
            means["_horizon"] = budget.horizon(done, now)
        if info.enabled:  # every rank reaches the same log steps with the same terms
            means = distributed.mean_across({k: float(v) for k, v in means.items()}, info, self.device)
        if budget.enabled:
            self.scheduler.lr_lambdas[0].total = int(min(self.exp.train.steps, max(done, round(means.pop("_horizon")))))
        if info.is_main:
            assert loop.logs is not None  # the main process logs
            loop.logs.write(interval_row(done, self.scheduler.get_last_lr()[0], loop.it_s, now - budget.t0, means, val))
        loop.progress.update(loop.bar, rate=f"{loop.it_s:.2f} it/s", terms=progress_text(means))
        loop.interval, loop.t_interval = {}, now


__all__ = ["Trainer"]
