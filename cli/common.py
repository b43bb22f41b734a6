"""Shared CLI plumbing: the rich consoles, the error boundary and signal handling.

Every command body runs inside :func:`errors_to_exit`:

- a :class:`CharsimError` or ``ValueError`` becomes a one-line ``error: ...`` on stderr and
  exit code 2; an ``OSError`` (a full disk, a read-only place) likewise, naming the path and
  the OS reason; the traceback is shown only with ``charsim --debug``;
- SIGINT (Ctrl-C) and SIGTERM raise :class:`KeyboardInterrupt` (SIGTERM: its subclass
  :class:`Terminated`) in the command, whatever disposition the process inherited, so
  every ``finally`` runs (SUMO and workers stopped, staging removed); the command ends
  with one line saying what was kept and exit code 130 (SIGINT) or 143 (SIGTERM).
"""

from __future__ import annotations

import functools
import itertools
import logging
import os
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from types import FrameType
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.text import Text

from charsim.errors import CharsimError, OutputInUse

PIPED_WIDTH = 160
"""Columns of the tables printed into a pipe or a log file (no terminal, no ``COLUMNS``):
rich would assume 80 and cut the cells of a wide table ("0.9…")."""


def _console(stderr: bool = False) -> Console:
    c = Console(stderr=stderr)
    if not c.is_terminal and not os.environ.get("COLUMNS"):
        c.width = PIPED_WIDTH
    return c


console = _console()
err_console = _console(stderr=True)

F = TypeVar("F", bound=Callable[..., Any])

_state: dict[str, Any] = {"debug": False, "signal": None, "kept": None}

#: What a command keeps when interrupted, unless it says otherwise (see :func:`on_interrupt`).
NOTHING_KEPT = "nothing was written"


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that the same cleanup and checkpointing run."""


def set_debug(flag: bool) -> None:
    _state["debug"] = flag
    logging.basicConfig(level=logging.DEBUG if flag else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


def end_live_line() -> None:
    """After a rich ``Live`` display: off a terminal (a log, a pipe) its last frame has no
    newline (rich adds one on a terminal only), and the next line would be glued to it."""
    if not console.is_terminal:
        console.line()


def warn(message: str) -> None:
    """A ``warning: ...`` line on stderr (the command goes on)."""
    err_console.print(Text.assemble(("warning:", "yellow"), " ", message), highlight=False,
                      soft_wrap=True)


def fail(message: str) -> typer.Exit:
    """Print ``error: message`` on stderr and return the exit (code 2) to raise.

    ``message`` is plain text: brackets in paths, keys and hints (``pip install
    'charsim[ray]'``) are printed as they are, never read as rich markup.
    """
    err_console.print(Text.assemble(("error:", "bold red"), " ", str(message)),
                      highlight=False, soft_wrap=True)
    return typer.Exit(code=2)


def os_error_message(exc: OSError) -> str:
    """One line for an ``OSError``: the path(s) and the OS reason."""
    reason = exc.strerror or (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    if exc.filename is not None:
        where = f"'{exc.filename}'"
        if exc.filename2 is not None:
            where += f" -> '{exc.filename2}'"
        return f"{where}: {reason}"
    return reason


def _signal_name(signum: int | None) -> str:
    try:
        return signal.Signals(signum).name if signum is not None else "SIGINT"
    except ValueError:
        return f"signal {signum}"


def _on_signal(signum: int, frame: FrameType | None) -> None:
    _state["signal"] = signum
    if signum == signal.SIGTERM:
        raise Terminated()
    raise KeyboardInterrupt()


@contextmanager
def interruptible() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`KeyboardInterrupt` while the block runs.

    Installed explicitly: a process started as a background job of a non-interactive
    shell inherits SIG_IGN for SIGINT, and Python then never raises KeyboardInterrupt, so
    Ctrl-C (or ``kill -INT``) would be silently ignored. SIGTERM's default would end the
    process without running any ``finally`` (SUMO children, staging directories left).
    The previous handlers are restored afterwards. Outside the main thread (a command
    invoked from a worker thread) nothing is changed.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _state["signal"] = None
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in old:
        signal.signal(s, _on_signal)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


def interrupt_code() -> int:
    """Exit code after an interrupt: 128 + the signal (130 for SIGINT, 143 for SIGTERM)."""
    return 128 + int(_state["signal"] or signal.SIGINT)


def interrupt_signal_name() -> str:
    """``"SIGINT"`` or ``"SIGTERM"``: the signal that interrupted the command."""
    return _signal_name(_state["signal"])


def on_interrupt(kept: str) -> None:
    """Say what an interrupt at this point keeps (printed in the command's last line)."""
    _state["kept"] = kept


def interrupted(kept: str | None = None) -> typer.Exit:
    """Print ``interrupted (SIGNAL): <what was kept>`` on stderr; return the exit to raise."""
    what = kept or _state["kept"] or NOTHING_KEPT
    err_console.print(Text.assemble((f"interrupted ({interrupt_signal_name()}):", "bold yellow"),
                                    " ", what), highlight=False, soft_wrap=True)
    return typer.Exit(code=interrupt_code())


def errors_to_exit(fn: F) -> F:
    """Decorator: the command's error boundary (see the module docstring)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        _state["kept"] = None
        with interruptible():
            try:
                return fn(*args, **kwargs)
            except (CharsimError, ValueError) as exc:
                if _state["debug"]:
                    raise
                text = str(exc).strip()
                raise fail(text.splitlines()[0] if text else type(exc).__name__) from None
            except OSError as exc:
                if _state["debug"]:
                    raise
                raise fail(os_error_message(exc)) from None
            except KeyboardInterrupt:
                if _state["debug"]:
                    raise
                raise interrupted() from None

    return wrapper  # type: ignore[return-value]


def default_out_dir(prefix: str = "") -> Path:
    """``runs/<prefix><YYYYmmdd-HHMMSS>``: the output of a command given no ``--out``; with
    ``-2``, ``-3``, ... when another run of the same second has that name."""
    return next_free_dir(Path("runs") / datetime.now().strftime(f"{prefix}%Y%m%d-%H%M%S"))


def next_free_dir(base: Path) -> Path:
    """``base``, or ``base-2``, ``base-3``, ...: the first that neither exists nor is being
    written as ``<name>.partial``."""
    for i in itertools.count(1):
        p = base if i == 1 else base.with_name(f"{base.name}-{i}")
        if not p.exists() and not p.with_name(p.name + ".partial").exists():
            return p
    raise AssertionError("unreachable")  # pragma: no cover


def record_to_free(session: Any, out_dir: Path, given: bool, overwrite: bool) -> Path:
    """``session.record_to(out_dir)``; a default ``out_dir`` (``given`` False) that another
    run started in the same second took meanwhile becomes the next free name."""
    while True:
        try:
            session.record_to(out_dir, overwrite=overwrite)
            return out_dir
        except OutputInUse:
            if given:
                raise
            out_dir = next_free_dir(out_dir)
