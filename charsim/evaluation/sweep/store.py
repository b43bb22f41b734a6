"""The sweep directory: its layout, one sweep at a time (a lock), resuming what is done."""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from charsim import io
from charsim.errors import ConfigError

__all__ = [
    "CELLS_DIR", "FORMAT", "LOCK_FILE", "OWNED", "QUANTILE_COLUMNS", "RESULT_COLUMNS", "SPEC_FILE",
    "WALL_COLUMNS", "check_out", "clean_stale", "clear_but_lock", "finished_cells", "locked",
    "sha256",
]

FORMAT = "charsim-density-sweep/1"
"""Identifier of the sweep directory layout, stored in ``sweep.json``."""
SPEC_FILE = "sweep.json"
CELLS_DIR = "cells"
LOCK_FILE = ".sweep.lock"
OWNED = (SPEC_FILE, CELLS_DIR, LOCK_FILE, "results.parquet", "results.csv", "quantiles.parquet",
         "quantiles.csv", "vehicles.parquet", "SUMMARY.md", "accuracy_vs_density.png",
         "traffic_vs_density.png")
"""Every name the sweep writes in its directory."""
WALL_COLUMNS = ("wall_time_s",)
"""Columns that measure the machine, not the simulation (differ between reruns)."""

RESULT_COLUMNS = (
    "cell_id", "density", "noise", "seed", "net", "steps", "sim_time_s", "warmup_s",
    "inserted", "inserted_controlled", "arrived", "arrived_controlled",
    "throughput_veh_h", "mean_speed_mps", "mean_speed_controlled_mps", "mean_time_gap_s",
    "collisions", "collisions_controlled", "teleports", "teleports_controlled",
    "vehicles_scored", "finished_scored", "accuracy_mean", "accuracy_std", "prior_accuracy_mean",
    "mse", "prior_mse", "mse_ratio", "sigma_mae", "mean_steps_observed", "wall_time_s",
)
"""Columns of ``results.parquet`` (units: density [veh/h per entry], noise [normalised
units], times [s], speeds [m/s], throughput [veh/h], counts [veh], accuracy/mse [-])."""

QUANTILE_COLUMNS = (
    "cell_id", "density", "noise", "seed", "net", "component", "name", "quantile",
    "c_low", "c_high", "vehicles", "mean_speed_mps", "mean_time_gap_s", "accel_std_mps2",
    "accuracy_mean",
)
"""Columns of ``quantiles.parquet``: one row per cell, character component and bin."""


def sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def check_out(out: Path, record: dict[str, Any], overwrite: bool) -> bool:
    """Can ``out`` take this sweep? Returns True when it holds the same sweep (resume).

    Raises:
        ConfigError: ``out`` is a file, a non-empty non-sweep directory, or holds another
            sweep (without ``overwrite``).
    """
    if out.exists() and not out.is_dir():
        raise ConfigError(f"output path '{out}' exists and is not a directory")
    io._check_parent(out, create=False, probe=True)
    if not out.exists() or not any(out.iterdir()):
        return False
    spec_file = out / SPEC_FILE
    if not spec_file.is_file():
        if overwrite:
            return False
        raise ConfigError(f"output directory '{out}' is not empty and holds no {SPEC_FILE}; "
                          "choose another --out or pass --overwrite")
    try:
        old = json.loads(spec_file.read_text())
    except (OSError, json.JSONDecodeError):
        old = {}
    same = all(old.get(k) == record[k] for k in ("format", "spec", "scenario", "models", "cells"))
    if same and not overwrite:
        return True
    if not overwrite:
        diff = [k for k in ("spec", "scenario", "models") if old.get(k) != record[k]]
        what = ", ".join(diff) or "format"
        raise ConfigError(f"output directory '{out}' holds a different sweep ({what} differ); "
                          "rerun with the same spec, choose another --out or pass --overwrite")
    return False


@contextlib.contextmanager
def locked(out: Path) -> Iterator[None]:
    """One sweep per directory at a time (the OS drops the lock if the process dies).

    The lock file is removed when the sweep ends, however it ends: a finished sweep
    directory holds only its results.
    """
    path = out / LOCK_FILE
    f = open(path, "a")  # noqa: SIM115 - held for the whole sweep
    try:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            # the holder before us may have removed the file between our open and flock:
            # then another sweep can lock a new file at that path, so this lock is void
            if os.fstat(f.fileno()).st_ino != os.stat(path).st_ino:
                raise OSError("lock file replaced")
        except OSError:
            raise ConfigError(f"another sweep is running in '{out}'; wait for it or "
                              "choose another --out") from None
        try:
            yield
        finally:
            path.unlink(missing_ok=True)  # while still holding the lock
    finally:
        f.close()


def finished_cells(out: str | Path) -> set[str]:
    """Ids of the cells with a complete result file in ``out``."""
    d = Path(out) / CELLS_DIR
    if not d.is_dir():
        return set()
    return {p.stem for p in d.glob("*.json") if not p.name.startswith(".")}


def clean_stale(out: Path) -> None:
    """Remove the temporary files a killed run left in ``out`` and ``out/cells``."""
    for stale in (out / CELLS_DIR).glob(".*"):  # temp files of cells
        stale.unlink(missing_ok=True)
    for stale in out.glob(".*"):  # temp files of combined tables
        if stale.is_file() and stale.name != LOCK_FILE and stale.name[1:].startswith(OWNED):
            stale.unlink(missing_ok=True)


def clear_but_lock(out: Path) -> None:
    """Empty ``out`` except for the lock file (``overwrite``)."""
    for p in out.iterdir():
        if p.name == LOCK_FILE:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()

