"""Where the cells run: local processes or Ray tasks (both through :mod:`charsim.parallel`)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

from charsim import parallel
from charsim.errors import ConfigError
from charsim.evaluation.sweep.cells import Cell, run_cell
from charsim.registry import Registry

__all__ = ["BACKENDS", "Execute", "OnResult"]

OnResult = Callable[[dict[str, Any]], None]
Execute = Callable[[list[Cell], OnResult], None]
BACKENDS: Registry[Callable[..., contextlib.AbstractContextManager[Execute]]] = Registry(
    "sweep backend")
"""Sweep backends by name: ``backend(workers, address)`` is a context manager yielding
``execute(cells, on_result)``, which calls ``on_result(run_cell(cell))`` for every cell as
it finishes (in any order)."""


@BACKENDS.register("local")
@contextlib.contextmanager
def local(workers: int, address: str | None = None) -> Iterator[Execute]:
    """Local processes: ``workers`` spawned processes (``1``: this process)."""
    if address is not None:
        raise ConfigError(f"address {address!r} is only used by the ray backend; "
                          "pass backend 'ray' or drop the address")

    def run(cells: list[Cell], on_result: OnResult) -> None:
        n = workers if len(cells) > 1 else 1
        with contextlib.closing(parallel.imap(run_cell, cells, min(n, len(cells)))) as results:
            for _, res in results:
                on_result(res)

    yield run


@BACKENDS.register("ray")
@contextlib.contextmanager
def ray_backend(workers: int, address: str | None = None) -> Iterator[Execute]:
    """Ray tasks: on the cluster at ``address``, or a local instance with ``workers`` CPUs.

    A local instance listens on loopback only and is shut down at the end; an instance
    that was already running (or a cluster) is left as it was.
    """
    with parallel.ray_session(workers, address) as ray:

        def run(cells: list[Cell], on_result: OnResult) -> None:
            with contextlib.closing(parallel.ray_imap(ray, run_cell, cells)) as results:
                for res in results:
                    on_result(res)

        yield run
