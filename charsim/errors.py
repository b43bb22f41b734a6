"""Errors for people: every user-facing failure names the bad value and what is valid.

The CLI turns any :class:`CharsimError` (and ``ValueError``) into a one-line message
and exit code 2. ``assert`` is reserved for internal invariants.
"""

from __future__ import annotations


class CharsimError(Exception):
    """Base class of all errors caused by user input or the user's files."""


class ConfigError(CharsimError, ValueError):
    """A scenario/config value is invalid (unknown key, out-of-range number, bad YAML)."""


class OutputError(ConfigError):
    """An output location cannot be created or written (missing parent, not a directory,
    read-only, full disk), or exists where the command must not replace it."""


class OutputInUse(OutputError):
    """Another live process is writing that output (its ``.partial`` directory)."""


class NetworkError(CharsimError):
    """A SUMO network file is missing, unreadable, not a SUMO net, or unusable."""


class ModelError(CharsimError):
    """A model file is missing, corrupt, or was trained for other spaces."""


class SimulationError(CharsimError):
    """SUMO refused to start or failed while running."""


class SimulationLost(SimulationError):
    """The connection to SUMO broke mid-run (the SUMO process died or closed the socket)."""


class RegistryError(CharsimError, KeyError):
    """An unknown name was asked of a registry."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""
