"""Atomic file output: nothing half-written on disk, ever.

Files are written to a temporary name in the target directory and renamed into
place; a run directory is assembled under a temporary name and renamed at the end.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pandas as pd

from charsim.errors import ConfigError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _publish_mode(path: Path, directory: bool = False) -> None:
    """mkstemp/mkdtemp create private (0600/0700) entries; give them the usual mode."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


def _check_parent(path: Path, create: bool = True) -> None:
    """Check (and with ``create`` make) the parent directory of an output path."""
    parent = path.parent if str(path.parent) else Path(".")
    probe = parent
    while not probe.exists():  # the nearest existing ancestor decides
        probe = probe.parent
    if not probe.is_dir():
        raise ConfigError(f"output path '{path}': '{probe}' is not a directory")
    if not os.access(probe, os.W_OK):
        raise ConfigError(f"output directory '{probe}' is not writable")
    if create:
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create output directory '{parent}': {exc.strerror}") from None


@contextmanager
def atomic_path(path: str | Path, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` on success."""
    path = Path(path)
    _check_parent(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or ".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        _publish_mode(tmp_path)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text(path: str | Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json(path: str | Path, obj: Any) -> Path:
    return write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def write_parquet(path: str | Path, df: pd.DataFrame) -> Path:
    with atomic_path(path, suffix=".parquet") as tmp:
        df.to_parquet(tmp, index=False)
    return Path(path)


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def check_out_dir(out: str | Path, overwrite: bool = False) -> Path:
    """Fail early if ``out`` cannot become a fresh run directory.

    Raises:
        ConfigError: ``out`` exists and is not an empty directory (unless ``overwrite``
            and it is a directory), or its parent is unusable.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"output path '{out}' exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"output directory '{out}' already exists and is not empty; "
                          "choose another --out or pass --overwrite")
    _check_parent(out, create=False)
    return out


def ensure_dir(path: str | Path) -> Path:
    """Create directory ``path`` (and its parents) with the usual mode.

    Raises:
        ConfigError: it cannot be created (naming the path and the reason).
    """
    path = Path(path)
    _check_parent(path)
    try:
        path.mkdir(exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create directory '{path}': {exc.strerror}") from None
    return path


def replace_dir(src: str | Path, out: str | Path, overwrite: bool = False) -> Path:
    """Move the finished directory ``src`` to ``out``; an existing ``out`` is replaced only
    with ``overwrite`` (and only after the move succeeded)."""
    src, out = Path(src), Path(out)
    check_out_dir(out, overwrite)
    _publish_mode(src, directory=True)
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
        os.replace(out, old / out.name)
    os.replace(src, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return out


@contextmanager
def staged_dir(out: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Build a directory under a temporary name and move it to ``out`` when done.

    With ``overwrite`` an existing ``out`` is replaced only once the new one is complete.

    Raises:
        ConfigError: ``out`` exists and is not an empty directory (and not ``overwrite``).
    """
    out = check_out_dir(out, overwrite)
    _check_parent(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        replace_dir(tmp, out, overwrite)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
