"""Shared CLI plumbing: user errors become one line on stderr and exit code 2 (``--debug`` shows the traceback)."""

from __future__ import annotations

import functools
import sys

import typer

state = {"debug": False}


def guarded(verb: str):
    """Decorator: run a command body; bad input (ValueError, missing file) exits 2 with one line."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except (ValueError, FileNotFoundError, KeyError) as e:
                if state["debug"]:
                    raise
                msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
                print(f"mg {verb}: error: {msg}", file=sys.stderr)
                raise typer.Exit(2) from None

        return inner

    return wrap
