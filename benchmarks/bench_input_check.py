"""Cost of refusing NaN/inf in the online IIN's per-step update (issue 23).

``OnlineIIN.update`` checks every step's pairs with :func:`charsim.iin.data.checked_pairs`
(one dot product). This times ``update`` with the check and with it replaced by the
identity (interleaved, same run), and the check alone on the same shape, at several
vehicle counts. Goal: the check costs at most 5 % of an update at 100 vehicles.

    python benchmarks/bench_input_check.py [--steps 300] [--repeats 3]
"""

from __future__ import annotations

import os

# one BLAS thread, as in the simulation loop (many small matrices; threads only contend)
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import time  # noqa: E402
import timeit  # noqa: E402

import numpy as np  # noqa: E402

import charsim.iin.online as online_mod  # noqa: E402
from charsim.iin.data import checked_pairs  # noqa: E402
from charsim.iin.model import load_iin, shipped_iin_path  # noqa: E402
from charsim.iin.online import OnlineIIN  # noqa: E402


def _time(net, n: int, steps: int, check: bool) -> float:  # noqa: ANN001
    online_mod.checked_pairs = checked_pairs if check else (lambda x, where: x)
    try:
        o = OnlineIIN(net)
        ids = [f"v{i}" for i in range(n)]
        rng = np.random.default_rng(0)
        x = rng.normal(size=(steps, n, net.spec.in_dim)).astype(np.float32)
        kw = {"decision": np.ones(n, dtype=bool)} if net.spec.uses_decisions else {}
        for t in range(10):
            o.update(ids, x[t], **kw)
        t0 = time.perf_counter()
        for t in range(steps):
            o.update(ids, x[t], **kw)
        return (time.perf_counter() - t0) / steps
    finally:
        online_mod.checked_pairs = checked_pairs


def _time_check(n: int, d: int, number: int = 2000, repeats: int = 5) -> float:
    x = np.random.default_rng(0).normal(size=(n, d)).astype(np.float32)
    return min(timeit.repeat(lambda: checked_pairs(x, "bench"), number=number, repeat=repeats)) / number


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    net = load_iin(shipped_iin_path("lstm"))
    print(f"{'vehicles':>8} {'update [us]':>12} {'w/o check [us]':>15} {'check alone [us]':>17} "
          f"{'check share':>12}")
    share100 = None
    for n in (1, 10, 100):
        w, wo = [], []
        for _ in range(args.repeats):  # interleaved: load drifts hit both alike
            w.append(_time(net, n, args.steps, True))
            wo.append(_time(net, n, args.steps, False))
        a, b = 1e6 * min(w), 1e6 * min(wo)
        c = 1e6 * _time_check(n, net.spec.in_dim)
        print(f"{n:8d} {a:12.1f} {b:15.1f} {c:17.2f} {c / a:12.1%}")
        if n == 100:
            share100 = c / a
    assert share100 is not None
    print(f"goal: the check is <= 5 % of an update at 100 vehicles: {share100:.1%} -> "
          f"{'met' if share100 <= 0.05 else 'NOT met'}")


if __name__ == "__main__":
    main()
