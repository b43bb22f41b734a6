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

Modules: :mod:`~charsim.character.backend` (numpy/torch array namespaces),
:mod:`~charsim.character.numerics` (stable primitives), :mod:`~charsim.character.validation`,
:mod:`~charsim.character.base` (the :class:`CharacterFamily` interface),
:mod:`~charsim.character.families` (the four families and their registry) and
:mod:`~charsim.character.space` (:class:`CharacterSpace` and the accuracy metric).
"""

from __future__ import annotations

from charsim.character.base import CharacterFamily, ParamsLike, sum_components
from charsim.character.families import (
    FAMILIES,
    GammaFamily,
    GaussianFamily,
    PoissonFamily,
    TruncNormFamily,
    get_family,
)
from charsim.character.space import DEFAULT_NAMES, CharacterSpace
from charsim.types import CharacterParams

__all__ = [
    "DEFAULT_NAMES",
    "FAMILIES",
    "CharacterFamily",
    "CharacterParams",
    "CharacterSpace",
    "GammaFamily",
    "GaussianFamily",
    "ParamsLike",
    "PoissonFamily",
    "TruncNormFamily",
    "get_family",
    "sum_components",
]
