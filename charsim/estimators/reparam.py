"""Reparameterised character samples ``c = g(c_mu, c_sigma, z)``, ``z ~ N(0, 1)``, in torch.

Gradients of a Monte Carlo average over ``c ~ f(c; c_mu, c_sigma)`` reach ``c_mu`` and
``c_sigma`` through these samples (IRC in sampled mode, VI). The base noise ``z`` is passed
in, so callers can share one draw between every window of a batch: each window's result
then depends on its own data only, not on which other windows share the batch (chunking
and online stepping give the same numbers).

- truncnorm: inverse CDF, ``c = mu + sigma Φ⁻¹(Φ(α) + Φ(z) (Φ(β) − Φ(α)))`` with ``α, β``
  the standardised box bounds (float64, probabilities kept inside (0, 1)). torch has no
  truncated normal, hence written here.
- gaussian: ``c = mu + sigma z``.
- gamma (mean ``mu``, std ``sigma``, shape ``k = (mu/sigma)²``): the Wilson–Hilferty
  transform ``c = mu (1 − 1/(9k) + z / sqrt(9k))³`` (clamped at 0), accurate for
  ``k ≳ 1``, i.e. ``sigma ≲ mu`` (torch's exact Gamma sampler takes no shared noise).
- poisson: discrete, no reparameterisation; rejected.
"""

from __future__ import annotations

import torch

from charsim.character import CharacterSpace
from charsim.errors import ConfigError

REPARAM_FAMILIES = ("truncnorm", "gaussian", "gamma")


def check_reparam(space: CharacterSpace, who: str) -> None:
    """Raise a :class:`ConfigError` if ``space``'s family cannot be sampled with gradients."""
    if space.family not in REPARAM_FAMILIES:
        raise ConfigError(f"{who} needs reparameterised samples of the character family, but "
                          f"{space.family!r} has none; valid families: {', '.join(REPARAM_FAMILIES)}")


def truncnorm_rsample(mu: torch.Tensor, sigma: torch.Tensor, low: float, high: float,
                      z: torch.Tensor) -> torch.Tensor:
    """Draws of TN(mu, sigma; [low, high]) from standard normal noise ``z``, float64."""
    m, s = mu.double(), sigma.double()
    pa = torch.special.ndtr((low - m) / s)
    pb = torch.special.ndtr((high - m) / s)
    u = torch.special.ndtr(z.double())
    p = (pa + u * (pb - pa)).clamp(1e-12, 1.0 - 1e-12)
    return (m + s * torch.special.ndtri(p)).clamp(low, high)


def rsample(space: CharacterSpace, mu: torch.Tensor, sigma: torch.Tensor,
            z: torch.Tensor) -> torch.Tensor:
    """Reparameterised draws of ``space``'s family; ``z`` broadcasts against ``mu`` (float64).

    Raises:
        ConfigError: the family has no reparameterisation (poisson).
    """
    check_reparam(space, "sampling characters with gradients")
    if space.family == "truncnorm":
        return truncnorm_rsample(mu, sigma, space.low, space.high, z)
    m, s, zz = mu.double(), sigma.double(), z.double()
    if space.family == "gaussian":
        return m + s * zz
    k9 = 9.0 * (m / s) ** 2
    return m * (1.0 - 1.0 / k9 + zz / torch.sqrt(k9)).clamp_min(0.0) ** 3
