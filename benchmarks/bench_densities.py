"""Density-sweep scaling: cells per minute with 1 and 2 workers, and the parallel efficiency.

Each case runs the *same* sweep (``charsim eval densities``) from scratch into its own
directory, in a fresh ``python -m charsim`` process, so every case pays the same
interpreter and model start-up; the N-worker case also pays for spawning its workers.
Measured per case:

- ``cells_per_min``: cells / end-to-end wall time of the command x 60 (what a user gets);
- ``cell_busy_s``: the sum of the cells' own wall times (simulation work, no start-up).

Efficiency of N workers = (cells_per_min(N) / cells_per_min(1)) / N, a ratio measured in
the same run (1.0 = perfect scaling). The results of all cases must be identical (checked).

An IIN is needed but its accuracy is irrelevant to speed: the shipped one if present,
else an untrained LSTM of the default size saved to a temporary directory.

    python benchmarks/bench_densities.py [--steps 1200] [--densities 200,400,800,1200]
        [--seeds 1001,1002] [--workers 1,2] [--backend local|ray] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _iin(tmp: Path) -> Path:
    from charsim.iin.model import IINNet, IINSpec, save_iin, shipped_iin_path

    shipped = shipped_iin_path("lstm")
    if shipped.is_file():
        return shipped
    import torch

    torch.manual_seed(0)
    return save_iin(IINNet(IINSpec()), tmp / "iin")


def run_case(workers: int, args: argparse.Namespace, iin: Path, tmp: Path) -> dict:
    import pandas as pd

    out = tmp / f"sweep_w{workers}"
    cmd = [sys.executable, "-m", "charsim", "eval", "densities", "--densities", args.densities,
           "--seeds", args.seeds, "--steps", str(args.steps), "--iin", str(iin), "--workers",
           str(workers), "--backend", args.backend, "--out", str(out), "-q"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"case workers={workers} failed:\n{proc.stdout}\n{proc.stderr}")
    res = pd.read_parquet(out / "results.parquet")
    return {"workers": workers, "backend": args.backend, "cells": len(res), "wall_s": wall,
            "cells_per_min": 60.0 * len(res) / wall, "cell_busy_s": float(res.wall_time_s.sum()),
            "results": res.drop(columns=["wall_time_s"])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--densities", default="200,400,800,1200")
    ap.add_argument("--seeds", default="1001,1002")
    ap.add_argument("--workers", default="1,2", help="comma list; the first is the baseline")
    ap.add_argument("--backend", default="local")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    counts = [int(w) for w in args.workers.split(",")]
    with tempfile.TemporaryDirectory(prefix="bench_densities_") as d:
        tmp = Path(d)
        iin = _iin(tmp)
        cases = [run_case(w, args, iin, tmp) for w in counts]
    base = cases[0]
    identical = all(c["results"].equals(base["results"]) for c in cases[1:])
    print(f"{'backend':8} {'workers':>7} {'cells':>5} {'wall s':>8} {'cells/min':>9} "
          f"{'busy s':>8} {'speed-up':>8} {'efficiency':>10}")
    rows = []
    for c in cases:
        speedup = c["cells_per_min"] / base["cells_per_min"]
        eff = speedup / (c["workers"] / base["workers"])
        rows.append({k: v for k, v in c.items() if k != "results"} | {"speedup": speedup,
                                                                     "efficiency": eff})
        print(f"{c['backend']:8} {c['workers']:7d} {c['cells']:5d} {c['wall_s']:8.1f} "
              f"{c['cells_per_min']:9.2f} {c['cell_busy_s']:8.1f} {speedup:8.2f} {eff:10.2f}")
    print(f"\nresults identical across worker counts: {identical}")
    print(f"cpu cores: {os.cpu_count()}; load average at the end: "
          f"{', '.join(f'{x:.2f}' for x in os.getloadavg())} (a busy machine lowers efficiency)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cases": rows, "identical": identical, "steps": args.steps,
                       "densities": args.densities, "seeds": args.seeds,
                       "cpu_count": os.cpu_count(), "loadavg": os.getloadavg()}, f, indent=2)
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
