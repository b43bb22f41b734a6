"""The measured bar of a shipped IIN, on a held-out dataset (``charsim eval iin``).

- Paper accuracy 1 - ||c_mu - ĉ_mu||^2 / N of windows of l = 10, 100, 200 steps (mean and
  3 std over ``n`` >= 1000 inferences), sigma_test = 0; goal >= 0.97 at l = 200 and
  increasing with l.
- MSE of ĉ_mu at l = 200 <= 0.35 x that of the prior-mean guess; R^2 per component.
- Robustness: accuracy over sigma_test in {0, 0.05, 0.1, 0.2} (paper Figure 2's shape).
- The error of ĉ_sigma against the prior guess (meaningful on ``sampled``-mode data, where
  c_sigma shows in behaviour).
"""

from __future__ import annotations

from typing import Any

from charsim.iin.data import TrajectorySet
from charsim.iin.infer import evaluate
from charsim.iin.model import IINNet

LENGTHS = (10, 100, 200)
NOISES = (0.0, 0.05, 0.1, 0.2)
BAR_ACCURACY = 0.97
BAR_MSE_RATIO = 0.35


def iin_report(net: IINNet, ts: TrajectorySet, n: int = 2000, lengths: tuple[int, ...] = LENGTHS,
               noises: tuple[float, ...] = NOISES, robust_length: int = 100, seed: int = 0,
               progress: Any = None) -> dict[str, Any]:
    """Everything the IIN bar needs, as one JSON-able dict."""
    jobs = len(lengths) + len(noises)
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, jobs)

    by_l = []
    for ln in lengths:
        by_l.extend(evaluate(net, ts, [ln], n=n, noise=0.0, seed=seed))
        tick()
    robust = []
    for s in noises:
        robust.extend(evaluate(net, ts, [robust_length], n=n, noise=s, seed=seed))
        tick()
    last = by_l[-1]
    accs = [r["accuracy_mean"] for r in by_l]
    bar = {
        f"accuracy_l{last['l']}>={BAR_ACCURACY}": last["accuracy_mean"] >= BAR_ACCURACY,
        "accuracy_increasing_with_l": all(b > a for a, b in zip(accs, accs[1:])),
        f"mse_ratio_l{last['l']}<={BAR_MSE_RATIO}": (last["mse_ratio"] or 1e9) <= BAR_MSE_RATIO,
        "c1_best_r2": last["r2"][0] == max(last["r2"]),
        "inferences>=1000": all(r["n"] >= 1000 for r in by_l),
    }
    return {
        "arch": net.spec.arch,
        "trajectories": len(ts),
        "inferences_per_cell": n,
        "seed": seed,
        "by_length": by_l,
        "robustness_length": robust_length,
        "robustness": robust,
        "bar": bar,
        "bar_met": all(v for k, v in bar.items() if k != "c1_best_r2"),
    }
