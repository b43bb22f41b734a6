"""Trajectories in the INTERACTION dataset's CSV layout: read and checked, or written from a run.

One row per track and frame (0.1 s apart): ``track_id, frame_id, timestamp_ms, agent_type,
x, y, vx, vy, psi_rad, length, width`` (:data:`charsim.schema.INTERACTION_COLUMNS`): the
vehicle's centre ``x``, ``y`` [m], velocity ``vx``, ``vy`` [m/s], heading ``psi_rad``
[rad, 0 = +x (east), counter-clockwise], ``length``, ``width`` [m]. SUMO reports the front
bumper and a heading in degrees clockwise from north; the conversions live here.

SUMO-free (pandas and numpy only): :mod:`charsim.replay` places the tracks in SUMO.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from charsim import schema
from charsim.errors import ConfigError
from charsim.io import not_there

FRAME_MS = 100
"""[ms] between frames: the 0.1 s cadence the IIN was trained at."""

_NUMERIC = ("track_id", "frame_id", "timestamp_ms", "x", "y", "vx", "vy", "psi_rad", "length",
            "width")


def psi_from_angle(angle_deg: np.ndarray) -> np.ndarray:
    """SUMO's angle [deg, 0 = north, clockwise] -> heading [rad, 0 = east, counter-clockwise,
    in (-pi, pi]]."""
    psi = np.radians(90.0 - np.asarray(angle_deg, dtype=float))
    return np.pi - np.mod(np.pi - psi, 2.0 * np.pi)


def angle_from_psi(psi_rad: np.ndarray) -> np.ndarray:
    """Heading [rad] -> SUMO's angle [deg, 0 = north, clockwise, in [0, 360)]."""
    return np.mod(90.0 - np.degrees(np.asarray(psi_rad, dtype=float)), 360.0)


def front_of(x: np.ndarray, y: np.ndarray, psi: np.ndarray,
             length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The front bumper (what SUMO places) of vehicles centred at (x, y) [m]."""
    half = 0.5 * np.asarray(length, dtype=float)
    return x + half * np.cos(psi), y + half * np.sin(psi)


def export_run(run_dir: str | Path) -> pd.DataFrame:
    """A run's observed vehicles (``tracks.parquet``, every kind) in the INTERACTION layout.

    ``track_id`` numbers the vehicles 1, 2, ... in the order they were first observed (ties:
    the order of the run's rows), ``frame_id`` is the run's step + 1, ``timestamp_ms`` its
    time, ``agent_type`` is ``car``.

    Raises:
        ConfigError: ``run_dir`` is not a run directory or holds no ``tracks.parquet``.
    """
    run = Path(run_dir)
    if not run.is_dir():
        raise ConfigError(f"run directory '{run}' does not exist")
    path = run / "tracks.parquet"
    if not path.is_file():
        raise ConfigError(f"'{run}' has no tracks.parquet: it is not a run directory, or its run "
                          "was made with --no-record or by a charsim older than the tracks table")
    tr = pd.read_parquet(path)
    missing = [c for c in schema.TRACK_COLUMNS if c not in tr.columns]
    if missing:
        raise ConfigError(f"'{path}' lacks the columns {', '.join(missing)}")
    tr = tr.sort_values("step", kind="stable").reset_index(drop=True)
    first = tr.drop_duplicates("vehicle_id")["vehicle_id"].tolist()
    ids = {v: i + 1 for i, v in enumerate(first)}
    psi = psi_from_angle(tr["angle"].to_numpy())
    length = tr["length"].to_numpy(dtype=float)
    half = 0.5 * length
    out = pd.DataFrame({
        "track_id": tr["vehicle_id"].map(ids).astype(np.int64),
        "frame_id": tr["step"].astype(np.int64) + 1,
        "timestamp_ms": np.rint(tr["time"].to_numpy(dtype=float) * 1000.0).astype(np.int64),
        "agent_type": "car",
        "x": tr["x"].to_numpy(dtype=float) - half * np.cos(psi),
        "y": tr["y"].to_numpy(dtype=float) - half * np.sin(psi),
        "vx": tr["speed"].to_numpy(dtype=float) * np.cos(psi),
        "vy": tr["speed"].to_numpy(dtype=float) * np.sin(psi),
        "psi_rad": psi,
        "length": length,
        "width": tr["width"].to_numpy(dtype=float),
    })
    return out.sort_values(["track_id", "frame_id"], kind="stable").reset_index(drop=True)


def write_csv(df: pd.DataFrame, out: str | Path, overwrite: bool = False) -> Path:
    """Write tracks as INTERACTION CSV atomically (full float precision)."""
    from charsim.io import atomic_path, check_out_file

    out = Path(out)
    check_out_file(out, overwrite, suffix=".csv")
    with atomic_path(out) as tmp:
        df.to_csv(tmp, index=False, columns=list(schema.INTERACTION_COLUMNS))
    return out


def read_tracks(path: str | Path) -> pd.DataFrame:
    """Read and check an INTERACTION CSV file.

    Checked: every column of :data:`~charsim.schema.INTERACTION_COLUMNS`; numbers where
    numbers belong, finite, ``length``/``width`` > 0; per track, frames in increasing
    order in the file, no frame twice or skipped, ``timestamp_ms`` 100 ms apart.

    Raises:
        ConfigError: the first problem, naming the track and frame (or the columns).
    """
    p = Path(path)
    why = not_there(p)
    if why:
        raise ConfigError(f"tracks file '{p}' {why}; give an INTERACTION-format .csv")
    try:
        df = pd.read_csv(p, dtype={"agent_type": str})
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise ConfigError(f"tracks file '{p}' is not a CSV file: {_first_line(exc)}") from None
    missing = [c for c in schema.INTERACTION_COLUMNS if c not in df.columns]
    if missing:
        raise ConfigError(f"tracks file '{p}' lacks the column(s) {', '.join(missing)}; the "
                          f"INTERACTION layout is {', '.join(schema.INTERACTION_COLUMNS)}")
    if df.empty:
        raise ConfigError(f"tracks file '{p}' has no rows")
    for c in _NUMERIC:
        num = pd.to_numeric(df[c], errors="coerce")
        bad = ~np.isfinite(num.to_numpy(dtype=float))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ConfigError(f"tracks file '{p}': track {df['track_id'].iloc[i]} frame "
                              f"{df['frame_id'].iloc[i]} (line {i + 2}): {c}="
                              f"{_shown(df[c].iloc[i])} is not a finite number")
        df[c] = num
    for c in ("track_id", "frame_id", "timestamp_ms"):
        frac = df[c].to_numpy(dtype=float) % 1 != 0
        if frac.any():
            i = int(np.flatnonzero(frac)[0])
            raise ConfigError(f"tracks file '{p}': track {df['track_id'].iloc[i]} frame "
                              f"{df['frame_id'].iloc[i]}: {c}={df[c].iloc[i]} is not a whole number")
        df[c] = df[c].astype(np.int64)
    for c in ("length", "width"):
        bad = df[c].to_numpy() <= 0
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ConfigError(f"tracks file '{p}': track {df['track_id'].iloc[i]} frame "
                              f"{df['frame_id'].iloc[i]}: {c}={df[c].iloc[i]:g} must be > 0 [m]")
    for tid, g in df.groupby("track_id", sort=False):
        f = g["frame_id"].to_numpy()
        t = g["timestamp_ms"].to_numpy()
        step = np.diff(f)
        if (step <= 0).any():
            k = int(np.flatnonzero(step <= 0)[0])
            what = "appears twice" if step[k] == 0 else f"comes after frame {f[k]}"
            raise ConfigError(f"tracks file '{p}': track {tid} frame {f[k + 1]} {what}; each "
                              "track's frames must be sorted by frame_id, each frame once")
        if (step > 1).any():
            k = int(np.flatnonzero(step > 1)[0])
            raise ConfigError(f"tracks file '{p}': track {tid} skips from frame {f[k]} to "
                              f"{f[k + 1]}; a track needs every frame from its first to its last")
        dt = np.diff(t)
        if (dt != FRAME_MS).any():
            k = int(np.flatnonzero(dt != FRAME_MS)[0])
            raise ConfigError(f"tracks file '{p}': track {tid} frame {f[k + 1]} is {dt[k]} ms "
                              f"after frame {f[k]}; replay needs frames {FRAME_MS} ms apart "
                              "(the 0.1 s the IIN was trained at)")
    # one clock for all tracks: frame_id -> timestamp must agree across tracks
    per_frame = df.groupby("frame_id")["timestamp_ms"].nunique()
    if (per_frame > 1).any():
        fr = int(per_frame.index[per_frame > 1][0])
        tids = df.loc[df.frame_id == fr, "track_id"].unique()[:2]
        raise ConfigError(f"tracks file '{p}': frame {fr} has different timestamp_ms in tracks "
                          f"{tids[0]} and {tids[1]}")
    return df


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _shown(v: object) -> str:
    """A CSV cell as the file has it: 'abc' quoted, a number (numpy's too) as a number."""
    if isinstance(v, (int, float, np.integer, np.floating)):
        return str(float(v)) if isinstance(v, (float, np.floating)) else str(int(v))
    return repr(v)
