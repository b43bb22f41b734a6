"""Online IIN cost per vehicle-step: carried state vs recomputing the sequence.

    python benchmarks/bench_iin.py [--model DIR] [--json out.json]

For 1, 10, 100 and 500 vehicles, times one :meth:`OnlineIIN.update` (one batched LSTM
step for all vehicles, the running average included) and, as the baseline measured in
the same run, recomputing each vehicle's whole sequence of ``history`` steps with the
same network (what an IIN without carried state would do every step). A net that takes
decision flags gets one decision per vehicle every ``decision_repeat`` steps, the
vehicles' schedules staggered (a net with policy inputs runs its policy on those). One
torch thread,
best of ``repeats`` rounds of ``steps`` steps. Goal: <= 10 us per vehicle-step at 100
vehicles, and constant in trajectory length (checked by timing the update after 10 and
after 1000 steps of history).

A second baseline, also measured here: the same network's step through torch
(:meth:`IINNet.step`, state carried, no slot bookkeeping) — what the online path cost
before it ran the NumPy :class:`~charsim.iin.kernel.StepKernel`. NumPy's BLAS is held to one
thread like torch's, so both sides get one core.

The last column is the online update with ``inference.precision: bfloat16`` (the kernel's
big products in bfloat16), timed in the same run; the goal is read from the default,
float32. ``bench_iin_precision.py`` compares the two precisions' accuracy and whole runs.

A last, informative line times 100 vehicles in a run's mix: three in four of them SUMO's
drivers, which a run flags as deciding at every step (:data:`RUN_MIX`), so the policy runs
at its anchors for them every step.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads its BLAS: one core, like torch
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path

import numpy as np  # noqa: E402
import torch  # noqa: E402

from charsim.iin.model import IINNet, IINSpec, load_iin, shipped_iin_path  # noqa: E402
from charsim.iin.online import OnlineIIN  # noqa: E402

RUN_MIX = 0.75
"""Share of the vehicles deciding at every step in the run's-mix case: SUMO's drivers were
116,457 of 155,017 vehicle-steps of the shipped default scenario at density 800."""


def _net(model: str | None) -> IINNet:
    path = Path(model) if model else shipped_iin_path("lstm")
    if path.exists():
        return load_iin(path)
    return IINNet(IINSpec()).eval()  # same architecture as the shipped default, untrained


def decisions(net: IINNet, n: int, t: int, every_step: float = 0.0) -> np.ndarray | None:
    """Decision flags of ``n`` vehicles at step ``t`` for a net that takes them: one
    decision every ``decision_repeat`` steps, the vehicles' schedules staggered; the last
    ``every_step`` share of the vehicles decides at every step (SUMO's drivers in a run:
    every step of theirs is an action they took)."""
    rep = net.spec.decision_repeat
    if rep <= 0:
        return None
    flags = (np.arange(n) + t) % rep == 0
    flags[n - round(every_step * n):] = True
    return flags


def time_online(net: IINNet, n: int, steps: int, warm: int, repeats: int,
                precision: str = "float32", every_step: float = 0.0) -> float:
    """Seconds per update of ``n`` vehicles after ``warm`` steps of history."""
    rng = np.random.default_rng(0)
    ids = [f"v{i}" for i in range(n)]
    on = OnlineIIN(net, capacity=n, precision=precision)
    x = rng.standard_normal((n, net.spec.in_dim)).astype(np.float32)
    flags = [decisions(net, n, t, every_step) for t in range(max(net.spec.decision_repeat, 1))]
    for t in range(warm):
        on.update(ids, x, flags[t % len(flags)])
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for t in range(steps):
            on.update(ids, x, flags[t % len(flags)])
        best = min(best, (time.perf_counter() - t0) / steps)
    return best


def time_torch_step(net: IINNet, n: int, steps: int, repeats: int) -> float:
    """Seconds per step of ``n`` vehicles through torch's :meth:`IINNet.step`, state carried."""
    x = torch.randn(n, net.spec.in_dim)
    flags = [decisions(net, n, t) for t in range(max(net.spec.decision_repeat, 1))]
    flags_t = [None if f is None else torch.from_numpy(f) for f in flags]
    best = float("inf")
    with torch.inference_mode():
        _, _, state = net.step(x, decision=flags_t[0])
        for _ in range(repeats):
            t0 = time.perf_counter()
            for t in range(steps):
                mu, sg, state = net.step(x, state, decision=flags_t[t % len(flags_t)])
            best = min(best, (time.perf_counter() - t0) / steps)
    return best


def time_recompute(net: IINNet, n: int, history: int, steps: int, repeats: int) -> float:
    """Seconds per step when each step reruns the whole ``history`` of ``n`` vehicles."""
    x = torch.randn(n, history, net.spec.in_dim)
    dec = None
    if net.spec.decision_repeat > 0:
        dec = torch.from_numpy(np.stack([decisions(net, n, t) for t in range(history)], axis=1))
    best = float("inf")
    with torch.inference_mode():
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(steps):
                mu, sg, _ = net(x, decision=dec)
                _ = mu.mean(dim=1), sg.mean(dim=1)
            best = min(best, (time.perf_counter() - t0) / steps)
    return best


def gemm_shapes(net: IINNet, n: int) -> list[tuple[int, int, int]]:
    """(rows, inner, cols) of every matrix product one online step of ``n`` vehicles runs
    in the NumPy kernel: the layers before the head and the head for every vehicle, the
    frozen policy's layers at its K anchors for the vehicles deciding at this step (one
    in ``decision_repeat``, the schedules staggered)."""
    kern = OnlineIIN(net, capacity=1).kernel
    shapes = [(n, w.shape[0], w.shape[1]) for w, _, _ in kern.net_layers]
    shapes += [(n, w.shape[0], w.shape[1]) for w, _ in kern.head]
    if kern.n_pol:
        dec = decisions(net, n, 0)
        m = int(dec.sum()) if dec is not None else n
        shapes.append((m, kern.pol_w0o.shape[0], kern.pol_w0o.shape[1]))
        shapes += [(m * kern.k, w.shape[0], w.shape[1]) for w, _ in kern.pol_rest]
    return shapes


def time_gemms(shapes: list[tuple[int, int, int]], steps: int, repeats: int) -> float:
    """Seconds per step of the matrix products alone (float32, NumPy's BLAS on one core):
    the floor of the kernel's step for this net (everything else it does is on top)."""
    rng = np.random.default_rng(0)
    ops = [(rng.standard_normal((m, k)).astype(np.float32),
            rng.standard_normal((k, c)).astype(np.float32)) for m, k, c in shapes]
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            for a, b in ops:
                a @ b
        best = min(best, (time.perf_counter() - t0) / steps)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="IIN model [default: shipped LSTM]")
    ap.add_argument("--history", type=int, default=200, help="trajectory length of the baseline [steps]")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    net = _net(args.model)
    rows = []
    print(f"IIN {net.spec.arch} hidden {net.spec.hidden} layers {net.spec.layers}, 1 torch thread; "
          f"baseline: recompute {args.history} steps")
    print(f"{'vehicles':>8} {'online us/veh-step':>19} {'after 1000 steps':>17} "
          f"{'recompute us/veh-step':>22} {'speed-up':>9} {'torch step us/veh-step':>23} {'kernel gain':>12} "
          f"{'bfloat16 us/veh-step':>21}")
    for n in (1, 10, 100, 500):
        steps = 200 if n <= 100 else 50
        on = time_online(net, n, steps, warm=10, repeats=args.repeats)
        on_long = time_online(net, n, steps, warm=1000, repeats=args.repeats)
        rc = time_recompute(net, n, args.history, max(steps // 20, 3), max(args.repeats // 2, 2))
        ts = time_torch_step(net, n, steps, args.repeats)
        bf = time_online(net, n, steps, warm=10, repeats=args.repeats, precision="bfloat16")
        row = {"vehicles": n, "online_us_per_vehicle_step": 1e6 * on / n,
               "online_after_1000_us_per_vehicle_step": 1e6 * on_long / n,
               "recompute_us_per_vehicle_step": 1e6 * rc / n, "speedup": rc / on,
               "torch_step_us_per_vehicle_step": 1e6 * ts / n, "kernel_gain": ts / on,
               "bfloat16_us_per_vehicle_step": 1e6 * bf / n, "bfloat16_gain": on / bf}
        rows.append(row)
        print(f"{n:8d} {row['online_us_per_vehicle_step']:19.2f} "
              f"{row['online_after_1000_us_per_vehicle_step']:17.2f} "
              f"{row['recompute_us_per_vehicle_step']:22.2f} {row['speedup']:8.1f}x "
              f"{row['torch_step_us_per_vehicle_step']:23.2f} {row['kernel_gain']:11.2f}x "
              f"{row['bfloat16_us_per_vehicle_step']:21.2f}")
    at100 = next(r for r in rows if r["vehicles"] == 100)
    ok = at100["online_us_per_vehicle_step"] <= 10.0
    print(f"goal <= 10 us per vehicle-step at 100 vehicles: "
          f"{at100['online_us_per_vehicle_step']:.2f} us -> {'met' if ok else 'NOT met'}")
    print(f"with inference.precision: bfloat16 (not the default): "
          f"{at100['bfloat16_us_per_vehicle_step']:.2f} us ({at100['bfloat16_gain']:.2f}x float32's)")
    # a run's mix: SUMO's drivers are 3 in 4 of the vehicles observed and decide every step
    mix = {p: 1e6 * time_online(net, 100, 200, 10, args.repeats, p, RUN_MIX) / 100
           for p in ("float32", "bfloat16")}
    print(f"at 100 vehicles with a run's mix ({RUN_MIX:.0%} of them SUMO drivers, deciding every "
          f"step): {mix['float32']:.2f} us per vehicle-step, bfloat16 {mix['bfloat16']:.2f} us "
          f"(informative; the goal is the case above)")
    # the step's matrix products alone, timed in this run: how much of the 10 us they take
    shapes = gemm_shapes(net, 100)
    gemm_s = time_gemms(shapes, 200, args.repeats)
    flops = sum(2 * m * k * c for m, k, c in shapes)
    floor = {"shapes": shapes, "us_per_vehicle_step": 1e6 * gemm_s / 100,
             "gflops": flops / gemm_s / 1e9,
             "share_of_online": gemm_s / (at100["online_us_per_vehicle_step"] * 1e-6 * 100)}
    print(f"its matrix products alone at 100 vehicles ({len(shapes)} float32 GEMMs, "
          f"{flops / 1e6:.1f} MFLOP per step): {floor['us_per_vehicle_step']:.2f} us per "
          f"vehicle-step at {floor['gflops']:.0f} GFLOPS, "
          f"{100 * floor['share_of_online']:.0f}% of the online step")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "goal_met": ok, "gemm_floor": floor,
                                               "run_mix_us_per_vehicle_step": mix},
                                              indent=2) + "\n")


if __name__ == "__main__":
    main()
