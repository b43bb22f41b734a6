"""The world: demand, control, observation, rewards, collisions/teleports, determinism."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from charsim import spaces
from charsim.controllers import CONTROLLERS, IdmController
from charsim.errors import SimulationError
from charsim.session import Session
from charsim.types import CharacterParams, Observation
from tests.conftest import make_cfg


def _drive(world, actions_fn, n):  # noqa: ANN001, ANN202
    out = []
    for _ in range(n):
        ob = world.observe()
        if len(ob):
            world.act(ob.ids, actions_fn(ob))
        out.append((ob, world.advance()))
    return out


def test_observations_have_documented_layout_and_bounds(world_factory) -> None:
    w = world_factory(make_cfg(sim={"steps": 2000, "seed": 2}, demand={"density": 700, "controlled_share": 0.5}))
    seen = 0
    for ob, _ in _drive(w, lambda ob: np.zeros((len(ob), 2)), 500):
        assert ob.obs.shape == (len(ob), spaces.OBS_DIM) == (len(ob), len(spaces.OBS_NAMES))
        assert ob.obs.dtype == np.float32
        assert np.isfinite(ob.obs).all()
        assert (ob.obs >= spaces.OBS_LOW).all() and (ob.obs <= spaces.OBS_HIGH).all()
        seen += len(ob)
    assert seen > 1000
    assert spaces.OBS_DIM == 20


def test_observation_features_mean_what_they_say(world_factory) -> None:
    w = world_factory(make_cfg(sim={"steps": 3000, "seed": 5}, demand={"density": 500, "controlled_share": 1.0},
                               control={"controller": "sumo"}), drives=False)
    rows = []
    for ob, _ in _drive(w, lambda ob: np.zeros((len(ob), 2)), 900):
        for i in range(len(ob)):
            rows.append(np.concatenate([ob.obs[i], [ob.raw["speed"][i], ob.raw["in_ring"][i],
                                                    ob.raw["gap_leader"][i]]]))
    a = np.array(rows)
    speed_feat, in_ring, dist_exit, dist_entry = a[:, 0], a[:, 6], a[:, 4], a[:, 5]
    np.testing.assert_allclose(speed_feat * spaces.V_REF, a[:, -3], rtol=1e-5, atol=1e-4)
    # inside the ring there is no distance left to the ring, outside there is
    assert np.all(dist_entry[in_ring == 1] == 0)
    assert np.mean(dist_entry[in_ring == 0] > 0) > 0.5
    assert in_ring.mean() > 0.05
    # the exit lies ahead of the entry on every route
    assert np.all(dist_exit >= dist_entry - 1e-6)
    # the leader gap feature is the bumper-to-bumper gap / 100 m where a leader exists
    has = ~np.isnan(a[:, -1])
    np.testing.assert_allclose(a[has, 8], np.clip(a[has, -1] / spaces.GAP_RANGE, 0, 1), atol=1e-5)
    assert np.all(a[~has, 8] == 1.0)


def test_same_seed_same_trajectories_other_seed_differs() -> None:
    def frame(seed: int) -> pd.DataFrame:
        cfg = make_cfg(sim={"steps": 400, "seed": seed}, demand={"density": 600, "controlled_share": 0.5},
                       control={"controller": "random"})
        with Session(cfg) as s:
            s.run()
            return s.steps_frame()

    a, b, c = frame(11), frame(11), frame(12)
    assert len(a) > 200
    pd.testing.assert_frame_equal(a, b)
    assert not a.equals(c)


def test_libsumo_and_traci_give_identical_trajectories() -> None:
    def frame(backend: str) -> pd.DataFrame:
        cfg = make_cfg(sim={"steps": 300, "seed": 4, "backend": backend},
                       demand={"density": 600, "controlled_share": 0.5}, control={"controller": "random"})
        with Session(cfg) as s:
            s.run()
            return s.steps_frame()

    a, b = frame("libsumo"), frame("traci")
    assert len(a) > 100
    pd.testing.assert_frame_equal(a, b)


def test_the_action_is_what_happens(world_factory) -> None:
    """guard=none: a commanded deceleration is realised exactly, step after step."""
    w = world_factory(make_cfg(sim={"steps": 1000}, demand={"density": 0}))
    vid = w.insert(next(iter(w.routes)), controlled=True)
    w.run_to(1)
    ob = w.observe()
    assert ob.ids == [vid]
    v0 = ob.raw["speed"][0]
    assert v0 > 5
    decel = w._decel_max  # noqa: SLF001
    speeds = []
    for _ in range(10):
        w.act([vid], np.array([[-0.25, 0.0]]))
        tr = w.advance()
        speeds.append(w.observe().raw["speed"][0])
        np.testing.assert_allclose(tr.actions, [[-0.25, 0.0]])
    expected = v0 - 0.25 * decel * 0.1 * np.arange(1, 11)
    np.testing.assert_allclose(speeds, expected, atol=1e-6)


def test_lane_change_intent_changes_lane_and_costs_comfort(world_factory) -> None:
    w = world_factory(make_cfg(sim={"steps": 1000}, demand={"density": 0}))
    route = next(r for r in w.routes if r.startswith("r0_in_0"))
    vid = w.insert(route, controlled=True)
    w.run_to(1)
    ob = w.observe()
    lane0 = int(ob.raw["lane"][0])
    intent = 1.0 if lane0 == 0 else -1.0
    changes = []
    comfort = []
    for _ in range(5):
        ob = w.observe()
        w.act(ob.ids, np.array([[0.0, intent]]))
        tr = w.advance()
        changes.append(int(tr.lane_change[0]))
        comfort.append(tr.components[0, 2])
    assert changes.count(int(intent)) == 1
    k = changes.index(int(intent))
    assert comfort[k] <= -w.cfg.reward.lane_change_cost + 1e-9
    assert int(w.observe().raw["lane"][0]) == lane0 + int(intent)


def test_collisions_are_recorded_per_vehicle_and_penalised() -> None:
    cfg = make_cfg(sim={"steps": 1500, "seed": 1}, demand={"density": 900, "controlled_share": 0.5},
                   control={"controller": "keep", "guard": "none"})
    failed_rewards = []
    with Session(cfg) as s:
        for st in s.steps():
            tr = st.transition
            for i, o in enumerate(tr.outcome):
                if o == "collision":
                    failed_rewards.append(tr.fixed[i])
        summary = s.summary()
        vehicles = s.vehicles_frame()
    assert summary["collisions_controlled"] > 0
    assert summary["collisions"] >= summary["collisions_controlled"]
    coll = vehicles[vehicles.outcome == "collision"]
    assert len(coll) == summary["collisions"]
    assert coll.controlled.sum() == summary["collisions_controlled"]
    assert len(failed_rewards) == summary["collisions_controlled"]
    assert np.allclose(failed_rewards, -cfg.reward.collision_penalty)


class _Brake:
    name = "brake"
    drives = True

    def reset(self, seed: int) -> None:
        pass

    def act(self, ob: Observation) -> np.ndarray:
        return np.tile([-1.0, 0.0], (len(ob), 1))


def test_teleports_are_recorded_not_dropped() -> None:
    cfg = make_cfg(sim={"steps": 600, "seed": 3, "time_to_teleport": 3.0},
                   demand={"density": 600, "controlled_share": 0.3})
    with Session(cfg, controller=_Brake()) as s:
        s.run()
        summary = s.summary()
        vehicles = s.vehicles_frame()
        steps = s.steps_frame()
    assert summary["teleports_controlled"] > 0
    tele = vehicles[vehicles.outcome == "teleport"]
    assert tele.controlled.sum() == summary["teleports_controlled"]
    assert steps.teleport.sum() == summary["teleports_controlled"]


def test_characters_assigned_in_box_and_reward_uses_truncated_mean(world_factory) -> None:
    w = world_factory(make_cfg(sim={"steps": 2000, "seed": 7}, demand={"density": 800, "controlled_share": 1.0}))
    _drive(w, lambda ob: np.zeros((len(ob), 2)), 300)
    assert len(w.agents) > 10
    for vid, agent in w.agents.items():
        p = w.character_of(vid)
        assert np.all((p.mu >= 0) & (p.mu <= 1)) and np.all((p.sigma >= 0) & (p.sigma <= 0.2))
        np.testing.assert_allclose(agent.weights, w.space.expected_character(p.mu, p.sigma))


def test_given_character_is_used(world_factory) -> None:
    w = world_factory(make_cfg(sim={"steps": 100}, demand={"density": 0}))
    ch = CharacterParams(np.array([0.9, 0.1, 0.5]), np.array([0.0, 0.05, 0.1]))
    vid = w.insert(controlled=True, character=ch)
    w.run_to(1)
    ob = w.observe()
    np.testing.assert_allclose(ob.policy_character[0], np.r_[ch.mu, ch.sigma], rtol=1e-6)


def test_sampled_mode_redraws_momentary_character(world_factory) -> None:
    w = world_factory(make_cfg(sim={"steps": 2000}, demand={"density": 0},
                               character={"mode": "sampled", "resample_s": 1.0, "sigma_low": 0.1}))
    vid = w.insert(controlled=True)
    draws = []
    for _ in range(60):
        w.run_to(1)
        ob = w.observe()
        if ob.ids:
            draws.append(tuple(ob.policy_character[0]))
    distinct = {d[:3] for d in draws}
    assert 4 <= len(distinct) <= 8  # ~one draw per second over ~6 s
    assert all(d[3:] == (0.0, 0.0, 0.0) for d in draws)  # the policy sees (c_t, 0)
    assert all(0 <= x <= 1 for d in distinct for x in d)


def test_demand_matches_density(world_factory) -> None:
    cfg = make_cfg(sim={"steps": 6000, "seed": 9}, demand={"density": 300, "controlled_share": 0.0})
    w = world_factory(cfg, drives=False)
    w.run_to(6000)
    expected = 300 * 4 * 600 / 3600  # veh/h per entry * entries * seconds
    assert abs(w.counts.inserted + w.finalize().pending - expected) < 4 * np.sqrt(expected)


def test_zero_density_inserts_nothing(world_factory) -> None:
    w = world_factory(make_cfg(sim={"steps": 500}, demand={"density": 0}))
    w.run_to(500)
    assert w.counts.inserted == 0


def test_step_length_is_respected(world_factory) -> None:
    w = world_factory(make_cfg(sim={"steps": 100, "step_length": 0.25}, demand={"density": 100}))
    w.run_to(40)
    assert w.time == pytest.approx(10.0)


def test_decision_interval_repeats_actions(world_factory) -> None:
    w = world_factory(make_cfg(sim={"steps": 1000, "step_length": 0.1}, demand={"density": 0},
                               control={"decision_interval": 0.5}))
    vid = w.insert(controlled=True)
    w.run_to(1)
    t0 = w.time
    w.act([vid], np.array([[-0.2, 0.0]]))
    w.advance()
    assert w.time == pytest.approx(t0 + 0.5)


def test_second_libsumo_world_in_one_process_is_refused(world_factory) -> None:
    world_factory(make_cfg())
    from charsim.sim.world import World

    with pytest.raises(SimulationError, match="one per process"):
        World(make_cfg()).start()


def test_user_network_with_three_arms(tmp_path) -> None:
    from charsim.network import RoundaboutSpec, build_roundabout

    net = build_roundabout(RoundaboutSpec(arms=3, ring_lanes=1, radius=25, arm_lanes=1), tmp_path / "r3.net.xml")
    cfg = make_cfg(net=str(net), sim={"steps": 1200, "seed": 1}, demand={"density": 500, "controlled_share": 0.5})
    with Session(cfg) as s:
        s.run()
        df = s.steps_frame()
        summary = s.summary()
    assert len(s.world.entries) == 3
    assert summary["arrived_controlled"] > 0
    assert df.lane.max() == 0  # single-lane everywhere
    assert df.in_ring.max() == 1


def test_network_without_roundabout_still_drives(tmp_path) -> None:
    import subprocess

    from charsim.sumo_paths import sumo_binary

    net = tmp_path / "grid.net.xml"
    subprocess.run([sumo_binary("netgenerate"), "--grid", "--grid.number", "3", "--grid.length", "100",
                    "--grid.attach-length", "80", "--no-turnarounds", "true", "-o", str(net)], check=True, capture_output=True)
    cfg = make_cfg(net=str(net), sim={"steps": 600, "seed": 2}, demand={"density": 300, "controlled_share": 0.5})
    with Session(cfg) as s:
        s.run()
        df = s.steps_frame()
    assert len(df) > 50
    assert df.in_ring.max() == 0
    assert (df.obs_5 == 0).all()  # no ring: no distance to it


def test_every_controller_is_registered() -> None:
    assert set(CONTROLLERS.names()) >= {"sumo", "keep", "random", "idm"}


@pytest.mark.slow
def test_junction_guard_prevents_merge_collisions_that_free_control_causes() -> None:
    """IDM sees only its own lane: at the ring entry it hits ring traffic unless guarded."""
    from charsim.controllers import IdmController

    def run(guard: str) -> dict:
        cfg = make_cfg(sim={"steps": 3000, "seed": 1}, demand={"density": 500, "controlled_share": 0.6},
                       control={"guard": guard})
        with Session(cfg, controller=IdmController(T=1.2, s0=2.5)) as s:
            return s.run()

    free, guarded = run("none"), run("junction")
    assert free["collisions_controlled"] >= 5
    assert guarded["collisions_controlled"] == 0
    assert guarded["arrived_controlled"] > free["arrived_controlled"]


@pytest.mark.parametrize("backend", ["libsumo", "traci", "libsumo_subscriptions",
                                     "traci_batched_reads"])
def test_bulk_observations_equal_the_reference(backend: str) -> None:
    """The observation as the world reads it (libsumo: direct calls, or with
    ``World.libsumo_subscriptions`` the subscriptions; traci: subscriptions and batched
    reads, or with ``World.traci_subscriptions`` off, as in a co-simulation, every value in
    one batched message; and the lane facts kept from the last step) equals, bit for bit, the observation
    of every value read by a single call and derived afresh in the same state, at every
    step of a fixed run;
    and the run is the one the per-vehicle loop of 5df726c observed
    (tests/data/make_observation_reference.py): the same vehicles at the same steps, the
    values within 1e-4 (SUMO's floating-point results differ by CPU: ~1e-6 between the
    machine that made the file and an AMD EPYC without AVX-512)."""
    from pathlib import Path

    from tests.data.make_observation_reference import reference_run

    compared = [0]

    def single_calls(w: object, ob: object) -> None:
        # no subscription results: every value comes by a single call (the fallback); and
        # no lane facts kept from the last step: everything derived afresh
        for agent in w._active.values():  # noqa: SLF001
            agent.lane_key = ""
        again = w._observation.build(w.api, w._fast_vehicle(), w._active, {})  # noqa: SLF001
        assert again.ids == ob.ids
        np.testing.assert_array_equal(again.obs, ob.obs)
        for key, v in ob.raw.items():
            np.testing.assert_array_equal(again.raw[key], v, err_msg=key)
        compared[0] += len(ob)

    from charsim.sim.world import World

    ref = np.load(Path(__file__).parent / "data" / "observations_d800.npz")
    World.libsumo_subscriptions = backend == "libsumo_subscriptions"
    World.traci_subscriptions = backend != "traci_batched_reads"
    seen: list[bool] = []

    def each_step(w: object, ob: object) -> None:
        seen.append(w._batched_reads and not w._observation.subscriptions)  # noqa: SLF001
        if backend == "traci_batched_reads":
            assert not w.api.vehicle.getAllSubscriptionResults()  # nothing subscribed
        single_calls(w, ob)

    try:
        got = reference_run(backend.split("_")[0], each_step=each_step)
    finally:
        World.libsumo_subscriptions = False
        World.traci_subscriptions = True
    assert seen and all(seen) == (backend == "traci_batched_reads")
    assert compared[0] == len(got["ids"])
    # the pose (raw_x, raw_y, raw_angle, recorded in tracks.parquet) came after the reference
    assert set(ref.files) <= set(got) and set(got) - set(ref.files) == {"raw_x", "raw_y", "raw_angle"}
    assert len(ref["ids"]) > 3000  # ~13 controlled vehicles over 300 steps
    np.testing.assert_array_equal(got["ids"], ref["ids"])
    np.testing.assert_array_equal(got["step"], ref["step"])
    for key in ref.files:
        if key not in ("ids", "step"):
            np.testing.assert_allclose(got[key], ref[key], rtol=0, atol=1e-4, err_msg=key)


@pytest.mark.parametrize("backend", ["libsumo", "traci"])
def test_the_snapshot_from_the_observation_equals_single_calls(backend: str) -> None:
    """After a step the snapshot takes the observed vehicles' pose, speed and lane from the
    step's observation (or subscriptions); the same as reading each by single calls."""
    from charsim.sim.world import World

    cfg = make_cfg(sim={"steps": 400, "seed": 4, "backend": backend},
                   demand={"density": 900, "controlled_share": 0.5},
                   control={"controller": "idm", "guard": "full"})
    ctrl = IdmController(T=1.0, s0=2.5)
    ctrl.reset(4)
    compared = 0
    w = World(cfg)
    w.watch("all")
    with w.start():
        w.run_to(100)
        for k in range(200):
            ob = w.observe()
            w.act(ob.ids, ctrl.act(ob))
            w.advance()
            if k % 20:
                continue
            snap = w.snapshot()
            caches = w._obs_cache, w._watched_cache, w._subs  # noqa: SLF001
            w._obs_cache = w._watched_cache = None  # noqa: SLF001
            w._subs = {}  # noqa: SLF001
            try:
                single = w.snapshot()
            finally:
                w._obs_cache, w._watched_cache, w._subs = caches  # noqa: SLF001
            assert snap == single
            compared += sum(kind != "background" for kind in snap.kind)
    assert compared > 100


def test_subscribed_variable_ids_are_traci_constants() -> None:
    import traci.constants as tc

    from charsim.sim import observation as o

    assert (o._SPEED, o._ACC, o._ROAD, o._LANE, o._POS, o._RIDX, o._LEADER, o._FOLLOWER) == (
        tc.VAR_SPEED, tc.VAR_ACCELERATION, tc.VAR_ROAD_ID, tc.VAR_LANE_ID, tc.VAR_LANEPOSITION,
        tc.VAR_ROUTE_INDEX, tc.VAR_LEADER, tc.VAR_FOLLOWER)
    assert (o._XY, o._ANGLE, o._NEIGHBORS) == (tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_NEIGHBORS)
    from charsim.sim import world as wm

    assert wm._EVENT_VARS == (tc.VAR_TIME, tc.VAR_DEPARTED_VEHICLES_IDS, tc.VAR_COLLISIONS,
                              tc.VAR_TELEPORT_STARTING_VEHICLES_IDS, tc.VAR_ARRIVED_VEHICLES_IDS)
    assert wm._MIN_EXPECTED_VAR == tc.VAR_MIN_EXPECTED_VEHICLES


def test_a_traci_batch_answers_as_the_single_calls(world_factory) -> None:
    """One message of many commands: the values of the single calls, in order; a refused
    command raises SUMO's error after the rest were carried out."""
    import traci.constants as tc

    from charsim.sim.batch import TraciBatch

    w = world_factory(make_cfg(sim={"backend": "traci", "steps": 400, "seed": 3},
                               demand={"density": 1200, "controlled_share": 0.5}))
    w.run_to(350)
    api = w.api
    ids = list(api.vehicle.getIDList())
    assert len(ids) > 15
    single = [api.vehicle.getNeighbors(v, m) for v in ids for m in range(4)]
    single += [api.vehicle.getSpeed(v) for v in ids]
    sim = api.simulation
    single += [sim.getTime(), sim.getDepartedIDList(), sim.getCollisions()]
    batch = TraciBatch(api)
    for v in ids:
        for m in range(4):
            batch.get(api.vehicle, tc.VAR_NEIGHBORS, v, "B", m)
    for v in ids:
        batch.get(api.vehicle, tc.VAR_SPEED, v)
    for var in (tc.VAR_TIME, tc.VAR_DEPARTED_VEHICLES_IDS, tc.VAR_COLLISIONS):
        batch.get(api.simulation, var)
    assert len(batch) == len(single)
    assert batch.send() == single
    assert sum(1 for n in single[:4 * len(ids)] if n) > 10  # neighbours were found
    assert len(batch) == 0 and batch.send() == []
    batch.get(api.vehicle, tc.VAR_SPEED, "nobody")
    batch.set(api.vehicle, tc.VAR_MAXSPEED, ids[0], "d", 3.25)
    with pytest.raises(w._sumo_errors, match="'nobody' is not known") as refused:  # noqa: SLF001
        batch.send()
    # the class a single call raises (libsumo's import replaces traci.exceptions' name)
    with pytest.raises(type(refused.value)):
        api.vehicle.getSpeed("nobody")
    assert api.vehicle.getMaxSpeed(ids[0]) == 3.25  # the command after the refused one ran
    assert api.vehicle.getSpeed(ids[1]) == single[4 * len(ids) + 1]  # the connection is intact


def test_traci_batches_change_nothing_but_the_round_trips() -> None:
    """The traci world with its per-step commands batched gives the run of single calls."""
    from charsim.sim.world import World

    def frame() -> pd.DataFrame:
        cfg = make_cfg(sim={"steps": 300, "seed": 6, "backend": "traci"},
                       demand={"density": 900, "controlled_share": 0.5},
                       control={"controller": "random", "guard": "junction"})
        with Session(cfg) as s:
            s.run()
            return s.steps_frame()

    batched = frame()
    World.traci_batches = False
    try:
        single = frame()
    finally:
        World.traci_batches = True
    assert len(batched) > 500
    pd.testing.assert_frame_equal(batched, single)


def test_ring_features_refer_to_the_current_or_next_roundabout() -> None:
    from charsim.sim.observation import ring_spans

    # in, ring A (2 edges), link, ring B (1 edge), out; each edge 10 m
    edges = ("in", "a1", "a2", "link", "b1", "out")
    ring_of = {"a1": 0, "a2": 0, "b1": 1}
    starts = [0.0, 10.0, 20.0, 30.0, 40.0, 50.0]
    entry, exit_ = ring_spans(edges, ring_of, starts, 60.0)
    assert entry == (10.0, 10.0, 10.0, 40.0, 40.0, 40.0)  # A until it is left, then B
    assert exit_ == (30.0, 30.0, 30.0, 50.0, 50.0, 50.0)
    # one roundabout: its first..last edge on the route, as before towns
    assert ring_spans(("in", "a1", "out"), {"a1": 0}, [0.0, 5.0, 9.0], 12.0) == (
        (5.0, 5.0, 5.0), (9.0, 9.0, 9.0))
    # a route ending on a ring exits at the route's end; no roundabout: (0, length)
    assert ring_spans(("in", "a1"), {"a1": 0}, [0.0, 5.0], 7.0)[1] == (7.0, 7.0)
    assert ring_spans(("x", "y"), {}, [0.0, 4.0], 8.0) == ((0.0, 0.0), (8.0, 8.0))


def test_a_town_route_meets_each_roundabout_in_turn(tmp_path, world_factory) -> None:  # noqa: ANN001
    from charsim.network import RoundaboutSpec, build_roundabout

    net = build_roundabout(RoundaboutSpec(arm_length=80.0), tmp_path / "town.net.xml", grid=(1, 2))
    w = world_factory(make_cfg(net=str(net), sim={"steps": 3000, "seed": 1},
                               demand={"density": 0}, control={"controller": "sumo"}), drives=False)
    rid = next(r for r in w.routes if r.split("_", 1)[1].startswith("in0x0_2_out0x1_0"))
    vid = w.insert(rid, controlled=True)
    rows = []
    while True:
        ob = w.observe()
        if vid in ob.ids:
            i = ob.ids.index(vid)
            rows.append((ob.obs[i, 5] * spaces.D_REF, ob.obs[i, 4] * spaces.D_REF, ob.obs[i, 6]))
        tr = w.advance()
        if vid in tr.ids and tr.done[tr.ids.index(vid)]:
            break
        assert w.step_count < 3000
    entry, exit_, ring = (np.array(c) for c in zip(*rows))
    # in_ring switches on twice (one ring, the link road, the other ring)
    assert int(np.sum(np.diff(ring) > 0)) == 2
    first_out = int(np.argmax(np.diff(ring) < 0)) + 1
    link = slice(first_out, first_out + int(np.argmax(ring[first_out:] > 0)))
    # on the link road (past the first ring's exit junction) the distance to the next ring
    # entry counts down again from ~2 x arm length
    on_link = entry[link][entry[link] > 0]
    assert on_link[0] > 100.0 and np.all(np.diff(on_link) <= 1e-6) and len(on_link) > 20
    assert np.all(entry[ring > 0] == 0.0)
    assert exit_[link].max() > entry[link].max()  # and its exit lies beyond its entry


def test_a_session_runs_on_one_numeric_thread_and_restores_them() -> None:
    import threadpoolctl
    import torch

    def blas() -> set[int]:
        return {p["num_threads"] for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"}

    torch.set_num_threads(2)
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        seen: list[tuple[int, set[int]]] = []
        cfg = make_cfg(sim={"steps": 20, "seed": 1}, demand={"density": 300},
                       control={"controller": "random"})
        with Session(cfg) as s:
            s.add_hook(lambda sess, st: seen.append((torch.get_num_threads(), blas())))
            s.run()
        assert seen and all(t == 1 and b == {1} for t, b in seen)
        assert torch.get_num_threads() == 2 and blas() == {2}
        with Session(cfg, threads=None) as s:  # None leaves them alone
            s.add_hook(lambda sess, st: seen.append((torch.get_num_threads(), blas())))
            s.step()
        assert seen[-1] == (2, {2})


@pytest.mark.parametrize("first", ["traci", "libsumo"])
def test_sumo_errors_cover_traci_whichever_module_was_imported_first(first: str) -> None:
    """libsumo's import replaces traci.exceptions.TraCIException; a traci connection raises
    the class its module held when it was imported. The errors the world catches hold both."""
    import subprocess
    import sys

    code = (f"import {first}, traci, libsumo, traci.connection as c\n"
            "from charsim.sim.backend import exception_types\n"
            "t = exception_types()\n"
            "assert c.TraCIException in t and libsumo.TraCIException in t, t\n"
            "assert c.FatalTraCIError in t\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def test_actions_beyond_the_action_space_are_clipped_and_recorded_so() -> None:
    """[-1, 1]^2 is the action space: an action of 50 would command ~130 m/s^2 (it drove
    27 m/s on a 13.9 m/s road); it acts, and is recorded, as 1."""

    class Wild:
        name, drives = "wild", True

        def reset(self, seed: int) -> None:
            pass

        def act(self, ob: Observation) -> np.ndarray:
            return np.tile(np.array([50.0, -7.0], np.float32), (len(ob), 1))

    cfg = make_cfg(sim={"steps": 300}, demand={"density": 600, "controlled_share": 1.0},
                   control={"guard": "none"})
    with Session(cfg, controller=Wild()) as s:
        for _ in s.steps():
            pass
        steps = s.steps_frame()
        vmax = s.world._vmax  # noqa: SLF001
    assert len(steps) > 100
    assert steps["act_0"].max() == 1.0 and steps["act_1"].min() == -1.0
    assert steps["speed"].max() <= vmax + 1e-6


def test_a_closed_session_says_so_and_build_session_takes_a_dict() -> None:
    from charsim.pipeline import build_session

    s = build_session({"sim": {"steps": 20}, "inference": {"enabled": False}})
    assert s.cfg.sim.steps == 20
    with s:
        for _ in s.steps():
            pass
    for again in (s.step, s.start):
        with pytest.raises(SimulationError, match="this session is closed"):
            again()
    from charsim.errors import ConfigError

    with pytest.raises(ConfigError, match="sim.stepz"):
        build_session({"sim": {"stepz": 20}})


def test_a_controllers_mistakes_are_named() -> None:
    from charsim.errors import ConfigError

    class Needy:
        name, drives = "test-needy", True

        def __init__(self, gain: float) -> None:
            self.gain = gain

    class Flat(IdmController):
        name = "test-flat"

        def act(self, ob: Observation) -> np.ndarray:
            return np.zeros(3 * len(ob), dtype=np.float32)

    CONTROLLERS.register("test-needy", Needy)
    try:
        with pytest.raises(ConfigError, match=r"controller 'test-needy' cannot be made from its "
                                              r"name: .*gain.*must take no arguments"):
            Session(make_cfg(control={"controller": "test-needy"}))
    finally:
        CONTROLLERS._items.pop("test-needy")  # noqa: SLF001
    with Session(make_cfg(sim={"steps": 200}, demand={"controlled_share": 1.0}),
                 controller=Flat()) as s:
        assert s.cfg.control.controller == "test-flat"  # config.yaml names what drove it
        with pytest.raises(ValueError, match=r"controller 'test-flat': act\(\) returned shape "
                                             r"\(\d+,\) for \d+ vehicles; need \(\d+, 2\)"):
            s.run()


def test_a_session_dropped_unclosed_stops_its_sumo_when_collected() -> None:
    import gc
    import os

    from charsim.pipeline import build_session
    from tests.procs import sumo_children

    cfg = {"sim": {"steps": 1000}, "inference": {"enabled": False}}
    s = build_session(cfg)
    s.step()
    del s  # libsumo: the next session may start; no "one per process" error
    s = build_session(cfg)
    s.step()
    s.close()
    s = build_session({**cfg, "sim": {"steps": 1000, "backend": "traci"}})
    s.step()
    assert len(sumo_children(os.getpid())) == 1
    del s
    gc.collect()
    assert sumo_children(os.getpid()) == []


def test_the_wall_time_counts_the_whole_step_hooks_too() -> None:
    import time

    from charsim.pipeline import build_session

    with build_session({"sim": {"steps": 20}, "inference": {"enabled": False}}) as s:
        s.add_hook(lambda session, step: time.sleep(0.02), "slow")
        s.run()
        assert s.summary()["wall_time_s"] >= 20 * 0.02
