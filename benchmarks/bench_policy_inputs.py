"""What the policy residuals of ``policy_inputs`` add to the online IIN step.

    python benchmarks/bench_policy_inputs.py [--anchors 9] [--repeat 5]

An IIN trained with ``policy_inputs: K`` (and the pilot ``scripts/pilot_policy_inputs.py``)
gets the residuals ã − Π(õ_d, c_j) of the shipped policy at K anchor characters, Π
evaluated at each decision step (every ``repeat``-th step) and held in between
(``python benchmarks/bench_iin.py --model RUN`` times such a net whole). Measured here, one thread, for 1 and 100
vehicles: the shipped online update (:meth:`OnlineIIN.update`, the baseline) and the
policy's K evaluations per vehicle in NumPy (first layer split into the observation part,
computed once, and a constant per anchor); the pilot's average step is then baseline +
policy / repeat, the "pilot step" column (the residual itself and the wider first encoder layer are a few
thousand multiply-adds more and not counted). Reported as ratios to the baseline.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

from charsim.iin.model import load_iin, shipped_iin_path  # noqa: E402
from charsim.iin.online import OnlineIIN  # noqa: E402
from charsim.policy.controller import load_policy  # noqa: E402


def best_of(fn, steps: int = 200, repeats: int = 5) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        best = min(best, (time.perf_counter() - t0) / steps)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--anchors", type=int, default=9)
    ap.add_argument("--repeat", type=int, default=5, help="simulation steps per decision")
    args = ap.parse_args()
    torch.set_num_threads(1)
    net = load_iin(shipped_iin_path("lstm"))
    actor = load_policy(None).policy.actor
    lin = [m for m in actor.latent_pi if isinstance(m, nn.Linear)] + [actor.mu]
    w = [m.weight.detach().numpy().astype(np.float32) for m in lin]
    b = [m.bias.detach().numpy().astype(np.float32) for m in lin]
    obs = net.spec.obs_dim
    rng = np.random.default_rng(0)
    anchors = rng.random((args.anchors, w[0].shape[1] - obs)).astype(np.float32)
    h_c = anchors @ w[0][:, obs:].T  # (K, 256), a constant per anchor
    w0o, w1t, w2t = np.ascontiguousarray(w[0][:, :obs].T), np.ascontiguousarray(w[1].T), np.ascontiguousarray(w[2].T)
    print(f"policy residuals at {args.anchors} anchors, one decision every {args.repeat} steps")
    print(f"{'vehicles':>8} {'update us/veh':>14} {'policy us/veh/decision':>23} {'pilot step / shipped':>21}")
    for n in (1, 100):
        x = rng.standard_normal((n, net.spec.in_dim)).astype(np.float32)
        ids = [f"v{i}" for i in range(n)]
        on = OnlineIIN(net, capacity=n)
        on.update(ids, x)
        t_upd = best_of(lambda: on.update(ids, x))
        o = x[:, :obs]

        def policy() -> np.ndarray:
            h0 = o @ w0o + b[0]                                      # (n, 256)
            h1 = np.maximum(h0[:, None, :] + h_c[None], 0.0)         # (n, K, 256)
            h2 = np.maximum(h1 @ w1t + b[1], 0.0)
            return np.tanh(h2 @ w2t + b[2])                          # (n, K, 2)

        t_pol = best_of(policy)
        ratio = (t_upd + t_pol / args.repeat) / t_upd
        print(f"{n:8d} {t_upd / n * 1e6:14.2f} {t_pol / n * 1e6:23.2f} {ratio:21.2f}")


if __name__ == "__main__":
    main()
