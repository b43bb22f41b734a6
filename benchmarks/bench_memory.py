"""Memory over a long run: resident memory after warm-up vs at the end (flat = ratio ~1).

One simulated hour by default (36,000 steps of 0.1 s) of the shipped default scenario
(``--config`` another) with continuous arrivals (``--density`` veh/h per entry; at 600
the roundabout flows, from about 800 vehicles queue to enter and the queue grows, which
the report says), the shipped policy and, unless
``--no-inference``, the online IIN; the records stream to a temporary run directory in
chunks (``Session.record_to``), as ``charsim run`` does, or nothing is recorded
(``--no-record``, as ``charsim run --no-record``). Resident memory (RSS, /proc) is sampled
every ``--every`` steps after a garbage collection (``--trim``: and after glibc's
``malloc_trim``, so that it counts live memory, not the free memory the C heap keeps
from fragmentation); the warm-up is the first
``--warmup`` share of the steps (the network fills, caches and the IIN's slots grow).

Reported: RSS at the end of the warm-up, the peak after it and at the end [MiB], and the
most the process held in the run and with the save of its run directory after it (the
parts merged a part at a time, the plot reading its vehicles' rows only); the ratio
end / warm-up (the goal: <= 1.10, i.e. flat), the growth rate after warm-up [MiB per
simulated hour], the vehicles that passed, the most in the network and waiting to enter,
and the largest per-vehicle state held (``Session.live_state``: entries bounded by the
vehicles in the network and waiting).

    python benchmarks/bench_memory.py [--steps 36000] [--density 600] [--config NAME|FILE] [--no-inference]
        [--no-record] [--trim] [--every 500] [--warmup 0.1] [--json out.json]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import tempfile
import time
from pathlib import Path

GOAL_RATIO = 1.10
"""End-of-run RSS / end-of-warm-up RSS at most this (flat memory)."""


def rss_mib() -> float:
    """Resident set size of this process [MiB]."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def maxrss_mib() -> float:
    """The most resident memory this process has held so far [MiB] (Linux: ru_maxrss, KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def malloc_trim() -> bool:
    """Give the C heap's free memory back to the system (glibc's ``malloc_trim(0)``);
    ``False`` where there is no glibc."""
    try:
        import ctypes

        return bool(ctypes.CDLL("libc.so.6").malloc_trim(0))
    except (OSError, AttributeError):
        return False


def run(args: argparse.Namespace) -> dict:
    from charsim.config import override, resolve_scenario
    from charsim.pipeline import build_session

    cfg = override(resolve_scenario(args.config), **{
        "sim.steps": args.steps, "sim.seed": args.seed, "demand.density": args.density,
        "inference.enabled": not args.no_inference})
    warm = max(int(args.steps * args.warmup), args.every)
    samples: list[tuple[int, float]] = []
    queue: list[tuple[int, int, int]] = []  # (step, vehicles in the network, waiting to enter)
    peak_state: dict[str, int] = {}
    with tempfile.TemporaryDirectory(prefix="bench_memory_") as d:
        session = build_session(cfg, record=not args.no_record)
        t0 = time.perf_counter()
        with session:
            session.record_to(Path(d) / "run")
            for st in session.steps():
                if (st.index + 1) % args.every == 0:
                    gc.collect()
                    if args.trim:
                        malloc_trim()
                    samples.append((st.index + 1, rss_mib()))
                    w = session.world
                    queue.append((st.index + 1, w.vehicle_count(),
                                  len(w.api.simulation.getPendingVehicles())))
                    if args.verbose:
                        print(f"step {st.index + 1}: RSS {samples[-1][1]:.1f} MiB, "
                              f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
                    for k, v in session.live_state().items():
                        peak_state[k] = max(peak_state.get(k, 0), v)
            wall = time.perf_counter() - t0
            counts = session.world.counts
            peak_run = maxrss_mib()
            session.save()
            peak_save = maxrss_mib()  # the save's merges and plot hold no whole table
        run_mib = sum(p.stat().st_size for p in (Path(d) / "run").rglob("*") if p.is_file()) / 2**20
    at_warm = next(r for s, r in samples if s >= warm)
    after = [r for s, r in samples if s >= warm]
    end = samples[-1][1]
    sim_h_after = (args.steps - warm) * cfg.sim.step_length / 3600.0
    return {
        "steps": args.steps, "density": args.density, "inference": not args.no_inference,
        "record": not args.no_record, "trim": args.trim, "warmup_steps": warm, "wall_s": wall,
        "sim_s_per_wall_s": args.steps * cfg.sim.step_length / wall,
        "rss_warmup_mib": at_warm, "rss_peak_after_warmup_mib": max(after), "rss_end_mib": end,
        "ratio_end_over_warmup": end / at_warm,
        "growth_mib_per_sim_hour": (end - at_warm) / sim_h_after if sim_h_after > 0 else 0.0,
        "vehicles_inserted": counts.inserted, "controlled_inserted": counts.inserted_controlled,
        "peak_live_state": peak_state, "run_dir_mib": run_mib, "samples": samples,
        "max_rss_run_mib": peak_run, "max_rss_with_save_mib": peak_save,
        "queue": queue, "waiting_end": queue[-1][2], "waiting_max": max(q[2] for q in queue),
        "in_network_max": max(q[1] for q in queue),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=36000, help="simulation steps (0.1 s each)")
    ap.add_argument("--density", type=float, default=600.0,
                    help="veh/h per entry (the shipped scenario's policy saturates the "
                         "roundabout from about 800: vehicles queue to enter)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--config", default="default",
                    help="scenario (a YAML file or a shipped name) [default: the shipped default "
                         "scenario, as `charsim run`]")
    ap.add_argument("--no-inference", action="store_true", help="policy only, no online IIN")
    ap.add_argument("--no-record", action="store_true", help="record nothing (summary only)")
    ap.add_argument("--every", type=int, default=500, help="sample RSS every N steps")
    ap.add_argument("--warmup", type=float, default=0.1, help="share of the steps")
    ap.add_argument("--trim", action="store_true",
                    help="call glibc's malloc_trim(0) before each sample: RSS then counts live "
                         "memory, not the free memory the C heap keeps (fragmentation)")
    ap.add_argument("--verbose", "-v", action="store_true", help="print every sample")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    r = run(args)
    print(f"{args.steps} steps ({args.steps / 36000:.2f} simulated h) at {args.density:g} veh/h "
          f"per entry, policy{' + online IIN' if r['inference'] else ''}, "
          f"{'records streamed' if r['record'] else 'no records'}"
          f"{', malloc_trim before each sample' if r['trim'] else ''}; {r['wall_s']:.0f} s wall "
          f"({r['sim_s_per_wall_s']:.1f} sim s per wall s)")
    print(f"vehicles passed: {r['vehicles_inserted']} ({r['controlled_inserted']} controlled); "
          f"run directory {r['run_dir_mib']:.1f} MiB")
    print(f"RSS after warm-up (step {r['warmup_steps']}): {r['rss_warmup_mib']:.1f} MiB; "
          f"peak after: {r['rss_peak_after_warmup_mib']:.1f} MiB; end: {r['rss_end_mib']:.1f} MiB")
    print(f"growth after warm-up: {r['growth_mib_per_sim_hour']:+.1f} MiB per simulated hour")
    print(f"most RSS held: {r['max_rss_run_mib']:.1f} MiB in the run, "
          f"{r['max_rss_with_save_mib']:.1f} MiB with the save of its run directory")
    print(f"vehicles in the network: at most {r['in_network_max']}; waiting to enter: at most "
          f"{r['waiting_max']}, {r['waiting_end']} at the end")
    if r["waiting_end"] > max(10, r["in_network_max"] // 4):
        print("  the network is saturated at this density: the queue of vehicles waiting to "
              "enter grows, and so does their state (SUMO's and charsim's) - not a leak, "
              "but not a flat run either")
    print("largest per-vehicle state held: " +
          ", ".join(f"{k} {v}" for k, v in r["peak_live_state"].items()))
    met = r["ratio_end_over_warmup"] <= GOAL_RATIO
    print(f"goal memory flat (RSS end / after warm-up <= {GOAL_RATIO:.2f}): "
          f"{'met' if met else 'NOT met'} ({r['ratio_end_over_warmup']:.3f})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({**r, "goal_ratio": GOAL_RATIO, "goal_met": met}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
