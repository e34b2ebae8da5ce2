"""``mg render`` on a tiny trained checkpoint: per-keyframe images with the documented layout, finite PSNR that the printed table,
psnr.json, psnr.csv and the pictures themselves agree on; clear errors for a bad view index and a missing episode."""

from __future__ import annotations

import csv
import json
import math
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from mgwarp.config import load_experiment
from mgwarp.data.fixture import write_fixture_demos
from mgwarp.runs import create_run_dir
from tiny import TINY_MODEL

SIZE, VIEWS = 16, 3
TINY = TINY_MODEL + [
    f"data.image_size={SIZE}",
    f"data.supervision_views={VIEWS}",
    "data.train_episodes=1",
    "train.workers=0",
    "train.batch_size=2",
    "train.steps=2",
    "train.checkpoint_every=1",
    "tasks=[open_drawer]",
    "eval.max_steps=4",
]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from mgwarp.training.trainer import Trainer

    root = tmp_path_factory.mktemp("render")
    (episode,) = write_fixture_demos(root / "data", ["open_drawer"], episodes=1, image_size=SIZE, views=VIEWS)
    exp = load_experiment("quick", TINY + [f"data.root={root / 'data'}", f"run_root={root / 'runs'}"])
    run = create_run_dir(exp, ["test"])
    assert Trainer(exp, run).run()["status"] == "finished"
    return run, episode


def _panel(img: np.ndarray, row: int, col: int, k: int) -> np.ndarray:
    """Panel (row, col) of a keyframe image, downsampled back to SIZE (the layout: 16 px header, 150 px labels, 4 px gaps)."""
    y, x = 16 + row * (SIZE * k + 4), 150 + col * (SIZE * k + 4)
    return img[y : y + SIZE * k : k, x : x + SIZE * k : k]


def test_render_writes_images_with_finite_psnr(trained):
    from PIL import Image

    from mgwarp.cli.app import app
    from mgwarp.data.episode import read_episode
    from mgwarp.evaluation.episode_renders import psnr, render_episode

    run, episode = trained
    r = CliRunner().invoke(app, ["render", str(run), "--episode", str(episode), "--views", "0,2", "--ckpt", "best"])
    assert r.exit_code == 0, r.output + r.stderr
    out = run / "render" / episode.stem
    table = json.loads((out / "psnr.json").read_text())
    assert table["views"] == [0, 2] and table["checkpoint_step"] == 2 and str(out) in r.output
    # the fixture has keyframes at frames 5 and 11 and views at every frame: transitions 0 -> 5 and 5 -> 10
    assert [(k["obs_frame"], k["next_frame"]) for k in table["keyframes"]] == [(0, 5), (5, 10)]

    printed = {}
    for line in r.output.splitlines():
        m = re.match(r"\W*(\d+)\s*\W\s*(\d+)->(\d+)\s*\W\s*(\d+)\s*\W\s*(-?[\d.]+)\s*\W\s*(-?[\d.]+)", line)
        if m:
            printed[(int(m[1]), int(m[4]))] = (m[5], m[6])
    assert len(printed) == 4, r.output
    with open(out / "psnr.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    ep = read_episode(episode)
    k = 128 // SIZE
    for rec in table["keyframes"]:
        img = np.asarray(Image.open(out / rec["image"]).convert("RGB"))
        assert img.shape == (16 + 2 * SIZE * k + 4, 150 + 5 * SIZE * k + 4 * 4, 3)
        for row, v in enumerate(table["views"]):
            p = rec["psnr"][str(v)]
            assert all(math.isfinite(p[x]) and 0 < p[x] < 100 for x in ("current", "future")), p
            assert printed[(rec["keyframe"], v)] == (f"{p['current']:.2f}", f"{p['future']:.2f}")
            (c,) = [x for x in rows if int(x["keyframe"]) == rec["keyframe"] and int(x["view"]) == v]
            assert float(c["psnr_current_db"]) == p["current"] and float(c["psnr_future_db"]) == p["future"]
            # the picture: ground truth panels are the recorded views; the render panels give the reported PSNR
            gt_cur, gt_next = ep.view_rgb[rec["obs_frame"], v], ep.view_rgb[rec["next_frame"], v]
            assert np.array_equal(_panel(img, row, 0, k), gt_cur) and np.array_equal(_panel(img, row, 2, k), gt_next)
            assert abs(psnr(_panel(img, row, 1, k) / 255.0, gt_cur / 255.0) - p["current"]) < 0.05
            assert abs(psnr(_panel(img, row, 3, k) / 255.0, gt_next / 255.0) - p["future"]) < 0.05
            assert _panel(img, row, 4, k).max() > 0  # the semantic false colour covers something
    sheet = Image.open(out / "contact_sheet.png")
    assert sheet.height > 2 * (2 * SIZE * k) and sheet.width == 150 + 5 * SIZE * k + 16

    # deterministic: the library call into another directory gives the same numbers
    again = render_episode(run, episode, "last", [0, 2], out_dir=run / "again")
    assert [x["psnr"] for x in again["keyframes"]] == [x["psnr"] for x in table["keyframes"]]


def test_render_cli_errors(trained):
    from mgwarp.cli.app import app

    run, episode = trained
    r = CliRunner().invoke(app, ["render", str(run), "--episode", str(episode), "--views", f"0,{VIEWS}"])
    assert r.exit_code == 2 and "--views" in r.stderr and "out of range" in r.stderr, r.stderr
    r = CliRunner().invoke(app, ["render", str(run), "--episode", str(episode), "--views", "a"])
    assert r.exit_code == 2 and "--views" in r.stderr, r.stderr
    r = CliRunner().invoke(app, ["render", str(run), "--episode", str(run / "nope.h5")])
    assert r.exit_code == 2 and "--episode" in r.stderr and "not found" in r.stderr, r.stderr
    r = CliRunner().invoke(app, ["render", str(run), "--episode", str(episode), "--ckpt", "7"])
    assert r.exit_code == 2 and "checkpoint not found" in r.stderr, r.stderr
