"""Result tables: per-task success with its count and Wilson 95 % interval, the supplementary's six categories, the
average; Table 2 variants of the ablation (mean ± std over training seeds, and the count pooled over them).

Input everywhere is a list of episode records ``{"task": str, "success": bool, ...}`` (what ``mg eval`` writes as JSONL).
Rates are in percent. The statistics live in :mod:`mgwarp.evaluation.stats`; an average's interval is
:func:`~mgwarp.evaluation.stats.average_interval`'s (:data:`~mgwarp.evaluation.stats.AVERAGE_NOTE`, every table's footnote).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import defaultdict
from pathlib import Path

from mgwarp.schema import PAPER_TASKS

from . import stats

# Supplementary material, following Guhur et al.: tasks grouped by their main challenge.
CATEGORIES: dict[str, list[str]] = {
    "Planning": ["meat_off_grill", "push_buttons"],
    "Long": ["put_in_drawer", "stack_blocks"],
    "Tools": ["slide_block", "drag_stick", "sweep_to_dustpan"],
    "Motion": ["turn_tap"],
    "Screw": ["close_jar"],
    "Occlusion": ["open_drawer"],
}
assert sorted(t for ts in CATEGORIES.values() for t in ts) == sorted(PAPER_TASKS)
CATEGORY_OF = {t: c for c, ts in CATEGORIES.items() for t in ts}  # task -> its Table 1 category

CONFIDENCE = "95 %"
INTERVAL_NOTE = (
    f"Intervals: Wilson {CONFIDENCE} score intervals (z = {stats.Z95:.6f}) of successes/episodes. " + stats.AVERAGE_NOTE
)


def task_counts(records: list[dict]) -> dict[str, tuple[int, int]]:
    """(successes, episodes) per task, tasks in the paper's order, then any others alphabetically."""
    n: defaultdict[str, int] = defaultdict(int)
    s: defaultdict[str, int] = defaultdict(int)
    for r in records:
        if "task" not in r or "success" not in r:
            raise ValueError(f"episode record: expected keys 'task' and 'success', got {sorted(r)}")
        n[r["task"]] += 1
        s[r["task"]] += bool(r["success"])
    order = [t for t in PAPER_TASKS if t in n] + sorted(t for t in n if t not in PAPER_TASKS)
    return {t: (s[t], n[t]) for t in order}


def success_by_task(records: list[dict]) -> dict[str, float]:
    """Success rate in percent per task, tasks in the paper's order, then any others alphabetically."""
    return {t: 100.0 * k / n for t, (k, n) in task_counts(records).items()}


def task_stat(k: int, n: int) -> dict:
    """One task's {"successes", "episodes", "rate", "lo", "hi"}: its rate and Wilson interval in percent."""
    lo, hi = stats.wilson(k, n)
    return {"successes": int(k), "episodes": int(n), "rate": 100.0 * k / n, "lo": 100.0 * lo, "hi": 100.0 * hi}


def average_stat(counts: list[tuple[int, int]]) -> dict:
    """An average over tasks (a category, the Average) from their (successes, episodes): the mean of the task rates, the
    summed counts and the interval of :func:`~mgwarp.evaluation.stats.average_interval`, in percent, with its method."""
    a = stats.average_interval(counts)
    return {
        "successes": a["successes"],
        "episodes": a["episodes"],
        "rate": 100.0 * a["rate"],
        "lo": 100.0 * a["lo"],
        "hi": 100.0 * a["hi"],
        "method": a["method"],
    }


def count_stats(counts: dict[str, tuple[int, int]]) -> dict:
    """{"tasks": {task: stat}, "categories": {category: stat}, "average": stat} from per-task (successes, episodes)."""
    if not counts:
        raise ValueError("average: no tasks were evaluated")
    cats = {}
    for cat, ts in CATEGORIES.items():
        members = [counts[t] for t in ts if t in counts]
        if members:
            cats[cat] = average_stat(members)
    return {
        "tasks": {t: task_stat(*kn) for t, kn in counts.items()},
        "categories": cats,
        "average": average_stat(list(counts.values())),
    }


def by_category(per_task: dict[str, float]) -> dict[str, float]:
    """Mean of the task rates in each category that has at least one evaluated task."""
    out = {}
    for cat, tasks in CATEGORIES.items():
        vals = [per_task[t] for t in tasks if t in per_task]
        if vals:
            out[cat] = sum(vals) / len(vals)
    return out


def average(per_task: dict[str, float]) -> float:
    """The paper's 'Average': the mean over tasks (not over categories)."""
    if not per_task:
        raise ValueError("average: no tasks were evaluated")
    return sum(per_task.values()) / len(per_task)


def summarize(records: list[dict]) -> dict:
    """The rates (``tasks``, ``categories``, ``average``, in percent, as the paper's tables give them), ``episodes`` and
    ``successes`` in all, and ``stats``: every row's successes, episodes, rate and interval (:func:`count_stats`)."""
    counts = task_counts(records)
    per_task = {t: 100.0 * k / n for t, (k, n) in counts.items()}
    return {
        "tasks": per_task,
        "categories": by_category(per_task),
        "average": average(per_task),
        "episodes": len(records),
        "successes": sum(k for k, _ in counts.values()),
        "stats": count_stats(counts),
        "interval": {"method": "wilson", "confidence": 0.95, "z": stats.Z95, "note": INTERVAL_NOTE},
    }


def read_records(path: str | Path) -> list[dict]:
    """The records of an ``episodes.jsonl``."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def read_summary(eval_dir: str | Path) -> dict:
    """An evaluation directory's summary.json; one written before the counts were recorded gets its ``stats`` (and
    ``successes``) from the episodes.jsonl beside it, so older results still give intervals."""
    d = Path(eval_dir)
    p = d / "summary.json"
    if not p.is_file():
        raise FileNotFoundError(f"{d}: no summary.json (expected an evaluation directory written by mg eval)")
    summary = json.loads(p.read_text())
    if "stats" not in summary:
        if not (d / "episodes.jsonl").is_file():
            raise FileNotFoundError(f"{p} records no episode counts and {d / 'episodes.jsonl'} is missing; evaluate again")
        fresh = summarize(read_records(d / "episodes.jsonl"))
        summary.update({k: fresh[k] for k in ("successes", "stats", "interval")})
    return summary


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for a single value)."""
    if not values:
        raise ValueError("mean_std: no values")
    m = sum(values) / len(values)
    if len(values) == 1:
        return m, 0.0
    return m, math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1))


def ablation_variants(losses: list[str]) -> list[tuple[str, ...]]:
    """Table 2's rows for the given loss terms: none, the first term alone, the first with each other one, all.

    For geo, sem, dyna: (), (geo,), (geo, sem), (geo, dyna), (geo, sem, dyna).
    """
    if not losses:
        raise ValueError("--losses: expected at least one loss term")
    if len(set(losses)) != len(losses):
        raise ValueError(f"--losses: expected distinct terms, got {losses}")
    first, rest = losses[0], losses[1:]
    rows: list[tuple[str, ...]] = [(), (first,)] + [(first, other) for other in rest]
    if len(losses) > 2:
        rows.append(tuple(losses))
    return rows


def variant_name(terms: tuple[str, ...]) -> str:
    return "+".join(terms) if terms else "none"


GROUPS = [*CATEGORIES, "Average"]  # Table 2's result columns


def pooled_over_seeds(runs: list[dict]) -> dict[str, dict]:
    """{category or "Average": stat} of the counts summed over seeds (per task, then :func:`average_stat` over the
    category's tasks). The pooled interval covers the test episodes' sampling only, not the spread between training
    seeds (the mean ± std shows that)."""
    counts: dict[str, list[int]] = {}
    for r in runs:
        for t, st in r["stats"]["tasks"].items():
            c = counts.setdefault(t, [0, 0])
            c[0] += st["successes"]
            c[1] += st["episodes"]
    s = count_stats({t: (k, n) for t, (k, n) in counts.items()})
    return {**s["categories"], "Average": s["average"]}


def table2(results: dict[str, list[dict]], losses: list[str]) -> list[dict]:
    """Rows of Table 2: per variant, one checkmark column per loss, categories and average as mean ± std over seeds, and
    ``pooled``: {category or "Average": stat} of the count pooled over the seeds (:func:`pooled_over_seeds`).

    ``results`` maps a variant name to the list of summaries (one per seed) from :func:`summarize`.
    """
    rows = []
    for terms in ablation_variants(losses):
        name = variant_name(terms)
        runs = results.get(name, [])
        row: dict = {"variant": name, **{t: t in terms for t in losses}, "seeds": len(runs)}
        if runs:
            for cat in CATEGORIES:
                vals = [r["categories"][cat] for r in runs if cat in r["categories"]]
                if vals:
                    row[cat] = mean_std(vals)
            row["Average"] = mean_std([r["average"] for r in runs])
            row["pooled"] = pooled_over_seeds(runs)
        rows.append(row)
    return rows


def interval(st: dict) -> str:
    """``[lo, hi]`` of a stat, a stratified average's marked ``*`` (see the footnote)."""
    return f"[{st['lo']:.1f}, {st['hi']:.1f}]" + ("*" if st.get("method") == "stratified" else "")


def fmt_stat(st: dict) -> str:
    """``23/30  76.7 % [59.1, 88.2]``."""
    return f"{st['successes']}/{st['episodes']}  {st['rate']:.1f} % {interval(st)}"


def is_stat(v) -> bool:
    return isinstance(v, dict) and "successes" in v and "episodes" in v


def cell(v) -> str:
    if isinstance(v, bool):
        return "✓" if v else "–"
    if isinstance(v, tuple):
        m, s = v
        return f"{m:.1f} ± {s:.1f}" if s else f"{m:.1f}"
    if is_stat(v):
        return fmt_stat(v)
    if isinstance(v, float):
        return f"{v:.1f}"
    return str(v)


def to_markdown(rows: list[dict], columns: list[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join(" --- " for _ in columns) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(cell(r.get(c, "")) for c in columns) + " |")
    return "\n".join(lines) + "\n"


def to_csv(rows: list[dict], columns: list[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(columns)
    for r in rows:
        cells = []
        for c in columns:
            v = r.get(c, "")
            cells.append(f"{v[0]:.4f}" if isinstance(v, tuple) else (f"{v:.4f}" if isinstance(v, float) else v))
        w.writerow(cells)
    return buf.getvalue()


SUMMARY_COLUMNS = ["name", "successes", "episodes", "success %", "lo %", "hi %", "interval"]


def summary_rows(summary: dict) -> tuple[list[dict], list[str]]:
    """One row per task plus category rows and the average (counts, rate, interval bounds and how the interval was
    computed), for the file tables of ``mg eval``; columns :data:`SUMMARY_COLUMNS`."""
    s = summary["stats"]

    def row(name, st, how="wilson"):
        return {
            "name": name,
            "successes": st["successes"],
            "episodes": st["episodes"],
            "success %": st["rate"],
            "lo %": st["lo"],
            "hi %": st["hi"],
            "interval": st.get("method", how),
        }

    rows = [row(t, st) for t, st in s["tasks"].items()]
    rows += [row(f"[{c}]", st) for c, st in s["categories"].items()]
    rows.append(row("Average", s["average"]))
    return rows, SUMMARY_COLUMNS


def text_rows(summary: dict) -> list[tuple[str, str, str, str]]:
    """(name, successes/episodes, rate %, interval) per task, category ([name]) and Average, for screen and markdown."""
    s = summary["stats"]
    out = [(t, f"{st['successes']}/{st['episodes']}", f"{st['rate']:.1f}", interval(st)) for t, st in s["tasks"].items()]
    out += [
        (f"[{c}]", f"{st['successes']}/{st['episodes']}", f"{st['rate']:.1f}", interval(st)) for c, st in s["categories"].items()
    ]
    a = s["average"]
    out.append(("Average", f"{a['successes']}/{a['episodes']}", f"{a['rate']:.1f}", interval(a)))
    return out


def text_lines(summary: dict) -> list[str]:
    """Aligned plain-text lines ``turn_tap  23/30  76.7 % [59.1, 88.2]`` (tasks, categories, Average)."""
    rows = text_rows(summary)
    w0, w1 = max(len(r[0]) for r in rows), max(len(r[1]) for r in rows)
    return [f"{n:<{w0}}  {c:>{w1}}  {p:>5} % {i}" for n, c, p, i in rows]


def summary_markdown(summary: dict) -> str:
    """``mg eval``'s success.md: one row per task, category and the Average, with counts and intervals, and the footnote."""
    lines = [f"| name | successes | success % | {CONFIDENCE} interval |", "| --- | --- | --- | --- |"]
    lines += [f"| {n} | {c} | {p} | {i} |" for n, c, p, i in text_rows(summary)]
    return "\n".join(lines) + "\n\n" + INTERVAL_NOTE + "\n"


def table2_pooled_rows(rows: list[dict]) -> list[dict]:
    """Table 2's rows with each result column holding the stat pooled over seeds (for the second table)."""
    return [{"variant": r["variant"], "seeds": r["seeds"], **r.get("pooled", {})} for r in rows]


def table2_csv(rows: list[dict], losses: list[str]) -> str:
    """Table 2 as CSV: per result column its mean and std over seeds, and the pooled successes, episodes, rate, lo, hi."""
    cols = ["variant", *losses]
    for g in GROUPS:
        cols += [g, f"{g} std", f"{g} successes", f"{g} episodes", f"{g} pooled %", f"{g} lo %", f"{g} hi %"]
    cols.append("seeds")
    flat = []
    for r in rows:
        f = {k: r[k] for k in ("variant", *losses, "seeds")}
        for g in GROUPS:
            if g in r:
                f[g], f[f"{g} std"] = r[g]
            st = r.get("pooled", {}).get(g)
            if st:
                f.update(
                    {
                        f"{g} successes": st["successes"],
                        f"{g} episodes": st["episodes"],
                        f"{g} pooled %": st["rate"],
                        f"{g} lo %": st["lo"],
                        f"{g} hi %": st["hi"],
                    }
                )
        flat.append(f)
    return to_csv(flat, cols)


def table2_json(rows: list[dict]) -> str:
    return to_json([{k: (list(v) if isinstance(v, tuple) else v) for k, v in r.items()} for r in rows])


def to_json(obj) -> str:
    return json.dumps(obj, indent=2, sort_keys=False) + "\n"


__all__ = [
    "ablation_variants",
    "average",
    "average_stat",
    "by_category",
    "CATEGORIES",
    "CATEGORY_OF",
    "cell",
    "count_stats",
    "fmt_stat",
    "GROUPS",
    "INTERVAL_NOTE",
    "interval",
    "mean_std",
    "pooled_over_seeds",
    "read_records",
    "read_summary",
    "success_by_task",
    "summarize",
    "summary_markdown",
    "summary_rows",
    "table2",
    "table2_csv",
    "table2_json",
    "table2_pooled_rows",
    "task_counts",
    "task_stat",
    "text_lines",
    "text_rows",
    "to_csv",
    "to_json",
    "to_markdown",
    "variant_name",
]
