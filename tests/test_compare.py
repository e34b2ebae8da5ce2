"""mg compare on evaluation directories written here (no physics): per-task and pooled rows, the test each verdict reads,
the paired McNemar test where both evaluated the same episodes, JSON output and one-line errors."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from mgwarp.evaluation import stats, tables
from mgwarp.evaluation.compare import compare, difference


def _write(d, outcomes: dict[str, list[bool]], seed0: int = 100, summary: bool = True):
    """An eval directory: episode i of a task has seed seed0 + i (the same seed0: the same episodes)."""
    d.mkdir(parents=True)
    recs = [
        {"task": t, "index": i, "variation": 0, "seed": seed0 + i, "success": s}
        for t, ss in outcomes.items()
        for i, s in enumerate(ss)
    ]
    (d / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    if summary:
        s = tables.summarize(recs)
        s.update(run=str(d.parent), checkpoint_step=5, split="test", seed=0)
        (d / "summary.json").write_text(json.dumps(s))
    return d


def test_difference_picks_fisher_for_small_expected_counts():
    big = difference((23, 30), (10, 30))
    assert big["test"] == "z" and big["p"] == big["p_z"] == stats.two_proportion_test(23, 30, 10, 30)[1]
    assert big["diff"] == pytest.approx(100 * 13 / 30) and big["significant"]
    small = difference((3, 4), (1, 4))  # expected successes 2 per sample: Fisher
    assert small["test"] == "fisher" and small["p"] == pytest.approx(0.48571428571428565) and not small["significant"]


def test_compare_rows_paired_and_pooled(tmp_path):
    a = _write(tmp_path / "a" / "eval" / "last", {"turn_tap": [True] * 23 + [False] * 7, "open_drawer": [True] * 5 + [False] * 5})
    (tmp_path / "a" / "config.yaml").write_text("name: a\n")
    b = _write(
        tmp_path / "b", {"turn_tap": [True] * 10 + [False] * 20, "open_drawer": [False] * 5 + [True] * 5, "slide_block": [True]}
    )
    res = compare(tmp_path / "a", b)  # a run directory (its eval/last) and an evaluation directory
    assert res["a"]["dir"] == str(a) and res["only_b"] == ["slide_block"] and res["only_a"] == []
    rows = {r["task"]: r for r in res["tasks"]}
    assert list(rows) == ["open_drawer", "turn_tap"]  # the paper's order (PAPER_TASKS)
    tap = rows["turn_tap"]
    assert (tap["a"]["successes"], tap["b"]["successes"]) == (23, 10) and tap["test"] == "z" and tap["significant"]
    assert tap["a"]["lo"] == pytest.approx(59.07167384187784)
    # same episodes: A alone solved episodes 10..22 (13), B alone none
    assert tap["paired"] == {"pairs": 30, "a_only": 13, "b_only": 0, "p": stats.mcnemar_exact(13, 0)}
    drawer = rows["open_drawer"]
    assert drawer["diff"] == 0.0 and drawer["p"] == pytest.approx(1.0) and not drawer["significant"]
    assert drawer["paired"]["a_only"] == 5 and drawer["paired"]["b_only"] == 5 and drawer["paired"]["p"] == 1.0
    pooled = res["pooled"]
    assert (pooled["a"]["successes"], pooled["a"]["episodes"], pooled["b"]["successes"], pooled["b"]["episodes"]) == (
        28,
        40,
        15,
        40,
    )
    assert pooled["p"] == pytest.approx(stats.two_proportion_test(28, 40, 15, 40)[1]) and pooled["significant"]
    assert pooled["paired"]["pairs"] == 40  # slide_block (B only) is left out


def test_other_episodes_are_not_paired_and_old_summaries_read(tmp_path):
    a = _write(tmp_path / "a", {"turn_tap": [True, False, True]}, summary=False)  # episodes.jsonl only
    b = _write(tmp_path / "b", {"turn_tap": [False, False, True]}, seed0=900)
    res = compare(a, b)
    assert res["pooled"]["paired"] is None and res["tasks"][0]["a"]["successes"] == 2


def test_cli_table_json_and_errors(tmp_path):
    from mgwarp.cli.app import app

    a = _write(tmp_path / "a", {"turn_tap": [True] * 23 + [False] * 7})
    b = _write(tmp_path / "b", {"turn_tap": [True] * 10 + [False] * 20})
    out = tmp_path / "cmp" / "c.json"
    r = CliRunner().invoke(app, ["compare", str(a), str(b), "--out", str(out)])
    assert r.exit_code == 0, r.output + (r.stderr or "")
    assert "23/30" in r.output and "[59.1, 88.2]" in r.output and "+43.3 pp" in r.output
    assert "pooled: A − B = +43.3 pp" in r.output and "significant at 5 %" in r.output and "not significant" not in r.output
    assert json.loads(out.read_text()) == json.loads(tables.to_json(compare(a, b)))
    r = CliRunner().invoke(app, ["compare", str(a), str(a)])
    assert r.exit_code == 0 and "not significant at 5 %" in r.output
    for args, want in [
        ([str(a), str(tmp_path / "none")], "expected a run directory with eval/last/summary.json or an evaluation directory"),
        ([str(a), str(b), "--alpha", "2"], "--alpha: expected a level between 0 and 1, got 2.0"),
    ]:
        r = CliRunner().invoke(app, ["compare", *args])
        assert r.exit_code == 2 and want in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    c = _write(tmp_path / "c", {"open_drawer": [True]})
    r = CliRunner().invoke(app, ["compare", str(a), str(c)])
    assert r.exit_code == 2 and "evaluated no task in common" in r.stderr
    run = tmp_path / "run"
    (run / "eval" / "last").mkdir(parents=True)
    r = CliRunner().invoke(app, ["compare", str(run), str(a), "--eval", "best"])
    assert r.exit_code == 2 and "no evaluation" in r.stderr and "no evaluations yet" in r.stderr, r.stderr
