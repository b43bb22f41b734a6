"""Estimator inputs: the default decision cadence of flag-trained IINs, the online step's
input checks, and construction arguments, all as one-line ConfigErrors (tiny inputs)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from gymnasium import spaces as gym_spaces

from charsim.character import CharacterSpace
from charsim.errors import ConfigError
from charsim.estimators import VI, Estimator, IINEstimator, PolicyLikelihood, make_estimator
from charsim.iin.model import IINNet, IINSpec

torch.set_num_threads(1)

OBS_DIM, ACT_DIM, N = 20, 2, 3
D = OBS_DIM + ACT_DIM
REPEAT = 3


def tiny_iin(arch: str = "lstm", **spec: object) -> IINNet:
    torch.manual_seed(0)
    return IINNet(IINSpec(arch=arch, hidden=8, **spec)).eval()  # type: ignore[arg-type]


def tiny_policy_iin() -> IINNet:
    from charsim.iin.train import anchor_characters

    return tiny_iin("lstm", readout="last", decision_repeat=REPEAT, policy_layers=(26, 8, 2),
                    policy_anchors=anchor_characters(CharacterSpace(), 2))


class ToyActor(torch.nn.Module):
    def forward(self, inp: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        return torch.tanh(inp[:, :ACT_DIM] * inp[:, OBS_DIM:OBS_DIM + ACT_DIM])

    def set_training_mode(self, mode: bool) -> None:
        self.train(mode)


def toy_vi() -> VI:
    low = np.r_[np.full(OBS_DIM, -5.0), np.zeros(2 * N)].astype(np.float32)
    high = np.r_[np.full(OBS_DIM, 5.0), np.ones(N), np.full(N, 0.2)].astype(np.float32)
    pol = SimpleNamespace(policy=SimpleNamespace(actor=ToyActor()), observation_space=gym_spaces.Box(low, high),
                          action_space=gym_spaces.Box(-1.0, 1.0, (ACT_DIM,)))
    return VI(likelihood=PolicyLikelihood(pol, CharacterSpace()), per="point", k=2, samples=1)


ONLINE = {
    "iin_lstm": lambda: IINEstimator(tiny_iin("lstm")),
    "iin_lstm_flags": lambda: IINEstimator(tiny_iin("lstm", decision_repeat=REPEAT)),
    "iin_lstm_policy": lambda: IINEstimator(tiny_policy_iin()),
    "iin_ff": lambda: IINEstimator(tiny_iin("ff")),
    "iin_ff_flags": lambda: IINEstimator(tiny_iin("ff", decision_repeat=REPEAT)),
    "vi": toy_vi,
}


def windows(b: int = 2, ln: int = 7, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(b, ln, D)).astype(np.float32)


# ------------------------------------------------------------------ 1. decision=None


def cadence_decisions(mask: np.ndarray, repeat: int) -> np.ndarray:
    """The documented default: steps 0, repeat, 2 repeat, ... and each first valid step."""
    dec = np.zeros(mask.shape, dtype=bool)
    dec[:, ::repeat] = True
    dec[np.arange(len(mask)), np.argmax(mask, axis=1)] = True
    return dec


def test_a_late_first_valid_step_is_a_decision_too() -> None:
    est = ONLINE["iin_lstm_flags"]()
    x = windows(2, 8)
    mask = np.ones((2, 8), dtype=bool)
    mask[1, :4] = False  # window 1 starts at step 4: not on the cadence, yet its first choice
    assert np.flatnonzero(cadence_decisions(mask, REPEAT)[1]).tolist() == [0, 3, 4, 6]
    res = est.estimate(x, mask)
    np.testing.assert_array_equal(res.mu, est.estimate(x, mask, cadence_decisions(mask, REPEAT)).mu)
    est.reset(2)
    for t in range(8):
        mu, _ = est.step(x[:, t], mask[:, t])
    np.testing.assert_allclose(mu[0], res.mu[0], atol=1e-5)
    # window 1 online (invalid steps keep the state): window 1 alone from step 4, decisions
    # at its steps 4 (the first) and 6 (on the cadence)
    alone = est.estimate(x[1:, 4:], None, cadence_decisions(mask, REPEAT)[1:, 4:])
    np.testing.assert_allclose(mu[1], alone.mu[0], atol=1e-5)


def test_the_shipped_lstm_estimates_without_decision_flags() -> None:
    est = make_estimator("iin")
    assert est.net.spec.uses_decisions  # type: ignore[attr-defined]
    x = windows(2, 10)
    res = est.estimate(x)
    repeat = est.net.spec.decision_repeat  # type: ignore[attr-defined]
    flags = np.zeros((2, 10), dtype=bool)
    flags[:, ::repeat] = True
    np.testing.assert_array_equal(res.mu, est.estimate(x, decision=flags).mu)
    est.reset(2)
    for t in range(10):
        mu, sigma = est.step(x[:, t])
    np.testing.assert_allclose(mu, res.mu, atol=1e-5)
    np.testing.assert_allclose(sigma, res.sigma, atol=1e-5)


@pytest.mark.parametrize("key", ["iin_lstm_flags", "iin_lstm_policy", "iin_ff_flags"])
def test_flag_trained_iins_default_to_their_own_cadence(key: str) -> None:
    est = ONLINE[key]()
    x = windows(2, 7)
    mask = np.ones((2, 7), dtype=bool)
    mask[1, 5:] = False
    cadence = cadence_decisions(mask, REPEAT)
    res = est.estimate(x, mask)
    np.testing.assert_array_equal(res.mu, est.estimate(x, mask, cadence).mu)
    # the cadence, not "every step"
    assert not np.allclose(res.mu, est.estimate(x, mask, np.ones((2, 7), dtype=bool)).mu)
    est.reset(2)
    for t in range(7):
        mu, sigma = est.step(x[:, t], mask[:, t])  # no decision: the same cadence online
    np.testing.assert_allclose(mu, res.mu, atol=1e-5)
    np.testing.assert_allclose(sigma, res.sigma, atol=1e-5)


def test_the_online_cadence_restarts_at_reset() -> None:
    est = ONLINE["iin_lstm_flags"]()
    x = windows(1, 4)
    est.reset(1)
    for t in range(4):
        first, _ = est.step(x[:, t])
    est.reset(1)
    for t in range(4):
        again, _ = est.step(x[:, t])
    np.testing.assert_array_equal(first, again)


# ------------------------------------------------------------------ 2. online step() checks


@pytest.mark.parametrize("key", sorted(ONLINE))
@pytest.mark.parametrize("bad", ["nan", "inf"])
def test_a_non_finite_step_is_refused_and_does_not_poison_the_state(key: str, bad: str) -> None:
    est = ONLINE[key]()
    x = windows(2, 2)
    est.reset(2)
    est.step(x[:, 0])
    poisoned = x[:, 1].copy()
    poisoned[1, 4] = float(bad)
    with pytest.raises(ConfigError, match=r"x_t has a non-finite value \(NaN or inf\) in window 1"):
        est.step(poisoned)
    mu, sigma = est.step(x[:, 1])
    assert np.isfinite(mu).all() and np.isfinite(sigma).all()
    ref = ONLINE[key]()
    ref.reset(2)
    ref.step(x[:, 0])
    np.testing.assert_allclose(mu, ref.step(x[:, 1])[0], atol=1e-6)


@pytest.mark.parametrize("key", sorted(k for k in ONLINE if k.startswith("iin")))
def test_non_finite_values_of_windows_without_a_pair_are_ignored(key: str) -> None:
    est = ONLINE[key]()
    x = windows(2, 2)
    valid = np.array([True, False])
    est.reset(2)
    est.step(x[:, 0])
    pad = x[:, 1].copy()
    pad[1] = np.nan
    mu, sigma = est.step(pad, valid)
    assert np.isfinite(mu).all() and np.isfinite(sigma).all()
    mu2, _ = est.step(x[:, 1])
    assert np.isfinite(mu2).all()


@pytest.mark.parametrize("key", sorted(ONLINE))
@pytest.mark.parametrize("args, match", [
    (lambda x: (x[:, :5],), r"x_t has shape \(2, 5\); need \(B, D\) = \(2, 22\)"),
    (lambda x: (np.concatenate([x, x[:1]]),), r"x_t has shape \(3, 22\); need \(B, D\) = \(2, 22\)"),
    (lambda x: (x[0],), r"x_t has shape \(22,\); need \(B, D\)"),
    (lambda x: ("abc",), r"x_t must be a numeric \(B, D\) array"),
    (lambda x: (x, np.ones(3, dtype=bool)), r"valid has shape \(3,\); need \(B,\) = \(2,\)"),
    (lambda x: (x, np.ones((2, 1), dtype=bool)), r"valid has shape \(2, 1\); need \(B,\) = \(2,\)"),
    (lambda x: (x, None, np.ones(3, dtype=bool)), r"decision has shape \(3,\); need \(B,\) = \(2,\)"),
    (lambda x: (x, None, True), r"decision has shape \(\); need \(B,\) = \(2,\)"),
])
def test_malformed_steps_are_clear_errors(key: str, args, match: str) -> None:
    est = ONLINE[key]()
    est.reset(2)
    with pytest.raises(ConfigError, match=match):
        est.step(*args(windows(2, 1)[:, 0]))


@pytest.mark.parametrize("key", sorted(ONLINE))
def test_reset_needs_a_positive_integer_batch_and_step_needs_reset(key: str) -> None:
    with pytest.raises(RuntimeError, match=r"call reset\(batch\) before step\(\)"):
        ONLINE[key]().step(windows(1, 1)[:, 0])
    for bad in (0, -1, 1.5, "2"):
        with pytest.raises(ConfigError, match=rf"batch={bad!r}; need an integer >= 1"):
            ONLINE[key]().reset(bad)  # type: ignore[arg-type]


def test_a_subclass_implementing_the_step_hooks_gets_checked_inputs() -> None:
    seen: list = []

    class Last(Estimator):
        online = True
        in_dim = D

        def __init__(self) -> None:
            self.space = CharacterSpace()

        def _estimate(self, x, mask, decision):
            raise NotImplementedError

        def _reset(self, batch: int) -> None:
            seen.append(batch)

        def _step(self, x_t, valid, decision):
            seen.append((x_t.dtype, x_t.shape, valid, decision))
            return np.zeros((len(x_t), N)), np.zeros((len(x_t), N))

    est = Last()
    est.reset(2)
    est.step(windows(2, 1)[:, 0].astype(np.float64), [1, 0])
    assert seen[0] == 2 and seen[1][:2] == (np.float32, (2, D))
    assert seen[1][2].dtype == bool and seen[1][2].tolist() == [True, False] and seen[1][3] is None
    with pytest.raises(ConfigError, match="valid has shape"):
        est.step(windows(2, 1)[:, 0], [True])


def test_estimate_ignores_non_finite_padding() -> None:
    x = windows(2, 5)
    mask = np.ones((2, 5), dtype=bool)
    mask[0, 3:] = False
    ref = IINEstimator(tiny_iin("lstm")).estimate(x, mask)
    x[0, 3:] = np.nan
    res = IINEstimator(tiny_iin("lstm")).estimate(x, mask)
    np.testing.assert_allclose(res.mu, ref.mu, atol=1e-6)


# ------------------------------------------------------------------ 3. construction arguments


@pytest.mark.parametrize("kwargs, match", [
    ({"chunk": 0}, r"chunk=0; need an integer >= 1"),
    ({"chunk": -5}, r"chunk=-5; need an integer >= 1"),
    ({"chunk": 2.5}, r"chunk=2.5; need an integer >= 1"),
    ({"chunk": "8"}, r"chunk='8'; need an integer >= 1"),
    ({"arch": "gru"}, r"arch='gru' is unknown; valid: lstm \| ff"),
    ({"model": 3}, r"model=3; need an IINNet, a model directory or iin.pt path"),
])
def test_bad_iin_arguments_are_clear_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        make_estimator("iin", **kwargs)


@pytest.mark.parametrize("name", ["irc", "vi"])
@pytest.mark.parametrize("kwargs, match", [
    ({"noise_obs": "a"}, r"noise_obs='a'; need a finite noise std >= 0"),
    ({"noise_obs": None}, r"noise_obs=None; need a finite noise std >= 0"),
    ({"noise_act": "b"}, r"noise_act='b'; need a finite noise std >= 0"),
    ({"model_noise": "x"}, r"model_noise='x'; need a finite std > 0"),
    ({"lr": "0.1"}, r"lr='0.1'; need a finite number > 0"),
])
def test_bad_numeric_arguments_of_irc_and_vi_are_clear_errors(name: str, kwargs: dict, match: str) -> None:
    # (integers: k, samples, chunk, seed, ... were already checked; tests/test_estimators.py)
    with pytest.raises(ConfigError, match=match):
        make_estimator(name, **kwargs)

