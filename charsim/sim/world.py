"""The world: the only place that talks to SUMO (libsumo or TraCI).

A :class:`World` owns one SUMO simulation of a scenario. It inserts traffic from the
network's own entry->exit routes (Poisson arrivals per entry, seeded), turns some
vehicles into RL-controlled ones with a character, applies their actions (the action
is what happens unless ``control.guard`` says otherwise), observes them every step
and reports reward components, collisions and teleports per vehicle.

Typical loop (what :class:`charsim.session.Session` and the envs do)::

    with World(cfg) as w:
        ob = w.observe()
        while not w.finished:
            w.act(ob.ids, actions)        # normalised actions, one row per vehicle
            tr = w.advance()              # one decision step (action_repeat SUMO steps)
            ob = w.observe()
"""

from __future__ import annotations

import contextlib
import io
import logging
from pathlib import Path

import numpy as np

from charsim import seeding, spaces
from charsim.config import ScenarioConfig
from charsim.errors import ConfigError, SimulationError
from charsim.rewards import (
    RewardInputs,
    fixed_reward,
    reward_components,
    total_reward,
)
from charsim.sim.backend import Connection, exception_types, sumo_command
from charsim.sim.batch import TraciBatch
from charsim.sim.observation import ObservationBuilder, RouteGeom, ring_spans
from charsim.sim.vehicles import (
    OBSERVE_PARAM,
    OPT_IN_EVERY,
    Agent,
    Watched,
    WatchedStep,
    WorldSnapshot,
    lane_changes,
    route_of,
)
from charsim.sumo_paths import check_sumo_file_name
from charsim.types import (
    CharacterParams,
    Observation,
    Outcome,
    RunCounts,
    Transition,
    VehicleKind,
    VehicleRecord,
)

log = logging.getLogger(__name__)

CONTROLLED_TYPE = "charsim_rl"
BACKGROUND_TYPE = "background"
_SPEED_VAR = 0x40  # traci.constants.VAR_SPEED, a subscribed value
_ROAD_VAR, _LANE_VAR = 0x50, 0x51  # VAR_ROAD_ID, VAR_LANE_ID, subscribed too
_XY_VAR, _ANGLE_VAR = 0x42, 0x43  # VAR_POSITION, VAR_ANGLE, subscribed too
# traci.constants VAR_TIME, VAR_DEPARTED_VEHICLES_IDS, VAR_COLLISIONS,
# VAR_TELEPORT_STARTING_VEHICLES_IDS, VAR_ARRIVED_VEHICLES_IDS: a step's events, read at once
_EVENT_VARS = (0x66, 0x74, 0x23, 0x76, 0x7A)
_MIN_EXPECTED_VAR = 0x7D  # VAR_MIN_EXPECTED_VEHICLES
_FREE, _SAFE = 0, 31  # SUMO speed modes: the action as commanded / capped by SUMO's checks


class World:
    """One SUMO simulation of a scenario.

    Args:
        cfg: the scenario.
        controller_drives: if False, SUMO drives the controlled vehicles (the ``sumo``
            controller): the world observes them and reports their realised actions.
    """

    traci_batches = True
    """traci: send each step's per-vehicle commands (side neighbours, speeds, the step's
    events) as one message each (:class:`~charsim.sim.batch.TraciBatch`) rather than one
    round trip per call; the same commands, the same values. False: a call each (how the
    world read SUMO before; ``bench_world``'s baseline)."""
    traci_subscriptions = True
    """traci: read the observed vehicles' values from subscriptions (alone with SUMO, or
    with ``sim.gui``). In a co-simulation (``sim.num_clients > 1``, or attached) they come
    in one batched message per step instead: SUMO shares every client's subscriptions with
    all clients (eclipse-sumo/sumo#4447), so the others would receive charsim's values at
    every step (and errors for the vehicles they remove). False: batched reads always."""
    libsumo_subscriptions = False
    """libsumo: read the observed vehicles' values from subscriptions (one bulk read per
    step) rather than by direct calls. Off: in process a direct call is cheaper than a
    subscribed value, which SUMO fills at every step and libsumo converts in bulk
    (``bench_world``'s ``direct_vs_subs`` cases measure it)."""
    _batched_reads = False  # set at start: see traci_subscriptions

    def __init__(self, cfg: ScenarioConfig, controller_drives: bool = True,
                 connection: Connection | None = None, stride: int = 1) -> None:
        from charsim.network import default_net, inspect_net, shipped_file

        self.cfg = cfg
        self.controller_drives = controller_drives
        self._adopted = connection
        """A connection to a SUMO someone else runs (:meth:`Connection.attach`): the world
        uses it instead of starting SUMO, adds no routes or vTypes to it and adopts the
        vehicles already driving there."""
        self.attached = connection is not None
        self.stride = int(stride)
        """SUMO steps per world step (attach: SUMO's step length divides the world's)."""
        if self.stride < 1:
            raise ConfigError(f"stride {stride} is not valid; valid: a whole number >= 1")
        net_path = Path(cfg.net) if cfg.net else default_net()
        self.net_info = inspect_net(net_path, allow_uturn=cfg.demand.allow_uturn)
        self.net_path = Path(self.net_info.path)
        self.vtypes_path = Path(cfg.vtypes) if cfg.vtypes else shipped_file("vtypes.add.xml")
        if not self.vtypes_path.is_file():
            raise ConfigError(f"vtypes file '{self.vtypes_path}' does not exist")
        check_sumo_file_name(self.net_path, "network file")
        check_sumo_file_name(self.vtypes_path, "vtypes file")
        self.space = cfg.character.space()
        self.dt = cfg.sim.step_length
        self.repeat = cfg.action_repeat
        self.decision_dt = self.dt * self.repeat
        self.conn: Connection | None = None
        self._sumo_errors = exception_types()
        self._watch: str | None = None  # None: observe controlled vehicles only
        self.release_finished = False
        """If True, vehicles that ended are collected for :meth:`pop_finished` (their
        records and agents leave the world then); if False (default) they stay in
        :attr:`records` and :attr:`agents` for the whole run."""
        self._reset_state(cfg.sim.seed)

    # ------------------------------------------------------------------ lifecycle
    def _reset_state(self, seed: int) -> None:
        self.seed = int(seed)
        self._rng_demand = seeding.stream(seed, "demand")
        self._rng_char = seeding.stream(seed, "character")
        self.step_count = 0
        self.time = 0.0
        self.agents: dict[str, Agent] = {}
        self._active: dict[str, Agent] = {}  # present and running, in departure order
        self.records: dict[str, VehicleRecord] = {}
        self._ended: list[str] = []  # ended since the last pop_finished (release_finished)
        self._n_inserted = 0
        self.counts = RunCounts()
        self._n_bg = 0
        self._n_rl = 0
        self._obs_cache: Observation | None = None
        self._subs: dict[str, dict[int, object]] | None = None
        self.dims: dict[str, tuple[float, float]] = {}
        """(length, width) [m] of every observed vehicle (read once, at its departure)."""
        self._watched: dict[str, Watched] = {}  # observed, not driven: present, in departure order
        self._unwatched: set[str] = set()  # not driven, not observed, present (opt-in candidates)
        self._watched_cache: Observation | None = None
        self.watched_step: WatchedStep | None = None
        self._retired: list[str] = []  # taken out of SUMO by the caller (retire())
        self._expected = -1  # attach: SUMO's vehicles running + pending after the last step
        self._seen_traffic = False
        self._act_ids: list[str] = []
        self._act_arr = np.zeros((0, spaces.ACTION_DIM), dtype=np.float32)
        # co-simulation: other clients may remove vehicles mid-route; SUMO reports those
        # as arrived too, so the world tells them apart by where the vehicle last was
        self._cosim = self.cfg.sim.num_clients > 1

    def _sumo_args(self) -> list[str]:
        s = self.cfg.sim
        args = [
            "-n", str(self.net_path),
            "-a", str(self.vtypes_path),
            "--step-length", f"{s.step_length}",
            "--seed", str(seeding.sumo_seed(self.seed)),
            "--collision.action", s.collision_action if s.collision_action != "none" else "none",
            "--collision.check-junctions", "true",
            "--time-to-teleport", f"{s.time_to_teleport}",
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
            "--default.action-step-length", f"{s.step_length}",
        ]
        return args

    def start(self, seed: int | None = None) -> World:
        """Start SUMO (or reload it in place with a new seed if already running)."""
        if self.attached:
            if self.conn is None:
                if self._adopted is None or self._adopted.closed:
                    raise SimulationError("the attached SUMO connection is closed; attach again")
                self.conn = self._adopted
                self.time = float(self.api.simulation.getTime())
                self._setup_routes()
                for vid in self.api.vehicle.getIDList():  # driving before charsim came
                    self._departed(vid)
            return self
        if seed is not None:
            self._reset_state(seed)
        args = self._sumo_args()
        if self.conn is not None and not self.conn.closed:
            try:
                self.conn.load(args)
            except self._sumo_errors as exc:
                raise SimulationError(f"SUMO failed to reload: {exc}") from None
        else:
            cmd = [sumo_command(self.cfg.sim.gui), *args]
            if self.cfg.sim.gui:
                cmd += ["--start", "--quit-on-end"]
            s = self.cfg.sim
            self.conn = Connection(s.backend, cmd, port=s.traci_port, num_clients=s.num_clients,
                                   order=s.order, client_timeout=s.client_timeout)
        self._setup_routes()
        return self

    def close(self) -> None:
        """Stop SUMO (on every path; in a co-simulation too, see :meth:`leave`)."""
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def leave(self) -> None:
        """End normally: leave SUMO's lockstep without waiting for the other clients of a
        co-simulation (SUMO runs on with them); alone, the same as :meth:`close`. The
        world's records and counts stay readable."""
        if self.conn is not None:
            self.conn.leave()
            self.conn = None

    def __enter__(self) -> World:
        if self.conn is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def api(self):  # noqa: ANN201 - the libsumo module or a traci Connection
        if self.conn is None:
            raise SimulationError("the world is not started; call start() first")
        return self.conn.api

    # ------------------------------------------------------------------ setup
    def _setup_routes(self) -> None:
        api = self.api
        info = self.net_info
        routes = list(info.routes)
        self.routes: dict[str, RouteGeom] = {}
        self.routes_by_entry: dict[str, list[str]] = {}
        self._other_routes: dict[tuple[str, ...], RouteGeom] = {}
        self._ring_of = {e: k for k, rb in enumerate(info.roundabouts) for e in rb.edges
                         if e in info.ring_edges}
        if self.attached:  # someone else's SUMO: its vehicles bring their own routes
            routes = []
        for i, r in enumerate(routes):
            rid = f"r{i}_{r.entry}_{r.exit}"
            api.route.add(rid, list(r.edges))
            self.routes[rid] = self._route_geom(rid, tuple(r.edges))
            self.routes_by_entry.setdefault(r.entry, []).append(rid)
        self.entries = sorted(self.routes_by_entry)
        if self.attached:  # the scale of the actions the IIN learnt: charsim's vType, from its file
            self._accel_max, self._decel_max, self._min_gap, self._vmax = \
                controlled_vtype(self.vtypes_path)
        else:
            try:
                self._accel_max = float(api.vehicletype.getAccel(CONTROLLED_TYPE))
                self._decel_max = float(api.vehicletype.getDecel(CONTROLLED_TYPE))
                self._min_gap = float(api.vehicletype.getMinGap(CONTROLLED_TYPE))
                self._vmax = float(api.vehicletype.getMaxSpeed(CONTROLLED_TYPE))
            except self._sumo_errors:
                raise ConfigError(
                    f"vtypes file '{self.vtypes_path}' does not define vType '{CONTROLLED_TYPE}'"
                ) from None
        traci = self.cfg.sim.backend == "traci"
        batched = traci and self.traci_batches
        shared = self._cosim or self.attached  # other clients would get charsim's subscriptions
        subscribe = (traci and (self.traci_subscriptions and not shared or not batched)
                     or not traci and self.libsumo_subscriptions)
        self._batched_reads = traci and batched and not subscribe
        self._observation = ObservationBuilder(self._min_gap, self._vmax,
                                               self.cfg.character.mode == "sampled", self.space.n,
                                               backend=self.cfg.sim.backend,
                                               batch=self.traci_batches,
                                               subscriptions=subscribe)
        self._batch = TraciBatch(self.api) if batched else None

    def _route_geom(self, rid: str, edges: tuple[str, ...]) -> RouteGeom:
        """Along-route geometry of ``edges``: per edge, the entry and exit positions of the
        roundabout it is on or reaches next (see :func:`ring_spans`)."""
        get_len = self.api.lane.getLength
        lengths = np.array([get_len(f"{e}_0") for e in edges], dtype=float)
        starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        entry_at, exit_at = ring_spans(edges, self._ring_of, starts.tolist(), float(lengths.sum()))
        return RouteGeom(rid, edges, {e: j for j, e in enumerate(edges)},
                         tuple(starts.tolist()), tuple(lengths.tolist()), entry_at, exit_at,
                         tuple(e in self._ring_of for e in edges))

    # ------------------------------------------------------------------ demand
    def _arrival_rate(self) -> float:
        """Arrivals per entry per second."""
        d = self.cfg.demand
        if d.total_density is not None:
            return d.total_density / 3600.0 / max(len(self.entries), 1)
        return d.density / 3600.0

    def _wants_controlled(self) -> bool:
        d = self.cfg.demand
        if d.max_controlled is not None and self._n_rl >= d.max_controlled:
            return False
        if d.controlled_count is not None:
            waiting = sum(1 for a in self.agents.values() if not a.present and a.outcome == "running")
            return len(self._active) + waiting < d.controlled_count
        return bool(self._rng_demand.random() < d.controlled_share)

    def _insert_demand(self) -> None:
        lam = self._arrival_rate() * self.dt
        if lam <= 0:
            return
        counts = self._rng_demand.poisson(lam, size=len(self.entries))
        for entry, k in zip(self.entries, counts):
            for _ in range(int(k)):
                rids = self.routes_by_entry[entry]
                rid = rids[int(self._rng_demand.integers(len(rids)))]
                self.insert(rid, controlled=self._wants_controlled())

    def insert(self, route_id: str | None = None, controlled: bool = False,
               character: CharacterParams | None = None) -> str:
        """Ask SUMO to insert a vehicle now (it departs when there is room).

        Args:
            route_id: one of :attr:`routes`; random if ``None``.
            controlled: make it an RL-controlled vehicle with a character.
            character: its character; sampled from the character space if ``None``.

        Returns:
            The new vehicle's id (``rl_<n>`` or ``bg_<n>``).
        """
        api = self.api
        if route_id is None:
            keys = list(self.routes)
            route_id = keys[int(self._rng_demand.integers(len(keys)))]
        if route_id not in self.routes:
            raise ConfigError(f"unknown route {route_id!r}; valid: {', '.join(self.routes)}")
        if controlled:
            vid = f"rl_{self._n_rl}"
            self._n_rl += 1
            if character is None:
                mu, sigma = self.space.sample_params(self._rng_char, 1)
                character = CharacterParams(mu[0].astype(float), sigma[0].astype(float))
            api.vehicle.add(vid, route_id, typeID=CONTROLLED_TYPE, depart="now",
                            departLane="best", departSpeed="max")
            self.agents[vid] = self._new_agent(vid, route_id, character)
        else:
            vid = f"bg_{self._n_bg}"
            self._n_bg += 1
            api.vehicle.add(vid, route_id, typeID=BACKGROUND_TYPE, depart="now",
                            departLane="best", departSpeed="max")
        self.records[vid] = VehicleRecord(vid, controlled, route_id, character=character,
                                          order=self._n_inserted)
        self._n_inserted += 1
        return vid

    def _new_agent(self, vid: str, route_id: str, ch: CharacterParams) -> Agent:
        expected = np.asarray(self.space.expected_character(ch.mu, ch.sigma), dtype=float)
        agent = Agent(vid, self.routes[route_id], ch, weights=expected, momentary=expected.copy())
        if self.cfg.character.mode == "sampled":
            self._resample(agent)
        else:
            agent.weights_row = tuple(expected.tolist())
            agent.policy_row = (*np.asarray(ch.mu, dtype=float).reshape(-1).tolist(),
                                *np.asarray(ch.sigma, dtype=float).reshape(-1).tolist())
        return agent

    def _resample(self, agent: Agent) -> None:
        c = self.space.sample_character(self._rng_char, agent.params.mu, agent.params.sigma)
        agent.momentary = np.asarray(c, dtype=float).reshape(-1)
        agent.weights = agent.momentary
        agent.weights_row = tuple(agent.momentary.tolist())
        agent.policy_row = agent.weights_row + (0.0,) * len(agent.weights_row)
        agent.next_resample = self.time + self.cfg.character.resample_s

    # ------------------------------------------------------------------ stepping
    @property
    def finished(self) -> bool:
        """True once the configured number of steps has run, or (attached to someone
        else's SUMO) once SUMO has had traffic and has none left running or pending."""
        return self.step_count >= self.cfg.sim.steps or self.sumo_empty

    @property
    def sumo_empty(self) -> bool:
        """Attached: SUMO had vehicles and now has none running or pending (its
        ``getMinExpectedNumber`` is 0), the end of the usual TraCI loop."""
        return self.attached and self._seen_traffic and self._expected == 0

    def retire(self, vid: str) -> None:
        """The caller took vehicle ``vid`` out of SUMO before this step (a replayed track
        that ended): it ends ``arrived`` with the step, as SUMO's own arrivals do."""
        self._retired.append(vid)

    def act(self, ids: list[str], actions: np.ndarray) -> None:
        """Set the actions of controlled vehicles (normalised, shape (len(ids), 2); values
        outside [-1, 1] are clipped to it)."""
        actions = np.asarray(actions, dtype=np.float32).reshape(len(ids), spaces.ACTION_DIM)
        if not np.isfinite(actions).all():
            raise ValueError("actions contain NaN or inf")
        # the action space is [-1, 1]^2: beyond it the acceleration would exceed the vType's
        # limits (an action of 50 drove 27 m/s on a 13.9 m/s road); clipped, and recorded so
        actions = np.clip(actions, spaces.ACTION_LOW, spaces.ACTION_HIGH)
        acc = spaces.decode_accel(actions[:, 0], self._accel_max, self._decel_max).tolist()
        lane = spaces.decode_lane(actions[:, 1]).tolist()
        self._act_ids = list(ids)
        self._act_arr = actions
        active = self._active
        change = self.api.vehicle.changeLaneRelative
        for vid, a, acc_i, lane_i in zip(ids, actions.tolist(), acc, lane):
            agent = active.get(vid)
            if agent is None:
                continue
            agent.action = a
            agent.accel_cmd = acc_i
            if lane_i and self.controller_drives:
                target = agent.last_lane + lane_i
                if 0 <= target < agent.last_lanes:
                    change(vid, lane_i, self.decision_dt)

    def _drive(self) -> None:
        if not self.controller_drives:
            return
        veh = self.conn.fast_vehicle  # type: ignore[union-attr]
        fresh = self._obs_cache is not None  # speeds observed at this very step
        vmax, dt = self._vmax, self.dt
        if self.cfg.control.guard == "junction":
            zone = self.cfg.control.junction_zone
            set_mode = self.api.vehicle.setSpeedMode
            for agent in self._active.values():
                want = agent.internal or 0.0 < agent.dist_to_entry <= zone
                if want != agent.safe_mode:
                    agent.safe_mode = want
                    set_mode(agent.vid, _SAFE if want else _FREE)
        if self.cfg.sim.backend == "traci":
            # the speeds of every step's subscription results (no round trip each), and the
            # commands in one message (batch) or one call each
            if fresh:
                subs = None
            elif self._batched_reads:  # the speeds alone, one message (not every value)
                ids = list(self._active)
                batch = TraciBatch(self.api)
                for vid in ids:
                    batch.get(veh, _SPEED_VAR, vid)
                subs = {vid: {_SPEED_VAR: v} for vid, v in zip(ids, batch.send(missing_ok=True))
                        if v is not None}
            else:
                subs = self._bulk()
            batch = self._batch
            for agent in self._active.values():
                if subs is None:
                    v = agent.speed
                else:
                    r = subs.get(agent.vid)
                    v = r[_SPEED_VAR] if r is not None else veh.getSpeed(agent.vid)
                target = max(0.0, min(vmax, v + agent.accel_cmd * dt))
                if batch is None:
                    veh.setSpeed(agent.vid, target)
                else:
                    batch.set(veh, _SPEED_VAR, agent.vid, "d", target)
            if batch is not None:
                batch.send()
            return
        for agent in self._active.values():
            v = agent.speed if fresh else veh.getSpeed(agent.vid)
            veh.setSpeed(agent.vid, max(0.0, min(vmax, v + agent.accel_cmd * dt)))

    def _sim_step(self) -> None:
        self._insert_demand()
        self._drive()
        for _ in range(self.stride):  # attach: SUMO steps per world step
            self._sumo_step()
        self._obs_cache = None
        self._watched_cache = None
        self._subs = None
        self.step_count += 1
        if self._unwatched and self.step_count % OPT_IN_EVERY == 0:
            for vid in [v for v in self._unwatched if self._opted_in(v)]:
                self._start_watching(vid, self.records[vid])
        if self.cfg.character.mode == "sampled":
            for agent in self._active.values():
                if self.time >= agent.next_resample:
                    self._resample(agent)

    def _sumo_step(self) -> None:
        """One SUMO step and what happened in it: departures, collisions, teleports, ends."""
        api = self.api
        try:
            if self._cosim:
                # traci prints "Error! Vehicle ... is not known" on stdout for a subscribed
                # vehicle another client removed
                with contextlib.redirect_stdout(io.StringIO()) as said:
                    api.simulationStep()
                if said.getvalue():
                    log.debug("traci: %s", said.getvalue().strip())
            else:
                api.simulationStep()
        except self._sumo_errors as exc:
            raise SimulationError(f"SUMO failed at t={self.time:.1f} s: {exc}") from None
        self._subs = None
        batch = self._batch
        if batch is not None:  # traci: the step's events in one message
            sim = api.simulation
            for var in _EVENT_VARS:
                batch.get(sim, var)
            if self.attached:
                batch.get(sim, _MIN_EXPECTED_VAR)
            now, departed, collisions, teleports, arrived, *expected = batch.send()
        else:
            now = api.simulation.getTime()
            departed = api.simulation.getDepartedIDList()
            collisions = teleports = arrived = expected = None
        self.time = float(now)
        for vid in departed:
            self._departed(vid)
        for col in api.simulation.getCollisions() if collisions is None else collisions:
            for vid in (col.collider, col.victim):
                self._end(vid, "collision")
        for vid in api.simulation.getStartingTeleportIDList() if teleports is None else teleports:
            self._end(vid, "teleport")
            if vid in self.agents:
                try:
                    api.vehicle.unsubscribe(vid)  # SUMO would update it after the removal
                    api.vehicle.remove(vid)
                except self._sumo_errors:
                    pass
        for vid in api.simulation.getArrivedIDList() if arrived is None else arrived:
            self._end(vid, "arrived" if self._reached_end(vid) else "removed")
        for vid in self._retired:
            self._end(vid, "arrived")
        self._retired = []
        if self.attached:
            self._expected = int(expected[0] if expected else api.simulation.getMinExpectedNumber())
            self._seen_traffic = self._seen_traffic or self._expected > 0

    def _departed(self, vid: str) -> None:
        """A vehicle entered the network: count and record it, and observe it as asked."""
        api = self.api
        self.counts.inserted += 1
        try:
            self._observation.min_gaps[vid] = float(api.vehicle.getMinGap(vid))
        except self._sumo_errors:  # gone again at once
            pass
        rec = self.records.get(vid)
        if rec is None:  # a vehicle charsim did not insert (another client's, a route file's)
            rec = VehicleRecord(vid, False, route_of(api, vid), kind="external",
                                order=self._n_inserted)
            self._n_inserted += 1
            self.records[vid] = rec
        rec.depart_time = self.time
        agent = self.agents.get(vid)
        if agent is None:
            if self._watch is not None:
                if self._watch == "all" or self._opted_in(vid):
                    self._start_watching(vid, rec)
                else:
                    self._unwatched.add(vid)
        else:
            self.counts.inserted_controlled += 1
            agent.present = True
            self._active[vid] = agent
            if self.controller_drives:
                agent.safe_mode = self.cfg.control.guard != "none"
                api.vehicle.setSpeedMode(vid, _SAFE if agent.safe_mode else _FREE)
            api.vehicle.setLaneChangeMode(vid, self.cfg.control.lane_change_mode)
            agent.speed = api.vehicle.getSpeed(vid)
            self._read_dims(vid)
            self._observation.subscribe(api.vehicle, vid)

    def _read_dims(self, vid: str) -> None:
        veh = self.api.vehicle
        self.dims[vid] = (float(veh.getLength(vid)), float(veh.getWidth(vid)))

    # ------------------------------------------------------------------ vehicles not driven
    def watch(self, targets: str) -> None:
        """Also observe vehicles charsim does not drive, from their next departure on.

        Their observations are built exactly as for controlled vehicles
        (:meth:`observe_watched`) and :attr:`watched_step` holds, after each
        :meth:`advance`, what they did (:class:`WatchedStep`). Call before :meth:`start`.

        Args:
            targets: ``all``: every vehicle; ``controlled``: only those with SUMO parameter
                :data:`OBSERVE_PARAM` = ``1`` (checked at departure and every
                :data:`OPT_IN_EVERY` steps).

        Raises:
            ConfigError: ``targets`` is neither.
        """
        if targets not in ("controlled", "all"):
            raise ConfigError(f"observer targets {targets!r} is not valid; valid: controlled, all")
        self._watch = targets

    def kind_of(self, vid: str) -> VehicleKind:
        """``controlled``, ``background`` or ``external`` (a vehicle charsim did not insert)."""
        rec = self.records.get(vid)
        return rec.kind if rec is not None and rec.kind is not None else "external"

    def _opted_in(self, vid: str) -> bool:
        try:
            return self.api.vehicle.getParameter(vid, OBSERVE_PARAM) == "1"
        except self._sumo_errors:  # it left meanwhile
            self._unwatched.discard(vid)
            return False

    def _start_watching(self, vid: str, rec: VehicleRecord) -> None:
        self._unwatched.discard(vid)
        geom = self.routes.get(rec.route)
        if geom is None:  # not one of ours: its own route's geometry (cached by its edges)
            edges = tuple(self.api.vehicle.getRoute(vid))
            geom = self._other_routes.get(edges)
            if geom is None:
                geom = self._route_geom(f"~{len(self._other_routes)}:{rec.route}", edges)
                self._other_routes[edges] = geom
        kind = rec.kind if rec.kind is not None else "background"
        w = Watched(vid, geom, kind)
        w.speed = float(self.api.vehicle.getSpeed(vid))
        w.min_gap = self._observation.min_gaps.get(vid, self._min_gap)
        self._watched[vid] = w
        self._read_dims(vid)
        self._observation.subscribe(self.api.vehicle, vid)

    def _reached_end(self, vid: str) -> bool:
        """Did vehicle ``vid``, now gone, end at its route's end (arrived) rather than being
        removed mid-route by another client? Alone, every reported arrival is one."""
        if not self._cosim:
            return True
        reach = (self._vmax + 1.0) * self.decision_dt + 2.0  # [m] one decision's travel
        agent = self.agents.get(vid)
        if agent is not None:
            total = agent.route.start[-1] + agent.route.length[-1]
            return agent.route_pos >= total - reach
        watched = self._watched.get(vid)
        if watched is not None:
            total = watched.route.start[-1] + watched.route.length[-1]
            return watched.route_pos >= total - reach
        return True  # not followed: SUMO's word


    def _end(self, vid: str, outcome: Outcome) -> None:
        rec = self.records.get(vid)
        if rec is None or rec.outcome != "running":
            return
        rec.outcome = outcome
        rec.end_time = self.time
        if self.release_finished:
            self._ended.append(vid)
        ctrl = vid in self.agents
        if outcome == "arrived":
            self.counts.arrived += 1
            self.counts.arrived_controlled += ctrl
        elif outcome == "collision":
            self.counts.collisions += 1
            self.counts.collisions_controlled += ctrl
        elif outcome == "teleport":
            self.counts.teleports += 1
            self.counts.teleports_controlled += ctrl
        elif outcome == "removed":
            self.counts.removed += 1
            self.counts.removed_controlled += ctrl
        self._watched.pop(vid, None)
        self._unwatched.discard(vid)
        self._observation.min_gaps.pop(vid, None)
        if ctrl:
            agent = self.agents[vid]
            agent.outcome = outcome
            self._active.pop(vid, None)
            rec.distance = agent.route_pos

    def advance(self, steps: int | None = None) -> Transition:
        """Run SUMO ``steps`` steps (default: one decision, ``action_repeat`` steps) with the
        actions held, and report the vehicles that were observed before."""
        prev = self._obs_cache if self._obs_cache is not None else self.observe()
        agents = [self.agents[vid] for vid in prev.ids]
        start_lane = [(a.last_edge, a.last_lane) for a in agents]
        watched = None
        if self._watch is not None:
            prev_w = self.observe_watched()
            w_agents = [self._watched[vid] for vid in prev_w.ids]
            watched = (prev_w, w_agents, [(a.last_edge, a.last_lane) for a in w_agents])
        k = self.repeat if steps is None else int(steps)
        n = len(agents)
        for _ in range(k):
            self._sim_step()
        if watched is not None:
            self.watched_step = self._watched_step(*watched, k * self.dt)
        ob = self.observe()
        # rows of the acting vehicles in the new observation; -1: gone (use their last values)
        if ob.ids[:n] == prev.ids:  # nobody left (the usual step): the same rows, first
            here = np.ones(n, dtype=bool)

            def now(key: str) -> np.ndarray:
                return ob.raw[key][:n].copy()
        else:
            row = {vid: i for i, vid in enumerate(ob.ids)}
            j = np.fromiter((row.get(v, -1) for v in prev.ids), dtype=np.int64, count=n)
            here = j >= 0
            jj = np.where(here, j, 0)

            def now(key: str) -> np.ndarray:
                return np.where(here, ob.raw[key][jj], prev.raw[key]) if len(ob) else prev.raw[key]

        speed = now("speed")
        lane_change = lane_changes(agents, start_lane, here)
        outcomes: list[Outcome] = []
        prev_acc: list[float] = []
        rows: list[tuple[float, ...]] = []
        for a in agents:
            outcomes.append(a.outcome)
            prev_acc.append(a.prev_accel)
            rows.append(a.weights_row)
        dt = k * self.dt
        accel = (speed - prev.raw["speed"]) / dt
        prev_accel = np.array(prev_acc, dtype=float)
        failed = np.array([o == "collision" or o == "teleport" for o in outcomes], dtype=float)
        inputs = RewardInputs(
            speed=speed, v_target=now("v_target"), accel=accel, prev_accel=prev_accel,
            dt=dt, time_gap_leader=now("time_gap_leader"),
            time_gap_follower=now("time_gap_follower"), lane_changed=np.abs(lane_change).astype(float),
            progress=np.maximum(now("route_pos") - prev.raw["route_pos"], 0.0), failed=failed,
            gap_leader=now("gap_leader"),
        )
        comps = reward_components(inputs, self.cfg.reward)
        weights = np.array(rows, dtype=float).reshape(n, self.space.n)
        fixed = fixed_reward(inputs, self.cfg.reward)
        if self.controller_drives:
            if self._act_ids == prev.ids:
                actions = self._act_arr
            else:  # act() covered other vehicles: the ones it missed hold their last action
                actions = np.array([a.action for a in agents], dtype=np.float32)
                actions = actions.reshape(n, spaces.ACTION_DIM)
        else:
            actions = self._realised_actions(accel, lane_change)
        for a, acc_i in zip(agents, accel.tolist()):
            a.prev_accel = acc_i
        done = np.array([o != "running" for o in outcomes], dtype=bool)
        return Transition(
            ids=list(prev.ids), actions=actions, components=comps, weights=weights, fixed=fixed,
            reward=total_reward(comps, weights, fixed), done=done, outcome=outcomes,
            lane_change=lane_change,
        )

    def _realised_actions(self, accel: np.ndarray, lane_change: np.ndarray) -> np.ndarray:
        """What vehicles did, as actions: acceleration [m/s^2] scaled as the action space
        (by the ``charsim_rl`` vType's accel / decel), lane change +1 / -1 / 0."""
        return np.stack([spaces.encode_accel(accel, self._accel_max, self._decel_max),
                         lane_change.astype(np.float32)], axis=1).astype(np.float32)

    def _watched_step(self, prev: Observation, agents: list[Watched],
                      start_lane: list[tuple[str, int]], dt: float) -> WatchedStep:
        ob = self.observe_watched()
        row = {vid: i for i, vid in enumerate(ob.ids)}
        j = np.fromiter((row.get(v, -1) for v in prev.ids), dtype=np.int64, count=len(prev))
        here = j >= 0
        v0 = prev.raw["speed"]
        speed = np.where(here, ob.raw["speed"][np.where(here, j, 0)], v0) if len(ob) else v0
        accel = (speed - v0) / dt
        actions = self._realised_actions(accel, lane_changes(agents, start_lane, here))
        return WatchedStep(prev, actions, ~here, [a.kind for a in agents])
    def pop_finished(self) -> list[VehicleRecord]:
        """Records of the vehicles that ended since the last call (with
        :attr:`release_finished`), removed from :attr:`records` with their agents: a long
        run holds per-vehicle state only for vehicles in (or waiting for) the network.

        Call it after the step's transition was used (:meth:`advance` reports a vehicle that
        ended during the step, which needs its agent).
        """
        out: list[VehicleRecord] = []
        for vid in self._ended:
            self.agents.pop(vid, None)
            self.dims.pop(vid, None)
            rec = self.records.pop(vid, None)
            if rec is not None:
                out.append(rec)
        self._ended = []
        return out

    def run_to(self, steps: int) -> None:
        """Advance SUMO with no decisions (warm-up) for ``steps`` steps."""
        for _ in range(steps):
            self._sim_step()
        self._obs_cache = None

    # ------------------------------------------------------------------ observation
    def observe(self) -> Observation:
        """Observations of every controlled vehicle now in the network (cached per step).

        Built by :class:`~charsim.sim.observation.ObservationBuilder`.
        """
        if self._obs_cache is None:
            self._obs_cache = self._observation.build(self.api, self._fast_vehicle(), self._active,
                                                      self._bulk())
        return self._obs_cache

    def observe_watched(self) -> Observation:
        """Observations of the vehicles :meth:`watch` asked for that charsim does not drive
        (cached per step; empty when not watching). Built as :meth:`observe`'s, with zero
        ``policy_character``."""
        if self._watched_cache is None:
            self._watched_cache = self._observation.build(self.api, self._fast_vehicle(),
                                                          self._watched, self._bulk())
        return self._watched_cache

    def _fast_vehicle(self):  # noqa: ANN202 - libsumo's raw functions or a traci domain
        return self.conn.fast_vehicle if self.conn is not None else self.api.vehicle

    def _bulk(self) -> dict[str, dict[int, object]]:
        """This step's values of every observed vehicle in the form of subscription results:
        one bulk read of the subscriptions, or (a traci co-simulation) one batched message;
        none when the observation reads by direct calls (libsumo)."""
        if self._subs is None:
            if self._observation.subscriptions:
                self._subs = self.api.vehicle.getAllSubscriptionResults()
            elif self._batched_reads:  # traci co-simulation: one message, no subscription
                self._subs = self._observation.read_batched(
                    self.api, [*self._active, *self._watched])
            else:
                self._subs = {}
        return self._subs

    # ------------------------------------------------------------------ reporting
    def character_of(self, vid: str) -> CharacterParams:
        """True character parameters of a controlled vehicle."""
        return self.agents[vid].params

    def momentary_of(self, vid: str) -> np.ndarray:
        """The character currently weighting the vehicle's reward (c̄ or c_t)."""
        return self.agents[vid].weights

    def positions(self, ids: list[str]) -> np.ndarray:
        """(x, y) positions of vehicles ``ids`` [m], shape (n, 2) (for partial visibility)."""
        get = self.api.vehicle.getPosition
        return np.array([get(v) for v in ids], dtype=float).reshape(len(ids), 2)

    @property
    def centre(self) -> tuple[float, float]:
        """Centre of the network's bounding box (x, y) [m]."""
        x0, y0, x1, y1 = self.net_info.bbox
        return (0.5 * (x0 + x1), 0.5 * (y0 + y1))

    def set_parameter(self, vid: str, key: str, value: str) -> None:
        """Publish a value as a SUMO vehicle parameter (visible to every TraCI client)."""
        try:
            self.api.vehicle.setParameter(vid, key, value)
        except self._sumo_errors:
            log.debug("vehicle %s left before parameter %s was set", vid, key)

    def set_colour(self, vid: str, rgba: tuple[int, int, int, int]) -> None:
        """Colour a vehicle in SUMO (what sumo-gui draws) [RGBA, 0..255 each]."""
        try:
            self.api.vehicle.setColor(vid, tuple(int(c) for c in rgba))
        except self._sumo_errors:
            log.debug("vehicle %s left before its colour was set", vid)

    def snapshot(self) -> WorldSnapshot:
        """Every vehicle in the network now and what ended in the last SUMO step.

        Read-only (it changes nothing in the simulation): for live views and the service.
        ``kind`` is ``controlled`` (a charsim RL vehicle), ``background`` (inserted by the
        world's demand) or ``external`` (added by another TraCI client).
        """
        api = self.api
        veh = api.vehicle
        ids = list(veh.getIDList())
        kinds: list[str] = []
        x: list[float] = []
        y: list[float] = []
        angle: list[float] = []
        speed: list[float] = []
        lane: list[str] = []
        edge: list[str] = []
        agents = self.agents
        # pose, speed, lane and edge of every observed vehicle are in this step's
        # subscription results already (read once per step), or in its observation
        subs = self._bulk()
        known = {} if subs else self._observed_now()
        edge_of = self._observation.edge_of
        for vid in ids:
            kinds.append("controlled" if vid in agents else self.kind_of(vid))
            k = known.get(vid)
            if k is not None:
                px, py, a, v, ln = k
                angle.append(a)
                speed.append(v)
                lane.append(ln)
                edge.append(edge_of(ln))
                x.append(px)
                y.append(py)
                continue
            r = subs.get(vid)
            if r is not None:
                px, py = r[_XY_VAR]
                angle.append(r[_ANGLE_VAR])
                speed.append(r[_SPEED_VAR])
                lane.append(r[_LANE_VAR])
                edge.append(r[_ROAD_VAR])
            else:
                px, py = veh.getPosition(vid)
                angle.append(veh.getAngle(vid))
                speed.append(veh.getSpeed(vid))
                lane.append(veh.getLaneID(vid))
                edge.append(veh.getRoadID(vid))
            x.append(px)
            y.append(py)
        events: list[tuple[str, str]] = []
        if self.step_count:
            sim = api.simulation
            for col in sim.getCollisions():
                events.append((col.collider, "collision"))
                events.append((col.victim, "collision"))
            events.extend((vid, "teleport") for vid in sim.getStartingTeleportIDList())
            events.extend((vid, "arrived") for vid in sim.getArrivedIDList())
        return WorldSnapshot(self.step_count, self.time, ids, kinds, x, y, angle, speed, lane,
                             edge, events)

    def _observed_now(self) -> dict[str, tuple[float, float, float, float, str]]:
        """(x, y, angle, speed, lane) of the vehicles observed at this very step, from the
        observations built (read by direct calls; nothing to read again)."""
        out: dict[str, tuple[float, float, float, float, str]] = {}
        for ob, pool in ((self._obs_cache, self._active), (self._watched_cache, self._watched)):
            if ob is None or not len(ob):
                continue
            raw = ob.raw
            for vid, px, py, a, v in zip(ob.ids, raw["x"].tolist(), raw["y"].tolist(),
                                         raw["angle"].tolist(), raw["speed"].tolist()):
                agent = pool.get(vid)
                if agent is not None:
                    out[vid] = (px, py, a, v, agent.lane_id)
        return out

    def vehicle_count(self) -> int:
        """Vehicles now in the network."""
        return int(self.api.vehicle.getIDCount())

    def mean_speed_all(self) -> float:
        """Mean speed of all vehicles now in the network [m/s] (0 if empty)."""
        veh = self.api.vehicle
        ids = veh.getIDList()
        return float(np.mean([veh.getSpeed(v) for v in ids])) if ids else 0.0

    def finalize(self) -> RunCounts:
        """Mark vehicles still in the network as ``unfinished`` and return the counts."""
        self.counts.pending = 0
        for rec in self.records.values():
            if rec.outcome == "running":
                rec.outcome = "unfinished"
                if rec.depart_time is None:
                    self.counts.pending += 1
        return self.counts


def controlled_vtype(path: Path) -> tuple[float, float, float, float]:
    """accel, decel [m/s^2], minGap [m] and maxSpeed [m/s] of vType ``charsim_rl`` in a
    vtypes file (SUMO's defaults for attributes it leaves out), read without SUMO.

    Raises:
        ConfigError: the file cannot be read or defines no ``charsim_rl``.
    """
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise ConfigError(f"vtypes file '{path}' cannot be read: {exc}") from None
    for vt in root.iter("vType"):
        if vt.get("id") == CONTROLLED_TYPE:
            # SUMO's passenger defaults: accel 2.6, decel 4.5, minGap 2.5, maxSpeed 55.55
            return (float(vt.get("accel", 2.6)), float(vt.get("decel", 4.5)),
                    float(vt.get("minGap", 2.5)), float(vt.get("maxSpeed", 55.55)))
    raise ConfigError(f"vtypes file '{path}' does not define vType '{CONTROLLED_TYPE}'")
