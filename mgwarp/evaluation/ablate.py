"""``mg ablate``: train and evaluate the loss variants of the paper's Table 2 and tabulate them.

A sweep lives in ``<run_root>/<name>/ablate-<losses>/``: one run directory per (variant, seed), ``<variant>-s<seed>/``, made
with the same code as ``mg train`` and ``mg eval``. Resumable at every level: a variant whose evaluation summary exists is
not touched again, one with a checkpoint resumes training from it, the rest start fresh.
"""

from __future__ import annotations

import json
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path

from ..config import Experiment, load_experiment
from ..io import atomic_write_text
from . import tables

LOSS_TERMS = ("geo", "sem", "dyna")


@dataclass
class VariantJob:
    config: str  # the experiment file or shipped name
    overrides: list[str]
    run_dir: str
    variant: str
    seed: int


def parse_losses(text: str) -> list[str]:
    losses = [t.strip() for t in text.split(",") if t.strip()]
    for t in losses:
        if t not in LOSS_TERMS:
            raise ValueError(f"--losses: expected terms from {', '.join(LOSS_TERMS)}, got {t!r}")
    tables.ablation_variants(losses)  # validates count and duplicates
    return losses


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--seeds: expected comma-separated integers, got {text!r}") from None
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds: expected distinct non-negative integers, got {text!r}")
    return seeds


def variant_overrides(exp: Experiment, terms: tuple[str, ...], losses: list[str], seed: int) -> list[str]:
    """A variant keeps the experiment's weight for its terms and sets the other ablated terms to 0 (skipping their branch)."""
    out = []
    for t in losses:
        w = getattr(exp.loss, t)
        if t in terms and w <= 0:
            raise ValueError(f"loss.{t}: the variant {tables.variant_name(terms)} needs a positive weight, the experiment has {w}")
        out.append(f"loss.{t}={w if t in terms else 0.0}")
    out.append(f"train.seed={seed}")
    return out


def sweep_dir(exp: Experiment, losses: list[str]) -> Path:
    return Path(exp.run_root) / exp.name / f"ablate-{'-'.join(losses)}"


def plan(config: str, overrides: list[str], losses: list[str], seeds: list[int]) -> tuple[Path, list[VariantJob]]:
    exp = load_experiment(config, overrides)
    root = sweep_dir(exp, losses)
    jobs = []
    for terms in tables.ablation_variants(losses):
        name = tables.variant_name(terms)
        for s in seeds:
            ov = list(overrides) + variant_overrides(exp, terms, losses, s)
            load_experiment(config, ov)  # every variant's experiment validates before anything runs
            jobs.append(VariantJob(config, ov, str(root / f"{name}-s{s}"), name, s))
    return root, jobs


def summary_path(run_dir: Path) -> Path:
    return run_dir / "eval" / "last" / "summary.json"


def run_variant(job: VariantJob) -> dict:
    """Train (or resume, or skip) one variant, then evaluate it; returns its evaluation summary."""
    from ..runs import create_run_dir_at
    from ..training.trainer import Trainer
    from .evaluate import evaluate

    run = Path(job.run_dir)
    done = summary_path(run)
    if done.is_file():
        return json.loads(done.read_text())
    exp = load_experiment(job.config, job.overrides)
    from mgwarp.tasks.demos import ensure_demos

    ensure_demos(exp, "train")
    resume = (run / "checkpoints" / "last.safetensors").is_file()
    if not run.exists():  # a directory killed before its first checkpoint holds nothing to resume: it starts over
        create_run_dir_at(run, exp, ["mg", "ablate", job.config, *job.overrides])
    trainer = Trainer(exp, run, resume=resume)
    result = trainer.run()
    if result["status"] != "finished":
        raise KeyboardInterrupt(f"variant {job.variant} seed {job.seed} interrupted at step {result['step']}")
    summary, _ = evaluate(run)
    return summary


def _run_variant_plain(d: dict) -> dict:
    return run_variant(VariantJob(**d))


def run_sweep(config: str, overrides: list[str], losses: list[str], seeds: list[int], workers: int = 1, backend: str = "local",
              address: str | None = None, progress=None) -> tuple[list[dict], Path]:
    """Run every (variant, seed) and write Table 2 (markdown, CSV, JSON, bar plot) into the sweep directory."""
    if workers < 1:
        raise ValueError(f"--workers: expected at least 1, got {workers}")
    if backend not in ("local", "ray"):
        raise ValueError(f"--backend: expected local or ray, got {backend!r}")
    root, jobs = plan(config, overrides, losses, seeds)
    root.mkdir(parents=True, exist_ok=True)
    results: dict[str, list[dict]] = {}
    done = 0

    def collect(job: VariantJob, summary: dict):
        nonlocal done
        results.setdefault(job.variant, []).append(summary)
        done += 1
        if progress:
            progress(done, len(jobs), job)

    if backend == "ray":
        for job, summary in _run_ray(jobs, workers, address):
            collect(job, summary)
    elif workers == 1:
        for job in jobs:
            collect(job, run_variant(job))
    else:
        with mp.get_context("spawn").Pool(workers) as pool:
            for job, summary in zip(jobs, pool.imap(_run_variant_plain, [j.__dict__ for j in jobs])):
                collect(job, summary)
    rows = tables.table2(results, losses)
    write_tables(root, rows, losses, seeds)
    return rows, root


def _run_ray(jobs: list[VariantJob], workers: int, address: str | None):
    try:
        import ray
    except ImportError:
        raise ValueError("--backend ray: the ray package is not installed (pip install 'ray[default]')") from None
    ray.init(address=address, ignore_reinit_error=True)
    remote = ray.remote(num_cpus=1)(_run_variant_plain)
    pending = {}
    queue = list(jobs)
    while queue or pending:
        while queue and len(pending) < workers:
            j = queue.pop(0)
            pending[remote.remote(j.__dict__)] = j
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            yield pending.pop(ref), ray.get(ref)


def write_tables(root: Path, rows: list[dict], losses: list[str], seeds: list[int]) -> None:
    cols = ["variant", *losses, *tables.CATEGORIES, "Average", "seeds"]
    header = f"Table 2 (mgwarp): success % per category, mean ± std over seeds {seeds}\n\n"
    atomic_write_text(root / "table2.md", header + tables.to_markdown(rows, cols))
    atomic_write_text(root / "table2.csv", tables.to_csv(rows, cols))
    atomic_write_text(root / "table2.json", tables.to_json([{k: (list(v) if isinstance(v, tuple) else v) for k, v in r.items()} for r in rows]))
    bar_plot(root / "table2.png", rows)


def bar_plot(path: Path, rows: list[dict]) -> Path:
    """Grouped bars (variants) per category and the average, drawn with Pillow (no plotting dependency)."""
    from PIL import Image, ImageDraw

    from ..io import atomic_path

    groups = [*tables.CATEGORIES, "Average"]
    colors = [(120, 120, 120), (66, 133, 244), (52, 168, 83), (251, 188, 5), (234, 67, 53), (155, 89, 182), (0, 172, 193)]
    W, H, pad, top = 900, 420, 50, 30
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    plot_h = H - pad - top
    d.line([(pad, top), (pad, H - pad), (W - 10, H - pad)], fill="black")
    for p in range(0, 101, 25):
        y = H - pad - plot_h * p / 100
        d.line([(pad - 4, y), (W - 10, y)], fill=(225, 225, 225))
        d.text((8, y - 6), f"{p}", fill="black")
    gw = (W - pad - 20) / len(groups)
    bw = gw * 0.8 / max(1, len(rows))
    for g, name in enumerate(groups):
        x0 = pad + 10 + g * gw
        for r, row in enumerate(rows):
            v = row.get(name)
            if v is None:
                continue
            h = plot_h * v[0] / 100
            x = x0 + r * bw
            d.rectangle([x, H - pad - h, x + bw - 2, H - pad], fill=colors[r % len(colors)])
        d.text((x0, H - pad + 8), name, fill="black")
    for r, row in enumerate(rows):
        d.rectangle([W - 200, top + 14 * r, W - 190, top + 14 * r + 10], fill=colors[r % len(colors)])
        d.text((W - 185, top + 14 * r - 1), row["variant"], fill="black")
    with atomic_path(path) as tmp:
        img.save(tmp, format="PNG")
    return path
