"""The online IIN in float32 and in bfloat16 (``inference.precision``): speed and accuracy.

    python benchmarks/bench_iin_precision.py [--data HELD.parquet] [--steps 3000] [--density 800] [--json out.json]

Two comparisons, each measured within this run:

1. **Held-out trajectories through the online path.** Every trajectory of a dataset
   (``--data``; by default 6 episodes that ``charsim data generate --seed 4242`` writes to a
   temporary directory, a seed the shipped IIN was not trained on) is fed step by step to
   :class:`~charsim.iin.online.OnlineIIN`, all trajectories at once (they start together
   and end at their own length), once per precision: the accuracy of the final estimate
   and after 10, 100 and 200 steps, the differences between the two precisions' estimates,
   and the CPU time of the updates.
2. **A whole run.** The shipped default scenario (online IIN on, every vehicle observed;
   what ``charsim run`` runs) at ``--density`` for ``--steps`` steps, same seed, each run
   in its own process, ``--rounds`` per precision alternated: the run's time, the online
   IIN's own share of it (its updates timed inside the run), and how far the two
   precisions' per-step estimates differ (the traffic is the same: inference drives
   nothing).

One torch thread, NumPy's BLAS on one thread. bfloat16 pays only on a CPU with native
bfloat16 products (AVX512-BF16, AMX): the script prints whether torch's oneDNN sees one.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads its BLAS
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402

from charsim.iin.data import read_pairs  # noqa: E402
from charsim.iin.model import load_iin, shipped_iin_path  # noqa: E402
from charsim.iin.online import OnlineIIN  # noqa: E402

PRECISIONS = ("float32", "bfloat16")
CHARSIM = [sys.executable, "-m", "charsim"]
DEFAULT_SCENARIO = Path(__file__).resolve().parents[1] / "charsim" / "scenarios" / "default.yaml"


def native_bf16() -> bool:
    """Does torch's oneDNN run bfloat16 products natively on this CPU?"""
    fn = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    try:
        return bool(fn()) if fn is not None else False
    except Exception:  # an older torch without the query
        return False


def online_pass(net, ts, precision: str) -> tuple[np.ndarray, dict[int, tuple], float]:  # noqa: ANN001
    """Feed every trajectory of ``ts`` through one OnlineIIN: (final ĉ_mu per trajectory,
    {steps: (trajectories still running, their ĉ_mu)}, CPU seconds of the updates)."""
    flags = ts.decision_flags(net.spec.decision_repeat) if net.spec.uses_decisions else None
    n = len(ts)
    on = OnlineIIN(net, capacity=n, precision=precision)
    final = np.zeros((n, net.n))
    at: dict[int, tuple] = {}
    cpu = 0.0
    for t in range(int(ts.lengths.max())):
        live = np.flatnonzero(ts.lengths > t)
        rows = ts.starts[live] + t
        ids = [str(i) for i in live]
        dec = None if flags is None else flags[rows]
        t0 = time.process_time()
        mu, _ = on.update(ids, ts.x[rows], dec)
        cpu += time.process_time() - t0
        final[live] = mu
        if t + 1 in (10, 100, 200):
            at[t + 1] = (live, mu.copy())
    return final, at, cpu


def held_out(data: Path) -> dict:
    net = load_iin(shipped_iin_path("lstm"))
    ts = read_pairs(data)
    space = net.spec.space()
    out: dict = {"trajectories": len(ts), "rows": ts.rows}
    finals = {}
    for p in PRECISIONS:
        final, at, cpu = online_pass(net, ts, p)
        finals[p] = final
        acc = space.accuracy(ts.mu, final)
        out[p] = {"cpu_s": cpu, "accuracy_final": float(acc.mean()),
                  **{f"accuracy_after_{k}": float(space.accuracy(ts.mu[live], mu).mean())
                     for k, (live, mu) in at.items()}}
    d = np.abs(finals["float32"] - finals["bfloat16"])
    out["final_abs_diff_mean"], out["final_abs_diff_max"] = float(d.mean()), float(d.max())
    out["cpu_ratio_float32_over_bfloat16"] = out["float32"]["cpu_s"] / out["bfloat16"]["cpu_s"]
    return out


def one_run(precision: str, steps: int, density: float, seed: int, out: Path) -> None:
    """One run of the shipped default scenario in this process (the ``--one-run`` child):
    its wall time, the online IIN's own time, the estimates (``out``.parquet) -> ``out``."""
    from charsim.config import load_config, override
    from charsim.pipeline import build_session

    cfg = override(load_config(DEFAULT_SCENARIO), **{
        "inference.enabled": True, "inference.precision": precision, "demand.density": density,
        "sim.steps": steps, "sim.seed": seed})
    session = build_session(cfg, record=True)
    live = session.hooks["inference"]
    update, spent = live.online.update, [0.0, 0]

    def timed(*a, **kw):  # noqa: ANN002, ANN003, ANN202
        t0 = time.perf_counter()
        r = update(*a, **kw)
        spent[0] += time.perf_counter() - t0
        spent[1] += len(a[0])
        return r

    live.online.update = timed
    try:
        t0 = time.perf_counter()
        session.run()
        wall = time.perf_counter() - t0
        est = live.estimates_frame()
        acc = live.summary(session).get("accuracy_mean")
    finally:
        session.close()
    est.to_parquet(out.with_suffix(".parquet"))
    out.write_text(json.dumps({"wall_s": wall, "iin_s": spent[0], "vehicle_steps": spent[1],
                               "accuracy_mean": acc}))


def whole_run(tmp: Path, steps: int, density: float, seed: int, rounds: int) -> dict:
    """``rounds`` runs per precision, alternated, each in its own process."""
    out: dict = {"steps": steps, "density": density, "seed": seed, "rounds": rounds}
    runs: dict[str, list[dict]] = {p: [] for p in PRECISIONS}
    for r in range(rounds):
        for p in PRECISIONS:
            res = tmp / f"run_{p}_{r}.json"
            subprocess.run([sys.executable, __file__, "--one-run", p, "--steps", str(steps),
                            "--density", str(density), "--seed", str(seed), "--json", str(res)],
                           check=True)
            runs[p].append(json.loads(res.read_text()))
    for p in PRECISIONS:
        out[p] = {"wall_s": min(r["wall_s"] for r in runs[p]), "iin_s": min(r["iin_s"] for r in runs[p]),
                  "accuracy_mean": runs[p][0]["accuracy_mean"], "vehicle_steps": runs[p][0]["vehicle_steps"]}
        out[p]["iin_us_per_vehicle_step"] = 1e6 * out[p]["iin_s"] / max(out[p]["vehicle_steps"], 1)
    out["rounds_iin_ratio"] = [f["iin_s"] / g["iin_s"] for f, g in zip(runs["float32"], runs["bfloat16"])]
    out["rounds_wall_ratio"] = [f["wall_s"] / g["wall_s"] for f, g in zip(runs["float32"], runs["bfloat16"])]
    a = pd.read_parquet(tmp / "run_float32_0.parquet")
    b = pd.read_parquet(tmp / "run_bfloat16_0.parquet")
    cols = [c for c in a.columns if c.startswith("c_mu_hat")]
    if len(a) != len(b) or not (a["vehicle_id"].to_numpy() == b["vehicle_id"].to_numpy()).all():
        raise SystemExit("the two runs observed different vehicles: not the same traffic")
    d = np.abs(a[cols].to_numpy() - b[cols].to_numpy()).max(axis=1)
    fa, fb = a.groupby("vehicle_id")[cols].last(), b.groupby("vehicle_id")[cols].last()
    fd = np.abs(fa.to_numpy() - fb.loc[fa.index].to_numpy()).max(axis=1)
    out.update({"vehicles": len(fa),
                "step_abs_diff_mean": float(d.mean()), "step_abs_diff_max": float(d.max()),
                "step_share_over_0.01": float((d > 0.01).mean()),
                "final_abs_diff_mean": float(fd.mean()), "final_abs_diff_max": float(fd.max()),
                "iin_ratio_float32_over_bfloat16": out["float32"]["iin_s"] / out["bfloat16"]["iin_s"],
                "wall_ratio_float32_over_bfloat16": out["float32"]["wall_s"] / out["bfloat16"]["wall_s"]})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="held-out dataset [default: generate 6 episodes, seed 4242]")
    ap.add_argument("--steps", type=int, default=3000, help="steps of the whole run [steps]")
    ap.add_argument("--density", type=float, default=800.0, help="the whole run's density [veh/h per entry]")
    ap.add_argument("--seed", type=int, default=3, help="the whole run's seed")
    ap.add_argument("--rounds", type=int, default=2, help="whole runs per precision, alternated")
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--one-run", default=None, choices=PRECISIONS, help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.one_run:
        one_run(args.one_run, args.steps, args.density, args.seed, Path(args.json))
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench_iin_precision_"))
    try:
        print(f"native bfloat16 products on this CPU (oneDNN): {'yes' if native_bf16() else 'no'}")
        data = Path(args.data) if args.data else tmp / "held.parquet"
        if args.data is None:
            subprocess.run([*CHARSIM, "data", "generate", "-n", "6", "--seed", "4242", "-o", str(data),
                            "--density", "400,800", "-j", "2", "-q", "--controller", "policy"],
                           check=True, stdout=subprocess.DEVNULL)
        h = held_out(data)
        print(f"\n1. held-out trajectories through the online IIN: {h['trajectories']} trajectories, "
              f"{h['rows']} vehicle-steps ({data})")
        print(f"{'precision':>10} {'CPU s':>7} {'final acc.':>11} {'after 10':>9} {'after 100':>10} {'after 200':>10}")
        for p in PRECISIONS:
            r = h[p]
            print(f"{p:>10} {r['cpu_s']:7.2f} {r['accuracy_final']:11.5f} {r['accuracy_after_10']:9.5f} "
                  f"{r['accuracy_after_100']:10.5f} {r['accuracy_after_200']:10.5f}")
        print(f"final ĉ_mu, |float32 - bfloat16|: mean {h['final_abs_diff_mean']:.1e}, max "
              f"{h['final_abs_diff_max']:.1e}; CPU float32 / bfloat16: {h['cpu_ratio_float32_over_bfloat16']:.2f}x")
        w = whole_run(tmp, args.steps, args.density, args.seed, args.rounds)
        print(f"\n2. the shipped default scenario, density {args.density:g}, {args.steps} steps, "
              f"seed {args.seed}, {args.rounds} rounds alternated (best of each): {w['vehicles']} "
              f"vehicles, {w['float32']['vehicle_steps']} vehicle-steps inferred")
        for p in PRECISIONS:
            r = w[p]
            print(f"{p:>10} run {r['wall_s']:6.1f} s, of it the online IIN {r['iin_s']:5.2f} s "
                  f"({r['iin_us_per_vehicle_step']:.1f} us per vehicle-step); accuracy of the "
                  f"controlled vehicles {r['accuracy_mean']:.4f}")
        print(f"per-step ĉ_mu, |float32 - bfloat16|: mean {w['step_abs_diff_mean']:.1e}, max "
              f"{w['step_abs_diff_max']:.2f} ({100 * w['step_share_over_0.01']:.1f}% of vehicle-steps "
              f"over 0.01); final per vehicle: mean {w['final_abs_diff_mean']:.1e}, max "
              f"{w['final_abs_diff_max']:.2f}")
        print(f"float32 / bfloat16: online IIN {w['iin_ratio_float32_over_bfloat16']:.2f}x, "
              f"whole run {w['wall_ratio_float32_over_bfloat16']:.2f}x (per round: IIN "
              f"{', '.join(f'{x:.2f}' for x in w['rounds_iin_ratio'])}; run "
              f"{', '.join(f'{x:.2f}' for x in w['rounds_wall_ratio'])})")
        if args.json:
            Path(args.json).write_text(json.dumps({"native_bf16": native_bf16(), "held_out": h,
                                                   "whole_run": w}, indent=2) + "\n")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
