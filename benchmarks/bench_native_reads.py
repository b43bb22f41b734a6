"""What the observation's SUMO reads cost without Python: a floor for the world step.

    python benchmarks/bench_native_reads.py [--steps 600] [--warmup 600] [--json out.json]

On ``bench_world``'s traffic (the shipped roundabout at 1,100 veh/h, up to 50 controlled
vehicles, a decision every 0.1 s step), compiles ``benchmarks/native/reads.cpp`` (g++ and
the libsumo C++ headers of the installed ``eclipse-sumo``) and calls it on the running
simulation: the libsumo C++ functions the Python module wraps, in the same process. It
makes every read :meth:`ObservationBuilder.build` makes, per vehicle (checked: the same
values). Measured in one run, in rotating blocks of 20 steps (each measurement the first
read after SUMO's step, as in the world):

- the world step (observe + act + rewards) and its SUMO step, as ``bench_world``'s ``world``
- the observation as charsim builds it (Python over libsumo's Python module)
- the same reads made from Python, one libsumo call each, nothing else
- the same reads made from C++

and from them, an estimate: the world step with its observation at the C++ reads' cost
and nothing else. It is a floor, not a build: the observation's bookkeeping (lanes,
routes, the normalisation) is left out. Not part of charsim; not a ``make bench`` goal.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ND = 19  # values per vehicle of cs_read
BLOCK = 20


def compile_reads(out_dir: Path) -> Path:
    """Compile native/reads.cpp against the installed SUMO's libsumo headers."""
    import sumo

    cxx = shutil.which(os.environ.get("CXX", "g++"))
    if cxx is None:
        raise SystemExit("bench_native_reads: no C++ compiler (g++ or $CXX) on PATH")
    include = Path(sumo.SUMO_HOME) / "include"
    if not (include / "libsumo" / "Vehicle.h").is_file():
        raise SystemExit(f"bench_native_reads: no libsumo headers under {include}")
    lib = out_dir / "reads.so"
    subprocess.run([cxx, "-O2", "-std=c++17", "-shared", "-fPIC", f"-I{include}",
                    str(HERE / "native" / "reads.cpp"), "-o", str(lib)], check=True)
    return lib


def load_reads(lib: Path) -> ctypes.CDLL:
    """Load the compiled reads with libsumo's C++ symbols made global (Python loads its
    extension modules with RTLD_LOCAL)."""
    import libsumo

    ctypes.CDLL(libsumo.libsumo._libsumo.__file__,
                mode=os.RTLD_NOLOAD | os.RTLD_GLOBAL | os.RTLD_NOW)
    dll = ctypes.CDLL(str(lib))
    dll.cs_read.restype = ctypes.c_int
    dll.cs_read.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_void_p, ctypes.c_double,
                            ctypes.c_void_p]
    dll.cs_drive.restype = ctypes.c_int
    dll.cs_drive.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p,
                             ctypes.c_double, ctypes.c_double]
    dll.cs_calls.restype = None
    dll.cs_calls.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_int, ctypes.c_double,
                             ctypes.c_void_p]
    return dll


def python_reads(veh: object, edge: object, ids: list[str], agents: list, gap_range: float) -> None:
    """The reads of cs_read, one libsumo call each from Python (no bookkeeping)."""
    for vid, ag in zip(ids, agents):
        veh.getSpeed(vid)
        veh.getAcceleration(vid)
        lane = veh.getLaneID(vid)
        veh.getLanePosition(vid)
        veh.getPosition(vid)
        veh.getAngle(vid)
        veh.getRouteIndex(vid)
        lead = veh.getLeader(vid, gap_range)
        if lead and lead[0]:
            veh.getSpeed(lead[0])
        fol = veh.getFollower(vid, gap_range)
        if fol and fol[0]:
            veh.getSpeed(fol[0])
        idx, lanes = ag.last_lane, ag.last_lanes
        if lane[:1] != ":":
            idx = veh.getLaneIndex(vid)
            lanes = edge.getLaneNumber(veh.getRoadID(vid))
        for k, mode in enumerate((2, 0, 3, 1)):
            if (idx >= lanes - 1) if k < 2 else (idx <= 0):
                continue
            nb = veh.getNeighbors(vid, mode)
            if nb:
                veh.getSpeed(min(nb, key=lambda t: t[1])[0])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=600, help="measured steps (blocks of 20)")
    ap.add_argument("--warmup", type=int, default=600)
    ap.add_argument("--decide", type=float, default=0.1, choices=(0.1, 0.5),
                    help="seconds between decisions (0.5: bench_world's world5, actions held)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(HERE))
    import libsumo
    from bench_world import _time_sumo, _world

    from charsim import spaces

    tmp = Path(tempfile.mkdtemp(prefix="charsim-native-"))
    try:
        dll = load_reads(compile_reads(tmp))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # loaded: the file is no longer needed
    gr = spaces.GAP_RANGE
    blocks = max(args.steps // BLOCK, 3)
    w, ctrl = _world("libsumo", args.warmup + blocks * BLOCK + 10,
                     0.5 if args.decide == 0.5 else None, drives=True)
    w.start()
    w.run_to(args.warmup)
    sumo_s = _time_sumo(w, "libsumo")
    veh = libsumo.vehicle
    # per way: seconds, vehicle-reads; "world": seconds, steps, SUMO seconds
    acc = {"build": [0.0, 0], "python": [0.0, 0], "native": [0.0, 0]}
    world = [0.0, 0, 0.0]
    mismatch = [0]
    calls = np.zeros(7)
    builder = w._observation
    build = builder.build
    way = "build"

    def timed_build(api: object, v: object, active: dict, subs: object = None) -> object:
        # the world builds each step's observation right after SUMO's step (in advance):
        # the reads measured here are the first after the step, as the build's are
        ids, agents = list(active), list(active.values())
        n = len(ids)
        t0 = time.perf_counter()
        if way == "python":
            python_reads(veh, libsumo.edge, ids, agents, gr)
        elif way == "native":
            out = np.empty((n, ND))
            last = np.array([(a.last_lane, a.last_lanes) for a in agents], dtype=np.int32)
            dll.cs_read(b"\0".join(s.encode() for s in ids) + b"\0", n, last.ctypes.data, gr,
                        out.ctypes.data)
        t1 = time.perf_counter()
        ob = build(api, v, active, subs)
        t2 = time.perf_counter()
        acc[way][0] += (t2 - t1) if way == "build" else (t1 - t0)
        acc[way][1] += n
        if way == "native" and n:
            r = ob.raw
            same = (np.allclose(out[:, 0], r["speed"]) and np.allclose(out[:, 3], r["x"])
                    and np.allclose(out[:, 5], r["angle"])
                    and np.allclose(np.nan_to_num(out[:, 7] + builder.min_gap, nan=-1),
                                    np.nan_to_num(r["gap_leader"], nan=-1)))
            mismatch[0] += not same
        return ob

    builder.build = timed_build
    drive = w._drive
    driven = {"build": [0.0, 0], "native": [0.0, 0]}  # seconds, vehicle-steps

    def timed_drive() -> None:
        # the speed commands of each step (every step: held actions too), by the world
        # (build blocks, timed) or from C++ (native blocks, timed); python blocks: the world's
        agents = list(w._active.values())
        t0 = time.perf_counter()
        if way == "native" and agents:
            fresh = w._obs_cache is not None
            speeds = np.array([a.speed for a in agents]) if fresh else None
            accel = np.array([a.accel_cmd for a in agents])
            dll.cs_drive(b"\0".join(a.vid.encode() for a in agents) + b"\0", len(agents),
                         accel.ctypes.data, None if speeds is None else speeds.ctypes.data,
                         w._vmax, w.dt)
        else:
            drive()
        if way in driven:
            driven[way][0] += time.perf_counter() - t0
            driven[way][1] += len(agents)

    w._drive = timed_drive
    try:
        for b in range(blocks):
            way = ("build", "python", "native")[b % 3]
            for _ in range(BLOCK // w.repeat):  # decisions; advance() runs w.repeat steps
                s0 = sumo_s[0]
                t0 = time.perf_counter()
                ob = w.observe()
                t1 = time.perf_counter()
                u = ctrl.act(ob)
                t2 = time.perf_counter()
                w.act(ob.ids, u)
                w.advance()
                t3 = time.perf_counter()
                if way == "build":
                    world[0] += (t1 - t0) + (t3 - t2)
                    world[1] += w.repeat
                    world[2] += sumo_s[0] - s0
            ids = list(w._active)
            if b == 2 and ids:
                dll.cs_calls(b"\0".join(s.encode() for s in ids) + b"\0", len(ids), 50, gr,
                             calls.ctypes.data)
    finally:
        w.close()
    mismatch = mismatch[0]
    us = {k: s / max(m, 1) * 1e6 for k, (s, m) in acc.items()}
    drive_us = {k: s / max(m, 1) * 1e6 for k, (s, m) in driven.items()}
    reads_per_step = acc["build"][1] / max(world[1], 1)  # vehicles observed per step
    veh_per_step = driven["build"][1] / max(world[1], 1)  # controlled vehicles per step
    world_ms = world[0] / world[1] * 1e3
    sumo_ms = world[2] / world[1] * 1e3
    native_world_ms = world_ms + ((us["native"] - us["build"]) * reads_per_step
                                  + (drive_us["native"] - drive_us["build"]) * veh_per_step) / 1e3
    res = {
        "decide_s": args.decide, "vehicles_per_step": veh_per_step,
        "observed_per_step": reads_per_step, "us_per_vehicle": us, "drive_us_per_vehicle": drive_us,
        "world_ms": world_ms, "sumo_ms": sumo_ms, "world_over_sumo": world_ms / sumo_ms,
        "native_world_ms": native_world_ms, "native_world_over_sumo": native_world_ms / sumo_ms,
        "cpp_call_us": dict(zip(("getSpeed", "getLaneID", "getLanePosition", "getLeader",
                                 "getFollower", "getPosition", "getNeighbors(0)"),
                                (calls * 1e6).round(3).tolist())),
        "mismatched_steps": mismatch,
    }
    goal = 2.0 if args.decide == 0.1 else 1.3
    print(f"{veh_per_step:.1f} controlled vehicles per step, a decision every {args.decide} s; "
          f"{blocks} blocks of {BLOCK} steps, rotating")
    print(f"observation per vehicle: charsim's build {us['build']:.2f} us | its reads from Python "
          f"{us['python']:.2f} us | the same reads from C++ {us['native']:.2f} us")
    print(f"speed commands per vehicle-step: the world's {drive_us['build']:.2f} us | from C++ "
          f"{drive_us['native']:.2f} us")
    print("one C++ call, warm [us]: " + ", ".join(f"{k} {v:.2f}" for k, v in res["cpp_call_us"].items()))
    print(f"world step {world_ms:.3f} ms, its SUMO step {sumo_ms:.3f} ms: {world_ms / sumo_ms:.2f}x")
    print(f"estimate, the observation at the C++ reads' cost and nothing else, the speed commands "
          f"from C++: {native_world_ms:.3f} ms, {native_world_ms / sumo_ms:.2f}x its SUMO step "
          f"(goal <= {goal}x)")
    print(f"C++ reads equal to the build's: {'yes' if not mismatch else f'NO ({mismatch} steps)'}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0 if not mismatch else 1


if __name__ == "__main__":
    raise SystemExit(main())
