"""Numerically stable primitives of the character maths, over an array namespace ``xp``.

Every function takes the namespace (:data:`charsim.character.backend.NP` or the torch one)
as its first argument, so it runs on numpy arrays and torch tensors alike. Values in nats.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = [
    "CF_TERMS",
    "HALF_LOG_2PIE",
    "LN2",
    "LOG_SQRT_2PI",
    "TAIL",
    "log1mexp",
    "log_phi",
    "mills_cf",
]

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
HALF_LOG_2PIE = 0.5 * math.log(2.0 * math.pi * math.e)
LN2 = math.log(2.0)

# Mirrored distance from mu to the box, in sigma units, above which the tail formulas
# (continued fraction) replace the direct ones; 48 CF terms give full double precision there.
TAIL = 4.0
CF_TERMS = 48


def log1mexp(xp: Any, x: Any) -> Any:
    """``log(1 - exp(x))`` for ``x <= 0``, accurate on both ends (Maechler 2012)."""
    near0 = x > -LN2
    x1 = xp.where(near0, x, -1.0)  # safe inputs: no inf/nan in the branch not taken
    x2 = xp.where(near0, -1.0, x)
    return xp.where(near0, xp.log(-xp.expm1(x1)), xp.log1p(-xp.exp(x2)))


def log_phi(xp: Any, z: Any) -> Any:
    """Log density of the standard normal."""
    return -0.5 * xp.square(z) - LOG_SQRT_2PI


def mills_cf(xp: Any, x: Any) -> tuple[Any, Any]:
    """``g = rho(x) - x`` and ``h = 1/g - x`` for the normal hazard ``rho = phi / (1 - Phi)``.

    From Laplace's continued fraction ``rho(x) = x + 1/(x + 2/(x + 3/(x + ...)))``, i.e.
    ``g = K_1``, ``h = K_2`` with ``K_j = j / (x + K_{j+1})``; accurate for ``x >= 4``.
    Avoids the ``rho - x`` cancellation that ruins tail variances (``x**4 * eps``).
    """
    k = xp.zeros_like(x)
    k2 = k
    for j in range(CF_TERMS, 0, -1):
        k2, k = k, j / (x + k)
    return k, k2

