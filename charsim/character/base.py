"""The :class:`CharacterFamily` interface: one family of character distributions, vectorised."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from charsim.character.backend import NP, FloatArray, torch_ops, torch_params
from charsim.character.validation import (
    as_float_array,
    broadcast_params,
    require,
    require_finite,
)
from charsim.errors import ConfigError
from charsim.types import CharacterParams

__all__ = ["CharacterFamily", "ParamsLike", "sum_components"]

ParamsLike = CharacterParams | tuple[Any, Any]


def sum_components(values: Any, axis: int = -1) -> Any:
    """Sum per-component values (e.g. KL divergences [nats]) over the component axis.

    Works for numpy arrays and torch tensors alike.
    """
    if isinstance(values, np.ndarray | float | int | list | tuple):
        return np.sum(np.asarray(values, dtype=float), axis=axis)
    return values.sum(dim=axis)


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
        m = as_float_array(mu, "c_mu")
        require_finite(m, "c_mu")
        if self.mu_positive:
            require(m, m <= 0, "c_mu", f"c_mu > 0 for the {self.name} family")
        if self.sigma_derived:
            s = self._std(NP, m, m)
            return CharacterParams(m, s)
        if sigma is None:
            raise ConfigError(f"c_sigma is required for the {self.name} family; got None")
        s = as_float_array(sigma, "c_sigma")
        require_finite(s, "c_sigma")
        require(
            s,
            s <= 0,
            "c_sigma",
            "c_sigma > 0 (a configured character distribution cannot be a Dirac)",
        )
        return broadcast_params(m, s)

    def _arrays(
        self, mu: ArrayLike, sigma: ArrayLike | None, *, positive: bool
    ) -> tuple[FloatArray, FloatArray]:
        """Internal conversion: broadcast, reject negative (or, if ``positive``, zero) sigma."""
        m = np.asarray(mu, dtype=float)
        require_finite(m, "c_mu")
        if self.sigma_derived:
            return m, m  # placeholder sigma, never used
        if sigma is None:
            raise ConfigError(f"c_sigma is required for the {self.name} family; got None")
        s = np.asarray(sigma, dtype=float)
        require_finite(s, "c_sigma")
        if positive:
            require(
                s,
                s <= 0,
                "c_sigma",
                "c_sigma > 0 here (log-density/entropy of a Dirac is undefined)",
            )
        else:
            require(s, s < 0, "c_sigma", "c_sigma >= 0")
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
        return np.asarray(self._mean(NP, *self._arrays(mu, sigma, positive=False)))

    def std(self, mu: ArrayLike, sigma: ArrayLike | None) -> FloatArray:
        """Standard deviation of the character ``sqrt(Var[c])`` [-]."""
        return np.asarray(self._std(NP, *self._arrays(mu, sigma, positive=False)))

    def log_prob(self, x: ArrayLike, mu: ArrayLike, sigma: ArrayLike | None) -> FloatArray:
        """Log density (log mass for discrete families) of ``x``; ``-inf`` outside the support."""
        m, s = self._arrays(mu, sigma, positive=True)
        xa = np.asarray(x, dtype=float)
        with np.errstate(divide="ignore"):
            return np.asarray(self._log_prob(NP, *np.broadcast_arrays(xa, m, s)))

    def entropy(self, mu: ArrayLike, sigma: ArrayLike | None) -> FloatArray:
        """(Differential) entropy per component [nats]."""
        return np.asarray(self._entropy(NP, *self._arrays(mu, sigma, positive=True)))

    def cross_entropy(self, p: ParamsLike, q: ParamsLike) -> FloatArray:
        """Cross-entropy ``H(p, q) = -E_p[log q(c)]`` per component [nats].

        ``p`` is the true distribution (``sigma_p = 0`` allowed), ``q`` the inferred one.
        This is the IIN objective of paper Section 3.2.
        """
        pm, ps, qm, qs = self._pq(p, q)
        with np.errstate(divide="ignore"):
            return np.asarray(self._cross_entropy(NP, pm, ps, qm, qs))

    def kl(self, p: ParamsLike, q: ParamsLike) -> FloatArray:
        """KL divergence ``KL(p || q)`` per component [nats]; ``+inf`` where ``sigma_p = 0``.

        Closed forms throughout; ``KL(p, p)`` is 0 up to rounding (~1e-16, possibly negative).
        """
        pm, ps, qm, qs = self._pq(p, q)
        with np.errstate(divide="ignore"):
            return np.asarray(self._kl(NP, pm, ps, qm, qs))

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
        return self._cross_entropy(torch_ops(), *torch_params(p[0], p[1], q[0], q[1]))

    def torch_kl(self, p: ParamsLike, q: ParamsLike) -> Any:
        """Differentiable :meth:`kl` on tensors of shape ``(..., N)`` [nats]."""
        return self._kl(torch_ops(), *torch_params(p[0], p[1], q[0], q[1]))

    def torch_log_prob(self, x: Any, mu: Any, sigma: Any) -> Any:
        """Differentiable :meth:`log_prob` on tensors."""
        return self._log_prob(torch_ops(), *torch_params(x, mu, sigma))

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
