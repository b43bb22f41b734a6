"""Locate the SUMO installation without the user exporting anything.

``SUMO_HOME`` is taken from the environment when set, otherwise from the installed
``eclipse-sumo`` wheel (``sumo.SUMO_HOME``). Importing this module never imports libsumo.
"""

from __future__ import annotations

import os
import shutil
from functools import lru_cache
from pathlib import Path

from charsim.errors import SimulationError


@lru_cache(maxsize=1)
def sumo_home() -> Path:
    """Return SUMO_HOME, setting ``os.environ["SUMO_HOME"]`` when it was unset.

    Raises:
        SimulationError: no SUMO installation can be found.
    """
    env = os.environ.get("SUMO_HOME")
    # libsumo sets SUMO_HOME to the data-only 'sumo-data' wheel when unset; a home
    # without bin/sumo is only trusted when no eclipse-sumo wheel is installed.
    if env and (Path(env) / "bin").is_dir():
        return Path(env)
    try:
        import sumo  # eclipse-sumo wheel: only paths, no simulation code

        home = Path(sumo.SUMO_HOME)
    except (ImportError, AttributeError):
        if env and Path(env).is_dir():
            return Path(env)
        raise SimulationError(
            "SUMO not found: SUMO_HOME is unset and the 'eclipse-sumo' package is not "
            "installed; run 'make install' or 'pip install eclipse-sumo==1.28.*'"
        ) from None
    os.environ["SUMO_HOME"] = str(home)
    return home


def sumo_binary(name: str) -> str:
    """Absolute path of a SUMO tool (``sumo``, ``sumo-gui``, ``netconvert``...)."""
    cand = sumo_home() / "bin" / name
    if cand.is_file():
        return str(cand)
    found = shutil.which(name)
    if found:
        return found
    raise SimulationError(f"SUMO program {name!r} not found in {sumo_home() / 'bin'} or on PATH")


def check_sumo_file_name(path: Path | str, what: str) -> None:
    """Refuse a file SUMO cannot be given by name: it splits a file option at commas
    (``-n a,b.net.xml`` is the two files ``a`` and ``b.net.xml``) and has no escape.

    Raises:
        ConfigError: the path has a comma.
    """
    if "," in str(path):
        from charsim.errors import ConfigError

        raise ConfigError(f"{what} '{path}' has a comma in its path, and SUMO reads a comma as "
                          "the separator of a file list; rename it (or its folder), or use a "
                          "link without one")
