"""Counterfactual action relabelling: what the universal policy would have done as someone else.

An augmentation beyond the paper. A recorded dataset holds one character per trajectory,
so an LSTM with a few thousand trajectories sees only a few thousand characters and
memorises them. But the universal policy Π(a | o; c) is known (the meta-agent's model of
the drivers, the same one the IRC baseline inverts), so for a recorded observation window
we can ask it which actions a driver of any other character c' would have chosen:
a'_t = Π(o_t; c') at the recorded decision steps, held in between exactly as the
simulation holds actions. A window with (o, a') and target c' is a new training example;
every batch can draw fresh characters, so the IIN learns to invert the policy over the
whole character box instead of memorising the training drivers.

The observations of a relabelled window still come from the recorded driver (whose past
actions shaped them), so relabelled windows are mixed with real ones (``relabel`` share
of each batch); the real windows keep what the observation itself says about the
character. Relabelling needs ``expected``-mode data from the ``policy`` controller.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from charsim.errors import ConfigError
from charsim.iin.data import TrajectorySet


class Relabeller:
    """Actions of the universal policy for windows of a :class:`TrajectorySet`.

    Args:
        policy: path of the ``policy.zip`` that drove the dataset (``None`` = shipped).
        ts: the trajectories (their observations are reused).
        repeat: simulation steps per decision in the dataset [steps].
    """

    def __init__(self, policy: str | Path | None, ts: TrajectorySet, repeat: int) -> None:
        from charsim.policy.controller import load_policy

        self.model = load_policy(policy)
        self.actor = self.model.policy
        self.low = torch.as_tensor(self.model.observation_space.low)
        self.high = torch.as_tensor(self.model.observation_space.high)
        self.obs_dim = ts.obs_dim
        if self.model.observation_space.shape[0] != ts.obs_dim + 2 * ts.mu.shape[1]:
            raise ConfigError(f"policy expects {self.model.observation_space.shape[0]} inputs; the dataset "
                              f"has {ts.obs_dim} observation features + {2 * ts.mu.shape[1]} character inputs")
        self.obs = torch.from_numpy(np.ascontiguousarray(ts.x[:, : ts.obs_dim]))
        first = np.zeros(len(ts.x), dtype=bool)
        first[ts.starts] = True
        dec = first | (ts.steps % max(int(repeat), 1) == 0)
        # last decision row at or before each row; a trajectory's first row is a decision,
        # so this never reaches into the previous trajectory
        self.last_dec = np.maximum.accumulate(np.where(dec, np.arange(len(dec)), 0))
        self.rows = len(ts.x)

    def actions(self, idx: np.ndarray, mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """Actions (B, L, act_dim) of windows ``idx`` (B, L) driven with characters (mu, sigma) (B, N)."""
        b, ln = idx.shape
        rows = self.last_dec[idx]
        key = (np.arange(b)[:, None] * self.rows + rows).ravel()
        uniq, inv = np.unique(key, return_inverse=True)
        ub, ur = uniq // self.rows, uniq % self.rows
        inp = torch.cat([self.obs[torch.from_numpy(ur)],
                         torch.from_numpy(np.asarray(mu, dtype=np.float32)[ub]),
                         torch.from_numpy(np.asarray(sigma, dtype=np.float32)[ub])], dim=1)
        inp = torch.maximum(torch.minimum(inp, self.high), self.low)
        with torch.no_grad():
            a = self.actor._predict(inp, deterministic=True)
        return a.numpy().astype(np.float32)[inv].reshape(b, ln, -1)


def relabeller_for(data: Path, ts: TrajectorySet, meta: dict[str, Any],
                   policy: str | Path | None) -> Relabeller:
    """A :class:`Relabeller` for dataset ``data`` (checks it was made by the policy in expected mode)."""
    if meta.get("controller") not in (None, "policy"):
        raise ConfigError(f"relabel needs a dataset driven by the policy; '{data}' was driven by "
                          f"controller '{meta.get('controller')}' (use relabel: 0)")
    if meta.get("mode", "expected") != "expected":
        raise ConfigError(f"relabel needs expected-mode data; '{data}' is {meta.get('mode')!r} (use relabel: 0)")
    step = float(meta.get("step_length_s") or 0.1)
    di = meta.get("decision_interval_s")
    repeat = 1 if di is None else int(round(float(di) / step))
    if policy is None:
        policy = ((meta.get("config") or {}).get("control") or {}).get("model")
    return Relabeller(policy, ts, repeat)
