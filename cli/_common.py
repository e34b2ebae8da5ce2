"""Shared CLI plumbing: user errors become one line on stderr and exit code 2 (``--debug`` shows the traceback)."""

from __future__ import annotations

import functools
import sys

import typer

state = {"debug": False}


class StageNotBuilt(Exception):
    """A verb whose stage does not exist yet."""


def not_built(verb: str, stage: str, issue: int):
    raise StageNotBuilt(f"mg {verb}: the {stage} stage is not built yet (issue #{issue}); nothing was run")


def guarded(verb: str):
    """Decorator: run a command body; bad input (ValueError, missing file) or a missing stage exits 2 with one line."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except StageNotBuilt as e:
                if state["debug"]:
                    raise
                print(str(e), file=sys.stderr)
                raise typer.Exit(2) from None
            except (ValueError, FileNotFoundError, KeyError) as e:
                if state["debug"]:
                    raise
                msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
                print(f"mg {verb}: error: {msg}", file=sys.stderr)
                raise typer.Exit(2) from None

        return inner

    return wrap
