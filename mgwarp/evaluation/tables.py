"""Result tables: per-task success, the supplementary's six categories, averages; Table 2 variants of the ablation.

Input everywhere is a list of episode records ``{"task": str, "success": bool, ...}`` (what ``mg eval`` writes as JSONL).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import defaultdict

from mgwarp.config import PAPER_TASKS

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


def success_by_task(records: list[dict]) -> dict[str, float]:
    """Success rate in percent per task, tasks in the paper's order, then any others alphabetically."""
    n, s = defaultdict(int), defaultdict(int)
    for r in records:
        if "task" not in r or "success" not in r:
            raise ValueError(f"episode record: expected keys 'task' and 'success', got {sorted(r)}")
        n[r["task"]] += 1
        s[r["task"]] += bool(r["success"])
    order = [t for t in PAPER_TASKS if t in n] + sorted(t for t in n if t not in PAPER_TASKS)
    return {t: 100.0 * s[t] / n[t] for t in order}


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
    per_task = success_by_task(records)
    return {"tasks": per_task, "categories": by_category(per_task), "average": average(per_task), "episodes": len(records)}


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


def table2(results: dict[str, list[dict]], losses: list[str]) -> list[dict]:
    """Rows of Table 2: per variant, one checkmark column per loss, categories and average as mean ± std over seeds.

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
        rows.append(row)
    return rows


def cell(v) -> str:
    if isinstance(v, bool):
        return "✓" if v else "–"
    if isinstance(v, tuple):
        m, s = v
        return f"{m:.1f} ± {s:.1f}" if s else f"{m:.1f}"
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


def summary_rows(summary: dict) -> tuple[list[dict], list[str]]:
    """One row per task plus category rows and the average, for on-screen and file tables of ``mg eval``."""
    rows = [{"name": t, "success %": v} for t, v in summary["tasks"].items()]
    rows += [{"name": f"[{c}]", "success %": v} for c, v in summary["categories"].items()]
    rows.append({"name": "Average", "success %": summary["average"]})
    return rows, ["name", "success %"]


def to_json(obj) -> str:
    return json.dumps(obj, indent=2, sort_keys=False) + "\n"


__all__ = [
    "ablation_variants", "average", "by_category", "CATEGORIES", "cell", "mean_std", "success_by_task", "summarize",
    "summary_rows", "table2", "to_csv", "to_json", "to_markdown", "variant_name",
]
