"""What the world keeps per vehicle and reports about them (the dataclasses of :mod:`charsim.sim.world`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from charsim import spaces

from charsim.sim.observation import RouteGeom
from charsim.types import CharacterParams, Observation, Outcome, VehicleKind


@dataclass
class Agent:
    """State the world keeps per controlled vehicle."""

    vid: str
    route: RouteGeom
    params: CharacterParams
    weights: np.ndarray  # reward weights: expected character or momentary c_t
    momentary: np.ndarray  # c_t (= expected character in ``expected`` mode)
    # the same as plain floats, for the per-step arrays built over all agents: the reward
    # weights, and the policy's character input (c_mu, c_sigma) or (c_t, 0)
    weights_row: tuple[float, ...] = ()
    policy_row: tuple[float, ...] = ()
    next_resample: float = math.inf
    present: bool = False
    accel_cmd: float = 0.0
    speed: float = 0.0
    prev_accel: float = 0.0
    last_edge: str = ""
    last_lane: int = 0
    last_lanes: int = 1
    last_offset: float = 0.0
    lane_id: str = ""  # the lane at the last observation
    lane_key: str = ""  # ObservationBuilder's per-lane cache
    lane_facts: tuple = ()
    action: list[float] = field(default_factory=lambda: [0.0] * spaces.ACTION_DIM)  # held
    safe_mode: bool = False  # SUMO speed mode 31 (checks on) rather than 0
    dist_to_entry: float = 0.0  # [m] along the route to the ring (0 inside)
    internal: bool = False  # on a junction's internal lane
    route_pos: float = 0.0
    outcome: Outcome = "running"


@dataclass(frozen=True)
class WorldSnapshot:
    """Every vehicle in the network at one moment (see :meth:`World.snapshot`).

    Per-vehicle lists are aligned with ``ids``: ``kind`` (controlled | background |
    external), ``x``, ``y`` [m], ``angle`` [deg, SUMO's: 0 = north, clockwise], ``speed``
    [m/s], ``lane`` and ``edge`` ids. ``events``: (vehicle id, ``arrived`` | ``collision`` |
    ``teleport``) of the last SUMO step.
    """

    step: int
    time: float  # [s]
    ids: list[str]
    kind: list[str]
    x: list[float]
    y: list[float]
    angle: list[float]
    speed: list[float]
    lane: list[str]
    edge: list[str]
    events: list[tuple[str, str]]


@dataclass
class Watched:
    """State the world keeps per observed vehicle it does not drive (background, external)."""

    vid: str
    route: RouteGeom
    kind: VehicleKind
    params: None = None  # no character to hand a policy
    momentary: None = None
    speed: float = 0.0  # [m/s]
    last_edge: str = ""
    last_lane: int = 0
    last_lanes: int = 1
    last_offset: float = 0.0
    lane_id: str = ""  # the lane at the last observation
    lane_key: str = ""  # ObservationBuilder's per-lane cache
    lane_facts: tuple = ()
    dist_to_entry: float = 0.0  # [m]
    internal: bool = False
    route_pos: float = 0.0  # [m]
    min_gap: float = 2.5  # [m] its vType's minGap (SUMO's leader gaps are net of it)


@dataclass(frozen=True)
class WatchedStep:
    """One step of the observed vehicles charsim does not drive (see :meth:`World.watch`).

    Attributes:
        observation: their o_t, built exactly as for controlled vehicles (its
            ``policy_character`` is zeros: they have no known character).
        actions: what each did over the step, (n, ACTION_DIM), scaled as the action space:
            realised acceleration a / accel_max (a >= 0) or a / decel_max (a < 0) of the
            ``charsim_rl`` vType, and the lane change +1 left / -1 right / 0.
        done: (n,) bool, the vehicle left the network during the step.
        kinds: ``background`` (inserted by charsim, SUMO-driven) or ``external`` (a vehicle
            charsim did not insert: another client's, a route file's), per row.
    """

    observation: Observation
    actions: np.ndarray
    done: np.ndarray
    kinds: list[VehicleKind]


OBSERVE_PARAM = "charsim.observe"
"""A vehicle with SUMO parameter ``charsim.observe=1`` (set by any client) is observed even
with ``observer.targets: controlled``."""
OPT_IN_EVERY = 10
"""[steps] how often the world looks for vehicles newly opted in with :data:`OBSERVE_PARAM`."""


def lane_changes(agents: list, start_lane: list[tuple[str, int]], here: np.ndarray) -> np.ndarray:
    """+1 / -1 per vehicle that moved one lane left / right on the same edge, else 0."""
    # plain Python over the rows: numpy's per-element indexing costs more than the test
    out = [0] * len(agents)
    for i, (a, (edge0, lane0), h) in enumerate(zip(agents, start_lane, here.tolist())):
        if h and a.last_edge == edge0 and a.last_lane != lane0:
            out[i] = 1 if a.last_lane > lane0 else -1
    return np.array(out, dtype=np.int8)


def route_of(api: object, vid: str) -> str:
    """Route id of a vehicle another client added ("" if SUMO no longer knows it)."""
    try:
        return str(api.vehicle.getRouteID(vid))  # type: ignore[attr-defined]
    except Exception:  # noqa: BLE001 - a vehicle gone again at once
        return ""
