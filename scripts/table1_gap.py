"""Where the LSTM IIN and IRC differ on the Table 1 windows of an ``eval paper`` report.

    python scripts/table1_gap.py reports-dir-or-estimates.parquet [--method "Proposed (LSTM)"]

Reads the report's ``estimates.parquet`` (one row per method and window) and prints, per l,
the paired accuracy difference method − IRC (mean ± 1 s.e. over the same windows), and at
the longest l: the split by how close the true character is to the box edge (smallest
distance of a component to 0 or 1), the error quantiles, and per component the bias, RMSE
and median absolute error on the interior characters. An analysis script, not part of the
package.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

MU = ["c_mu_1", "c_mu_2", "c_mu_3"]
HAT = ["c_mu_hat_1", "c_mu_hat_2", "c_mu_hat_3"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path, help="report directory or its estimates.parquet")
    ap.add_argument("--method", default="Proposed (LSTM)")
    ap.add_argument("--noise", type=float, default=0.0)
    args = ap.parse_args()
    path = args.report / "estimates.parquet" if args.report.is_dir() else args.report
    e = pd.read_parquet(path)
    t = e[(e.experiment == "table1") & np.isclose(e.noise, args.noise)]
    ls = sorted(int(v) for v in t[t.method == args.method].l.unique())
    if not ls:
        raise SystemExit(f"no Table 1 rows of method {args.method!r} at noise {args.noise:g} in {path}")
    print(f"{path}: {args.method} − IRC, sigma_test = {args.noise:g}")
    for ln in ls:
        a = t[(t.method == args.method) & (t.l == ln)].set_index("window").sort_index()
        b = t[(t.method == "IRC") & (t.l == ln)].set_index("window").sort_index()
        d = a.accuracy - b.accuracy
        print(f"l = {ln:3d}: {a.accuracy.mean():.4f} vs {b.accuracy.mean():.4f}, paired difference "
              f"{d.mean():+.4f} ± {d.std() / np.sqrt(len(d)):.4f} (n = {len(d)})")
    ln = ls[-1]
    a = t[(t.method == args.method) & (t.l == ln)].set_index("window").sort_index()
    b = t[(t.method == "IRC") & (t.l == ln)].set_index("window").sort_index()
    c = a[MU].to_numpy()
    edge = np.min(np.minimum(c, 1 - c), axis=1)
    print(f"\nl = {ln}, by the true character's distance to the box edge (error = 1 − accuracy):")
    for lo, hi in [(0.0, 0.05), (0.05, 0.15), (0.15, 0.5)]:
        m = (edge >= lo) & (edge < hi)
        print(f"  [{lo:.2f}, {hi:.2f}): n = {m.sum():4d}  error {1 - a.accuracy[m].mean():.5f} vs IRC "
              f"{1 - b.accuracy[m].mean():.5f}")
    qs = [0.5, 0.9, 0.99]
    print("  error quantiles 50/90/99%: "
          + " / ".join(f"{v:.4f}" for v in np.quantile(1 - a.accuracy, qs)) + " vs IRC "
          + " / ".join(f"{v:.4f}" for v in np.quantile(1 - b.accuracy, qs)))
    interior = edge >= 0.15
    print("  interior characters (every component >= 0.15 from the edge), per component:")
    for name, df in ((args.method, a), ("IRC", b)):
        for k in range(3):
            r = df[HAT[k]].to_numpy()[interior] - df[MU[k]].to_numpy()[interior]
            print(f"    {name:18s} c{k + 1}: bias {r.mean():+.4f}  RMSE {np.sqrt((r ** 2).mean()):.4f}  "
                  f"median |error| {np.median(np.abs(r)):.4f}")


if __name__ == "__main__":
    main()
