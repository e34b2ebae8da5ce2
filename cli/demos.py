"""``mg generate-demos`` and ``mg inspect``: Newton tasks -> expert demonstrations on disk (HDF5)."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import guarded, start_warp


def register(app: typer.Typer) -> None:
    app.command("generate-demos", help="Build tasks in Newton and record expert demonstrations (one HDF5 file per episode).")(
        generate_demos
    )
    app.command("inspect", help="Contact sheet of a demo's keyframes (front + supervision views, depth) and a text summary.")(
        inspect
    )
    app.command(
        "check-demos",
        help="Verify a dataset: every episode opens, has every dataset of the format, holds valid values and "
        "matches its index.json size and sha256.",
    )(check_demos)


def _parse_tasks(text: str, available: list[str]) -> list[str]:
    names = available if text.strip() == "all" else [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise ValueError(f"--tasks: expected comma-separated task names or 'all', got {text!r}")
    for n in names:
        if n not in available:
            raise ValueError(f"--tasks: unknown task {n!r}; expected names from: {', '.join(available)}")
    return names


@guarded("generate-demos")
def generate_demos(
    config: Path = typer.Option(None, "--config", help="Experiment YAML; its data and tasks sections give the defaults below."),
    tasks: str = typer.Option(None, "--tasks", help="Comma-separated task names, or 'all'."),
    episodes: int = typer.Option(
        None,
        "--episodes",
        help="Episodes per task (default: eval.episodes for test; for train "
        "data.train_episodes + data.val_episodes, the validation demos mg train holds out).",
    ),
    split: str = typer.Option("train", "--split", help="train or test."),
    out: Path = typer.Option(None, "--out", help="Dataset root directory."),
    seed: int = typer.Option(
        None,
        "--seed",
        help="Base seed (default data.seed for train, eval.seed for test); episode k of a task uses a seed derived from it and the split.",
    ),
    workers: int = typer.Option(None, "--workers", help="Worker processes."),
    cameras: str = typer.Option(None, "--cameras", help="Extra input cameras (left_shoulder,right_shoulder,wrist)."),
    batch_worlds: int = typer.Option(
        0,
        "--batch-worlds",
        help="0: CPU MuJoCo, one episode per worker process. K > 0: run the "
        "episodes' physics K at a time as the worlds of mujoco_warp models (one per scene structure; needs CUDA unless "
        "--batch-device cpu).",
    ),
    batch_device: str = typer.Option(
        "cuda",
        "--batch-device",
        help="Warp device of --batch-worlds: cuda, cuda:N or cpu (mujoco_warp on the CPU: about the CPU path's speed; for testing).",
    ),
) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from mgwarp.config import load_experiment

    exp = load_experiment(config) if config is not None else load_experiment(None)
    start_warp()  # after the experiment's checks: a bad file is one line, before Warp and Newton are imported
    from mgwarp.tasks import list_tasks
    from mgwarp.rig import EXTRA_CAMERAS, camera_order

    d = exp.data
    task_names = list(exp.tasks) if tasks is None else _parse_tasks(tasks, list_tasks())
    from mgwarp.schema import train_split_episodes

    n = (
        episodes if episodes is not None else (train_split_episodes(exp) if split == "train" else exp.eval.episodes)
    )  # + validation demos
    root = Path(out) if out is not None else Path(d.root)
    base = seed if seed is not None else (d.seed if split == "train" else exp.eval.seed)
    nw = workers if workers is not None else d.workers  # generate() validates these before any work
    cams = camera_order(d.input_cameras)
    if cameras:
        for c in cameras.split(","):
            c = c.strip()
            if c not in EXTRA_CAMERAS:
                raise ValueError(f"--cameras: expected names from {', '.join(EXTRA_CAMERAS)}, got {c!r}")
            if c not in cams:
                cams.append(c)
    from mgwarp.io import check_writable
    from mgwarp.data.store import missing_episodes, verify_split
    from mgwarp.tasks.demos.record import generate

    if split not in ("train", "test"):
        raise ValueError(f"--split: expected train or test, got {split!r}")
    from mgwarp.tasks.sim.batch import check_device, check_worlds

    if check_worlds(batch_worlds):  # before the summary line, as the other argument checks
        check_device(batch_device, "--batch-device")
    check_writable(root / split, "--out")
    todo = missing_episodes(root, split, task_names, max(n, 0)) + len(verify_split(root, split, task_names, max(n, 0)))
    print(
        f"generate-demos: {len(task_names)} task(s) x {n} episode(s), split {split}, {d.image_size}px, {d.supervision_views} views, "
        f"-> {root / split}; {len(task_names) * n - todo} already complete, {todo} to build, "
        + (f"{batch_worlds} batched worlds on {batch_device}" if batch_worlds else f"{nw} worker(s)")
    )
    cols = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
    )
    with Progress(*cols) as bar:
        tid = bar.add_task("episodes", total=todo)
        reports = generate(
            task_names,
            n,
            split,
            root,
            base,
            nw,
            d.image_size,
            d.supervision_views,
            cams,
            d.sample_every,
            progress=lambda done, total: bar.update(tid, completed=done),
            batch_worlds=batch_worlds,
            batch_device=batch_device,
            log=lambda m: bar.console.print(m, markup=False, highlight=False, soft_wrap=True),
            bounds=d.bounds,
            scene_group=d.instructions_per_scene if split == "train" else 1,
        )
    for r in reports:
        for f in r["failures"]:
            print(f"  retried: {f}")
    bad = [r for r in reports if not r["ok"]]
    phys = sum(r["timing"][0] for r in reports)
    rend = sum(r["timing"][1] for r in reports)
    wr = sum(r["timing"][2] for r in reports)
    idx = root / split / "index.json"
    print(
        f"built {len(reports) - len(bad)} episode(s) (physics {phys:.1f}s, rendering {rend:.1f}s, writing {wr:.1f}s); index {idx}"
    )
    if bad:
        for r in bad:
            print(f"  FAILED after retries: {r['path']}")
        raise typer.Exit(1)


@guarded("inspect")
def inspect(
    file: Path = typer.Argument(..., help="An episode HDF5 file written by mg generate-demos."),
    out: Path = typer.Option(None, "--out", help="Where to write the contact sheet PNG (default: ./<task>_<episode>.png)."),
) -> None:
    from mgwarp.tasks.demos.sheet import contact_sheet, summary

    from mgwarp.data.episode import read_episode

    ep = read_episode(file)  # validated: a damaged file is one line naming it and the field
    print(summary(ep))
    out = out if out is not None else Path(f"{ep.task}_{Path(file).stem}.png")
    from mgwarp.io import check_writable

    check_writable(out.absolute().parent, "--out")
    contact_sheet(ep, out)
    print(f"contact sheet: {out}")


@guarded("check-demos")
def check_demos(
    root: Path = typer.Argument(..., help="Dataset root (the --out of mg generate-demos, data.root of an experiment)."),
    deep: bool = typer.Option(
        False,
        "--deep",
        help="Also decompress every image dataset (finds a damaged chunk in a file index.json does not list; slower).",
    ),
) -> None:
    """Exit 0 when every episode is complete and matches index.json, 1 when some are not (each listed on one line)."""
    from mgwarp.data.store import check_demos as check

    if not Path(root).is_dir():
        raise FileNotFoundError(f"dataset root not found: {root}")
    report = check(root, deep=deep)
    failed = False
    for split, r in report.items():
        if r["index"]:
            print(f"  note: {r['index']}")
        for p, why in r["bad"].items():
            print(f"  CORRUPT {p}: {why}")
        for p in r["missing"]:
            print(f"  MISSING {p} (listed in index.json)")
        for p in r["unindexed"]:
            print(f"  note: {p} is not listed in index.json (its checksum cannot be checked)")
        ok = r["files"] - len(r["bad"])
        print(
            f"{Path(root) / split}: {ok} of {r['files']} episode(s) ok"
            + (f", {len(r['bad'])} corrupt" if r["bad"] else "")
            + (f", {len(r['missing'])} missing" if r["missing"] else "")
        )
        failed = failed or bool(r["bad"] or r["missing"])
    if failed:
        print(
            f"rebuild with: mg generate-demos --out {root} --split SPLIT (with the dataset's --config/--seed/--episodes); "
            "it rebuilds every corrupt or missing file"
        )
        raise typer.Exit(1)
