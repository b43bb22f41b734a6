"""Helpers for tests that run ``charsim`` as a real process and send it signals.

A child started from a background job of a non-interactive shell (``make test &``, CI
runners) inherits SIG_IGN for SIGINT; Python then never raises KeyboardInterrupt and a
test that sends SIGINT waits for nothing. :func:`spawn` gives every child the default
dispositions, so a test measures the program, not the shell it was started from.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from charsim import spaces


def default_signals() -> None:
    """``preexec_fn``: SIGINT and SIGTERM back to their defaults in the child."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def ignore_sigint() -> None:
    """``preexec_fn``: what a background job of a non-interactive shell hands down."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


SPAWNED: list[subprocess.Popen[bytes]] = []
"""Every :func:`spawn`-ed process; ``tests/conftest.py`` kills the ones still running after
each test (a failed assertion must not leave a million-step run behind, as it did)."""


def spawn(args: Sequence[str], preexec: Callable[[], None] = default_signals,
          cwd: Path | None = None, new_session: bool = False) -> subprocess.Popen[bytes]:
    """``python -m charsim ARGS`` with unbuffered output and default signal dispositions;
    with ``new_session`` in a session of its own (its pid is the session id: every process
    it starts can be found with :func:`session_pids`)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    proc = subprocess.Popen([sys.executable, "-m", "charsim", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env, cwd=cwd, preexec_fn=preexec,
                            start_new_session=new_session)
    SPAWNED.append(proc)
    return proc


def kill_spawned() -> None:
    """SIGKILL what :func:`spawn` started and is still running (its SUMO ends with it: its
    connection closes, or its start watcher kills it)."""
    while SPAWNED:
        proc = SPAWNED.pop()
        if proc.poll() is None:
            proc.kill()
            try:
                proc.communicate(timeout=30)
            except (subprocess.TimeoutExpired, ValueError, OSError):
                pass


def finish(proc: subprocess.Popen[bytes], timeout: float = 90.0) -> tuple[int, str, str]:
    """Wait for ``proc``; (exit code, stdout, stderr). Kills it (and fails) on timeout."""
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"process did not exit within {timeout} s:\n"
                             f"{out.decode()[-1500:]}\n{err.decode()[-1500:]}") from None
    return proc.returncode, out.decode(), err.decode()


def proc_stats() -> list[tuple[int, list[str]]]:
    """(pid, the /proc/PID/stat fields after the command name) of every process: state,
    ppid, pgrp, session, ... (the name may hold spaces: split after its ')')."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        out.append((int(d.name), stat[stat.rindex(")") + 2:].split()))
    return out


def children(pid: int) -> list[int]:
    """Live (non-zombie) child processes of ``pid``, from /proc."""
    return [p for p, f in proc_stats() if int(f[1]) == pid and f[0] != "Z"]


def sumo_children(pid: int) -> list[int]:
    """The live ``sumo`` children of ``pid`` (while it connects, SUMO's start watcher, a
    shell, is a child too)."""
    out = []
    for p in children(pid):
        try:
            if Path(f"/proc/{p}/comm").read_text().startswith("sumo"):
                out.append(p)
        except OSError:
            continue
    return out


def session_pids(sid: int) -> set[int]:
    """Pids of the live (not zombie) processes in session ``sid``."""
    return {p for p, f in proc_stats() if f[0] != "Z" and int(f[3]) == sid}


def alive(pid: int) -> bool:
    """Is ``pid`` a running (non-zombie) process?"""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2:].split()[0] != "Z"


def sumo_on(port: int) -> list[int]:
    """Pids of live ``sumo`` processes started with ``--remote-port PORT`` (any parent)."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z" and b"--remote-port" in argv and str(port).encode() in argv \
                and Path(argv[0].decode(errors="replace")).name.startswith("sumo"):
            found.append(int(d.name))
    return found


def wait_for(pred: Callable[[], object], timeout: float, what: str,
             proc: subprocess.Popen[bytes] | None = None) -> object:
    """Poll ``pred`` until it is truthy; fail naming ``what`` (and ``proc``'s output)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        if proc is not None and proc.poll() is not None:
            code, out, err = finish(proc)
            raise AssertionError(f"process ended (exit {code}) before {what}:\n{out[-1500:]}\n{err[-1500:]}")
        time.sleep(0.1)
    if proc is not None:
        proc.kill()
        proc.communicate()
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def pairs_frame(n_traj: int = 30, length: int = 40, seed: int = 0) -> pd.DataFrame:
    """A small dataset with the ``charsim data generate`` pair/character columns in which
    obs_0 carries c_mu_1 (enough for an IIN to learn something in seconds)."""
    rng = np.random.default_rng(seed)
    rows = n_traj * length
    mu = rng.uniform(0.0, 1.0, size=(n_traj, 3))
    sg = rng.uniform(0.02, 0.2, size=(n_traj, 3))
    d: dict[str, np.ndarray] = {
        "traj_id": np.repeat(np.arange(n_traj, dtype=np.int64), length),
        "step": np.tile(np.arange(length, dtype=np.int64), n_traj),
        "vehicle_id": np.repeat(np.asarray([f"veh{t}" for t in range(n_traj)]), length),
    }
    for j in range(3):
        d[f"c_mu_{j + 1}"] = np.repeat(mu[:, j], length)
    for j in range(3):
        d[f"c_sigma_{j + 1}"] = np.repeat(sg[:, j], length)
    obs = rng.normal(size=(rows, spaces.OBS_DIM)).astype(np.float32)
    obs[:, 0] = d["c_mu_1"]
    for j in range(spaces.OBS_DIM):
        d[f"obs_{j}"] = obs[:, j]
    act = rng.normal(size=(rows, spaces.ACTION_DIM)).astype(np.float32)
    for j in range(spaces.ACTION_DIM):
        d[f"act_{j}"] = act[:, j]
    return pd.DataFrame(d)


def kill_when(proc: subprocess.Popen[bytes], pred: Callable[[], object], timeout: float,
              what: str) -> None:
    """SIGKILL ``proc`` the moment ``pred`` holds (polled every millisecond), as a power
    cut or the OOM killer would; fail if ``proc`` ends first or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while not pred():
        if proc.poll() is not None:
            code, out, err = finish(proc)
            raise AssertionError(f"process ended (exit {code}) before {what}:\n{out[-1500:]}\n{err[-1500:]}")
        if time.monotonic() > deadline:
            proc.kill()
            proc.communicate()
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.001)
    proc.kill()
    proc.communicate()


def reaped(sid: int, timeout: float = 15.0) -> set[int]:
    """Wait until session ``sid`` has no live process; what is still left after ``timeout``
    (then killed, so that a failing test leaves nothing either)."""
    deadline = time.monotonic() + timeout
    left = session_pids(sid)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = session_pids(sid)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    return left
