"""Character distributions and space: maths against scipy, quadrature, Monte Carlo and mpmath."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import scipy.stats as st
from hypothesis import given, settings
from hypothesis import strategies as hs
from scipy import integrate

from charsim.character import (
    FAMILIES,
    CharacterParams,
    CharacterSpace,
    GammaFamily,
    GaussianFamily,
    PoissonFamily,
    TruncNormFamily,
    get_family,
    sum_components,
)
from charsim.errors import ConfigError, RegistryError

TN = TruncNormFamily()  # box [0, 1]
GA = GaussianFamily()
GM = GammaFamily()
PO = PoissonFamily()

# (mu, sigma) on [0, 1]: inside, near an edge, wide, and strongly truncated (mu outside
# the box by up to ~35 sigma) where the truncation mass Z is ~1e-260.
TN_CASES = [
    (0.5, 0.1),
    (0.2, 0.15),
    (0.95, 0.2),
    (0.0, 0.2),
    (0.5, 5.0),
    (-0.3, 0.05),
    (1.4, 0.02),
    (-1.0, 0.03),
    (1.6, 0.1),
]
# Deep tails where scipy's own moments/entropy break down (NaN or ~1e-7 error): mpmath reference.
TN_EXTREME = [
    (-1.0, 0.03),
    (-5.0, 0.01),
    (3.0, 0.01),
    (-2.0, 0.001),
    (-1000.0, 1.0),
    (-100.0, 30.0),
]
GAMMA_CASES = [(0.5, 0.1), (0.2, 0.3), (2.0, 0.5), (1.0, 1.0), (0.05, 0.01)]
POISSON_RATES = [0.01, 0.5, 3.0, 40.0, 2500.0]


def scipy_tn(mu: float, sigma: float, a: float = 0.0, b: float = 1.0) -> st.rv_continuous:
    return st.truncnorm((a - mu) / sigma, (b - mu) / sigma, loc=mu, scale=sigma)


def scipy_gamma(mu: float, sigma: float) -> st.rv_continuous:
    return st.gamma((mu / sigma) ** 2, scale=sigma**2 / mu)


def quad_ce(logp, logq, lo: float, hi: float, points: list[float] | None = None) -> float:
    """-∫ p log q by adaptive quadrature."""
    val, _ = integrate.quad(
        lambda x: -math.exp(logp(x)) * logq(x), lo, hi, points=points, limit=500
    )
    return val


# ------------------------------------------------------------------ truncated Gaussian


class TestTruncNorm:
    def test_moments_and_logpdf_match_scipy(self) -> None:
        mu = np.array([c[0] for c in TN_CASES])
        sigma = np.array([c[1] for c in TN_CASES])
        mean, std, ent = TN.mean(mu, sigma), TN.std(mu, sigma), TN.entropy(mu, sigma)
        xs = np.array([0.0, 0.013, 0.31, 0.5, 0.77, 0.999, 1.0])
        lp = TN.log_prob(xs[:, None], mu, sigma)  # (7, cases), broadcast
        assert lp.shape == (len(xs), len(TN_CASES))
        for i, (m, s) in enumerate(TN_CASES):
            d = scipy_tn(m, s)
            assert mean[i] == pytest.approx(d.mean(), rel=1e-9, abs=1e-12)
            assert std[i] == pytest.approx(d.std(), rel=1e-6)
            if (
                i < 5
            ):  # scipy's entropy is off by ~1e-6 at 6 sigma and NaN beyond (mpmath test below)
                assert ent[i] == pytest.approx(d.entropy(), rel=1e-12, abs=1e-12)
            np.testing.assert_allclose(lp[:, i], d.logpdf(xs), rtol=1e-9)

    def test_truncated_mean_differs_from_mu(self) -> None:
        # mu = 0, sigma = 0.2 on [0, 1]: E[c] = sigma (phi(0) - phi(5)) / (Phi(5) - 1/2), not 0.
        phi0, phi5 = 1 / math.sqrt(2 * math.pi), math.exp(-12.5) / math.sqrt(2 * math.pi)
        cdf5 = 0.5 * (1 + math.erf(5 / math.sqrt(2)))
        expect = 0.2 * (phi0 - phi5) / (cdf5 - 0.5)
        assert expect == pytest.approx(0.159577, abs=1e-6)
        assert TN.mean(0.0, 0.2) == pytest.approx(expect, rel=1e-12)

    @pytest.mark.parametrize(("mu", "sigma"), TN_EXTREME)
    def test_deep_tail_against_mpmath(self, mu: float, sigma: float) -> None:
        mp = pytest.importorskip("mpmath")
        mp.mp.dps = 60
        m, s = mp.mpf(mu), mp.mpf(sigma)
        al, be = (0 - m) / s, (1 - m) / s
        z = mp.ncdf(be) - mp.ncdf(al) if al <= 0 else mp.ncdf(-al) - mp.ncdf(-be)
        pa, pb = mp.npdf(al), mp.npdf(be)
        mean = m + s * (pa - pb) / z
        var = s**2 * (1 + (al * pa - be * pb) / z - ((pa - pb) / z) ** 2)
        ent = mp.log(mp.sqrt(2 * mp.pi * mp.e) * s * z) + (al * pa - be * pb) / (2 * z)
        assert TN.mean(mu, sigma) == pytest.approx(float(mean), rel=1e-12)
        assert TN.std(mu, sigma) == pytest.approx(float(mp.sqrt(var)), rel=1e-8)
        assert TN.entropy(mu, sigma) == pytest.approx(float(ent), rel=1e-10, abs=1e-10)
        x = 0.37
        lp = -((x - m) ** 2) / (2 * s**2) - mp.log(s * z * mp.sqrt(2 * mp.pi))
        assert TN.log_prob(x, mu, sigma) == pytest.approx(float(lp), rel=1e-12)

    def test_log_prob_outside_box_is_minus_inf(self) -> None:
        lp = TN.log_prob([-0.01, 1.01, 0.5], 0.5, 0.1)
        assert lp[0] == -np.inf and lp[1] == -np.inf and np.isfinite(lp[2])

    def test_infinite_bounds(self) -> None:
        half = TruncNormFamily(a=0.0, b=math.inf)
        d = scipy_tn(0.3, 0.5, 0.0, math.inf)
        assert half.mean(0.3, 0.5) == pytest.approx(d.mean(), rel=1e-12)
        assert half.std(0.3, 0.5) == pytest.approx(d.std(), rel=1e-10)
        far = scipy_tn(-3.0, 0.5, 0.0, math.inf)  # scipy's entropy is NaN here: use quadrature
        h_quad = quad_ce(far.logpdf, far.logpdf, 0.0, np.inf, None)
        assert half.entropy(-3.0, 0.5) == pytest.approx(h_quad, rel=1e-8)
        assert half.mean(-3.0, 0.5) == pytest.approx(far.mean(), rel=1e-10)
        full = TruncNormFamily(a=-math.inf, b=math.inf)
        p, q = (0.3, 0.2), (0.1, 0.4)
        assert full.kl(p, q) == pytest.approx(GA.kl(p, q), rel=1e-13)
        assert full.mean(0.3, 0.2) == pytest.approx(0.3) and full.std(0.3, 0.2) == pytest.approx(
            0.2
        )

    @pytest.mark.parametrize(
        ("p", "q"),
        [
            ((0.5, 0.1), (0.4, 0.2)),
            ((0.2, 0.15), (0.8, 0.05)),
            ((0.0, 0.2), (1.0, 0.2)),
            ((-0.3, 0.05), (0.5, 0.1)),  # p squeezed against a = 0
            ((0.5, 0.1), (3.0, 0.05)),  # q's mass in the box is ~1e-170
            ((1.4, 0.02), (0.9, 0.3)),
        ],
    )
    def test_cross_entropy_and_kl_vs_quadrature(
        self, p: tuple[float, float], q: tuple[float, float]
    ) -> None:
        dp = scipy_tn(*p)

        def logq(x: float) -> float:  # ours: scipy's logpdf underflows for q far outside
            return float(TN.log_prob(x, *q))

        pts = [float(np.clip(dp.mean(), 0.001, 0.999))]
        ce_quad = quad_ce(dp.logpdf, logq, 0.0, 1.0, pts)
        h_quad = quad_ce(dp.logpdf, dp.logpdf, 0.0, 1.0, pts)
        assert TN.cross_entropy(p, q) == pytest.approx(ce_quad, rel=1e-7, abs=1e-8)
        assert TN.kl(p, q) == pytest.approx(ce_quad - h_quad, rel=1e-6, abs=1e-7)
        assert TN.entropy(*p) == pytest.approx(h_quad, rel=1e-7, abs=1e-8)

    @pytest.mark.parametrize(
        ("p", "q"), [((0.5, 0.1), (0.4, 0.2)), ((-0.3, 0.05), (0.2, 0.1)), ((0.9, 0.2), (0.1, 0.3))]
    )
    def test_sampling_and_cross_entropy_vs_monte_carlo(
        self, p: tuple[float, float], q: tuple[float, float]
    ) -> None:
        rng = np.random.default_rng(1)
        n = 200_000
        x = TN.sample(rng, p[0], p[1], n)
        assert x.shape == (n,)
        assert x.min() >= 0.0 and x.max() <= 1.0
        mean, var = TN.mean(*p), TN.std(*p) ** 2
        assert abs(x.mean() - mean) < 5 * math.sqrt(var / n)
        se_var = math.sqrt(np.mean((x - x.mean()) ** 4) - x.var() ** 2) / math.sqrt(n)
        assert abs(x.var() - var) < 5 * se_var
        nll = -TN.log_prob(x, *q)
        assert abs(nll.mean() - TN.cross_entropy(p, q)) < 5 * nll.std() / math.sqrt(n)
        # distribution, not just moments
        assert st.kstest(x[:50_000], scipy_tn(*p).cdf).pvalue > 1e-3

    def test_sampling_vectorised_and_strongly_truncated(self) -> None:
        rng = np.random.default_rng(2)
        mu = np.array([[0.5, -2.0, 5.0], [0.1, 1.5, -0.5]])
        sigma = np.array([[0.1, 0.01, 0.2], [0.3, 0.05, 0.02]])
        x = TN.sample(rng, mu, sigma, 20_000)
        assert x.shape == (20_000, 2, 3)
        assert np.all((x >= 0.0) & (x <= 1.0))
        np.testing.assert_allclose(
            x.mean(0), TN.mean(mu, sigma), atol=5 * TN.std(mu, sigma).max() / math.sqrt(20_000)
        )
        np.testing.assert_allclose(x.std(0), TN.std(mu, sigma), rtol=0.05)
        # mu = -2, sigma = 0.01: ~exponential with scale sigma^2 / (a - mu) = 5e-5 above a = 0
        assert x[:, 0, 1].mean() == pytest.approx(0.01**2 / 2.0, rel=0.03)

    def test_dirac_sigma_zero(self) -> None:
        mu = np.array([-0.2, 0.5, 1.3])
        rng = np.random.default_rng(3)
        np.testing.assert_array_equal(TN.sample(rng, mu, 0.0, 4), np.tile([0.0, 0.5, 1.0], (4, 1)))
        np.testing.assert_array_equal(TN.mean(mu, 0.0), [0.0, 0.5, 1.0])
        np.testing.assert_array_equal(TN.std(mu, 0.0), [0.0, 0.0, 0.0])
        q = (np.array([0.3, 0.3, 0.3]), np.array([0.1, 0.2, 0.3]))
        # H(delta_c, q) = -log q(c) (paper Theorem 3.1's setting); KL = +inf
        np.testing.assert_allclose(
            TN.cross_entropy((mu, 0.0), q), -TN.log_prob([0.0, 0.5, 1.0], *q), rtol=1e-12
        )
        assert np.all(TN.kl((mu, 0.0), q) == np.inf)
        with pytest.raises(ConfigError, match=r"c_sigma=0\.0"):
            TN.log_prob(0.5, 0.5, 0.0)
        with pytest.raises(ConfigError, match=r"c_sigma=0\.0"):
            TN.kl((0.5, 0.1), (0.5, 0.0))
        with pytest.raises(ConfigError, match=r"c_sigma=-0\.1"):
            TN.mean(0.5, -0.1)

    def test_per_component_and_sum(self) -> None:
        p = CharacterParams(np.array([[0.2, 0.5, 0.8]] * 2), np.array([[0.1, 0.1, 0.1]] * 2))
        q = CharacterParams(np.array([[0.3, 0.5, 0.6], [0.2, 0.5, 0.8]]), np.full((2, 3), 0.15))
        kl = TN.kl(p, q)
        assert kl.shape == (2, 3)
        np.testing.assert_allclose(TN.kl_sum(p, q), kl.sum(-1), rtol=1e-15)
        np.testing.assert_allclose(sum_components(kl), kl.sum(-1), rtol=1e-15)
        np.testing.assert_allclose(
            TN.cross_entropy_sum(p, q), TN.cross_entropy(p, q).sum(-1), rtol=1e-15
        )
        for i in range(2):
            for j in range(3):
                assert kl[i, j] == pytest.approx(
                    float(TN.kl((p.mu[i, j], p.sigma[i, j]), (q.mu[i, j], q.sigma[i, j])))
                )


# ------------------------------------------------------------------ other families


class TestGaussian:
    def test_against_scipy_and_closed_forms(self) -> None:
        mu, sigma = np.array([0.0, 0.5, -1.2]), np.array([0.1, 1.0, 2.5])
        xs = np.array([-1.0, 0.3, 2.0])
        np.testing.assert_allclose(
            GA.log_prob(xs, mu, sigma), st.norm.logpdf(xs, mu, sigma), rtol=1e-13
        )
        np.testing.assert_allclose(GA.mean(mu, sigma), mu)
        np.testing.assert_allclose(GA.std(mu, sigma), sigma)
        np.testing.assert_allclose(GA.entropy(mu, sigma), st.norm.entropy(mu, sigma), rtol=1e-13)
        p, q = (0.5, 0.2), (0.1, 0.6)
        ce = quad_ce(
            lambda x: st.norm.logpdf(x, *p), lambda x: st.norm.logpdf(x, *q), -np.inf, np.inf
        )
        assert GA.cross_entropy(p, q) == pytest.approx(ce, rel=1e-9)
        assert GA.kl(p, q) == pytest.approx(
            math.log(0.6 / 0.2) + (0.2**2 + 0.4**2) / (2 * 0.36) - 0.5, rel=1e-13
        )
        rng = np.random.default_rng(4)
        x = GA.sample(rng, p[0], p[1], 200_000)
        nll = -GA.log_prob(x, *q)
        assert abs(nll.mean() - GA.cross_entropy(p, q)) < 5 * nll.std() / math.sqrt(x.size)
        assert abs(x.std() - 0.2) < 5 * 0.2 / math.sqrt(2 * x.size)


class TestGamma:
    @pytest.mark.parametrize(("mu", "sigma"), GAMMA_CASES)
    def test_against_scipy(self, mu: float, sigma: float) -> None:
        d = scipy_gamma(mu, sigma)
        assert GM.mean(mu, sigma) == pytest.approx(d.mean(), rel=1e-13)
        assert GM.std(mu, sigma) == pytest.approx(d.std(), rel=1e-12)
        assert GM.entropy(mu, sigma) == pytest.approx(d.entropy(), rel=1e-10, abs=1e-12)
        xs = np.array([1e-3, 0.1, 0.5, 2.0])
        np.testing.assert_allclose(GM.log_prob(xs, mu, sigma), d.logpdf(xs), rtol=1e-11)
        assert GM.log_prob(-0.5, mu, sigma) == -np.inf and GM.log_prob(0.0, mu, sigma) == -np.inf

    @pytest.mark.parametrize(
        ("p", "q"), [((0.5, 0.1), (0.6, 0.3)), ((2.0, 0.5), (1.0, 1.0)), ((0.2, 0.3), (0.5, 0.1))]
    )
    def test_kl_cross_entropy_vs_quadrature_and_mc(
        self, p: tuple[float, float], q: tuple[float, float]
    ) -> None:
        dp, dq = scipy_gamma(*p), scipy_gamma(*q)
        ce = quad_ce(dp.logpdf, dq.logpdf, 0.0, np.inf, None)
        kl = ce - dp.entropy()
        assert GM.cross_entropy(p, q) == pytest.approx(ce, rel=1e-6)
        assert GM.kl(p, q) == pytest.approx(kl, rel=1e-6, abs=1e-8)
        rng = np.random.default_rng(5)
        x = GM.sample(rng, p[0], p[1], 200_000)
        assert x.min() > 0
        assert abs(x.mean() - p[0]) < 5 * p[1] / math.sqrt(x.size)
        nll = -GM.log_prob(x, *q)
        assert abs(nll.mean() - GM.cross_entropy(p, q)) < 5 * nll.std() / math.sqrt(x.size)

    def test_dirac_and_domain(self) -> None:
        rng = np.random.default_rng(6)
        np.testing.assert_array_equal(GM.sample(rng, 0.4, 0.0, 3), [0.4, 0.4, 0.4])
        assert GM.std(0.4, 0.0) == 0.0
        assert GM.cross_entropy((0.4, 0.0), (0.5, 0.2)) == pytest.approx(
            -float(GM.log_prob(0.4, 0.5, 0.2)), rel=1e-12
        )
        with pytest.raises(ConfigError, match=r"c_mu=-0\.5"):
            GM.mean(-0.5, 0.1)


class TestPoisson:
    @pytest.mark.parametrize("lam", POISSON_RATES)
    def test_against_scipy(self, lam: float) -> None:
        d = st.poisson(lam)
        assert PO.mean(lam, None) == lam
        assert PO.std(lam, 123.0) == pytest.approx(math.sqrt(lam))  # sigma is ignored
        # entropy needs E[log c!] (windowed series): scipy sums the pmf independently
        assert PO.entropy(lam, None) == pytest.approx(d.entropy(), rel=1e-10, abs=1e-12)
        ks = np.array([0.0, 1.0, 3.0, math.floor(lam), math.floor(lam) + 7.0])
        np.testing.assert_allclose(PO.log_prob(ks, lam, None), d.logpmf(ks), rtol=1e-12)
        assert PO.log_prob(1.5, lam, None) == -np.inf and PO.log_prob(-1.0, lam, None) == -np.inf

    @pytest.mark.parametrize(("lp", "lq"), [(0.5, 2.0), (3.0, 2.5), (40.0, 55.0), (0.01, 0.3)])
    def test_cross_entropy_and_kl_vs_direct_sum(self, lp: float, lq: float) -> None:
        k = np.arange(0, 400)
        pk = st.poisson.pmf(k, lp)
        ce = float(np.sum(-pk * st.poisson.logpmf(k, lq)))
        assert PO.cross_entropy((lp, None), (lq, None)) == pytest.approx(ce, rel=1e-11)
        assert PO.kl((lp, None), (lq, None)) == pytest.approx(
            lp * math.log(lp / lq) - lp + lq, rel=1e-12
        )
        assert PO.kl((lp, None), (lq, None)) == pytest.approx(
            ce - st.poisson.entropy(lp), rel=1e-8, abs=1e-12
        )

    def test_sampling_and_validation(self) -> None:
        rng = np.random.default_rng(7)
        x = PO.sample(rng, np.array([0.5, 4.0]), None, 100_000)
        assert x.shape == (100_000, 2) and np.all(x == np.floor(x)) and x.min() >= 0
        np.testing.assert_allclose(x.mean(0), [0.5, 4.0], atol=5 * 2 / math.sqrt(1e5))
        np.testing.assert_allclose(x.var(0), [0.5, 4.0], rtol=0.03)
        params = PO.validate_params([1.0, 4.0], None)
        np.testing.assert_allclose(params.sigma, [1.0, 2.0])
        with pytest.raises(ConfigError, match=r"c_mu=0\.0.*> 0"):
            PO.validate_params([1.0, 0.0], None)


# ------------------------------------------------------------------ properties


mus = hs.floats(-1.0, 2.0)
sigmas = hs.floats(0.01, 3.0)
pos_mus = hs.floats(0.05, 5.0)


@settings(max_examples=150, deadline=None)
@given(m1=mus, s1=sigmas, m2=mus, s2=sigmas)
def test_truncnorm_kl_properties(m1: float, s1: float, m2: float, s2: float) -> None:
    h = float(TN.entropy(m1, s1))
    # KL is a difference of cross-entropy and entropy: its rounding error scales with them
    tol = 1e-12 * max(1.0, abs(h))
    assert abs(float(TN.kl((m1, s1), (m1, s1)))) < tol
    kl = float(TN.kl((m1, s1), (m2, s2)))
    assert kl >= -tol
    assert float(TN.cross_entropy((m1, s1), (m2, s2))) == pytest.approx(h + kl, rel=1e-9, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(m1=pos_mus, s1=sigmas, m2=pos_mus, s2=sigmas)
def test_gaussian_gamma_poisson_kl_properties(m1: float, s1: float, m2: float, s2: float) -> None:
    for fam in (GA, GM, PO):
        assert abs(float(fam.kl((m1, s1), (m1, s1)))) < 1e-9 * max(1.0, m1 / s1)
        assert float(fam.kl((m1, s1), (m2, s2))) >= -1e-9


# ------------------------------------------------------------------ torch


torch = pytest.importorskip("torch")


def _params(seed: int, shape: tuple[int, ...], positive: bool) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    lo = 0.1 if positive else -0.3
    return rng.uniform(lo, 1.3, shape), rng.uniform(0.02, 0.4, shape)


@pytest.mark.parametrize("fam", [TN, GA, GM, PO], ids=lambda f: f.name)
def test_torch_matches_numpy_and_has_gradients(fam) -> None:
    positive = fam.mu_positive
    pm, ps = _params(10, (8, 3), positive)
    qm, qs = _params(11, (8, 3), positive)
    tq_mu = torch.tensor(qm, requires_grad=True)
    tq_sigma = torch.tensor(qs, requires_grad=True)
    tp = (torch.tensor(pm), torch.tensor(ps))
    ce = fam.torch_cross_entropy(tp, (tq_mu, tq_sigma))
    kl = fam.torch_kl(tp, (tq_mu, tq_sigma))
    assert ce.shape == (8, 3) and ce.dtype == torch.float64
    np.testing.assert_allclose(
        ce.detach().numpy(), fam.cross_entropy((pm, ps), (qm, qs)), rtol=1e-11, atol=1e-12
    )
    np.testing.assert_allclose(
        kl.detach().numpy(), fam.kl((pm, ps), (qm, qs)), rtol=1e-9, atol=1e-11
    )
    x = fam.sample(np.random.default_rng(0), pm, ps, 1)[0]
    np.testing.assert_allclose(
        fam.torch_log_prob(torch.tensor(x), tp[0], tp[1]).numpy(),
        fam.log_prob(x, pm, ps),
        rtol=1e-11,
    )
    ce.sum().backward()
    assert torch.isfinite(tq_mu.grad).all() and (tq_mu.grad.abs() > 0).all()
    if not fam.sigma_derived:
        assert torch.isfinite(tq_sigma.grad).all() and (tq_sigma.grad.abs() > 0).all()
    # KL and CE differ by H(p), which does not depend on q: same gradient.
    g_ce = tq_mu.grad.clone()
    tq_mu.grad = None
    fam.torch_kl(tp, (tq_mu, tq_sigma)).sum().backward()
    torch.testing.assert_close(tq_mu.grad, g_ce, rtol=1e-9, atol=1e-12)


def test_torch_truncnorm_gradcheck_including_tails() -> None:
    # p in the deep tail (continued-fraction branch), q inside and far outside the box
    pm = torch.tensor([[0.5, -0.5, 1.3]], dtype=torch.float64, requires_grad=True)
    ps = torch.tensor([[0.1, 0.05, 0.06]], dtype=torch.float64, requires_grad=True)
    qm = torch.tensor([[0.4, 0.2, 2.5]], dtype=torch.float64, requires_grad=True)
    qs = torch.tensor([[0.2, 0.1, 0.1]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda a, b, c, d: TN.torch_cross_entropy((a, b), (c, d)), (pm, ps, qm, qs)
    )
    assert torch.autograd.gradcheck(
        lambda a, b, c, d: TN.torch_kl((a, b), (c, d)), (pm, ps, qm, qs)
    )


def test_torch_float32_tiny_truncation_mass_is_stable() -> None:
    # q's box mass Z = Phi(-40) ~ 1e-350 underflows float32; log_ndtr keeps loss and grads finite.
    p = (torch.tensor([0.5, 0.2]), torch.tensor([0.1, 0.0]))  # second p is a Dirac
    qm = torch.tensor([3.0, -2.0], requires_grad=True)
    qs = torch.tensor([0.05, 0.05], requires_grad=True)
    loss = TN.torch_cross_entropy(p, (qm, qs))
    ref = TN.cross_entropy((p[0].numpy(), p[1].numpy()), (qm.detach().numpy(), qs.detach().numpy()))
    np.testing.assert_allclose(loss.detach().numpy(), ref, rtol=1e-4)
    loss.sum().backward()
    assert torch.isfinite(qm.grad).all() and torch.isfinite(qs.grad).all()
    assert qm.grad[0] > 0 and qm.grad[1] < 0  # gradient descent pulls q's mu back toward the box


# ------------------------------------------------------------------ validation & registry


def test_family_validation_messages() -> None:
    with pytest.raises(ConfigError, match=r"a=1\.0 >= b=0\.5; need a < b"):
        TruncNormFamily(a=1.0, b=0.5)
    with pytest.raises(ConfigError, match=r"nan"):
        TruncNormFamily(a=float("nan"), b=1.0)
    with pytest.raises(ConfigError, match=r"c_sigma=0\.0.*> 0"):
        TN.validate_params([0.5, 0.5], [0.1, 0.0])
    with pytest.raises(ConfigError, match=r"c_sigma=-0\.2 at index \(1,\)"):
        GA.validate_params([0.5, 0.5], [0.1, -0.2])
    with pytest.raises(ConfigError, match=r"c_mu=nan"):
        TN.validate_params([0.5, float("nan")], 0.1)
    with pytest.raises(ConfigError, match=r"c_sigma=inf"):
        TN.validate_params(0.5, float("inf"))
    with pytest.raises(ConfigError, match=r"c_mu=0\.0.*c_mu > 0 for the gamma family"):
        GM.validate_params(0.0, 0.1)
    ok = TN.validate_params([0.2, 0.3], 0.1)
    np.testing.assert_array_equal(ok.sigma, [0.1, 0.1])
    assert issubclass(ConfigError, ValueError)


def test_registry() -> None:
    assert FAMILIES.names() == ["gamma", "gaussian", "poisson", "truncnorm"]
    with pytest.raises(RegistryError) as exc:
        get_family("lognormal")
    msg = str(exc.value)
    assert "'lognormal'" in msg and "gamma, gaussian, poisson, truncnorm" in msg
    tn = get_family("truncnorm", 0.0, 2.0)
    assert isinstance(tn, TruncNormFamily) and tn.support == (0.0, 2.0)
    assert get_family("gamma", 0.0, 2.0) == GammaFamily()


def test_import_stays_light() -> None:
    code = (
        "import sys, charsim.character as c; c.TruncNormFamily().kl((0.5, 0.1), (0.4, 0.2)); "
        "print(sorted(m for m in ('libsumo', 'traci', 'sumolib', 'torch') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# ------------------------------------------------------------------ character space


class TestCharacterSpace:
    def test_defaults(self) -> None:
        sp = CharacterSpace()
        assert sp.n == 3 and sp.names == ("speed", "safety", "comfort") and sp.family == "truncnorm"
        assert sp.dist == TruncNormFamily(0.0, 1.0)
        np.testing.assert_array_equal(sp.prior_mean(), [0.5, 0.5, 0.5])
        np.testing.assert_allclose(sp.prior_params().sigma, [0.1, 0.1, 0.1])
        assert CharacterSpace(n=2).names == ("c1", "c2")
        assert CharacterSpace() == CharacterSpace() and hash(CharacterSpace()) == hash(
            CharacterSpace()
        )

    @pytest.mark.parametrize(
        ("kwargs", "pattern"),
        [
            ({"low": 1.0, "high": 0.5}, r"a=1\.0 >= b=0\.5; need a < b"),
            ({"low": 0.5, "high": 0.5}, r"a=0\.5 >= b=0\.5"),
            ({"sigma_low": -0.1}, r"sigma_low=-0\.1 < 0"),
            ({"sigma_low": 0.3, "sigma_high": 0.2}, r"sigma_low=0\.3 > sigma_high=0\.2"),
            ({"low": float("nan")}, r"low=nan"),
            ({"high": float("inf")}, r"high=inf"),
            ({"n": 0}, r"n=0"),
            ({"n": 2, "names": ("a", "b", "c")}, r"need n=2"),
            ({"names": ("a", "a", "b")}, r"duplicates"),
            ({"family": "gamma"}, r"low=0\.0 for family 'gamma'; need low > 0"),
        ],
    )
    def test_invalid_spaces(self, kwargs: dict, pattern: str) -> None:
        with pytest.raises(ConfigError, match=pattern):
            CharacterSpace(**kwargs)

    def test_unknown_family(self) -> None:
        with pytest.raises(RegistryError, match=r"'beta'.*truncnorm"):
            CharacterSpace(family="beta")

    def test_sample_params_bounds_and_reproducibility(self) -> None:
        sp = CharacterSpace(low=0.1, high=0.9, sigma_low=0.05, sigma_high=0.15)
        mu, sigma = sp.sample_params(np.random.default_rng(42), 10_000)
        assert mu.shape == sigma.shape == (10_000, 3)
        assert mu.min() >= 0.1 and mu.max() <= 0.9 and sigma.min() >= 0.05 and sigma.max() <= 0.15
        # uniform: mean 0.5, std 0.8/sqrt(12)
        assert abs(mu.mean() - 0.5) < 5 * (0.8 / math.sqrt(12)) / math.sqrt(mu.size)
        assert mu.std() == pytest.approx(0.8 / math.sqrt(12), rel=0.02)
        mu2, sigma2 = sp.sample_params(np.random.default_rng(42), 10_000)
        np.testing.assert_array_equal(mu, mu2)
        np.testing.assert_array_equal(sigma, sigma2)
        mu3, _ = sp.sample_params(np.random.default_rng(43), 10_000)
        assert not np.array_equal(mu, mu3)
        # poisson: sigma derived from the rate
        psp = CharacterSpace(family="poisson", low=1.0, high=5.0)
        pm, pstd = psp.sample_params(np.random.default_rng(0), 5)
        np.testing.assert_allclose(pstd, np.sqrt(pm))

    def test_accuracy_hand_example(self) -> None:
        sp = CharacterSpace()
        # 1 - (0.3^2 + 0^2 + 0.3^2) / 3 = 1 - 0.18 / 3 = 0.94
        assert sp.accuracy([0.2, 0.5, 0.8], [0.5, 0.5, 0.5]) == pytest.approx(0.94, abs=1e-15)
        acc = sp.accuracy([[0.2, 0.5, 0.8], [0.0, 0.0, 0.0]], [[0.2, 0.5, 0.8], [1.0, 1.0, 1.0]])
        np.testing.assert_allclose(acc, [1.0, 0.0], atol=1e-15)
        with pytest.raises(ConfigError, match="n=3"):
            sp.accuracy([0.1, 0.2], [0.1, 0.2])

    def test_expected_and_sampled_characters(self) -> None:
        sp = CharacterSpace()
        mu, sigma = np.array([[0.0, 0.5, 1.0]]), np.array([[0.2, 0.1, 0.0]])
        e = sp.expected_character(mu, sigma)
        assert e[0, 0] == pytest.approx(0.159577, abs=1e-6)  # truncation pulls the mean inwards
        assert e[0, 1] == pytest.approx(0.5, abs=1e-12) and e[0, 2] == 1.0
        rng = np.random.default_rng(8)
        cs = np.stack([sp.sample_character(rng, mu, sigma) for _ in range(2000)])
        assert cs.shape == (2000, 1, 3)
        assert np.all((cs >= 0) & (cs <= 1)) and np.all(cs[:, 0, 2] == 1.0)
        np.testing.assert_allclose(cs.mean(0), e, atol=5 * 0.2 / math.sqrt(2000))

    def test_validate_params(self) -> None:
        sp = CharacterSpace()
        with pytest.raises(
            ConfigError, match=r"c_mu=1\.5 at index \(2,\); need 0\.0 <= c_mu <= 1\.0"
        ):
            sp.validate_params([0.2, 0.5, 1.5], [0.1, 0.1, 0.1])
        with pytest.raises(ConfigError, match=r"c_sigma=0\.0.*> 0"):
            sp.validate_params([0.2, 0.5, 0.5], [0.1, 0.0, 0.1])
        with pytest.raises(ConfigError, match=r"c_sigma=0\.5.*<= 0\.2"):
            sp.validate_params([0.2, 0.5, 0.5], [0.1, 0.5, 0.1])
        with pytest.raises(ConfigError, match=r"last axis of size n=3"):
            sp.validate_params([0.2, 0.5], [0.1, 0.1])
        ok = sp.validate_params([0.2, 0.5, 0.5], [0.1, 0.0, 0.1], allow_deterministic=True)
        np.testing.assert_array_equal(ok.sigma, [0.1, 0.0, 0.1])


@pytest.mark.parametrize("family", ["truncnorm", "gaussian", "gamma", "poisson"])
def test_non_finite_parameters_are_refused_by_name(family: str) -> None:
    from charsim.character import get_family

    fam = get_family(family, 0.1, 1.0) if family == "truncnorm" else get_family(family)
    rng = np.random.default_rng(0)
    for mu, sigma, what in (([np.nan], [0.1], "c_mu=nan"), ([0.5], [np.inf], "c_sigma=inf")):
        if fam.sigma_derived and what.startswith("c_sigma"):
            continue
        for call in (lambda: fam.sample(rng, mu, sigma, 2), lambda: fam.mean(mu, sigma)):
            with pytest.raises(ConfigError, match=rf"{what} .*need a finite number"):
                call()
