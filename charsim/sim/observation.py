"""The partial observation of every controlled vehicle, read from SUMO each step.

:class:`ObservationBuilder` gathers each controlled vehicle's raw numbers from SUMO (own
speed, acceleration, lane, distances along its route, and gap and speed of the six
neighbours: leader, follower, left/right leader and follower) and normalises them into
the ``spaces.OBS_DIM`` observation of :mod:`charsim.spaces`, plus the raw values
(:class:`~charsim.types.Observation`). The :class:`~charsim.sim.world.World` calls it
once per step (and caches the result for that step).

It is part of the simulator layer (it reads SUMO through the world's connection).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from charsim import spaces
from charsim.types import CharacterParams, Observation

__all__ = ["ObservationBuilder", "ObservedAgent", "RouteGeom"]

# getNeighbors mode bits: 1 = right (else left), 2 = leaders (else followers)
# (index of the gap in observe()'s raw row, getNeighbors mode) for left leader/follower and
# right leader/follower, by which side lanes exist: index = has_right + 2 * has_left
_NEIGH_SLOTS = (
    (),
    ((18, 3), (20, 1)),
    ((14, 2), (16, 0)),
    ((14, 2), (16, 0), (18, 3), (20, 1)),
)


@dataclass
class RouteGeom:
    """Route geometry for cheap along-route positions."""

    rid: str
    edges: tuple[str, ...]
    index: dict[str, int]
    # Plain tuples, not arrays: they are indexed per vehicle and step, where numpy
    # scalar indexing costs more than the SUMO call it serves.
    start: tuple[float, ...]  # [m] cumulative start offset of each edge (internal lanes ignored)
    length: tuple[float, ...]  # [m]
    entry_pos: float  # [m] start of the first ring edge (0 if none)
    exit_pos: float  # [m] start of the ring exit edge (route end if none)
    ring_mask: tuple[bool, ...]


class ObservedAgent(Protocol):
    """What the builder reads and writes of a controlled vehicle's state (the world's agent)."""

    vid: str
    route: RouteGeom
    params: CharacterParams
    momentary: np.ndarray
    speed: float  # [m/s]
    route_pos: float  # [m]
    dist_to_entry: float  # [m]
    internal: bool
    last_edge: str
    last_lane: int
    last_lanes: int
    last_offset: float


class ObservationBuilder:
    """Builds observations for one simulation; owns its lane and route-offset caches.

    Args:
        min_gap: the controlled vType's minGap [m] (SUMO's gaps exclude it).
        vmax: the controlled vType's maximum speed [m/s].
        sampled: the policy sees the momentary character c_t (``sampled`` mode) rather
            than (c_mu, c_sigma).
        nchar: character components N.
    """

    def __init__(self, min_gap: float, vmax: float, sampled: bool, nchar: int) -> None:
        self.min_gap = min_gap
        self.vmax = vmax
        self.sampled = sampled
        self.nchar = nchar
        self.lane_speed: dict[str, float] = {}
        self.edge_lanes: dict[str, int] = {}
        self.offset_cache: dict[tuple[str, str], float] = {}

    def lane_info(self, api: Any, lane_id: str, edge: str) -> tuple[float, int]:
        """Speed limit [m/s] of a lane and the lane count of its edge (cached)."""
        vmax = self.lane_speed.get(lane_id)
        if vmax is None:
            vmax = float(api.lane.getMaxSpeed(lane_id))
            self.lane_speed[lane_id] = vmax
        n = self.edge_lanes.get(edge)
        if n is None:
            n = int(api.edge.getLaneNumber(edge))
            self.edge_lanes[edge] = n
        return vmax, n

    def route_offset(self, api: Any, vid: str, lane_id: str, rid: str) -> float:
        """Lanes to move (+ left) so the route can be followed without a forced change later.

        0 when the current lane reaches as far along the route as any lane of the edge.
        Cached per (lane, route): SUMO measures these lengths from the lane's start.
        """
        key = (lane_id, rid)
        off = self.offset_cache.get(key)
        if off is None:
            best = api.vehicle.getBestLanes(vid)
            lengths = {int(d[0].rsplit("_", 1)[1]): float(d[1]) for d in best}
            mine = lengths.get(int(lane_id.rsplit("_", 1)[1]), 0.0)
            target = max(lengths, key=lambda k: (lengths[k], -abs(k - int(lane_id.rsplit("_", 1)[1]))))
            if mine >= lengths[target] - 1.0:
                off = 0.0
            else:
                off = float(np.sign(target - int(lane_id.rsplit("_", 1)[1])))
            self.offset_cache[key] = off
        return off

    def build(self, api: Any, veh: Any, active: Mapping[str, ObservedAgent]) -> Observation:
        """Observations of the vehicles in ``active`` (present and running, in order).

        Also updates each agent's along-route state (speed, position, last lane).

        Args:
            api: the libsumo module or a traci connection.
            veh: its vehicle domain (a traci connection's fast domain where it has one).
            active: the controlled vehicles now in the network, by id.

        The per-vehicle loop only gathers raw numbers from SUMO (about a dozen cheap
        calls) into one flat row of Python floats; all normalisation is done once,
        vectorised, at the end. (Per-element numpy writes cost more than the calls.)
        """
        get_speed = veh.getSpeed
        get_acc = veh.getAcceleration
        get_road = veh.getRoadID
        get_lane = veh.getLaneID
        get_pos = veh.getLanePosition
        get_leader = veh.getLeader
        get_follower = veh.getFollower
        get_neigh = veh.getNeighbors
        gr = spaces.GAP_RANGE
        nan = math.nan
        lane_speed, edge_lanes, offsets = self.lane_speed, self.edge_lanes, self.offset_cache
        speeds: dict[str, float] = {}
        agents = list(active.values())
        ids = list(active)
        n = len(ids)
        rows: list[list[float]] = []
        for agent in agents:
            vid = agent.vid
            g = agent.route
            v = get_speed(vid)
            speeds[vid] = v
            road = get_road(vid)
            lane_id = get_lane(vid)
            lane_pos = get_pos(vid)
            if road[:1] == ":":
                ridx = min(max(veh.getRouteIndex(vid), 0), len(g.edges) - 1)
                pos = g.start[ridx] + g.length[ridx] + lane_pos
                in_ring = g.ring_mask[ridx] and ridx + 1 < len(g.edges) and g.ring_mask[ridx + 1]
                vmax = lane_speed.get(lane_id) or self.lane_info(api, lane_id, road)[0]
                lanes, lane_idx, offset = agent.last_lanes, agent.last_lane, agent.last_offset
            else:
                ridx = g.index.get(road, 0)
                pos = g.start[ridx] + lane_pos
                in_ring = g.ring_mask[ridx]
                vmax = lane_speed.get(lane_id)
                lanes = edge_lanes.get(road)
                if vmax is None or lanes is None:
                    vmax, lanes = self.lane_info(api, lane_id, road)
                lane_idx = int(lane_id[lane_id.rindex("_") + 1:])
                offset = offsets.get((lane_id, g.rid))
                if offset is None:
                    offset = self.route_offset(api, vid, lane_id, g.rid)
                agent.last_edge = road
                agent.last_lane = lane_idx
                agent.last_lanes = lanes
                agent.last_offset = offset
            agent.speed = v
            agent.route_pos = pos
            agent.dist_to_entry = g.entry_pos - pos
            agent.internal = road[:1] == ":"
            # raw row: 10 own values, then (gap, speed) of the six neighbours
            row = [v, get_acc(vid), lane_idx, lanes, g.exit_pos - pos, g.entry_pos - pos,
                   in_ring, offset, vmax, pos,
                   nan, 0.0, nan, 0.0, nan, 0.0, nan, 0.0, nan, 0.0, nan, 0.0]
            # leader and follower unrolled: this loop is the world's hot path
            res = get_leader(vid, gr)
            if res and res[0]:
                nid = res[0]
                s = speeds.get(nid)
                row[10] = res[1]
                row[11] = s if s is not None else speeds.setdefault(nid, get_speed(nid))
            res = get_follower(vid, gr)
            if res and res[0]:
                nid = res[0]
                s = speeds.get(nid)
                row[12] = res[1]
                row[13] = s if s is not None else speeds.setdefault(nid, get_speed(nid))
            for k, mode in _NEIGH_SLOTS[(lane_idx > 0) + 2 * (lane_idx < lanes - 1)]:
                neigh = get_neigh(vid, mode)
                if neigh:
                    nid, dist = min(neigh, key=_second) if len(neigh) > 1 else neigh[0]
                    s = speeds.get(nid)
                    row[k] = dist
                    row[k + 1] = s if s is not None else speeds.setdefault(nid, get_speed(nid))
            rows.append(row)
        a = np.array(rows, dtype=float).reshape(n, 22)
        v_a, acc_a, lane_a, lanes_a = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
        ring_a = a[:, 6]
        gaps = a[:, 10::2]
        nsp = a[:, 11::2]
        bump = gaps + self.min_gap  # bumper-to-bumper [m]; NaN = nobody found
        obs = np.empty((n, spaces.OBS_DIM), dtype=np.float32)
        obs[:, 0] = v_a / spaces.V_REF
        obs[:, 1] = acc_a / spaces.A_REF
        obs[:, 2] = np.where(lanes_a > 1, lane_a / np.maximum(lanes_a - 1, 1), 0.0)
        obs[:, 3] = lanes_a / spaces.MAX_LANES
        obs[:, 4] = np.maximum(a[:, 4], 0.0) / spaces.D_REF
        obs[:, 5] = np.maximum(a[:, 5], 0.0) / spaces.D_REF
        obs[:, 6] = ring_a
        obs[:, 7] = a[:, 7]
        found = ~np.isnan(gaps)
        # fmin/fmax treat NaN (nobody found) as missing: the gap becomes 1, dv is masked
        obs[:, 8::2] = np.fmax(np.fmin(bump / gr, 1.0), 0.0)
        obs[:, 9::2] = np.where(found, (nsp - v_a[:, None]) / spaces.V_REF, 0.0)
        # ufuncs, not np.clip: np.clip's Python layers cost more than the work on ~50 rows
        np.minimum(obs, spaces.OBS_HIGH, out=obs)
        np.maximum(obs, spaces.OBS_LOW, out=obs)
        vsafe = np.maximum(v_a, 0.1)
        raw = {
            "speed": v_a,
            "accel": acc_a,
            "lane": lane_a,
            "gap_leader": bump[:, 0],
            "time_gap_leader": bump[:, 0] / vsafe,
            "time_gap_follower": bump[:, 1] / np.maximum(nsp[:, 1], 0.1),
            "in_ring": ring_a,
            "v_target": np.minimum(a[:, 8], self.vmax),
            "route_pos": a[:, 9].copy(),
        }
        nchar = self.nchar
        pchar = np.zeros((n, 2 * nchar), dtype=np.float32)
        if n:
            if self.sampled:
                pchar[:, :nchar] = [a.momentary for a in agents]
            else:
                pchar[:, :nchar] = [a.params.mu for a in agents]
                pchar[:, nchar:] = [a.params.sigma for a in agents]
        return Observation(ids=ids, obs=obs, policy_character=pchar, raw=raw)


def _second(t: tuple[str, float]) -> float:
    return t[1]
