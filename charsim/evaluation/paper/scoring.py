"""Held-out windows, the accuracy of each inference, and binned true-vs-inferred tables."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from charsim import seeding
from charsim.character import CharacterSpace
from charsim.errors import ConfigError
from charsim.estimators.likelihood import decision_repeat, decision_rows
from charsim.iin.data import TrajectorySet, read_pairs
from charsim.observer import add_pair_noise

__all__ = ["HeldOut", "accuracy_stats", "binned", "estimate_records"]


class HeldOut:
    """A held-out dataset ready for evaluation: pairs, decisions, character space."""

    def __init__(self, path: Path, space: CharacterSpace | None = None) -> None:
        from charsim.datasets import read_metadata
        from charsim.iin.train import character_space_of

        self.path = path
        self.ts: TrajectorySet = read_pairs(path)
        try:
            self.meta = read_metadata(path)
        except ConfigError:
            self.meta = {}
        self.dec = decision_rows(self.ts.steps, self.ts.starts, decision_repeat(self.meta))
        self.space = space if space is not None else CharacterSpace(**character_space_of(path))
        self.mode = str(self.meta.get("mode", "expected"))

    def need(self, length: int, what: str) -> None:
        if int(self.ts.lengths.max()) < length:
            raise ConfigError(f"held-out dataset '{self.path}' has no trajectory of >= {length} steps "
                              f"(longest: {int(self.ts.lengths.max())}), needed for {what}; "
                              "generate longer episodes or lower the lengths")

    def windows(self, n: int, length: int, seed: int, noise: float, tag: str
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(noisy x (n, l, D), mask, decision, trajectory) of ``n`` seeded windows.

        ``length = 1``: single decision steps (trajectory uniform, then a decision row).
        """
        ts = self.ts
        rng = seeding.stream(seed, f"paper-windows-{tag}-{length}")
        if length == 1:
            traj = rng.integers(0, len(ts), size=n)
            rows = np.empty(n, dtype=np.int64)
            for i, t in enumerate(traj):
                cand = ts.starts[t] + np.flatnonzero(self.dec[ts.starts[t]:ts.starts[t] + ts.lengths[t]])
                rows[i] = cand[rng.integers(0, len(cand))]
            idx, mask = rows[:, None], np.ones((n, 1), dtype=bool)
        else:
            idx, mask, traj = ts.sample_index(rng, n, length, min_length=length)
        x = ts.x[idx]
        if noise > 0:  # the observer's noise on the windows' pairs
            nrng = seeding.stream(seed, f"paper-noise-{tag}-{length}-{noise}")
            x = add_pair_noise(x, ts.obs_dim, noise, noise, nrng)
        return x.astype(np.float32), mask, self.dec[idx], traj


def accuracy_stats(acc: np.ndarray) -> dict[str, float]:
    m, s = float(acc.mean()), float(acc.std())
    return {"accuracy_mean": m, "accuracy_std": s, "accuracy_3std": 3 * s,
            "accuracy_3se": 3 * s / math.sqrt(len(acc)), "n": int(len(acc))}


def estimate_records(exp: str, method: str, held: HeldOut, traj: np.ndarray, mu_hat: np.ndarray,
             sigma_hat: np.ndarray, space: CharacterSpace, **cols: Any) -> pd.DataFrame:
    ts = held.ts
    d: dict[str, Any] = {"experiment": exp, "method": method, **cols,
                         "window": np.arange(len(traj)), "traj_id": ts.traj_id[traj].astype(np.int64)}
    for j in range(space.n):
        d[f"c_mu_{j + 1}"] = ts.mu[traj, j]
    for j in range(space.n):
        d[f"c_sigma_{j + 1}"] = ts.sigma[traj, j]
    for j in range(space.n):
        d[f"c_mu_hat_{j + 1}"] = mu_hat[:, j]
    for j in range(space.n):
        d[f"c_sigma_hat_{j + 1}"] = sigma_hat[:, j]
    d["accuracy"] = space.accuracy(ts.mu[traj], mu_hat)
    return pd.DataFrame(d)



def binned(df: pd.DataFrame, n_char: int, bins: int, low: float, high: float,
           by: list[str]) -> pd.DataFrame:
    """Mean and std of ĉ_mu_j per bin of the true c_mu_j (Figures 4, 5), long format."""
    edges = np.linspace(low, high, bins + 1)
    rows = []
    for key, g in df.groupby(by, sort=False):
        key = key if isinstance(key, tuple) else (key,)
        for j in range(1, n_char + 1):
            t, h = g[f"c_mu_{j}"].to_numpy(), g[f"c_mu_hat_{j}"].to_numpy()
            b = np.clip(np.digitize(t, edges) - 1, 0, bins - 1)
            for k in range(bins):
                sel = b == k
                if not sel.any():
                    continue
                rows.append({**dict(zip(by, key)), "component": j, "bin": k,
                             "true_mid": 0.5 * (edges[k] + edges[k + 1]), "true_mean": float(t[sel].mean()),
                             "inferred_mean": float(h[sel].mean()), "inferred_std": float(h[sel].std()),
                             "count": int(sel.sum())})
    return pd.DataFrame(rows)
