"""Plumbing shared by the model cards of shipped models (policy, IIN)."""

from __future__ import annotations

import platform
import sys
from collections.abc import Callable
from pathlib import Path

from charsim.errors import ModelError


def num(x: float | None, spec: str) -> str:
    """``x`` formatted with ``spec``; ``null`` in the evaluation's JSON (a measure that could
    not be taken: too few trajectories) reads "n/a"."""
    return "n/a" if x is None else format(x, spec)


def cpu_name() -> str:
    """The machine's CPU model, for a card's wall-time figures."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def ship_main(ship_fn: Callable[[str, str, str], Path], module: str) -> None:  # pragma: no cover
    """``python -m MODULE RUN_DIR DEST_DIR 'COMMAND'``: ship with a card, exit 2 on bad input."""
    if len(sys.argv) != 4:
        sys.stderr.write(f"usage: python -m {module} RUN_DIR DEST_DIR 'COMMAND'\n")
        sys.exit(2)
    try:
        ship_fn(sys.argv[1], sys.argv[2], sys.argv[3])
    except ModelError as exc:
        sys.stderr.write(f"error: {exc}\n")
        sys.exit(2)


