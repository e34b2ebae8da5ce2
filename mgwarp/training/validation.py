"""The validation pass of ``mg train``: accuracies, L_act and render PSNR on keyframe samples of held-out demos.

**Which demos**: a slice of the *train* split kept out of training. With ``data.train_episodes`` N and ``data.val_episodes`` M,
a task's training demos are its first N episodes (sorted by name, as :func:`~mgwarp.data.dataset.find_episodes`) and its
validation demos the next M (``episode_N`` .. ``episode_{N+M-1}``); the trainer's dataset never holds them. The test split is
left to ``mg eval`` alone, so choosing the ``best`` checkpoint does not select on the episodes that report success.

**Samples**: each validation demo's keyframe walk from frame 0 (``build_samples`` with a single start): the observation at
frame 0, then at each keyframe, labelled with the next keyframe's action -- the observations closed-loop evaluation sees when
the policy follows the demo. No augmentation. The current render of sample i uses supervision view ``i mod V`` and the future
render view ``(i + 1) mod V`` (V: the views its episode recorded), so every pass renders the same views.

**Metrics** (means over the samples; PSNR over the samples that have a recorded view): L_act, the accuracies of
:mod:`mgwarp.training.metrics`, ``psnr`` of the current Gaussians' render (when L_geo or L_sem is on) and ``psnr_next`` of the
deformed Gaussians' render of the next keyframe (when L_dyna is on and past its warm-up). The model runs in eval mode under
``torch.no_grad`` with torch's RNG forked, so a pass changes nothing about the training that follows.

**best**: the pass with the highest ``acc_action`` (ties: the lower L_act) is saved as ``checkpoints/best.safetensors``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from mgwarp.schema import Experiment, validation_enabled
from mgwarp.data.store import find_episodes
from mgwarp.data.dataset import DemoDataset, collate
from mgwarp.models.actions import ActionSpace
from mgwarp.models.agent import Branches

from .batch import prepare_batch
from .losses import action_loss
from .metrics import ACCURACY_TERMS, action_accuracy, per_sample_psnr

KEYFRAME_WALK = 10**9  # a sample_every larger than any demo: one start (frame 0), one sample per keyframe


def split_train_val(exp: Experiment) -> tuple[dict, dict]:
    """(training episodes, validation episodes) per task from the train split (see the module docstring)."""
    n, m = exp.data.train_episodes, exp.data.val_episodes
    files = find_episodes(exp.data.root, "train", exp.tasks, n + m)
    return {t: f[:n] for t, f in files.items()}, {t: f[n:] for t, f in files.items()}


def training_episodes(exp: Experiment) -> tuple[dict, dict | None]:
    """(training episodes, validation episodes or None when validation is off) per task from the train split; the
    validation demos are the train split's next ``data.val_episodes``, never trained on."""
    if validation_enabled(exp):
        return split_train_val(exp)
    return find_episodes(exp.data.root, "train", exp.tasks, exp.data.train_episodes), None


def score(metrics: dict) -> tuple[float, float]:
    """Larger is better: (acc_action, -L_act)."""
    return (float(metrics["acc_action"]), -float(metrics["act"]))


class Validator:
    def __init__(self, exp: Experiment, episodes: dict, frozen, device: torch.device):
        d = exp.data
        self.exp, self.frozen, self.device = exp, frozen, torch.device(device)
        self.dataset = DemoDataset(episodes, KEYFRAME_WALK, exp.eval.max_steps, d.image_size, d.input_cameras)
        V = [max(1, self.dataset.views_of(i)) for i in range(len(self.dataset))]  # the files' view counts
        self.items = [(i, i % V[i], (i + 1) % V[i]) for i in range(len(self.dataset))]
        self.task_of: np.ndarray = np.empty(len(self.dataset), np.int64)
        for t, ids in enumerate(self.dataset.task_samples):
            self.task_of[ids] = t

    def __len__(self) -> int:
        return len(self.items)

    def per_task_counts(self) -> dict[str, int]:
        return {t: len(ids) for t, ids in zip(self.dataset.tasks, self.dataset.task_samples)}

    @torch.no_grad()
    def run(self, model: torch.nn.Module, weights: dict) -> dict:
        """One pass over every validation sample. Returns {metric: float} plus ``per_task`` {task: acc_action}."""
        exp = self.exp
        # The teacher cache is keyed by the training dataset's episodes: L_sem is not evaluated here (PSNR is RGB).
        w = {"geo": weights.get("geo", 0.0), "sem": 0.0, "dyna": weights.get("dyna", 0.0)}
        branches = Branches(current=weights.get("geo", 0) > 0 or weights.get("sem", 0) > 0, semantic=False, future=w["dyna"] > 0)
        was_training = model.training
        model.eval()
        sums: dict[str, float] = {}
        psnr_cur, psnr_next, action_ok = [], [], []
        bs = max(1, exp.train.batch_size)
        devices = [self.device] if self.device.type == "cuda" else []
        try:
            with torch.random.fork_rng(devices=devices):
                for lo in range(0, len(self.items), bs):
                    chunk = self.items[lo : lo + bs]
                    batch = collate([self.dataset[it] for it in chunk])
                    inputs, labels, targets = prepare_batch(batch, exp, 0, self.frozen, self.device, w, augment=False)
                    out = model(inputs, branches)
                    terms = action_loss(out, labels)
                    acc = action_accuracy(out, labels, ActionSpace.of(exp), reduce=False)
                    n = len(chunk)
                    for k, v in terms.items():
                        sums[k] = sums.get(k, 0.0) + float(v) * n
                    for k in ACCURACY_TERMS:
                        sums[k] = sums.get(k, 0.0) + float(acc[k].sum())
                    action_ok.append(acc["acc_action"].cpu().numpy())
                    if "render" in out:
                        p = per_sample_psnr(out["render"].rgb[:, 0], targets["cur_rgb"])
                        psnr_cur += p[targets["has_cur"].bool()].cpu().tolist()
                    if "future_render" in out:
                        p = per_sample_psnr(out["future_render"].rgb[:, 0], targets["next_rgb"])
                        psnr_next += p[targets["has_next"].bool()].cpu().tolist()
        finally:
            model.train(was_training)
        N = len(self.items)
        res: dict[str, Any] = {k: v / N for k, v in sums.items()}
        res["psnr"] = float(np.mean(psnr_cur)) if psnr_cur else math.nan
        res["psnr_next"] = float(np.mean(psnr_next)) if psnr_next else math.nan
        ok = np.concatenate(action_ok) if action_ok else np.zeros(0)
        res["per_task"] = {t: float(ok[self.task_of == i].mean()) for i, t in enumerate(self.dataset.tasks)}
        res["samples"] = N
        return res


VAL_COLUMNS = ["act", *ACCURACY_TERMS, "psnr", "psnr_next"]


def summary_line(step: int, m: dict, best: bool) -> str:
    """The one-line console summary of a validation pass (rich markup)."""
    pct = lambda k: f"{100 * m[k]:.0f}%"  # noqa: E731
    rot = "/".join(f"{100 * m[f'acc_rot_{a}']:.0f}" for a in "xyz")
    rot1 = "/".join(f"{100 * m[f'acc_rot_{a}_1bin']:.0f}" for a in "xyz")
    parts = [
        f"[bold]val[/] step {step} ({m['samples']} keyframes): L_act {m['act']:.3g}",
        f"action {pct('acc_action')}",
        f"trans {pct('acc_trans')} (1 vox {pct('acc_trans_1vox')}, 2 cm {pct('acc_trans_2cm')})",
        f"rot x/y/z {rot}% (+-1 bin {rot1}%)",
        f"grip {pct('acc_grip')}",
        f"collide {pct('acc_collide')}",
    ]
    if not math.isnan(m["psnr"]):
        parts.append(f"PSNR {m['psnr']:.1f} dB" + (f" / next {m['psnr_next']:.1f} dB" if not math.isnan(m["psnr_next"]) else ""))
    if len(m["per_task"]) > 1:
        parts.append("per task " + " ".join(f"{t} {100 * v:.0f}%" for t, v in m["per_task"].items()))
    return " | ".join(parts) + (" [green]-> best[/]" if best else "")


__all__ = ["VAL_COLUMNS", "Validator", "score", "split_train_val", "summary_line", "training_episodes"]
