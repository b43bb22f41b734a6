"""The ``charsim`` command: Typer app assembling the sub-commands."""

from __future__ import annotations

import sys
from typing import Any

import typer
from typer.core import TyperGroup

from charsim import __version__
from charsim.cli.common import fail, interrupted, set_debug

# Click's exception classes, wherever this typer takes click from (the click package, or
# its own vendored copy since typer 0.2x): both are bases of typer.BadParameter.
_UsageError: type[Exception] = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "UsageError")
_ClickException: type[Exception] = next(
    c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


class CharsimGroup(TyperGroup):
    """The root command: usage errors become the one ``error:`` line every other error is.

    Click prints a usage block, a "Try --help" line and a boxed message for a bad option
    value or an unknown option; charsim prints ``error: <what is wrong> (see '<command>
    --help')`` on stderr and exits 2, like for every other bad input.
    """

    def main(self, args: Any = None, prog_name: str | None = None, complete_var: str | None = None,
             standalone_mode: bool = True, **extra: Any) -> Any:
        if not standalone_mode:  # a caller that handles click's exceptions itself
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except _UsageError as exc:
            if type(exc).__name__ == "NoArgsIsHelpError":  # bare 'charsim' / 'charsim net': help
                exc.show()  # type: ignore[attr-defined]
                sys.exit(getattr(exc, "exit_code", 2))
            ctx = getattr(exc, "ctx", None)
            where = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
            fail(f"{_usage_message(exc)}{where}")
            sys.exit(2)
        except _ClickException as exc:  # e.g. a file option that does not exist
            fail(exc.format_message())  # type: ignore[attr-defined]
            sys.exit(getattr(exc, "exit_code", 1))
        except typer.Abort:  # Ctrl-C outside a command body (while importing, parsing)
            interrupted()
            sys.exit(130)
        sys.exit(rv if isinstance(rv, int) else 0)


def _usage_message(exc: Exception) -> str:
    """Click's message, with the offending value when click left it out (typer's coercion
    of ``--density lots`` says only "Input should be a valid number")."""
    msg: str = exc.format_message()  # type: ignore[attr-defined]
    errors = getattr(exc.__cause__, "errors", None)  # the pydantic error typer converted
    if callable(errors):
        try:
            value = errors()[0].get("input")
        except (IndexError, TypeError, AttributeError):
            value = None
        if isinstance(value, str) and repr(value) not in msg:
            head, sep, tail = msg.partition(": ")
            msg = f"{head} {value!r}{sep}{tail}" if sep else f"{msg} ({value!r})"
    return msg


app = typer.Typer(
    cls=CharsimGroup,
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
    from charsim.cli import attach, data, evaluate, infer, net, run, serve, tracks, train

    app.add_typer(net.app, name="net", help="Build and check SUMO networks.")
    app.add_typer(train.app, name="train", help="Train models: the universal policy and the IIN.")
    app.add_typer(data.app, name="data", help="Generate trajectory datasets.")
    app.add_typer(evaluate.app, name="eval", help="Evaluate: the policy and IIN bars, the paper reproduction, density sweeps.")
    run.register(app)
    attach.register(app)
    tracks.register(app)
    infer.register(app)
    serve.register(app)


_mount()


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:  # a signal between start-up and the first command's handlers
        interrupted()
        sys.exit(130)
