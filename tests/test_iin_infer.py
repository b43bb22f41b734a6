"""Offline inference (charsim.iin.infer).

SUMO-free and small (hidden <= 16, a few dozen batches)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from charsim.iin import load_iin
from charsim.iin.data import pairs_from_frame
from charsim.iin.infer import infer_frame, infer_sequences, noisy_copy
from tests.iin_helpers import ACT_DIM, N_CHAR, OBS_DIM, D, make_frame, tiny_net  # noqa: F401

torch.set_num_threads(1)


def test_infer_frame_one_row_per_input_row(trained: dict, tmp_path: Path) -> None:
    net = load_iin(trained["out"])
    df = make_frame([7, 3, 11], seed=5, traj_ids=[4, 9, 2], first_steps=[0, 5, 2], easy=True)
    ts = pairs_from_frame(df.sample(frac=1.0, random_state=0))
    out = infer_frame(net, ts)
    assert list(out.columns) == ["traj_id", "vehicle_id", "step", "c_mu_hat_1", "c_mu_hat_2",
                                 "c_mu_hat_3", "c_sigma_hat_1", "c_sigma_hat_2", "c_sigma_hat_3"]
    assert len(out) == len(df) == 21
    ordered = df.sort_values(["traj_id", "step"]).reset_index(drop=True)
    np.testing.assert_array_equal(out["traj_id"].to_numpy(), ordered["traj_id"].to_numpy())
    np.testing.assert_array_equal(out["step"].to_numpy(), ordered["step"].to_numpy())
    assert list(out["vehicle_id"]) == list(ordered["vehicle_id"])
    mu_hat = out[[f"c_mu_hat_{j}" for j in (1, 2, 3)]].to_numpy()
    assert np.all((mu_hat >= 0.0) & (mu_hat <= 1.0))
    assert np.all(out[[f"c_sigma_hat_{j}" for j in (1, 2, 3)]].to_numpy() > 0.0)
    mu_seq, _ = infer_sequences(net, ts)
    np.testing.assert_array_equal(mu_hat, mu_seq)
    # noise: seeded, and it changes the estimates
    noisy1 = infer_frame(net, ts, noise=0.1, seed=3)
    noisy2 = infer_frame(net, ts, noise=0.1, seed=3)
    pd.testing.assert_frame_equal(noisy1, noisy2)
    assert not np.allclose(noisy1["c_mu_hat_1"], out["c_mu_hat_1"])
    x = noisy_copy(ts, 0.1, 0.0, seed=3)
    np.testing.assert_array_equal(x[:, OBS_DIM:], ts.x[:, OBS_DIM:])
    assert (x[:, :OBS_DIM] - ts.x[:, :OBS_DIM]).std() == pytest.approx(0.1, rel=0.2)
    # the estimate at the last step of each trajectory tracks the true c_mu
    last = out.groupby("traj_id").tail(1)
    truth = ordered.groupby("traj_id").tail(1)
    err = np.mean((last[[f"c_mu_hat_{j}" for j in (1, 2, 3)]].to_numpy()
                   - truth[[f"c_mu_{j}" for j in (1, 2, 3)]].to_numpy()) ** 2)
    prior = np.mean((0.5 - truth[[f"c_mu_{j}" for j in (1, 2, 3)]].to_numpy()) ** 2)
    assert err < 0.5 * prior
