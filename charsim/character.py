"""Character distributions and the character space (paper Definition 2.1, Sections 3.2, 4.3).

A driver's *character* is a vector ``c = [c_1, ..., c_N]`` of reward weights (default
``N = 3``: speed, safety, comfort). Each component is drawn independently from a
one-parameter-pair distribution ``f(c_n; c_{n,mu}, c_{n,sigma})``. The paper's default is a
Gaussian truncated to the character box ``[a, b]``; Section 4.3 also uses the plain Gaussian,
the Gamma and the Poisson distribution. All of them sit behind :class:`CharacterFamily`.

Every method is vectorised: parameters broadcast against each other, and the last axis is
usually the component axis ``N`` (only :meth:`CharacterFamily.kl_sum` and friends rely on
that). Divergences are returned per component; sum them with :func:`sum_components`.

The maths is written once against a tiny array namespace and evaluated either with
numpy/scipy or with torch (``torch_*`` methods, differentiable, for the IIN loss of paper
Algorithm 2). torch is imported lazily, so importing this module stays light; it never
imports libsumo/traci/sumolib.

Units: characters are dimensionless reward weights, so every quantity here is
dimensionless; entropies, cross-entropies and KL divergences are in nats.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import cached_property
from typing import Any, ClassVar, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special as sp

from charsim.errors import ConfigError
from charsim.registry import Registry

__all__ = [
    "DEFAULT_NAMES",
    "FAMILIES",
    "CharacterFamily",
    "CharacterParams",
    "CharacterSpace",
    "GammaFamily",
    "GaussianFamily",
    "PoissonFamily",
    "TruncNormFamily",
    "get_family",
    "sum_components",
]

FloatArray = NDArray[np.float64]
DEFAULT_NAMES: tuple[str, ...] = ("speed", "safety", "comfort")

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_HALF_LOG_2PIE = 0.5 * math.log(2.0 * math.pi * math.e)
_LN2 = math.log(2.0)


from charsim.types import CharacterParams  # noqa: E402  (shared record, re-exported)


def _broadcast_params(m: NDArray[np.float64], s: NDArray[np.float64]) -> CharacterParams:
    """Validated (mu, sigma) broadcast to one shape, as fresh arrays."""
    try:
        m, s = np.broadcast_arrays(m, s)
    except ValueError as exc:
        raise ConfigError(f"c_mu shape {m.shape} and c_sigma shape {s.shape} do not broadcast") from exc
    return CharacterParams(m.copy(), s.copy())

ParamsLike = CharacterParams | tuple[Any, Any]


def sum_components(values: Any, axis: int = -1) -> Any:
    """Sum per-component values (e.g. KL divergences [nats]) over the component axis.

    Works for numpy arrays and torch tensors alike.
    """
    if isinstance(values, np.ndarray | float | int | list | tuple):
        return np.sum(np.asarray(values, dtype=float), axis=axis)
    return values.sum(dim=axis)


# --------------------------------------------------------------------------------------
# Array namespaces: the divergences are written once and evaluated with numpy or torch.
# --------------------------------------------------------------------------------------


class _NumpyOps:
    """numpy/scipy implementations of the few primitives the maths needs."""

    log = staticmethod(np.log)
    exp = staticmethod(np.exp)
    sqrt = staticmethod(np.sqrt)
    log1p = staticmethod(np.log1p)
    expm1 = staticmethod(np.expm1)
    square = staticmethod(np.square)
    floor = staticmethod(np.floor)
    where = staticmethod(np.where)
    log_ndtr = staticmethod(sp.log_ndtr)
    lgamma = staticmethod(sp.gammaln)
    digamma = staticmethod(sp.digamma)
    xlogy = staticmethod(sp.xlogy)

    @staticmethod
    def clip(x: Any, lo: float, hi: float) -> Any:
        return np.clip(x, lo, hi)

    @staticmethod
    def maximum0(x: Any) -> Any:
        return np.maximum(x, 0.0)

    @staticmethod
    def zeros_like(x: Any) -> Any:
        return np.zeros_like(x)

    @staticmethod
    def full_like(x: Any, v: float) -> Any:
        return np.full_like(x, v)

    @staticmethod
    def arange_like(x: Any, n: int) -> Any:
        return np.arange(n, dtype=float)

    @staticmethod
    def max_value(x: Any) -> float:
        return float(np.max(x)) if np.size(x) else 0.0

    @staticmethod
    def sum_last(x: Any) -> Any:
        return np.sum(x, axis=-1)

    @staticmethod
    def expand_last(x: Any) -> Any:
        return x[..., None]


class _TorchOps:
    """torch implementations; gradients flow through every primitive used."""

    def __init__(self) -> None:
        import torch  # lazy: keep `import charsim.character` light

        self.t = torch
        self.log = torch.log
        self.exp = torch.exp
        self.sqrt = torch.sqrt
        self.log1p = torch.log1p
        self.expm1 = torch.expm1
        self.square = torch.square
        self.floor = torch.floor
        self.where = torch.where
        self.log_ndtr = torch.special.log_ndtr
        self.lgamma = torch.lgamma
        self.digamma = torch.digamma
        self.xlogy = torch.special.xlogy

    def clip(self, x: Any, lo: float, hi: float) -> Any:
        return self.t.clamp(
            x, min=None if lo == -math.inf else lo, max=None if hi == math.inf else hi
        )

    def maximum0(self, x: Any) -> Any:
        return self.t.clamp(x, min=0.0)

    def zeros_like(self, x: Any) -> Any:
        return self.t.zeros_like(x)

    def full_like(self, x: Any, v: float) -> Any:
        return self.t.full_like(x, v)

    def arange_like(self, x: Any, n: int) -> Any:
        return self.t.arange(n, dtype=x.dtype, device=x.device)

    def max_value(self, x: Any) -> float:
        return float(x.detach().max()) if x.numel() else 0.0

    def sum_last(self, x: Any) -> Any:
        return x.sum(dim=-1)

    def expand_last(self, x: Any) -> Any:
        return x.unsqueeze(-1)


_NP = _NumpyOps()
_TORCH: _TorchOps | None = None


def _torch_ops() -> _TorchOps:
    global _TORCH
    if _TORCH is None:
        _TORCH = _TorchOps()
    return _TORCH


def _torch_params(*xs: Any) -> list[Any]:
    """Broadcast tensors (or numbers) to one shape and a common floating dtype."""
    torch = _torch_ops().t
    ts = [x if isinstance(x, torch.Tensor) else torch.as_tensor(x) for x in xs]
    dtype = torch.promote_types(torch.float32, ts[0].dtype)
    for t in ts[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    ts = [t.to(dtype) for t in ts]
    return list(torch.broadcast_tensors(*ts))


def _log1mexp(xp: Any, x: Any) -> Any:
    """``log(1 - exp(x))`` for ``x <= 0``, accurate on both ends (Maechler 2012)."""
    near0 = x > -_LN2
    x1 = xp.where(near0, x, -1.0)  # safe inputs: no inf/nan in the branch not taken
    x2 = xp.where(near0, -1.0, x)
    return xp.where(near0, xp.log(-xp.expm1(x1)), xp.log1p(-xp.exp(x2)))


def _log_phi(xp: Any, z: Any) -> Any:
    """Log density of the standard normal."""
    return -0.5 * xp.square(z) - _LOG_SQRT_2PI


# --------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------


def _as_float_array(x: ArrayLike, what: str) -> FloatArray:
    try:
        return np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{what} must be numeric, got {x!r}") from exc


def _first_bad(arr: FloatArray, bad: NDArray[np.bool_]) -> str:
    """Describe the first offending element of ``arr`` (value and index)."""
    idx = tuple(int(i) for i in np.argwhere(bad)[0])
    val = float(arr[idx])
    where = f" at index {idx}" if idx else ""
    return f"{val!r}{where}"


def _require(arr: FloatArray, bad: NDArray[np.bool_] | np.bool_, what: str, valid: str) -> None:
    bad = np.asarray(bad)
    if bad.any():
        raise ConfigError(
            f"{what}={_first_bad(arr, np.broadcast_to(bad, arr.shape))}; need {valid}"
        )


def _require_finite(arr: FloatArray, what: str) -> None:
    _require(arr, ~np.isfinite(arr), what, "a finite number (not NaN or inf)")


# --------------------------------------------------------------------------------------
# Families
# --------------------------------------------------------------------------------------


class CharacterFamily(ABC):
    """One family of character distributions ``f(c; c_mu, c_sigma)``, vectorised.

    Subclasses implement the maths once over an array namespace ``xp`` (numpy or torch);
    the public numpy methods validate and convert, the ``torch_*`` methods take tensors of
    shape ``(..., N)`` and are differentiable.

    Degenerate ``sigma = 0`` (a deterministic, Dirac character) is accepted by
    :meth:`sample`, :meth:`mean`, :meth:`std` and as the *first* (true) argument of
    :meth:`cross_entropy` (giving ``-log q(mean_p)``) and :meth:`kl` (``+inf``; a Dirac has
    differential entropy ``-inf``). :meth:`log_prob`, :meth:`entropy` and the second (inferred)
    argument of the divergences need ``sigma > 0``. User-configured parameters go through
    :meth:`validate_params`, which rejects ``sigma <= 0``.
    """

    name: ClassVar[str]
    discrete: ClassVar[bool] = False
    #: ``c_sigma`` is a function of ``c_mu`` (Poisson) and the given sigma is ignored.
    sigma_derived: ClassVar[bool] = False
    #: ``c_mu`` must be > 0 (Gamma mean, Poisson rate).
    mu_positive: ClassVar[bool] = False

    # ---- construction -----------------------------------------------------------------

    @classmethod
    def from_box(cls, a: float, b: float) -> CharacterFamily:
        """Build the family for a character box ``[a, b]``; only bounded families use it."""
        return cls()

    @property
    def support(self) -> tuple[float, float]:
        """Closed interval containing every possible character value [-]."""
        return (-math.inf, math.inf)

    # ---- validation -------------------------------------------------------------------

    def validate_params(self, mu: ArrayLike, sigma: ArrayLike | None) -> CharacterParams:
        """Check user-configured parameters and return them as broadcast float arrays.

        Raises:
            ConfigError: a value is NaN/inf, ``sigma <= 0``, or ``mu`` is outside the
                family's domain; the message names the value and the valid range.
        """
        m = _as_float_array(mu, "c_mu")
        _require_finite(m, "c_mu")
        if self.mu_positive:
            _require(m, m <= 0, "c_mu", f"c_mu > 0 for the {self.name} family")
        if self.sigma_derived:
            s = self._std(_NP, m, m)
            return CharacterParams(m, s)
        if sigma is None:
            raise ConfigError(f"c_sigma is required for the {self.name} family; got None")
        s = _as_float_array(sigma, "c_sigma")
        _require_finite(s, "c_sigma")
        _require(
            s,
            s <= 0,
            "c_sigma",
            "c_sigma > 0 (a configured character distribution cannot be a Dirac)",
        )
        return _broadcast_params(m, s)

    def _arrays(
        self, mu: ArrayLike, sigma: ArrayLike | None, *, positive: bool
    ) -> tuple[FloatArray, FloatArray]:
        """Internal conversion: broadcast, reject negative (or, if ``positive``, zero) sigma."""
        m = np.asarray(mu, dtype=float)
        if self.sigma_derived:
            return m, m  # placeholder sigma, never used
        if sigma is None:
            raise ConfigError(f"c_sigma is required for the {self.name} family; got None")
        s = np.asarray(sigma, dtype=float)
        if positive:
            _require(
                s,
                s <= 0,
                "c_sigma",
                "c_sigma > 0 here (log-density/entropy of a Dirac is undefined)",
            )
        else:
            _require(s, s < 0, "c_sigma", "c_sigma >= 0")
        m, s = np.broadcast_arrays(m, s)
        return m, s

    # ---- public numpy API -------------------------------------------------------------

    @abstractmethod
    def sample(
        self, rng: np.random.Generator, mu: ArrayLike, sigma: ArrayLike | None, n: int
    ) -> FloatArray:
        """Draw ``n`` characters per parameter set; returns shape ``(n, *broadcast_shape)`` [-]."""

    def mean(self, mu: ArrayLike, sigma: ArrayLike | None) -> FloatArray:
        """Expected character ``E[c]`` [-]."""
        return np.asarray(self._mean(_NP, *self._arrays(mu, sigma, positive=False)))

    def std(self, mu: ArrayLike, sigma: ArrayLike | None) -> FloatArray:
        """Standard deviation of the character ``sqrt(Var[c])`` [-]."""
        return np.asarray(self._std(_NP, *self._arrays(mu, sigma, positive=False)))

    def log_prob(self, x: ArrayLike, mu: ArrayLike, sigma: ArrayLike | None) -> FloatArray:
        """Log density (log mass for discrete families) of ``x``; ``-inf`` outside the support."""
        m, s = self._arrays(mu, sigma, positive=True)
        xa = np.asarray(x, dtype=float)
        with np.errstate(divide="ignore"):
            return np.asarray(self._log_prob(_NP, *np.broadcast_arrays(xa, m, s)))

    def entropy(self, mu: ArrayLike, sigma: ArrayLike | None) -> FloatArray:
        """(Differential) entropy per component [nats]."""
        return np.asarray(self._entropy(_NP, *self._arrays(mu, sigma, positive=True)))

    def cross_entropy(self, p: ParamsLike, q: ParamsLike) -> FloatArray:
        """Cross-entropy ``H(p, q) = -E_p[log q(c)]`` per component [nats].

        ``p`` is the true distribution (``sigma_p = 0`` allowed), ``q`` the inferred one.
        This is the IIN objective of paper Section 3.2.
        """
        pm, ps, qm, qs = self._pq(p, q)
        with np.errstate(divide="ignore"):
            return np.asarray(self._cross_entropy(_NP, pm, ps, qm, qs))

    def kl(self, p: ParamsLike, q: ParamsLike) -> FloatArray:
        """KL divergence ``KL(p || q)`` per component [nats]; ``+inf`` where ``sigma_p = 0``.

        Closed forms throughout; ``KL(p, p)`` is 0 up to rounding (~1e-16, possibly negative).
        """
        pm, ps, qm, qs = self._pq(p, q)
        with np.errstate(divide="ignore"):
            return np.asarray(self._kl(_NP, pm, ps, qm, qs))

    def cross_entropy_sum(self, p: ParamsLike, q: ParamsLike) -> FloatArray:
        """:meth:`cross_entropy` summed over the last (component) axis [nats]."""
        return np.asarray(sum_components(self.cross_entropy(p, q)))

    def kl_sum(self, p: ParamsLike, q: ParamsLike) -> FloatArray:
        """:meth:`kl` summed over the last (component) axis [nats]."""
        return np.asarray(sum_components(self.kl(p, q)))

    def _pq(
        self, p: ParamsLike, q: ParamsLike
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        pm, ps = self._arrays(p[0], p[1], positive=False)
        qm, qs = self._arrays(q[0], q[1], positive=True)
        pm, ps, qm, qs = np.broadcast_arrays(pm, ps, qm, qs)
        return pm, ps, qm, qs

    # ---- torch API (differentiable) ---------------------------------------------------

    def torch_cross_entropy(self, p: ParamsLike, q: ParamsLike) -> Any:
        """Differentiable :meth:`cross_entropy` on tensors of shape ``(..., N)`` [nats].

        ``q`` (the network output) must have ``sigma > 0`` (e.g. a softplus head); this is not
        checked, to keep the loss free of host synchronisation.
        """
        return self._cross_entropy(_torch_ops(), *_torch_params(p[0], p[1], q[0], q[1]))

    def torch_kl(self, p: ParamsLike, q: ParamsLike) -> Any:
        """Differentiable :meth:`kl` on tensors of shape ``(..., N)`` [nats]."""
        return self._kl(_torch_ops(), *_torch_params(p[0], p[1], q[0], q[1]))

    def torch_log_prob(self, x: Any, mu: Any, sigma: Any) -> Any:
        """Differentiable :meth:`log_prob` on tensors."""
        return self._log_prob(_torch_ops(), *_torch_params(x, mu, sigma))

    # ---- maths, written once over the namespace ``xp`` ----------------------------------

    @abstractmethod
    def _mean(self, xp: Any, mu: Any, sigma: Any) -> Any: ...

    @abstractmethod
    def _std(self, xp: Any, mu: Any, sigma: Any) -> Any: ...

    @abstractmethod
    def _log_prob(self, xp: Any, x: Any, mu: Any, sigma: Any) -> Any: ...

    @abstractmethod
    def _entropy(self, xp: Any, mu: Any, sigma: Any) -> Any: ...

    @abstractmethod
    def _cross_entropy(self, xp: Any, pm: Any, ps: Any, qm: Any, qs: Any) -> Any: ...

    @abstractmethod
    def _kl(self, xp: Any, pm: Any, ps: Any, qm: Any, qs: Any) -> Any: ...


class _TNMoments(NamedTuple):
    """Moments of ``TN(mu, sigma; a, b)`` (``sigma > 0``).

    ``log_z = log(Phi(beta) - Phi(alpha))``; ``h0 = entropy - log(sigma)`` [nats].
    """

    log_z: Any
    mean: Any
    var: Any
    h0: Any


# Mirrored distance from mu to the box, in sigma units, above which the tail formulas
# (continued fraction) replace the direct ones; 48 CF terms give full double precision there.
_TAIL = 4.0
_CF_TERMS = 48


def _mills_cf(xp: Any, x: Any) -> tuple[Any, Any]:
    """``g = rho(x) - x`` and ``h = 1/g - x`` for the normal hazard ``rho = phi / (1 - Phi)``.

    From Laplace's continued fraction ``rho(x) = x + 1/(x + 2/(x + 3/(x + ...)))``, i.e.
    ``g = K_1``, ``h = K_2`` with ``K_j = j / (x + K_{j+1})``; accurate for ``x >= 4``.
    Avoids the ``rho - x`` cancellation that ruins tail variances (``x**4 * eps``).
    """
    k = xp.zeros_like(x)
    k2 = k
    for j in range(_CF_TERMS, 0, -1):
        k2, k = k, j / (x + k)
    return k, k2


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
        return l_hi + _log1mexp(xp, xp.log_ndtr(lo) - l_hi)

    def _moments(self, xp: Any, mu: Any, sigma: Any) -> _TNMoments:
        """Mean, variance, ``log Z`` and ``entropy - log sigma`` for ``sigma > 0``."""
        a_fin, b_fin = self._finite
        alpha, beta = self._std_bounds(mu, sigma)
        log_z = self._log_z(xp, alpha, beta, mu)

        # Direct formulas, fine while the box is within ~4 sigma of mu.
        zero = xp.zeros_like(mu)
        d1, d2 = zero, zero  # (phi(a)-phi(b))/Z, (a phi(a) - b phi(b))/Z
        if a_fin:
            ra = xp.exp(_log_phi(xp, alpha) - log_z)
            d1, d2 = ra, alpha * ra
        if b_fin:
            rb = xp.exp(_log_phi(xp, beta) - log_z)
            d1, d2 = d1 - rb, d2 - beta * rb
        mean = mu + sigma * d1
        var = xp.square(sigma) * xp.maximum0(1.0 + d2 - xp.square(d1))
        h0 = _HALF_LOG_2PIE + log_z + 0.5 * d2
        if not (a_fin or b_fin):
            return _TNMoments(log_z, mean, var, h0)

        # Tail formulas. Mirror so the box [ap, ap + L] (sigma units) lies right of 0,
        # shift t = x' - ap >= 0, and use g, h of the continued fraction (see _mills_cf):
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
        tail = ap >= _TAIL
        ap_s = xp.where(tail, ap, _TAIL)
        g_a, h_a = _mills_cf(xp, ap_s)
        if a_fin and b_fin:
            width = (self.b - self.a) / sigma
            bp_s = ap_s + width
            g_b, h_b = _mills_cf(xp, bp_s)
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
        log_z = self._log_z(_NP, alpha, beta, m)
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
        lp = _log_phi(xp, (x - mu) / sigma) - xp.log(sigma) - log_z
        inside = (x >= self.a) & (x <= self.b)
        return xp.where(inside, lp, -math.inf)

    def _entropy(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return self._moments(xp, mu, sigma).h0 + xp.log(sigma)

    def _ce_standard(self, xp: Any, mean_p: Any, var_p: Any, qm: Any, qs: Any) -> Any:
        """``H(p, q) - log(sigma_q)`` from p's mean and variance."""
        alpha_q, beta_q = self._std_bounds(qm, qs)
        log_zq = self._log_z(xp, alpha_q, beta_q, qm)
        return _LOG_SQRT_2PI + log_zq + (var_p + xp.square(mean_p - qm)) / (2.0 * xp.square(qs))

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
        return _log_phi(xp, (x - mu) / sigma) - xp.log(sigma)

    def _entropy(self, xp: Any, mu: Any, sigma: Any) -> Any:
        return _HALF_LOG_2PIE + xp.log(sigma) + 0.0 * mu

    def _cross_entropy(self, xp: Any, pm: Any, ps: Any, qm: Any, qs: Any) -> Any:
        return (
            _LOG_SQRT_2PI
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
        _require(m, m <= 0, "c_mu", "c_mu > 0 for the gamma family")
        return m, s

    def sample(
        self, rng: np.random.Generator, mu: ArrayLike, sigma: ArrayLike | None, n: int
    ) -> FloatArray:
        m, s = self._arrays(mu, sigma, positive=False)
        pos = s > 0
        k, theta = self._shape_scale(_NP, m, np.where(pos, s, 1.0))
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
        if positive:
            _require(m, m <= 0, "c_mu", "rate c_mu > 0 for the poisson family")
        else:
            _require(m, m < 0, "c_mu", "rate c_mu >= 0 for the poisson family")
        return m, m

    def _pq(
        self, p: ParamsLike, q: ParamsLike
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        pm, _ = self._arrays(p[0], None, positive=False)
        qm, _ = self._arrays(q[0], None, positive=True)
        pm, qm = np.broadcast_arrays(pm, qm)
        return pm, pm, qm, qm

    def torch_cross_entropy(self, p: ParamsLike, q: ParamsLike) -> Any:
        pm, qm = _torch_params(p[0], q[0])
        return self._cross_entropy(_torch_ops(), pm, pm, qm, qm)

    def torch_kl(self, p: ParamsLike, q: ParamsLike) -> Any:
        pm, qm = _torch_params(p[0], q[0])
        return self._kl(_torch_ops(), pm, pm, qm, qm)

    def torch_log_prob(self, x: Any, mu: Any, sigma: Any = None) -> Any:
        xt, mt = _torch_params(x, mu)
        return self._log_prob(_torch_ops(), xt, mt, mt)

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


# --------------------------------------------------------------------------------------
# Character space
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CharacterSpace:
    """The character box ``C``: ``N`` components, their distribution family and ranges.

    Attributes:
        n: number of character components ``N`` [-].
        names: component names; default ``("speed", "safety", "comfort")`` for ``n = 3``,
            else ``("c1", ..., "cN")``.
        family: registered family name (see :data:`FAMILIES`).
        low: lower bound ``a`` of ``c_mu`` and, for truncnorm, of the character itself [-].
        high: upper bound ``b`` (``a < b``) [-].
        sigma_low: lower bound of ``c_sigma`` [-]; 0 allows deterministic characters.
        sigma_high: upper bound of ``c_sigma`` [-]. Ignored for families whose sigma is
            derived (poisson: ``sqrt(c_mu)``).
    """

    n: int = 3
    names: tuple[str, ...] | None = None
    family: str = "truncnorm"
    low: float = 0.0
    high: float = 1.0
    sigma_low: float = 0.0
    sigma_high: float = 0.2

    def __post_init__(self) -> None:
        if isinstance(self.n, bool) or not isinstance(self.n, int | np.integer) or self.n < 1:
            raise ConfigError(f"character size n={self.n!r}; need an integer >= 1")
        object.__setattr__(self, "n", int(self.n))
        names = self.names
        if names is None:
            names = DEFAULT_NAMES if self.n == 3 else tuple(f"c{i + 1}" for i in range(self.n))
        names = tuple(str(s) for s in names)
        if len(names) != self.n:
            raise ConfigError(
                f"character names {names!r} has {len(names)} entries; need n={self.n}"
            )
        if len(set(names)) != len(names):
            raise ConfigError(f"character names {names!r} contain duplicates; need unique names")
        object.__setattr__(self, "names", names)
        for attr in ("low", "high", "sigma_low", "sigma_high"):
            v = getattr(self, attr)
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise ConfigError(f"character {attr}={v!r}; need a finite number") from None
            if not math.isfinite(fv):
                raise ConfigError(f"character {attr}={fv!r}; need a finite number (not NaN or inf)")
            object.__setattr__(self, attr, fv)
        if not self.low < self.high:
            raise ConfigError(f"character bounds a={self.low!r} >= b={self.high!r}; need a < b")
        if self.sigma_low < 0:
            raise ConfigError(
                f"character sigma_low={self.sigma_low!r} < 0; need 0 <= sigma_low <= sigma_high"
            )
        if self.sigma_low > self.sigma_high:
            raise ConfigError(
                f"character sigma_low={self.sigma_low!r} > sigma_high={self.sigma_high!r}; "
                "need sigma_low <= sigma_high"
            )
        dist = get_family(self.family, self.low, self.high)
        if dist.mu_positive and self.low <= 0:
            raise ConfigError(
                f"character low={self.low!r} for family {self.family!r}; need low > 0 (c_mu > 0)"
            )
        self.__dict__["_dist"] = dist  # a cache, not a field: keeps eq/hash/asdict to the config

    @property
    def dist(self) -> CharacterFamily:
        """The :class:`CharacterFamily` instance (truncnorm: truncated to ``[low, high]``)."""
        dist: CharacterFamily = self.__dict__["_dist"]
        return dist

    @cached_property
    def _centre(self) -> tuple[FloatArray, FloatArray]:
        mu = np.full(self.n, 0.5 * (self.low + self.high))
        sigma = np.full(self.n, 0.5 * (self.sigma_low + self.sigma_high))
        if self.dist.sigma_derived:
            sigma = self.dist.std(mu, None)
        return mu, sigma

    def sample_params(self, rng: np.random.Generator, n: int) -> CharacterParams:
        """Draw ``n`` characters' parameters uniformly over the box.

        Returns:
            ``(mu, sigma)``, each shape ``(n, N)`` [-]: ``mu ~ U[low, high]``,
            ``sigma ~ U[sigma_low, sigma_high]`` (poisson: ``sigma = sqrt(mu)``).
        """
        mu = rng.uniform(self.low, self.high, size=(int(n), self.n))
        sigma = rng.uniform(self.sigma_low, self.sigma_high, size=(int(n), self.n))
        if self.dist.sigma_derived:
            sigma = self.dist.std(mu, None)
        return CharacterParams(mu, sigma)

    def prior_mean(self) -> FloatArray:
        """Centre of the ``c_mu`` box, shape ``(N,)`` [-]: the prior-mean baseline guess."""
        return self._centre[0].copy()

    def prior_params(self) -> CharacterParams:
        """Centre of the box for both ``c_mu`` and ``c_sigma``, each shape ``(N,)`` [-]."""
        mu, sigma = self._centre
        return CharacterParams(mu.copy(), sigma.copy())

    def validate_params(
        self, mu: ArrayLike, sigma: ArrayLike | None, *, allow_deterministic: bool = False
    ) -> CharacterParams:
        """Check a user-configured character against this space.

        Args:
            mu: ``c_mu``, shape ``(..., N)`` [-]; must lie in ``[low, high]``.
            sigma: ``c_sigma``, shape ``(..., N)`` [-]; must be > 0 (>= 0 with
                ``allow_deterministic``) and within ``[sigma_low, sigma_high]``.
            allow_deterministic: accept ``sigma = 0`` (a Dirac character).

        Raises:
            ConfigError: naming the offending value and the valid range.
        """
        m = _as_float_array(mu, "c_mu")
        _require_finite(m, "c_mu")
        if m.ndim == 0 or m.shape[-1] != self.n:
            raise ConfigError(f"c_mu has shape {m.shape}; need last axis of size n={self.n}")
        _require(m, (m < self.low) | (m > self.high), "c_mu", f"{self.low} <= c_mu <= {self.high}")
        if self.dist.sigma_derived:
            return self.dist.validate_params(m, None)
        if sigma is None:
            raise ConfigError(f"c_sigma is required for the {self.family} family; got None")
        s = _as_float_array(sigma, "c_sigma")
        _require_finite(s, "c_sigma")
        lo_ok = "c_sigma >= 0" if allow_deterministic else "c_sigma > 0"
        _require(s, (s < 0) if allow_deterministic else (s <= 0), "c_sigma", lo_ok)
        _require(
            s,
            (s < self.sigma_low) | (s > self.sigma_high),
            "c_sigma",
            f"{self.sigma_low} <= c_sigma <= {self.sigma_high}",
        )
        return _broadcast_params(m, s)

    def expected_character(self, mu: ArrayLike, sigma: ArrayLike | None) -> FloatArray:
        """``E[c]`` per component [-]: the true (truncated) mean, for the paper's eq. (1) reward."""
        return self.dist.mean(mu, sigma)

    def sample_character(
        self, rng: np.random.Generator, mu: ArrayLike, sigma: ArrayLike | None
    ) -> FloatArray:
        """Draw one momentary character ``c ~ f(c; mu, sigma, a, b)`` per parameter row [-]."""
        return np.asarray(self.dist.sample(rng, mu, sigma, 1)[0])

    def accuracy(self, mu_true: ArrayLike, mu_hat: ArrayLike) -> FloatArray:
        """Paper's inference accuracy ``1 - ||c_mu - c_hat_mu||^2 / N`` per row [-].

        Args:
            mu_true: true ``c_mu``, shape ``(..., N)``.
            mu_hat: inferred ``c_mu``, shape ``(..., N)``.
        """
        t = np.asarray(mu_true, dtype=float)
        h = np.asarray(mu_hat, dtype=float)
        if t.shape[-1:] != (self.n,) or h.shape[-1:] != (self.n,):
            raise ConfigError(
                f"accuracy needs last axis n={self.n}; got shapes {t.shape} and {h.shape}"
            )
        return np.asarray(1.0 - np.sum(np.square(t - h), axis=-1) / self.n)
