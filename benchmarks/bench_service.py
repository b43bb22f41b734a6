"""Service overhead benchmark: a lockstep session through ``charsim serve`` vs the same Session
in-process, stream latency, sessions per machine, and ``/v1/infer/stream`` throughput.

Cases (same scenario and seed, each session warmed up the same number of steps first):

- ``inproc``   : ``Session.step()`` in a process of its own (the baseline);
- ``service1`` : ``POST /v1/sessions/{id}/step {"steps": 1}`` per step, a stream subscriber on;
- ``service10``: ``{"steps": 10}`` per request, a stream subscriber on;
                each service case is paired with an in-process session that advances in
                alternating chunks of the same n steps (both cross the same steps side by
                side, so the machine's slow spells hit both);
- latency     : wall time from a frame's creation in the worker to its arrival at the
                subscriber (p50/p99, loopback);
- scaling     : k realtime sessions (factor 0) at once; steps/s per session, until it halves;
- infer       : ``/v1/infer/stream`` updates per second at 100 vehicles vs ``OnlineIIN.update``
                in-process.

The goal (issue 21): steps/s overhead <= 1.3x at n = 10. Prints a table; ``--json FILE``.

    python benchmarks/bench_service.py [--steps 300] [--warmup 100] [--max-sessions 4] [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

OVERRIDES = {"demand.density": 600, "demand.controlled_share": 0.3, "sim.seed": 1}


def _cfg(total: int) -> dict[str, Any]:
    from charsim.config import example_scenarios, load_config, override

    cfg = override(load_config(example_scenarios()["default"]), **OVERRIDES, **{"sim.steps": total})
    return cfg.model_dump(mode="json")


# Sessions get this many steps more than are timed: the timed steps never include the
# session's end (the run directory's final save, figures included), which the in-process
# baseline does not do either.
SPARE_STEPS = 100


def _inproc(total: int, conn: Any) -> None:
    """The in-process session: runs ``n`` steps per command, answers (wall s, CPU s)."""
    import tempfile

    from charsim.config import build_config
    from charsim.pipeline import build_session

    # the very session a service worker runs: live inference on, records streamed to a
    # run directory (charsim/service/worker.py), so the ratio is the service's own cost
    s = build_session(build_config(_cfg(total + SPARE_STEPS), source="session"))
    tmp = tempfile.TemporaryDirectory()
    s.record_to(Path(tmp.name) / "run", overwrite=True, in_place=True)
    with s:
        while (n := conn.recv()) is not None:
            t = time.perf_counter()
            c = time.process_time()
            for _ in range(n):
                s.step()
            conn.send((time.perf_counter() - t, time.process_time() - c))
    tmp.cleanup()


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process has used so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(max_sessions: int, runs: Path) -> tuple[subprocess.Popen, str]:
    import urllib3

    port = _free_port()
    env = {k: v for k, v in os.environ.items() if k != "CHARSIM_TOKEN"}
    proc = subprocess.Popen([sys.executable, "-m", "charsim", "serve", "--port", str(port),
                             "--max-sessions", str(max_sessions), "--runs-dir", str(runs)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            if urllib3.request("GET", url + "/v1/health", timeout=2, retries=False).status == 200:
                return proc, url
        except urllib3.exceptions.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("charsim serve did not start")


def bench_paired(url: str, total: int, warmup: int, n: int, server_pid: int) -> dict[str, Any]:
    """One paired run: a service session stepped ``n`` at a time (a stream subscriber on)
    and the same session in-process, advanced in alternating chunks of ``n`` steps.

    Both sessions cross the same simulation steps side by side, chunk after chunk, so
    whatever else slows the machine for a while slows both (the ratio of two separate runs
    swung 1.3x-2.4x on this 2-core VM). Returns the wall ratio, the CPU ratio (worker +
    server over the in-process session) and the stream's frame latencies [s].
    """
    from charsim.client import Client

    ctx = mp.get_context("spawn")
    here, there = ctx.Pipe()
    p = ctx.Process(target=_inproc, args=(total, there), daemon=True)
    p.start()
    c = Client(url)
    try:
        sid = c.create("default", overrides={**OVERRIDES, "sim.steps": total + SPARE_STEPS})["id"]
        worker_pid = int(c.state(sid)["worker_pid"])
        c.step(warmup)
        here.send(warmup)
        here.recv()
        lat: list[float] = []
        done = threading.Event()

        def sub() -> None:
            for fr in c.stream():
                if "step" not in fr:
                    break
                lat.append(time.time() - fr["wall_time"])
                if fr["step"] >= total:  # the last timed frame (SPARE_STEPS follow)
                    break
            done.set()

        threading.Thread(target=sub, daemon=True).start()
        time.sleep(1.0)
        left = total - warmup
        wall_in = cpu_in = wall_sv = 0.0
        cpu0 = _cpu_s(worker_pid) + _cpu_s(server_pid)
        steps = 0
        while steps < left:
            k = min(n, left - steps)
            here.send(k)
            w, cp = here.recv()
            wall_in += w
            cpu_in += cp
            t = time.perf_counter()
            c.step(k)
            wall_sv += time.perf_counter() - t
            steps += k
        cpu_sv = _cpu_s(worker_pid) + _cpu_s(server_pid) - cpu0
        done.wait(60)
    finally:
        c.close()
        here.send(None)
        p.join(120)
    return {"ratio": wall_sv / wall_in, "cpu_ratio": cpu_sv / cpu_in,
            "inproc_steps_per_s": steps / wall_in, "service_steps_per_s": steps / wall_sv,
            "inproc_cpu_ms_per_step": 1e3 * cpu_in / steps, "latency_s": lat}


def bench_scaling(url: str, max_k: int, seconds: float) -> list[dict[str, float]]:
    from charsim.client import Client

    out = []
    for k in range(1, max_k + 1):
        c = Client(url)
        ids = [c.create("default", overrides={**OVERRIDES, "sim.steps": 1_000_000,
                                              "sim.seed": j}, mode="realtime",
                        realtime_factor=0)["id"] for j in range(k)]
        for sid in ids:
            c.run(session=sid)
        time.sleep(2.0)
        a = {sid: c.state(sid)["step"] for sid in ids}
        t = time.perf_counter()
        time.sleep(seconds)
        b = {sid: c.state(sid)["step"] for sid in ids}
        dt = time.perf_counter() - t
        rates = [(b[s] - a[s]) / dt for s in ids]
        c.close()
        out.append({"sessions": k, "per_session": float(np.mean(rates)), "total": float(np.sum(rates))})
        if out[-1]["per_session"] < 0.5 * out[0]["per_session"]:
            break
    return out


def bench_infer(url: str, vehicles: int = 100, messages: int = 200) -> tuple[float, float]:
    from charsim import spaces
    from charsim.client import Client
    from charsim.iin.model import load_iin, shipped_iin_path
    from charsim.iin.online import OnlineIIN

    rng = np.random.default_rng(0)
    o = rng.uniform(spaces.OBS_LOW, spaces.OBS_HIGH, size=(messages, vehicles, spaces.OBS_DIM))
    a = rng.uniform(-1, 1, size=(messages, vehicles, spaces.ACTION_DIM))
    ids = [f"v{i}" for i in range(vehicles)]
    net = load_iin(shipped_iin_path("lstm"))
    online = OnlineIIN(net)
    dec = np.ones(vehicles, dtype=bool) if net.spec.uses_decisions else None
    from charsim.parallel import threads_limited

    with threads_limited(1):  # as the service runs it (one BLAS thread)
        t = time.perf_counter()
        for m in range(messages):
            online.update(ids, np.concatenate([o[m], a[m]], axis=1).astype(np.float32), dec)
        local = messages / (time.perf_counter() - t)
    with Client(url) as c, c.infer_stream() as s:
        s.push(0, [{"id": v, "o": o[0, i], "a": a[0, i]} for i, v in enumerate(ids)])
        t = time.perf_counter()
        for m in range(1, messages):
            s.push(m, [{"id": v, "o": o[m, i], "a": a[m, i]} for i, v in enumerate(ids)])
        remote = (messages - 1) / (time.perf_counter() - t)
    return local, remote


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=300, help="timed steps per case")
    ap.add_argument("--warmup", type=int, default=100, help="steps before timing")
    ap.add_argument("--max-sessions", type=int, default=4, help="most sessions in the scaling case")
    ap.add_argument("--repeat", type=int, default=5,
                    help="paired runs per case (service and in-process side by side; median ratio)")
    ap.add_argument("--scaling-seconds", type=float, default=6.0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    total = args.warmup + args.steps
    import tempfile

    res: dict[str, Any] = {"steps": args.steps, "warmup": args.warmup, "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        proc, url = start_server(args.max_sessions, Path(tmp) / "runs")
        try:
            # paired runs: the in-process session and a service session advance in
            # alternating chunks of n steps (bench_paired); the median over repeats is reported
            runs1 = [bench_paired(url, total, args.warmup, 1, proc.pid) for _ in range(args.repeat)]
            runs10 = [bench_paired(url, total, args.warmup, 10, proc.pid)
                      for _ in range(args.repeat)]

            def med(runs: list[dict[str, Any]], key: str) -> float:
                return float(np.median([r[key] for r in runs]))

            lat = list(1000.0 * np.concatenate([r["latency_s"] for r in runs1 + runs10]))
            r1, r10 = med(runs1, "service_steps_per_s"), med(runs10, "service_steps_per_s")
            res.update({
                "inproc_steps_per_s": med(runs1 + runs10, "inproc_steps_per_s"),
                "inproc_n1_steps_per_s": med(runs1, "inproc_steps_per_s"),
                "inproc_n10_steps_per_s": med(runs10, "inproc_steps_per_s"),
                "service_n1_steps_per_s": r1, "service_n10_steps_per_s": r10,
                "overhead_n1": med(runs1, "ratio"), "overhead_n10": med(runs10, "ratio"),
                "goal_overhead_n10": 1.3,
                "overhead_n10_runs": [r["ratio"] for r in runs10],
                "overhead_n1_runs": [r["ratio"] for r in runs1],
                # CPU seconds per step of the service's worker + server over the in-process
                # session's: the cost the service adds (an upper bound of the wall overhead:
                # the server may run on another core)
                "cpu_overhead_n1": med(runs1, "cpu_ratio"), "cpu_overhead_n10": med(runs10, "cpu_ratio"),
                "cpu_overhead_n10_runs": [r["cpu_ratio"] for r in runs10],
                "inproc_cpu_ms_per_step": med(runs1 + runs10, "inproc_cpu_ms_per_step"),
                "latency_ms_p50": float(np.percentile(lat, 50)),
                "latency_ms_p99": float(np.percentile(lat, 99)), "frames": len(lat),
            })
            res["goals"] = [
                {"goal": "lockstep session through the service (10 steps/request, a subscriber "
                         "on) <= 1.3x the same Session in-process: steps/s (wall clock)",
                 "ratio": res["overhead_n10"], "limit": 1.3, "met": bool(res["overhead_n10"] <= 1.3)},
                {"goal": "the same, CPU seconds per step (worker + server) over in-process",
                 "ratio": res["cpu_overhead_n10"], "limit": 1.3,
                 "met": bool(res["cpu_overhead_n10"] <= 1.3)}]
            res["scaling"] = bench_scaling(url, args.max_sessions, args.scaling_seconds)
            local, remote = bench_infer(url)
            res.update({"infer_inproc_updates_per_s": local, "infer_stream_updates_per_s": remote,
                        "infer_vehicles": 100})
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(120)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
    print(f"lockstep session, {args.steps} steps after {args.warmup} warm-up (cpus: {res['cpus']})")
    print("  (steps/s: medians; each overhead is the median of its pairs' ratios)")
    print(f"  1 step/request:   service {r1:7.1f} steps/s, in-process "
          f"{res['inproc_n1_steps_per_s']:7.1f}   overhead {res['overhead_n1']:.2f}x")
    print(f"  10 steps/request: service {r10:7.1f} steps/s, in-process "
          f"{res['inproc_n10_steps_per_s']:7.1f}   overhead {res['overhead_n10']:.2f}x "
          f"(goal <= 1.3x: {'met' if res['overhead_n10'] <= 1.3 else 'NOT met'})")
    print("  (medians of " + str(len(res["overhead_n10_runs"])) + " paired runs; n=10 ratios: "
          + ", ".join(f"{x:.2f}" for x in res["overhead_n10_runs"]) + ")")
    print(f"  CPU per step, worker + server over in-process ({res['inproc_cpu_ms_per_step']:.2f} ms): "
          f"n=1 {res['cpu_overhead_n1']:.2f}x, n=10 {res['cpu_overhead_n10']:.2f}x "
          f"(goal <= 1.3x: {'met' if res['cpu_overhead_n10'] <= 1.3 else 'NOT met'}; runs: "
          + ", ".join(f"{x:.2f}" for x in res["cpu_overhead_n10_runs"]) + ")")
    print(f"  stream latency (worker -> subscriber): p50 {res['latency_ms_p50']:.2f} ms, "
          f"p99 {res['latency_ms_p99']:.2f} ms over {res['frames']} frames")
    print("realtime sessions at once (factor 0): steps/s per session")
    for row in res["scaling"]:
        print(f"  {row['sessions']} sessions: {row['per_session']:8.1f} per session, "
              f"{row['total']:8.1f} in all")
    print(f"/v1/infer/stream at 100 vehicles: {res['infer_stream_updates_per_s']:.0f} updates/s "
          f"(OnlineIIN in-process: {res['infer_inproc_updates_per_s']:.0f}/s)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
