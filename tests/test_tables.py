"""Result tables: per-task rates, the six categories, Table 2 variants and mean ± std over seeds."""

import pytest

from mgwarp.evaluation import tables


def recs(task, succ, fail):
    return [{"task": task, "success": True}] * succ + [{"task": task, "success": False}] * fail


def test_categories_are_the_supplementary_s():
    """The six groups as the supplementary lists them (Planning, Long, Tools, Motion, Screw, Occlusion), in the tables' order."""
    paper = {
        "Planning": {"meat_off_grill", "push_buttons"}, "Long": {"put_in_drawer", "stack_blocks"},
        "Tools": {"slide_block", "drag_stick", "sweep_to_dustpan"}, "Motion": {"turn_tap"}, "Screw": {"close_jar"},
        "Occlusion": {"open_drawer"},
    }
    assert list(tables.CATEGORIES) == list(paper)
    assert {c: set(ts) for c, ts in tables.CATEGORIES.items()} == paper


def test_summary_rates_categories_and_average():
    r = recs("open_drawer", 3, 1) + recs("slide_block", 1, 3) + recs("drag_stick", 2, 2)
    s = tables.summarize(r)
    assert s["tasks"] == {"open_drawer": 75.0, "slide_block": 25.0, "drag_stick": 50.0}
    assert s["categories"] == {"Tools": 37.5, "Occlusion": 75.0}
    assert s["average"] == pytest.approx(50.0) and s["episodes"] == 12
    with pytest.raises(ValueError, match="'task' and 'success'"):
        tables.summarize([{"task": "x"}])


def test_ablation_variants_match_table_2():
    v = tables.ablation_variants(["geo", "sem", "dyna"])
    assert v == [(), ("geo",), ("geo", "sem"), ("geo", "dyna"), ("geo", "sem", "dyna")]
    assert tables.ablation_variants(["geo"]) == [(), ("geo",)]
    assert [tables.variant_name(x) for x in v][:2] == ["none", "geo"]
    with pytest.raises(ValueError, match="--losses"):
        tables.ablation_variants([])


def test_table2_mean_std_over_seeds_and_markdown():
    s1 = tables.summarize(recs("open_drawer", 2, 2))
    s2 = tables.summarize(recs("open_drawer", 4, 0))
    rows = tables.table2({"none": [s1, s2], "geo": [s2]}, ["geo"])
    assert rows[0]["variant"] == "none" and rows[0]["geo"] is False and rows[0]["seeds"] == 2
    m, sd = rows[0]["Average"]
    assert m == pytest.approx(75.0) and sd == pytest.approx(35.3553, rel=1e-4)
    assert rows[1]["Occlusion"] == (100.0, 0.0)
    md = tables.to_markdown(rows, ["variant", "geo", "Occlusion", "Average"])
    assert "| none | – | 75.0 ± 35.4 | 75.0 ± 35.4 |" in md and "| geo | ✓ | 100.0 | 100.0 |" in md
    csv = tables.to_csv(rows, ["variant", "Average"])
    assert csv.splitlines()[1] == "none,75.0000"
