"""Figures 2–5 of the paper reproduction (matplotlib, Agg backend), from the report's tables.

Markers are means, dimmed areas ± 3 std, as in the paper.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from charsim.plots import NAMES, pyplot

FAMILY_COLOURS = {"poisson": "tab:blue", "gaussian": "tab:red", "gamma": "tab:green", "truncnorm": "tab:purple"}
METHOD_COLOURS = {"Proposed (LSTM)": "tab:green", "Proposed (Feedforward)": "tab:blue", "VI": "tab:pink"}


def _save(fig, path: str | Path) -> Path:  # noqa: ANN001
    from charsim.io import atomic_path

    path = Path(path)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    pyplot().close(fig)
    return path


def _curves(df: pd.DataFrame, x: str, by: str, label: str, xlabel: str, title: str, path: str | Path,
            logx: bool = False) -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.4, 3.8))
    for key, g in df.groupby(by):
        g = g.sort_values(x)
        m, s3 = g["accuracy_mean"].to_numpy(), g["accuracy_3std"].to_numpy()
        ax.plot(g[x], m, marker="o", lw=1.5, label=f"{label} = {key:g}")
        ax.fill_between(g[x], m - s3, (m + s3).clip(max=1.0), alpha=0.15)  # accuracy <= 1
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("inference accuracy")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def fig2(df: pd.DataFrame, path: str | Path) -> Path:
    """Accuracy over sigma_test, one curve per sigma_train."""
    ln = int(df["l"].iloc[0]) if len(df) else 0
    return _curves(df, "sigma_test", "sigma_train", "σ_train", "observation noise σ_test [normalised units]",
                   f"Figure 2: robustness (l = {ln})", path)


def fig3(df: pd.DataFrame, path: str | Path) -> Path:
    """Accuracy over l_test, one curve per l_train."""
    return _curves(df, "l_test", "l_train", "l_train", "trajectory length l_test [steps]",
                   "Figure 3: trajectory length (σ = 0)", path, logx=True)


def _true_vs_inferred(df: pd.DataFrame, n_char: int, by: str, colours: dict[str, str], title: str,
                      path: str | Path, styles: dict[int, tuple[str, str]] | None = None) -> Path:
    plt = pyplot()
    fig, axes = plt.subplots(1, n_char, figsize=(4.2 * n_char, 3.8), squeeze=False)
    for j in range(1, n_char + 1):
        ax = axes[0, j - 1]
        d = df[df["component"] == j] if len(df) else df
        if len(d):
            lo, hi = float(d["true_mid"].min()), float(d["true_mid"].max())
            ax.plot([lo, hi], [lo, hi], ls=":", color="grey", lw=1.2)
        for (key, ln), g in (d.groupby([by, "l"]) if len(d) else []):
            g = g.sort_values("true_mid")
            col = colours.get(str(key), None)
            marker, ls = (styles or {}).get(int(ln), ("o", "-"))
            m, s3 = g["inferred_mean"].to_numpy(), 3 * g["inferred_std"].to_numpy()
            ax.plot(g["true_mean"], m, marker=marker, ls=ls, color=col, lw=1.4, label=f"{key} (l={ln})")
            ax.fill_between(g["true_mean"], m - s3, m + s3, color=col, alpha=0.12)
        name = NAMES[j - 1] if j - 1 < len(NAMES) else f"c{j}"
        ax.set_title(f"c_{j} ({name})", fontsize=10)
        ax.set_xlabel("true c_mu")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("inferred ĉ_mu")
    axes[0, -1].legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def fig4(df: pd.DataFrame, path: str | Path, n_char: int = 3) -> Path:
    """True vs inferred c_1..c_N for the LSTM IIN, the feed-forward IIN and VI."""
    return _true_vs_inferred(df, n_char, "method", METHOD_COLOURS, "Figure 4: true vs inferred character", path)


def fig5(df: pd.DataFrame, path: str | Path, n_char: int = 3) -> Path:
    """True vs inferred per family; circles/solid: shorter l_test, squares/dotted: longer."""
    styles: dict[int, tuple[str, str]] = {}
    if len(df):
        ls = sorted(int(v) for v in df["l"].unique())
        styles = {ln: (("o", "-") if i == 0 else ("s", ":")) for i, ln in enumerate(ls)}
    return _true_vs_inferred(df, n_char, "family", FAMILY_COLOURS, "Figure 5: LSTM IIN on other families",
                             path, styles)
