"""Atomic file output: nothing half-written on disk, ever.

Files are written to a temporary name in the target directory and renamed into
place; a run directory is assembled under a temporary name and renamed at the end.

Temporary names are hidden and carry the writer's pid: ``.<name>.charsim-<pid>.<random>``.
A process killed outright (SIGKILL, a power cut) leaves them behind; the next command
that writes the same output removes those of writers that are gone
(:func:`clean_staging`, called by every check and writer below), as git removes a
stale temporary object and leaves a live ``index.lock`` alone.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pandas as pd

from charsim.errors import OutputError

log = logging.getLogger(__name__)

_STAGING = re.compile(r"^\.(?P<name>.+)\.charsim-(?P<pid>\d+)\.")
"""A temporary name of this module: ``.<name>.charsim-<pid>.<random>[suffix]``."""


def staging_prefix(name: str) -> str:
    """The prefix of this process's temporary names for output ``name``."""
    return f".{name}.charsim-{os.getpid()}."


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def clean_staging(directory: str | Path, name: str | None = None) -> list[Path]:
    """Remove the temporary files and directories that killed writers left in ``directory``.

    Only names of this module's form (see the module docstring) whose pid is not a live
    process are removed (a reused pid keeps them, the safe way round); with ``name``, only
    those of output ``name``. Nothing else is touched. Errors are logged, not raised.

    Returns:
        What was removed.
    """
    directory = Path(directory)
    try:
        entries = list(directory.iterdir())
    except OSError:
        return []
    removed = []
    for p in entries:
        m = _STAGING.match(p.name)
        if m is None or (name is not None and m["name"] != name):
            continue
        pid = int(m["pid"])
        if pid == os.getpid() or _pid_alive(pid):
            continue
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
        except OSError as exc:
            log.warning("cannot remove '%s', left by a killed run: %s", p, exc.strerror or exc)
            continue
        log.info("removed '%s', left by a killed run (pid %d)", p, pid)
        removed.append(p)
    return removed


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _publish_mode(path: Path, directory: bool = False) -> None:
    """mkstemp/mkdtemp create private (0600/0700) entries; give them the usual mode."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


def _probe(directory: Path) -> None:
    """Write and remove a small hidden file in ``directory``.

    The only reliable test that output can land there: ``os.access`` says yes to root on
    ``/proc`` and on a full disk, and knows nothing of read-only mounts or quotas.

    Raises:
        OutputError: the file cannot be created or written (with the OS reason).
    """
    clean_staging(directory, "probe")
    try:
        fd, name = tempfile.mkstemp(prefix=staging_prefix("probe"), dir=directory)
    except OSError as exc:
        raise OutputError(f"cannot write into '{directory}': {exc.strerror or exc}") from None
    try:
        os.write(fd, b"\0" * _PROBE_BYTES)
    except OSError as exc:
        raise OutputError(f"cannot write into '{directory}': {exc.strerror or exc}") from None
    finally:
        os.close(fd)
        os.unlink(name)


#: Bytes the probe writes [B]: one page, so a full disk shows before the work starts.
_PROBE_BYTES = 4096


def _check_parent(path: Path, create: bool = True, probe: bool = False) -> None:
    """Check (and with ``create`` make) the parent directory of an output path.

    With ``probe`` the nearest existing ancestor is really written to (see :func:`_probe`).
    """
    parent = path.parent if str(path.parent) else Path(".")
    probe_dir = parent
    while not probe_dir.exists() and probe_dir != probe_dir.parent:  # the nearest existing ancestor decides
        probe_dir = probe_dir.parent
    if not probe_dir.is_dir():
        raise OutputError(f"output path '{path}': '{probe_dir}' is not a directory")
    if not os.access(probe_dir, os.W_OK):
        raise OutputError(f"output directory '{probe_dir}' is not writable")
    if probe:
        _probe(probe_dir)
    if create:
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"cannot create output directory '{parent}': {exc.strerror}") from None


def check_out_file(out: str | Path, overwrite: bool = False, suffix: str | None = None) -> Path:
    """Fail early (before any work) if ``out`` cannot become a new output file.

    Writes nothing that stays: the check creates and removes one small file beside ``out``.

    Args:
        out: the file a command will write (atomically, at its end).
        overwrite: an existing file may be replaced.
        suffix: required file name ending (e.g. ``".parquet"``), or ``None``.

    Raises:
        OutputError: ``out`` is a directory, exists (without ``overwrite``), has the wrong
            suffix, or its directory cannot be created or written.
    """
    out = Path(out)
    if out.is_dir():
        raise OutputError(f"output '{out}' is a directory; give a file path")
    if suffix is not None and not out.name.endswith(suffix):
        raise OutputError(f"output '{out}' must end in {suffix}")
    if out.exists() and not overwrite:
        raise OutputError(f"output '{out}' already exists; choose another --out or pass --overwrite")
    _check_parent(out, create=False, probe=True)
    clean_staging(out.parent if str(out.parent) else Path("."), out.name)
    return out


@contextmanager
def atomic_path(path: str | Path, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` on success."""
    path = Path(path)
    _check_parent(path)
    clean_staging(path.parent, path.name)
    fd, tmp = tempfile.mkstemp(prefix=staging_prefix(path.name), suffix=suffix or ".tmp",
                               dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        _publish_mode(tmp_path)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextmanager
def interrupts_held() -> Iterator[None]:
    """SIGINT and SIGTERM wait until the block is done, then arrive as they would have.

    For writes that an exception must not cut: torch's zip writer, interrupted by
    ``KeyboardInterrupt`` mid-file, raised a ``RuntimeError`` of its own on the way out
    (``unexpected pos``) in place of the interrupt. Outside the main thread nothing is
    changed (signals reach only the main thread anyway)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in old:
        signal.signal(s, lambda signum, _frame: came.append(signum))
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
        for signum in dict.fromkeys(came):  # each once, in order
            h = old[signum]
            if callable(h):
                h(signum, None)  # e.g. KeyboardInterrupt, or the CLI's own handler
            elif h == signal.SIG_DFL:
                os.kill(os.getpid(), signum)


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
        OutputError: ``out`` exists and is not an empty directory (unless ``overwrite``
            and it is a directory), or its parent cannot be created or written (probed by
            writing, so a read-only place or a full disk fails here, not after the work).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"output path '{out}' exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise OutputError(f"output directory '{out}' already exists and is not empty; "
                          "choose another --out or pass --overwrite")
    _check_parent(out, create=False, probe=True)
    clean_staging(out.parent if str(out.parent) else Path("."), out.name)
    if out.is_dir():
        clean_staging(out)  # a run's own files, written atomically inside it
    return out


def ensure_dir(path: str | Path) -> Path:
    """Create directory ``path`` (and its parents) with the usual mode.

    Raises:
        OutputError: it cannot be created (naming the path and the reason).
    """
    path = Path(path)
    _check_parent(path)
    try:
        path.mkdir(exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create directory '{path}': {exc.strerror}") from None
    return path


def replace_dir(src: str | Path, out: str | Path, overwrite: bool = False) -> Path:
    """Move the finished directory ``src`` to ``out``; an existing ``out`` is replaced only
    with ``overwrite`` (and only after the move succeeded)."""
    src, out = Path(src), Path(out)
    check_out_dir(out, overwrite)
    _publish_mode(src, directory=True)
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=staging_prefix(out.name) + "old.", dir=out.parent))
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
        OutputError: ``out`` exists and is not an empty directory (and not ``overwrite``).
    """
    out = check_out_dir(out, overwrite)
    _check_parent(out)
    tmp = Path(tempfile.mkdtemp(prefix=staging_prefix(out.name), dir=out.parent))
    try:
        yield tmp
        replace_dir(tmp, out, overwrite)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def not_there(path: str | Path, kind: str = "file") -> str | None:
    """Why ``path`` is no existing ``kind`` (``file`` or ``directory``), for an input's
    error message: ``"does not exist"``, ``"is a directory"``, ``"is not a directory"``;
    ``None`` when it is one."""
    p = Path(path)
    if kind == "directory":
        return None if p.is_dir() else "is not a directory" if p.exists() else "does not exist"
    return None if p.is_file() else "is a directory" if p.is_dir() else (
        "is not a regular file" if p.exists() else "does not exist")
