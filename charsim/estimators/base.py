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
  is held in between; see :mod:`charsim.iin.relabel`). Methods that invert the policy
  (IRC, VI) use it to pair each action with the observation it was chosen from; an IIN
  trained with decision flags (``spec.decision_repeat > 0``, the shipped LSTM) takes them
  as an input, a net trained without ignores them. ``None``: IRC and VI take every step
  as a decision; a flag-trained IIN uses its own decision cadence, as the online service
  does: steps 0, repeat, 2·repeat, ... of each window (``repeat = spec.decision_repeat``)
  and each window's first valid step.

Online estimators (``online = True``) also take one step at a time: ``reset(B)`` then
``step(x_t, valid_t, decision_t)`` per step, x_t (B, D), valid_t and decision_t (B,) bool
or ``None`` (all windows have a pair; decisions as for ``estimate``, the cadence counted
in steps since ``reset``), returning the estimate so far; after L steps it equals
:meth:`Estimator.estimate` on the same window. Both check their inputs (shapes, finite
pairs) and raise :class:`~charsim.errors.ConfigError` naming the bad argument.

Add your own method by subclassing :class:`Estimator` (implement ``_estimate``) and
registering it with :func:`register_estimator`; :func:`make_estimator` builds any
registered method by name and an unknown name lists the valid ones.
"""

from __future__ import annotations

import math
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
    "check_int",
    "check_number",
    "check_step",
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


def check_int(name: str, v: Any, low: int) -> int:
    """``v`` as an int if it is an integer (not a bool) >= ``low``.

    Raises:
        ConfigError: naming ``name``, the value and what is valid.
    """
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < low:
        raise ConfigError(f"{name}={v!r}; need an integer >= {low}")
    return int(v)


def check_number(name: str, v: Any, low: float = 0.0, *, strict: bool = True,
                 what: str = "number", unit: str = "") -> float:
    """``v`` as a float if it is a finite number > ``low`` (``strict``) or >= ``low``.

    Raises:
        ConfigError: naming ``name``, the value and what is valid (``what``: e.g. "noise
            std"; ``unit``: e.g. "normalised units").
    """
    need = f"need a finite {what} {'>' if strict else '>='} {low:g}" + (f" [{unit}]" if unit else "")
    if isinstance(v, bool | str | bytes):  # float("1") / float(True) would pass silently
        raise ConfigError(f"{name}={v!r}; {need}")
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}={v!r}; {need}") from None
    if not math.isfinite(f) or f < low or (strict and f == low):
        raise ConfigError(f"{name}={v!r}; {need}")
    return f


def _flags(name: str, v: Any, batch: int) -> np.ndarray:
    """A (B,) bool flag array of one step, or a ConfigError naming ``name``."""
    try:
        a = np.asarray(v)
        shape = a.shape
        if shape == (batch,):
            a = a.astype(bool)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a (B,) = ({batch},) bool array, got {type(v).__name__}") from None
    if shape != (batch,):
        raise ConfigError(f"{name} has shape {shape}; need (B,) = ({batch},), one flag per window")
    return a


def check_step(x_t: Any, valid: Any, decision: Any, batch: int,
               in_dim: int | None = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Validate one online step; return (x_t float32 (B, D), valid (B,) bool or ``None``,
    decision (B,) bool or ``None``).

    Only the pairs of valid windows must be finite; non-finite values in the rows of
    windows without a pair are replaced by 0 (they must not reach any running sum).

    Raises:
        ConfigError: wrong shape of ``x_t``, ``valid`` or ``decision``, or a NaN/inf pair of
            a valid window; the message names the argument, its shape or value, and what
            is valid.
    """
    try:
        xt = np.asarray(x_t, dtype=np.float32)
    except (TypeError, ValueError):
        raise ConfigError(f"step input x_t must be a numeric (B, D) array, got {type(x_t).__name__}") from None
    if xt.ndim != 2 or len(xt) != batch or (in_dim is not None and xt.shape[1] != in_dim):
        need = f"(B, D) = {(batch, in_dim)}" if in_dim is not None else f"(B, D) with B = {batch}"
        raise ConfigError(f"step input x_t has shape {xt.shape}; need {need} "
                          "(B from reset(B), D observation + action features)")
    v = None if valid is None else _flags("valid", valid, batch)
    dec = None if decision is None else _flags("decision", decision, batch)
    fin = np.isfinite(xt).all(axis=1)
    if not fin.all():
        bad = ~fin if v is None else (~fin & v)
        if bad.any():
            w = int(np.flatnonzero(bad)[0])
            raise ConfigError(f"step input x_t has a non-finite value (NaN or inf) in window {w}, "
                              "a valid step; pairs must be finite numbers")
        xt = np.where(fin[:, None], xt, np.float32(0.0))
    return xt, v, dec


def check_windows(x: Any, mask: Any = None, decision: Any = None,
                  in_dim: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Validate estimator inputs; return (x float32 (B, L, D), mask bool (B, L), decision).

    Non-finite values in masked-out (padding) steps are replaced by 0.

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
    fin = np.isfinite(xa).all(axis=2)
    if not fin.all():
        if not fin[m].all():
            raise ConfigError("estimator input x has a non-finite value (NaN or inf) in a valid step; "
                              "pairs must be finite numbers")
        xa = np.where(fin[..., None], xa, np.float32(0.0))  # padding: must not reach a network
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
    :meth:`_estimate`; online ones also implement :meth:`_reset` and :meth:`_step`, which
    get validated inputs (:meth:`reset` and :meth:`step` check them).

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

    _batch: int | None = None  # B of the last reset()

    def _not_online(self) -> str:
        return f"estimator {self.name!r} is not online; use estimate()"

    def reset(self, batch: int) -> None:
        """Start ``batch`` fresh online estimates (online estimators only).

        Raises:
            NotImplementedError: the estimator is not online.
            ConfigError: ``batch`` is not an integer >= 1.
        """
        if not self.online:
            raise NotImplementedError(self._not_online())
        b = check_int("batch", batch, 1)
        self._reset(b)
        self._batch = b

    def step(self, x_t: Any, valid: Any = None,
             decision: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Feed one step (B, D) of pairs; return the estimates so far (ĉ_mu, ĉ_sigma), (B, N).

        ``valid`` (B,) says which windows have a pair at this step (default all);
        ``decision`` (B,) which steps are decisions (default: as for :meth:`estimate`,
        the cadence counted in steps since :meth:`reset`).

        Raises:
            ConfigError: malformed input (see :func:`check_step`).
            RuntimeError: no :meth:`reset` yet.
        """
        if not self.online:
            raise NotImplementedError(self._not_online())
        b = self._batch
        if b is None:
            raise RuntimeError("call reset(batch) before step()")
        xt, v, dec = check_step(x_t, valid, decision, b, self.in_dim)
        return self._step(xt, v, dec)

    def _reset(self, batch: int) -> None:
        """Start ``batch`` (>= 1) fresh online estimates."""
        raise NotImplementedError(self._not_online())

    def _step(self, x_t: np.ndarray, valid: np.ndarray | None,
              decision: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """One validated step: x_t float32 (B, D) (finite where valid), valid/decision (B,)
        bool or ``None``; returns (ĉ_mu, ĉ_sigma), (B, N)."""
        raise NotImplementedError(self._not_online())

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
