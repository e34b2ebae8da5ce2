"""Shared CLI plumbing: user errors become one line on stderr and exit code 2 (``--debug`` shows the traceback); Warp's
start, quiet unless ``--verbose`` or ``--debug``."""

from __future__ import annotations

import functools
import os
import sys

import typer

state = {"debug": False, "verbose": False}

# Verbs that run Warp and start it before their body. train, generate-demos and quickstart are not here: they call
# start_warp() themselves once the experiment is loaded, so a bad config is one line before Warp or torch is imported.
WARP_VERBS = {"eval", "render"}  # train, generate-demos, quickstart and ablate start it after loading the experiment


def set_verbosity(debug: bool, verbose: bool) -> None:
    """Record the global flags. Either one lets Warp print its start banner and module loads: the environment variable
    carries that to kernels/_bridge.py, mgwarp.procs and every worker process (they inherit the environment)."""
    state["debug"], state["verbose"] = debug, verbose
    if debug or verbose:
        os.environ["MGWARP_WARP_VERBOSE"] = "1"


def start_warp() -> bool:
    """Start Warp (quietly: its "no CUDA driver" warning is mg info's to report). Returns whether it sees a CUDA device."""
    from mgwarp.procs import init_warp_quietly

    return init_warp_quietly()


def guarded(verb: str):
    """Decorator: run a command body; bad input (ValueError, missing file, permission) exits 2 with one line."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            try:
                if verb in WARP_VERBS:
                    start_warp()
                return fn(*args, **kwargs)
            except (ValueError, FileNotFoundError, KeyError, PermissionError) as e:
                if state["debug"]:
                    raise
                msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
                print(f"mg {verb}: error: {' '.join(str(msg).splitlines())}", file=sys.stderr)
                raise typer.Exit(2) from None

        return inner

    return wrap


def _no_bool_placeholder() -> None:
    """typer >= 0.2x shows ``<bool>`` in --help for on/off flags, which take no value: show nothing there instead."""
    try:
        from typer.core import TyperOption
    except ImportError:
        return
    original = getattr(TyperOption, "display_type_rich", None)
    if original is None or getattr(original, "_mgwarp", False):
        return

    def display_type_rich(self, ctx):
        if getattr(self, "is_flag", False) and self.metavar is None:
            return None
        return original(self, ctx)

    display_type_rich._mgwarp = True  # type: ignore[attr-defined]  # marks the patch as applied
    TyperOption.display_type_rich = display_type_rich


_no_bool_placeholder()
