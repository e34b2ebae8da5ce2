"""Result tables: per-task rates, the six categories, Table 2 variants and mean ± std over seeds."""

import pytest

from mgwarp.evaluation import tables


def recs(task, succ, fail):
    return [{"task": task, "success": True}] * succ + [{"task": task, "success": False}] * fail


def test_categories_are_the_supplementary_s():
    """The six groups as the supplementary lists them (Planning, Long, Tools, Motion, Screw, Occlusion), in the tables' order."""
    paper = {
        "Planning": {"meat_off_grill", "push_buttons"},
        "Long": {"put_in_drawer", "stack_blocks"},
        "Tools": {"slide_block", "drag_stick", "sweep_to_dustpan"},
        "Motion": {"turn_tap"},
        "Screw": {"close_jar"},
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


def test_counts_and_wilson_intervals_in_every_row():
    """Each task, category and the Average carries successes/episodes and its Wilson 95 % interval, in the summary, the
    markdown, the CSV and the text lines (the issue's example: turn_tap 23/30 76.7 % [59.1, 88.2])."""
    r = recs("turn_tap", 23, 7) + recs("slide_block", 10, 20) + recs("drag_stick", 20, 10)
    s = tables.summarize(r)
    st = s["stats"]
    assert st["tasks"]["turn_tap"] == pytest.approx(
        {"successes": 23, "episodes": 30, "rate": 76.6667, "lo": 59.0717, "hi": 88.2076}, rel=1e-4
    )
    tools = st["categories"]["Tools"]  # two tasks of 30: the pooled 30/60
    assert (tools["successes"], tools["episodes"], tools["method"]) == (30, 60, "pooled") and tools["rate"] == pytest.approx(50.0)
    assert st["average"]["successes"] == 53 and st["average"]["episodes"] == 90 and s["successes"] == 53
    assert st["average"]["rate"] == pytest.approx(s["average"])
    lines = tables.text_lines(s)
    assert lines[0].split() == ["turn_tap", "23/30", "76.7", "%", "[59.1,", "88.2]"]
    assert lines[-1].startswith("Average") and "53/90" in lines[-1]
    md = tables.summary_markdown(s)
    assert "| turn_tap | 23/30 | 76.7 | [59.1, 88.2] |" in md and "| [Tools] | 30/60 | 50.0 |" in md
    assert "| Average | 53/90 | 58.9 |" in md and "Wilson 95 %" in md
    rows, cols = tables.summary_rows(s)
    csv_lines = tables.to_csv(rows, cols).splitlines()
    assert csv_lines[0] == "name,successes,episodes,success %,lo %,hi %,interval"
    assert csv_lines[1] == "turn_tap,23,30,76.6667,59.0717,88.2076,wilson"


def test_unequal_episode_counts_use_the_stratified_average():
    s = tables.summarize(recs("slide_block", 10, 0) + recs("drag_stick", 3, 17))
    tools = s["stats"]["categories"]["Tools"]
    assert tools["method"] == "stratified" and tools["rate"] == pytest.approx(57.5) == s["categories"]["Tools"]
    assert (tools["successes"], tools["episodes"]) == (13, 30)
    assert tables.interval(tools).endswith("]*")  # marked: see the footnote


def test_read_summary_recovers_counts_of_an_older_summary(tmp_path):
    import json

    r = recs("open_drawer", 3, 1)
    old = tables.summarize(r)
    for k in ("stats", "successes", "interval"):
        old.pop(k)
    (tmp_path / "summary.json").write_text(json.dumps(old))
    (tmp_path / "episodes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in r))
    s = tables.read_summary(tmp_path)
    assert s["stats"]["tasks"]["open_drawer"]["successes"] == 3 and s["tasks"] == old["tasks"]
    (tmp_path / "episodes.jsonl").unlink()
    with pytest.raises(FileNotFoundError, match="no episode counts"):
        tables.read_summary(tmp_path)
    with pytest.raises(FileNotFoundError, match="no summary.json"):
        tables.read_summary(tmp_path / "nothing")


def test_table2_pools_the_counts_over_seeds():
    s1 = tables.summarize(recs("open_drawer", 2, 2))
    s2 = tables.summarize(recs("open_drawer", 4, 0))
    rows = tables.table2({"none": [s1, s2]}, ["geo"])
    p = rows[0]["pooled"]["Average"]
    assert (p["successes"], p["episodes"], p["method"]) == (6, 8, "pooled")
    assert (p["lo"], p["hi"]) == pytest.approx((40.927543031016883, 92.85207872478909), rel=1e-12)  # Wilson 6/8 (SciPy)
    assert rows[0]["pooled"]["Occlusion"]["successes"] == 6 and "pooled" not in rows[1]  # geo: no seeds evaluated
    md = tables.to_markdown(tables.table2_pooled_rows(rows), ["variant", "Occlusion", "Average"])
    assert "| none | 6/8  75.0 % [40.9, 92.9] | 6/8  75.0 % [40.9, 92.9] |" in md
    csv = tables.table2_csv(rows, ["geo"]).splitlines()
    head = csv[0].split(",")
    none = dict(zip(head, csv[1].split(",")))
    assert none["Average"] == "75.0000" and none["Average std"] == "35.3553" and none["Average successes"] == "6"
    assert none["Average episodes"] == "8" and none["Average lo %"] == "40.9275" and none["seeds"] == "2"
