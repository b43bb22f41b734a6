"""Trajectory datasets as IIN inputs (charsim.iin.data): sorting, the split, windows.

SUMO-free and small (hidden <= 16, a few dozen batches)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from charsim.errors import ConfigError
from charsim.iin.data import pairs_from_frame, read_pairs
from charsim.iin.train import (
    character_space_of,
)
from tests.iin_helpers import ACT_DIM, N_CHAR, OBS_DIM, D, make_frame, tiny_net  # noqa: F401

torch.set_num_threads(1)


def test_read_pairs_sorts_by_trajectory_and_step(tmp_path: Path) -> None:
    lengths = [5, 2, 8]
    df = make_frame(lengths, traj_ids=[7, 3, 11], first_steps=[10, 0, 4])
    df["obs_0"] = (df["traj_id"] * 1000 + df["step"]).astype(np.float32)
    shuffled = df.sample(frac=1.0, random_state=3).reset_index(drop=True)
    assert not shuffled["step"].is_monotonic_increasing
    path = tmp_path / "pairs.parquet"
    shuffled.to_parquet(path)
    ts = read_pairs(path)
    assert len(ts) == 3 and ts.rows == 15
    assert (ts.obs_dim, ts.act_dim) == (OBS_DIM, ACT_DIM)
    np.testing.assert_array_equal(ts.traj_id, [3, 7, 11])
    np.testing.assert_array_equal(ts.lengths, [2, 5, 8])
    np.testing.assert_array_equal(ts.starts, [0, 2, 7])
    np.testing.assert_array_equal(ts.vehicle_id, ["veh3", "veh7", "veh11"])
    expected = df.sort_values(["traj_id", "step"])
    np.testing.assert_array_equal(ts.steps, expected["step"].to_numpy())
    np.testing.assert_array_equal(ts.x[:, 0], expected["obs_0"].to_numpy())
    cols = [f"obs_{j}" for j in range(OBS_DIM)] + [f"act_{j}" for j in range(ACT_DIM)]
    np.testing.assert_array_equal(ts.x, expected[cols].to_numpy(np.float32))
    first = expected.groupby("traj_id").first()
    np.testing.assert_array_equal(ts.mu, first[[f"c_mu_{j}" for j in (1, 2, 3)]].to_numpy())
    np.testing.assert_array_equal(ts.sigma, first[[f"c_sigma_{j}" for j in (1, 2, 3)]].to_numpy())
    # obs columns are ordered by their index (obs_10 after obs_9), not as strings
    np.testing.assert_array_equal(ts.x[:, 10], expected["obs_10"].to_numpy())
    # a parquet without charsim metadata falls back to the default character space
    assert character_space_of(path) == {}
    assert character_space_of(tmp_path / "missing.parquet") == {}


def test_split_is_by_trajectory_and_seeded() -> None:
    ts = pairs_from_frame(make_frame([3 + i % 7 for i in range(30)]))
    train, val = ts.split(0.2, seed=5)
    assert len(train) == 24 and len(val) == 6
    assert set(train.traj_id).isdisjoint(val.traj_id)
    assert sorted([*train.traj_id, *val.traj_id]) == list(range(30))
    assert train.rows + val.rows == ts.rows
    # rows are copied with their trajectory
    for part in (train, val):
        for k, tid in enumerate(part.traj_id):
            s, n = ts.starts[tid], ts.lengths[tid]
            np.testing.assert_array_equal(part.x[part.starts[k]:part.starts[k] + part.lengths[k]],
                                          ts.x[s:s + n])
            np.testing.assert_array_equal(part.mu[k], ts.mu[tid])
    again_train, again_val = ts.split(0.2, seed=5)
    np.testing.assert_array_equal(again_val.traj_id, val.traj_id)
    np.testing.assert_array_equal(again_train.x, train.x)
    other = {tuple(ts.split(0.2, seed=s)[1].traj_id) for s in range(6, 10)}
    assert other != {tuple(val.traj_id)}
    with pytest.raises(ConfigError, match="fraction"):
        ts.split(1.0, seed=0)
    with pytest.raises(ConfigError, match="too few"):
        pairs_from_frame(make_frame([4])).split(0.5, seed=0)


def test_windows_pad_short_trajectories_and_stay_inside_one() -> None:
    lengths = [3, 12, 5, 20, 1]
    df = make_frame(lengths)
    df["obs_0"] = df["traj_id"].astype(np.float32)
    df["obs_1"] = df["step"].astype(np.float32)
    df["c_mu_1"] = df["traj_id"] / 10.0  # identifies the trajectory a window came from
    ts = pairs_from_frame(df)
    # the window index itself: a short trajectory is padded with its last row, mask False
    idx, mask = ts.window_index(np.array([0, 1, 1]), np.array([0, 0, 9]), 6)
    np.testing.assert_array_equal(idx[0], [0, 1, 2, 2, 2, 2])
    np.testing.assert_array_equal(mask[0], [True, True, True, False, False, False])
    np.testing.assert_array_equal(idx[1], [3, 4, 5, 6, 7, 8])
    assert mask[1].all()
    np.testing.assert_array_equal(idx[2], [12, 13, 14, 14, 14, 14])
    np.testing.assert_array_equal(mask[2], [True, True, True, False, False, False])

    L = 8
    x, mask, mu, sigma = ts.sample_windows(np.random.default_rng(0), 400, L)
    assert x.shape == (400, L, D) and mask.shape == (400, L)
    assert mu.shape == (400, N_CHAR) and sigma.shape == (400, N_CHAR)
    tid = np.rint(mu[:, 0] * 10).astype(int)
    assert set(tid) == set(range(5))  # every trajectory is drawn
    lens = np.asarray(lengths)[tid]
    np.testing.assert_array_equal(mask.sum(axis=1), np.minimum(lens, L))
    # the mask is a prefix: valid steps first, padding after
    np.testing.assert_array_equal(mask, np.arange(L)[None, :] < np.minimum(lens, L)[:, None])
    # every row (padding included) belongs to the window's trajectory
    np.testing.assert_array_equal(x[:, :, 0], np.broadcast_to(tid[:, None], (400, L)))
    for b in range(400):
        steps = x[b, mask[b], 1]
        assert np.all(np.diff(steps) == 1)  # consecutive steps
        assert steps[0] >= 0 and steps[-1] <= lens[b] - 1
        if lens[b] < L:  # short: starts at the first step, padded with the last row
            assert steps[0] == 0
            pad = np.broadcast_to(x[b, lens[b] - 1], (L - lens[b], D))
            np.testing.assert_array_equal(x[b, ~mask[b]], pad)
    # starts are spread over the long trajectory's room (20 - 8 + 1 = 13 starts)
    long_starts = {int(x[b, 0, 1]) for b in range(400) if tid[b] == 3}
    assert long_starts <= set(range(13)) and len(long_starts) >= 10
    # min_length keeps only trajectories that fit a full window
    x2, mask2, mu2, _ = ts.sample_windows(np.random.default_rng(1), 100, L, min_length=L)
    assert mask2.all()
    assert set(np.rint(mu2[:, 0] * 10).astype(int)) == {1, 3}
    with pytest.raises(ConfigError, match=">= 50 steps"):
        ts.sample_windows(np.random.default_rng(1), 4, L, min_length=50)
