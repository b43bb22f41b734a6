"""Parallel scaling of dataset generation and density sweeps: local workers vs Ray.

Each case runs the *same* job from scratch in a fresh ``python -m charsim`` process, so
every case pays the same interpreter, model and (for N > 1) worker or Ray start-up:

- ``data generate``: EPISODES episodes of EPISODE_S simulated seconds (the scenario's
  controller, the shipped policy), with ``--workers 1``, ``--workers 2`` and
  ``--backend ray --workers 2`` (a local 2-CPU Ray instance on loopback, started and
  stopped by the command) -> episodes/min;
- ``eval densities``: the same sweep cells (``benchmarks/bench_densities.py``'s case) with
  1 and 2 local workers and on Ray -> cells/min.

Efficiency of a case with N CPUs = (rate(N) / rate(1 worker)) / N, a ratio within one run
(1.0 = perfect scaling). Every case's output must equal the 1-worker output (checked: the
datasets and the sweep results do not depend on the backend or the worker count).

    python benchmarks/bench_parallel.py [--episodes 4] [--episode-s 60] [--sweep-steps 600]
        [--skip-sweep] [--json out.json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CASES = [("local", 1), ("local", 2), ("ray", 2)]


def _bench_densities():  # noqa: ANN202 - the sibling benchmark module
    spec = importlib.util.spec_from_file_location("bench_densities",
                                                  Path(__file__).with_name("bench_densities.py"))
    mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def data_case(backend: str, workers: int, args: argparse.Namespace, tmp: Path) -> dict:
    import pandas as pd

    out = tmp / f"data_{backend}_{workers}.parquet"
    cmd = [sys.executable, "-m", "charsim", "data", "generate", "-n", str(args.episodes),
           "--seed", "1", "--density", args.densities, "--episode-s", str(args.episode_s),
           "--workers", str(workers), "--backend", backend, "-q", "-o", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"data case {backend}/{workers} failed:\n{proc.stdout}\n{proc.stderr}")
    return {"job": "data generate", "backend": backend, "workers": workers,
            "units": args.episodes, "wall_s": wall, "per_min": 60.0 * args.episodes / wall,
            "frame": pd.read_parquet(out)}


def sweep_case(backend: str, workers: int, args: argparse.Namespace, iin: Path, tmp: Path,
               bd) -> dict:  # noqa: ANN001 - the bench_densities module
    ns = argparse.Namespace(steps=args.sweep_steps, densities=args.sweep_densities,
                            seeds=args.sweep_seeds, backend=backend)
    c = bd.run_case(workers, ns, iin, tmp / f"sweep_{backend}")
    return {"job": "eval densities", "backend": backend, "workers": workers, "units": c["cells"],
            "wall_s": c["wall_s"], "per_min": c["cells_per_min"], "frame": c["results"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--episode-s", type=float, default=60.0)
    ap.add_argument("--densities", default="400,800")
    ap.add_argument("--sweep-steps", type=int, default=600)
    ap.add_argument("--sweep-densities", default="400,800")
    ap.add_argument("--sweep-seeds", default="1001,1002")
    ap.add_argument("--skip-sweep", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    bd = _bench_densities()
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="bench_parallel_") as d:
        tmp = Path(d)
        for backend, w in CASES:
            rows.append(data_case(backend, w, args, tmp))
        if not args.skip_sweep:
            iin = bd._iin(tmp)  # noqa: SLF001
            for backend, w in CASES:
                (tmp / f"sweep_{backend}").mkdir(exist_ok=True)
                rows.append(sweep_case(backend, w, args, iin, tmp, bd))
    identical = True
    print(f"{'job':15} {'backend':7} {'workers':>7} {'units':>5} {'wall s':>7} {'per min':>8} "
          f"{'speed-up':>8} {'efficiency':>10} {'same output':>11}")
    out_rows = []
    for r in rows:
        base = next(b for b in rows if b["job"] == r["job"] and b["workers"] == 1)
        same = r["frame"].equals(base["frame"])
        identical &= same
        speedup = r["per_min"] / base["per_min"]
        eff = speedup / r["workers"]
        out_rows.append({k: v for k, v in r.items() if k != "frame"}
                        | {"speedup": speedup, "efficiency": eff, "same_output": same})
        print(f"{r['job']:15} {r['backend']:7} {r['workers']:7d} {r['units']:5d} {r['wall_s']:7.1f} "
              f"{r['per_min']:8.2f} {speedup:8.2f} {eff:10.2f} {str(same):>11}")
    print(f"\nunits: episodes ({args.episodes} x {args.episode_s:g} s) for data generate, cells "
          f"for eval densities; outputs identical across backends and workers: {identical}")
    print(f"cpu cores: {os.cpu_count()}; load average at the end: "
          f"{', '.join(f'{x:.2f}' for x in os.getloadavg())} (a busy machine lowers efficiency)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cases": out_rows, "identical": identical, "args": vars(args),
                       "cpu_count": os.cpu_count(), "loadavg": os.getloadavg()}, f, indent=2)
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
