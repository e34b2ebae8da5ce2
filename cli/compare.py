"""``mg compare``: two evaluations' success per task and pooled, with intervals, the difference and its significance."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import guarded


@guarded("compare")
def compare(
    a: Path = typer.Argument(
        ..., metavar="RUN_A", help="Run directory (its eval/NAME) or evaluation directory (summary.json, episodes.jsonl)."
    ),
    b: Path = typer.Argument(..., metavar="RUN_B", help="The other run or evaluation directory."),
    eval_name: str = typer.Option(
        "last", "--eval", help="For run directories: which eval/ subdirectory, e.g. last, best, last-seed4242."
    ),
    alpha: float = typer.Option(0.05, "--alpha", help="Significance level of the verdicts."),
    out: Path = typer.Option(None, "--out", help="Also write the comparison as JSON to this file."),
) -> None:
    from rich import box
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from mgwarp.evaluation import tables
    from mgwarp.evaluation.compare import NOTE, compare as run_compare, fmt_p, p_text, verdict
    from mgwarp.io import atomic_write_text, check_writable

    if not 0 < alpha < 1:
        raise ValueError(f"--alpha: expected a level between 0 and 1, got {alpha}")
    if out is not None:
        check_writable(Path(out).parent, "--out")
    res = run_compare(a, b, eval_name, alpha)
    console = Console()

    def who(x):
        seed = f", base seed {x['seed']}" if x.get("seed") is not None else ""
        seeds = f", base seeds {x['seeds']}" if x.get("seeds") else ""
        return f"{x['dir']} (step {x['checkpoint_step']}, {x['split']}{seed}{seeds})"

    console.print(f"A: {who(res['a'])}", soft_wrap=True, markup=False)
    console.print(f"B: {who(res['b'])}", soft_wrap=True, markup=False)
    # two lines per task (A, then B) keep the table within 80 columns
    table = Table(title="success: A vs B", box=box.SIMPLE_HEAD, pad_edge=False, collapse_padding=True)
    for col, just in (
        ("task", "left"),
        ("", "left"),
        ("successes", "right"),
        ("%", "right"),
        (f"{tables.CONFIDENCE} interval", "left"),
        ("A−B pp", "right"),
        ("p", "right"),
        (f"<{100 * alpha:g}%", "left"),
    ):
        table.add_column(col, justify=just, no_wrap=True)
    rows = [*res["tasks"], res["pooled"]]
    for i, r in enumerate(rows):
        style = "bold" if r["task"] == "pooled" else None
        a, b = r["a"], r["b"]
        table.add_row(
            r["task"],
            "A",
            f"{a['successes']}/{a['episodes']}",
            f"{a['rate']:.1f}",
            escape(tables.interval(a)),
            f"{r['diff']:+.1f}",
            p_text(r),
            "yes" if r["significant"] else "no",
            style=style,
        )
        table.add_row(
            "",
            "B",
            f"{b['successes']}/{b['episodes']}",
            f"{b['rate']:.1f}",
            escape(tables.interval(b)),
            "",
            f"{fmt_p(r['paired']['p'])} M" if r["paired"] else "",
            "",
            style=style,
            end_section=i < len(rows) - 1,
        )
    console.print(table)
    pooled = res["pooled"]
    console.print(
        f"pooled: A − B = {pooled['diff']:+.1f} pp, p = {p_text(pooled)}: {verdict(pooled, alpha)}"
        + (
            f" (paired: p = {pooled['paired']['p']:.3g} M, {pooled['paired']['a_only']} episodes only A solved, "
            f"{pooled['paired']['b_only']} only B)"
            if pooled["paired"]
            else ""
        ),
        markup=False,
    )
    for side in ("a", "b"):
        if res[f"only_{side}"]:
            console.print(f"only in {side.upper()} (left out of the pooled row): {', '.join(res[f'only_{side}'])}", markup=False)
    console.print(NOTE, style="dim", markup=False)
    if out is not None:
        atomic_write_text(Path(out), tables.to_json(res))
        console.print(f"comparison (JSON): {out}", soft_wrap=True, markup=False)
