"""Trajectories of (o_t, a_t) pairs read from a dataset, and windows drawn from them.

A :class:`TrajectorySet` holds the pairs of every trajectory back to back (float32,
rows sorted by trajectory and step) with each trajectory's true character. Windows of
``l`` consecutive steps are gathered with one fancy-index, so a training batch costs a
copy, not a Python loop. Trajectories shorter than ``l`` give a window padded at the end
and a mask that says which steps are real.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from charsim import schema
from charsim.errors import ConfigError


def pair_columns(frame_cols: list[str] | pd.Index) -> tuple[list[str], list[str]]:
    """The ``obs_*`` and ``act_*`` columns of a dataset, in index order."""
    cols = list(frame_cols)
    obs = sorted((c for c in cols if c.startswith("obs_") and c[4:].isdigit()), key=lambda c: int(c[4:]))
    act = sorted((c for c in cols if c.startswith("act_") and c[4:].isdigit()), key=lambda c: int(c[4:]))
    return obs, act


#: Largest magnitude of a pair feature the IIN takes as it is [normalised units]; larger
#: finite values are clipped to it. Every documented feature lies within [-3, 3]
#: (:mod:`charsim.spaces`); far beyond that, float32 sums inside the network overflow to
#: inf - inf = NaN, so an absurd but finite input would give no estimate at all.
PAIR_LIMIT = 1.0e4


def checked_pairs(x: np.ndarray, where: str) -> np.ndarray:
    """``x`` (..., D) if every value is finite, with values beyond :data:`PAIR_LIMIT` clipped.

    The common case (all finite and in range) costs one dot product, cheap enough for
    the online IIN's per-step update: a sum of squares <= PAIR_LIMIT**2 bounds every
    element, and is NaN or inf as soon as one element is.

    Raises:
        ValueError: a NaN or infinite value; the message names its row and column.
    """
    a = np.asarray(x)
    if a.dtype.kind != "f":  # integer squares would wrap around silently
        a = a.astype(np.float64)
    if a.size == 0:
        return a
    if float(np.vdot(a, a)) <= PAIR_LIMIT * PAIR_LIMIT:  # False for NaN as well
        return a
    m = float(np.max(np.abs(a)))
    if m <= PAIR_LIMIT:  # many moderate values: the sum was large, no element is
        return a
    if not math.isfinite(m):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise ValueError(f"{where}: non-finite value {a[tuple(bad)]} at row {tuple(int(i) for i in bad[:-1])}, "
                         f"pair column {int(bad[-1])}; (o, a) pairs must be finite numbers")
    return np.clip(a, -PAIR_LIMIT, PAIR_LIMIT)


@dataclass
class TrajectorySet:
    """Pairs and characters of many trajectories.

    Attributes:
        x: pairs (õ or o, ã or a) of all rows, shape (rows, obs_dim + act_dim), float32.
        starts: first row of each trajectory, shape (n,).
        lengths: steps of each trajectory, shape (n,).
        mu, sigma: true c_mu and c_sigma per trajectory, shape (n, N).
        traj_id: dataset trajectory id per trajectory, shape (n,).
        obs_dim, act_dim: feature counts.
        steps: the dataset's ``step`` of every row (for writing estimates back), shape (rows,).
        vehicle_id: vehicle id per trajectory.
    """

    x: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray
    mu: np.ndarray
    sigma: np.ndarray
    traj_id: np.ndarray
    obs_dim: int
    act_dim: int
    steps: np.ndarray
    vehicle_id: np.ndarray

    def __len__(self) -> int:
        return len(self.starts)

    @property
    def rows(self) -> int:
        return int(self.lengths.sum())

    def decision_flags(self, repeat: int) -> np.ndarray:
        """Per row: did the driver choose a new action there? (bool, (rows,)): its first
        step, and every ``repeat``-th simulation step (the session's schedule)."""
        flags = np.zeros(len(self.x), dtype=bool)
        flags[self.starts] = True
        if repeat > 0:
            flags |= (self.steps % int(repeat)) == 0
        return flags

    def subset(self, which: np.ndarray) -> TrajectorySet:
        """The trajectories at positions ``which`` (rows are copied contiguously)."""
        which = np.asarray(which, dtype=np.int64)
        lens = self.lengths[which]
        idx = np.concatenate([np.arange(s, s + n) for s, n in zip(self.starts[which], lens)]) \
            if len(which) else np.zeros(0, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64) if len(which) else lens
        return TrajectorySet(self.x[idx], starts, lens.copy(), self.mu[which], self.sigma[which],
                             self.traj_id[which], self.obs_dim, self.act_dim, self.steps[idx],
                             self.vehicle_id[which])

    def split(self, val_fraction: float, seed: int) -> tuple[TrajectorySet, TrajectorySet]:
        """Split by trajectory (never inside one): (train, validation)."""
        if not 0.0 < val_fraction < 1.0:
            raise ConfigError(f"validation fraction {val_fraction!r}; need 0 < fraction < 1")
        rng = np.random.default_rng(seed)
        perm = rng.permutation(len(self))
        k = max(1, int(round(val_fraction * len(self))))
        if k >= len(self):
            raise ConfigError(f"only {len(self)} trajectories: too few to split off a validation set")
        return self.subset(np.sort(perm[k:])), self.subset(np.sort(perm[:k]))

    def window_index(self, traj: np.ndarray, start: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
        """Row indices (B, L) and mask (B, L) of windows starting at ``start`` of ``traj``."""
        off = np.arange(length)[None, :]
        mask = off < (self.lengths[traj] - start)[:, None]
        rel = np.minimum(start[:, None] + off, self.lengths[traj][:, None] - 1)
        return self.starts[traj][:, None] + rel, mask

    def sample_index(self, rng: np.random.Generator, batch: int, length: int,
                     min_length: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``batch`` random windows as (row index (B, L), mask (B, L), trajectory (B,)).

        Trajectories are drawn uniformly among those with at least ``min_length`` steps
        (every character counts the same), the start uniformly where a full window fits.
        """
        ok = np.flatnonzero(self.lengths >= min_length)
        if len(ok) == 0:
            raise ConfigError(f"no trajectory has >= {min_length} steps")
        traj = ok[rng.integers(0, len(ok), size=batch)]
        room = np.maximum(self.lengths[traj] - length, 0)
        start = (rng.random(batch) * (room + 1)).astype(np.int64)
        idx, mask = self.window_index(traj, start, length)
        return idx, mask, traj

    def sample_windows(self, rng: np.random.Generator, batch: int, length: int,
                       min_length: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``batch`` random windows: (x (B, L, D), mask (B, L), mu (B, N), sigma (B, N))
        (see :meth:`sample_index`)."""
        idx, mask, traj = self.sample_index(rng, batch, length, min_length)
        return self.x[idx], mask, self.mu[traj], self.sigma[traj]


def read_pairs(path: str | Path, n_char: int = 3) -> TrajectorySet:
    """Read a dataset parquet (``charsim data generate``) into a :class:`TrajectorySet`.

    Raises:
        ConfigError: missing file, not a parquet file, no rows, a needed column missing,
            twice, or not numeric, a non-finite value, or a (traj_id, step) key twice; the
            one-line message names the file and the column.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = Path(path)
    if not p.exists():
        raise ConfigError(f"dataset '{p}' not found; make one with 'charsim data generate'")
    try:
        file_schema = pq.read_schema(p)
    except Exception:  # pyarrow raises ArrowInvalid/OSError for non-parquet files
        raise ConfigError(f"dataset '{p}' is not a parquet file") from None
    schema_cols = file_schema.names
    obs_c, act_c = pair_columns(schema_cols)
    need = ["traj_id", "step", *schema.mu_cols(n_char), *schema.sigma_cols(n_char)]
    missing = [c for c in need if c not in schema_cols]
    if missing or not obs_c or not act_c:
        what = missing or ["obs_*" if not obs_c else "act_*"]
        raise ConfigError(f"dataset '{p}' lacks column(s) {', '.join(what)}; "
                          "expected the schema of 'charsim data generate'")
    for prefix, have in (("obs_", obs_c), ("act_", act_c)):  # obs_0..obs_{k-1}, no gap
        gap = [f"{prefix}{i}" for i in range(int(have[-1][len(prefix):]) + 1) if f"{prefix}{i}" not in have]
        if gap:
            raise ConfigError(f"dataset '{p}' lacks column(s) {', '.join(gap)}; "
                              "expected the schema of 'charsim data generate'")
    cols = need + obs_c + act_c + (["vehicle_id"] if "vehicle_id" in schema_cols else [])
    for c in cols:
        if schema_cols.count(c) > 1:
            raise ConfigError(f"dataset '{p}' has column '{c}' {schema_cols.count(c)} times")
        t = file_schema.field(c).type
        if c == "vehicle_id":
            continue
        ok = pa.types.is_integer(t) if c in ("traj_id", "step") else (
            pa.types.is_integer(t) or pa.types.is_floating(t))
        if not ok:
            need_t = "integers" if c in ("traj_id", "step") else "numbers"
            raise ConfigError(f"dataset '{p}' column '{c}' holds {t}; need {need_t}")
    df = pd.read_parquet(p, columns=cols)
    return pairs_from_frame(df, n_char, source=f"dataset '{p}'")


def pairs_from_frame(df: pd.DataFrame, n_char: int = 3, source: str = "dataset") -> TrajectorySet:
    """A :class:`TrajectorySet` from a dataset frame (rows in any order).

    Raises:
        ConfigError: no rows, a non-finite value or a (traj_id, step) key twice
            (``source`` names the data in the message).
    """
    obs_c, act_c = pair_columns(df.columns)
    if df.empty:
        raise ConfigError(f"{source} has no rows")
    tid = df["traj_id"].to_numpy()
    step = df["step"].to_numpy()
    order = np.lexsort((step, tid))
    tid = tid[order]
    dup = np.flatnonzero((tid[1:] == tid[:-1]) & (step[order][1:] == step[order][:-1]))
    if len(dup):
        k = dup[0]
        raise ConfigError(f"{source} has {len(dup)} duplicated (traj_id, step) key(s), e.g. "
                          f"traj_id {tid[k]} step {step[order][k]}; every step of a trajectory "
                          "must appear once")
    x = np.ascontiguousarray(
        np.concatenate([df[obs_c].to_numpy(np.float32), df[act_c].to_numpy(np.float32)], axis=1)[order])
    if not np.all(np.isfinite(x)):
        bad = np.argwhere(~np.isfinite(x))[0]
        col = (obs_c + act_c)[bad[1]]
        raise ConfigError(f"{source} has a non-finite value in column '{col}' (trajectory {tid[bad[0]]}); "
                          "pairs must be finite numbers")
    first = np.flatnonzero(np.r_[True, tid[1:] != tid[:-1]])
    lengths = np.diff(np.r_[first, len(tid)]).astype(np.int64)
    char_c = schema.mu_cols(n_char) + schema.sigma_cols(n_char)
    chars = df[char_c].to_numpy(np.float64)
    if not np.all(np.isfinite(chars)):
        col = char_c[int(np.argwhere(~np.isfinite(chars))[0][1])]
        raise ConfigError(f"{source} has a non-finite value in column '{col}'; characters must be "
                          "finite numbers")
    mu = chars[:, :n_char][order][first]
    sigma = chars[:, n_char:][order][first]
    vid = (df["vehicle_id"].to_numpy()[order][first] if "vehicle_id" in df.columns
           else np.array([str(t) for t in tid[first]], dtype=object))
    return TrajectorySet(x, first.astype(np.int64), lengths, mu, sigma, tid[first], len(obs_c),
                         len(act_c), step[order], vid)
