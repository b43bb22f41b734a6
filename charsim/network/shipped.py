"""The files shipped in ``charsim.sumo_nets`` (the default network, vehicle types)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from importlib.resources import as_file, files
from pathlib import Path

from charsim.errors import NetworkError

__all__ = ["DEFAULT_NET", "default_net", "shipped_file"]

#: File name of the shipped default network inside ``charsim.sumo_nets``.
DEFAULT_NET = "roundabout.net.xml"


@contextmanager
def _shipped(name: str) -> Iterator[Path]:
    res = files("charsim.sumo_nets").joinpath(name)
    if not res.is_file():
        raise NetworkError(f"shipped file {name!r} not found in charsim.sumo_nets")
    with as_file(res) as p:
        yield Path(p)


_keep: ExitStack = ExitStack()  # holds extracted copies (zip installs) for the process


def shipped_file(name: str) -> Path:
    """Real filesystem path of a file shipped in ``charsim.sumo_nets`` (e.g. ``vtypes.add.xml``).

    For a zipped install the file is extracted once and kept for the process' lifetime.

    Raises:
        NetworkError: no such shipped file.
    """
    return _keep.enter_context(_shipped(name))


def default_net() -> Path:
    """Path of the shipped default roundabout network (``roundabout.net.xml``)."""
    return shipped_file(DEFAULT_NET)

