"""Scale curve: cost per step vs controlled vehicles (10 ... 1000), full pipeline vs raw SUMO.

A town built for the run with ``charsim net build --grid 4x4`` (16 roundabouts of 60 m
radius with 3-lane rings, joined by 1,200 m roads of 3 lanes each way; 16 entries): big
enough to hold 1,000 controlled vehicles at once, which the single big roundabout used
before 2026-12-25 was not (its fill stopped at 565: everything passed one ring, and the
first vehicles left before the last had entered). ``--net`` takes another network. The
scenario is the shipped default one (``--config`` another): its control (decisions every
0.5 s, the action held between), reward, character and inference settings, as ``charsim
run`` runs it. For every size N, in its own process (libsumo allows one simulation per
process), ``demand.controlled_count = N`` with arrivals sized to keep about N vehicles
in the network:

- ``full``: the whole pipeline per step: the shipped policy decides for every controlled
  vehicle, the world observes them, the observer + online IIN (shipped LSTM) update every
  estimate, every step is recorded;
- ``raw``: the same demand with SUMO driving the same vehicles (controller ``sumo``), and
  only ``simulationStep()`` timed.

Both first fill the network (SUMO stepping and driving everyone, not timed) until N
controlled vehicles drive or ``--max-warmup`` steps passed, then time ``--steps`` steps. Ratios, measured in
the same run: full s/step / raw s/step (goals: <= 2.5 at 100 controlled, <= 2 at 1000)
and full s/step / its own SUMO step (same traffic). A size's full and raw case run as a
pair: two processes whose timed steps take turns in blocks of ``--block`` steps, so that
both meet the machine alike (a shared one's speed drifts by tens of percent within
minutes, and its two cores need not run at the same speed); ``--repeat R`` runs R rounds
of pairs and keeps, per size, the round with the median ratio.

A micro-benchmark then times ``OnlineIIN.update`` on synthetic pairs for 100 vehicles over
10,000 steps of one trajectory: the per-vehicle-step cost of the last 1,000 steps over
that of steps 1,000-2,000 (goal: flat, <= 1.2).

Times are CPU seconds of the simulating process (``time.process_time``; libsumo, the
policy and the IIN all run in it, single-threaded with OMP_NUM_THREADS=1), not wall time:
on a shared machine the wall time measures the other tenants too (``--clock wall`` for it).

Writes a log-log plot (``--plot``, default docs/benchmarks/scale.png), prints a table and
the goals, and writes JSON (``--json``).

    python benchmarks/bench_scale.py [--sizes 10,50,100,300,1000] [--steps 200]
        [--net FILE] [--config NAME|FILE] [--plot FILE] [--iin-steps 10000] [--skip-iin]
        [--model DIR] [--jobs 1] [--block 10] [--repeat 1]
        [--clock cpu|wall] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import queue
import time
from pathlib import Path
from typing import Any

GOALS = {100: 2.5, 1000: 2.0}
"""Controlled vehicles -> the most the full pipeline step may cost, in raw SUMO steps."""
IIN_FLAT = 1.2
"""Online IIN per-vehicle-step cost at 10,000 steps over that at 1,000-2,000, at most."""
PAIR_WAIT_S = 900.0
"""Longest wait for the other case's turn [s] (then it is taken to have stopped)."""
TRAVEL_S = 200.0
"""About how long a vehicle stays in the town [s] (sizes the arrivals)."""
TOWN = ["--grid", "4x4", "--radius", "60", "--ring-lanes", "3", "--arm-length", "600",
        "--arm-lanes", "3"]
"""``charsim net build`` options of the benchmark's town."""


def build_net(out: Path) -> Path:
    cmd = [sys.executable, "-m", "charsim", "net", "build", *TOWN, "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"net build failed:\n{proc.stdout}\n{proc.stderr}")
    return out


def _clock(name: str):  # noqa: ANN202
    return time.process_time if name == "cpu" else time.perf_counter


def _case(n: int, full: bool, args: argparse.Namespace, net: str, q: mp.Queue,
          mine: Any = None, theirs: Any = None, cpu: int | None = None) -> None:
    """One case in its own process; with ``mine``/``theirs`` (the pair's semaphores) its
    timed steps run in blocks that take turns with the other case's, on core ``cpu``."""
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})  # both cases of a pair on one core: the same hardware
    import libsumo

    clock = _clock(args.clock)

    from charsim.config import override, resolve_scenario
    from charsim.pipeline import build_session

    steps = args.max_warmup + args.steps + 1
    cfg = override(resolve_scenario(args.config), **{
        "net": net, "sim.steps": steps, "sim.seed": args.seed,
        "demand.total_density": 1.3 * n * 3600.0 / TRAVEL_S, "demand.controlled_share": 1.0,
        "demand.controlled_count": n,
        "control.controller": "policy" if full else "sumo",
        "inference.enabled": full, "inference.model": args.model,
    })
    session = build_session(cfg, record=full)
    sumo_s = [0.0]
    inner = libsumo.simulationStep

    def timed_step(*a: object) -> None:
        t = clock()
        inner(*a)
        sumo_s[0] += clock() - t

    with session:
        w = session.world
        warm = 0
        # the fill: SUMO drives everyone (vehicles the policy has not yet seen would only
        # hold their departure speed); from the first timed step on the controller drives
        drives, w.controller_drives = w.controller_drives, False
        while warm < args.max_warmup and len(w._active) < n:  # noqa: SLF001 - live controlled
            w.run_to(50)
            warm += 50
        w.controller_drives = drives
        session.step()  # the first step observes every vehicle anew: not timed
        libsumo.simulationStep = timed_step
        n_ctrl = n_veh = 0
        spent = 0.0
        done = 0
        while done < args.steps:
            k = min(max(args.block, 1), args.steps - done)
            if mine is not None and not mine.acquire(timeout=PAIR_WAIT_S):
                raise RuntimeError(f"the other case of the pair at N={n} stopped")
            t0 = clock()
            if full:
                for _ in range(k):
                    st = session.step()
                    n_ctrl += len(st.observation)
                    n_veh += w.vehicle_count()
            else:
                for _ in range(k):
                    w.run_to(1)
                    n_ctrl += len(w._active)  # noqa: SLF001
                    n_veh += w.vehicle_count()
            spent += clock() - t0
            if theirs is not None:
                theirs.release()
            done += k
        libsumo.simulationStep = inner
    s = args.steps
    q.put({"n": n, "case": "full" if full else "raw", "warmup_steps": warm,
           "s_per_step": spent / s, "sumo_s_per_step": sumo_s[0] / s,
           "mean_controlled": n_ctrl / s, "mean_vehicles": n_veh / s})


def run_pair(n: int, args: argparse.Namespace, net: str, cpu: int | None = None) -> tuple[dict, dict]:
    """The full and the raw case of size ``n``, each in its own process (both on core
    ``cpu`` if given), their timed steps in alternating blocks of ``args.block`` (the full
    case first): both meet the machine as it is within a second of each other."""
    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()
    turn_full, turn_raw = ctx.Semaphore(1), ctx.Semaphore(0)
    procs = [ctx.Process(target=_case, args=(n, True, args, net, q, turn_full, turn_raw, cpu)),
             ctx.Process(target=_case, args=(n, False, args, net, q, turn_raw, turn_full, cpu))]
    for p in procs:
        p.start()
    try:
        got: dict[str, dict] = {}
        while len(got) < 2:
            try:
                r = q.get(timeout=5)
                got[r["case"]] = r
            except queue.Empty:
                dead = [p for p in procs if not p.is_alive() and p.exitcode != 0]
                if dead:
                    raise RuntimeError(f"a case at N={n} crashed (exit code {dead[0].exitcode})") from None
        return got["full"], got["raw"]
    finally:
        for p in procs:
            p.join(30)
            if p.is_alive():
                p.kill()


def iin_micro(steps: int, clock_name: str = "cpu", vehicles: int = 100,
              block: int = 1000) -> dict:
    """µs per vehicle-step of OnlineIIN.update by trajectory length (synthetic pairs)."""
    import numpy as np

    from charsim.iin.model import load_iin, shipped_iin_path
    from charsim.iin.online import OnlineIIN

    out = {}
    for kind in ("lstm", "ff"):
        net = load_iin(shipped_iin_path(kind))
        on = OnlineIIN(net)
        rng = np.random.default_rng(0)
        ids = [f"rl_{i}" for i in range(vehicles)]
        pairs = rng.standard_normal((block, vehicles, net.spec.in_dim)).astype(np.float32)
        dec = np.ones(vehicles, dtype=bool) if net.spec.uses_decisions else None
        clock = _clock(clock_name)
        per: list[float] = []
        for _ in range(steps // block):
            t0 = clock()
            for k in range(block):
                on.update(ids, pairs[k], dec)
            per.append(1e6 * (clock() - t0) / (block * vehicles))
        ref = per[1] if len(per) > 1 else per[0]
        out[kind] = {"us_per_vehicle_step": per, "block_steps": block, "vehicles": vehicles,
                     "last_over_second_block": per[-1] / ref}
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    full = [r for r in rows if r["case"] == "full"]
    raw = [r for r in rows if r["case"] == "raw"]
    fig, ax = plt.subplots(figsize=(6, 4.2))
    ax.loglog([r["mean_controlled"] for r in full], [1e3 * r["s_per_step"] for r in full], "o-",
              label="full pipeline (policy + observer + online IIN + records)")
    ax.loglog([r["mean_controlled"] for r in full], [1e3 * r["sumo_s_per_step"] for r in full],
              "s--", label="its own SUMO step (same traffic)")
    ax.loglog([r["mean_controlled"] for r in raw], [1e3 * r["s_per_step"] for r in raw], "^-",
              label="raw simulationStep(), SUMO drives the same vehicles")
    ax.set_xlabel("controlled vehicles in the network (mean over the timed steps)")
    ax.set_ylabel("time per 0.1 s step [ms]")
    ax.set_title("charsim cost per step vs vehicles (benchmarks/bench_scale.py)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10,50,100,300,1000")
    ap.add_argument("--steps", type=int, default=200, help="timed steps per case")
    ap.add_argument("--max-warmup", type=int, default=2000, help="fill steps at most")
    ap.add_argument("--jobs", type=int, default=1,
                    help="pairs (a size's full and raw case, taking turns) at once, each pinned "
                         "to a core of its own while the machine has enough")
    ap.add_argument("--block", type=int, default=10,
                    help="timed steps a case runs before the other case of its pair takes a turn")
    ap.add_argument("--repeat", type=int, default=1,
                    help="rounds of pairs; a size's row is its round with the median "
                         "full / raw ratio (the lower one of an even count)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--net", default=None, help=".net.xml [default: a 4x4 town, built]")
    ap.add_argument("--config", default="default",
                    help="scenario whose control, reward, character and inference settings "
                         "the pipeline runs (a YAML file or a shipped name) [default: the "
                         "shipped default scenario, as `charsim run`]")
    ap.add_argument("--plot", default="docs/benchmarks/scale.png")
    ap.add_argument("--iin-steps", type=int, default=10000)
    ap.add_argument("--skip-iin", action="store_true")
    ap.add_argument("--model", default=None,
                    help="IIN model of the full pipeline (a `charsim train iin` directory) "
                         "[default: the shipped LSTM]")
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                    help="CPU time of the simulating process (default) or wall time")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sizes = [int(x) for x in args.sizes.split(",")]
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as d:
        net = args.net or str(build_net(Path(d) / "town4x4.net.xml"))
        print(f"{'N':>5} {'ctrl':>6} {'veh':>6} {'full ms':>8} {'SUMO ms':>8} {'raw veh':>7} "
              f"{'raw ms':>7} {'full/raw':>8} {'full/own':>8} {'us/veh':>7}", flush=True)
        from concurrent.futures import ThreadPoolExecutor

        # a size's full and raw case run as a pair, their timed steps taking turns
        # (run_pair): both meet the machine, whose speed drifts by the minute, alike
        pairs = [(n, k) for k in range(max(args.repeat, 1)) for n in sorted(sizes, reverse=True)]

        jobs = max(args.jobs, 1)
        free: queue.Queue = queue.Queue()  # cores no pair runs on now
        cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        for c in (cores * jobs)[:jobs] if cores else [None] * jobs:
            free.put(c)

        def pair(p: tuple[int, int]) -> tuple[dict, dict]:
            cpu = free.get()
            try:
                return run_pair(p[0], args, net, cpu)
            finally:
                free.put(cpu)

        with ThreadPoolExecutor(jobs) as pool:
            done = dict(zip(pairs, pool.map(pair, pairs)))
        for n in sizes:
            rounds = [done[(n, k)] for k in range(max(args.repeat, 1))]
            ratios = sorted(f["s_per_step"] / r["s_per_step"] for f, r in rounds)
            # the round with the median ratio gives the row (its own numbers, consistent)
            mid = ratios[(len(ratios) - 1) // 2]
            full, raw = next((f, r) for f, r in rounds if f["s_per_step"] / r["s_per_step"] == mid)
            full["round_ratios"] = ratios
            full["over_raw"] = full["s_per_step"] / raw["s_per_step"]
            full["over_own_sumo"] = full["s_per_step"] / full["sumo_s_per_step"]
            full["overhead_us_per_vehicle"] = (1e6 * (full["s_per_step"] - full["sumo_s_per_step"])
                                               / max(full["mean_controlled"], 1.0))
            rows += [full, raw]
            print(f"{n:5d} {full['mean_controlled']:6.0f} {full['mean_vehicles']:6.0f} "
                  f"{1e3 * full['s_per_step']:8.2f} {1e3 * full['sumo_s_per_step']:8.2f} "
                  f"{raw['mean_vehicles']:7.0f} {1e3 * raw['s_per_step']:7.2f} {full['over_raw']:8.2f} "
                  f"{full['over_own_sumo']:8.2f} {full['overhead_us_per_vehicle']:7.1f}", flush=True)
    goals = []
    for n, limit in GOALS.items():
        r = next((x for x in rows if x["case"] == "full" and x["n"] == n), None)
        if r is not None:
            goals.append({"goal": f"full pipeline <= {limit:g}x raw SUMO step at {n} controlled",
                          "ratio": r["over_raw"], "limit": limit, "met": r["over_raw"] <= limit})
    iin = None
    if not args.skip_iin:
        iin = iin_micro(args.iin_steps, args.clock)
        for kind, v in iin.items():
            goals.append({"goal": f"online IIN ({kind}) cost per vehicle-step flat to "
                                  f"{args.iin_steps} steps (last/2nd block <= {IIN_FLAT})",
                          "ratio": v["last_over_second_block"], "limit": IIN_FLAT,
                          "met": v["last_over_second_block"] <= IIN_FLAT})
            blocks = v["us_per_vehicle_step"]
            print(f"online IIN {kind}: {blocks[1]:.2f} us/vehicle-step at steps 1000-2000, "
                  f"{blocks[-1]:.2f} at the last 1000 (100 vehicles)")
    if args.plot:
        plot(rows, Path(args.plot))
        print(f"plot: {args.plot}")
    print()
    for g in goals:
        print(f"goal {g['goal']}: {'met' if g['met'] else 'NOT met'} ({g['ratio']:.2f})")
    print(f"clock: {args.clock} time; cpu cores {os.cpu_count()}, load {os.getloadavg()[0]:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "iin": iin, "goals": goals, "args": vars(args),
                       "loadavg": os.getloadavg()}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
