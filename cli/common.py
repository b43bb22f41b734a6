"""Shared CLI plumbing: the rich consoles and the error boundary.

Every command body runs inside :func:`errors_to_exit`: a :class:`CharsimError` or
``ValueError`` becomes a one-line ``error: ...`` on stderr and exit code 2; the traceback
is shown only with ``charsim --debug``.
"""

from __future__ import annotations

import functools
import logging
import signal
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console

from charsim.errors import CharsimError

console = Console()
err_console = Console(stderr=True)

F = TypeVar("F", bound=Callable[..., Any])

_state = {"debug": False}


def set_debug(flag: bool) -> None:
    _state["debug"] = flag
    logging.basicConfig(level=logging.DEBUG if flag else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is (like Ctrl-C's KeyboardInterrupt)."""


class Interrupted(Exception):
    """A command stopped by Ctrl-C or SIGTERM after keeping what it could; the message says
    what was kept. Exit code 130 (SIGINT) or 143 (SIGTERM)."""


_signal_state = {"last": signal.SIGINT}


def _on_sigterm(signum: int, frame: Any) -> None:
    _signal_state["last"] = signal.SIGTERM
    raise Terminated()


def install_signal_handlers() -> None:
    """SIGTERM raises :class:`Terminated` (a KeyboardInterrupt) so every command's cleanup
    runs as on Ctrl-C."""
    signal.signal(signal.SIGTERM, _on_sigterm)


def fail(message: str) -> typer.Exit:
    """Print ``error: message`` on stderr and return the exit (code 2) to raise."""
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    return typer.Exit(code=2)


def errors_to_exit(fn: F) -> F:
    """Decorator: turn user errors raised by the library into exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except Interrupted as exc:
            code = 143 if _signal_state["last"] == signal.SIGTERM else 130
            err_console.print(f"interrupted: {exc}", highlight=False, soft_wrap=True, markup=False)
            raise typer.Exit(code=code) from None
        except (CharsimError, ValueError) as exc:
            if _state["debug"]:
                raise
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise fail(msg) from None

    return wrapper  # type: ignore[return-value]
