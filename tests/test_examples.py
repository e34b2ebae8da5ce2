"""examples/: each script runs as a new user would run it (``python examples/NAME.py``, a subprocess from the repository
root) and exits 0, and what it prints and writes is checked: a rendered PNG that shows the blobs, an expert episode's
success flag and step count, two finite losses of a ten-step training run. The Newton episode and the training run are
slow-tier tests (tests/conftest.py), minutes each on 2 busy cores; the splatting one is fast."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def run_example(name: str, *args: str, timeout: float = 900) -> str:
    """Run examples/<name>.py with ``args``; its stdout (the test fails on a non-zero exit, showing stderr's tail)."""
    p = subprocess.run(
        [sys.executable, str(ROOT / "examples" / f"{name}.py"), *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )
    assert p.returncode == 0, f"{name}.py exited {p.returncode}\nstdout:\n{p.stdout[-3000:]}\nstderr:\n{p.stderr[-3000:]}"
    return p.stdout


def line_value(out: str, label: str) -> str:
    """The rest of the line ``<label>: ...`` of an example's output."""
    m = re.search(rf"^{re.escape(label)}: (.+)$", out, re.MULTILINE)
    assert m, f"no '{label}:' line in:\n{out}"
    return m.group(1).strip()


def test_splat_scene_renders_the_blobs(tmp_path):
    from PIL import Image

    out = run_example("splat_scene", "--out", str(tmp_path / "splat"), "--size", "64")
    png = Path(line_value(out, "rgb"))
    assert png.parent == tmp_path / "splat" and png.is_file() and Path(line_value(out, "depth")).is_file()
    img = np.asarray(Image.open(png).convert("RGB"), dtype=np.float64) / 255.0
    assert img.shape == (64, 64, 3) and img.std() > 0.05  # not uniform
    bg = np.all(np.abs(img - 0.1) < 0.02, -1)  # the grey background
    assert 0.02 < 1.0 - bg.mean() < 0.6, 1.0 - bg.mean()  # the blobs cover some of the image, not all of it
    dominant = np.argmax(img[~bg], -1)
    for c in range(3):  # a red, a green and a blue blob
        assert (dominant == c).sum() >= 10, c
    assert "rgb mean" in out


@pytest.mark.slow
def test_step_task_runs_the_expert_to_success(tmp_path):
    out = run_example("step_task", "--out", str(tmp_path / "task"))
    success, steps = line_value(out, "success"), line_value(out, "steps")
    assert success in ("True", "False") and int(steps) > 0
    assert success == "True"  # slide_block variation 0 seed 21: a case the expert solves (tests/test_tasks.py)
    assert len(re.findall(r"^step \d+: .* -> ok ", out, re.MULTILINE)) == int(steps)
    assert (tmp_path / "task" / "slide_block.png").stat().st_size > 0


@pytest.mark.slow
def test_train_ten_steps_logs_finite_losses(tmp_path):
    out = run_example("train_ten_steps", "--out", str(tmp_path / "train"))
    rows = {}
    for which in ("first", "last"):
        m = re.search(rf"^{which} log row: step (\d+) loss (\S+) ", out, re.MULTILINE)
        assert m, out
        rows[which] = (int(m.group(1)), float(m.group(2)))
    assert rows["first"][0] == 1 and rows["last"][0] == 10
    assert all(math.isfinite(loss) and loss > 0 for _, loss in rows.values()), rows
    assert line_value(out, "status") == "finished after 10 steps"
    run = Path(line_value(out, "run directory"))
    assert (
        run.is_relative_to(tmp_path) and (run / "metrics.csv").is_file() and (run / "checkpoints" / "last.safetensors").is_file()
    )
