"""One small interface for every character-inference method, and a registry of them.

An estimator turns windows of noisy (õ, ã) pairs into a character distribution per
window::

    est = make_estimator("irc", space=space, noise_obs=0.1, k=100)
    res = est.estimate(x, mask, decision)     # x: (B, L, D) float32
    res.mu, res.sigma                          # (B, N) each: ĉ_mu, ĉ_sigma [-]
    res.seconds_per_inference                  # wall time / B [s]

Inputs (all numpy):

- ``x``: (B, L, D) float32, the pairs ``[õ_t, ã_t]`` of B windows of L steps
  (``D = obs_dim + act_dim``, normalised units of :mod:`charsim.spaces`).
- ``mask``: (B, L) bool, which steps are real (windows shorter than L are padded at the
  end); ``None`` = all.
- ``decision``: (B, L) bool, the steps at which the driver chose a new action (the action
  is held in between; see :mod:`charsim.iin.relabel`); ``None`` = every step. Methods that
  invert the policy (IRC, VI) need it to pair each action with the observation it was
  chosen from; the IINs ignore it.

Online estimators (``online = True``) also take one step at a time: ``reset(B)`` then
``step(x_t, valid_t, decision_t)`` per step, returning the estimate so far; after L steps
it equals :meth:`Estimator.estimate` on the same window.

Add your own method by subclassing :class:`Estimator` (implement ``_estimate``) and
registering it with :func:`register_estimator`; :func:`make_estimator` builds any
registered method by name and an unknown name lists the valid ones.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import numpy as np

from charsim.character import CharacterSpace
from charsim.errors import ConfigError
from charsim.registry import Registry

__all__ = [
    "ESTIMATORS",
    "EstimateResult",
    "Estimator",
    "check_windows",
    "make_estimator",
    "register_estimator",
]


@dataclass(frozen=True)
class EstimateResult:
    """What :meth:`Estimator.estimate` returns.

    Attributes:
        mu: ĉ_mu per window, shape (B, N) float64 [-].
        sigma: ĉ_sigma per window, shape (B, N) float64 [-].
        wall_s: wall time of the whole call [s].
        info: method-specific diagnostics, e.g. ``loglik`` (IRC) or ``elbo`` (VI): arrays of
            shape (k, B), the objective per iteration and window [nats].
    """

    mu: np.ndarray
    sigma: np.ndarray
    wall_s: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of inferences (windows) [-]."""
        return int(len(self.mu))

    @property
    def seconds_per_inference(self) -> float:
        """Wall time per window when inferring the whole batch at once [s]."""
        return self.wall_s / max(self.n, 1)


def check_windows(x: Any, mask: Any = None, decision: Any = None,
                  in_dim: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Validate estimator inputs; return (x float32 (B, L, D), mask bool (B, L), decision).

    Raises:
        ConfigError: wrong rank or shape, non-finite pairs, or a window without any valid
            step; the message names the offending shape or value and what is valid.
    """
    try:
        xa = np.asarray(x, dtype=np.float32)
    except (TypeError, ValueError):
        raise ConfigError(f"estimator input x must be a numeric array, got {type(x).__name__}") from None
    if xa.ndim != 3:
        raise ConfigError(f"estimator input x has shape {xa.shape}; need (windows B, steps L, features D)")
    b, ln, d = xa.shape
    if b < 1 or ln < 1:
        raise ConfigError(f"estimator input x has shape {xa.shape}; need B >= 1 windows of L >= 1 steps")
    if in_dim is not None and d != in_dim:
        raise ConfigError(f"estimator input x has {d} features per step; this estimator needs {in_dim} "
                          "(observation + action features)")
    m = np.ones((b, ln), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if m.shape != (b, ln):
        raise ConfigError(f"mask has shape {m.shape}; need (B, L) = {(b, ln)}")
    empty = ~m.any(axis=1)
    if empty.any():
        raise ConfigError(f"window {int(np.flatnonzero(empty)[0])} has no valid step in its mask; "
                          "every window needs >= 1 step")
    if not np.isfinite(xa[m]).all():
        raise ConfigError("estimator input x has a non-finite value (NaN or inf) in a valid step; "
                          "pairs must be finite numbers")
    dec = None
    if decision is not None:
        dec = np.asarray(decision, dtype=bool)
        if dec.shape != (b, ln):
            raise ConfigError(f"decision has shape {dec.shape}; need (B, L) = {(b, ln)}")
    return xa, m, dec


class Estimator(ABC):
    """Infer a character distribution from windows of noisy (õ, ã) pairs.

    Subclasses set ``name`` (the registry key), ``label`` (for tables), ``online`` and
    ``complexity`` (time complexity, paper Table 1 notation), and implement
    :meth:`_estimate`; online ones also implement :meth:`reset` and :meth:`step`.

    Attributes:
        space: the character space estimates live in.
        in_dim: features per step the estimator expects (``None``: any).
    """

    name: ClassVar[str] = "estimator"
    label: str = "estimator"
    online: bool = False
    complexity: str = ""
    space: CharacterSpace
    in_dim: int | None = None

    def estimate(self, x: Any, mask: Any = None, decision: Any = None) -> EstimateResult:
        """Character estimates of B windows (see the module docstring for the inputs).

        Returns:
            :class:`EstimateResult` with ĉ_mu, ĉ_sigma (B, N) and the wall time.

        Raises:
            ConfigError: malformed input (see :func:`check_windows`).
        """
        xa, m, dec = check_windows(x, mask, decision, self.in_dim)
        t0 = time.perf_counter()
        mu, sigma, info = self._estimate(xa, m, dec)
        wall = time.perf_counter() - t0
        return EstimateResult(np.asarray(mu, dtype=np.float64), np.asarray(sigma, dtype=np.float64),
                              wall, info)

    @abstractmethod
    def _estimate(self, x: np.ndarray, mask: np.ndarray,
                  decision: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """(ĉ_mu (B, N), ĉ_sigma (B, N), info) of validated inputs."""

    # ---- online interface ---------------------------------------------------------------

    def reset(self, batch: int) -> None:
        """Start ``batch`` fresh online estimates (online estimators only)."""
        raise NotImplementedError(f"estimator {self.name!r} is not online; use estimate()")

    def step(self, x_t: Any, valid: Any = None,
             decision: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Feed one step (B, D) of pairs; return the estimates so far (ĉ_mu, ĉ_sigma), (B, N).

        ``valid`` (B,) says which windows have a pair at this step (default all);
        ``decision`` (B,) which steps are decisions (default all).
        """
        raise NotImplementedError(f"estimator {self.name!r} is not online; use estimate()")

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.label!r}>"


E = TypeVar("E", bound=type[Estimator])

ESTIMATORS: Registry[Callable[..., Estimator]] = Registry("estimator")


def register_estimator(name: str) -> Callable[[E], E]:
    """Class decorator: register an :class:`Estimator` subclass (or factory) as ``name``."""

    def deco(cls: E) -> E:
        ESTIMATORS.register(name, cls)
        return cls

    return deco


def make_estimator(name: str, **kwargs: Any) -> Estimator:
    """Build the estimator registered as ``name`` with keyword arguments ``kwargs``.

    Built in: ``iin`` (LSTM or feed-forward IIN, from ``model``), ``irc``, ``vi``.

    Raises:
        RegistryError: unknown ``name``; the message lists the valid names.
        ConfigError: a bad argument.
    """
    import charsim.estimators  # noqa: F401  (registers the built-in methods)

    factory = ESTIMATORS.get(name)
    try:
        return factory(**kwargs)
    except TypeError as exc:  # unknown keyword: say which estimator and what it got
        raise ConfigError(f"estimator {name!r}: {exc}") from None
