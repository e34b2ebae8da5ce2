"""Shared CLI plumbing: user errors become one line on stderr and exit code 2 (``--debug`` shows the traceback)."""

from __future__ import annotations

import functools
import sys

import typer

state = {"debug": False}

# Verbs that run Warp: Warp starts quietly in them (its "no CUDA driver" warning is mg info's to report).
WARP_VERBS = {"generate-demos", "train", "eval", "ablate", "render", "quickstart"}


def guarded(verb: str):
    """Decorator: run a command body; bad input (ValueError, missing file, permission) exits 2 with one line."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            try:
                if verb in WARP_VERBS:
                    from mgwarp.procs import init_warp_quietly

                    init_warp_quietly()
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

    display_type_rich._mgwarp = True
    TyperOption.display_type_rich = display_type_rich


_no_bool_placeholder()
