"""World overhead benchmark: full world step vs raw SUMO stepping, libsumo vs TraCI.

Each case runs in its own process (libsumo allows one simulation per process) on the
same scenario and seed: the shipped roundabout at high demand with up to 50
RL-controlled vehicles. Cases:

- ``raw``   : the same demand inserted, SUMO drives everyone, only ``simulationStep()``
- ``world5``: the same with one decision every 0.5 s (action held over 5 steps)
- ``world_reads`` (traci): ``world`` with nothing subscribed and nothing batched, every
  value read by a call of its own, one round trip each (how the world read SUMO before
  its bulk reads), the baseline of the traci speed-up
- ``direct_vs_subs`` / ``direct_vs_subs5`` (libsumo): one ``world`` / ``world5`` run whose
  observed vehicles are read by direct calls (the default) and from subscriptions (one
  bulk read per step; SUMO's step then fills every subscribed value) in alternating
  blocks of 20 steps: the two ways over the same traffic, side by side, compared by total
  seconds per step (separate processes on this VM differ by up to 25% from run to run)
- ``world`` : observe every controlled vehicle + apply its action (IDM on the
              observation, capped by SUMO's safe speed so nobody crashes) + rewards, every step

The world step is observe + act + rewards: the controller's own decision (the policy's
stand-in) is timed apart and left out of the world's seconds (column ``ctrl ms``; the
full pipeline with the policy and the IIN is ``bench_scale.py``'s).

Prints a table and writes JSON (``--json FILE``). The goal of the core issue: world
overhead <= 3x raw SUMO (ratio of seconds per step, libsumo), against a separate raw run:
the libsumo cases run in ``--repeat`` rounds (raw, world, world5 each), and a ratio across
cases is the median of the rounds' ratios.

    python benchmarks/bench_world.py [--steps 1500] [--warmup 600] [--repeat 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import queue
import statistics
import sys
import time


def _world(backend: str, steps: int, decide_s: float | None, drives: bool) -> tuple:
    """The benchmark's world (not started) and its controller, the same in every case."""
    from charsim.config import build_config
    from charsim.controllers import IdmController
    from charsim.sim.world import World

    cfg = build_config({
        "sim": {"backend": backend, "steps": steps, "seed": 1},
        "demand": {"density": 1100, "controlled_share": 1.0, "controlled_count": 50},
        "control": {"controller": "idm", "guard": "full", "decision_interval": decide_s},
    })
    # IDM with the charsim_rl vType's headway (tau = 1 s), so the controlled traffic flows
    # about like the SUMO-driven traffic of the raw case (same vehicle counts to compare).
    ctrl = IdmController(T=1.0, s0=2.5)
    ctrl.reset(1)
    return World(cfg, controller_drives=drives), ctrl


def _time_sumo(w: object, backend: str) -> list[float]:
    """Wrap SUMO's step to add the seconds spent in it to the returned one-element list
    (to split a case into SUMO and world overhead)."""
    sumo_s = [0.0]
    api = w.api  # type: ignore[attr-defined]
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
    return sumo_s


def _case(kind: str, backend: str, steps: int, warmup: int, q: mp.Queue) -> None:
    label = kind
    # kind: raw | world (decide every 0.1 s step) | world5 (decide every 0.5 s, action held)
    # | world_reads (world, nothing subscribed: the per-vehicle reads of before, traci)
    from charsim.sim.world import World

    w, ctrl = _world(backend, warmup + steps + 10, 0.5 if kind == "world5" else None,
                     drives=kind != "raw")
    if kind == "world_reads":
        # the world as it read SUMO before subscriptions: nothing subscribed, so every
        # vehicle's values come by single calls (ObservationBuilder._read, the fallback)
        from charsim.sim.observation import ObservationBuilder

        ObservationBuilder.subscribe = lambda self, veh, vid: None  # type: ignore[method-assign]
        World.traci_batches = False  # and a round trip per call, as before the batches
        kind = "world"
    w.start()
    w.run_to(warmup)
    sumo_s = _time_sumo(w, backend)
    n_ctrl = 0
    n_veh = 0
    ctrl_s = 0.0
    t0 = time.perf_counter()
    if kind == "raw":
        for _ in range(steps):
            w.run_to(1)
            n_veh += w.vehicle_count()
            n_ctrl += len(w._active)  # noqa: SLF001 - the world's live controlled vehicles
    else:
        for _ in range(steps // w.repeat):
            ob = w.observe()
            tc = time.perf_counter()
            u = ctrl.act(ob)  # the controller is the policy's stand-in, not the world: timed apart
            ctrl_s += time.perf_counter() - tc
            w.act(ob.ids, u)
            w.advance()
            n_veh += w.vehicle_count() * w.repeat
            n_ctrl += len(ob) * w.repeat
    dt = time.perf_counter() - t0
    w.close()
    q.put({"kind": label, "backend": backend, "steps": steps, "seconds": dt - ctrl_s,
           "controller_seconds": ctrl_s, "sumo_seconds": sumo_s[0],
           "steps_per_s": steps / dt, "mean_vehicles": n_veh / steps,
           "mean_controlled": n_ctrl / steps})


BLOCK = 20
"""Steps per block of ``direct_vs_subs`` (a multiple of the 5 steps of a 0.5 s decision)."""


def _reads_case(kind: str, steps: int, warmup: int, q: mp.Queue) -> None:
    """libsumo, one run: direct reads and subscriptions in alternating blocks."""
    import libsumo

    w, ctrl = _world("libsumo", warmup + 2 * steps + 10 * BLOCK,
                     0.5 if kind.endswith("5") else None, drives=True)
    w.start()
    w.run_to(warmup)
    sumo_s = _time_sumo(w, "libsumo")
    builder = w._observation  # switched between its two ways of reading
    acc = {"direct": [0.0, 0.0, 0], "subs": [0.0, 0.0, 0]}
    for block in range(2 * max(steps // BLOCK, 1)):
        way = ("direct", "subs")[block % 2]
        builder.subscriptions = way == "subs"
        for vid in list(w._active):
            libsumo.vehicle.unsubscribe(vid)
            builder.subscribe(libsumo.vehicle, vid)  # a no-op for direct reads
        w._subs = w._obs_cache = None  # this step's values are read the new way
        sumo_s[0] = ctrl_s = 0.0
        t0 = time.perf_counter()
        for _ in range(BLOCK // w.repeat):
            ob = w.observe()
            tc = time.perf_counter()
            u = ctrl.act(ob)
            ctrl_s += time.perf_counter() - tc
            w.act(ob.ids, u)
            w.advance()
        a = acc[way]
        a[0] += time.perf_counter() - t0 - ctrl_s
        a[1] += sumo_s[0]
        a[2] += BLOCK // w.repeat * w.repeat
    w.close()
    (d_s, d_sumo, d_n), (s_s, s_sumo, s_n) = acc["direct"], acc["subs"]
    q.put({"kind": kind, "backend": "libsumo", "steps": d_n, "seconds": d_s,
           "sumo_seconds": d_sumo, "steps_per_s": d_n / d_s, "subs_seconds": s_s * d_n / s_n,
           "subs_sumo_seconds": s_sumo * d_n / s_n, "speedup": (s_s / s_n) / (d_s / d_n)})


def run_case(kind: str, backend: str, steps: int, warmup: int, repeat: int = 1) -> dict:
    """Best of ``repeat`` runs, each in a fresh process (same seed, same trajectory)."""
    ctx = mp.get_context("spawn")
    best = None
    for _ in range(repeat):
        q: mp.Queue = ctx.Queue()
        target = _reads_case if kind.startswith("direct_vs_subs") else _case
        p = ctx.Process(target=target, args=(kind, steps, warmup, q) if target is _reads_case
                        else (kind, backend, steps, warmup, q))
        p.start()
        while True:
            try:
                res = q.get(timeout=5)
                break
            except queue.Empty:
                if not p.is_alive():
                    raise RuntimeError(f"case {kind}/{backend} crashed (exit code {p.exitcode})") from None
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
    ap.add_argument("--repeat", type=int, default=3,
                    help="rounds of the libsumo cases (best round per case; paired ratios)")
    ap.add_argument("--json", type=str, default=None)
    args = ap.parse_args(argv)
    # libsumo: rounds of raw, world, world5 (each a fresh process); a case's row is its best
    # round, and a ratio across cases is the median over rounds of the ratio within a round
    # (neighbours in time: this VM's speed drifts by up to 25% between processes)
    rounds = [{k: run_case(k, "libsumo", args.steps, args.warmup) for k in ("raw", "world", "world5")}
              for _ in range(max(args.repeat, 1))]
    results = [min((r[k] for r in rounds), key=lambda x: x["seconds"])
               for k in ("raw", "world", "world5")]
    for r in results:
        r["repeat"] = len(rounds)
    results += [run_case(k, "traci", args.steps, args.warmup) for k in ("raw", "world", "world5")]
    results.append(run_case("world_reads", "traci", args.steps, args.warmup))

    def paired(kind: str) -> float:
        return statistics.median(r["raw"]["steps_per_s"] / r[kind]["steps_per_s"] for r in rounds)

    # libsumo's two ways of reading, side by side in one run each (one repeat: the blocks
    # alternate, so the ratio needs no best-of)
    reads = {k: run_case(k, "libsumo", args.steps, args.warmup)
             for k in ("direct_vs_subs", "direct_vs_subs5")}
    by = {(r["backend"], r["kind"]): r for r in results}
    ratios = {
        "world_over_raw_libsumo": paired("world"),
        "world5_over_raw_libsumo": paired("world5"),
        "world_over_raw_traci": by[("traci", "raw")]["steps_per_s"] / by[("traci", "world")]["steps_per_s"],
        "traci_over_libsumo_world": by[("libsumo", "world")]["steps_per_s"] / by[("traci", "world")]["steps_per_s"],
        "traci_over_libsumo_raw": by[("libsumo", "raw")]["steps_per_s"] / by[("traci", "raw")]["steps_per_s"],
        # the traci world step with subscriptions over the same world reading every vehicle
        # by single calls (what it did before the bulk reads)
        "traci_subscriptions_speedup": by[("traci", "world")]["steps_per_s"]
        / by[("traci", "world_reads")]["steps_per_s"],
        # libsumo: the world step (SUMO's step included) from subscriptions over the same by
        # direct calls, in one run (> 1: direct calls are faster)
        "libsumo_subs_over_direct": reads["direct_vs_subs"]["speedup"],
        "libsumo_subs_over_direct_world5": reads["direct_vs_subs5"]["speedup"],
    }
    for r in results:
        r["total_over_sumo_step"] = r["seconds"] / r["sumo_seconds"]
        ratios[f"{r['kind']}_total_over_own_sumo_step_{r['backend']}"] = r["total_over_sumo_step"]
    print(f"{'backend':8} {'case':7} {'steps/s':>9} {'ms/step':>8} {'SUMO ms':>8} {'total/SUMO':>10} "
          f"{'ctrl ms':>8} {'vehicles':>9} {'controlled':>10}")
    for r in results:
        print(f"{r['backend']:8} {r['kind']:7} {r['steps_per_s']:9.1f} {1000 / r['steps_per_s']:8.3f} "
              f"{1000 * r['sumo_seconds'] / r['steps']:8.3f} {r['total_over_sumo_step']:10.2f} "
              f"{1000 * r.get('controller_seconds', 0.0) / r['steps']:8.3f} {r['mean_vehicles']:9.1f} {r['mean_controlled']:10.1f}")
    for k, r in reads.items():
        n = r["steps"]
        print(f"libsumo  {k}: direct {1000 * r['seconds'] / n:.3f} ms/step (SUMO "
              f"{1000 * r['sumo_seconds'] / n:.3f}), subscriptions {1000 * r['subs_seconds'] / n:.3f}"
              f" ms/step (SUMO {1000 * r['subs_sumo_seconds'] / n:.3f}): subscriptions / direct "
              f"{r['speedup']:.3f}")
    print()
    for k, v in ratios.items():
        print(f"{k:28} {v:6.2f}x")
    goal = ratios["world_over_raw_libsumo"] <= 3.0
    in_run = ratios["world_total_over_own_sumo_step_libsumo"] <= 3.0
    print(f"\ngoal world/raw (libsumo) <= 3x: {'met' if goal else 'NOT met'} (separate raw run); "
          f"{'met' if in_run else 'NOT met'} (world step / its own SUMO step, same traffic)")
    # issue 24: the world step within 2x its own SUMO step at 0.1 s decisions, 1.3x at 0.5 s
    rows = [
        ("world step <= 2x its own SUMO step, 0.1 s decisions (libsumo)",
         ratios["world_total_over_own_sumo_step_libsumo"], 2.0, "le"),
        ("world step <= 1.3x its own SUMO step, 0.5 s decisions (libsumo)",
         ratios["world5_total_over_own_sumo_step_libsumo"], 1.3, "le"),
        ("traci world step (subscriptions, batched commands) >= 3x faster than by single calls",
         ratios["traci_subscriptions_speedup"], 3.0, "ge"),
        ("world step <= 3x a separate raw SUMO run (libsumo; the core issue's goal)",
         ratios["world_over_raw_libsumo"], 3.0, "le"),
    ]
    goals = [{"goal": g, "ratio": r, "limit": lim,
              "met": bool(r <= lim if how == "le" else r >= lim)} for g, r, lim, how in rows]
    for g in goals:
        print(f"goal {g['goal']}: {'met' if g['met'] else 'NOT met'} ({g['ratio']:.2f}x)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"results": results, "reads": list(reads.values()), "ratios": ratios, "goal_met": goal,
                       "goal_met_same_traffic": in_run, "goals": goals}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
