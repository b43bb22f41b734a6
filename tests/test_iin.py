"""Instant Inference Network: model, losses, trajectory windows, save/load, online vs
offline inference, end-to-end training on synthetic data, and bad input.

Everything here is SUMO-free and small (hidden <= 16, a few dozen batches)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pydantic
import pytest
import torch
import yaml

from charsim.character import CharacterSpace
from charsim.errors import ConfigError, ModelError
from charsim.iin import Estimate, IINNet, IINSpec, OnlineIIN, load_iin, save_iin
from charsim.iin.data import pairs_from_frame, read_pairs
from charsim.iin.infer import evaluate, infer_frame, infer_sequences, noisy_copy
from charsim.iin.model import SIGMA_MIN, check_compatible, last_valid, prefix_readout, readout, running_average
from charsim.iin.train import (
    IINTrainConfig,
    character_space_of,
    load_iin_train_config,
    prefix_average,
    train_iin,
    window_loss,
)

torch.set_num_threads(1)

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


# ------------------------------------------------------------------ the network


@pytest.mark.parametrize("arch", ["lstm", "ff"])
@torch.no_grad()
def test_net_shapes_and_constrained_outputs(arch: str) -> None:
    net = tiny_net(arch, low=-2.0, high=3.0)
    x = torch.randn(4, 7, D)
    mu, sigma, state = net(x)
    assert mu.shape == (4, 7, N_CHAR) and sigma.shape == (4, 7, N_CHAR)
    if arch == "lstm":
        h, c = state
        assert h.shape == (1, 4, 8) and c.shape == (1, 4, 8)
    else:
        assert state is None
    huge = torch.cat([x * 1e6, -x * 1e6, torch.full((4, 7, D), 1e30)], dim=0)
    mu, sigma, _ = net(huge)
    assert torch.isfinite(mu).all() and torch.isfinite(sigma).all()
    assert float(mu.min()) >= -2.0 and float(mu.max()) <= 3.0
    assert float(sigma.min()) >= SIGMA_MIN * (1 - 1e-6)
    mu, sigma, _ = net(x)
    assert float(sigma.min()) > 0.0
    # a sensible input lands strictly inside the box
    assert float(mu.min()) > -2.0 and float(mu.max()) < 3.0


@torch.no_grad()
def test_poisson_net_sigma_is_sqrt_mu() -> None:
    net = tiny_net("lstm", family="poisson", low=0.5, high=5.0)
    mu, sigma, _ = net(3.0 * torch.randn(5, 6, D))
    assert float(mu.min()) >= 0.5 and float(mu.max()) <= 5.0
    torch.testing.assert_close(sigma, torch.sqrt(mu), rtol=0, atol=0)


@torch.no_grad()
def test_lstm_is_causal() -> None:
    """A step's output never depends on later steps (what padding at the end relies on)."""
    net = tiny_net("lstm")
    x = torch.randn(2, 9, D)
    y = x.clone()
    y[:, 5:] = 100.0 * torch.randn(2, 4, D)
    mx, sx, _ = net(x)
    my, sy, _ = net(y)
    torch.testing.assert_close(mx[:, :5], my[:, :5], rtol=0, atol=0)
    assert not torch.allclose(mx[:, 5:], my[:, 5:])


@torch.no_grad()
def test_inputs_are_standardised_with_the_stored_statistics() -> None:
    mean = np.linspace(-3.0, 3.0, D).astype(np.float32)
    std = np.linspace(0.5, 4.0, D).astype(np.float32)
    torch.manual_seed(1)
    net = IINNet(IINSpec(hidden=8), mean, std).eval()
    plain = IINNet(IINSpec(hidden=8)).eval()
    weights = {k: v for k, v in net.state_dict().items() if k not in ("x_mean", "x_std")}
    plain.load_state_dict(weights, strict=False)
    x = torch.randn(3, 4, D)
    m1, s1, _ = net(x)
    m2, s2, _ = plain((x - torch.from_numpy(mean)) / torch.from_numpy(std))
    torch.testing.assert_close(m1, m2)
    torch.testing.assert_close(s1, s2)


def test_unknown_arch_is_a_model_error() -> None:
    with pytest.raises(ModelError, match="'gru'"):
        IINNet(IINSpec(arch="gru"))  # type: ignore[arg-type]


# ------------------------------------------------------------------ losses and averaging


@pytest.mark.parametrize(("family", "low", "high"), [
    ("truncnorm", 0.0, 1.0), ("gaussian", 0.0, 1.0), ("gamma", 0.2, 2.0), ("poisson", 0.5, 5.0)])
def test_kl_of_a_distribution_with_itself_is_zero(family: str, low: float, high: float) -> None:
    space = CharacterSpace(family=family, low=low, high=high, sigma_low=0.01, sigma_high=0.3)
    p = space.sample_params(np.random.default_rng(0), 50)
    mu = torch.tensor(p.mu, dtype=torch.float64)
    sg = torch.tensor(p.sigma, dtype=torch.float64)
    kl = space.dist.torch_kl((mu, sg), (mu, sg))
    assert kl.shape == (50, N_CHAR)
    assert float(kl.abs().max()) < 1e-9
    # and it is positive for a different q
    kl2 = space.dist.torch_kl((mu, sg), (mu * 0.9 + 0.05, sg * 1.5 if family != "poisson" else sg))
    assert float(kl2.min()) > 0.0


def test_running_average_ignores_masked_steps() -> None:
    v = torch.tensor([[[1.0, 10.0], [3.0, 30.0], [100.0, -5.0], [7.0, 0.0]],
                      [[2.0, 4.0], [9.0, 9.0], [9.0, 9.0], [9.0, 9.0]],
                      [[5.0, 5.0], [6.0, 6.0], [7.0, 7.0], [8.0, 8.0]]])
    mask = torch.tensor([[True, True, False, True],
                         [True, False, False, False],
                         [False, False, False, False]])
    avg = running_average(v, mask)
    torch.testing.assert_close(avg, torch.tensor([[11.0 / 3, 40.0 / 3], [2.0, 4.0], [0.0, 0.0]]))
    torch.testing.assert_close(running_average(v), v.mean(dim=1))
    all_steps = torch.ones(3, 4, dtype=torch.bool)
    torch.testing.assert_close(running_average(v, all_steps), v.mean(dim=1))


def _batch(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(6, 5, D, generator=g)
    mask = torch.ones(6, 5, dtype=torch.bool)
    mask[0, 3:] = False
    mask[4, 1:] = False
    mu = torch.rand(6, N_CHAR, generator=g)
    sigma = 0.02 + 0.18 * torch.rand(6, N_CHAR, generator=g)
    return x, mask, mu, sigma


@pytest.mark.parametrize("loss", ["ce", "mse", "kl"])
def test_window_loss_values(loss: str) -> None:
    net = tiny_net("lstm")
    x, mask, mu, sigma = _batch()
    val, m_hat = window_loss(net, x, mask, mu, sigma, loss)
    m_t, s_t, _ = net(x)
    exp_m = running_average(m_t, mask)
    exp_s = running_average(s_t, mask)
    torch.testing.assert_close(m_hat, exp_m)
    dist = net.spec.space().dist
    if loss == "mse":
        expected = (((exp_m - mu) ** 2).sum(-1) + ((exp_s - sigma) ** 2).sum(-1)).mean()
    elif loss == "kl":
        expected = dist.torch_kl((mu, sigma), (exp_m, exp_s)).sum(-1).mean()
    else:
        expected = dist.torch_cross_entropy((mu, sigma), (exp_m, exp_s)).sum(-1).mean()
    assert val.shape == ()
    torch.testing.assert_close(val, expected)
    assert torch.isfinite(val)
    # masked steps do not matter: changing them leaves the loss unchanged
    x2 = x.clone()
    x2[0, 3:] = 50.0
    x2[4, 1:] = -50.0
    val2, _ = window_loss(net, x2, mask, mu, sigma, loss)
    torch.testing.assert_close(val2, val)


def test_prefix_average_is_the_running_mean_of_the_valid_steps() -> None:
    v = torch.tensor([[[1.0], [3.0], [5.0], [100.0]], [[2.0], [-50.0], [4.0], [6.0]]])
    mask = torch.tensor([[True, True, True, False], [True, False, True, True]])
    got = prefix_average(v, mask)[..., 0]
    torch.testing.assert_close(got, torch.tensor([[1.0, 2.0, 3.0, 3.0], [2.0, 2.0, 3.0, 4.0]]))
    torch.testing.assert_close(prefix_average(v)[..., 0][0], torch.tensor([1.0, 2.0, 3.0, 27.25]))
    # the last valid prefix is the window's running average
    torch.testing.assert_close(prefix_average(v, mask)[:, -1], running_average(v, mask))


@pytest.mark.parametrize("loss", ["ce", "mse", "kl"])
def test_every_step_loss_is_the_mean_over_window_prefixes(loss: str) -> None:
    """supervise="every_step" = the mean of the end-of-window loss over the windows
    x[:, :t], t = 1..T (the LSTM is causal, so one pass gives every prefix)."""
    net = tiny_net("lstm")
    x, _, mu, sigma = _batch(2)
    full = torch.ones(x.shape[:2], dtype=torch.bool)
    val, m_hat = window_loss(net, x, full, mu, sigma, loss, supervise="every_step")
    end, m_end = window_loss(net, x, full, mu, sigma, loss)
    torch.testing.assert_close(m_hat, m_end)  # the reported estimate is the end-of-window one
    t_max = x.shape[1]
    expected = torch.stack([window_loss(net, x[:, :t], full[:, :t], mu, sigma, loss)[0]
                            for t in range(1, t_max + 1)]).mean()
    torch.testing.assert_close(val, expected)
    assert not torch.isclose(val, end)
    # masked steps count for nothing, in the outputs and in the average over steps
    x2, mask, _, _ = _batch(2)
    x3 = x2.clone()
    x3[0, 3:] = 50.0
    x3[4, 1:] = -50.0
    a, _ = window_loss(net, x2, mask, mu, sigma, loss, supervise="every_step")
    b, _ = window_loss(net, x3, mask, mu, sigma, loss, supervise="every_step")
    torch.testing.assert_close(a, b)
    # a window of one valid step weighs one step, not T: row 4 alone = its t = 1 loss
    one, _ = window_loss(net, x2[4:5], mask[4:5], mu[4:5], sigma[4:5], loss, supervise="every_step")
    first, _ = window_loss(net, x2[4:5, :1], mask[4:5, :1], mu[4:5], sigma[4:5], loss)
    torch.testing.assert_close(one, first)


@pytest.mark.parametrize("power", [0.5, 1.0])
def test_prefix_weight_weighs_the_loss_after_t_steps_by_t_to_the_power(power: float) -> None:
    net = tiny_net("lstm")
    x, _, mu, sigma = _batch(2)
    full = torch.ones(x.shape[:2], dtype=torch.bool)
    t_max = x.shape[1]
    per_t = torch.stack([window_loss(net, x[:, :t], full[:, :t], mu, sigma, "mse")[0]
                         for t in range(1, t_max + 1)])
    w = torch.arange(1, t_max + 1, dtype=per_t.dtype) ** power
    got, _ = window_loss(net, x, full, mu, sigma, "mse", supervise="every_step", prefix_weight=power)
    torch.testing.assert_close(got, (per_t * w).sum() / w.sum())
    uniform, _ = window_loss(net, x, full, mu, sigma, "mse", supervise="every_step")
    assert not torch.isclose(got, uniform)
    # "both" adds the end-of-window loss, which the weights leave alone
    both, _ = window_loss(net, x, full, mu, sigma, "mse", supervise="both", prefix_weight=power)
    torch.testing.assert_close(both, got + per_t[-1])
    # t counts valid steps: a row whose only valid step is the first weighs 1 ** power
    x2, mask, _, _ = _batch(2)
    one, _ = window_loss(net, x2[4:5], mask[4:5], mu[4:5], sigma[4:5], "mse",
                         supervise="every_step", prefix_weight=power)
    first, _ = window_loss(net, x2[4:5, :1], mask[4:5, :1], mu[4:5], sigma[4:5], "mse")
    torch.testing.assert_close(one, first)


def test_prefix_weight_needs_per_step_supervision() -> None:
    with pytest.raises(ConfigError, match="prefix_weight=1 needs supervise"):
        load_iin_train_config(None, prefix_weight=1.0, supervise="end")
    with pytest.raises(ConfigError, match="prefix_weight"):
        load_iin_train_config(None, prefix_weight=-0.5, supervise="both")
    assert load_iin_train_config(None, prefix_weight=0.5, supervise="both").prefix_weight == 0.5


def test_last_readout_is_the_output_at_the_last_valid_step() -> None:
    v = torch.tensor([[[1.0], [3.0], [5.0], [100.0]], [[2.0], [-50.0], [4.0], [6.0]],
                      [[7.0], [8.0], [9.0], [10.0]]])
    mask = torch.tensor([[True, True, True, False], [True, False, True, True],
                         [False, False, False, False]])
    torch.testing.assert_close(last_valid(v, mask)[:, 0], torch.tensor([5.0, 6.0, 0.0]))
    torch.testing.assert_close(last_valid(v)[:, 0], torch.tensor([100.0, 6.0, 10.0]))
    torch.testing.assert_close(readout(v, mask, "last"), last_valid(v, mask))
    torch.testing.assert_close(readout(v, mask, "mean"), running_average(v, mask))
    # the estimate after each step: the output itself, or the prefix mean
    torch.testing.assert_close(prefix_readout(v, mask, "last"), v)
    torch.testing.assert_close(prefix_readout(v, mask, "mean"), prefix_average(v, mask))


@pytest.mark.parametrize("loss", ["ce", "mse"])
def test_window_loss_with_the_last_readout(loss: str) -> None:
    """readout "last": the end loss is on the output at each window's last valid step, the
    every-step loss on every valid step's output; masked steps count for nothing."""
    net = tiny_net("lstm", readout="last")
    x, mask, mu, sigma = _batch(3)
    m_t, s_t, _ = net(x)
    end, m_hat = window_loss(net, x, mask, mu, sigma, loss)
    last = mask.sum(1) - 1  # masks here are a valid prefix
    rows = torch.arange(len(x))
    torch.testing.assert_close(m_hat, m_t[rows, last])
    dist = net.spec.space().dist

    def value(m_p: torch.Tensor, s_p: torch.Tensor, tm: torch.Tensor, ts_: torch.Tensor) -> torch.Tensor:
        if loss == "mse":
            return ((m_p - tm) ** 2).sum(-1) + ((s_p - ts_) ** 2).sum(-1)
        return dist.torch_cross_entropy((tm, ts_), (m_p, s_p)).sum(-1)

    torch.testing.assert_close(end, value(m_t[rows, last], s_t[rows, last], mu, sigma).mean())
    every, _ = window_loss(net, x, mask, mu, sigma, loss, supervise="every_step")
    per = value(m_t, s_t, mu[:, None], sigma[:, None])
    w = mask.to(per.dtype)
    torch.testing.assert_close(every, (per * w).sum() / w.sum())
    # not the mean readout's numbers
    mean_net = tiny_net("lstm")
    mean_end, _ = window_loss(mean_net, x, mask, mu, sigma, loss)
    assert not torch.isclose(mean_end, end)
    x2 = x.clone()
    x2[0, 3:] = 50.0
    x2[4, 1:] = -50.0
    for sup in ("end", "every_step", "both"):
        a, _ = window_loss(net, x, mask, mu, sigma, loss, supervise=sup)
        b, _ = window_loss(net, x2, mask, mu, sigma, loss, supervise=sup)
        torch.testing.assert_close(a, b)


def test_last_readout_needs_an_lstm_and_no_averaging_window() -> None:
    with pytest.raises(ModelError, match="readout 'last' needs arch 'lstm'"):
        IINSpec(arch="ff", readout="last")
    with pytest.raises(ModelError, match="readout 'median'; valid: mean, last"):
        IINSpec(readout="median")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="readout 'last' needs arch 'lstm'"):
        load_iin_train_config(None, arch="ff", readout="last")
    net = tiny_net(readout="last")
    with pytest.raises(ValueError, match="window=5.*readout 'last'"):
        OnlineIIN(net, window=5)
    ts = pairs_from_frame(make_frame([6], seed=1))
    with pytest.raises(ValueError, match="window=5.*readout 'last'"):
        infer_sequences(net, ts, window=5)


@pytest.mark.parametrize("loss", ["ce", "mse"])
def test_both_supervision_is_end_plus_every_step(loss: str) -> None:
    """supervise="both" = the end-of-window loss + the every-step loss, masks respected."""
    net = tiny_net("lstm")
    x, mask, mu, sigma = _batch(2)
    both, m_both = window_loss(net, x, mask, mu, sigma, loss, supervise="both")
    end, m_end = window_loss(net, x, mask, mu, sigma, loss)
    every, _ = window_loss(net, x, mask, mu, sigma, loss, supervise="every_step")
    torch.testing.assert_close(both, end + every)
    torch.testing.assert_close(m_both, m_end)
    assert float(every) > 0 and float(end) > 0


@pytest.mark.parametrize("arch", ["lstm", "ff"])
@pytest.mark.parametrize("loss", ["ce", "mse"])
def test_gradients_reach_every_parameter(arch: str, loss: str) -> None:
    net = tiny_net(arch).train()
    x, mask, mu, sigma = _batch(1)
    val, _ = window_loss(net, x, mask, mu, sigma, loss)
    val.backward()
    params = list(net.named_parameters())
    assert params
    for name, p in params:
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert float(p.grad.abs().max()) > 0.0, name


# ------------------------------------------------------------------ trajectories and windows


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


# ------------------------------------------------------------------ save / load


@pytest.mark.parametrize("arch", ["lstm", "ff"])
def test_save_load_round_trip(tmp_path: Path, arch: str) -> None:
    torch.manual_seed(3)
    spec = IINSpec(arch=arch, hidden=8, layers=2,  # type: ignore[arg-type]
                   low=-1.0, high=2.0, sigma_high=0.5, readout="last" if arch == "lstm" else "mean",
                   obs_names=tuple(f"o{i}" for i in range(OBS_DIM)), action_names=("accel", "lane"))
    net = IINNet(spec, np.arange(D, dtype=np.float32), np.linspace(1, 2, D)).eval()
    path = save_iin(net, tmp_path / "model", extra={"epoch": 4})
    assert path == tmp_path / "model" / "iin.pt" and path.is_file()
    for where in (tmp_path / "model", path):
        back = load_iin(where)
        assert back.spec == spec
        assert back.extra == {"epoch": 4}
        assert not back.training
        x = torch.randn(3, 6, D)
        m1, s1, _ = net(x)
        m2, s2, _ = back(x)
        torch.testing.assert_close(m2, m1, rtol=0, atol=0)
        torch.testing.assert_close(s2, s1, rtol=0, atol=0)
    # a .pt path is written as given
    assert save_iin(net, tmp_path / "other.pt") == tmp_path / "other.pt"
    assert load_iin(tmp_path / "other.pt").spec == spec


def _one_line_model_error(path: Path, match: str) -> None:
    with pytest.raises(ModelError, match=match) as exc:
        load_iin(path)
    assert "\n" not in str(exc.value)


def test_load_errors_are_one_line_model_errors(tmp_path: Path) -> None:
    _one_line_model_error(tmp_path / "nope", "not found")
    empty = tmp_path / "empty"
    empty.mkdir()
    _one_line_model_error(empty, r"no iin\.pt in that directory")
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "iin.pt").write_bytes(b"this is not a torch file\n" * 10)
    _one_line_model_error(garbage, "cannot be read")
    foreign = tmp_path / "foreign.pt"
    torch.save({"format": "something-else/3", "weights": torch.zeros(2)}, foreign)
    _one_line_model_error(foreign, "not a charsim IIN model")


def test_check_compatible() -> None:
    net = tiny_net()
    check_compatible(net, OBS_DIM, ACT_DIM)
    with pytest.raises(ModelError, match="20 observation \\+ 2 action.*has 19 \\+ 2"):
        check_compatible(net, OBS_DIM - 1, ACT_DIM)
    with pytest.raises(ModelError):
        check_compatible(net, OBS_DIM, 3)
    df = make_frame([4, 5]).drop(columns=["obs_19"])
    with pytest.raises(ModelError, match="19 \\+ 2"):
        infer_sequences(net, pairs_from_frame(df))


# ------------------------------------------------------------------ online == offline


def _stream(ts, enter: list[int]) -> list[list[tuple[int, int]]]:
    """Per global step, the (trajectory, row-in-trajectory) pairs present."""
    horizon = max(e + int(n) for e, n in zip(enter, ts.lengths))
    return [[(k, t - e) for k, e in enumerate(enter) if e <= t < e + int(ts.lengths[k])]
            for t in range(horizon)]


@pytest.mark.parametrize("arch,window,how,shuffle", [("lstm", None, "mean", True), ("lstm", 5, "mean", True),
                                                      ("ff", None, "mean", True), ("ff", 5, "mean", True),
                                                      ("lstm", None, "last", True),
                                                      ("lstm", None, "mean", False)])
def test_online_matches_offline(arch: str, window: int | None, how: str, shuffle: bool) -> None:
    """Online = offline, the vehicles entering and leaving; in any order each step, or
    (``shuffle`` False) in a fixed order, where the slots of an unchanged set of vehicles
    are reused from the step before."""
    lengths = [9, 3, 17, 1, 12, 6, 14]
    enter = [0, 0, 2, 3, 3, 8, 11]
    ts = pairs_from_frame(make_frame(lengths, seed=4))
    net = tiny_net(arch, seed=5, layers=2 if arch == "lstm" else 1, readout=how)
    mu_off, sg_off = infer_sequences(net, ts, window=window, batch=3)
    if how == "last":  # the estimate after each step is that step's output
        per_step = np.concatenate([net(torch.from_numpy(ts.x[a:a + n][None]))[0][0].detach().numpy()
                                   for a, n in zip(ts.starts, ts.lengths)])
        np.testing.assert_allclose(mu_off, per_step, atol=1e-6)
        mean_mu, _ = infer_sequences(tiny_net(arch, seed=5, layers=2), ts)
        assert np.abs(mean_mu - mu_off).max() > 1e-3
    online = OnlineIIN(net, window=window, capacity=2)
    rng = np.random.default_rng(0)
    got_mu = np.full_like(mu_off, np.nan)
    got_sg = np.full_like(sg_off, np.nan)
    max_active = 0
    for t, present in enumerate(_stream(ts, enter)):
        if shuffle:
            present = [present[i] for i in rng.permutation(len(present))]  # any order
        ids = [f"veh{k}" for k, _ in present]
        rows = np.array([ts.starts[k] + r for k, r in present], dtype=np.int64)
        m, s = online.update(ids, ts.x[rows])
        assert m.shape == (len(ids), N_CHAR)
        got_mu[rows] = m
        got_sg[rows] = s
        max_active = max(max_active, len(online.active))
        # vehicles whose last step this was leave
        online.finish([f"veh{k}" for k, r in present if r == ts.lengths[k] - 1])
    assert max_active > 2  # the slots had to grow
    assert online.active == []
    np.testing.assert_allclose(got_mu, mu_off, rtol=0, atol=1e-5)
    np.testing.assert_allclose(got_sg, sg_off, rtol=0, atol=1e-5)
    # finish() kept each vehicle's last running average
    ests = online.estimates()
    assert sorted(ests) == sorted(f"veh{k}" for k in range(len(lengths)))
    for k, n in enumerate(lengths):
        e = online.estimate(f"veh{k}")
        assert isinstance(e, Estimate) and e.steps == n
        last = ts.starts[k] + n - 1
        np.testing.assert_allclose(e.mu, mu_off[last], atol=1e-5)
        np.testing.assert_allclose(e.sigma, sg_off[last], atol=1e-5)


@torch.no_grad()
def test_online_window_differs_from_full_average_after_window_steps() -> None:
    ts = pairs_from_frame(make_frame([12], seed=2))
    net = tiny_net(seed=2)
    full, _ = infer_sequences(net, ts)
    win, _ = infer_sequences(net, ts, window=5)
    np.testing.assert_allclose(win[:5], full[:5], atol=1e-12)
    assert np.abs(win[5:] - full[5:]).max() > 1e-4
    # the windowed value is the mean of the last 5 per-step outputs
    per_step, _, _ = net(torch.from_numpy(ts.x[None]))
    np.testing.assert_allclose(win[11], per_step[0, 7:12].double().mean(0).numpy(), atol=1e-6)


def test_online_update_rejects_a_vehicle_twice_in_one_step() -> None:
    ts = pairs_from_frame(make_frame([4], seed=7))
    online = OnlineIIN(tiny_net(seed=7), capacity=2)
    online.update(["a", "b"], ts.x[:2])
    online.update(["a", "b"], ts.x[:2])  # the same vehicles again: fine
    with pytest.raises(ValueError, match="same vehicle id twice"):
        online.update(["a", "a"], ts.x[:2])
    with pytest.raises(ValueError, match="shape"):
        online.update(["a", "b"], ts.x[:3])


def test_reentering_vehicle_starts_from_a_fresh_state() -> None:
    ts = pairs_from_frame(make_frame([6, 4], seed=7))
    net = tiny_net(seed=7)
    mu_off, sg_off = infer_sequences(net, ts)
    online = OnlineIIN(net, capacity=1)
    assert online.estimate("car") is None
    for r in range(6):
        online.update(["car"], ts.x[r:r + 1])
    online.finish(["car", "never-seen"])  # unknown ids are ignored
    first = online.estimate("car")
    assert first is not None and first.steps == 6
    np.testing.assert_allclose(first.mu, mu_off[5], atol=1e-5)
    assert online.active == []
    # the same id comes back driving trajectory 1: a fresh state, not a continuation
    m, s = online.update(["car"], ts.x[6:7])
    np.testing.assert_allclose(m[0], mu_off[6], atol=1e-5)
    np.testing.assert_allclose(s[0], sg_off[6], atol=1e-5)
    e = online.estimate("car")
    assert e is not None and e.steps == 1
    assert online.estimates()["car"].steps == 1
    for r in range(7, 10):
        online.update(["car"], ts.x[r:r + 1])
    e = online.estimate("car")
    assert e is not None and e.steps == 4
    np.testing.assert_allclose(e.mu, mu_off[9], atol=1e-5)
    # an empty step is allowed
    m0, s0 = online.update([], np.zeros((0, D)))
    assert m0.shape == (0, N_CHAR) and s0.shape == (0, N_CHAR)
    with pytest.raises(ValueError, match="window=0"):
        OnlineIIN(net, window=0)


# ------------------------------------------------------------------ end to end


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A tiny IIN trained on data whose pairs carry the character (~1 s; held-out
    mse_ratio 0.03-0.07 over training seeds 0-5, the test needs < 0.5)."""
    root = tmp_path_factory.mktemp("iin")
    data = root / "train.parquet"
    make_frame([40] * 60, seed=0, easy=True).to_parquet(data)
    out = root / "model"
    cfg = IINTrainConfig(hidden=16, length=20, epochs=6, batches_per_epoch=30, batch=32,
                         val_windows=128, lr=1e-2, noise=0.02, max_minutes=1.0, seed=0)
    reports: list[dict] = []
    summary = train_iin(data, cfg, out, report=reports.append)
    return {"data": data, "out": out, "cfg": cfg, "summary": summary, "reports": reports}


def test_training_writes_its_outputs(trained: dict) -> None:
    out, cfg, summary = trained["out"], trained["cfg"], trained["summary"]
    assert sorted(p.name for p in out.iterdir()) == ["iin.pt", "train.yaml", "training.json"]
    assert summary["trajectories"] == {"train": 54, "val": 6}
    assert summary["rows"] == {"train": 54 * 40, "val": 6 * 40}
    assert 1 <= summary["epochs_run"] <= cfg.epochs
    assert len(summary["history"]) == summary["epochs_run"]
    assert 0 <= summary["best_epoch"] < summary["epochs_run"]
    assert summary["val_loss"] == min(h["val_loss"] for h in summary["history"])
    assert summary["interrupted"] is False
    assert summary["val_accuracy"] > summary["val_prior_accuracy"]
    batch_reports = [r for r in trained["reports"] if "batch" in r]
    assert len(batch_reports) == summary["epochs_run"] * cfg.batches_per_epoch
    assert all(np.isfinite(r["loss"]) for r in batch_reports)
    on_disk = json.loads((out / "training.json").read_text())
    assert on_disk["best_epoch"] == summary["best_epoch"]
    assert on_disk["val_loss"] == pytest.approx(summary["val_loss"])
    written = yaml.safe_load((out / "train.yaml").read_text())
    assert written["data"] == str(trained["data"])
    assert written["hidden"] == 16 and written["length"] == 20 and written["loss"] == "ce"
    net = load_iin(out)
    assert net.spec.hidden == 16 and net.spec.arch == "lstm"
    assert net.spec.space() == CharacterSpace()  # no metadata: the default space
    assert net.extra["epoch"] == summary["best_epoch"]


def test_trained_iin_beats_the_prior_on_held_out_data(trained: dict, tmp_path: Path) -> None:
    net = load_iin(trained["out"])
    test = tmp_path / "test.parquet"
    make_frame([40] * 20, seed=99, easy=True).to_parquet(test)
    ts = read_pairs(test)
    (res,) = evaluate(net, ts, [20], n=300)
    assert res["l"] == 20 and res["n"] == 300
    assert res["mse_ratio"] < 0.5
    assert res["accuracy_mean"] > res["prior_accuracy_mean"]
    # the same evaluation twice gives the same numbers (seeded windows and noise)
    (again,) = evaluate(net, ts, [20], n=300)
    assert again["mse"] == res["mse"]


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


# ------------------------------------------------------------------ bad input


def test_negative_noise_is_rejected() -> None:
    with pytest.raises(pydantic.ValidationError):
        IINTrainConfig(noise=-1)
    with pytest.raises(ConfigError, match="noise"):
        load_iin_train_config(None, noise=-1.0)
    with pytest.raises(ConfigError, match="noise_action"):
        load_iin_train_config(None, noise_action=-0.5)
    assert load_iin_train_config(None, noise=0.1).noise == 0.1
    assert IINTrainConfig().window == 200 and IINTrainConfig(arch="ff").window == 1


def test_train_config_from_yaml(tmp_path: Path) -> None:
    p = tmp_path / "iin.yaml"
    p.write_text("data: somewhere.parquet\nhidden: 16\nnoise: 0.05\n")
    cfg = load_iin_train_config(p, hidden=32, lr=None)
    assert (cfg.hidden, cfg.noise, cfg.lr) == (32, 0.05, 2e-3)
    p.write_text("hidden: 16\nunknown_knob: 3\n")
    with pytest.raises(ConfigError, match="unknown_knob"):
        load_iin_train_config(p)
    with pytest.raises(ConfigError, match="IIN training config .*missing.yaml' does not exist"):
        load_iin_train_config(tmp_path / "missing.yaml")


TINY = IINTrainConfig(hidden=8, length=5, epochs=1, batches_per_epoch=2, batch=4, val_windows=8)


def test_train_on_a_missing_dataset(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        train_iin(tmp_path / "missing.parquet", TINY, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_train_on_a_non_parquet_file(tmp_path: Path) -> None:
    bad = tmp_path / "data.parquet"
    bad.write_text("traj_id,step\n1,2\n")
    with pytest.raises(ConfigError, match="not a parquet file"):
        train_iin(bad, TINY, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_train_on_a_parquet_without_obs_columns(tmp_path: Path) -> None:
    path = tmp_path / "data.parquet"
    df = make_frame([5, 5])
    df.drop(columns=[f"obs_{j}" for j in range(OBS_DIM)]).to_parquet(path)
    with pytest.raises(ConfigError, match=r"obs_\*"):
        train_iin(path, TINY, tmp_path / "out")
    df.drop(columns=["c_sigma_2"]).to_parquet(path)
    with pytest.raises(ConfigError, match="c_sigma_2"):
        train_iin(path, TINY, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_kl_loss_needs_positive_c_sigma(tmp_path: Path) -> None:
    path = tmp_path / "det.parquet"
    make_frame([6] * 4, sigma=(0.0, 0.0)).to_parquet(path)
    cfg = TINY.model_copy(update={"loss": "kl"})
    with pytest.raises(ConfigError, match="loss 'kl' needs c_sigma > 0"):
        train_iin(path, cfg, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    # cross-entropy accepts deterministic characters
    summary = train_iin(path, TINY, tmp_path / "out")
    assert np.isfinite(summary["val_loss"])


def test_train_into_a_non_empty_directory(tmp_path: Path) -> None:
    path = tmp_path / "data.parquet"
    make_frame([6] * 4).to_parquet(path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(ConfigError, match="not empty"):
        train_iin(path, TINY, out)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    assert (out / "notes.txt").read_text() == "keep me"
    # with overwrite it trains there
    train_iin(path, TINY, out, overwrite=True)
    assert (out / "iin.pt").is_file()


def test_mixed_window_lengths(trained: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """length_min: each batch draws its length from [length_min, length]; validation stays
    at length; length_min > length is refused naming both."""
    from charsim.iin.data import TrajectorySet

    seen: list[int] = []
    orig = TrajectorySet.sample_index

    def spy(self, rng, batch, length, min_length=1):  # noqa: ANN001, ANN202
        seen.append(int(length))
        return orig(self, rng, batch, length, min_length)

    monkeypatch.setattr(TrajectorySet, "sample_index", spy)
    cfg = IINTrainConfig(hidden=8, length=20, length_min=3, epochs=1, batches_per_epoch=40,
                         batch=8, val_windows=16)
    train_iin(trained["data"], cfg, tmp_path / "m")
    val, batches = seen[0], seen[1:]
    assert val == 20 and len(batches) == 40
    assert min(batches) >= 3 and max(batches) <= 20 and len(set(batches)) > 5
    with pytest.raises(ConfigError, match="length_min=30 > length=20"):
        load_iin_train_config(None, length=20, length_min=30)


def _max_weight_change(a: IINNet, b: IINNet) -> float:
    return max(float((pa - pb).detach().abs().max()) for pa, pb in zip(a.parameters(), b.parameters()))


def test_init_fine_tunes_a_saved_iin_and_ema_averages_the_weights(trained: dict, tmp_path: Path) -> None:
    """init starts from the saved weights (the first validation equals the saved net's
    loss after one tiny step); ema saves the averaged net, which a decay near 1 keeps at
    the starting weights while plain steps move them; another architecture is refused."""
    start = load_iin(trained["out"])
    base = trained["cfg"].model_copy(update={"init": str(trained["out"]), "epochs": 1,
                                             "batches_per_epoch": 5, "lr": 1e-2})
    train_iin(trained["data"], base, tmp_path / "plain")
    moved = _max_weight_change(load_iin(tmp_path / "plain"), start)
    assert moved > 1e-3
    ema = base.model_copy(update={"ema": 0.999999})
    summary = train_iin(trained["data"], ema, tmp_path / "ema")
    kept = _max_weight_change(load_iin(tmp_path / "ema"), start)
    assert kept < 1e-3 * moved
    # the averaged net at the start is the trained one: as good on validation
    assert summary["val_accuracy"] == pytest.approx(trained["summary"]["val_accuracy"], abs=0.02)
    assert yaml.safe_load((tmp_path / "ema" / "train.yaml").read_text())["ema"] == 0.999999
    with pytest.raises(ConfigError, match=r"another architecture: hidden=16 \(config: 8\)"):
        train_iin(trained["data"], base.model_copy(update={"hidden": 8}), tmp_path / "h8")
    assert not (tmp_path / "h8").exists()  # refused before anything is written
    with pytest.raises(ModelError, match="missing"):
        train_iin(trained["data"], base.model_copy(update={"init": str(tmp_path / "missing")}),
                  tmp_path / "m")
    with pytest.raises(ConfigError, match="ema"):
        load_iin_train_config(None, ema=1.0)


def test_training_with_every_step_supervision(trained: dict, tmp_path: Path) -> None:
    """supervise: every_step trains, records the option, beats the prior at a short window
    and at the full one; an unknown value is refused naming the valid ones."""
    cfg = trained["cfg"].model_copy(update={"supervise": "every_step"})
    out = tmp_path / "es"
    summary = train_iin(trained["data"], cfg, out)
    assert summary["val_accuracy"] > summary["val_prior_accuracy"]
    assert yaml.safe_load((out / "train.yaml").read_text())["supervise"] == "every_step"
    net = load_iin(out)
    test = tmp_path / "test.parquet"
    make_frame([40] * 20, seed=99, easy=True).to_parquet(test)
    for res in evaluate(net, read_pairs(test), [2, 20], n=200):
        assert res["mse_ratio"] < 0.6, res
    with pytest.raises(ConfigError, match="supervise"):
        load_iin_train_config(None, supervise="sometimes")


def test_training_with_the_last_readout(trained: dict, tmp_path: Path) -> None:
    """readout: last trains, is saved with the model and recorded in train.yaml, and the
    model's held-out estimates (its latest outputs) beat the prior at a short and the full
    window."""
    cfg = trained["cfg"].model_copy(update={"readout": "last", "supervise": "both"})
    out = tmp_path / "last"
    summary = train_iin(trained["data"], cfg, out)
    assert summary["val_accuracy"] > summary["val_prior_accuracy"]
    assert yaml.safe_load((out / "train.yaml").read_text())["readout"] == "last"
    net = load_iin(out)
    assert net.spec.readout == "last"
    test = tmp_path / "test.parquet"
    make_frame([40] * 20, seed=99, easy=True).to_parquet(test)
    for res in evaluate(net, read_pairs(test), [2, 20], n=200):
        assert res["mse_ratio"] < 0.6, res


@pytest.mark.parametrize("arch,extra", [("lstm", {}), ("lstm", {"layers": 2, "encoder": 1}),
                                        ("lstm", {"decision_repeat": 5}), ("ff", {"layers": 2})])
def test_single_step_equals_the_sequence_forward(arch: str, extra: dict) -> None:
    """IINNet.step (the online fast path: torch.lstm_cell per layer) = forward, step by step."""
    torch.manual_seed(0)
    spec = IINSpec(arch=arch, hidden=8, **extra)  # type: ignore[arg-type]
    d = spec.in_dim
    net = IINNet(spec, np.linspace(-1, 1, d).astype(np.float32), np.linspace(1, 2, d)).eval()
    x = torch.randn(3, 12, d)
    dec = torch.rand(3, 12) < 0.3 if spec.uses_decisions else None
    with torch.inference_mode():
        mu, sigma, _ = net(x, decision=dec)
        state = None
        for t in range(12):
            m_t, s_t, state = net.step(x[:, t], state, decision=None if dec is None else dec[:, t])
            assert torch.allclose(m_t, mu[:, t], atol=1e-6) and torch.allclose(s_t, sigma[:, t], atol=1e-6)
        if arch == "lstm":
            assert state[0].shape == (spec.layers, 3, 8)
            _, _, full = net(x, decision=dec)
            assert torch.allclose(state[0], full[0], atol=1e-6) and torch.allclose(state[1], full[1], atol=1e-6)


@pytest.mark.parametrize("arch,extra", [("lstm", {}), ("lstm", {"layers": 2, "encoder": 1}),
                                        ("lstm", {"decision_repeat": 5}), ("ff", {"layers": 2}),
                                        ("lstm", {"family": "poisson", "low": 0.5, "high": 4.0})])
def test_numpy_step_kernel_equals_the_torch_step(arch: str, extra: dict) -> None:
    """StepKernel (the online path's NumPy step) = IINNet.step to float32 rounding."""
    from charsim.iin.kernel import StepKernel

    torch.manual_seed(1)
    spec = IINSpec(arch=arch, hidden=8, **extra)  # type: ignore[arg-type]
    d = spec.in_dim
    net = IINNet(spec, np.linspace(-1, 1, d).astype(np.float32), np.linspace(1, 2, d)).eval()
    with torch.no_grad():  # large weights: saturated gates and softplus far from 0 are covered
        for p in net.parameters():
            p.mul_(4.0)
    kern = StepKernel(net)
    assert kern.recurrent == (arch == "lstm")
    x = 3.0 * np.random.default_rng(2).standard_normal((4, 15, d)).astype(np.float32)
    dec = np.random.default_rng(3).random((4, 15)) < 0.3 if spec.uses_decisions else None
    st_t, st_k = None, None
    with torch.inference_mode():
        for t in range(15):
            d_t = None if dec is None else dec[:, t]
            m_t, s_t, st_t = net.step(torch.from_numpy(x[:, t]), st_t,
                                      decision=None if d_t is None else torch.from_numpy(d_t).reshape(4, 1))
            out, st_k = kern(x[:, t], st_k, d_t)
            assert out.dtype == np.float32 and out.shape == (4, 2 * net.n)
            np.testing.assert_allclose(out[:, :net.n], m_t.numpy(), rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(out[:, net.n:], s_t.numpy(), rtol=1e-5, atol=1e-5)
            if arch == "lstm":
                np.testing.assert_allclose(st_k[0], st_t[0].numpy(), atol=1e-5)
                np.testing.assert_allclose(st_k[1], st_t[1].numpy(), rtol=1e-5, atol=1e-5)
            else:
                assert st_k is None
    if spec.uses_decisions:
        with pytest.raises(ValueError, match="decision"):
            kern(x[:, 0], None, None)


# ------------------------------------------------------------------ policy inputs


def _policy_net() -> IINNet:
    from charsim.iin.train import anchor_characters

    torch.manual_seed(0)
    spec = IINSpec(arch="lstm", obs_dim=5, act_dim=2, hidden=8, encoder=1, decision_repeat=3,
                   readout="last", policy_layers=(11, 16, 2),
                   policy_anchors=anchor_characters(CharacterSpace(), 9))
    net = IINNet(spec).eval()
    for p in net.policy.parameters():  # type: ignore[union-attr]
        torch.nn.init.normal_(p)
    return net


@pytest.mark.parametrize("encoder,mean", [(1, 0.0), (0, 0.0), (1, 2.0e4)])
def test_kernel_folds_the_inputs_into_the_first_layer_exactly(encoder: int, mean: float) -> None:
    """StepKernel folds the normalisation, the decision flag and the tiled action of the
    policy residuals into its first layer (a relu encoder or, without one, the LSTM); a
    feature whose mean is large against its std is centred instead of folded (the folded
    bias would cancel in float32): both give the torch step's numbers."""
    from charsim.iin.kernel import StepKernel
    from charsim.iin.train import anchor_characters

    torch.manual_seed(4)
    spec = IINSpec(arch="lstm", obs_dim=5, act_dim=2, hidden=8, encoder=encoder, decision_repeat=3,
                   readout="last", policy_layers=(11, 16, 2),
                   policy_anchors=anchor_characters(CharacterSpace(), 9))
    x_mean = np.linspace(-1, 1, 7).astype(np.float32)
    x_mean[2] = mean
    x_std = np.linspace(0.5, 2, 7).astype(np.float32)
    net = IINNet(spec, x_mean, x_std).eval()
    for p in net.policy.parameters():  # type: ignore[union-attr]
        torch.nn.init.normal_(p)
    kern = StepKernel(net)
    assert (kern.center is None) == (mean == 0.0)
    x = torch.randn(3, 10, 7) * 2.0
    x[..., 2] += mean
    d = torch.rand(3, 10) < 0.4
    with torch.no_grad():
        m, s, _ = net(x, decision=d)
    st, outs = None, []
    for t in range(10):
        o, st = kern(x[:, t].numpy(), st, d[:, t].numpy())
        outs.append(o)
    out = np.stack(outs, 1)
    np.testing.assert_allclose(out[..., :3], m.numpy(), atol=1e-5)
    np.testing.assert_allclose(out[..., 3:], s.numpy(), atol=1e-5)


def test_policy_inputs_hold_the_action_of_the_last_decision() -> None:
    """The residual at step t is ã_t − Π(õ_d): d the last decision step at or before t (the
    window's first step counts as one); the policy is frozen (no trainable weights)."""
    net = _policy_net()
    x = torch.randn(2, 7, 7)
    dec = torch.tensor([[1, 0, 0, 1, 0, 0, 1], [0, 0, 1, 0, 0, 0, 0]], dtype=torch.bool)
    res, held = net._policy_residuals(x, dec, None)
    acts = net.policy_actions(x[..., :5].reshape(-1, 5)).reshape(2, 7, -1)
    d_of = [[0, 0, 0, 3, 3, 3, 6], [0, 0, 2, 2, 2, 2, 2]]
    for b in range(2):
        for t in range(7):
            want = x[b, t, 5:].repeat(9) - acts[b, d_of[b][t]]
            torch.testing.assert_close(res[b, t], want)
    torch.testing.assert_close(held, acts[[0, 1], [6, 2]])
    assert all(not p.requires_grad for p in net.policy.parameters())  # type: ignore[union-attr]
    # observations are clipped to the policy's bounds before it sees them
    net.policy_low[:5] = -0.1
    net.policy_high[:5] = 0.1
    far = net.policy_actions(torch.full((1, 5), 50.0))
    torch.testing.assert_close(far, net.policy_actions(torch.full((1, 5), 0.1)))


def test_policy_input_net_steps_online_as_offline_and_reloads(tmp_path: Path) -> None:
    from charsim.iin.kernel import StepKernel

    net = _policy_net()
    x = torch.randn(4, 12, 7)
    d = torch.zeros(4, 12, dtype=torch.bool)
    d[:, ::3] = True
    d[1, 0] = False  # a vehicle first seen between two decisions
    with torch.no_grad():
        m, _, st = net(x, decision=d)
        assert len(st) == 3 and st[2].shape == (4, 18)
        state, outs = None, []
        for t in range(12):
            mu, _, state = net.step(x[:, t], state, decision=d[:, t])
            outs.append(mu)
        torch.testing.assert_close(torch.stack(outs, 1), m, atol=1e-5, rtol=0)
        m1, _, s1 = net(x[:, :5], decision=d[:, :5])  # the held actions are carried
        m2, _, _ = net(x[:, 5:], s1, decision=d[:, 5:])
        torch.testing.assert_close(torch.cat([m1, m2], 1), m, atol=1e-5, rtol=0)
    k, kst, kout = StepKernel(net), None, []
    for t in range(12):
        o, kst = k(x[:, t].numpy(), kst, d[:, t].numpy())
        kout.append(o[:, :3])
    np.testing.assert_allclose(np.stack(kout, 1), m.numpy(), atol=1e-5)
    for row in range(4):  # one vehicle at a time: the kernel's B = 1 path
        kst, kout = None, []
        for t in range(12):
            o, kst = k(x[row:row + 1, t].numpy(), kst, d[row:row + 1, t].numpy())
            kout.append(o[0, :3])
        np.testing.assert_allclose(np.stack(kout), m[row].numpy(), atol=1e-5)
    online = OnlineIIN(net, capacity=1)  # grows: the held actions move with the slots
    for t in range(12):
        ids = ["a"] if t < 4 else ["a", "late"]
        rows = [0] if t < 4 else [0, 1]
        mu_on, _ = online.update(ids, x[rows, t].numpy(), d[rows, t].numpy())
    with torch.no_grad():
        late, _, _ = net(x[1:2, 4:], decision=d[1:2, 4:])  # its own window from step 4
    np.testing.assert_allclose(mu_on[0], m[0, -1].numpy(), atol=1e-5)
    np.testing.assert_allclose(mu_on[1], late[0, -1].numpy(), atol=1e-5)
    save_iin(net, tmp_path / "m")
    back = load_iin(tmp_path / "m")
    assert back.spec == net.spec
    with torch.no_grad():
        torch.testing.assert_close(back(x, decision=d)[0], m)


def test_policy_input_specs_are_checked() -> None:
    ok = dict(arch="lstm", obs_dim=5, act_dim=2, decision_repeat=3, policy_layers=(11, 16, 2),
              policy_anchors=((0.5,) * 6,))
    IINSpec(**ok)
    with pytest.raises(ModelError, match="decision flags"):
        IINSpec(**{**ok, "decision_repeat": 0})
    with pytest.raises(ModelError, match="need arch 'lstm'"):
        IINSpec(**{**ok, "arch": "ff"})
    with pytest.raises(ModelError, match=r"policy_layers \[12, 16, 2\]: need \[11, \.\.\., 2\]"):
        IINSpec(**{**ok, "policy_layers": (12, 16, 2)})
    with pytest.raises(ModelError, match="6 values each"):
        IINSpec(**{**ok, "policy_anchors": ((0.5,) * 3,)})
