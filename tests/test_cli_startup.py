"""The first seconds of ``mg``: a bad experiment is one line and exit 2 before Warp, Newton or torch is imported; Warp
starts without its banner unless --verbose (or --debug) asks for it. Subprocesses: sys.modules and stdout are the process's."""

import os
import subprocess
import sys

import pytest

HEAVY = ("warp", "newton", "torch")

# Runs the app in-process, then reports which heavy modules the failed command had imported.
PROBE = """
import sys
from mgwarp.cli.app import app
try:
    app(sys.argv[1:])
except SystemExit as e:
    code = e.code
print("imported:", ",".join(m for m in {heavy!r} if m in sys.modules), "exit:", code)
"""


def _python(code: str, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "MGWARP_WARP_VERBOSE"}
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, timeout=120)


@pytest.mark.parametrize("args", [["BAD"], ["quick", "train.steps=-1"], ["quick", "optim.lrr=1"]])
def test_bad_config_is_one_line_before_heavy_imports(tmp_path, args):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nbogus_key: 1\n")
    args = [str(bad) if a == "BAD" else a for a in args]
    r = _python(PROBE.format(heavy=HEAVY), "train", *args)
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("mg train: error: "), r.stderr
    assert r.stdout == "imported:  exit: 2\n", r.stdout  # nothing else on stdout (no Warp banner), none of warp/newton/torch


def test_ablate_bad_config_is_one_line_before_heavy_imports(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nbogus_key: 1\n")
    r = _python(PROBE.format(heavy=HEAVY), "ablate", "--config", str(bad), "--losses", "geo")
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("mg ablate: error: "), r.stderr
    assert r.stdout == "imported:  exit: 2\n", r.stdout


def test_mg_train_bad_config_prints_one_line_and_exits_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nbogus_key: 1\n")
    r = subprocess.run([sys.executable, "-m", "mgwarp.cli", "train", str(bad)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stdout == "" and r.stderr.count("\n") == 1 and "unknown key 'bogus_key'" in r.stderr, (r.stdout, r.stderr)


# The root flags set the environment (before the verb fails on a missing directory); then Warp starts in the same process.
START = """
import sys
from mgwarp.cli import _common
from mgwarp.cli.app import app
try:
    app(sys.argv[1:] + ["check-demos", "/nonexistent/mgwarp-startup-test"])
except (SystemExit, FileNotFoundError):  # --debug re-raises the error itself
    pass
_common.start_warp()
"""


@pytest.mark.parametrize("flags,banner", [([], False), (["--verbose"], True), (["--debug"], True)])
def test_warp_banner_only_when_verbose(flags, banner):
    r = _python(START, *flags)
    assert r.returncode == 0, r.stderr
    assert ("Warp " in r.stdout and " initialized:" in r.stdout) == banner, r.stdout
