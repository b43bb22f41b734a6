"""Behaviour signatures and per-cell measures: the one home of charsim's evaluation metrics.

A driver's character shows in three behaviour signatures of its trajectory: mean speed
(c_1), mean time gap to the leader (c_2) and the standard deviation of its acceleration
(c_3). :func:`trajectory_metrics` and :func:`behaviour_correlations` measure them for
``charsim eval policy``; :func:`vehicle_behaviour`, :func:`cell_metrics` and
:func:`quantile_rows` for the cells of ``charsim eval densities``.

The time gap gap/v is a car-following measure: it counts on the steps with a leader
within :data:`GAP_RANGE_M` while the vehicle moves (v >= :data:`MOVING_MPS`). At a
standstill gap/v is undefined (gap / 0.1 m/s = 30-50 s in a queue) and such steps would
make the mean a measure of queueing time.

Works on recorded frames only (a session's ``steps_frame()`` and accuracy frame); it never
imports the simulator.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

GAP_RANGE_M = 100.0  # [m] a leader farther than this does not count for the time gap
MOVING_MPS = 1.0  # [m/s] slower vehicle-steps have no meaningful time gap

__all__ = [
    "GAP_RANGE_M",
    "MOVING_MPS",
    "TrafficProbe",
    "behaviour_correlations",
    "cell_metrics",
    "json_float",
    "json_safe",
    "leader_near",
    "quantile_rows",
    "time_gap_counts",
    "trajectory_metrics",
    "vehicle_behaviour",
    "vehicle_rows",
]


def json_float(x: Any) -> float | None:
    """A JSON-safe float (NaN/None -> None)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def json_safe(obj: Any) -> Any:
    """``obj`` with every NaN/inf float (nested in dicts, lists, tuples, arrays) as ``None``.

    ``json.dumps`` writes NaN as a bare ``NaN``, which strict JSON parsers reject; every
    JSON report of ``charsim eval`` goes through this first (a null: not measured).
    """
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, float | np.floating):
        return json_float(obj)
    return obj


def leader_near(steps: pd.DataFrame) -> pd.Series:
    """Steps with a leader within :data:`GAP_RANGE_M`."""
    return steps["gap_leader"] <= GAP_RANGE_M


def time_gap_counts(steps: pd.DataFrame) -> pd.Series:
    """Steps whose time gap counts: a leader within range while moving."""
    return leader_near(steps) & (steps["speed"] >= MOVING_MPS)


# ------------------------------------------------------------------ eval policy
def trajectory_metrics(steps: pd.DataFrame, min_steps: int = 1) -> pd.DataFrame:
    """One row per controlled vehicle: character and behaviour summaries.

    Columns: vehicle_id, c_mu_1..3, c_sigma_1..3, n_steps, mean_speed [m/s],
    mean_time_gap [s] (steps with a leader within 100 m while moving at >= ``MOVING_MPS``),
    mean_time_gap_all [s] (every step with a leader within 100 m), accel_std [m/s^2].
    """
    if steps.empty:
        return pd.DataFrame()
    df = steps.copy()
    near = leader_near(df)
    df["tg_all"] = df["time_gap_leader"].where(near)
    df["tg"] = df["time_gap_leader"].where(near & (df["speed"] >= MOVING_MPS))
    keys = ["vehicle_id"] + [f"c_mu_{j}" for j in (1, 2, 3)] + [f"c_sigma_{j}" for j in (1, 2, 3)]
    g = df.groupby(keys, sort=False)
    out = g.agg(n_steps=("step", "size"), mean_speed=("speed", "mean"),
                mean_time_gap=("tg", "mean"), mean_time_gap_all=("tg_all", "mean"),
                accel_std=("accel", "std")).reset_index()
    return out[out.n_steps >= min_steps].reset_index(drop=True)


def behaviour_correlations(traj: pd.DataFrame) -> dict[str, float]:
    """Spearman rho of each character component with its behavioural signature."""
    tg = traj.dropna(subset=["mean_time_gap"])
    tg_all = traj.dropna(subset=["mean_time_gap_all"])
    return {
        "rho_c1_speed": float(stats.spearmanr(traj.c_mu_1, traj.mean_speed).statistic),
        "rho_c2_time_gap": float(stats.spearmanr(tg.c_mu_2, tg.mean_time_gap).statistic),
        "rho_c2_time_gap_all": float(stats.spearmanr(tg_all.c_mu_2, tg_all.mean_time_gap_all).statistic),
        "rho_c3_accel_std": float(stats.spearmanr(traj.c_mu_3, traj.accel_std).statistic),
    }


# ------------------------------------------------------------------ eval densities
class TrafficProbe:
    """Session hook: space-mean speed of all vehicles and arrivals after the warm-up."""

    def __init__(self, warmup_steps: int) -> None:
        self.warmup_steps = warmup_steps
        self.speed_sum = 0.0  # [m/s * veh-steps]
        self.veh_steps = 0
        self.arrived_at_warmup = 0

    def __call__(self, session: Any, step: Any) -> None:
        w = session.world
        if step.index == self.warmup_steps - 1:
            self.arrived_at_warmup = w.counts.arrived
        if step.index >= self.warmup_steps:
            n = w.vehicle_count()
            if n:
                self.speed_sum += w.mean_speed_all() * n
                self.veh_steps += n


def vehicle_behaviour(steps: pd.DataFrame, warmup_steps: int) -> pd.DataFrame:
    """Per controlled vehicle after warm-up: n_steps, mean_speed, mean_time_gap, accel_std."""
    cols = ["vehicle_id", "n_steps", "mean_speed", "mean_time_gap", "accel_std"]
    if steps.empty:
        return pd.DataFrame(columns=cols)
    df = steps[steps["step"] >= warmup_steps]
    tg = df["time_gap_leader"].where(time_gap_counts(df))
    df = df.assign(tg=tg)
    g = df.groupby("vehicle_id", sort=True)
    return g.agg(n_steps=("step", "size"), mean_speed=("speed", "mean"),
                 mean_time_gap=("tg", "mean"), accel_std=("accel", "std")).reset_index()


_ACCURACY_KEYS = ("accuracy_mean", "accuracy_std", "prior_accuracy_mean", "mse", "prior_mse",
                  "mse_ratio", "sigma_mae", "mean_steps_observed")


def cell_metrics(steps: pd.DataFrame, acc: pd.DataFrame, summ: dict[str, Any], probe: TrafficProbe,
                 *, dt: float, warmup_steps: int, min_steps: int, n_char: int
                 ) -> tuple[dict[str, Any], pd.DataFrame]:
    """Traffic and accuracy measures of one simulated cell.

    Args:
        steps: the session's ``steps_frame()`` (controlled vehicles, every step).
        acc: the inference's accuracy frame (one row per inferred vehicle, final estimate).
        summ: the session's ``summary()`` (counts).
        probe: the :class:`TrafficProbe` that ran as the session's hook.
        dt: step length [s]; warmup_steps: steps left out of the traffic measures.
        min_steps: shortest observation that counts in the accuracy [steps].
        n_char: character components.

    Returns:
        The measured result columns (everything but the cell's identity and wall time),
        and the scored vehicles (``acc`` rows observed for at least ``min_steps``).
    """
    scored = acc[acc["steps"] >= min_steps] if not acc.empty else acc
    sim_time = summ["steps"] * dt
    after = sim_time - warmup_steps * dt
    tg_all = pd.Series(dtype=float)
    if not steps.empty:
        s = steps[steps["step"] >= warmup_steps]
        tg_all = s["time_gap_leader"][time_gap_counts(s)]
    f = json_float
    metrics: dict[str, Any] = {
        "steps": int(summ["steps"]), "sim_time_s": f(sim_time),
        "warmup_s": f(warmup_steps * dt),
        "inserted": summ["inserted"], "inserted_controlled": summ["inserted_controlled"],
        "arrived": summ["arrived"], "arrived_controlled": summ["arrived_controlled"],
        "throughput_veh_h": f((summ["arrived"] - probe.arrived_at_warmup) / after * 3600.0),
        "mean_speed_mps": f(probe.speed_sum / probe.veh_steps) if probe.veh_steps else None,
        "mean_speed_controlled_mps": f(steps.loc[steps["step"] >= warmup_steps, "speed"].mean())
        if not steps.empty else None,
        "mean_time_gap_s": f(tg_all.mean()) if len(tg_all) else None,
        "collisions": summ["collisions"], "collisions_controlled": summ["collisions_controlled"],
        "teleports": summ["teleports"], "teleports_controlled": summ["teleports_controlled"],
        "vehicles_scored": int(len(scored)),
    }
    if len(scored):
        mse = 1.0 - scored["accuracy"]
        prior_mse = 1.0 - scored["prior_accuracy"]
        sig_err = np.abs(scored[[f"c_sigma_hat_{j + 1}" for j in range(n_char)]].to_numpy()
                         - scored[[f"c_sigma_{j + 1}" for j in range(n_char)]].to_numpy())
        metrics.update({
            "finished_scored": int((scored["outcome"] != "unfinished").sum()),
            "accuracy_mean": f(scored["accuracy"].mean()),
            "accuracy_std": f(scored["accuracy"].std(ddof=0)),
            "prior_accuracy_mean": f(scored["prior_accuracy"].mean()),
            "mse": f(mse.mean()), "prior_mse": f(prior_mse.mean()),
            "mse_ratio": f(mse.mean() / prior_mse.mean()) if prior_mse.mean() > 0 else None,
            "sigma_mae": f(sig_err.mean()),
            "mean_steps_observed": f(scored["steps"].mean()),
        })
    else:
        metrics.update({k: None for k in _ACCURACY_KEYS})
        metrics["finished_scored"] = 0
    return metrics, scored


def vehicle_rows(scored: pd.DataFrame, beh: pd.DataFrame) -> tuple[pd.DataFrame, list[dict[str, Any]]]:
    """The scored vehicles with their behaviour: as a frame and as JSON-safe rows."""
    veh = pd.DataFrame()
    if len(scored):
        veh = scored.merge(beh, on="vehicle_id", how="left").sort_values("vehicle_id")
    rows = [] if veh.empty else [
        {k: (json_float(v) if isinstance(v, (float, np.floating)) else
             int(v) if isinstance(v, (int, np.integer)) else v) for k, v in r.items()}
        for r in veh.to_dict("records")]
    return veh, rows


def quantile_rows(head: dict[str, Any], veh: pd.DataFrame, box: tuple[float, float], n_char: int,
                  quantiles: int) -> list[dict[str, Any]]:
    """Behaviour per character quantile: for each component, ``quantiles`` equal bins of
    the character box; per bin the vehicles, mean speed, time gap, accel std, accuracy.

    Args:
        head: the identity columns that start every row (``cell_id, density, noise,
            seed, net``).
        veh: scored vehicles with behaviour (:func:`vehicle_rows`).
        box: the character box ``(low, high)`` [-].
    """
    from charsim.plots import NAMES

    lo, hi = box
    q = quantiles
    edges = [lo + (hi - lo) * k / q for k in range(q + 1)]
    f = json_float
    rows = []
    for j in range(n_char):
        if not veh.empty:
            # bins of the box: k/q <= (c - lo) / (hi - lo) < (k + 1)/q, the top edge included
            b = np.clip(np.floor((veh[f"c_mu_{j + 1}"].to_numpy() - lo) / (hi - lo) * q), 0, q - 1)
        for k in range(q):
            d = veh[b == k] if not veh.empty else veh
            rows.append({
                **head, "component": j + 1,
                "name": NAMES[j] if j < len(NAMES) else f"c{j + 1}", "quantile": k + 1,
                "c_low": f(edges[k]), "c_high": f(edges[k + 1]), "vehicles": int(len(d)),
                "mean_speed_mps": f(d["mean_speed"].mean()) if len(d) else None,
                "mean_time_gap_s": f(d["mean_time_gap"].mean()) if len(d) else None,
                "accel_std_mps2": f(d["accel_std"].mean()) if len(d) else None,
                "accuracy_mean": f(d["accuracy"].mean()) if len(d) else None,
            })
    return rows
