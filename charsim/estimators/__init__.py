"""Character estimators behind one interface: LSTM / feed-forward IIN, IRC, variational inference.

SUMO-free: they work on arrays of recorded (õ, ã) pairs. See :mod:`charsim.estimators.base`
for the interface and the registry; IRC and VI need the universal policy (SB3, torch).
"""

from charsim.estimators.base import (
    ESTIMATORS,
    EstimateResult,
    Estimator,
    check_windows,
    make_estimator,
    register_estimator,
)
from charsim.estimators.iin import IINEstimator
from charsim.estimators.irc import IRC
from charsim.estimators.likelihood import PolicyLikelihood
from charsim.estimators.vi import VI

__all__ = [
    "ESTIMATORS",
    "IRC",
    "VI",
    "EstimateResult",
    "Estimator",
    "IINEstimator",
    "PolicyLikelihood",
    "check_windows",
    "make_estimator",
    "register_estimator",
]
