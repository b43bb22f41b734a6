"""PNG figures written into run and report directories (matplotlib, Agg backend, no display)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from charsim import schema

NAMES = ("speed", "safety", "comfort")


def pyplot():  # noqa: ANN201 - the pyplot module
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_estimates(estimates: pd.DataFrame, vehicles: pd.DataFrame, path: str | Path,
                   k: int = 4) -> Path:
    """Estimates ĉ_mu converging over time for the ``k`` longest-observed vehicles.

    One panel per character component; solid lines are the running estimates, dashed lines
    the true c_mu of the same vehicle (from ``vehicles``: columns vehicle_id, c_mu_<j>).
    """
    plt = pyplot()
    n = sum(1 for c in estimates.columns if c.startswith("c_mu_hat_"))
    hat, true = schema.mu_hat_cols(n), schema.mu_cols(n)
    counts = estimates.groupby("vehicle_id").size().sort_values(ascending=False)
    chosen = list(counts.index[:k])
    truth = vehicles.set_index("vehicle_id") if "vehicle_id" in vehicles else pd.DataFrame()
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.4), sharey=True, squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j in range(n):
        ax = axes[0, j]
        for i, vid in enumerate(chosen):
            d = estimates[estimates.vehicle_id == vid]
            t = d["time"].to_numpy() - d["time"].to_numpy()[0]
            col = colours[i % len(colours)]
            ax.plot(t, d[hat[j]].to_numpy(), color=col, lw=1.5, label=str(vid))
            key = true[j]
            if vid in truth.index and key in truth.columns and np.isfinite(truth.at[vid, key]):
                ax.axhline(float(truth.at[vid, key]), color=col, ls="--", lw=1.0)
        name = NAMES[j] if j < len(NAMES) else f"c{j + 1}"
        ax.set_title(f"c_{j + 1} ({name})")
        ax.set_xlabel("time observed [s]")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("estimate ĉ_mu (dashed: true c_mu)")
    if chosen:
        axes[0, -1].legend(fontsize=7, loc="best")
    else:  # a run too short for any controlled vehicle: the file is still there, and says so
        axes[0, 0].text(0.5, 0.5, "no vehicle observed", transform=axes[0, 0].transAxes, ha="center")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
