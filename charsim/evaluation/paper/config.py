"""What ``charsim eval paper`` runs (:class:`PaperConfig`) and the paper's own numbers."""

from __future__ import annotations

import math
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from charsim.config import format_validation_error
from charsim.errors import ConfigError
from charsim.iin.train import IINTrainConfig

__all__ = [
    "FAMILY_BOX", "PAPER_COMPLEXITY", "PAPER_LSTM_200_SAMPLES_S", "PAPER_RUNTIME_S", "PAPER_TABLE1",
    "SPEEDUP_GOAL", "PaperConfig", "make_config", "quick_config", "quick_train_config",
]


#: Paper Table 1: (method, l) -> (accuracy mean, the ± value, complexity, run time [s]).
PAPER_TABLE1: dict[tuple[str, int], tuple[float, float]] = {
    ("Proposed (LSTM)", 10): (0.9564, 0.0017),
    ("Proposed (LSTM)", 100): (0.9621, 0.0007),
    ("Proposed (LSTM)", 200): (0.9633, 0.0006),
    ("IRC", 10): (0.7874, 0.0883),
    ("IRC", 100): (0.9441, 0.0451),
    ("IRC", 200): (0.9604, 0.0344),
    ("Proposed (Feedforward)", 1): (0.9533, 0.0019),
    ("VI", 1): (0.8900, 0.0022),
}
PAPER_RUNTIME_S = {"Proposed (LSTM)": 0.006, "IRC": 91.472, "Proposed (Feedforward)": 0.003, "VI": 0.004}
PAPER_COMPLEXITY = {"Proposed (LSTM)": "O(ld^2)", "IRC": "O(kld^2)", "Proposed (Feedforward)": "O(d^2)",
                    "VI": "O(d^2)", "VI (trajectory)": "O(kld^2)"}
#: Figure 5: the character box of each family (gamma/poisson need c_mu > 0).
FAMILY_BOX = {"gaussian": (0.0, 1.0), "poisson": (0.1, 1.0), "gamma": (0.1, 1.0), "truncnorm": (0.0, 1.0)}
SPEEDUP_GOAL = 1000.0
#: Table 1's note: the LSTM's run time "is based on a sample (200 samples = 1.153s)".
PAPER_LSTM_200_SAMPLES_S = 1.153


class PaperConfig(BaseModel):
    """What ``charsim eval paper`` runs (defaults: the full version; see :func:`quick_config`)."""

    model_config = ConfigDict(extra="forbid")

    quick: bool = False
    """Small version of everything (minutes); numbers are not comparable to the paper's."""
    n: int = Field(1000, ge=2)
    """Inferences per cell [windows] (the paper: 10^3)."""
    lengths: tuple[int, ...] = (10, 100, 200)
    """Table 1 window lengths l for the LSTM IIN and IRC [steps]."""
    noise: float = Field(0.0, ge=0.0)
    """Test noise sigma_test of Table 1 and Figures 3–5 [normalised units]."""
    figures: bool = True
    """Figures 2, 3 and 5 (they train ten IINs and generate family data); ``False``: Table 1
    and Figure 4 only (minutes), e.g. to compare the methods at another noise level."""
    sigma_train: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2)
    """Figure 2: training noise levels [normalised units]."""
    sigma_test: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2, 0.3)
    """Figure 2: test noise levels [normalised units]."""
    robust_length: int = Field(100, ge=1)
    """Figure 2: l_train = l_test [steps]."""
    l_train: tuple[int, ...] = (10, 50, 100, 200)
    """Figure 3: training window lengths [steps]."""
    l_test: tuple[int, ...] = (10, 50, 100, 200, 300)
    """Figure 3: test window lengths [steps]."""
    families: tuple[str, ...] = ("gaussian", "poisson", "gamma")
    """Figure 5: character families."""
    family_lengths: tuple[int, ...] = (100, 200)
    """Figure 5: test window lengths [steps]."""
    family_l_train: int = Field(200, ge=1)
    """Figure 5: l_train of the family IINs [steps]."""
    episodes: int = Field(60, ge=1)
    """Episodes of each generated training dataset (main data if no --train, families) [-]."""
    held_out_episodes: int = Field(20, ge=1)
    """Episodes of each generated held-out dataset [-]."""
    episode_s: float = Field(180.0, gt=0.0)
    """Simulated time per generated episode [s]."""
    density: tuple[float, ...] = (200.0, 400.0)
    """Arrival rates cycled over generated episodes [veh/h per entry]."""
    workers: int = Field(1, ge=1)
    """Processes generating datasets [-]."""
    train_minutes: float = Field(10.0, gt=0.0)
    """Wall-time budget of each IIN the report trains [min]."""
    irc_k: int = Field(100, ge=1)
    """IRC gradient-ascent iterations k [-]."""
    irc_lr: float = Field(0.1, gt=0.0)
    """IRC Adam step [logit units]."""
    irc_restarts: int = Field(1, ge=1)
    """IRC starting points [-]."""
    vi_k: int = Field(100, ge=1)
    """VI iterations [-]."""
    vi_samples: int = Field(4, ge=1)
    """VI Monte Carlo draws per iteration [-]."""
    mc_samples: int = Field(16, ge=1)
    """IRC Monte Carlo draws per iteration on sampled-mode data [-]."""
    model_noise: float = Field(0.05, gt=0.0)
    """Likelihood noise floor sigma_model of IRC and VI [normalised action units]."""
    latency_repeats: int = Field(20, ge=1)
    """Single-window (B = 1) timings per method and l [-]; the median is reported."""
    online_steps: int = Field(1000, ge=1)
    """Timed online updates (B = 1) per online method and l, over as many windows as that
    takes (the cost of one update does not depend on l, so every cell gets the same
    number of samples) [-]; the median is reported."""
    online_budget_s: float = Field(10.0, gt=0.0)
    """Stop timing one method's online updates once they took this long (VI refits per new
    pair, ~0.2 s each), after at least ``latency_repeats`` of them [s]."""
    bins: int = Field(10, ge=2)
    """Bins of the true c_mu in Figures 4 and 5 [-]."""
    seed: int = Field(0, ge=0)
    """Root seed: windows, noise, generated data, trained IINs."""

    @field_validator("lengths", "l_train", "l_test", "family_lengths")
    @classmethod
    def _lengths(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if not v or any(x < 1 for x in v):
            raise ValueError(f"need a non-empty list of lengths >= 1 steps, got {list(v)}")
        return tuple(sorted(set(v)))

    @field_validator("sigma_train", "sigma_test")
    @classmethod
    def _noises(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v or any(not math.isfinite(x) or x < 0 for x in v):
            raise ValueError(f"need a non-empty list of noise levels >= 0, got {list(v)}")
        return tuple(sorted(set(v)))

    @field_validator("families")
    @classmethod
    def _families(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        bad = [f for f in v if f not in FAMILY_BOX]
        if bad:
            raise ValueError(f"unknown family {bad[0]!r}; valid: {', '.join(sorted(FAMILY_BOX))}")
        return v


def quick_config(**overrides: Any) -> PaperConfig:
    """The ``--quick`` version: tiny data, seconds of training, n = 200 (a few minutes)."""
    base: dict[str, Any] = dict(
        quick=True, n=200, lengths=(10, 100, 200), sigma_train=(0.0, 0.1), sigma_test=(0.0, 0.1, 0.2),
        robust_length=50, l_train=(10, 50), l_test=(10, 50, 100), family_lengths=(50, 100),
        family_l_train=50, episodes=1, held_out_episodes=1, episode_s=60.0, density=(600.0,),
        train_minutes=0.5, irc_k=30, vi_k=30, vi_samples=2, mc_samples=4, latency_repeats=2, online_steps=50, bins=5)
    base.update({k: v for k, v in overrides.items() if v is not None})
    return make_config(base)


def make_config(data: dict[str, Any]) -> PaperConfig:
    """Validate a dict into a :class:`PaperConfig` (one-line :class:`ConfigError` if bad)."""
    try:
        return PaperConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, "paper report")) from None


def quick_train_config(seed: int) -> IINTrainConfig:
    """The tiny IIN budget of ``--quick`` (seconds per network)."""
    return IINTrainConfig(hidden=16, epochs=2, batches_per_epoch=15, batch=16, val_windows=32,
                          patience=5, lr=5e-3, seed=seed)

