"""Shared CLI plumbing: the rich consoles and the error boundary.

Every command body runs inside :func:`errors_to_exit`: a :class:`CharsimError` or
``ValueError`` becomes a one-line ``error: ...`` on stderr and exit code 2; the traceback
is shown only with ``charsim --debug``.
"""

from __future__ import annotations

import functools
import logging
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
        except (CharsimError, ValueError) as exc:
            if _state["debug"]:
                raise
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise fail(msg) from None

    return wrapper  # type: ignore[return-value]
