"""``mg eval``, ``mg ablate`` and ``mg render``: closed-loop evaluation, the paper's ablation table, Fig. 5 renders."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import guarded, start_warp


def register(app: typer.Typer) -> None:
    app.command(
        "eval",
        help="Run a trained policy closed-loop in Newton on the stored test episodes (or, --split train, on its "
        "own training demos' episodes); write success tables.",
    )(evaluate)
    app.command("ablate", help="Train and evaluate the loss variants of the paper's Table 2 and print the table.")(ablate)
    app.command("render", help="Ground truth | current render | predicted future render for keyframes of a demo, with PSNR.")(
        render
    )
    from .compare import compare  # registered here with the other result verbs (cli/app.py lists modules)

    app.command(
        "compare",
        help="Two evaluations side by side: success per task and pooled with 95 % intervals, the "
        "difference and whether it is significant at the episodes evaluated.",
    )(compare)


@guarded("eval")
def evaluate(
    run: Path = typer.Argument(..., help="Run directory written by mg train."),
    ckpt: str = typer.Option("last", "--ckpt", help="last, best (best validation pass), or a step number."),
    split: str = typer.Option(
        "test",
        "--split",
        help="test: the stored test episodes; train: the training demos' own (variation, "
        "seed) episodes; val: the held-out validation demos' (data.val_episodes). Results in eval/CKPT "
        "(test) or eval/CKPT-SPLIT.",
    ),
    tasks: str = typer.Option(None, "--tasks", help="Comma-separated tasks (default: the run's tasks)."),
    episodes: int = typer.Option(
        None, "--episodes", help="Episodes per task (default: eval.episodes for test, every demo for train/val)."
    ),
    max_steps: int = typer.Option(
        None,
        "--max-steps",
        help="Keyframe steps per episode (default: eval.max_steps); the time feature keeps the run's eval.max_steps.",
    ),
    seed: int = typer.Option(
        None,
        "--seed",
        help="Base seed of the test episodes (default: eval.seed). Another seed's test split "
        "is built under DATA_ROOT/test-seedN/ (integrity-checked like every split); results in eval/CKPT-seedN.",
    ),
    seeds: str = typer.Option(
        None,
        "--seeds",
        help="Comma-separated base seeds: each seed's test split evaluated as --seed does, "
        "then the counts pooled over them (eval/CKPT-seeds-A-B-...).",
    ),
    workers: int = typer.Option(None, "--workers", help="Parallel workers."),
    video: bool = typer.Option(
        None, "--video/--no-video", help="Write a GIF per episode (front camera, predicted target marked)."
    ),
    device: str = typer.Option(None, "--device", help="auto, cpu or cuda (default: the run's device key)."),
    batch_worlds: int = typer.Option(
        None,
        "--batch-worlds",
        help="0: episodes one by one on CPU MuJoCo (--workers processes "
        "on any device). K > 0: waves of K episodes whose physics steps as K "
        "batched mujoco_warp worlds on the policy's device (default: eval.batch_worlds).",
    ),
) -> None:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from mgwarp.evaluation.evaluate import check_eval_args, evaluate as run_eval, evaluate_seeds, parse_seeds
    from mgwarp.runs import open_run_dir

    seed_list = parse_seeds(seeds) if seeds is not None else None
    check_eval_args(episodes, max_steps, workers, seed, batch_worlds, split, seed_list)  # bad options: one line, exit 2
    run_dir = open_run_dir(run)
    task_list = [t.strip() for t in tasks.split(",") if t.strip()] if tasks else None
    if tasks is not None and not task_list:
        raise ValueError(f"--tasks: expected comma-separated task names, got {tasks!r}")
    console = Console()
    with Progress(
        TextColumn("[bold]eval[/] {task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), console=console
    ) as bar:
        if seed_list is None:
            tid = bar.add_task("", total=None)
            summary, out_dir = run_eval(
                run_dir,
                ckpt,
                task_list,
                episodes,
                max_steps,
                workers,
                video,
                device,
                seed,
                progress=lambda done, total: bar.update(tid, completed=done, total=total),
                batch_worlds=batch_worlds,
                split=split,
            )
        else:
            ids = {sd: bar.add_task(f"seed {sd}", total=None) for sd in seed_list}
            summary, out_dir, per_seed = evaluate_seeds(
                run_dir,
                seed_list,
                ckpt,
                task_list,
                episodes,
                max_steps,
                workers,
                video,
                device,
                progress=lambda sd, done, total: bar.update(ids[sd], completed=done, total=total),
                batch_worlds=batch_worlds,
            )
    if seed_list is None:
        where = f"{split} episodes" + (f", base seed {summary['seed']}" if split == "test" else "")
        console.print(success_table(summary, f"success — {run_dir} @ step {summary['checkpoint_step']}, {where}"))
    else:
        for sd, s, d in per_seed:
            console.print(success_table(s, f"success — base seed {sd} ({d})"))
        console.print(
            success_table(
                summary,
                f"success pooled over base seeds {', '.join(map(str, seed_list))} — {run_dir} "
                f"@ step {summary['checkpoint_step']}",
            )
        )
    from mgwarp.evaluation.tables import INTERVAL_NOTE

    console.print(INTERVAL_NOTE, style="dim")
    console.print(f"episodes, tables and videos: {out_dir}", soft_wrap=True)


def success_table(summary: dict, title: str):
    """A rich table of a summary: per task, category and the Average its successes/episodes, rate and 95 % interval."""
    from rich.markup import escape
    from rich.table import Table

    from mgwarp.evaluation import tables

    table = Table(title=title)
    table.add_column("task")
    table.add_column("successes", justify="right")
    table.add_column("success %", justify="right")
    table.add_column(f"{tables.CONFIDENCE} interval", justify="left")
    for name, count, pct, ci in tables.text_rows(summary):
        style = "bold" if name == "Average" else ("cyan" if name.startswith("[") else None)
        table.add_row(escape(name), count, pct, escape(ci), style=style)
    return table


@guarded("ablate")
def ablate(
    overrides: list[str] = typer.Argument(None, help="Dotted overrides applied to every variant, e.g. train.steps=2000."),
    losses: str = typer.Option(
        "geo,sem,dyna", "--losses", help="Loss terms to ablate, comma-separated (first term is the base)."
    ),
    config: str = typer.Option("manigaussian", "--config", help="Experiment YAML file or shipped name."),
    seeds: str = typer.Option("0", "--seeds", help="Comma-separated training seeds (train.seed); mean ± std over them."),
    workers: int = typer.Option(1, "--workers", help="Variants trained at once."),
    backend: str = typer.Option("local", "--backend", help="local (processes) or ray (Ray tasks)."),
    address: str = typer.Option(None, "--address", help="Ray cluster address, e.g. auto (default: start a local Ray instance)."),
    variants: str = typer.Option(
        None,
        "--variants",
        help="Comma-separated rows to train, e.g. none,geo+sem+dyna (default: all); "
        "the table shows every finished row of the sweep.",
    ),
) -> None:
    from rich.console import Console

    from mgwarp import ablate as ab

    loss_list, seed_list = ab.parse_losses(losses), ab.parse_seeds(seeds)
    variant_list = ab.parse_variants(variants, loss_list)
    ab.plan(config, overrides or [], loss_list, seed_list)  # every variant's experiment checked before Warp starts
    start_warp()
    console = Console()
    try:
        rows, root = ab.run_sweep(
            config,
            overrides or [],
            loss_list,
            seed_list,
            workers,
            backend,
            address,
            progress=lambda d, n, j: console.print(f"ablate: {j.variant} seed {j.seed} done ({d}/{n})"),
            variants=variant_list,
        )
    except KeyboardInterrupt as e:
        console.print(f"mg ablate: {str(e) or 'interrupted'}; run the same command again to resume")
        raise typer.Exit(130) from None
    except ab.VariantsFailed as e:
        _print_table2(console, e.rows, e.root, loss_list)
        for job, err in e.failures:
            console.print(f"mg ablate: variant {job.variant} seed {job.seed} failed: {err}", soft_wrap=True)
        console.print(
            f"mg ablate: {len(e.failures)} variant(s) failed, the others finished; fix the cause and run the same command "
            "again (finished variants are not retrained)"
        )
        raise typer.Exit(1) from None
    _print_table2(console, rows, root, loss_list)


def _print_table2(console, rows, root, loss_list) -> None:
    from rich.table import Table

    from mgwarp.evaluation import tables

    table = Table(title=f"Table 2 — {root} (mean ± std over training seeds)")
    cols = ["variant", *loss_list, *tables.GROUPS, "seeds"]
    for col in cols:
        table.add_column(col, justify="left" if col == "variant" else "center")
    for r in rows:
        table.add_row(*[tables.cell(r.get(col, "")) for col in cols])
    console.print(table)
    pooled = Table(title=f"pooled over the seeds: successes/episodes, success %, {tables.CONFIDENCE} interval")
    cols = ["variant", *tables.GROUPS]
    for col in cols:
        pooled.add_column(col, justify="left" if col == "variant" else "center")
    for r in tables.table2_pooled_rows(rows):
        pooled.add_row(*[tables.cell(r.get(col, "")).replace("  ", "\n", 1) for col in cols])
    console.print(pooled)
    console.print(
        "The pooled interval covers the test episodes' sampling, not the spread between training seeds. " + tables.INTERVAL_NOTE,
        style="dim",
    )
    console.print(f"tables (md, csv, json) and bar plot: {root}/table2.*")


@guarded("render")
def render(
    run: Path = typer.Argument(..., help="Run directory written by mg train."),
    episode: Path = typer.Option(..., "--episode", help="Episode HDF5 file."),
    views: str = typer.Option(
        None, "--views", help="Comma-separated supervision view indices (default: up to 4 spread over the episode's views)."
    ),
    out: Path = typer.Option(None, "--out", help="Output directory (default: RUN/render/<episode name>/)."),
    ckpt: str = typer.Option("last", "--ckpt", help="last, best, or a step number."),
    device: str = typer.Option(None, "--device", help="auto, cpu or cuda (default: the run's device key)."),
) -> None:
    from rich.console import Console
    from rich.table import Table

    from mgwarp.evaluation.episode_renders import render_episode
    from mgwarp.runs import open_run_dir

    run_dir = open_run_dir(run)
    view_list = None
    if views is not None:
        try:
            view_list = [int(v) for v in views.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"--views: expected comma-separated view indices, got {views!r}") from None
        if not view_list:
            raise ValueError(f"--views: expected at least one view index, got {views!r}")
    result = render_episode(run_dir, episode, ckpt, view_list, out, device)
    console = Console()
    table = Table(title=f"PSNR (dB) — {Path(result['episode']).name} @ step {result['checkpoint_step']}")
    for col, just in (("keyframe", "right"), ("frames", "right"), ("view", "right"), ("current", "right"), ("future", "right")):
        table.add_column(col, justify=just)
    for r in result["keyframes"]:
        for v in result["views"]:
            p = r["psnr"][str(v)]
            table.add_row(
                str(r["keyframe"]), f"{r['obs_frame']}->{r['next_frame']}", str(v), f"{p['current']:.2f}", f"{p['future']:.2f}"
            )
    m = result["mean_psnr"]
    table.add_row("mean", "", "", f"{m['current']:.2f}", f"{m['future']:.2f}", style="bold")
    console.print(table)
    console.print(f"images (one per keyframe, contact_sheet.png) and psnr.json/psnr.csv: {result['out_dir']}", soft_wrap=True)
