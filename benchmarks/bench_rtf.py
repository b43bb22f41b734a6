"""Real-time factor: simulated seconds per wall second, by arrival rate (what a service
user asks first).

Each density runs in its own process (libsumo allows one simulation per process): the
shipped roundabout (or ``--net``), the shipped policy driving the controlled vehicles and
the online IIN (observer + shipped LSTM IIN) on every one of them, records kept in memory
as ``charsim run`` keeps them between chunks (``--no-record``: none). The first
``--warmup`` steps fill the network and are not timed; the next ``--steps`` are.

    RTF = simulated time of the timed steps [s] / their wall time [s]

Both the wall-clock RTF (what a user sees on this machine now) and the CPU RTF (simulated
s per CPU s of the simulating process, ``time.process_time``: what one free core gives; a
shared machine's wall time also measures the other tenants) are reported.

RTF > 1: faster than real time (a realtime service session at factor k needs RTF >= k).
A baseline in the same run, raw SUMO with the same demand and SUMO driving everyone, gives
how many raw SUMO steps one full step costs (CPU, the ``x SUMO`` column).

    python benchmarks/bench_rtf.py [--densities 200,400,600,800,1000,1200] [--steps 1000]
        [--warmup 600] [--net FILE] [--no-record] [--jobs 1] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time


def _case(density: float, args: argparse.Namespace, raw: bool, q: mp.Queue) -> None:
    from charsim.config import override, resolve_scenario
    from charsim.pipeline import build_session

    total = args.warmup + args.steps
    cfg = override(resolve_scenario(args.config), **{
        "net": args.net, "sim.steps": total + 1, "sim.seed": args.seed,
        "demand.density": density,
        "control.controller": "sumo" if raw else "policy",
        "inference.enabled": not raw,
    })
    session = build_session(cfg, record=not (raw or args.no_record))
    n_ctrl = n_veh = 0
    with session:
        w = session.world
        if raw:
            w.run_to(args.warmup)
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(args.steps):
                w.run_to(1)
                n_veh += w.vehicle_count()
        else:
            for _ in range(args.warmup):
                session.step()
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(args.steps):
                st = session.step()
                n_ctrl += len(st.observation)
                n_veh += w.vehicle_count()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    sim_s = args.steps * cfg.sim.step_length
    q.put({"density": density, "case": "raw" if raw else "policy+iin", "wall_s": wall,
           "sim_s": sim_s, "rtf": sim_s / wall, "cpu_s": cpu, "cpu_rtf": sim_s / cpu, "mean_vehicles": n_veh / args.steps,
           "mean_controlled": n_ctrl / args.steps})


def run_case(density: float, args: argparse.Namespace, raw: bool) -> dict:
    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()
    p = ctx.Process(target=_case, args=(density, args, raw, q))
    p.start()
    try:
        return q.get(timeout=3600)
    finally:
        p.join(30)
        if p.is_alive():
            p.kill()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--densities", default="200,400,600,800,1000,1200", help="veh/h per entry")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=600)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--net", default=None, help=".net.xml [default: the shipped roundabout]")
    ap.add_argument("--config", default="default",
                    help="scenario (a YAML file or a shipped name) [default: the shipped default "
                         "scenario, as `charsim run`]")
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--jobs", type=int, default=1,
                    help="cases run at once (CPU RTF does not depend on it; wall RTF does)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    rows = []
    print(f"{'density':>8} {'vehicles':>8} {'controlled':>10} {'RTF wall':>8} {'RTF cpu':>8} "
          f"{'raw cpu':>8} {'x SUMO':>7}")
    dens = [float(x) for x in args.densities.split(",")]
    cases = [(d, raw) for d in dens for raw in (False, True)]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max(args.jobs, 1)) as pool:  # each case is its own process
        done = dict(zip(cases, pool.map(lambda c: run_case(c[0], args, c[1]), cases)))
    for d in dens:
        full, raw = done[(d, False)], done[(d, True)]
        row = {**full, "raw_rtf": raw["rtf"], "raw_cpu_rtf": raw["cpu_rtf"],
               "raw_mean_vehicles": raw["mean_vehicles"],
               "cpu_over_raw": raw["cpu_rtf"] / full["cpu_rtf"]}
        rows.append(row)
        print(f"{d:8.0f} {full['mean_vehicles']:8.1f} {full['mean_controlled']:10.1f} "
              f"{full['rtf']:8.2f} {full['cpu_rtf']:8.2f} {raw['cpu_rtf']:8.1f} "
              f"{row['cpu_over_raw']:7.2f}", flush=True)
    print(f"\nRTF: simulated s per wall s over {args.steps} steps after {args.warmup} warm-up "
          f"steps (policy + online IIN{', no records' if args.no_record else ', recorded'}); "
          f"raw: SUMO drives everyone, same demand. Net: {args.net or 'shipped roundabout'}. "
          f"cpu cores {os.cpu_count()}, load {os.getloadavg()[0]:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "args": vars(args), "loadavg": os.getloadavg()}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
