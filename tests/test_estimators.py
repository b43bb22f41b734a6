"""Character estimators behind one interface: conformance of all four methods on a small
recorded trajectory, online = offline, IRC recovering a character and its likelihood
rising, VI's ELBO rising, the evidence grouping, reparameterised sampling, bad input.

The recorded dataset is one 40 s episode (seconds); IRC/VI run a few dozen iterations on a
few windows. The "easy synthetic case" uses a tiny hand-made policy whose actions pin the
character down, so recovery is checked to tight tolerances in milliseconds.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from gymnasium import spaces as gym_spaces

from charsim import datasets
from charsim.character import CharacterSpace, TruncNormFamily
from charsim.config import example_scenarios, load_config
from charsim.errors import ConfigError, RegistryError
from charsim.estimators import (
    ESTIMATORS,
    IRC,
    VI,
    EstimateResult,
    Estimator,
    IINEstimator,
    PolicyLikelihood,
    make_estimator,
    register_estimator,
)
from charsim.estimators.likelihood import decision_groups_np, decision_repeat, decision_rows
from charsim.estimators.reparam import rsample, truncnorm_rsample
from charsim.estimators.vi import truncnorm_entropy
from charsim.iin.data import TrajectorySet, read_pairs
from charsim.iin.model import IINNet, IINSpec

torch.set_num_threads(1)

OBS_DIM, ACT_DIM, N = 20, 2, 3
B, L = 6, 40


# ------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Windows of a short recorded policy dataset: x, mask, decision, true character."""
    out = tmp_path_factory.mktemp("est") / "d.parquet"
    datasets.generate(load_config(example_scenarios()["default"]), episodes=1, seed=5, out=out,
                      episode_s=40.0, min_steps=L, density=[600.0])
    ts = read_pairs(out)
    dec = decision_rows(ts.steps, ts.starts, decision_repeat(datasets.read_metadata(out)))
    rng = np.random.default_rng(0)
    idx, mask, traj = ts.sample_index(rng, B, L, min_length=L)
    mask = mask.copy()
    mask[0, L - 7:] = False  # one window shorter than L: padded at the end
    return {"ts": ts, "dec": dec, "x": ts.x[idx], "mask": mask, "decision": dec[idx], "idx": idx,
            "traj": traj, "path": out}


@pytest.fixture(scope="module")
def lik() -> PolicyLikelihood:
    return PolicyLikelihood(None, CharacterSpace())


def tiny_iin(arch: str, readout: str = "mean") -> IINNet:
    torch.manual_seed(0)
    return IINNet(IINSpec(arch=arch, hidden=8, readout=readout)).eval()  # type: ignore[arg-type]


def tiny_policy_iin() -> IINNet:
    """A tiny LSTM IIN with policy inputs (a random frozen 26-16-2 policy, 9 anchors)."""
    from charsim.iin.train import anchor_characters

    torch.manual_seed(0)
    spec = IINSpec(arch="lstm", hidden=8, readout="last", encoder=1, decision_repeat=5,
                   policy_layers=(26, 16, 2), policy_anchors=anchor_characters(CharacterSpace(), 9))
    return IINNet(spec).eval()


def all_methods(lik: PolicyLikelihood) -> dict[str, Estimator]:
    return {
        "iin_lstm": IINEstimator(tiny_iin("lstm")),
        "iin_lstm_last": IINEstimator(tiny_iin("lstm", "last")),
        "iin_lstm_policy": IINEstimator(tiny_policy_iin()),
        "iin_ff": IINEstimator(tiny_iin("ff")),
        "irc": IRC(likelihood=lik, k=8),
        "vi": VI(likelihood=lik, per="point", k=6, samples=2),
        "vi_traj": VI(likelihood=lik, per="trajectory", k=6, samples=2),
    }


class ToyActor(torch.nn.Module):
    """A policy whose actions pin the character down: a = tanh(W(o) c + 0.2 c_sigma)."""

    def forward(self, inp: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        o, c, s = inp[:, :OBS_DIM], inp[:, OBS_DIM:OBS_DIM + N], inp[:, OBS_DIM + N:]
        a0 = (o[:, 0:3] * c).sum(1) - 0.5 + 0.2 * s.sum(1)
        a1 = (o[:, 3:6] * c).sum(1) - 0.5
        return torch.tanh(torch.stack([a0, a1], dim=1))

    def set_training_mode(self, mode: bool) -> None:
        self.train(mode)


def toy_policy() -> SimpleNamespace:
    low = np.r_[np.full(OBS_DIM, -5.0), np.zeros(N), np.zeros(N)].astype(np.float32)
    high = np.r_[np.full(OBS_DIM, 5.0), np.ones(N), np.full(N, 0.2)].astype(np.float32)
    return SimpleNamespace(policy=SimpleNamespace(actor=ToyActor()),
                           observation_space=gym_spaces.Box(low, high),
                           action_space=gym_spaces.Box(-1.0, 1.0, (ACT_DIM,)))


def toy_windows(seed: int, b: int, ln: int, repeat: int = 5) -> tuple[np.ndarray, ...]:
    """Windows driven by the toy policy: decisions every ``repeat`` steps, actions held."""
    rng = np.random.default_rng(seed)
    mu = rng.uniform(0.05, 0.95, size=(b, N))
    sigma = rng.uniform(0.02, 0.18, size=(b, N))
    obs = rng.normal(size=(b, ln, OBS_DIM)).astype(np.float32)
    dec = np.zeros((b, ln), dtype=bool)
    dec[:, ::repeat] = True
    last = np.maximum.accumulate(np.where(dec, np.arange(ln)[None, :], 0), axis=1)
    inp = torch.cat([torch.from_numpy(obs), torch.from_numpy(
        np.repeat(np.concatenate([mu, sigma], 1)[:, None], ln, 1)).float()], dim=-1)
    with torch.no_grad():
        a = ToyActor()(inp.reshape(-1, inp.shape[-1])).reshape(b, ln, ACT_DIM).numpy()
    a = a[np.arange(b)[:, None], last]
    x = np.concatenate([obs, a], axis=-1).astype(np.float32)
    return x, np.ones((b, ln), dtype=bool), dec, mu, sigma


# ------------------------------------------------------------------ conformance


def test_registry_lists_the_built_in_methods_and_names_unknown_ones() -> None:
    assert {"iin", "irc", "vi"} <= set(ESTIMATORS.names())
    with pytest.raises(RegistryError, match=r"unknown estimator 'bayes'; valid: .*irc.*vi"):
        make_estimator("bayes")
    with pytest.raises(ConfigError, match="irc"):
        make_estimator("irc", iterations=3)  # a keyword IRC does not take


@pytest.mark.parametrize("key", ["iin_lstm", "iin_lstm_last", "iin_lstm_policy", "iin_ff", "irc", "vi",
                                 "vi_traj"])
def test_every_method_conforms_on_a_recorded_trajectory(recorded: dict, lik: PolicyLikelihood,
                                                        key: str) -> None:
    est = all_methods(lik)[key]
    res = est.estimate(recorded["x"], recorded["mask"], recorded["decision"])
    assert isinstance(res, EstimateResult)
    assert res.mu.shape == (B, N) and res.sigma.shape == (B, N)
    assert res.mu.dtype == np.float64 and np.isfinite(res.mu).all() and np.isfinite(res.sigma).all()
    sp = est.space
    assert (res.mu >= sp.low).all() and (res.mu <= sp.high).all()
    assert (res.sigma > 0).all()
    assert res.n == B and res.wall_s > 0
    assert res.seconds_per_inference == pytest.approx(res.wall_s / B)
    assert est.label and est.complexity.startswith("O(") and est.name in ESTIMATORS
    # deterministic: the same input gives the same estimate
    again = est.estimate(recorded["x"], recorded["mask"], recorded["decision"])
    np.testing.assert_array_equal(again.mu, res.mu)
    # one window alone gives the same numbers as inside the batch (no cross-talk)
    one = est.estimate(recorded["x"][2:3], recorded["mask"][2:3], recorded["decision"][2:3])
    np.testing.assert_allclose(one.mu[0], res.mu[2], atol=1e-5)
    if key.startswith("iin"):  # the IIN adapter is exactly the running average of the net
        from charsim.iin.infer import window_estimates

        m, _ = window_estimates(est.net, recorded["x"], recorded["mask"],  # type: ignore[attr-defined]
                                decision=recorded["decision"])
        np.testing.assert_allclose(res.mu, m, atol=1e-6)


@pytest.mark.parametrize("key", ["iin_lstm", "iin_lstm_last", "iin_lstm_policy", "iin_ff", "vi"])
def test_online_stepping_equals_the_offline_estimate(recorded: dict, lik: PolicyLikelihood, key: str) -> None:
    est = all_methods(lik)[key]
    assert est.online
    x, mask, dec = recorded["x"][:3, :12], recorded["mask"][:3, :12].copy(), recorded["decision"][:3, :12]
    mask[1, 8:] = False
    est.reset(3)
    for t in range(x.shape[1]):
        mu, sigma = est.step(x[:, t], mask[:, t], dec[:, t])
    off = est.estimate(x, mask, dec)
    np.testing.assert_allclose(mu, off.mu, atol=1e-5)
    np.testing.assert_allclose(sigma, off.sigma, atol=1e-5)


def test_offline_methods_are_not_online(lik: PolicyLikelihood) -> None:
    for est in (IRC(likelihood=lik, k=1), VI(likelihood=lik, per="trajectory", k=1)):
        assert not est.online
        with pytest.raises(NotImplementedError, match="not online"):
            est.reset(2)


def test_irc_results_do_not_depend_on_chunking(recorded: dict, lik: PolicyLikelihood) -> None:
    a = IRC(likelihood=lik, k=6, chunk=2).estimate(recorded["x"], recorded["mask"], recorded["decision"])
    b = IRC(likelihood=lik, k=6, chunk=64).estimate(recorded["x"], recorded["mask"], recorded["decision"])
    np.testing.assert_allclose(a.mu, b.mu, atol=1e-6)
    assert a.info["loglik"].shape == (6, B)


def test_users_can_register_their_own_estimator(recorded: dict) -> None:
    @register_estimator("test_prior_guess")
    class PriorGuess(Estimator):
        label = "prior guess"
        complexity = "O(1)"

        def __init__(self, space: CharacterSpace | None = None) -> None:
            self.space = space or CharacterSpace()

        def _estimate(self, x, mask, decision):  # noqa: ANN001, ANN202
            mu, sigma = self.space.prior_params()
            return np.tile(mu, (len(x), 1)), np.tile(sigma, (len(x), 1)), {}

    try:
        res = make_estimator("test_prior_guess").estimate(recorded["x"])
        np.testing.assert_allclose(res.mu, 0.5)
    finally:
        ESTIMATORS._items.pop("test_prior_guess")


@pytest.mark.parametrize("bad, match", [
    (lambda x, m: (x[0], None), r"shape \(40, 22\); need \(windows B, steps L, features D\)"),
    (lambda x, m: (x[..., :21], None), "21 features per step; this estimator needs 22"),
    (lambda x, m: (x, m[:, :5]), r"mask has shape \(6, 5\); need \(B, L\) = \(6, 40\)"),
    (lambda x, m: (x, np.zeros_like(m)), "window 0 has no valid step"),
    (lambda x, m: (np.where(np.arange(22) == 3, np.nan, x), None), "non-finite"),
])
def test_bad_input_is_a_clear_error(recorded: dict, bad, match: str) -> None:  # noqa: ANN001
    est = IINEstimator(tiny_iin("lstm"))
    x, m = bad(recorded["x"], recorded["mask"])
    with pytest.raises(ConfigError, match=match):
        est.estimate(x, m)


def test_bad_estimator_arguments_are_clear_errors(lik: PolicyLikelihood) -> None:
    with pytest.raises(ConfigError, match=r"k=0; need an integer >= 1"):
        IRC(likelihood=lik, k=0)
    with pytest.raises(ConfigError, match=r"per='window' is unknown; valid: point, trajectory"):
        VI(likelihood=lik, per="window")
    with pytest.raises(ConfigError, match=r"noise_obs=-0.1"):
        PolicyLikelihood(toy_policy(), noise_obs=-0.1)
    with pytest.raises(ConfigError, match=r"mode='mixed' is unknown; valid: expected, sampled"):
        PolicyLikelihood(toy_policy(), mode="mixed")
    with pytest.raises(ConfigError, match="poisson"):
        IRC(policy=toy_policy(), space=CharacterSpace(family="poisson", low=0.1), mode="sampled")


def test_estimators_import_no_sumo() -> None:
    code = ("import sys, charsim.estimators, charsim.evaluation.paper; "
            "print(any(m in sys.modules for m in ('libsumo', 'traci', 'sumolib')))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "False"


# ------------------------------------------------------------------ the likelihood's evidence


def test_decision_groups_pair_each_action_with_its_decision_observation() -> None:
    # decisions at steps 2 and 5; steps 0-1 hold an earlier decision: the first step stands in
    x = np.zeros((2, 7, 3), dtype=np.float32)
    x[0, :, 0] = np.arange(7)  # "observation"
    x[0, :, 1:] = np.arange(14).reshape(7, 2)  # actions
    x[1, :, 0] = 10 + np.arange(7)
    mask = np.ones((2, 7), dtype=bool)
    mask[1, 3:] = False
    dec = np.zeros((2, 7), dtype=bool)
    dec[0, [2, 5]] = True  # window 1 has no decision: its first step stands in
    obs, act, count, window, index = decision_groups_np(x, mask, dec, obs_dim=1)
    np.testing.assert_array_equal(obs[:, 0], [0, 2, 5, 10])
    np.testing.assert_array_equal(count, [2, 3, 2, 3])
    np.testing.assert_allclose(act[0], x[0, 0:2, 1:].mean(0))
    np.testing.assert_allclose(act[1], x[0, 2:5, 1:].mean(0))
    np.testing.assert_allclose(act[2], x[0, 5:7, 1:].mean(0))
    np.testing.assert_allclose(act[3], x[1, 0:3, 1:].mean(0))
    np.testing.assert_array_equal(window, [0, 0, 0, 1])
    np.testing.assert_array_equal(index, [0, 1, 2, 0])


def test_observation_noise_widens_the_likelihood(recorded: dict) -> None:
    pol = PolicyLikelihood(None, CharacterSpace())
    g0 = pol.groups(recorded["x"], recorded["mask"], recorded["decision"])
    pol.noise_obs, pol.noise_act = 0.1, 0.1
    g1 = pol.groups(recorded["x"], recorded["mask"], recorded["decision"])
    np.testing.assert_allclose(g0.var.numpy(), 0.05**2)
    extra = g1.var.numpy() - 0.05**2 - 0.01 / g1.count.numpy()[:, None]
    assert (extra >= 0).all() and extra.mean() > 1e-4  # the policy's input sensitivity


# ------------------------------------------------------------------ IRC


def test_irc_recovers_the_character_and_its_likelihood_increases() -> None:
    x, mask, dec, mu, sigma = toy_windows(1, 8, 60)
    irc = IRC(policy=toy_policy(), k=150, lr=0.1)
    res = irc.estimate(x, mask, dec)
    np.testing.assert_allclose(res.mu, mu, atol=0.03)
    assert CharacterSpace().accuracy(mu, res.mu).min() > 0.999
    ll = res.info["loglik"]
    assert ll.shape == (150, 8)
    assert (ll[-1] > ll[0] + 10).all()  # every window's likelihood rose a lot
    trend = ll.mean(axis=1)
    assert trend[75] > trend[10] > trend[0] and trend[-1] >= trend[75] - 1e-6
    # the fit explains the actions at least as well as the truth
    g = irc.lik.groups(x, mask, dec)
    with torch.no_grad():
        at_truth = irc.objective(g, torch.from_numpy(mu), torch.from_numpy(sigma)).numpy()
    assert (ll.max(axis=0) >= at_truth - 0.5).all()


def test_irc_on_sampled_mode_data_averages_over_character_draws() -> None:
    x, mask, dec, mu, _ = toy_windows(2, 4, 40)
    irc = IRC(policy=toy_policy(), mode="sampled", samples=8, segment=4, k=60, lr=0.1, seed=3)
    res = irc.estimate(x, mask, dec)
    ll = res.info["loglik"]
    assert ll[-10:].mean() > ll[0].mean() + 10
    assert CharacterSpace().accuracy(mu, res.mu).mean() > 0.97
    assert (res.sigma >= 1e-3).all()


def test_irc_beats_the_prior_on_actions_of_the_real_policy(recorded: dict, lik: PolicyLikelihood) -> None:
    """Relabel recorded observations with the policy's actions for known characters."""
    from charsim.iin.relabel import Relabeller

    ts: TrajectorySet = recorded["ts"]
    rl = Relabeller(None, ts, decision_repeat(datasets.read_metadata(recorded["path"])))
    rng = np.random.default_rng(4)
    mu, sigma = CharacterSpace().sample_params(rng, B)
    x = recorded["x"].copy()
    x[:, :, OBS_DIM:] = rl.actions(recorded["idx"], mu, sigma)
    mask = np.ones((B, L), dtype=bool)
    res = IRC(likelihood=lik, k=80, restarts=3).estimate(x, mask, recorded["decision"])
    space = CharacterSpace()
    acc = space.accuracy(mu, res.mu).mean()
    prior = space.accuracy(mu, np.full_like(mu, 0.5)).mean()
    assert acc > prior + 0.02, (acc, prior)


# ------------------------------------------------------------------ VI


@pytest.mark.parametrize("per", ["point", "trajectory"])
def test_vi_elbo_increases(per: str) -> None:
    x, mask, dec, mu, _ = toy_windows(3, 5, 30)
    vi = VI(policy=toy_policy(), per=per, k=80, samples=4, lr=0.1)
    res = vi.estimate(x, mask, dec)
    e = res.info["elbo"]
    assert e.shape == (80, 5)
    assert (e[-1] > e[0]).all()
    trend = e.mean(axis=1)
    assert trend[-10:].mean() > trend[:10].mean() + 5
    prior_acc = CharacterSpace().accuracy(mu, np.full_like(mu, 0.5)).mean()
    acc = CharacterSpace().accuracy(mu, res.mu).mean()
    if per == "trajectory":  # the whole window pins the posterior down
        assert acc > 0.995
        assert (res.sigma < 0.05).all()  # posterior spread shrinks
    else:
        assert acc > prior_acc  # single points: weaker, but informative


def test_truncnorm_entropy_matches_the_family() -> None:
    m = torch.tensor([[0.0, 0.5, 1.0], [0.3, 0.9, 0.01]], dtype=torch.float64)
    s = torch.tensor([[1e-3, 0.2, 5.0], [0.05, 0.5, 30.0]], dtype=torch.float64)
    ref = TruncNormFamily(0.0, 1.0).entropy(m.numpy(), s.numpy()).sum(-1)
    np.testing.assert_allclose(truncnorm_entropy(m, s, 0.0, 1.0).numpy(), ref, rtol=1e-9)


# ------------------------------------------------------------------ reparameterised samples


@pytest.mark.parametrize("family, low", [("truncnorm", 0.0), ("gaussian", 0.0), ("gamma", 0.1)])
def test_reparameterised_samples_have_the_family_moments_and_gradients(family: str, low: float) -> None:
    space = CharacterSpace(family=family, low=low)
    mu = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64, requires_grad=True)
    sigma = torch.tensor([0.1, 0.15, 0.05], dtype=torch.float64, requires_grad=True)
    z = torch.randn(40000, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    c = rsample(space, mu, sigma, z)
    np.testing.assert_allclose(c.mean(0).detach().numpy(),
                               space.dist.mean(mu.detach().numpy(), sigma.detach().numpy()), atol=4e-3)
    np.testing.assert_allclose(c.std(0).detach().numpy(),
                               space.dist.std(mu.detach().numpy(), sigma.detach().numpy()), rtol=0.05)
    c.mean(0).sum().backward()
    assert mu.grad is not None and torch.isfinite(mu.grad).all() and (mu.grad > 0).all()
    if family == "truncnorm":
        assert float(c.detach().min()) >= 0.0 and float(c.detach().max()) <= 1.0


def test_truncnorm_samples_stay_in_the_box_for_extreme_parameters() -> None:
    z = torch.randn(1000, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    c = truncnorm_rsample(torch.tensor([0.0, 1.0]), torch.tensor([1e-4, 50.0]), 0.0, 1.0, z)
    assert torch.isfinite(c).all() and float(c.min()) >= 0.0 and float(c.max()) <= 1.0


def test_poisson_has_no_reparameterisation() -> None:
    space = CharacterSpace(family="poisson", low=0.1)
    with pytest.raises(ConfigError, match="valid families: truncnorm, gaussian, gamma"):
        rsample(space, torch.ones(3), torch.ones(3), torch.zeros(1, 3))


def test_shipped_iin_path_default(tmp_path: Path) -> None:
    """``IINEstimator()`` loads the shipped model; a missing one is a one-line ModelError."""
    from charsim.errors import ModelError
    from charsim.iin.model import shipped_iin_path

    if shipped_iin_path("ff").is_file():
        assert IINEstimator(arch="ff").label == "Proposed (Feedforward)"
    with pytest.raises(ModelError, match="nope"):
        IINEstimator(tmp_path / "nope")
