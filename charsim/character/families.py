"""The four character families of the paper (Definition 2.1, Section 4.3) and their registry.

Truncated Gaussian (the default), Gaussian, Gamma and Poisson, each a
:class:`~charsim.character.base.CharacterFamily` whose maths is written once over an array
namespace ``xp``. Entropies, cross-entropies and KL divergences are in nats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import numpy as np
from numpy.typing import ArrayLike
from scipy import special as sp

from charsim.character.backend import NP, FloatArray, torch_ops, torch_params
from charsim.character.base import CharacterFamily, ParamsLike
from charsim.character.numerics import (
    HALF_LOG_2PIE,
    LOG_SQRT_2PI,
    TAIL,
    log1mexp,
    log_phi,
    mills_cf,
)
from charsim.character.validation import require, require_finite
from charsim.errors import ConfigError
from charsim.registry import Registry

__all__ = [
    "FAMILIES",
    "GammaFamily",
    "GaussianFamily",
    "PoissonFamily",
    "TruncNormFamily",
    "get_family",
]


class _TNMoments(NamedTuple):
    """Moments of ``TN(mu, sigma; a, b)`` (``sigma > 0``).

    ``log_z = log(Phi(beta) - Phi(alpha))``; ``h0 = entropy - log(sigma)`` [nats].
    """

    log_z: Any
    mean: Any
    var: Any
    h0: Any




@dataclass(frozen=True)
class TruncNormFamily(CharacterFamily):
    """Gaussian truncated to ``[a, b]`` (paper Definition 2.1, the default).

    ``mu`` and ``sigma`` are the location and scale of the *parent* Gaussian, as in the
    paper. Note that the paper's reward, eq. (1), writes ``E[c] = c_mu``; that only holds
    without truncation. :meth:`mean` returns the true truncated mean
    ``mu + sigma (phi(alpha) - phi(beta)) / Z`` with ``alpha = (a - mu)/sigma``,
    ``beta = (b - mu)/sigma``, ``Z = Phi(beta) - Phi(alpha)``, which is pulled towards the
    box centre (e.g. ``mu = 0, sigma = 0.2`` on ``[0, 1]`` has mean ~0.160).

    Everything is computed in log space (``log_ndtr``), and when the box lies more than
    4 sigma away from ``mu`` the moments switch to continued-fraction tail formulas, so
    means, variances and entropies stay accurate even when ``Z`` underflows (``mu`` far
    outside the box, tiny ``sigma``).

    Cross-entropy (paper Section 3.2), for ``p = TN(mu1, sigma1)`` and ``q = TN(mu2, sigma2)``
    on the same box: ``H(p, q) = log(sigma2 Z2 sqrt(2 pi)) + E_p[(x - mu2)^2] / (2 sigma2^2)``
    with ``E_p[(x - mu2)^2] = Var_p + (E_p[x] - mu2)^2``; ``KL = H(p, q) - H(p)``.

    Args:
        a: lower truncation bound [-] (may be ``-inf``).
        b: upper truncation bound [-] (may be ``+inf``); need ``a < b``.
    """

    name: ClassVar[str] = "truncnorm"
    a: float = 0.0
    b: float = 1.0

    def __post_init__(self) -> None:
        a, b = float(self.a), float(self.b)
        if math.isnan(a) or math.isnan(b):
            raise ConfigError(f"character bounds a={a!r}, b={b!r} must not be NaN")
        if not a < b:
            raise ConfigError(f"character bounds a={a!r} >= b={b!r}; need a < b")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)

    @classmethod
    def from_box(cls, a: float, b: float) -> TruncNormFamily:
        return cls(a=a, b=b)

    @property
    def support(self) -> tuple[float, float]:
        return (self.a, self.b)

    # -- helpers

    @property
    def _finite(self) -> tuple[bool, bool]:
        return self.a != -math.inf, self.b != math.inf

    def _std_bounds(self, mu: Any, sigma: Any) -> tuple[Any, Any]:
        # With an infinite bound alpha/beta is a finite placeholder that is never used,
        # which keeps torch gradients free of inf * 0.
        a_fin, b_fin = self._finite
        a = self.a if a_fin else 0.0
        b = self.b if b_fin else 0.0
        return (a - mu) / sigma, (b - mu) / sigma

    def _log_z(self, xp: Any, alpha: Any, beta: Any, like: Any) -> Any:
        """``log(Phi(beta) - Phi(alpha))``, stable when the mass underflows."""
        a_fin, b_fin = self._finite
        if not a_fin and not b_fin:
            return xp.zeros_like(like)
        if not a_fin:
            return xp.log_ndtr(beta)
        if not b_fin:
            return xp.log_ndtr(-alpha)
        # Work in the tail that keeps Phi small: mirror when the box lies right of mu.
        flip = alpha > 0
        lo = xp.where(flip, -beta, alpha)
        hi = xp.where(flip, -alpha, beta)
        l_hi = xp.log_ndtr(hi)
        return l_hi + log1mexp(xp, xp.log_ndtr(lo) - l_hi)

    def _moments(self, xp: Any, mu: Any, sigma: Any) -> _TNMoments:
        """Mean, variance, ``log Z`` and ``entropy - log sigma`` for ``sigma > 0``."""
        a_fin, b_fin = self._finite
        alpha, beta = self._std_bounds(mu, sigma)
        log_z = self._log_z(xp, alpha, beta, mu)

        # Direct formulas, fine while the box is within ~4 sigma of mu.
        zero = xp.zeros_like(mu)
        d1, d2 = zero, zero  # (phi(a)-phi(b))/Z, (a phi(a) - b phi(b))/Z
        if a_fin:
            ra = xp.exp(log_phi(xp, alpha) - log_z)
            d1, d2 = ra, alpha * ra
        if b_fin:
            rb = xp.exp(log_phi(xp, beta) - log_z)
            d1, d2 = d1 - rb, d2 - beta * rb
        mean = mu + sigma * d1
        var = xp.square(sigma) * xp.maximum0(1.0 + d2 - xp.square(d1))
        h0 = HALF_LOG_2PIE + log_z + 0.5 * d2
        if not (a_fin or b_fin):
            return _TNMoments(log_z, mean, var, h0)

        # Tail formulas. Mirror so the box [ap, ap + L] (sigma units) lies right of 0,
        # shift t = x' - ap >= 0, and use g, h of the continued fraction (see mills_cf):
        #   E[t] = (g_a - w (L + g_b)) / (1 - w),  w = Q(bp) / Q(ap),  Q = 1 - Phi,
        #   Var  = (h_a g_a - w h_b g_b - w L (L + 2 g_b)) / (1 - w) - E[t]^2,
        #   H - log sigma = 1/2 - log(ap + g_a) + log(1 - w) + (ap E[t] - L B) / 2,
        #   B = (bp + g_b) w / (1 - w).  No term cancels catastrophically.
        flip = alpha > 0 if a_fin else xp.zeros_like(mu) > 1.0
        if a_fin and b_fin:
            ap = xp.where(flip, alpha, -beta)
        elif a_fin:
            ap = alpha
        else:
            ap = -beta
        tail = ap >= TAIL
        if xp is NP and not np.any(tail):
            # no element in a tail: the tail formulas would all be discarded by the
            # selection below (96 continued-fraction steps of numpy calls on few numbers)
            return _TNMoments(log_z, mean, var, h0)
        ap_s = xp.where(tail, ap, TAIL)
        g_a, h_a = mills_cf(xp, ap_s)
        if a_fin and b_fin:
            width = (self.b - self.a) / sigma
            bp_s = ap_s + width
            g_b, h_b = mills_cf(xp, bp_s)
            log_w = xp.log_ndtr(-bp_s) - xp.log_ndtr(-ap_s)
            w = xp.exp(log_w)
            one_m_w = -xp.expm1(log_w)
            m_t = (g_a - w * (width + g_b)) / one_m_w
            v_t = (
                h_a * g_a - w * h_b * g_b - w * width * (width + 2.0 * g_b)
            ) / one_m_w - xp.square(m_t)
            big_b = (bp_s + g_b) * w / one_m_w
            h0_t = 0.5 - xp.log(ap_s + g_a) + xp.log1p(-w) + 0.5 * (ap_s * m_t - width * big_b)
        else:  # one bound infinite: the far bound is the infinite one, w = 0
            m_t = g_a
            v_t = h_a * g_a - xp.square(g_a)
            h0_t = 0.5 - xp.log(ap_s + g_a) + 0.5 * ap_s * g_a
        a0 = self.a if a_fin else 0.0
        b0 = self.b if b_fin else 0.0
        mean_t = xp.where(flip, a0 + sigma * m_t, b0 - sigma * m_t)
        var_t = xp.square(sigma) * xp.maximum0(v_t)
        return _TNMoments(
            log_z,
            xp.where(tail, mean_t, mean),
            xp.where(tail, var_t, var),
            xp.where(tail, h0_t, h0),
        )

    def _mean_var(self, xp: Any, mu: Any, sigma: Any) -> tuple[Any, Any]:
        """Truncated mean (clipped into the box) and variance; sigma = 0 gives (clip(mu), 0)."""
        pos = sigma > 0
        mo = self._moments(xp, mu, xp.where(pos, sigma, 1.0))
        mean = xp.clip(mo.mean, self.a, self.b)
        return xp.where(pos, mean, xp.clip(mu, self.a, self.b)), xp.where(pos, mo.var, 0.0)

    # -- API

    def sample(
        self, rng: np.random.Generator, mu: ArrayLike, sigma: ArrayLike | None, n: int
    ) -> FloatArray:
        m, s = self._arrays(mu, sigma, positive=False)
        pos = s > 0
        ss = np.where(pos, s, 1.0)
        u = rng.random((int(n), *m.shape))
        alpha, beta = (self.a - m) / ss, (self.b - m) / ss
        log_z = self._log_z(NP, alpha, beta, m)
        # Inverse CDF in log space, written out because scipy's truncnorm.rvs does not take
        # a Dirac (sigma = 0) and is slower; sample the mirrored variable when the box lies
        # right of mu so that Phi stays small and ndtri_exp stays accurate.
        flip = alpha > 0
        lo = np.where(flip, -beta, alpha)
        with np.errstate(divide="ignore"):
            log_p = np.logaddexp(sp.log_ndtr(lo), np.log(u) + log_z)
        y = sp.ndtri_exp(np.minimum(log_p, 0.0))
        x = np.where(flip, m - ss * y, m + ss * y)
        x = np.clip(x, self.a, self.b)
        return np.where(pos, x, np.clip(m, self.a, self.b))

    def _mean(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return self._mean_var(xp, mu, sigma)[0]

    def _std(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return xp.sqrt(self._mean_var(xp, mu, sigma)[1])

    def _log_prob(self, xp: Any, x: Any, mu: Any, sigma: Any) -> Any:
        alpha, beta = self._std_bounds(mu, sigma)
        log_z = self._log_z(xp, alpha, beta, mu)
        lp = log_phi(xp, (x - mu) / sigma) - xp.log(sigma) - log_z
        inside = (x >= self.a) & (x <= self.b)
        return xp.where(inside, lp, -math.inf)

    def _entropy(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return self._moments(xp, mu, sigma).h0 + xp.log(sigma)

    def _ce_standard(self, xp: Any, mean_p: Any, var_p: Any, qm: Any, qs: Any) -> Any:
        """``H(p, q) - log(sigma_q)`` from p's mean and variance."""
        alpha_q, beta_q = self._std_bounds(qm, qs)
        log_zq = self._log_z(xp, alpha_q, beta_q, qm)
        return LOG_SQRT_2PI + log_zq + (var_p + xp.square(mean_p - qm)) / (2.0 * xp.square(qs))

    def _cross_entropy(self, xp: Any, pm: Any, ps: Any, qm: Any, qs: Any) -> Any:
        pos = ps > 0
        mo = self._moments(xp, pm, xp.where(pos, ps, 1.0))
        mean_p = xp.where(pos, mo.mean, xp.clip(pm, self.a, self.b))
        var_p = xp.where(pos, mo.var, 0.0)
        return self._ce_standard(xp, mean_p, var_p, qm, qs) + xp.log(qs)

    def _kl(self, xp: Any, pm: Any, ps: Any, qm: Any, qs: Any) -> Any:
        pos = ps > 0
        s = xp.where(pos, ps, 1.0)
        mo = self._moments(xp, pm, s)
        # log(sigma_q / sigma_p) kept as one term so that KL(p, p) cancels to rounding.
        kl = self._ce_standard(xp, mo.mean, mo.var, qm, qs) - mo.h0 + xp.log(qs / s)
        return xp.where(pos, kl, math.inf)


@dataclass(frozen=True)
class GaussianFamily(CharacterFamily):
    """Plain normal ``N(mu, sigma^2)`` on the real line (paper Section 4.3)."""

    name: ClassVar[str] = "gaussian"

    def sample(
        self, rng: np.random.Generator, mu: ArrayLike, sigma: ArrayLike | None, n: int
    ) -> FloatArray:
        m, s = self._arrays(mu, sigma, positive=False)
        return m + s * rng.standard_normal((int(n), *m.shape))

    def _mean(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return mu + 0.0 * sigma

    def _std(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return sigma + 0.0 * mu

    def _log_prob(self, xp: Any, x: Any, mu: Any, sigma: Any) -> Any:
        return log_phi(xp, (x - mu) / sigma) - xp.log(sigma)

    def _entropy(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return HALF_LOG_2PIE + xp.log(sigma) + 0.0 * mu

    def _cross_entropy(self, xp: Any, pm: Any, ps: Any, qm: Any, qs: Any) -> Any:
        return (
            LOG_SQRT_2PI
            + xp.log(qs)
            + (xp.square(ps) + xp.square(pm - qm)) / (2.0 * xp.square(qs))
        )

    def _kl(self, xp: Any, pm: Any, ps: Any, qm: Any, qs: Any) -> Any:
        pos = ps > 0
        s = xp.where(pos, ps, 1.0)
        kl = xp.log(qs / s) + (xp.square(s) + xp.square(pm - qm)) / (2.0 * xp.square(qs)) - 0.5
        return xp.where(pos, kl, math.inf)


@dataclass(frozen=True)
class GammaFamily(CharacterFamily):
    """Gamma distribution given by its mean ``mu > 0`` and std ``sigma > 0`` (paper Section 4.3).

    Shape ``k = (mu / sigma)^2`` and scale ``theta = sigma^2 / mu``; support ``(0, inf)``.
    ``sigma = 0`` is the Dirac at ``mu``.
    """

    name: ClassVar[str] = "gamma"
    mu_positive: ClassVar[bool] = True

    @property
    def support(self) -> tuple[float, float]:
        return (0.0, math.inf)

    @staticmethod
    def _shape_scale(xp: Any, mu: Any, sigma: Any) -> tuple[Any, Any]:
        return xp.square(mu / sigma), xp.square(sigma) / mu

    def _arrays(
        self, mu: ArrayLike, sigma: ArrayLike | None, *, positive: bool
    ) -> tuple[FloatArray, FloatArray]:
        m, s = super()._arrays(mu, sigma, positive=positive)
        require(m, m <= 0, "c_mu", "c_mu > 0 for the gamma family")
        return m, s

    def sample(
        self, rng: np.random.Generator, mu: ArrayLike, sigma: ArrayLike | None, n: int
    ) -> FloatArray:
        m, s = self._arrays(mu, sigma, positive=False)
        pos = s > 0
        k, theta = self._shape_scale(NP, m, np.where(pos, s, 1.0))
        x = rng.gamma(np.broadcast_to(k, (int(n), *m.shape)), theta)
        return np.where(pos, x, m)

    def _mean(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return mu + 0.0 * sigma

    def _std(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return sigma + 0.0 * mu

    def _log_prob(self, xp: Any, x: Any, mu: Any, sigma: Any) -> Any:
        k, theta = self._shape_scale(xp, mu, sigma)
        inside = x > 0
        xs = xp.where(inside, x, 1.0)
        lp = (k - 1.0) * xp.log(xs) - xs / theta - xp.lgamma(k) - k * xp.log(theta)
        return xp.where(inside, lp, -math.inf)

    def _entropy(self, xp: Any, mu: Any, sigma: Any) -> Any:
        k, theta = self._shape_scale(xp, mu, sigma)
        return k + xp.log(theta) + xp.lgamma(k) + (1.0 - k) * xp.digamma(k)

    def _cross_entropy(self, xp: Any, pm: Any, ps: Any, qm: Any, qs: Any) -> Any:
        pos = ps > 0
        kp, tp = self._shape_scale(xp, pm, xp.where(pos, ps, 1.0))
        e_log_x = xp.where(pos, xp.digamma(kp) + xp.log(tp), xp.log(pm))  # E_p[log c]
        kq, tq = self._shape_scale(xp, qm, qs)
        return -(kq - 1.0) * e_log_x + pm / tq + xp.lgamma(kq) + kq * xp.log(tq)

    def _kl(self, xp: Any, pm: Any, ps: Any, qm: Any, qs: Any) -> Any:
        pos = ps > 0
        kp, tp = self._shape_scale(xp, pm, xp.where(pos, ps, 1.0))
        kq, tq = self._shape_scale(xp, qm, qs)
        kl = (
            (kp - kq) * xp.digamma(kp)
            - xp.lgamma(kp)
            + xp.lgamma(kq)
            + kq * (xp.log(tq) - xp.log(tp))
            + kp * (tp - tq) / tq
        )
        return xp.where(pos, kl, math.inf)


@dataclass(frozen=True)
class PoissonFamily(CharacterFamily):
    """Poisson distribution with rate ``mu = lambda > 0`` (paper Section 4.3), discrete.

    ``sigma`` is *derived*, ``sqrt(lambda)``: every ``sigma`` argument is ignored (pass
    ``None`` or anything). Samples are non-negative integers returned as floats.
    ``E[log c!]`` in the entropy and cross-entropy is a windowed series over
    ``lambda +- (12 sqrt(lambda) + 20)`` (truncation error below 1e-30 in mass).
    """

    name: ClassVar[str] = "poisson"
    discrete: ClassVar[bool] = True
    sigma_derived: ClassVar[bool] = True
    mu_positive: ClassVar[bool] = True

    @property
    def support(self) -> tuple[float, float]:
        return (0.0, math.inf)

    def _arrays(
        self, mu: ArrayLike, sigma: ArrayLike | None, *, positive: bool
    ) -> tuple[FloatArray, FloatArray]:
        m = np.asarray(mu, dtype=float)
        require_finite(m, "c_mu")
        if positive:
            require(m, m <= 0, "c_mu", "rate c_mu > 0 for the poisson family")
        else:
            require(m, m < 0, "c_mu", "rate c_mu >= 0 for the poisson family")
        return m, m

    def _pq(
        self, p: ParamsLike, q: ParamsLike
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        pm, _ = self._arrays(p[0], None, positive=False)
        qm, _ = self._arrays(q[0], None, positive=True)
        pm, qm = np.broadcast_arrays(pm, qm)
        return pm, pm, qm, qm

    def torch_cross_entropy(self, p: ParamsLike, q: ParamsLike) -> Any:
        pm, qm = torch_params(p[0], q[0])
        return self._cross_entropy(torch_ops(), pm, pm, qm, qm)

    def torch_kl(self, p: ParamsLike, q: ParamsLike) -> Any:
        pm, qm = torch_params(p[0], q[0])
        return self._kl(torch_ops(), pm, pm, qm, qm)

    def torch_log_prob(self, x: Any, mu: Any, sigma: Any = None) -> Any:
        xt, mt = torch_params(x, mu)
        return self._log_prob(torch_ops(), xt, mt, mt)

    def sample(
        self, rng: np.random.Generator, mu: ArrayLike, sigma: ArrayLike | None, n: int
    ) -> FloatArray:
        m, _ = self._arrays(mu, sigma, positive=False)
        return rng.poisson(m, size=(int(n), *m.shape)).astype(float)

    def _mean(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return mu

    def _std(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return xp.sqrt(mu)

    def _log_prob(self, xp: Any, x: Any, mu: Any, sigma: Any) -> Any:
        valid = (x >= 0) & (xp.floor(x) == x)
        xs = xp.where(valid, x, 0.0)
        lp = xp.xlogy(xs, mu) - mu - xp.lgamma(xs + 1.0)
        return xp.where(valid, lp, -math.inf)

    @staticmethod
    def _e_log_factorial(xp: Any, lam: Any) -> Any:
        """``E[log c!]`` for ``c ~ Poisson(lam)``, by a windowed series (no closed form)."""
        lam_max = xp.max_value(lam)
        if not math.isfinite(lam_max):  # NaN/inf rate: let the NaN propagate, not crash
            lam_max = 0.0
        half = 12.0 * math.sqrt(lam_max) + 20.0
        width = math.ceil(2.0 * half) + 2
        start = xp.floor(xp.maximum0(lam - half))
        k = xp.expand_last(start) + xp.arange_like(lam, width)
        lk = xp.lgamma(k + 1.0)
        lam_e = xp.expand_last(lam)
        pmf = xp.exp(xp.xlogy(k, lam_e) - lam_e - lk)
        # Centre on log Gamma(lam + 1) and renormalise: the pmf carries ~eps * lam log lam
        # absolute error in its log, which would otherwise be multiplied by log c! (~1e4).
        centre = xp.lgamma(lam + 1.0)
        return centre + xp.sum_last(pmf * (lk - xp.expand_last(centre))) / xp.sum_last(pmf)

    def _entropy(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return mu - xp.xlogy(mu, mu) + self._e_log_factorial(xp, mu)

    def _cross_entropy(self, xp: Any, pm: Any, ps: Any, qm: Any, qs: Any) -> Any:
        return -pm * xp.log(qm) + qm + self._e_log_factorial(xp, pm)

    def _kl(self, xp: Any, pm: Any, ps: Any, qm: Any, qs: Any) -> Any:
        return xp.xlogy(pm, pm) - pm * xp.log(qm) - pm + qm


FAMILIES: Registry[type[CharacterFamily]] = Registry("character family")
for _cls in (TruncNormFamily, GaussianFamily, GammaFamily, PoissonFamily):
    FAMILIES.register(_cls.name, _cls)


def get_family(name: str, a: float = 0.0, b: float = 1.0) -> CharacterFamily:
    """Instantiate the character family registered as ``name``.

    Args:
        name: one of :data:`FAMILIES` (``truncnorm``, ``gaussian``, ``gamma``, ``poisson``).
        a: lower character bound [-]; used by bounded families (truncnorm) only.
        b: upper character bound [-]; used by bounded families (truncnorm) only.

    Raises:
        RegistryError: unknown ``name``; the message lists the valid names.
        ConfigError: invalid bounds.
    """
    return FAMILIES.get(name).from_box(a, b)
