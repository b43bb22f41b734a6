"""The partial observation of every controlled vehicle, read from SUMO each step.

:class:`ObservationBuilder` gathers each controlled vehicle's raw numbers from SUMO (own
speed, acceleration, lane, distances along its route, and gap and speed of the six
neighbours: leader, follower, left/right leader and follower) and normalises them into
the ``spaces.OBS_DIM`` observation of :mod:`charsim.spaces`, plus the raw values
(:class:`~charsim.types.Observation`). The :class:`~charsim.sim.world.World` calls
:meth:`ObservationBuilder.build` once per step (caching the result for that step).

How the values come depends on the backend. Over traci, where every call is a socket
round trip, each vehicle is subscribed when it departs and a step's values come in one
bulk read of the subscriptions (TraCI's advice for speed), the rest in one batched
message. With libsumo, in process, the values are read by direct calls: a call costs
about 0.5 µs, while a subscribed value costs about as much inside SUMO's step (which
fills every subscription at every step, observed or not) plus as much again to convert
the bulk result (measured in ``benchmarks/bench_world.py``).

It is part of the simulator layer (it reads SUMO through the world's connection).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from charsim import spaces
from charsim.sim.batch import TraciBatch
from charsim.types import CharacterParams, Observation

__all__ = ["ObservationBuilder", "ObservedAgent", "RouteGeom"]

# TraCI variable ids (traci.constants) of the subscribed values
_SPEED, _ROAD, _LANE, _POS, _LEADER, _RIDX, _ACC, _FOLLOWER = 0x40, 0x50, 0x51, 0x56, 0x68, 0x69, 0x72, 0x78
_XY, _ANGLE = 0x42, 0x43  # the pose, recorded (tracks.parquet), not observed
_NEIGHBORS = 0xBF  # VAR_NEIGHBORS: getNeighbors, not subscribed (read per vehicle, or batched)
_SUB_VARS = (_SPEED, _ACC, _ROAD, _LANE, _POS, _RIDX, _LEADER, _FOLLOWER, _XY, _ANGLE)
_SUB_END = float(2**31 - 1)  # [s] subscriptions last until the vehicle leaves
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
    # Per edge of the route, the roundabout it is on or heads for next (the last one once
    # past every roundabout): where that ring starts and where the route leaves it.
    entry_at: tuple[float, ...]  # [m] start of that ring's first edge on the route (0 if none)
    exit_at: tuple[float, ...]  # [m] start of the edge leaving that ring (route end if none)
    ring_mask: tuple[bool, ...]


class ObservedAgent(Protocol):
    """What the builder reads and writes of an observed vehicle's state (the world's agent;
    ``params`` is ``None`` for a vehicle charsim does not drive: no character to give the policy)."""

    vid: str
    route: RouteGeom
    params: CharacterParams | None
    momentary: np.ndarray | None
    speed: float  # [m/s]
    route_pos: float  # [m]
    dist_to_entry: float  # [m]
    internal: bool
    last_edge: str
    last_lane: int
    last_lanes: int
    last_offset: float
    lane_id: str  # the lane at the last build (a junction's internal lane too)
    lane_key: str  # the normal lane of lane_facts ("" before the first build)
    lane_facts: tuple  # what build derived from that lane and the route, reused while on it
    # policy_row: tuple[float, ...] - the policy's character input, (c_mu, c_sigma) or
    # (c_t, 0) (a vehicle charsim drives, params not None)
    # min_gap: float (optional) - the vType's minGap [m] of a vehicle charsim does not drive


class ObservationBuilder:
    """Builds observations for one simulation; owns its lane and route-offset caches.

    Args:
        min_gap: the controlled vType's minGap [m] (SUMO's gaps exclude it).
        vmax: the controlled vType's maximum speed [m/s].
        sampled: the policy sees the momentary character c_t (``sampled`` mode) rather
            than (c_mu, c_sigma); each agent's ``policy_row`` holds whichever it is.
        nchar: character components N (the width of an empty observation's character).
        backend: ``libsumo`` or ``traci`` (they take subscription parameters differently).
        batch: traci: send a step's per-vehicle reads in one message.
        subscriptions: subscribe every vehicle's values (default: on traci only; see the
            module's docstring).
    """

    def __init__(self, min_gap: float, vmax: float, sampled: bool, nchar: int,
                 backend: str = "libsumo", batch: bool = True,
                 subscriptions: bool | None = None) -> None:
        self.min_gap = min_gap
        self.subscriptions = backend == "traci" if subscriptions is None else subscriptions
        # traci: every call is a socket round trip, so the per-vehicle reads of a step go
        # to SUMO as one message (:class:`~charsim.sim.batch.TraciBatch`)
        self.batch = backend == "traci" and batch
        self.vmax = vmax
        self.sampled = sampled
        self.nchar = nchar
        self.lane_speed: dict[str, float] = {}
        self.edge_lanes: dict[str, int] = {}
        self.offset_cache: dict[tuple[str, str], float] = {}
        # lane id -> (index, lanes of its edge, speed limit [m/s], side-neighbour slots,
        # edge); index -1 for an internal (junction) lane: (-1, 0, speed limit, (), edge)
        self._lanes: dict[str, tuple[int, int, float, tuple[tuple[int, int], ...], str]] = {}
        self.min_gaps: dict[str, float] = {}
        """minGap [m] of vehicles in the network (the world fills it at departures)."""
        gr = spaces.GAP_RANGE
        # libsumo takes a subscription's parameters as plain values, traci as (format, value)
        self._sub_params: dict[int, Any] = (
            {_LEADER: gr, _FOLLOWER: gr} if backend == "libsumo"
            else {_LEADER: ("d", gr), _FOLLOWER: ("d", gr)})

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

    def _lane(self, api: Any, lane_id: str
              ) -> tuple[int, int, float, tuple[tuple[int, int], ...], str]:
        """The cached facts of a lane :meth:`build` reads (filled on the first visit)."""
        edge = str(api.lane.getEdgeID(lane_id))
        vmax, lanes = self.lane_info(api, lane_id, edge)
        if edge[:1] == ":":
            info: tuple[int, int, float, tuple[tuple[int, int], ...], str] = (-1, 0, vmax, (), edge)
        else:
            idx = int(lane_id[lane_id.rindex("_") + 1:])
            info = (idx, lanes, vmax, _side_slots(idx, lanes), edge)
        self._lanes[lane_id] = info
        return info

    def edge_of(self, lane_id: str) -> str:
        """The edge of a lane :meth:`build` has seen."""
        return self._lanes[lane_id][4]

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

    def subscribe(self, veh: Any, vid: str) -> None:
        """Subscribe a vehicle to the values :meth:`build` reads (kept fresh by every SUMO
        step; dropped by SUMO when the vehicle leaves), if this builder reads subscriptions.

        Args:
            veh: ``api.vehicle`` of the libsumo module or a traci connection.
            vid: the vehicle.
        """
        if self.subscriptions:
            veh.subscribe(vid, _SUB_VARS, 0.0, _SUB_END, self._sub_params)

    def read_batched(self, api: Any, ids: list[str]) -> dict[str, dict[int, Any]]:
        """traci: every value a subscription would bring, for vehicles ``ids``, in one message
        (the same commands as single calls, so the same values); the result has the form of
        ``getAllSubscriptionResults()``. A vehicle with a refused read (gone) is left out:
        :meth:`build` then reads it by single calls, which raise SUMO's error.

        For a co-simulation: SUMO shares every client's subscriptions with all clients
        (eclipse-sumo/sumo#4447), so subscriptions there would send charsim's reads to the
        other clients at each step, and errors for the vehicles they remove.
        """
        if not ids:
            return {}
        batch = TraciBatch(api)
        veh = api.vehicle
        gr = spaces.GAP_RANGE
        for vid in ids:
            for var in _SUB_VARS:
                if var in (_LEADER, _FOLLOWER):
                    batch.get(veh, var, vid, "d", gr)
                else:
                    batch.get(veh, var, vid)
        vals = batch.send(missing_ok=True)
        k = len(_SUB_VARS)
        out: dict[str, dict[int, Any]] = {}
        for i, vid in enumerate(ids):
            row = vals[i * k:(i + 1) * k]
            if all(v is not None for v in row):
                out[vid] = dict(zip(_SUB_VARS, row))
        return out

    def _read(self, veh: Any, vid: str, speed: float | None = None) -> dict[int, Any]:
        """The values :meth:`build` reads of one vehicle, by single calls (no subscription,
        or a vehicle whose subscription has no result, e.g. one that is no longer known:
        SUMO's error then). The road and the route index, needed on a new lane or a
        junction only, are read there."""
        gr = spaces.GAP_RANGE
        return {_SPEED: veh.getSpeed(vid) if speed is None else speed,
                _ACC: veh.getAcceleration(vid), _LANE: veh.getLaneID(vid),
                _POS: veh.getLanePosition(vid), _LEADER: veh.getLeader(vid, gr),
                _FOLLOWER: veh.getFollower(vid, gr), _XY: veh.getPosition(vid),
                _ANGLE: veh.getAngle(vid)}

    def build(self, api: Any, veh: Any, active: Mapping[str, ObservedAgent],
              subs: Mapping[str, Mapping[int, Any]] | None = None) -> Observation:
        """Observations of the vehicles in ``active`` (present and running, in order).

        Also updates each agent's along-route state (speed, position, last lane).

        Args:
            api: the libsumo module or a traci connection.
            veh: its vehicle domain (a traci connection's fast domain where it has one).
            active: the controlled vehicles now in the network, by id; each one
                :meth:`subscribe`-d when it departed.
            subs: this step's ``getAllSubscriptionResults()`` if already read.

        One bulk read (``getAllSubscriptionResults``: own speed, acceleration, lane,
        position, route index, leader and follower of every subscribed vehicle) and, per
        vehicle, only the side neighbours SUMO cannot subscribe with their mode
        (``getNeighbors``) and caches' misses. The raw numbers go into one flat row of
        Python floats; all normalisation is done once, vectorised, at the end.
        """
        if subs is None:
            subs = api.vehicle.getAllSubscriptionResults()
        get_speed = veh.getSpeed
        get_neigh = veh.getNeighbors
        missed: dict[str, float] = {}  # speeds of neighbours nobody subscribed, read once
        if self.batch and active:
            get_neigh = self._prefetch(api, active, subs, missed)
        elif not self.subscriptions:
            # every vehicle's own speed first: the neighbours' are then found, not read again
            missed = {vid: get_speed(vid) for vid in active}
        gr = spaces.GAP_RANGE
        nan = math.nan
        lanes_of, offsets = self._lanes, self.offset_cache
        agents = list(active.values())
        ids = list(active)
        n = len(ids)
        flat: list[float] = []
        # a vehicle charsim does not drive reads true bumper-to-bumper gaps: SUMO's follower
        # gaps are net of the follower's minGap (a controlled vehicle's observation keeps
        # charsim_rl's, as the policy was trained)
        watched = bool(n) and getattr(agents[0], "min_gap", None) is not None
        min_gaps, mg0 = self.min_gaps, self.min_gap
        for agent in agents:
            vid = agent.vid
            g = agent.route
            r = subs.get(vid)
            if r is None:
                r = self._read(veh, vid, missed.get(vid))
                missed[vid] = r[_SPEED]
            v = r[_SPEED]
            lane_id = r[_LANE]
            lane_pos = r[_POS]
            agent.lane_id = lane_id
            if lane_id == agent.lane_key:  # the lane of the last build: its facts as they were
                (lane_idx, lanes, vmax, slots, start, in_ring, offset, exit_at,
                 entry_at) = agent.lane_facts
                pos = start + lane_pos
                agent.internal = False
            else:
                info = lanes_of.get(lane_id)
                if info is None:
                    info = self._lane(api, lane_id)
                if info[0] < 0:  # an internal lane (a junction): the last normal lane's values
                    ridx = r.get(_RIDX)
                    if ridx is None:
                        ridx = veh.getRouteIndex(vid)
                    ridx = min(max(ridx, 0), len(g.edges) - 1)
                    pos = g.start[ridx] + g.length[ridx] + lane_pos
                    in_ring = (g.ring_mask[ridx] and ridx + 1 < len(g.edges)
                               and g.ring_mask[ridx + 1])
                    vmax = info[2]
                    lanes, lane_idx, offset = agent.last_lanes, agent.last_lane, agent.last_offset
                    slots = _side_slots(lane_idx, lanes)
                    exit_at, entry_at = g.exit_at[ridx], g.entry_at[ridx]
                    agent.internal = True
                else:
                    lane_idx, lanes, vmax, slots, road = info
                    ridx = g.index.get(road, 0)
                    start = g.start[ridx]
                    pos = start + lane_pos
                    in_ring = g.ring_mask[ridx]
                    offset = offsets.get((lane_id, g.rid))
                    if offset is None:
                        offset = self.route_offset(api, vid, lane_id, g.rid)
                    exit_at, entry_at = g.exit_at[ridx], g.entry_at[ridx]
                    agent.last_edge = road
                    agent.last_lane = lane_idx
                    agent.last_lanes = lanes
                    agent.last_offset = offset
                    agent.internal = False
                    # everything above depends on the lane (and the vehicle's route) alone
                    agent.lane_key = lane_id
                    agent.lane_facts = (lane_idx, lanes, vmax, slots, start, in_ring, offset,
                                        exit_at, entry_at)
            agent.speed = v
            agent.route_pos = pos
            entry = entry_at - pos
            agent.dist_to_entry = entry
            # raw row: 10 own values, (gap, speed) of the six neighbours, then the pose
            row = [v, r[_ACC], lane_idx, lanes, exit_at - pos, entry,
                   in_ring, offset, vmax, pos,
                   nan, 0.0, nan, 0.0, nan, 0.0, nan, 0.0, nan, 0.0, nan, 0.0]
            res = r[_LEADER]
            if res and res[0]:
                nid = res[0]
                rr = subs.get(nid)
                row[10] = res[1]
                row[11] = rr[_SPEED] if rr is not None else (
                    missed[nid] if nid in missed else missed.setdefault(nid, get_speed(nid)))
            res = r[_FOLLOWER]
            if res and res[0]:
                nid = res[0]
                rr = subs.get(nid)
                row[12] = res[1]
                row[13] = rr[_SPEED] if rr is not None else (
                    missed[nid] if nid in missed else missed.setdefault(nid, get_speed(nid)))
                if watched:
                    row[12] += min_gaps.get(nid, mg0) - mg0
            for k, mode in slots:
                neigh = get_neigh(vid, mode)
                if neigh:
                    nid, dist = min(neigh, key=_second) if len(neigh) > 1 else neigh[0]
                    rr = subs.get(nid)
                    row[k] = dist
                    row[k + 1] = rr[_SPEED] if rr is not None else (
                        missed[nid] if nid in missed else missed.setdefault(nid, get_speed(nid)))
                    if watched and not mode & 2:  # a follower: its gap is net of its minGap
                        row[k] += min_gaps.get(nid, mg0) - mg0
            xy = r[_XY]
            row += (xy[0], xy[1], r[_ANGLE])  # the pose: 22, 23, 24
            flat += row
        a = np.array(flat, dtype=float).reshape(n, 25)
        p = a[:, 22:25]
        v_a, acc_a, lane_a, lanes_a = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
        ring_a = a[:, 6]
        gaps = a[:, 10:22:2]
        nsp = a[:, 11:22:2]
        bump = gaps + self.min_gap  # bumper-to-bumper [m]; NaN = nobody found
        if watched:
            # a vehicle charsim does not drive: SUMO's leader gaps are net of its own vType's
            # minGap, not of charsim_rl's
            own = np.array([ag.min_gap for ag in agents], dtype=float) - self.min_gap
            bump[:, 0::2] += own[:, None]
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
            # front bumper [m] and heading [deg, SUMO's: 0 = north, clockwise]
            "x": p[:, 0], "y": p[:, 1], "angle": p[:, 2],
        }
        if n and agents[0].params is not None:
            # each agent's (c_mu, c_sigma), or (c_t, 0) when sampled, kept as plain floats
            pchar = np.array([a.policy_row for a in agents], dtype=np.float32)
        else:
            pchar = np.zeros((n, 2 * self.nchar), dtype=np.float32)
        return Observation(ids=ids, obs=obs, policy_character=pchar, raw=raw)

    def _prefetch(self, api: Any, active: Mapping[str, ObservedAgent],
                  subs: Mapping[str, Mapping[int, Any]], missed: dict[str, float]) -> Any:
        """traci: read the side neighbours :meth:`build` will ask for, and the speeds of the
        neighbours nobody subscribed, in two messages rather than a round trip each.

        Fills ``missed`` with those speeds and returns a ``getNeighbors(vid, mode)`` that
        answers from what was read (a single call for anything else). Each vehicle's sides
        are chosen as :meth:`build` chooses them: by its lane now, or on a junction by the
        last normal lane it was on.
        """
        veh = api.vehicle
        batch = TraciBatch(api)
        asked: list[tuple[str, int]] = []
        need: set[str] = set()  # neighbours without a subscription of their own
        lanes_of = self._lanes
        for vid, agent in active.items():
            r = subs.get(vid)
            if r is None:
                continue  # build reads this one by single calls
            lane_id = r[_LANE]
            info = lanes_of.get(lane_id)
            if info is None:
                info = self._lane(api, lane_id)
            slots = _side_slots(agent.last_lane, agent.last_lanes) if info[0] < 0 else info[3]
            for _, mode in slots:
                batch.get(veh, _NEIGHBORS, vid, "B", mode)
                asked.append((vid, mode))
            for res in (r[_LEADER], r[_FOLLOWER]):
                if res and res[0] and res[0] not in subs:
                    need.add(res[0])
        found = dict(zip(asked, batch.send()))
        for neigh in found.values():
            for nid, _ in neigh:
                if nid not in subs:
                    need.add(nid)
        if need:
            order = sorted(need)
            for nid in order:
                batch.get(veh, _SPEED, nid)
            missed.update(zip(order, batch.send()))
        single = veh.getNeighbors

        def get_neighbors(vid: str, mode: int) -> Any:
            got = found.get((vid, mode))
            return got if got is not None else single(vid, mode)

        return get_neighbors


def _side_slots(lane_idx: int, lanes: int) -> tuple[tuple[int, int], ...]:
    """The side neighbours to ask for on lane ``lane_idx`` of an edge of ``lanes`` lanes."""
    return _NEIGH_SLOTS[(lane_idx > 0) + 2 * (lane_idx < lanes - 1)]


def _second(t: tuple[str, float]) -> float:
    return t[1]


def ring_spans(edges: tuple[str, ...], ring_of: dict[str, int], starts: list[float],
               total: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Per route edge, where the roundabout it is on or heads for next starts and ends.

    A route's passage through one roundabout is its edges from the first to the last edge
    of that roundabout's ring (before another roundabout's edge). Edge ``i`` refers to the
    first passage that ends at or after ``i`` (past the last one: the last one).

    Args:
        edges: the route's edges.
        ring_of: ring edge -> roundabout index.
        starts: start offset of each edge along the route [m].
        total: route length [m].

    Returns:
        (entry position, exit position) per edge [m]: the start of the passage's first
        edge and of the edge after its last (``total`` at the route's end); (0, ``total``)
        on a route through no roundabout.
    """
    spans: list[list[int]] = []  # [roundabout, first edge, last edge]
    for i, e in enumerate(edges):
        k = ring_of.get(e)
        if k is None:
            continue
        if spans and spans[-1][0] == k:
            spans[-1][2] = i
        else:
            spans.append([k, i, i])
    n = len(edges)
    if not spans:
        return (0.0,) * n, (total,) * n
    entry: list[float] = []
    exit_: list[float] = []
    s = 0
    for i in range(n):
        while s < len(spans) - 1 and spans[s][2] < i:
            s += 1
        _, first, last = spans[s]
        entry.append(starts[first])
        exit_.append(starts[last + 1] if last + 1 < n else total)
    return tuple(entry), tuple(exit_)
