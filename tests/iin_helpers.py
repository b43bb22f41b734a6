"""Synthetic IIN data shared by the tests/test_iin_*.py files (SUMO-free)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import torch

from charsim.iin import IINNet, IINSpec

OBS_DIM, ACT_DIM, N_CHAR = 20, 2, 3

D = OBS_DIM + ACT_DIM


def make_frame(lengths: list[int], seed: int = 0, traj_ids: list[int] | None = None,
               first_steps: list[int] | None = None, sigma: tuple[float, float] = (0.02, 0.2),
               easy: bool = False) -> pd.DataFrame:
    """A dataset frame with the ``charsim data generate`` pair/character columns.

    Rows are in (traj_id, step) order. With ``easy`` the pairs carry the character:
    obs_0 = c_mu_1 + noise, act_0 = 2 c_mu_2 - 1, obs_1 = c_mu_3, everything else random.
    """
    rng = np.random.default_rng(seed)
    n = len(lengths)
    tids = list(range(n)) if traj_ids is None else traj_ids
    first = [0] * n if first_steps is None else first_steps
    reps = np.asarray(lengths)
    mu = rng.uniform(0.0, 1.0, size=(n, N_CHAR))
    sg = rng.uniform(sigma[0], sigma[1], size=(n, N_CHAR))
    rows = int(reps.sum())
    d: dict[str, np.ndarray] = {
        "traj_id": np.repeat(np.asarray(tids, dtype=np.int64), reps),
        "step": np.concatenate([np.arange(f, f + ln) for f, ln in zip(first, lengths)])
        .astype(np.int64),
        "vehicle_id": np.repeat(np.asarray([f"veh{t}" for t in tids]), reps),
    }
    for j in range(N_CHAR):
        d[f"c_mu_{j + 1}"] = np.repeat(mu[:, j], reps)
    for j in range(N_CHAR):
        d[f"c_sigma_{j + 1}"] = np.repeat(sg[:, j], reps)
    obs = rng.normal(size=(rows, OBS_DIM)).astype(np.float32)
    act = rng.normal(size=(rows, ACT_DIM)).astype(np.float32)
    if easy:
        obs[:, 0] = d["c_mu_1"] + 0.05 * rng.normal(size=rows)
        obs[:, 1] = d["c_mu_3"]
        act[:, 0] = 2.0 * d["c_mu_2"] - 1.0
    for j in range(OBS_DIM):
        d[f"obs_{j}"] = obs[:, j]
    for j in range(ACT_DIM):
        d[f"act_{j}"] = act[:, j]
    return pd.DataFrame(d)


def tiny_net(arch: str = "lstm", seed: int = 0, **spec: object) -> IINNet:
    torch.manual_seed(seed)
    return IINNet(IINSpec(arch=arch, hidden=8, **spec)).eval()  # type: ignore[arg-type]
