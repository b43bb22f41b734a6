"""The ``charsim`` command: Typer app assembling the sub-commands."""

from __future__ import annotations

import typer

from charsim import __version__
from charsim.cli.common import set_debug

app = typer.Typer(
    name="charsim",
    help="SUMO roundabout co-simulation that reads drivers' characters.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts carry units in [brackets]
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"charsim {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks and debug logs."),
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version."
    ),
) -> None:
    set_debug(debug)


def _mount() -> None:
    from charsim.cli import data, evaluate, infer, net, run, serve, train

    app.add_typer(net.app, name="net", help="Build and check SUMO networks.")
    app.add_typer(train.app, name="train", help="Train models: the universal policy and the IIN.")
    app.add_typer(data.app, name="data", help="Generate trajectory datasets.")
    app.add_typer(evaluate.app, name="eval", help="Evaluate: the policy and IIN bars, the paper reproduction, density sweeps.")
    run.register(app)
    infer.register(app)
    serve.register(app)


_mount()


def main() -> None:
    app()
