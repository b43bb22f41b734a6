"""World overhead benchmark: full world step vs raw SUMO stepping, libsumo vs TraCI.

Each case runs in its own process (libsumo allows one simulation per process) on the
same scenario and seed: the shipped roundabout at high demand with up to 50
RL-controlled vehicles. Cases:

- ``raw``   : the same demand inserted, SUMO drives everyone, only ``simulationStep()``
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
    from charsim.config import build_config
    from charsim.controllers import make_controller
    from charsim.sim.world import World

    cfg = build_config({
        "sim": {"backend": backend, "steps": warmup + steps + 10, "seed": 1},
        "demand": {"density": 1100, "controlled_share": 1.0, "controlled_count": 50},
        "control": {"controller": "idm", "guard": "full"},
    })
    ctrl = make_controller("idm")
    ctrl.reset(1)
    w = World(cfg, controller_drives=(kind == "world"))
    w.start()
    w.run_to(warmup)
    n_ctrl = 0
    n_veh = 0
    t0 = time.perf_counter()
    if kind == "raw":
        for _ in range(steps):
            w.run_to(1)
            n_veh += w.vehicle_count()
            n_ctrl += sum(1 for a in w.agents.values() if a.present and a.outcome == "running")
    else:
        for _ in range(steps):
            ob = w.observe()
            w.act(ob.ids, ctrl.act(ob))
            w.advance()
            n_veh += w.vehicle_count()
            n_ctrl += len(ob)
    dt = time.perf_counter() - t0
    w.close()
    q.put({"kind": kind, "backend": backend, "steps": steps, "seconds": dt,
           "steps_per_s": steps / dt, "mean_vehicles": n_veh / steps,
           "mean_controlled": n_ctrl / steps})


def run_case(kind: str, backend: str, steps: int, warmup: int) -> dict:
    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()
    p = ctx.Process(target=_case, args=(kind, backend, steps, warmup, q))
    p.start()
    res = q.get(timeout=1800)
    p.join()
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--warmup", type=int, default=600)
    ap.add_argument("--json", type=str, default=None)
    args = ap.parse_args(argv)
    results = [run_case(k, b, args.steps, args.warmup)
               for b in ("libsumo", "traci") for k in ("raw", "world")]
    by = {(r["backend"], r["kind"]): r for r in results}
    ratios = {
        "world_over_raw_libsumo": by[("libsumo", "raw")]["steps_per_s"] / by[("libsumo", "world")]["steps_per_s"],
        "world_over_raw_traci": by[("traci", "raw")]["steps_per_s"] / by[("traci", "world")]["steps_per_s"],
        "traci_over_libsumo_world": by[("libsumo", "world")]["steps_per_s"] / by[("traci", "world")]["steps_per_s"],
        "traci_over_libsumo_raw": by[("libsumo", "raw")]["steps_per_s"] / by[("traci", "raw")]["steps_per_s"],
    }
    print(f"{'backend':8} {'case':6} {'steps/s':>9} {'ms/step':>8} {'vehicles':>9} {'controlled':>10}")
    for r in results:
        print(f"{r['backend']:8} {r['kind']:6} {r['steps_per_s']:9.1f} {1000 / r['steps_per_s']:8.3f} "
              f"{r['mean_vehicles']:9.1f} {r['mean_controlled']:10.1f}")
    print()
    for k, v in ratios.items():
        print(f"{k:28} {v:6.2f}x")
    goal = ratios["world_over_raw_libsumo"] <= 3.0
    print(f"\ngoal world/raw (libsumo) <= 3x: {'met' if goal else 'NOT met'}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"results": results, "ratios": ratios, "goal_met": goal}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
