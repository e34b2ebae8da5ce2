"""``mg compare``: two evaluations side by side, per task and pooled, with their intervals, the difference and whether it
is significant at the episodes evaluated.

Inputs are evaluation directories as ``mg eval`` writes them (summary.json, episodes.jsonl), or run directories (their
``eval/<name>``). The statistics are :mod:`mgwarp.evaluation.stats`':

* the verdict of a row: the two-sided test of equal success rates of two independent samples at ``alpha`` (5 %): the
  pooled two-proportion z-test, or Fisher's exact test when an expected cell count of the 2x2 table is below 5 (the
  z-test's normal approximation is poor there);
* when both evaluations ran the same episodes of a task (same task, index, variation and seed: two runs on one test
  split), also the exact McNemar test on the episodes where they disagree, which uses the pairing (shown, not the verdict).

The pooled row sums the counts over the tasks both evaluated.
"""

from __future__ import annotations

from pathlib import Path

from mgwarp.runs import EVAL, eval_root

from . import stats, tables

ALPHA = 0.05


def resolve_eval_dir(path: str | Path, name: str = "last") -> Path:
    """An evaluation directory: ``path`` itself when it holds summary.json or episodes.jsonl, else ``path/eval/<name>`` of
    a run directory. A missing one is a FileNotFoundError naming what was looked for and what exists."""
    p = Path(path)
    if (p / "summary.json").is_file() or (p / "episodes.jsonl").is_file():
        return p
    d = eval_root(p) / name
    if (d / "summary.json").is_file():
        return d
    if eval_root(p).is_dir():
        have = sorted(x.name for x in eval_root(p).iterdir() if (x / "summary.json").is_file())
        raise FileNotFoundError(
            f"{p}: no evaluation {d} (--eval {name}); this run has "
            + (", ".join(have) if have else "no evaluations yet (mg eval RUN)")
        )
    raise FileNotFoundError(
        f"{p}: expected a run directory with {EVAL}/{name}/summary.json or an evaluation directory "
        "holding summary.json (as mg eval writes)"
    )


def load_eval(d: Path) -> tuple[dict, list[dict] | None]:
    """(summary with counts, the episode records or None when there is no episodes.jsonl)."""
    if not (d / "summary.json").is_file():
        read = tables.read_records(d / "episodes.jsonl")
        return tables.summarize(read), read
    summary = tables.read_summary(d)
    records = tables.read_records(d / "episodes.jsonl") if (d / "episodes.jsonl").is_file() else None
    return summary, records


def difference(a: tuple[int, int], b: tuple[int, int], alpha: float = ALPHA) -> dict:
    """The test of rates k_a/n_a = k_b/n_b: {"diff" (percentage points, a - b), "z", "p_z", "p_fisher", "test" ("z" or
    "fisher": the one the verdict reads, see the module's docstring), "p", "significant"}."""
    (ka, na), (kb, nb) = a, b
    z, pz = stats.two_proportion_test(ka, na, kb, nb)
    pf = stats.fisher_exact(ka, na, kb, nb)
    s, n = ka + kb, na + nb
    small = min(m * x / n for m in (na, nb) for x in (s, n - s)) < 5
    p = pf if small else pz
    return {
        "diff": 100.0 * (ka / na - kb / nb),
        "z": z,
        "p_z": pz,
        "p_fisher": pf,
        "test": "fisher" if small else "z",
        "p": p,
        "significant": p < alpha,
    }


def _paired(ra: list[dict], rb: list[dict]) -> dict | None:
    """McNemar on the episodes two evaluations share, when they evaluated exactly the same ones; else None."""
    key = lambda r: (r["task"], r.get("index"), r.get("variation"), r.get("seed"))  # noqa: E731
    a, b = {key(r): bool(r["success"]) for r in ra}, {key(r): bool(r["success"]) for r in rb}
    if not a or set(a) != set(b) or len(a) != len(ra) or len(b) != len(rb):
        return None
    only_a = sum(a[k] and not b[k] for k in a)
    only_b = sum(b[k] and not a[k] for k in a)
    return {"pairs": len(a), "a_only": only_a, "b_only": only_b, "p": stats.mcnemar_exact(only_a, only_b)}


def compare(path_a: str | Path, path_b: str | Path, eval_name: str = "last", alpha: float = ALPHA) -> dict:
    """Compare two evaluations (:func:`resolve_eval_dir` each). Returns {"a", "b": what was compared, "alpha",
    "tasks": [row], "pooled": row, "only_a", "only_b": tasks one of them lacks}; a row is {"task", "a", "b": stats
    (successes, episodes, rate, lo, hi in %), :func:`difference`'s keys, "paired": McNemar's or None}."""
    if not 0 < alpha < 1:
        raise ValueError(f"--alpha: expected a level between 0 and 1, got {alpha}")
    dirs = [resolve_eval_dir(path_a, eval_name), resolve_eval_dir(path_b, eval_name)]
    (sa, ra), (sb, rb) = load_eval(dirs[0]), load_eval(dirs[1])
    ta, tb = sa["stats"]["tasks"], sb["stats"]["tasks"]
    common = [t for t in ta if t in tb]
    if not common:
        raise ValueError(f"mg compare: {dirs[0]} ({', '.join(ta)}) and {dirs[1]} ({', '.join(tb)}) evaluated no task in common")

    def row(name, ca, cb, rec_a, rec_b):
        out = {"task": name, "a": tables.task_stat(*ca), "b": tables.task_stat(*cb), **difference(ca, cb, alpha)}
        out["paired"] = _paired(rec_a, rec_b) if rec_a is not None and rec_b is not None else None
        return out

    def recs(records, t=None):
        if records is None:
            return None
        return [r for r in records if r["task"] in common and (t is None or r["task"] == t)]

    rows = [
        row(t, (ta[t]["successes"], ta[t]["episodes"]), (tb[t]["successes"], tb[t]["episodes"]), recs(ra, t), recs(rb, t))
        for t in common
    ]
    pa = (sum(ta[t]["successes"] for t in common), sum(ta[t]["episodes"] for t in common))
    pb = (sum(tb[t]["successes"] for t in common), sum(tb[t]["episodes"] for t in common))
    pooled = row("pooled", pa, pb, recs(ra), recs(rb))

    def about(d, s):
        return {
            "dir": str(d),
            "run": s.get("run"),
            "checkpoint_step": s.get("checkpoint_step"),
            "split": s.get("split"),
            "seed": s.get("seed"),
            "seeds": s.get("seeds"),
        }

    return {
        "a": about(dirs[0], sa),
        "b": about(dirs[1], sb),
        "alpha": alpha,
        "tasks": rows,
        "pooled": pooled,
        "only_a": [t for t in ta if t not in tb],
        "only_b": [t for t in tb if t not in ta],
    }


def verdict(row: dict, alpha: float) -> str:
    """``significant at 5 %`` or ``not significant at 5 %``."""
    pct = f"{100 * alpha:g} %"
    return f"significant at {pct}" if row["significant"] else f"not significant at {pct}"


def p_text(row: dict) -> str:
    """The verdict's p-value and its test: ``0.0285 z`` (two-proportion z-test) or ``0.486 F`` (Fisher's exact);
    below 0.001 ``<0.001`` (the table stays within 80 columns; the JSON has the value)."""
    return f"{fmt_p(row['p'])} {'F' if row['test'] == 'fisher' else 'z'}"


def fmt_p(p: float) -> str:
    return "<0.001" if p < 0.001 else f"{p:.3g}"


NOTE = (
    "p: two-sided test of equal rates of independent samples, the verdict's: z the pooled two-proportion z-test, F "
    "Fisher's exact test (used where an expected count is below 5). M (second line): the exact McNemar test on the "
    "episodes both evaluated (same task, index, variation and seed), where they evaluated the same ones: the paired test, "
    "sharper when two runs share a test split. pooled: the counts summed over the tasks both evaluated. Intervals: "
    "Wilson 95 %."
)


__all__ = ["ALPHA", "compare", "difference", "load_eval", "NOTE", "p_text", "resolve_eval_dir", "verdict"]
