"""The training loop behind ``mg train``: data -> lifting/augmentation/voxelization -> agent -> losses -> LAMB step.

Per step s (0-based): the :class:`~mgwarp.data.dataset.StepSampler` batch of step s; every input camera's depth lifted to
world points (Warp) and an SE(3) augmentation per sample from ``numpy.random.default_rng([seed, s, 1])`` applied to the points,
the action and the supervision cameras; the points fused and voxelized (Warp; both through
:func:`mgwarp.models.observation.policy_inputs`, the pipeline eval and ``mg render`` use too); the agent's forward with the branches the loss weights ask for (L_dyna and the deformation
predictor stay off for the first ``train.dyna_warmup`` steps); the loss; backward; the optimizer and schedule step.

Outputs in the run directory: ``metrics.csv`` (interval means every ``train.log_every`` steps of the losses and of the heads'
accuracies on the training batches, :mod:`~mgwarp.training.metrics`; ``val_*`` columns from the validation pass every
``train.val_every`` steps and at the end, :mod:`~mgwarp.training.validation`, which also writes ``checkpoints/best.safetensors``;
TensorBoard events too when ``tensorboard`` is importable), ``previews/step_XXXXXXX.png`` every ``train.preview_every`` steps (captioned ground truth | current render |
predicted future render, all from one supervision view of the next keyframe), ``checkpoints/`` every ``train.checkpoint_every``
steps and at the end. Ctrl-C finishes the current step, writes a checkpoint and stops (a second Ctrl-C aborts at once);
``--resume`` continues from ``checkpoints/last.safetensors`` and, on CPU, reproduces the uninterrupted run exactly.

**Multi-process (DDP)**: under torchrun (``mg train --gpus N``) each rank trains the same model wrapped in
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

import contextlib
import csv
import math
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch

from mgwarp.checkpoint import load_checkpoint, read_best, resume_checkpoint, save_best, save_checkpoint
from mgwarp.config import Experiment, validation_enabled
from mgwarp.data.dataset import DemoDataset, StepSampler, make_loader
from mgwarp.data.store import find_episodes
from mgwarp.device import resolve_device
from mgwarp.kernels import BACKEND as KERNELS
from mgwarp.kernels import upload
from mgwarp.models.actions import encode_action
from mgwarp.models.agent import Branches, ManiGaussianAgent
from mgwarp.models.language import make_frozen_language
from mgwarp.models.observation import batch_frames, policy_inputs
from mgwarp.models.semantic import TeacherCache, make_teacher
from mgwarp.timing import NO_TIMER, StageTimer
from mgwarp.viz import save_png, tile, upscale

from . import distributed
from .augment import sample_transform, transform_action, transform_points, transform_viewmat
from .losses import total_loss
from .metrics import ACCURACY_TERMS, action_accuracy
from .optim import make_optimizer, make_scheduler
from .validation import VAL_COLUMNS, Validator, score, split_train_val, summary_line

LOG_TERMS = ["loss", "act", "trans", "rot", "grip", "collide", "offset", "geo", "sem", "dyna", *ACCURACY_TERMS]
# The preview's panels, captioned in the PNG: one supervision view of the next keyframe, its image, the current keyframe's
# Gaussians rendered there, and the Gaussians the world model predicts for the next keyframe.
PREVIEW_PANELS = ("ground truth (next)", "current render", "predicted next")


def loss_weights(exp: Experiment, step: int) -> dict[str, float]:
    """The λ of each render term at ``step``; L_dyna is 0 during the deformation predictor's warm-up."""
    return {"geo": exp.loss.geo, "sem": exp.loss.sem, "dyna": exp.loss.dyna if step >= exp.train.dyna_warmup else 0.0}


class FrozenEncoders:
    """The frozen language encoder (always; its precomputed features when ``model.language_features`` names a file) and
    semantic teacher (only when L_sem is on), with their caches."""

    def __init__(self, exp: Experiment, device: torch.device):
        m = exp.model
        self.language = make_frozen_language(m.language_encoder, m.language_tokens, m.language_features)
        self.teacher = None
        if exp.loss.sem > 0:
            self.teacher = TeacherCache(make_teacher(exp.model.semantic_teacher).to(device), exp.model.semantic_channels)


def prepare_batch(batch: dict, exp: Experiment, step: int, frozen: FrozenEncoders, device, weights: dict, timer=NO_TIMER,
                  skip_actions=(), augment: bool = True):
    """Collated dataset items -> (agent inputs, action labels, render targets) on ``device``, augmented when enabled (and
    ``augment``: validation passes False).

    ``skip_actions``: the actions of the global batch's samples before this batch (DDP rank r > 0); their augmentation draws
    are replayed and discarded first, so each sample gets the transform a single process would draw for it.

    The observation becomes the agent's inputs through :func:`mgwarp.models.observation.policy_inputs` (every camera of
    ``data.input_cameras`` fused into the voxel grid), each sample's points moved by its augmentation transform.
    """
    with timer("prepare"):
        B = len(batch["instruction"])
        dev = torch.device(device)
        aug = exp.train.augment
        augment = augment and aug.enabled
        rng = np.random.default_rng([exp.train.seed, step, 1])
        if augment:
            for a in skip_actions:
                sample_transform(rng, np.asarray(a)[:3], exp.data.bounds, aug)
        transforms, actions, cur_vm, next_vm = [], [], [], []
        for b in range(B):
            a = batch["action"][b].numpy()
            T = sample_transform(rng, a[:3], exp.data.bounds, aug) if augment else np.eye(4)
            transforms.append(T)
            actions.append(transform_action(a, T))
            cur_vm.append(transform_viewmat(batch["cur_viewmat"][b].numpy(), T))
            next_vm.append(transform_viewmat(batch["next_viewmat"][b].numpy(), T))
        inputs = policy_inputs(batch_frames(batch, exp.data.input_cameras), batch["proprio"], frozen.language.encode(batch["instruction"]),
                               exp.data.input_cameras, exp.data.bounds, exp.model.voxel_size, dev,
                               transform=lambda p, b: transform_points(p, transforms[b]))
        enc = [encode_action(a, exp.data.bounds, exp.model.voxel_size, exp.model.rotation_resolution) for a in actions]
        labels = {k: upload(np.stack([e[k] for e in enc]), dev, None) for k in ("trans", "trans_offset", "rot", "grip", "collide")}
        act = np.stack(actions)
        f32 = lambda x: upload(np.asarray(x), dev)  # noqa: E731
        inputs |= {
            "cur_viewmat": f32(np.stack(cur_vm))[:, None],
            "cur_K": upload(batch["cur_K"], dev)[:, None],
            "next_viewmat": f32(np.stack(next_vm))[:, None],
            "next_K": upload(batch["next_K"], dev)[:, None],
            "action": f32(np.concatenate([act[:, :7], act[:, 7:8]], 1)),
        }
        targets = {
            "cur_rgb": upload(batch["cur_rgb"], dev, None).float() / 255.0,
            "next_rgb": upload(batch["next_rgb"], dev, None).float() / 255.0,
            "has_cur": upload(batch["has_cur"], dev, None),
            "has_next": upload(batch["has_next"], dev, None),
        }
        if weights.get("sem", 0) > 0:
            keys = [tuple(int(x) for x in k) for k in batch["cur_key"]]
            targets["teacher"] = frozen.teacher.get(keys, targets["cur_rgb"])
    return inputs, labels, targets


class _Logs:
    """metrics.csv (+ TensorBoard when importable); a resumed run drops rows past its checkpoint."""

    def __init__(self, run_dir: Path, resume_step: int | None):
        self.path = run_dir / "metrics.csv"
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


class Trainer:
    def __init__(self, exp: Experiment, run_dir: str | Path, resume: bool = False, device: str | None = None, console=None):
        self.exp = exp
        self.run_dir = Path(run_dir)
        self.device = resolve_device(device or exp.device)
        self.dist = distributed.from_env()
        if self.dist.enabled:  # under torchrun: join the group; rank r's device is cuda:LOCAL_RANK (or the CPU)
            self.dist, self.device = distributed.setup(device or exp.device)
        t = exp.train  # its ranges were checked when the experiment loaded (mgwarp.config.validate)
        if KERNELS != "warp" and (exp.loss.geo > 0 or exp.loss.sem > 0 or exp.loss.dyna > 0):
            raise ValueError(f"loss.geo/sem/dyna = {exp.loss.geo}/{exp.loss.sem}/{exp.loss.dyna}: the Gaussian losses render with "
                             "Warp's splatting kernels, but the kernels run on torch here (MGWARP_KERNELS=torch or no warp-lang); "
                             "set them to 0 or install warp-lang")
        if t.precision in ("bf16", "tf32") and self.device.type != "cuda":
            raise ValueError(f"train.precision: {t.precision} needs a CUDA device, got device {self.device}")
        if self.device.type == "cpu":
            torch.set_num_threads(t.threads)  # a run's numbers depend on the thread count: fixed by the run, not inherited
        if self.device.type == "cuda":
            # fixed shapes every step: let cuDNN time its 3D-conv algorithms once (CUDA runs are not bitwise anyway: atomics)
            torch.backends.cudnn.benchmark = True
            # process-wide switch; "fp32" leaves matmuls in full fp32 (convolutions use cuDNN's TF32 default either way)
            torch.backends.cuda.matmul.allow_tf32 = t.precision == "tf32"
        val_episodes = None
        if validation_enabled(exp):  # the train split's next data.val_episodes demos, never in self.dataset
            episodes, val_episodes = split_train_val(exp)
        else:
            episodes = find_episodes(exp.data.root, "train", exp.tasks, exp.data.train_episodes)
        self.dataset = DemoDataset(episodes, exp.data.sample_every, exp.eval.max_steps, exp.data.image_size, exp.data.input_cameras)
        self.frozen = FrozenEncoders(exp, self.device)
        # rank 0 alone validates (it writes the best checkpoint); validation runs the unwrapped module in eval mode
        self.validator = Validator(exp, val_episodes, self.frozen, self.device) if val_episodes and self.dist.is_main else None
        if hasattr(self.frozen.language, "require"):  # precomputed features: every instruction of the demos, checked now
            self.frozen.language.require(self.dataset.instructions + (self.validator.dataset.instructions if self.validator else []))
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
            ck = resume_checkpoint(self.run_dir, log=lambda m: print(f"resume: {m}", file=sys.stderr) if self.dist.is_main else None)
            self.step = load_checkpoint(ck or self.run_dir / "checkpoints" / "last.safetensors", self.model, self.optimizer, self.scheduler)
        self.net = self.model  # what the forward goes through: the module itself, or its DDP wrapper
        self.find_unused = False
        if self.dist.enabled:
            self.find_unused = not all_parameters_used(exp, self.step)
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=self.find_unused,
            )
        self.sampler: StepSampler | None = None
        self.best: tuple[int, tuple] | None = None  # (step, score) of checkpoints/best.safetensors
        if resume and self.validator is not None:
            prev = read_best(self.run_dir)
            if prev is not None and prev[0] <= self.step and "acc_action" in prev[1]:  # a best past the checkpoint is of a lost future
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
        skip = ()
        if self.dist.enabled:
            torch.manual_seed(step_seed(exp.train.seed, step, self.dist.rank))  # dropout: per rank, per step
            skip = self._actions_before_slice(step)
        inputs, labels, targets = prepare_batch(batch, exp, step, self.frozen, self.device, weights, timer, skip)
        amp = torch.autocast("cuda", dtype=torch.bfloat16) if exp.train.precision == "bf16" else contextlib.nullcontext()
        with amp:
            out = self.net(inputs, branches, timer)
            total, terms = total_loss(out, labels, targets, weights)
        if self.dist.enabled:
            total, terms = self._global_render_means(total, terms, targets, weights)
        with timer("backward"):
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
        with timer("optimizer"):
            self.optimizer.step()
            self.scheduler.step()
        terms.update(action_accuracy(out, labels, exp.data.bounds))
        self._last = (inputs, targets, out)
        # Detached device scalars: reading them here would be a host sync per step and keep the GPU's queue empty while
        # the next batch is prepared. run() reads them at its log steps (read_terms), where a non-finite loss is raised.
        return {k: v.detach() for k, v in terms.items()}

    @staticmethod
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

    def _actions_before_slice(self, step: int) -> list:
        """DDP rank r > 0 with augmentation: the actions of global samples 0 .. r*b-1 (their transform draws come first)."""
        if not self.exp.train.augment.enabled or self.dist.rank == 0 or self.sampler is None:
            return []
        items = self.sampler.global_batch(step)[: self.dist.rank * self.sampler.batch_size]
        return [self.dataset.action(idx) for idx, _, _ in items]

    def _global_render_means(self, total, terms: dict, targets: dict, weights: dict):
        """Rescale this rank's masked render means so that their mean over ranks is the global batch's masked mean."""
        keys = [k for k in ("geo", "sem", "dyna") if k in terms]
        if not keys:
            return total, terms
        local = [float(targets["has_cur"].sum()), float(targets["has_next"].sum())]
        glob = distributed.sum_across(local, self.dist, self.device)
        W = self.dist.world_size
        total = terms["act"]
        for k in keys:
            i = 1 if k == "dyna" else 0
            terms[k] = terms[k] * (local[i] * W / max(glob[i], 1.0))
            total = total + weights[k] * terms[k]
        terms["loss"] = total
        return total, terms

    # ------------------------------------------------------------------------------------------------------ previews
    @torch.no_grad()
    def preview(self, step: int) -> Path | None:
        """GT | current render | predicted future render, one supervision view of the next keyframe, first sample that has one.

        The model runs in eval mode (BatchNorm's running statistics untouched; under DDP, SyncBatchNorm does not wait for the
        other ranks), then goes back to its mode."""

        inputs, targets, out = self._last
        has = targets["has_next"].nonzero()
        if len(has) == 0 or "gaussians" not in out:
            return None
        b = int(has[0, 0])
        sel = lambda x: x[b : b + 1]  # noqa: E731
        view = (sel(inputs["next_viewmat"]), sel(inputs["next_K"]))
        was_training = self.model.training
        self.model.eval()
        try:
            wm = self.model.world_model(self.model.encoder(sel(inputs["voxels"])), sel(inputs["points"]), sel(inputs["valid"]),
                                        sel(inputs["action"]), views=view, future_views=view)
        finally:
            self.model.train(was_training)
        imgs = [targets["next_rgb"][b], wm["render"].rgb[0, 0], wm["future_render"].rgb[0, 0]]
        h = max(128, self.exp.data.image_size)
        sheet = tile([upscale(np.clip(x.float().cpu().numpy(), 0, 1), h) for x in imgs], labels=list(PREVIEW_PANELS))
        return save_png(self.run_dir / "previews" / f"step_{step:07d}.png", sheet)

    # ------------------------------------------------------------------------------------------------------ validation
    def validate(self, step: int, console=None) -> dict:
        """A validation pass (:mod:`mgwarp.training.validation`) after ``step``; writes ``best`` when it scores best so far."""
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
        """Train from ``self.step`` to ``train.steps``. ``hook(trainer, step)`` runs after each step (tests). Returns a summary."""
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        exp, t = self.exp, self.exp.train
        start, total = self.step, t.steps
        main, info = self.dist.is_main, self.dist
        logs = _Logs(self.run_dir, self.step if self.step > 0 else None) if main else None
        sampler = StepSampler(self.dataset, t.batch_size, exp.train.seed, start, total, info.rank, info.world_size)
        self.sampler = sampler
        loader = make_loader(self.dataset, sampler, t.workers)
        console = self.console or Console(stderr=True)
        interval: dict[str, list[float]] = {}
        t_interval = t_start = time.perf_counter()
        it_s = float("nan")
        budget = 60.0 * t.max_minutes  # seconds of this process's training, validation included
        factor = self.scheduler.lr_lambdas[0]
        status = "finished"
        old = signal.signal(signal.SIGINT, self._on_sigint) if _main_thread() else None
        progress = Progress(
            TextColumn("[bold]train[/]"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"), TimeRemainingColumn(),
            TextColumn("{task.fields[terms]}"), console=console, transient=False, disable=not main,
        )
        try:
            with progress:
                bar = progress.add_task("train", total=total, completed=start, rate="", terms="")
                it = iter(loader)
                pending: list[tuple[int, dict]] = []  # this interval's terms, still on the device

                def drain() -> None:  # read the pending terms (a sync), raising on a non-finite loss
                    for terms in self.read_terms(pending):
                        for k, v in terms.items():
                            interval.setdefault(k, []).append(v)
                    pending.clear()

                for step in range(start, total):
                    with self.timer("data"):
                        batch = next(it)
                    pending.append((step, self.train_step(batch, step)))
                    done = step + 1
                    self.step = done
                    out_of_time = budget > 0 and time.perf_counter() - t_start >= budget
                    if budget > 0 and info.enabled:  # every rank stops at the same step
                        out_of_time = distributed.any_across(out_of_time, info, self.device)
                    last = done == total or out_of_time
                    saving = main and (done % t.checkpoint_every == 0 or last)
                    if done % t.log_every == 0 or last or saving or self._stop:
                        drain()  # before any checkpoint: none is written after a non-finite loss
                    val = None
                    if self.validator is not None and (done % t.val_every == 0 or last):
                        t_val = time.perf_counter()
                        val = self.validate(done, progress.console)
                        t_interval += time.perf_counter() - t_val  # it/s counts training steps only
                        val = {f"val_{k}": f"{val[k]:.6g}" for k in VAL_COLUMNS}
                    if done % t.log_every == 0 or last:
                        now = time.perf_counter()
                        n = len(interval["loss"])
                        it_s = n / max(now - t_interval, 1e-9)
                        means = {k: np.mean(v) for k, v in interval.items()}
                        if budget > 0:  # the schedule's horizon: the step the budget is projected to end at (wall rate so far)
                            means["_horizon"] = done + (done - start) / max(now - t_start, 1e-9) * max(budget - (now - t_start), 0.0)
                        if info.enabled:  # every rank reaches the same log steps with the same terms
                            means = distributed.mean_across({k: float(v) for k, v in means.items()}, info, self.device)
                        if budget > 0:
                            factor.total = int(min(total, max(done, round(means.pop("_horizon")))))
                        if main:
                            row = {"step": done, "lr": self.scheduler.get_last_lr()[0], "it_per_s": f"{it_s:.4f}", "wall_s": f"{now - t_start:.3f}"}  # since this process began training
                            row.update({k: f"{v:.6g}" for k, v in means.items()})
                            logs.write(row | (val or {}))
                        shown = " ".join(f"{k}={means[k]:.4g}" for k in ("loss", "act", "geo", "sem", "dyna") if k in means)
                        shown += f" action acc={100 * means['acc_action']:.0f}%"
                        progress.update(bar, rate=f"{it_s:.2f} it/s", terms=shown)
                        interval, t_interval = {}, now
                    elif val is not None:
                        logs.write({"step": done, **val})
                    progress.update(bar, completed=done)
                    if main and done % t.preview_every == 0:
                        self.preview(done)
                    if saving:
                        save_checkpoint(self.run_dir, done, self.model, self.optimizer, self.scheduler, t.keep_checkpoints)
                    if hook is not None:
                        hook(self, done)
                    if info.enabled:
                        self._stop = distributed.any_across(self._stop, info, self.device)  # all ranks stop at one step
                    if out_of_time and not self._stop:
                        status = f"time budget ({t.max_minutes:g} min) reached"
                        break
                    if self._stop:
                        drain()  # (under DDP the stop may have come from another rank just now)
                        if main and done % t.checkpoint_every and not last:
                            save_checkpoint(self.run_dir, done, self.model, self.optimizer, self.scheduler, t.keep_checkpoints)
                        status = "interrupted"
                        break
            distributed.barrier(info)  # every rank returns after rank 0's last checkpoint is written
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)
            if logs is not None:
                logs.close()
        return {"status": status, "step": self.step, "it_per_s": it_s, "run_dir": str(self.run_dir), "val": self.last_val,
                "best_step": self.best[0] if self.best else None}


def all_parameters_used(exp: Experiment, step: int) -> bool:
    """Whether every step from ``step`` on gives every agent parameter a gradient: all three world-model lambdas > 0 and the
    deformation warm-up over (else DDP needs ``find_unused_parameters``)."""
    l = exp.loss
    return l.geo > 0 and l.sem > 0 and l.dyna > 0 and step >= exp.train.dyna_warmup


def step_seed(seed: int, step: int, rank: int) -> int:
    """torch's seed for rank ``rank`` at ``step`` of a DDP run (dropout masks)."""
    return int(np.random.SeedSequence([seed, step, 2, rank]).generate_state(1, np.uint64)[0] >> 1)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


__all__ = ["FrozenEncoders", "PREVIEW_PANELS", "Trainer", "all_parameters_used", "loss_weights", "prepare_batch", "step_seed"]
