"""The IIN network (charsim.iin.model): shapes, constrained outputs, readouts, the single-step path, save/load.

SUMO-free and small (hidden <= 16, a few dozen batches)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from charsim.errors import ConfigError, ModelError
from charsim.iin import IINNet, IINSpec, OnlineIIN, load_iin, save_iin
from charsim.iin.data import pairs_from_frame
from charsim.iin.infer import infer_sequences
from charsim.iin.model import (
    SIGMA_MIN,
    check_compatible,
    last_valid,
    prefix_readout,
    readout,
    running_average,
)
from charsim.iin.train import (
    load_iin_train_config,
    prefix_average,
)
from tests.iin_helpers import ACT_DIM, N_CHAR, OBS_DIM, D, make_frame, tiny_net  # noqa: F401

torch.set_num_threads(1)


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
    # the same net, the same bytes: the archive's records were named after the random
    # temporary file (`cmp` of two trainings with one seed failed)
    save_iin(net, tmp_path / "again", extra={"epoch": 4})
    assert (tmp_path / "again" / "iin.pt").read_bytes() == path.read_bytes()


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
