"""The wire: pydantic models of every request body, response and stream frame (API ``/v1``).

Bodies forbid unknown fields (a typo is a 422 naming it, never silently ignored).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from charsim import spaces

MAX_STEPS_PER_REQUEST = 10_000  # [steps] most a single lockstep ``step`` call may advance
MAX_INFER_TRAJECTORIES = 1_000
PAIR_DIM = spaces.OBS_DIM + spaces.ACTION_DIM

State = Literal["starting", "ready", "running", "paused", "finished", "failed", "closed"]
Mode = Literal["lockstep", "realtime"]
Kind = Literal["controlled", "background", "external"]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ------------------------------------------------------------------ errors and health
class ErrorOut(_Out):
    """Every 4xx/5xx answer: a message for people and the offending field (dotted), if any."""

    error: str
    field: str | None = None


class HealthOut(_Out):
    status: Literal["ok"]
    version: str
    sessions: int = Field(description="sessions holding a slot now")
    max_sessions: int


# ------------------------------------------------------------------ sessions
class AttachCreate(_Body):
    """Join a SUMO someone else started, as ``charsim attach`` does."""

    port: int = Field(ge=1, le=65535, description="the TraCI port that SUMO listens on "
                      "(its --remote-port)")
    host: str = Field("localhost", min_length=1, max_length=253, description="where SUMO runs")
    order: int = Field(1, ge=1, description="charsim's client order (unique among SUMO's clients)")
    steps: int | None = Field(None, ge=1, description="leave after this many observation steps "
                              "(0.1 s each); null: when SUMO's traffic is over or SUMO ends")
    client_timeout: float = Field(60.0, gt=0.0, le=3600.0, description="[s] longest wait for "
                                  "SUMO to accept charsim (listening, all its clients there)")
    model: Literal["lstm", "ff"] = Field("lstm", description="the shipped IIN to infer with")


class SessionCreate(_Body):
    """A new session: a shipped scenario by name or an inline scenario, plus overrides; or
    (``attach``) one that joins a SUMO someone else started."""

    scenario: str | dict[str, Any] = Field(
        "default", description="name of a shipped scenario (default, dense, traci) or an inline "
        "scenario mapping (the YAML's fields)")
    overrides: dict[str, Any] = Field(
        default_factory=dict, description='dotted field -> value, e.g. {"demand.density": 600}')
    mode: Mode = "lockstep"
    realtime_factor: float = Field(
        1.0, ge=0.0, le=1000.0,
        description="realtime mode: simulated seconds per wall second; 0 = as fast as possible")
    attach: AttachCreate | None = Field(
        None, description="join this SUMO instead of running a scenario (no scenario or "
        "overrides then): the session drives nothing and infers every vehicle there, never "
        "stopping that SUMO; it steps as fast as SUMO's other clients let it (realtime with "
        "factor 0, or lockstep)")


class Counts(_Out):
    vehicles: int = Field(0, description="vehicles in the network now")
    controlled: int = Field(0, description="controlled vehicles in the network now")
    inserted: int = 0
    inserted_controlled: int = 0
    arrived: int = 0
    collisions: int = 0
    teleports: int = 0


class SessionOut(_Out):
    id: str
    state: State
    mode: Mode
    realtime_factor: float
    scenario: str
    seed: int
    step: int = Field(description="simulation steps run")
    total_steps: int = Field(description="steps the scenario runs (sim.steps)")
    time: float = Field(description="[s] simulation time")
    counts: Counts
    lag_s: float | None = Field(
        None, description="[s] realtime mode: how far the simulation is behind its wall-clock "
        "schedule (0 when on time; null in lockstep or with realtime_factor 0)")
    steps_per_s: float | None = Field(None, description="[steps/s] recent simulation rate")
    subscribers: int = 0
    run_dir: str
    worker_pid: int | None = Field(None, description="process id of the session's worker "
                                   "(on its own host with the ray backend)")
    error: str | None = None
    attach: dict[str, Any] | None = Field(
        None, description="an attached session: the host, port and order it joined")
    warnings: list[str] = Field(
        default_factory=list, description="once ready: what may make the session's numbers "
        "mean less than they seem (a network without a roundabout, characters or an observer "
        "noise other than the models were trained on), one line each")
    created: float = Field(description="[s] Unix time the session was created")


class StepRequest(_Body):
    steps: int = Field(1, ge=1, le=MAX_STEPS_PER_REQUEST,
                       description=f"simulation steps to run (1..{MAX_STEPS_PER_REQUEST})")

    @field_validator("steps", mode="before")
    @classmethod
    def _no_bool(cls, v: Any) -> Any:  # "3" and 3.0 are read as 3; true is no count
        if isinstance(v, bool):
            raise ValueError(f"{v!r} is no number of steps; need an integer")
        return v


# ------------------------------------------------------------------ frames and vehicles
class FrameVehicle(_Out):
    id: str
    kind: Kind
    x: float = Field(description="[m]")
    y: float = Field(description="[m]")
    angle: float = Field(description="[deg] SUMO heading: 0 = north, clockwise")
    speed: float = Field(description="[m/s]")
    lane: str
    c_mu_hat: list[float] | None = Field(None, description="inferred c_mu (controlled, once seen)")
    c_sigma_hat: list[float] | None = None
    steps_seen: int = Field(0, description="[steps] pairs the estimate is based on")


class FrameEvent(_Out):
    vehicle_id: str
    event: Literal["arrived", "collision", "teleport"]


class Frame(_Out):
    """One simulation step of a session (stream frame; also the last frame of ``step``)."""

    step: int = Field(description="simulation steps run so far (1 after the first step)")
    time: float = Field(description="[s] simulation time")
    vehicles: list[FrameVehicle]
    events: list[FrameEvent]
    wall_time: float = Field(description="[s] Unix time the worker built the frame (latency)")
    dropped: int = Field(0, description="frames this subscriber missed (realtime mode only)")


class EndFrame(_Out):
    """The stream's last frame."""

    end: Literal[True]
    state: State
    error: str | None = None


class StepOut(_Out):
    step: int
    time: float
    frame: Frame


class Estimate(_Out):
    c_mu: list[float]
    c_sigma: list[float]
    steps: int = Field(description="[steps] pairs the estimate is based on")


class Character(_Out):
    c_mu: list[float]
    c_sigma: list[float]


class VehicleOut(_Out):
    id: str
    kind: Kind
    x: float = Field(description="[m]")
    y: float = Field(description="[m]")
    angle: float = Field(description="[deg]")
    speed: float = Field(description="[m/s]")
    lane: str
    edge: str
    character: Character | None = Field(None, description="true character (controlled only)")
    estimate: Estimate | None = Field(None, description="the online IIN's estimate, where inferred")


class VehiclesOut(_Out):
    step: int
    time: float
    vehicles: list[VehicleOut]


class Lane(_Out):
    id: str
    shape: list[list[float]] = Field(description="[m] polyline [[x, y], ...]")
    width: float = Field(description="[m]")
    internal: bool


class NetworkOut(_Out):
    bbox: list[float] = Field(description="[m] x0, y0, x1, y1")
    lanes: list[Lane]


# ------------------------------------------------------------------ inference
class Trajectory(_Body):
    id: str
    pairs: list[list[float]] = Field(
        min_length=1,
        description=f"one (o_1..o_{spaces.OBS_DIM}, a_1..a_{spaces.ACTION_DIM}) row per step, "
        "the layout of charsim.spaces (OBS_NAMES then ACTION_NAMES)")
    steps: list[Annotated[int, Field(ge=0, lt=2**62)]] | None = Field(
        None, description="simulation step of each pair (decides the driver-decision flags for "
        "an IIN that takes them); default 0, 1, 2, ...")


class InferRequest(_Body):
    trajectories: list[Trajectory] = Field(min_length=1, max_length=MAX_INFER_TRAJECTORIES)
    model: Literal["lstm", "ff"] = "lstm"
    every_step: bool = Field(False, description="also return the estimate after every pair")


class TrajectoryEstimate(_Out):
    id: str
    c_mu_hat: list[float]
    c_sigma_hat: list[float]
    steps: int
    per_step: list[list[float]] | None = Field(
        None, description="with every_step: per pair [c_mu_hat..., c_sigma_hat...]")


class InferOut(_Out):
    model: str
    obs_names: list[str]
    action_names: list[str]
    estimates: list[TrajectoryEstimate]


class InferRow(_Body):
    id: str
    o: list[float] = Field(min_length=spaces.OBS_DIM, max_length=spaces.OBS_DIM)
    a: list[float] = Field(min_length=spaces.ACTION_DIM, max_length=spaces.ACTION_DIM)
    decision: bool | None = Field(
        None, description="did the driver choose a new action at this step (for IINs that "
        "take decision flags); default: its first row and every decision_repeat-th step")


class InferStreamIn(_Body):
    """One message on ``WS /v1/infer/stream``; ``done`` ids free their state."""

    step: int = Field(ge=0, lt=2**62)
    rows: list[InferRow] = Field(default_factory=list)
    done: list[str] = Field(default_factory=list)


class StreamEstimate(_Out):
    id: str
    c_mu_hat: list[float]
    c_sigma_hat: list[float]
    steps: int


class InferStreamOut(_Out):
    step: int
    estimates: list[StreamEstimate]
