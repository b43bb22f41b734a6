"""World overhead benchmark: full world step vs raw SUMO stepping, libsumo vs TraCI.

Each case runs in its own process (libsumo allows one simulation per process) on the
same scenario and seed: the shipped roundabout at high demand with up to 50
RL-controlled vehicles. Cases:

- ``raw``   : the same demand inserted, SUMO drives everyone, only ``simulationStep()``
- ``world5``: the same with one decision every 0.5 s (action held over 5 steps)
- ``world`` : observe every controlled vehicle + apply its action (IDM on the
              observation, capped by SUMO's safe speed so nobody crashes) + rewards, every step

Prints a table and writes JSON (``--json FILE``). The goal of the core issue: world
overhead <= 3x raw SUMO (ratio of seconds per step, libsumo).

    python benchmarks/bench_world.py [--steps 1500] [--warmup 600] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time


def _case(kind: str, backend: str, steps: int, warmup: int, q: mp.Queue) -> None:
    # kind: raw | world (decide every 0.1 s step) | world5 (decide every 0.5 s, action held)
    from charsim.config import build_config
    from charsim.controllers import IdmController
    from charsim.sim.world import World

    cfg = build_config({
        "sim": {"backend": backend, "steps": warmup + steps + 10, "seed": 1},
        "demand": {"density": 1100, "controlled_share": 1.0, "controlled_count": 50},
        "control": {"controller": "idm", "guard": "full",
                    "decision_interval": 0.5 if kind == "world5" else None},
    })
    # IDM with the charsim_rl vType's headway (tau = 1 s), so the controlled traffic flows
    # about like the SUMO-driven traffic of the raw case (same vehicle counts to compare).
    ctrl = IdmController(T=1.0, s0=2.5)
    ctrl.reset(1)
    w = World(cfg, controller_drives=(kind != "raw"))
    w.start()
    w.run_to(warmup)
    # time spent inside SUMO's own step, to split each case into SUMO and world overhead
    sumo_s = [0.0]
    api = w.api
    inner = api.simulationStep

    def timed_step(*a: object) -> None:
        t = time.perf_counter()
        inner(*a)
        sumo_s[0] += time.perf_counter() - t

    if backend == "libsumo":
        import libsumo

        libsumo.simulationStep = timed_step
    else:
        api.simulationStep = timed_step
    n_ctrl = 0
    n_veh = 0
    t0 = time.perf_counter()
    if kind == "raw":
        for _ in range(steps):
            w.run_to(1)
            n_veh += w.vehicle_count()
            n_ctrl += len(w._active)  # noqa: SLF001 - the world's live controlled vehicles
    else:
        for _ in range(steps // w.repeat):
            ob = w.observe()
            w.act(ob.ids, ctrl.act(ob))
            w.advance()
            n_veh += w.vehicle_count() * w.repeat
            n_ctrl += len(ob) * w.repeat
    dt = time.perf_counter() - t0
    w.close()
    q.put({"kind": kind, "backend": backend, "steps": steps, "seconds": dt, "sumo_seconds": sumo_s[0],
           "steps_per_s": steps / dt, "mean_vehicles": n_veh / steps,
           "mean_controlled": n_ctrl / steps})


def run_case(kind: str, backend: str, steps: int, warmup: int, repeat: int = 1) -> dict:
    """Best of ``repeat`` runs, each in a fresh process (same seed, same trajectory)."""
    ctx = mp.get_context("spawn")
    best = None
    for _ in range(repeat):
        q: mp.Queue = ctx.Queue()
        p = ctx.Process(target=_case, args=(kind, backend, steps, warmup, q))
        p.start()
        res = q.get(timeout=1800)
        p.join()
        if best is None or res["seconds"] < best["seconds"]:
            best = res
    assert best is not None
    best["repeat"] = repeat
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--warmup", type=int, default=600)
    ap.add_argument("--repeat", type=int, default=3, help="best of N runs per case (libsumo)")
    ap.add_argument("--json", type=str, default=None)
    args = ap.parse_args(argv)
    results = [run_case(k, b, args.steps, args.warmup, args.repeat if b == "libsumo" else 1)
               for b in ("libsumo", "traci") for k in ("raw", "world", "world5")]
    by = {(r["backend"], r["kind"]): r for r in results}
    ratios = {
        "world_over_raw_libsumo": by[("libsumo", "raw")]["steps_per_s"] / by[("libsumo", "world")]["steps_per_s"],
        "world5_over_raw_libsumo": by[("libsumo", "raw")]["steps_per_s"] / by[("libsumo", "world5")]["steps_per_s"],
        "world_over_raw_traci": by[("traci", "raw")]["steps_per_s"] / by[("traci", "world")]["steps_per_s"],
        "traci_over_libsumo_world": by[("libsumo", "world")]["steps_per_s"] / by[("traci", "world")]["steps_per_s"],
        "traci_over_libsumo_raw": by[("libsumo", "raw")]["steps_per_s"] / by[("traci", "raw")]["steps_per_s"],
    }
    for r in results:
        r["total_over_sumo_step"] = r["seconds"] / r["sumo_seconds"]
        ratios[f"{r['kind']}_total_over_own_sumo_step_{r['backend']}"] = r["total_over_sumo_step"]
    print(f"{'backend':8} {'case':7} {'steps/s':>9} {'ms/step':>8} {'SUMO ms':>8} {'total/SUMO':>10} "
          f"{'vehicles':>9} {'controlled':>10}")
    for r in results:
        print(f"{r['backend']:8} {r['kind']:7} {r['steps_per_s']:9.1f} {1000 / r['steps_per_s']:8.3f} "
              f"{1000 * r['sumo_seconds'] / r['steps']:8.3f} {r['total_over_sumo_step']:10.2f} "
              f"{r['mean_vehicles']:9.1f} {r['mean_controlled']:10.1f}")
    print()
    for k, v in ratios.items():
        print(f"{k:28} {v:6.2f}x")
    goal = ratios["world_over_raw_libsumo"] <= 3.0
    in_run = ratios["world_total_over_own_sumo_step_libsumo"] <= 3.0
    print(f"\ngoal world/raw (libsumo) <= 3x: {'met' if goal else 'NOT met'} (separate raw run); "
          f"{'met' if in_run else 'NOT met'} (world step / its own SUMO step, same traffic)")
    # issue 24: the world step within 2x its own SUMO step at 0.1 s decisions, 1.3x at 0.5 s
    goals = {"world<=2x_own_sumo_step_libsumo": ratios["world_total_over_own_sumo_step_libsumo"] <= 2.0,
             "world5<=1.3x_own_sumo_step_libsumo": ratios["world5_total_over_own_sumo_step_libsumo"] <= 1.3}
    for name, ok in goals.items():
        print(f"goal {name}: {'met' if ok else 'NOT met'}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"results": results, "ratios": ratios, "goal_met": goal,
                       "goal_met_same_traffic": in_run, "goals": goals}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
