"""The character space ``C`` (the box of character parameters) and the accuracy metric."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike

from charsim.character.backend import FloatArray
from charsim.character.base import CharacterFamily
from charsim.character.families import get_family
from charsim.character.validation import (
    as_float_array,
    broadcast_params,
    require,
    require_finite,
)
from charsim.errors import ConfigError
from charsim.types import CharacterParams

__all__ = ["DEFAULT_NAMES", "CharacterSpace"]

DEFAULT_NAMES: tuple[str, ...] = ("speed", "safety", "comfort")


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

    def sigma_range(self) -> tuple[float, float]:
        """The range of ``c_sigma`` in this space: ``[sigma_low, sigma_high]``, or for a
        family whose sigma is derived from mu (poisson: sqrt(mu)) that sigma over
        ``[low, high]``."""
        if self.dist.sigma_derived:
            ends = np.asarray(self.dist.std(np.array([self.low, self.high]), None), dtype=float)
            return float(ends.min()), float(ends.max())
        return self.sigma_low, self.sigma_high

    def box_text(self) -> str:
        """The box in words: ``c_mu in [low, high], c_sigma in [s0, s1]``."""
        s0, s1 = self.sigma_range()
        return f"c_mu in [{self.low:g}, {self.high:g}], c_sigma in [{s0:g}, {s1:g}]"

    def beyond(self, trained: CharacterSpace, tol: float = 1e-6) -> bool:
        """Whether this space reaches outside the box of ``trained`` (the space a model was
        trained on): a wider ``c_mu`` range or a larger ``c_sigma``. A smaller ``c_sigma``
        than the trained one's least is not beyond it (a deterministic character is the
        limit of a narrow one)."""
        return (self.low < trained.low - tol or self.high > trained.high + tol
                or self.sigma_range()[1] > trained.sigma_range()[1] + tol)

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
        m = as_float_array(mu, "c_mu")
        require_finite(m, "c_mu")
        if m.ndim == 0 or m.shape[-1] != self.n:
            raise ConfigError(f"c_mu has shape {m.shape}; need last axis of size n={self.n}")
        require(m, (m < self.low) | (m > self.high), "c_mu", f"{self.low} <= c_mu <= {self.high}")
        if self.dist.sigma_derived:
            return self.dist.validate_params(m, None)
        if sigma is None:
            raise ConfigError(f"c_sigma is required for the {self.family} family; got None")
        s = as_float_array(sigma, "c_sigma")
        require_finite(s, "c_sigma")
        lo_ok = "c_sigma >= 0" if allow_deterministic else "c_sigma > 0"
        require(s, (s < 0) if allow_deterministic else (s <= 0), "c_sigma", lo_ok)
        require(
            s,
            (s < self.sigma_low) | (s > self.sigma_high),
            "c_sigma",
            f"{self.sigma_low} <= c_sigma <= {self.sigma_high}",
        )
        return broadcast_params(m, s)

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
