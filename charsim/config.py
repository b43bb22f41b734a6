"""Typed scenario configuration (pydantic), loaded from YAML.

Every field carries its unit in brackets. Unknown keys are rejected with the key named,
and every CLI option of ``charsim run`` maps onto exactly one field here.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from charsim.errors import ConfigError


class _Model(BaseModel):
    # allow_inf_nan=False: NaN and inf are refused as "must be a finite number" while the
    # float is parsed, before any bound (NaN compares false with everything, so ``ge=0``
    # would report "nan should be >= 0").
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False,
                              allow_inf_nan=False)


class SimConfig(_Model):
    """How SUMO runs."""

    backend: Literal["libsumo", "traci"] = "libsumo"
    """SUMO connection: in-process libsumo (fast, default) or a TraCI socket (GUI, co-simulation)."""
    gui: bool = False
    """Start ``sumo-gui`` instead of ``sumo`` (needs ``backend: traci`` and a display)."""
    step_length: float = Field(0.1, ge=0.001, le=1.0)
    """Simulation step [s]."""
    steps: int = Field(1200, ge=1)
    """Number of simulation steps a run lasts [steps]."""
    seed: int = Field(0, ge=0, le=2**31 - 1)
    """Root seed: derives the numpy Generator, SUMO's ``--seed`` and the torch seed."""
    time_to_teleport: float = Field(120.0, ge=-1.0, le=1e9)
    """SUMO ``--time-to-teleport`` [s]: a vehicle stuck this long is teleported (and recorded); -1 disables."""
    collision_action: Literal["remove", "warn", "teleport", "none"] = "remove"
    """SUMO ``--collision.action`` on a collision (both vehicles are recorded in every case)."""
    traci_port: int | None = Field(None, ge=1024, le=65535)
    """TCP port for the TraCI backend [port]; ``None`` picks a free one."""
    num_clients: int = Field(1, ge=1, le=16)
    """TraCI clients SUMO runs in lockstep [clients] (co-simulation, ``backend: traci``
    only): charsim is one of them; the others connect to ``traci_port`` and call
    ``setOrder`` with an order of their own."""
    order: int = Field(1, ge=-(2**31), le=2**31 - 1)
    """charsim's TraCI client order [-] with ``num_clients > 1``: in every step SUMO serves
    the clients in increasing order (unique per client, need not be consecutive)."""
    client_timeout: float = Field(60.0, gt=0.0, le=1e6)
    """Longest wait for the other ``num_clients - 1`` clients to connect [s]; then the run
    stops with an error (and the SUMO charsim started is stopped)."""


MAX_DENSITY = 20_000.0
"""[veh/h per entry] The most ``demand.density`` takes: about eight lanes at capacity. More
arrivals would only queue before the entries (SUMO keeps every one of them waiting, so
memory and each step's insertion work grow without bound)."""
MAX_TOTAL_DENSITY = 200_000.0
"""[veh/h] The most ``demand.total_density`` takes (a town of ten entries at MAX_DENSITY)."""


class DemandConfig(_Model):
    """Traffic entering the network."""

    density: float = Field(400.0, ge=0.0, le=MAX_DENSITY)
    """Arrival rate per entry edge [veh/h per entry] (Poisson arrivals)."""
    total_density: float | None = Field(None, ge=0.0, le=MAX_TOTAL_DENSITY)
    """If set, the total arrival rate over all entries [veh/h]; overrides ``density``."""
    controlled_share: float = Field(0.3, ge=0.0, le=1.0)
    """Probability that an inserted vehicle is RL-controlled [-]."""
    controlled_count: int | None = Field(None, ge=0)
    """If set: keep up to this many controlled vehicles in the network [veh]; a new
    vehicle is controlled while fewer are present (``controlled_share`` is then ignored)."""
    max_controlled: int | None = Field(None, ge=0)
    """Stop making vehicles controlled after this many in the whole run [veh]."""
    allow_uturn: bool = False
    """Allow routes that leave the roundabout on the arm they entered from."""

    @field_validator("density", "total_density")
    @classmethod
    def _finite(cls, v: float | None) -> float | None:
        if v is not None and not math.isfinite(v):
            raise ValueError(f"density must be a finite number of veh/h, got {v}")
        return v


class CharacterConfig(_Model):
    """The character space (paper Definition 2.1) controlled vehicles draw from."""

    family: Literal["truncnorm", "gaussian", "gamma", "poisson"] = "truncnorm"
    """Character distribution family."""
    low: float = 0.0
    """Lower bound a of the character box (and of c_mu) [-]."""
    high: float = 1.0
    """Upper bound b of the character box (and of c_mu) [-]."""
    sigma_low: float = Field(0.0, ge=0.0)
    """Smallest c_sigma drawn for a vehicle [-] (0 = deterministic character)."""
    sigma_high: float = Field(0.2, ge=0.0)
    """Largest c_sigma drawn for a vehicle [-]."""
    mode: Literal["expected", "sampled"] = "expected"
    """``expected``: the policy sees (c_mu, c_sigma) and the reward uses the expected
    character (paper eq. 1); ``sampled``: a momentary character c_t ~ f(c; c_mu, c_sigma)
    is redrawn every ``resample_s`` and the policy sees (c_t, 0)."""
    resample_s: float = Field(5.0, gt=0.0)
    """Time between two momentary-character draws in ``sampled`` mode [s]."""

    @model_validator(mode="after")
    def _box(self) -> CharacterConfig:
        for name in ("low", "high", "sigma_low", "sigma_high"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"character {name}={v} must be finite")
        if self.low >= self.high:
            raise ValueError(
                f"character bounds a={self.low} >= b={self.high}; need low < high"
            )
        if self.sigma_low > self.sigma_high:
            raise ValueError(
                f"character sigma_low={self.sigma_low} > sigma_high={self.sigma_high}; "
                "need sigma_low <= sigma_high"
            )
        try:  # the family's own constraints (e.g. gamma/poisson need low > 0)
            self.space()
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return self

    def space(self) -> Any:
        """The :class:`charsim.character.CharacterSpace` this config describes."""
        from charsim.character import CharacterSpace

        return CharacterSpace(
            family=self.family,
            low=self.low,
            high=self.high,
            sigma_low=self.sigma_low,
            sigma_high=self.sigma_high,
        )


class ControlConfig(_Model):
    """Who drives the controlled vehicles and how much SUMO may interfere."""

    controller: str = "sumo"
    """Controller name: ``policy`` (the trained universal policy), ``sumo`` (SUMO drives,
    actions are observed), ``keep`` (hold speed and lane), ``random``, ``idm``."""
    model: str | None = None
    """Policy model file (``policy.zip``) for ``controller: policy``; ``None`` = shipped."""
    guard: Literal["none", "junction", "full"] = "none"
    """SUMO safety checks on RL actions: ``none`` (speed mode 0: the action is what
    happens), ``junction`` (SUMO's safe speed and right of way cap the action only on
    junctions and the last ``junction_zone`` metres before the ring; the action is what
    happens everywhere else), ``full`` (SUMO's safe speed always caps it, speed mode 31)."""
    junction_zone: float = Field(30.0, ge=0.0)
    """With ``guard: junction``: distance before the ring entry where SUMO's checks apply [m]."""
    lane_change_mode: int = Field(1, ge=0, le=4095)
    """SUMO lane-change mode bitset for controlled vehicles; default 1 lets SUMO make only
    the strategic changes a route needs, everything else is the RL intent."""
    decision_interval: float | None = Field(None, gt=0.0)
    """Time between two RL decisions [s]; the action is held (repeated) in between.
    A multiple of the step length; ``None`` = decide every simulation step."""


class RewardConfig(_Model):
    """Reward components (charsim.rewards) and the fixed terms outside the character."""

    components: list[str] = Field(default_factory=lambda: ["speed", "safety", "comfort"])
    """Names of the character-weighted reward components R_1..R_N (registry names)."""
    time_gap_ref: float = Field(1.5, gt=0.0)
    """Reference time gap of the safety term: zero reward at this gap [s]."""
    time_gap_max: float = Field(6.0, gt=0.0)
    """Time gap beyond which more gap earns no more safety reward [s]."""
    jerk_ref: float = Field(10.0, gt=0.0)
    """Jerk that costs one comfort unit [m/s^3]."""
    lane_change_cost: float = Field(0.5, ge=0.0)
    """Comfort cost of one lane change [-]."""
    collision_penalty: float = Field(10.0, ge=0.0)
    """Fixed-weight penalty on a collision or teleport, outside the character [-]."""
    progress_weight: float = Field(0.0, ge=0.0)
    """Fixed weight p of the progress rate x = distance per step / (v* dt) [-]."""
    speed_cost: float = Field(0.0, ge=0.0)
    """Fixed weight k of the speed cost -k x^2 (energy/risk; with ``speed_linear``) [-]."""
    follower_weight: float = Field(0.5, ge=0.0, le=1.0)
    """Share of the follower's time gap in the safety term [-]."""
    accel_ref: float = Field(2.0, gt=0.0)
    """Acceleration that costs one comfort unit in ``comfort_accel`` [m/s^2]."""
    comfort_clip: float = Field(3.0, gt=0.0)
    """Largest cost of one decision step in ``comfort_accel`` (before the lane-change
    cost) [-]: beyond it harder braking costs no more [comfort units]."""
    standstill_gap: float = Field(2.0, gt=0.0)
    """s0 of the desired gap s0 + v tau_ref in ``safety_headway`` [m]."""

    @model_validator(mode="after")
    def _gaps(self) -> RewardConfig:
        if self.time_gap_ref >= self.time_gap_max:
            raise ValueError(
                f"time_gap_ref={self.time_gap_ref} must be < time_gap_max={self.time_gap_max}"
            )
        return self


class ObserverConfig(_Model):
    """The observer (meta-agent): noisy sensing of the observed vehicles' (o_t, a_t)."""

    noise: float = Field(0.0, ge=0.0)
    """sigma of the Gaussian noise added to each observation feature [normalised units]."""
    noise_action: float | None = Field(None, ge=0.0)
    """sigma of the noise on each action component [normalised units]; ``None`` = ``noise``."""
    sensing_range: float | None = Field(None, gt=0.0, le=1e7)
    """The observer sees vehicles within this distance of ``position`` [m]; ``None`` = all."""
    position: tuple[float, float] | None = None
    """Observer position (x, y) [m] in network coordinates; ``None`` = centre of the network."""
    targets: Literal["controlled", "all"] = "all"
    """Which vehicles the online IIN reads [-]: ``all`` = every vehicle in the network
    (charsim's, SUMO's background drivers, other TraCI clients'); ``controlled`` = charsim's
    controlled vehicles plus any vehicle with SUMO parameter ``charsim.observe=1``."""

    @field_validator("noise", "noise_action", "sensing_range")
    @classmethod
    def _finite(cls, v: float | None) -> float | None:
        if v is not None and not math.isfinite(v):
            raise ValueError(f"must be a finite number, got {v}")
        return v


class InferenceConfig(_Model):
    """Online character inference (the IIN) during a run."""

    enabled: bool = False
    """Run the observer and the online IIN each step for every vehicle ``observer.targets``
    names (default ``all``: SUMO's drivers and other clients' vehicles too)."""
    model: str | None = None
    """IIN model (a directory from ``charsim train iin`` or its ``iin.pt``); ``None`` = shipped LSTM."""
    window: int | None = Field(None, ge=1)
    """Average only the last ``window`` per-step outputs [steps]; ``None`` = the whole trajectory.
    Only for IINs with ``readout: mean``; one that reads its latest output (the shipped
    LSTM) takes ``None``."""
    publish: bool = True
    """Publish estimates as SUMO vehicle parameters ``charsim.c_mu.<j>`` / ``charsim.c_sigma.<j>``."""
    publish_interval: float = Field(1.0, gt=0.0)
    """Time between two parameter updates per vehicle [s] (rounded to whole steps)."""
    precision: Literal["float32", "bfloat16"] = "float32"
    """Precision of the online IIN's matrix products. ``bfloat16`` runs the big ones (the
    LSTM's from ~16 vehicles a step, the policy's at its anchors) in bfloat16 with float32
    sums: the IIN's updates about 1.3-1.5x faster on a CPU with native bfloat16
    (AVX512-BF16, AMX), slower on one without; estimates differ from float32's by ~1e-3
    (docs/benchmarks.md, "The online IIN in bfloat16")."""
    gui_colour: Literal["speed", "safety", "comfort", "none"] = "speed"
    """With ``sim.gui``: colour each observed vehicle in sumo-gui by this component of its
    estimated character ĉ_mu (speed = c_1, safety = c_2, comfort = c_3), on the map of
    :data:`charsim.iin.live.COLOUR_MAP` (blue = low, green = middle, red = high), updated
    at ``publish_interval``; ``none`` leaves SUMO's colours."""


class ScenarioConfig(_Model):
    """One scenario: network, demand, characters, control and rewards."""

    name: str = "roundabout"
    """Scenario name (free text, shown in reports)."""
    net: str | None = None
    """SUMO network file (.net.xml); ``None`` = the shipped default roundabout."""
    vtypes: str | None = None
    """SUMO additional file with the vType ``charsim_rl`` and vTypeDistribution
    ``background``; ``None`` = the shipped one."""
    sim: SimConfig = Field(default_factory=SimConfig)
    demand: DemandConfig = Field(default_factory=DemandConfig)
    character: CharacterConfig = Field(default_factory=CharacterConfig)
    control: ControlConfig = Field(default_factory=ControlConfig)
    reward: RewardConfig = Field(default_factory=RewardConfig)
    observer: ObserverConfig = Field(default_factory=ObserverConfig)
    inference: InferenceConfig = Field(default_factory=InferenceConfig)

    @model_validator(mode="after")
    def _consistent(self) -> ScenarioConfig:
        di = self.control.decision_interval
        ratio = 1.0 if di is None else di / self.sim.step_length
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(
                f"control.decision_interval={self.control.decision_interval} s is not a "
                f"positive multiple of sim.step_length={self.sim.step_length} s"
            )
        if self.sim.gui and self.sim.backend != "traci":
            raise ValueError("sim.gui=true needs sim.backend='traci' (libsumo has no GUI)")
        if self.sim.num_clients > 1 and self.sim.backend != "traci":
            raise ValueError(
                f"sim.num_clients={self.sim.num_clients} needs sim.backend='traci': other "
                "clients connect over a TraCI socket, which libsumo (in-process) does not open"
            )
        if self.sim.num_clients > 1 and self.sim.traci_port is None:
            raise ValueError(
                f"sim.num_clients={self.sim.num_clients} needs sim.traci_port (--port): the "
                "other clients must know the port to connect to"
            )
        if len(self.reward.components) != 3:
            # The character space is 3-D throughout (paper section 4).
            raise ValueError(
                f"reward.components has {len(self.reward.components)} names; "
                "need exactly 3 (one per character component)"
            )
        return self

    @property
    def action_repeat(self) -> int:
        """Simulation steps per RL decision [steps]."""
        di = self.control.decision_interval
        return 1 if di is None else int(round(di / self.sim.step_length))

    def to_yaml(self) -> str:
        """The resolved config as YAML (what a run directory stores), its files (``net``,
        ``vtypes``, ``control.model``, ``inference.model``) as absolute paths: a relative
        one was relative to the run's working directory, and the YAML reruns from anywhere."""
        data = self.model_dump(mode="json")
        for section, key in _PATH_FIELDS:
            d = data if section is None else data[section]
            if d.get(key) is not None:
                d[key] = str(Path(d[key]).absolute())
        return yaml.safe_dump(data, sort_keys=False)


_PATH_FIELDS = ((None, "net"), (None, "vtypes"), ("control", "model"), ("inference", "model"))
"""(section, key) of the config's file paths."""


def format_validation_error(exc: ValidationError, source: str) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
    if err["type"] == "extra_forbidden":
        return f"{source}: unknown key {loc!r}"
    value = err.get("input")
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] == "finite_number":
        msg = "must be a finite number"
    if isinstance(value, dict):
        return f"{source}: {loc}: {msg}"
    return f"{source}: {loc}={value!r}: {msg}"


def build_config(data: dict[str, Any] | None = None, source: str = "config") -> ScenarioConfig:
    """Validate a plain dict into a :class:`ScenarioConfig`.

    Raises:
        ConfigError: a key is unknown or a value is invalid; the message names it.
    """
    try:
        return ScenarioConfig.model_validate(data or {})
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source)) from None


def as_config(config: ScenarioConfig | dict[str, Any] | None, source: str = "config") -> ScenarioConfig:
    """A :class:`ScenarioConfig` as it is, or validated from a plain dict (``None`` = defaults)."""
    if isinstance(config, ScenarioConfig):
        return config
    return build_config(config or {}, source=source)


M = TypeVar("M", bound=BaseModel)


def load_model(model: type[M], path: str | Path | None, what: str, *, drop: tuple[str, ...] = (),
               **overrides: Any) -> M:
    """The one YAML-config loader: read ``path`` (a mapping; ``None`` = all defaults), drop
    the keys ``drop``, apply the non-``None`` ``overrides`` and validate into ``model``.

    Raises:
        ConfigError: as :func:`read_yaml_mapping`, or a key unknown / a value invalid (the
            message names it and ``what``/``path``).
    """
    data = read_yaml_mapping(path, what) if path is not None else {}
    for key in drop:
        data.pop(key, None)
    data.update({k: v for k, v in overrides.items() if v is not None})
    source = str(path) if path is not None else what
    if path is not None and any(v is not None for v in overrides.values()):
        source = f"{path} + options"
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source)) from None


def read_yaml_mapping(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """Read a YAML file that must hold a mapping, not yet validated.

    An empty file (or one with only comments) is refused, not read as ``{}``: it is far
    more often a truncated or wrong file than a wish for the built-in field defaults,
    which also differ from the shipped ``default`` scenario a command uses without
    ``--config``. A file holding ``{}`` asks for the field defaults explicitly.

    Raises:
        ConfigError: ``"<what> '<path>' ..."``: missing, a directory, not UTF-8, unreadable,
            malformed YAML (with its line), empty or not a mapping.
    """
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{what} '{p}' is a directory; give a .yaml file")
    if not p.is_file():
        raise ConfigError(f"{what} '{p}' does not exist")
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{what} '{p}' is not UTF-8 text") from None
    except OSError as exc:
        raise ConfigError(f"{what} '{p}' cannot be read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{what} '{p}' is not valid YAML{where}") from None
    if data is None:
        raise ConfigError(f"{what} '{p}' is empty; write {{}} in it to use every field's "
                          "default, or give a file with the keys to set")
    if not isinstance(data, dict):
        raise ConfigError(f"{what} '{p}' must hold a mapping of keys, got {type(data).__name__}")
    return data


def load_config(path: str | Path) -> ScenarioConfig:
    """Load and validate a scenario YAML file.

    Raises:
        ConfigError: missing file, malformed YAML, not a mapping, unknown key or bad value.
    """
    p = Path(path)
    if not p.exists() and str(path) in example_scenarios():
        raise ConfigError(f"config file '{path}' does not exist; '{path}' is a shipped scenario's "
                          f"name: resolve_scenario('{path}') takes names and files")
    return build_config(read_yaml_mapping(path, "config file"), source=str(p))


def override(cfg: ScenarioConfig, **dotted: Any) -> ScenarioConfig:
    """Return a copy of ``cfg`` with ``{"sim.seed": 3, "net": "x"}``-style overrides applied.

    ``None`` values are skipped (an unset CLI option leaves the config as it is).
    """
    data = cfg.model_dump()
    for key, value in dotted.items():
        if value is None:
            continue
        node = data
        parts = key.split(".")
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part) if isinstance(node, dict) else None
            if not isinstance(child, dict):
                where = ".".join(parts[: depth + 1])
                raise ConfigError(f"options: unknown config section {where!r} in {key!r}")
            node = child
        node[parts[-1]] = value
    return build_config(data, source="options")


def resolve_scenario(config: str | Path | None = None) -> ScenarioConfig:
    """A scenario from a YAML path or a shipped scenario's name (``default``, ``dense``...);
    ``None``: the shipped default scenario (what ``charsim run`` runs without ``--config``).

    Raises:
        ConfigError: neither a file nor a shipped scenario (the message lists them), or the
            file is not a valid scenario.
    """
    examples = example_scenarios()
    if config is None:
        return load_config(examples["default"]) if "default" in examples else ScenarioConfig()
    p = Path(config)
    if p.exists() or p.suffix in (".yaml", ".yml"):
        return load_config(p)
    if str(config) in examples:
        return load_config(examples[str(config)])
    raise ConfigError(
        f"config '{config}' is neither a file nor a shipped scenario; "
        f"shipped: {', '.join(sorted(examples))}"
    )


def example_scenarios() -> dict[str, Path]:
    """Shipped example scenarios by name (``default``, ``dense``...)."""
    root = resources.files("charsim.scenarios")
    out: dict[str, Path] = {}
    for entry in root.iterdir():
        if entry.name.endswith(".yaml"):
            out[entry.name.removesuffix(".yaml")] = Path(str(entry))
    return out
