"""``mg``: one verb per job. Each verb's options are documented in ``mg VERB --help``."""

from __future__ import annotations

import typer

from . import _common, demos, evaluate, info, replay, train, view

app = typer.Typer(
    name="mg",
    help="mgwarp: ManiGaussian on Warp and Newton. generate-demos -> train -> eval, driven by one YAML experiment file.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root(
    debug: bool = typer.Option(
        False, "--debug", help="Show full tracebacks instead of one-line errors (and Warp's messages, as --verbose)."
    ),
    verbose: bool = typer.Option(False, "--verbose", help="Show Warp's start banner and kernel-module loads (quiet by default)."),
):
    _common.set_verbosity(debug, verbose)


for module in (info, demos, train, evaluate, replay, view):
    module.register(app)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
