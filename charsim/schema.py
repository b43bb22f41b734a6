"""What charsim's tables contain: every column of datasets, run directories and estimates.

The one place that names columns; every module that writes or reads a table builds the
names here. Character components are numbered from 1 (``c_mu_1`` = speed), features from 0
(``obs_0`` = :data:`charsim.spaces.OBS_NAMES` [0]). SUMO-free (names and pyarrow types).

Tables (see also ``docs/formats.md``):

- **steps** (``steps.parquet`` of a run; one row per controlled vehicle and step):
  :func:`step_columns`.
- **dataset** (``charsim data generate``): :func:`dataset_schema` — the step columns plus
  ``traj_id``, ``episode``, ``density``, ``mode`` and ``outcome``, with metadata
  (:func:`read_metadata`).
- **estimates** (``estimates.parquet`` of a run): ``step``, ``time``, ``vehicle_id``,
  ``kind``, :func:`mu_hat_cols`, :func:`sigma_hat_cols`; ``charsim infer``'s: ``traj_id``,
  ``vehicle_id``, ``step``, then the same estimate columns.
- **tracks** (``tracks.parquet`` of a run; one row per observed vehicle and step, every
  kind): :data:`TRACK_COLUMNS`; ``charsim export --format interaction`` reads it.
- **vehicles** (``vehicles.parquet``): :data:`VEHICLE_COLUMNS`, the true character
  (:func:`mu_cols`, :func:`sigma_cols`) of controlled vehicles and, with inference, the
  final estimate and ``steps_observed`` of every observed vehicle, ``accuracy`` and
  ``prior_accuracy`` of controlled ones.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa

from charsim import spaces
from charsim.errors import ConfigError

N_CHAR = 3
"""Components of the character (speed, safety, comfort); ScenarioConfig enforces it."""

DATASET_FORMAT = "charsim-trajectories/1"
"""Identifier of the dataset schema, stored in its metadata."""

METADATA_KEY = b"charsim"
"""Key of the dataset metadata (a JSON object) in the parquet schema metadata."""

OUTCOMES = ("arrived", "collision", "teleport", "unfinished")
"""A controlled vehicle's final outcome in a dataset or run."""

RAW_COLUMNS = ("speed", "accel", "lane", "gap_leader", "time_gap_leader", "in_ring")
"""Unnormalised quantities recorded beside the observation (units in :func:`dataset_schema`)."""

KEY_COLUMNS = ("step", "time", "vehicle_id")
"""The key of a per-step row: step index, simulation time at its start [s], SUMO id."""

TRACK_COLUMNS = ("step", "time", "vehicle_id", "kind", "x", "y", "angle", "speed", "length",
                 "width")
"""Columns of ``tracks.parquet`` (a run's pose of every observed vehicle per step): the key,
``kind``, the front bumper ``x``, ``y`` [m] in the network's coordinates, ``angle`` [deg,
SUMO's: 0 = north, clockwise], ``speed`` [m/s], ``length``, ``width`` [m]."""

INTERACTION_COLUMNS = ("track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy",
                       "psi_rad", "length", "width")
"""Columns of the INTERACTION dataset's CSV layout (``charsim export --format interaction``,
``charsim replay --tracks``): the vehicle's centre ``x``, ``y`` [m], ``vx``, ``vy`` [m/s],
heading ``psi_rad`` [rad, 0 = east, counter-clockwise], ``length``, ``width`` [m]."""

VEHICLE_COLUMNS = ("vehicle_id", "controlled", "kind", "route", "depart_time", "end_time",
                   "outcome", "return")
"""Columns of ``vehicles.parquet`` every vehicle has."""

VEHICLE_KINDS = ("controlled", "background", "external")
"""Who drives a vehicle: charsim's controller, SUMO for charsim (inserted by charsim), or
someone else (a vehicle charsim did not insert: another TraCI client's, a route file's)."""


def mu_cols(n: int = N_CHAR) -> list[str]:
    """True character location c_mu: ``c_mu_1..n``."""
    return [f"c_mu_{j + 1}" for j in range(n)]


def sigma_cols(n: int = N_CHAR) -> list[str]:
    """True character scale c_sigma: ``c_sigma_1..n``."""
    return [f"c_sigma_{j + 1}" for j in range(n)]


def weight_cols(n: int = N_CHAR) -> list[str]:
    """The reward weights used at a step (expected or momentary character): ``c_1..n``."""
    return [f"c_{j + 1}" for j in range(n)]


def mu_hat_cols(n: int = N_CHAR) -> list[str]:
    """Estimated c_mu: ``c_mu_hat_1..n``."""
    return [f"c_mu_hat_{j + 1}" for j in range(n)]


def sigma_hat_cols(n: int = N_CHAR) -> list[str]:
    """Estimated c_sigma: ``c_sigma_hat_1..n``."""
    return [f"c_sigma_hat_{j + 1}" for j in range(n)]


def obs_cols(d: int = spaces.OBS_DIM) -> list[str]:
    """The normalised observation o_t: ``obs_0..d-1``."""
    return [f"obs_{j}" for j in range(d)]


def act_cols(d: int = spaces.ACTION_DIM) -> list[str]:
    """The normalised action a_t: ``act_0..d-1``."""
    return [f"act_{j}" for j in range(d)]


def reward_col(component: str) -> str:
    """The column of reward component ``component``: ``r_<component>``."""
    return f"r_{component}"


def estimate_columns(n: int = N_CHAR, kind: bool = False) -> list[str]:
    """Columns of an estimates table (a run's has ``kind`` after the keys: controlled /
    background / external, see :data:`VEHICLE_KINDS`), in the order of the written file."""
    return [*KEY_COLUMNS, *(("kind",) if kind else ()), *mu_hat_cols(n), *sigma_hat_cols(n)]


def step_columns(components: Sequence[str] = ("speed", "safety", "comfort"), n: int = N_CHAR,
                 obs_dim: int = spaces.OBS_DIM, act_dim: int = spaces.ACTION_DIM) -> list[str]:
    """Columns of ``steps.parquet``, in order."""
    return [*KEY_COLUMNS, *mu_cols(n), *sigma_cols(n), *weight_cols(n), *obs_cols(obs_dim),
            *act_cols(act_dim), *RAW_COLUMNS, "lane_change", "collision", "teleport",
            *(reward_col(c) for c in components), "reward"]


def dataset_schema(components: Sequence[str] = ("speed", "safety", "comfort"),
                   metadata: dict[str, Any] | None = None) -> pa.Schema:
    """The pyarrow schema of a trajectory dataset (documented in :mod:`charsim.datasets`)."""
    f64, f32, i64 = pa.float64(), pa.float32(), pa.int64()
    fields: list[tuple[str, pa.DataType]] = [
        ("traj_id", i64), ("episode", i64), ("vehicle_id", pa.string()), ("step", i64),
        ("time", f64), ("density", f64), ("mode", pa.string()),
    ]
    fields += [(c, f64) for c in mu_cols()]
    fields += [(c, f64) for c in sigma_cols()]
    fields += [(c, f64) for c in weight_cols()]
    fields += [(c, f32) for c in obs_cols()]
    fields += [(c, f32) for c in act_cols()]
    fields += [("speed", f64), ("accel", f64), ("lane", pa.int8()), ("gap_leader", f64),
               ("time_gap_leader", f64), ("lane_change", pa.int8()), ("in_ring", pa.bool_()),
               ("collision", pa.bool_()), ("teleport", pa.bool_())]
    fields += [(reward_col(c), f64) for c in components]
    fields += [("reward", f64), ("outcome", pa.string())]
    md = {METADATA_KEY: json.dumps(metadata, sort_keys=True).encode()} if metadata else None
    return pa.schema(fields, metadata=md)


def sidecar_path(out: str | Path) -> Path:
    """The JSON sidecar of dataset ``out``: ``<out>.json`` (``x.parquet`` -> ``x.parquet.json``)."""
    out = Path(out)
    return out.with_name(out.name + ".json")


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The dataset metadata stored in a dataset's parquet schema.

    Raises:
        ConfigError: the file is missing, not parquet, or not a charsim dataset.
    """
    import pyarrow.parquet as pq

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"dataset '{p}' does not exist")
    try:
        meta = pq.read_schema(p).metadata or {}
    except (pa.ArrowException, OSError) as exc:
        raise ConfigError(f"dataset '{p}' is not a parquet file: {exc}") from None
    if METADATA_KEY not in meta:
        raise ConfigError(f"'{p}' is a parquet file without charsim dataset metadata")
    return json.loads(meta[METADATA_KEY])
