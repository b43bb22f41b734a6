"""What a density sweep runs: :class:`SweepSpec`, validated from YAML and options."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from charsim.config import format_validation_error, read_yaml_mapping
from charsim.errors import ConfigError

__all__ = ["DEFAULT_DENSITIES", "DEFAULT_SEEDS", "SweepSpec", "build_sweep",
           "load_sweep_data", "sweep_from"]

DEFAULT_DENSITIES = (200.0, 400.0, 800.0, 1200.0)  # [veh/h per entry]
DEFAULT_SEEDS = (1001,)  # evaluation seeds, outside the training seeds (as `eval policy`)


# per list: (what one value is called, is it valid, what is valid)
_RANGES = {
    "densities": ("density {} veh/h per entry", lambda d: math.isfinite(d) and d >= 0,
                  "need a finite number >= 0"),
    "noises": ("noise {}", lambda s: math.isfinite(s) and s >= 0,
               "need a finite number >= 0 [normalised units]"),
    "seeds": ("seed {}", lambda s: 0 <= s <= 2**31 - 1, "need an integer in [0, 2147483647]"),
}


class SweepSpec(BaseModel):
    """What to sweep (validated; unknown keys rejected). YAML keys = these fields.

    Relative paths are taken from the current directory (as in scenario files) and
    stored resolved.
    """

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    densities: list[float] = Field(default_factory=lambda: list(DEFAULT_DENSITIES))
    """Arrival rates to sweep [veh/h per entry], each finite and >= 0."""
    noises: list[float] = Field(default_factory=lambda: [0.0])
    """Observer noise levels sigma [normalised units], each finite and >= 0."""
    seeds: list[int] = Field(default_factory=lambda: list(DEFAULT_SEEDS))
    """Root seeds of the simulations [-], each in [0, 2^31 - 1]."""
    nets: list[str | None] = Field(default_factory=lambda: [None])
    """SUMO networks (.net.xml); ``null`` = the scenario's (shipped roundabout if unset)."""
    steps: int | None = Field(None, ge=1)
    """Simulation steps per cell [steps]; ``None`` = the scenario's ``sim.steps``."""
    scenario: str = "default"
    """Base scenario: a shipped name (``default``, ``dense``...) or a YAML file."""
    policy: str | None = None
    """Policy model (``policy.zip``) driving the controlled vehicles; ``None`` = shipped."""
    iin: str | None = None
    """IIN model (directory or ``iin.pt``); ``None`` = the shipped LSTM IIN."""
    min_steps: int = Field(50, ge=1)
    """Shortest observation that counts in the accuracy [steps]."""
    quantiles: int = Field(4, ge=1, le=20)
    """Bins per character component in the behaviour table [-]."""
    warmup_s: float = Field(0.0, ge=0.0)
    """Simulated time left out of the traffic measures (network filling up) [s]."""

    @field_validator("densities", "noises", "seeds", "nets")
    @classmethod
    def _non_empty_unique(cls, v: list[Any], info: Any) -> list[Any]:
        if not v:
            raise ValueError(f"{info.field_name} is empty; give at least one value")
        seen: set[Any] = set()
        for x in v:
            if x in seen:
                raise ValueError(f"{info.field_name} lists {x!r} twice; each value once")
            seen.add(x)
        return v

    @field_validator("densities", "noises", "seeds")
    @classmethod
    def _in_range(cls, v: list[Any], info: Any) -> list[Any]:
        what, ok, valid = _RANGES[info.field_name]
        for x in v:
            if not ok(x):
                raise ValueError(f"{what.format(x)} is invalid; {valid}")
        return v

    @field_validator("warmup_s")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError(f"warmup_s={v} must be a finite duration [s]")
        return v

    @model_validator(mode="after")
    def _names(self) -> SweepSpec:
        for n in self.nets:
            if n is not None and not n.strip():
                raise ValueError("nets holds an empty path; give a .net.xml file or null")
        return self

    def resolved(self) -> SweepSpec:
        """The same spec with file paths made absolute (what ``sweep.json`` stores)."""
        def absolute(p: str | None) -> str | None:
            return None if p is None else str(Path(p).expanduser().resolve())

        from charsim.config import example_scenarios

        sp = Path(self.scenario)
        if self.scenario in example_scenarios() and not sp.exists():
            scen = self.scenario  # a shipped name
        elif sp.exists() or sp.suffix in (".yaml", ".yml"):
            scen = str(absolute(self.scenario))
        else:
            scen = self.scenario  # neither: base_config names it in its error
        return self.model_copy(update={
            "nets": [absolute(n) for n in self.nets], "policy": absolute(self.policy),
            "iin": absolute(self.iin), "scenario": scen,
        })


def spec_error(exc: ValidationError, source: str) -> ConfigError:
    err = exc.errors()[0]
    whole_list = len(err["loc"]) == 1 and isinstance(err.get("input"), list)
    if err["type"] != "extra_forbidden" and whole_list:
        # list validators name the bad element themselves
        return ConfigError(f"{source}: {err['loc'][0]}: {err['msg'].removeprefix('Value error, ')}")
    if err["type"] == "extra_forbidden":
        valid = ", ".join(SweepSpec.model_fields)
        return ConfigError(f"{format_validation_error(exc, source)}; valid keys: {valid}")
    return ConfigError(format_validation_error(exc, source))


def build_sweep(data: dict[str, Any] | None = None, source: str = "sweep") -> SweepSpec:
    """Validate a plain dict into a :class:`SweepSpec`.

    Raises:
        ConfigError: unknown key, wrong type or bad value; the message names it.
    """
    try:
        return SweepSpec.model_validate(data or {})
    except ValidationError as exc:
        raise spec_error(exc, source) from None


def load_sweep_data(path: str | Path) -> dict[str, Any]:
    """Read a sweep YAML file into a plain mapping (not yet validated).

    Raises:
        ConfigError: missing file, not UTF-8, malformed YAML or not a mapping.
    """
    return read_yaml_mapping(path, "sweep file")


def sweep_from(path: str | Path | None = None, **overrides: Any) -> SweepSpec:
    """A spec from an optional YAML file with ``field=value`` overrides (``None`` skipped).

    Raises:
        ConfigError: as :func:`load_sweep_data` and :func:`build_sweep`.
    """
    data = load_sweep_data(path) if path is not None else {}
    data.update({k: v for k, v in overrides.items() if v is not None})
    source = str(path) if path is not None else "sweep"
    if path is not None and any(v is not None for v in overrides.values()):
        source = f"{path} + options"
    return build_sweep(data, source=source)
