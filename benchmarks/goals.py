"""Every speed and memory goal from one run, as met / not met with its ratio (``make bench``).

Runs each benchmark in its own process with ``--json`` into a temporary directory (their
own tables print as they go), then prints one table of goals. Benchmarks are not tests:
nothing here fails a build; the exit code is 0 unless a benchmark itself crashed.

A benchmark's JSON may list its goals as ``"goals": [{"goal", "ratio", "limit", "met"}]``
(bench_scale, bench_memory); the older ones (bench_world, bench_iin) are read by the
adapters below. ``bench_service.py`` runs too when it exists.

    python benchmarks/goals.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _world(d: dict) -> list[dict]:
    if d.get("goals"):
        return d["goals"]
    r = d.get("ratios", {})
    out = []
    for key, limit, text in (
        ("world_total_over_own_sumo_step_libsumo", 2.0, "world step <= 2x its own SUMO step, 0.1 s decisions"),
        ("world5_total_over_own_sumo_step_libsumo", 1.3, "world step <= 1.3x its own SUMO step, 0.5 s decisions"),
        ("world_over_raw_libsumo", 3.0, "world step <= 3x a separate raw SUMO run (core issue)"),
    ):
        if key in r:
            out.append({"goal": text, "ratio": r[key], "limit": limit, "met": r[key] <= limit})
    return out


def _iin(d: dict) -> list[dict]:
    if d.get("goals"):
        return d["goals"]
    at100 = next((r for r in d.get("rows", []) if r["vehicles"] == 100), None)
    if at100 is None:
        return []
    us = at100["online_us_per_vehicle_step"]
    return [
        {"goal": "online IIN <= 10 us per vehicle-step at 100 vehicles (ratio: us / 10)",
         "ratio": us / 10.0, "limit": 1.0, "met": us <= 10.0},
        {"goal": "online IIN after 1000 steps / after 10 steps (flat in history) <= 1.2",
         "ratio": at100["online_after_1000_us_per_vehicle_step"] / us, "limit": 1.2,
         "met": at100["online_after_1000_us_per_vehicle_step"] / us <= 1.2},
        {"goal": "online IIN >= 10x faster than recomputing the history (ratio: speed-up)",
         "ratio": at100["speedup"], "limit": 10.0, "met": at100["speedup"] >= 10.0},
    ]


def _generic(d: dict) -> list[dict]:
    if d.get("goals"):
        return d["goals"]
    if "goal_met" in d:
        return [{"goal": "goal of the benchmark", "ratio": d.get("ratio", float("nan")),
                 "limit": d.get("limit", float("nan")), "met": bool(d["goal_met"])}]
    return []


def _memory(d: dict) -> list[dict]:
    return [{"goal": f"memory flat: RSS end / after warm-up <= {d['goal_ratio']:.2f} "
                     f"({d['steps']} steps)",
             "ratio": d["ratio_end_over_warmup"], "limit": d["goal_ratio"], "met": d["goal_met"]}]


def benchmarks(quick: bool) -> list[tuple[str, list[str], object]]:
    out: list[tuple[str, list[str], object]] = [
        ("bench_world", ["--repeat", "3", "--steps", "1000"] if quick else [], _world),
        ("bench_iin", ["--repeats", "2"] if quick else [], _iin),
        ("bench_scale", ["--sizes", "100,1000", "--steps", "60" if quick else "120",
                         "--repeat", "3", "--jobs", "2", "--plot", ""],
         _generic),
        ("bench_memory", ["--steps", "3000" if quick else "6000", "--warmup", "0.25",
                          "--no-inference"], _memory),
    ]
    if (HERE / "bench_service.py").is_file():
        out.append(("bench_service", [], _generic))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (noisier ratios)")
    args = ap.parse_args(argv)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    table: list[tuple[str, dict]] = []
    crashed = []
    with tempfile.TemporaryDirectory(prefix="bench_goals_") as d:
        for name, extra, read in benchmarks(args.quick):
            out = Path(d) / f"{name}.json"
            print(f"\n=== {name} {' '.join(extra)}", flush=True)
            proc = subprocess.run([sys.executable, str(HERE / f"{name}.py"), *extra,
                                   "--json", str(out)], env=env)
            if proc.returncode != 0 or not out.is_file():
                crashed.append(name)
                table.append((name, {"goal": "benchmark ran", "ratio": float("nan"),
                                     "limit": float("nan"), "met": False}))
                continue
            for g in read(json.loads(out.read_text())):  # type: ignore[operator]
                table.append((name, g))
    print("\n=== goals (ratios measured within this run)")
    width = max(len(g["goal"]) for _, g in table) if table else 10
    for name, g in table:
        print(f"{'met    ' if g['met'] else 'NOT met'} {name:13} {g['goal']:{width}}  "
              f"ratio {g['ratio']:.3f} (limit {g['limit']:g})")
    met = sum(bool(g["met"]) for _, g in table)
    print(f"\n{met} of {len(table)} goals met; load average {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} cores (wall-clock ratios suffer on a busy machine)")
    return 1 if crashed else 0


if __name__ == "__main__":
    sys.exit(main())
