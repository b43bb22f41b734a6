"""The combined tables, plots and ``SUMMARY.md`` of a sweep directory."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from charsim import io
from charsim.errors import ConfigError, ModelError
from charsim.evaluation.sweep.cells import number_label
from charsim.evaluation.sweep.store import CELLS_DIR, QUANTILE_COLUMNS, RESULT_COLUMNS, SPEC_FILE

__all__ = ["combine", "plot_sweep", "summary_markdown", "write_report"]


def combine(out: str | Path) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """The finished cells of ``out`` as (results, quantiles, vehicles), in cell order.

    Raises:
        ConfigError: ``out`` is not a sweep directory.
    """
    out = Path(out)
    spec_file = out / SPEC_FILE
    if not spec_file.is_file():
        raise ConfigError(f"'{out}' is not a sweep directory (no {SPEC_FILE})")
    order = json.loads(spec_file.read_text())["cells"]
    rows, quant, veh = [], [], []
    for cid in order:
        p = out / CELLS_DIR / f"{cid}.json"
        if not p.is_file():
            continue
        res = json.loads(p.read_text())
        rows.append(res["metrics"])
        quant.extend(res["quantiles"])
        for v in res["vehicles"]:
            m = res["metrics"]
            veh.append({"cell_id": cid, "density": m["density"], "noise": m["noise"],
                        "seed": m["seed"], "net": m["net"], **v})
    results = _typed(pd.DataFrame(rows, columns=list(RESULT_COLUMNS)))
    quantiles = _typed(pd.DataFrame(quant, columns=list(QUANTILE_COLUMNS)))
    vehicles = _typed(pd.DataFrame(veh))
    return results, quantiles, vehicles


_INT_COLS = {"seed", "steps", "inserted", "inserted_controlled", "arrived", "arrived_controlled",
             "collisions", "collisions_controlled", "teleports", "teleports_controlled",
             "vehicles_scored", "finished_scored", "component", "quantile", "vehicles",
             "n_steps"}
_STR_COLS = {"cell_id", "net", "name", "vehicle_id", "outcome"}


def _typed(df: pd.DataFrame) -> pd.DataFrame:
    """Stable dtypes (JSON None -> NaN for floats) so reruns give identical tables."""
    for c in df.columns:
        if c in _STR_COLS:
            df[c] = df[c].astype(object)
        elif c in _INT_COLS and df[c].notna().all():
            df[c] = df[c].astype(np.int64)
        else:
            df[c] = pd.to_numeric(df[c], errors="coerce").astype(np.float64)
    return df


def write_report(out: str | Path) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """(Re)write the combined tables, plots and ``SUMMARY.md`` of ``out``; return the tables."""
    out = Path(out)
    results, quantiles, vehicles = combine(out)
    io.write_parquet(out / "results.parquet", results)
    io.write_text(out / "results.csv", results.to_csv(index=False))
    io.write_parquet(out / "quantiles.parquet", quantiles)
    io.write_text(out / "quantiles.csv", quantiles.to_csv(index=False))
    io.write_parquet(out / "vehicles.parquet", vehicles)
    plots = []
    if not results.empty:
        plots = plot_sweep(results, out)
    spec = json.loads((out / SPEC_FILE).read_text())
    io.write_text(out / "SUMMARY.md", summary_markdown(results, quantiles, spec, plots))
    return results, quantiles, vehicles


def _mean_over_seeds(results: pd.DataFrame, cols: Sequence[str]) -> pd.DataFrame:
    g = results.groupby(["net", "noise", "density"], sort=True)[list(cols)]
    m = g.mean()
    s = g.std(ddof=0)
    n = g.size().rename("cells")
    both = m.merge(s, left_index=True, right_index=True, suffixes=("", "_std"))
    return both.join(n).reset_index()


def plot_sweep(results: pd.DataFrame, out: str | Path) -> list[str]:
    """``accuracy_vs_density.png`` and ``traffic_vs_density.png`` (means over seeds, error
    bars: std over seeds); returns the file names."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    out = Path(out)
    traffic = [("mean_speed_mps", "mean speed, all vehicles [m/s]"),
               ("throughput_veh_h", "throughput [veh/h]"),
               ("collisions", "collisions per cell [veh]"),
               ("teleports", "teleports per cell [veh]"),
               ("mean_time_gap_s", "mean time gap, controlled [s]"),
               ("mse_ratio", "MSE / prior MSE [-]")]
    cols = ["accuracy_mean", "prior_accuracy_mean"] + [c for c, _ in traffic]
    agg = _mean_over_seeds(results, cols)
    groups = list(agg.groupby(["net", "noise"], sort=True))
    multi_net = results["net"].nunique() > 1

    def label(net: str, noise: float) -> str:
        return f"noise {noise:g}" + (f", {net}" if multi_net else "")

    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for (net, noise), d in groups:
        line = ax.errorbar(d["density"], d["accuracy_mean"], yerr=d["accuracy_mean_std"].fillna(0),
                           marker="o", capsize=3, label=label(net, noise))
        ax.plot(d["density"], d["prior_accuracy_mean"], ls="--", color=line[0].get_color(), lw=1)
    ax.set_xlabel("density [veh/h per entry]")
    ax.set_ylabel("inference accuracy 1 - ||c_mu - ĉ_mu||²/N")
    ax.set_title("IIN accuracy at trajectory end (dashed: prior guess)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "accuracy_vs_density.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(2, 3, figsize=(13.0, 7.0), squeeze=False)
    for ax, (col, title) in zip(axes.flat, traffic):
        for (net, noise), d in groups:
            ax.errorbar(d["density"], d[col], yerr=d[f"{col}_std"].fillna(0), marker="o",
                        capsize=3, label=label(net, noise))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("density [veh/h per entry]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "traffic_vs_density.png", dpi=110)
    plt.close(fig)
    return ["accuracy_vs_density.png", "traffic_vs_density.png"]


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return f"{v:.{digits}f}"
    return str(v)


def _md_table(df: pd.DataFrame, digits: dict[str, int] | None = None) -> str:
    digits = digits or {}
    head = "| " + " | ".join(df.columns) + " |"
    sep = "|" + "|".join("---:" if pd.api.types.is_numeric_dtype(df[c]) else "---"
                         for c in df.columns) + "|"
    body = ["| " + " | ".join(_fmt(v, digits.get(c, 3)) for c, v in zip(df.columns, row)) + " |"
            for row in df.itertuples(index=False)]
    return "\n".join([head, sep, *body])


def _trained_at(iin: str | None) -> str:
    """`` (trained at observer noise 0)``, where the IIN's files say (its accuracy at other
    noises can be far below its card's); else nothing."""
    from charsim.iin.model import resolve_model_path, shipped_iin_path, trained_noise

    try:
        noise = trained_noise(resolve_model_path(iin if iin else shipped_iin_path("lstm")))
    except ModelError:  # the IIN is gone since the sweep ran
        return ""
    if noise is None:
        return ""
    act = "" if noise[1] == noise[0] else f", actions {noise[1]:g}"
    return f" (trained at observer noise {noise[0]:g}{act})"


def summary_markdown(results: pd.DataFrame, quantiles: pd.DataFrame, record: dict[str, Any],
                     plots: Sequence[str] = ()) -> str:
    """The ``SUMMARY.md`` text of a sweep."""
    spec = record["spec"]
    sim = record["scenario"]["sim"]
    lines = ["# Density sweep", ""]
    n_cells = len(record["cells"])
    lines += [f"{len(results)} of {n_cells} cells finished. Spec (`sweep.json` holds it all):", ""]
    lines += [f"- densities [veh/h per entry]: {', '.join(number_label(d) for d in spec['densities'])}",
              f"- observer noise [normalised units]: {', '.join(number_label(n) for n in spec['noises'])}",
              f"- seeds: {', '.join(str(s) for s in spec['seeds'])}",
              f"- nets: {', '.join(n or 'scenario default' for n in spec['nets'])}",
              f"- scenario: {spec['scenario']}; steps per cell: "
              f"{sim['steps']} x {sim['step_length']:g} s;"
              f" warm-up {spec['warmup_s']:g} s",
              f"- policy: {spec['policy'] or 'shipped'}; IIN: {spec['iin'] or 'shipped LSTM'}"
              f"{_trained_at(spec['iin'])}; "
              f"accuracy over vehicles observed >= {spec['min_steps']} steps", ""]
    if results.empty:
        return "\n".join(lines + ["No cell has finished yet.", ""])
    cols = ["accuracy_mean", "prior_accuracy_mean", "mse_ratio", "mean_speed_mps",
            "throughput_veh_h", "collisions", "teleports", "mean_time_gap_s", "vehicles_scored"]
    agg = _mean_over_seeds(results, cols)
    lines += ["## Means over seeds", "",
              "accuracy = 1 - ||c_mu - ĉ_mu||²/N of the final estimate; prior = the box-centre "
              "guess; speed over all vehicles [m/s]; throughput [veh/h]; collisions, teleports "
              "per cell; time gap of controlled vehicles [s].", ""]
    show = agg[["net", "noise", "density", "cells"] + cols].rename(columns={
        "accuracy_mean": "accuracy", "prior_accuracy_mean": "prior", "mse_ratio": "MSE/prior",
        "mean_speed_mps": "speed", "throughput_veh_h": "throughput",
        "mean_time_gap_s": "time gap", "vehicles_scored": "scored"})
    lines += [_md_table(show, {"throughput": 0, "scored": 1, "collisions": 1, "teleports": 1,
                               "speed": 2, "time gap": 2, "density": 0}), ""]
    for p in plots:
        lines += [f"![{p.removesuffix('.png')}]({p})", ""]
    if not quantiles.empty:
        lines += ["## Behaviour per character quantile", "",
                  "c_mu of each component in equal bins of the character box (= prior quantiles); "
                  "weighted by vehicles over all finished cells.", ""]
        q = quantiles[quantiles["vehicles"] > 0]
        if not q.empty:
            w = q.assign(_w=q["vehicles"])
            agg_q = []
            keys = ["component", "name", "quantile", "c_low", "c_high"]
            for (comp, name, _k, lo, hi), d in w.groupby(keys):
                row = {"component": f"c{comp} {name}", "bin": f"[{lo:.2f}, {hi:.2f}]",
                       "vehicles": int(d["_w"].sum())}
                for c, lab in (("mean_speed_mps", "speed"), ("mean_time_gap_s", "time gap"),
                               ("accel_std_mps2", "accel std"), ("accuracy_mean", "accuracy")):
                    ok = d[c].notna()
                    row[lab] = (float(np.average(d.loc[ok, c], weights=d.loc[ok, "_w"]))
                                if ok.any() else None)
                agg_q.append(row)
            digits = {"speed": 2, "time gap": 2, "accel std": 3}
            lines += [_md_table(pd.DataFrame(agg_q), digits), ""]
    lines += ["## Cells", ""]
    per = results[["cell_id", "accuracy_mean", "prior_accuracy_mean", "mean_speed_mps",
                   "throughput_veh_h", "collisions", "teleports", "wall_time_s"]]
    lines += [_md_table(per, {"throughput_veh_h": 0, "mean_speed_mps": 2, "wall_time_s": 1}), ""]
    return "\n".join(lines)

