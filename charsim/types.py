"""Shared records passed between the world, controllers, sessions and sinks."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np

Outcome = Literal["running", "arrived", "collision", "teleport", "removed", "unfinished"]
"""How a vehicle's run ended: ``arrived`` at its route's end, a ``collision``, a
``teleport``, ``removed`` mid-route by another TraCI client (co-simulation), or still in
the network at the end (``unfinished``)."""
VehicleKind = Literal["controlled", "background", "external"]
"""Who drives a vehicle: charsim's controller (``controlled``), SUMO for charsim
(``background``, inserted by charsim), or someone else (``external``: a vehicle charsim did
not insert, e.g. another TraCI client's)."""


class CharacterParams(NamedTuple):
    """Parameters of a character distribution, per component.

    Attributes:
        mu: ``c_mu``, location of the (parent) distribution, shape ``(..., N)`` [-].
        sigma: ``c_sigma``, scale of the (parent) distribution, shape ``(..., N)`` [-].
    """

    mu: Any
    sigma: Any


@dataclass(frozen=True)
class Observation:
    """What the world reports for the controlled vehicles at one decision step.

    Attributes:
        ids: vehicle ids, one per row.
        obs: normalised observations o_t, shape (n, OBS_DIM) (see :mod:`charsim.spaces`).
        policy_character: character inputs of the policy, shape (n, 2N): (c_mu, c_sigma)
            in ``expected`` mode, (c_t, 0) in ``sampled`` mode.
        raw: physical quantities per row (``speed`` [m/s], ``accel`` [m/s^2], ``lane``,
            ``gap_leader`` [m], ``time_gap_leader`` [s], ``time_gap_follower`` [s],
            ``in_ring``, ``v_target`` [m/s], ``route_pos`` [m]).
    """

    ids: list[str]
    obs: np.ndarray
    policy_character: np.ndarray
    raw: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.ids)

    def subset(self, ids: list[str]) -> Observation:
        """The rows of ``ids`` (in that order)."""
        pos = {v: i for i, v in enumerate(self.ids)}
        idx = np.array([pos[v] for v in ids], dtype=np.int64)
        return Observation(ids=list(ids), obs=self.obs[idx], policy_character=self.policy_character[idx],
                           raw={k: v[idx] for k, v in self.raw.items()})


@dataclass(frozen=True)
class Transition:
    """Result of one decision step for the vehicles that acted.

    Attributes:
        ids: vehicles that acted (the rows of the previous :class:`Observation`).
        actions: the actions applied (normalised, (n, ACTION_DIM)); for the ``sumo``
            controller the realised ones.
        components: reward components R_n, shape (n, N).
        weights: the character weights used in the reward, shape (n, N).
        fixed: reward terms outside the character, shape (n,).
        reward: total reward, shape (n,).
        done: True where the vehicle left the simulation (arrived or failed), shape (n,).
        outcome: per vehicle ``running``/``arrived``/``collision``/``teleport``.
        lane_change: realised lane change during the step (+1 left, -1 right), shape (n,).
    """

    ids: list[str]
    actions: np.ndarray
    components: np.ndarray
    weights: np.ndarray
    fixed: np.ndarray
    reward: np.ndarray
    done: np.ndarray
    outcome: list[Outcome]
    lane_change: np.ndarray


@dataclass
class VehicleRecord:
    """Life of one vehicle (controlled or background) in a run."""

    vehicle_id: str
    controlled: bool
    route: str
    depart_time: float | None = None
    end_time: float | None = None
    outcome: Outcome = "running"
    character: CharacterParams | None = None
    distance: float = 0.0  # [m] along the route when it ended (controlled only)
    kind: VehicleKind | None = None  # None: controlled if ``controlled`` else background
    order: int = 0  # insertion order in its run (0-based)

    def __post_init__(self) -> None:
        if self.kind is None:
            self.kind = "controlled" if self.controlled else "background"


@dataclass
class RunCounts:
    """Counters of a run (what ``summary.json`` reports)."""

    inserted: int = 0
    inserted_controlled: int = 0
    arrived: int = 0
    arrived_controlled: int = 0
    collisions: int = 0
    collisions_controlled: int = 0
    teleports: int = 0
    teleports_controlled: int = 0
    removed: int = 0  # taken out mid-route by another TraCI client
    removed_controlled: int = 0
    pending: int = 0
    extra: dict[str, float] = field(default_factory=dict)
