"""``mg ablate``: train and evaluate the loss variants of the paper's Table 2 and tabulate them.

It drives both training and evaluation, so it sits above them (``mgwarp.evaluation`` imports nothing of ``mgwarp.training``).

A sweep lives in ``<run_root>/<name>/ablate-<losses>/``: one run directory per (variant, seed), ``<variant>-s<seed>/``, made
with the same code as ``mg train`` and ``mg eval``. Resumable at every level: a variant whose evaluation summary exists is
not touched again, one with a checkpoint resumes training from it, the rest start fresh.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from mgwarp import stages
from mgwarp.config import load_experiment
from mgwarp.schema import Experiment, train_split_episodes
from mgwarp.runs import eval_root
from mgwarp.data.store import missing_episodes
from mgwarp.evaluation import tables
from mgwarp.io import atomic_path, atomic_write_text
from mgwarp.procs import worker_executor

# The trainer, the evaluation and mgwarp.tasks (torch, Warp, Newton) are imported where a variant runs: the sweep's driver,
# its tables and a Ray task's start-up need none of them.

LOSS_TERMS = ("geo", "sem", "dyna")


class VariantsFailed(RuntimeError):
    """Some variants raised (reported once every other variant has finished; their tables are written). ``failures``: (job, error)."""

    def __init__(self, failures: list, rows: list[dict], root: Path):
        self.failures, self.rows, self.root = failures, rows, root
        super().__init__("; ".join(f"variant {j.variant} seed {j.seed} failed: {e}" for j, e in failures))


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


def parse_variants(text: str | None, losses: list[str]) -> list[str] | None:
    """``--variants``: the rows of Table 2 to train (None: all of them)."""
    if text is None:
        return None
    names = [tables.variant_name(t) for t in tables.ablation_variants(losses)]
    chosen = [v.strip() for v in text.split(",") if v.strip()]
    bad = [v for v in chosen if v not in names]
    if not chosen or bad or len(set(chosen)) != len(chosen):
        raise ValueError(f"--variants: expected distinct names from {', '.join(names)}, got {text!r}")
    return chosen


def variant_overrides(exp: Experiment, terms: tuple[str, ...], losses: list[str], seed: int) -> list[str]:
    """A variant keeps the experiment's weight for its terms and sets the other ablated terms to 0 (skipping their branch)."""
    out = []
    for t in losses:
        w = getattr(exp.loss, t)
        if t in terms and w <= 0:
            raise ValueError(
                f"loss.{t}: the variant {tables.variant_name(terms)} needs a positive weight, the experiment has {w}"
            )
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
    return eval_root(run_dir) / "last" / "summary.json"


def prepare_demos(job: VariantJob) -> None:
    """The sweep's train and test demos, made once before any variant runs (every variant shares them: only loss weights and
    train.seed differ), so parallel variants never generate the same episode files at once. The same calls as ``mg train``
    and ``mg eval`` make (including eval's check that a stored test split has the base seed eval.seed)."""
    from mgwarp.evaluation.episodes import stored_test_episodes

    exp = load_experiment(job.config, job.overrides)
    stages.demos(exp, "train")
    stored_test_episodes(exp, exp.tasks, exp.eval.episodes)


def demos_missing(exp: Experiment) -> bool:
    """Whether :func:`prepare_demos` has anything to make (only looks for the files)."""

    root = Path(exp.data.root)
    return bool(
        missing_episodes(root, "train", exp.tasks, train_split_episodes(exp))
        + missing_episodes(root, "test", exp.tasks, exp.eval.episodes)
    )


def run_variant(job: VariantJob) -> dict:
    """Train (or resume, or skip) one variant, then evaluate it; returns its evaluation summary."""
    from mgwarp.evaluation.evaluate import evaluate

    run = Path(job.run_dir)
    done = summary_path(run)
    if done.is_file():
        return tables.read_summary(done.parent)
    exp = load_experiment(job.config, job.overrides)
    stages.demos(exp, "train")
    # a directory killed before its first checkpoint holds nothing to resume: it starts over
    stages.run_directory(exp, ["mg", "ablate", job.config, *job.overrides], at=run)
    result = stages.train(exp, run)  # a variant's time budget (train.max_minutes) ends it as its steps do
    if not stages.ended(result):
        raise KeyboardInterrupt(f"variant {job.variant} seed {job.seed} interrupted at step {result['step']}")
    summary, _ = evaluate(run)
    return summary


def _run_variant_plain(d: dict) -> dict:
    """A variant in a worker process (pool or Ray task). Its torch thread count is the run's ``train.threads`` (the trainer
    sets it), never the worker's share of the cores: a run's numbers are the same wherever it runs."""
    return run_variant(VariantJob(**d))


def run_sweep(
    config: str,
    overrides: list[str],
    losses: list[str],
    seeds: list[int],
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    progress=None,
    variants: list[str] | None = None,
) -> tuple[list[dict], Path]:
    """Run every (variant, seed) and write Table 2 (markdown, CSV, JSON, bar plot) into the sweep directory.

    ``variants`` (names, e.g. ``["none", "geo+sem+dyna"]``) restricts what is trained; the tables hold every (variant, seed)
    of the sweep that has finished, whichever command trained it.

    ``backend="local"`` runs the variants in this process (``workers=1``) or a pool of ``workers`` processes; ``"ray"`` runs
    each as a Ray task (:func:`_run_ray`) on a local Ray instance or the cluster at ``address``. Both run
    :func:`run_variant`, so the run directories, their resumption and the tables are the same.
    """
    if workers < 1:
        raise ValueError(f"--workers: expected at least 1, got {workers}")
    if backend not in ("local", "ray"):
        raise ValueError(f"--backend: expected local or ray, got {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError(f"--address: only with --backend ray, got --backend {backend}")
    root, jobs = plan(config, overrides, losses, seeds)
    root.mkdir(parents=True, exist_ok=True)
    results: dict[str, list[tuple[int, dict]]] = {}
    done = 0

    def collect(job: VariantJob, summary: dict):
        nonlocal done
        results.setdefault(job.variant, []).append((job.seed, summary))
        done += 1
        if progress:
            progress(done, len(jobs), job)

    failures: list[tuple[VariantJob, str]] = []
    todo = []
    for job in jobs:  # finished variants are read here, whatever the backend: nothing is started for them
        finished = summary_path(Path(job.run_dir))
        if finished.is_file():
            collect(job, tables.read_summary(finished.parent))
        elif variants is None or job.variant in variants:
            todo.append(job)
    if todo and backend == "ray":
        _run_ray(todo, workers, address, collect, failures)
    elif todo:
        prepare_demos(todo[0])
        if workers == 1:
            for job in todo:
                collect(job, run_variant(job))
        else:
            n = min(workers, len(todo))
            args = [(j.__dict__,) for j in todo]
            # An executor, not mp.Pool: a Pool's workers are daemonic and may not start the trainer's data-loader workers.
            # On an error or Ctrl-C the queued variants are dropped and the running ones (interrupted too: one process
            # group) are waited for, so they leave their checkpoints for the resume.
            ex = worker_executor(n)  # spawn context; workers die with this process (mgwarp.procs)
            try:
                for job, summary in zip(todo, ex.map(_star, args)):
                    collect(job, summary)
            finally:
                ex.shutdown(wait=True, cancel_futures=True)
    by_seed = {v: [s for _, s in sorted(runs, key=lambda r: r[0])] for v, runs in results.items()}  # order-free table
    rows = tables.table2(by_seed, losses)
    write_tables(root, rows, losses, seeds)
    if failures:
        raise VariantsFailed(failures, rows, root)
    return rows, root


def _star(args: tuple) -> dict:
    return _run_variant_plain(*args)


# ------------------------------------------------------------------------------------------------------------ Ray


def _ray_prepare(d: dict, cwd: str) -> None:
    with _in_dir(cwd):
        prepare_demos(VariantJob(**d))


def _ray_variant(d: dict, cwd: str) -> dict:
    """One variant as a Ray task: the driver's working directory (relative config, data.root and run_root mean what they mean
    for the local backend), torch threads = the run's train.threads, and an interruption returned (Ray would turn a
    KeyboardInterrupt raised in a task into a cancellation) so the driver reports it as the local backend does."""
    with _in_dir(cwd):
        try:
            return {"summary": _run_variant_plain(d)}
        except KeyboardInterrupt as e:
            return {"interrupted": str(e) or f"variant {d['variant']} seed {d['seed']} interrupted"}


class _in_dir:
    def __init__(self, path: str):
        self.path = path

    def __enter__(self):
        if not os.path.isdir(self.path):
            raise FileNotFoundError(
                f"--backend ray: the sweep's working directory {self.path} does not exist on Ray node "
                f"{os.uname().nodename}; the nodes need the driver's files at the same paths (a shared filesystem)"
            )
        self.old = os.getcwd()
        os.chdir(self.path)

    def __exit__(self, *exc):
        os.chdir(self.old)


def ray_resources(device: str, workers: int, cluster: dict, node_cpus: list[float]) -> dict:
    """Ray resources of one variant task: ``workers`` tasks share the cluster's CPUs (at most one node's worth each, at least
    one) and, when the experiment trains on CUDA (``cuda``, or ``auto`` on a cluster with GPUs), its GPUs (one each, or a
    share of one when there are more workers than GPUs)."""
    cpus = max(1, min(int(cluster.get("CPU", 1)) // workers, int(max(node_cpus, default=1))))
    gpus = float(cluster.get("GPU", 0))
    device = "cuda" if device == "cuda:0" else device  # a task sees only its GPUs: its first is cuda:0
    if device.startswith("cuda:"):
        raise ValueError(
            f"device: {device!r} pins a GPU; with --backend ray use device=cuda or auto (Ray gives each task its GPU)"
        )
    if device == "cuda" and gpus <= 0:
        raise ValueError("device: 'cuda' asked for, but the Ray cluster has no GPU resources (use device=cpu or auto)")
    want = device == "cuda" or (device == "auto" and gpus > 0)
    res: dict[str, float] = {"num_cpus": cpus}
    if want:
        res["num_gpus"] = 1 if gpus >= workers else math.floor(gpus / workers * 1e4) / 1e4 or 1e-4
    return res


def _run_ray(jobs: list[VariantJob], workers: int, address: str | None, collect, failures: list | None = None) -> None:
    """Run ``jobs`` as Ray tasks, at most ``workers`` at a time, calling ``collect(job, summary)`` as each finishes.

    A variant whose task raises is appended to ``failures`` as (job, "Type: message") and the others go on (a rerun retries
    it); without ``failures`` the first such error is raised.

    Without ``address`` (and no RAY_ADDRESS), a local Ray instance is started for the sweep and shut down after it;
    ``address="auto"`` or ``"ray://host:10001"`` uses a running cluster, whose nodes must have mgwarp installed and see the
    sweep's files (config, data.root, run_root) at the driver's paths. The demos are made first by one task.
    """
    try:
        import ray
    except ImportError:
        raise ValueError(
            "--backend ray: the ray package is not installed (pip install -e '.[ray]', or pip install 'ray>=2.40')"
        ) from None
    started = not ray.is_initialized()
    if started and address is None and not os.environ.get("RAY_ADDRESS"):
        ray.init(_node_ip_address="127.0.0.1")  # the sweep's own instance: on the loopback interface only
    elif started:
        ray.init(address=address)
    pending: dict = {}
    try:
        exp = load_experiment(jobs[0].config, jobs[0].overrides)
        node_cpus = [n["Resources"].get("CPU", 0) for n in ray.nodes() if n.get("Alive")]
        res = ray_resources(exp.device, workers, ray.cluster_resources(), node_cpus)
        cwd = os.getcwd()
        if demos_missing(exp):  # as seen from the driver (a node that sees otherwise makes them in run_variant/evaluate)
            ray.get(ray.remote(_ray_prepare).options(num_cpus=1, name="ablate:demos").remote(jobs[0].__dict__, cwd))
        task = ray.remote(_ray_variant)
        queue = list(jobs)
        while queue or pending:
            while queue and len(pending) < workers:
                j = queue.pop(0)
                pending[task.options(**res, name=f"ablate:{j.variant}-s{j.seed}").remote(j.__dict__, cwd)] = j
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                job = pending.pop(ref)
                try:
                    out = ray.get(ref)
                except ray.exceptions.RayError as e:  # the task raised, or its worker died (killed, out of memory)
                    if failures is None:
                        raise
                    cause = getattr(e, "cause", None) or e
                    failures.append(
                        (job, f"{type(cause).__name__}: {str(cause).strip().splitlines()[0] if str(cause).strip() else ''}")
                    )
                    continue
                if "interrupted" in out:
                    raise KeyboardInterrupt(out["interrupted"])
                collect(job, out["summary"])
    except BaseException:
        # Ctrl-C or a failed variant: the running variants are asked to stop (the trainer checkpoints at its next step, as on
        # SIGINT) and given a little time to do so; a rerun resumes them
        for ref in pending:
            ray.cancel(ref)
        if pending:
            ray.wait(list(pending), num_returns=len(pending), timeout=30)
        raise
    finally:
        if started:
            ray.shutdown()


def write_tables(root: Path, rows: list[dict], losses: list[str], seeds: list[int]) -> None:
    """table2.md (the mean ± std table, then the counts pooled over the seeds with their intervals, and the footnote),
    table2.csv (both, one column per number: :func:`~mgwarp.evaluation.tables.table2_csv`), table2.json (the rows, with
    ``pooled``) and the bar plot."""
    cols = ["variant", *losses, *tables.GROUPS, "seeds"]
    header = f"Table 2 (mgwarp): success % per category, mean ± std over training seeds {seeds}\n\n"
    pooled = (
        f"\nPooled over the seeds: successes/episodes, success % and its {tables.CONFIDENCE} interval\n\n"
        + tables.to_markdown(tables.table2_pooled_rows(rows), ["variant", *tables.GROUPS, "seeds"])
    )
    note = (
        "\nThe pooled interval covers the sampling of the test episodes only, not the spread between training seeds "
        "(the std shows that). " + tables.INTERVAL_NOTE + "\n"
    )
    atomic_write_text(root / "table2.md", header + tables.to_markdown(rows, cols) + pooled + note)
    atomic_write_text(root / "table2.csv", tables.table2_csv(rows, losses))
    atomic_write_text(root / "table2.json", tables.table2_json(rows))
    bar_plot(root / "table2.png", rows)


def bar_plot(path: Path, rows: list[dict]) -> Path:
    """Grouped bars (variants) per category and the average (the mean over seeds), whiskers the interval of the count
    pooled over the seeds; drawn with Pillow (no plotting dependency)."""
    from PIL import Image, ImageDraw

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
            st = row.get("pooled", {}).get(name)
            if st:  # whisker: the pooled count's interval
                xm, ylo, yhi = x + (bw - 2) / 2, H - pad - plot_h * st["lo"] / 100, H - pad - plot_h * st["hi"] / 100
                d.line([(xm, ylo), (xm, yhi)], fill="black")
                d.line([(xm - 2, ylo), (xm + 2, ylo)], fill="black")
                d.line([(xm - 2, yhi), (xm + 2, yhi)], fill="black")
        d.text((x0, H - pad + 8), name, fill="black")
    for r, row in enumerate(rows):
        d.rectangle([W - 200, top + 14 * r, W - 190, top + 14 * r + 10], fill=colors[r % len(colors)])
        d.text((W - 185, top + 14 * r - 1), row["variant"], fill="black")
    with atomic_path(path) as tmp:
        img.save(tmp, format="PNG")
    return path


__all__ = [
    "bar_plot",
    "demos_missing",
    "LOSS_TERMS",
    "parse_losses",
    "parse_seeds",
    "plan",
    "prepare_demos",
    "ray_resources",
    "parse_variants",
    "run_sweep",
    "run_variant",
    "summary_path",
    "sweep_dir",
    "variant_overrides",
    "VariantJob",
    "VariantsFailed",
    "write_tables",
]
