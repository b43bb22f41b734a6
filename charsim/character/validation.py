"""Checks of user-given character parameters: each failure names the value and what is valid."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from charsim.character.backend import FloatArray
from charsim.errors import ConfigError
from charsim.types import CharacterParams

__all__ = ["as_float_array", "broadcast_params", "first_bad", "require", "require_finite"]


def broadcast_params(m: NDArray[np.float64], s: NDArray[np.float64]) -> CharacterParams:
    """Validated (mu, sigma) broadcast to one shape, as fresh arrays."""
    try:
        m, s = np.broadcast_arrays(m, s)
    except ValueError as exc:
        raise ConfigError(f"c_mu shape {m.shape} and c_sigma shape {s.shape} do not broadcast") from exc
    return CharacterParams(m.copy(), s.copy())


def as_float_array(x: ArrayLike, what: str) -> FloatArray:
    try:
        return np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{what} must be numeric, got {x!r}") from exc


def first_bad(arr: FloatArray, bad: NDArray[np.bool_]) -> str:
    """Describe the first offending element of ``arr`` (value and index)."""
    idx = tuple(int(i) for i in np.argwhere(bad)[0])
    val = float(arr[idx])
    where = f" at index {idx}" if idx else ""
    return f"{val!r}{where}"


def require(arr: FloatArray, bad: NDArray[np.bool_] | np.bool_, what: str, valid: str) -> None:
    bad = np.asarray(bad)
    if bad.any():
        raise ConfigError(
            f"{what}={first_bad(arr, np.broadcast_to(bad, arr.shape))}; need {valid}"
        )


def require_finite(arr: FloatArray, what: str) -> None:
    require(arr, ~np.isfinite(arr), what, "a finite number (not NaN or inf)")
