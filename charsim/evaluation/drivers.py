"""What SUMO's own drivers read as: the online IIN on vehicles no policy drives.

``charsim eval drivers`` runs the scenario with no controlled vehicle (every vehicle is a
SUMO driver, observed and inferred as a ``background`` vehicle, ``observer.targets: all``)
once per *driver type*, every vehicle of a run of that one type:

- the five Krauss drivers of the scenario's ``background`` vTypeDistribution (timid to
  aggressive; ``sumo_nets/vtypes.add.xml``), read from the scenario's vtypes file;
- for contrast, SUMO's IDM and ACC car-following models at the four corners of
  speedFactor x tau (:data:`CONTRAST_SETTINGS`). The shipped Krauss types raise
  speedFactor while they lower tau; the contrast settings cross the two, so within each
  contrast model and over all types desired speed and headway are not confounded.

Every type runs with the same root seed (common random numbers: the same arrival stream
and routes), until the first ``vehicles`` vehicles by departure that arrived at their exit
after being observed >= ``min_steps`` steps have all left (at most ``max_steps`` steps).
A vehicle's estimate is the online IIN's **final estimate, at its last observed step**
(its whole trajectory through the network). Per type: mean, std and 10/90 % quantiles
of ĉ_mu over those vehicles, with the behaviour they showed (mean speed, mean time gap,
acceleration std; the rules of :mod:`charsim.evaluation.metrics`).

The goal, reported as measured: over the driver types, the order by mean ĉ_1 agrees with
their speedFactor and the order by mean ĉ_2 with their tau, Kendall tau-b >= 0.6 each
(:func:`kendall_tau_b`, ties counted as in tau-b). SUMO's drivers are not the policy the
IIN was trained on: what they read as is a projection onto the policy's character space.
"""

from __future__ import annotations

import logging
import math
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from charsim import io, schema
from charsim.config import ScenarioConfig, override
from charsim.evaluation.metrics import GAP_RANGE_M, MOVING_MPS, json_float

log = logging.getLogger(__name__)

__all__ = [
    "CONTRAST_SETTINGS", "DriverType", "GOAL_TAU", "driver_types", "drivers_report",
    "kendall_tau_b", "order_agreement", "run_driver_type", "type_table",
]

GOAL_TAU = 0.6
"""Kendall tau-b the orders must reach (mean ĉ_1 vs speedFactor, mean ĉ_2 vs tau) [-]."""

BACKGROUND = "background"
CONTROLLED = "charsim_rl"

CONTRAST_SETTINGS: tuple[tuple[float, float], ...] = ((0.85, 0.8), (0.85, 2.0), (1.2, 0.8),
                                                      (1.2, 2.0))
"""(speedFactor [-], tau [s]) of the IDM and ACC contrast types: speedFactor {0.85, 1.2}
crossed with tau {0.8, 2.0} s (slow and close, slow and far, fast and close, fast and far),
so speed and headway vary independently, unlike in the shipped Krauss types."""

_CONTRAST_COMMON = {"vClass": "passenger", "length": "4.5", "minGap": "2.5", "accel": "2.6",
                    "decel": "4.5", "emergencyDecel": "9.0", "speedDev": "0.05"}
"""The contrast types' other vType attributes (the shipped ``bg_normal``'s body; accel
[m/s^2], decel [m/s^2], length and minGap [m])."""

VEHICLE_COLUMNS = ["driver_type", "family", "speed_factor", "tau", "vehicle_id", "route",
                   "depart_time", "end_time", "outcome", "steps_observed",
                   *schema.mu_hat_cols(), *schema.sigma_hat_cols(),
                   "mean_speed_mps", "mean_time_gap_s", "accel_std_mps2"]
"""Columns of ``vehicles.csv``: one row per selected vehicle (times [s])."""


@dataclass(frozen=True)
class DriverType:
    """One SUMO driver type: a vType every vehicle of its run gets.

    Args:
        name: the vType id (``bg_timid``, ``idm_sf0.85_tau0.8``...).
        family: its car-following model (``Krauss``, ``IDM``, ``ACC``).
        speed_factor: desired speed / lane speed limit [-].
        tau: desired time headway [s].
        attrs: every vType attribute but ``id`` and ``probability``, as SUMO reads them.
    """

    name: str
    family: str
    speed_factor: float
    tau: float
    attrs: tuple[tuple[str, str], ...] = field(default=())

    def vtype_element(self) -> ET.Element:
        el = ET.Element("vType", {"id": self.name})
        for k, v in self.attrs:
            el.set(k, v)
        return el


def _background_types(vtypes: Path) -> list[DriverType]:
    """The vTypes of the ``background`` vTypeDistribution in ``vtypes`` (a SUMO additional file)."""
    try:
        root = ET.parse(vtypes).getroot()
    except (ET.ParseError, OSError) as exc:
        raise ValueError(f"vtypes file '{vtypes}' cannot be read: {exc}") from None
    dist = next((d for d in root.iter("vTypeDistribution") if d.get("id") == BACKGROUND), None)
    if dist is None:
        raise ValueError(f"vtypes file '{vtypes}' has no vTypeDistribution '{BACKGROUND}'")
    out = []
    for el in dist.iter("vType"):
        attrs = tuple((k, v) for k, v in el.attrib.items() if k not in ("id", "probability"))
        a = dict(attrs)
        out.append(DriverType(el.get("id", f"bg_{len(out)}"), a.get("carFollowModel", "Krauss"),
                              float(a.get("speedFactor", 1.0)), float(a.get("tau", 1.0)), attrs))
    return out


def _contrast_types() -> list[DriverType]:
    out = []
    for model in ("IDM", "ACC"):
        for sf, tau in CONTRAST_SETTINGS:
            attrs = {**_CONTRAST_COMMON, "carFollowModel": model, "speedFactor": f"{sf:g}",
                     "tau": f"{tau:g}"}
            out.append(DriverType(f"{model.lower()}_sf{sf:g}_tau{tau:g}", model, sf, tau,
                                  tuple(attrs.items())))
    return out


def driver_types(select: Sequence[str] | None = None, vtypes: str | Path | None = None
                 ) -> list[DriverType]:
    """The driver types of the report: the scenario's background Krauss types, then the
    IDM and ACC contrast types.

    Args:
        select: names of types or families (``krauss``, ``idm``, ``acc``, case-insensitive)
            to keep, in this order of the full list; ``None``: all.
        vtypes: the scenario's vtypes file; ``None``: the shipped one.

    Raises:
        ValueError: a name in ``select`` is neither a type nor a family (the valid ones
            named), or the vtypes file has no background distribution.
    """
    from charsim.network import shipped_file

    path = Path(vtypes) if vtypes is not None else shipped_file("vtypes.add.xml")
    types = _background_types(path) + _contrast_types()
    if select is None:
        return types
    names = {t.name.lower() for t in types}
    families = {t.family.lower() for t in types}
    want = [s.strip().lower() for s in select if s.strip()]
    bad = [s for s in want if s not in names and s not in families]
    if bad or not want:
        raise ValueError(
            f"driver type {bad[0] if bad else ''!r} is not known; valid: families "
            f"{', '.join(sorted(families))} or types {', '.join(t.name for t in types)}")
    return [t for t in types if t.name.lower() in want or t.family.lower() in want]


def write_vtypes(driver: DriverType, source: str | Path, path: str | Path) -> Path:
    """A vtypes file for a run of ``driver`` only: ``source``'s ``charsim_rl`` vType and a
    ``background`` distribution with the one type."""
    root = ET.parse(source).getroot()
    rl = next((el for el in root.iter("vType") if el.get("id") == CONTROLLED), None)
    if rl is None:
        raise ValueError(f"vtypes file '{source}' does not define vType '{CONTROLLED}'")
    out = ET.Element("additional")
    dist = ET.SubElement(out, "vTypeDistribution", {"id": BACKGROUND})
    dist.append(driver.vtype_element())
    out.append(rl)
    ET.indent(out)
    Path(path).write_text(ET.tostring(out, encoding="unicode") + "\n")
    return Path(path)


# ------------------------------------------------------------------ one run per type
class _Probe:
    """Session hook: per observed vehicle its steps and behaviour; which vehicles, in order
    of departure, have left; done once the first ``n`` that arrived after >= ``min_steps``
    observed steps are known."""

    def __init__(self, n: int, min_steps: int) -> None:
        self.n, self.min_steps = n, min_steps
        self.order: list[str] = []  # first observation order (departure)
        self.acc: dict[str, list[float]] = {}  # steps, speed sum, tg sum, tg n, acc sum, acc^2 sum
        self.ended: dict[str, tuple[str, str, float, float]] = {}  # outcome, route, depart, end
        self.selected: list[str] = []
        self._k = 0

    @property
    def done(self) -> bool:
        return len(self.selected) >= self.n

    def __call__(self, session: Any, step: Any) -> None:
        ws = step.watched
        if ws is None or not len(ws.observation):
            return
        ob = ws.observation
        raw = ob.raw
        speed = np.asarray(raw["speed"], dtype=float)
        tg = np.asarray(raw["time_gap_leader"], dtype=float)
        counts = (np.asarray(raw["gap_leader"], dtype=float) <= GAP_RANGE_M) & (speed >= MOVING_MPS)
        accel = np.asarray(raw["accel"], dtype=float)
        for i, vid in enumerate(ob.ids):
            a = self.acc.get(vid)
            if a is None:
                a = self.acc[vid] = [0, 0.0, 0.0, 0, 0.0, 0.0]
                self.order.append(vid)
            a[0] += 1
            a[1] += speed[i]
            if counts[i]:
                a[2] += tg[i]
                a[3] += 1
            a[4] += accel[i]
            a[5] += accel[i] * accel[i]
        recs = session.world.records  # the vehicles that left are still there (released after)
        for vid, gone in zip(ob.ids, ws.done):
            if gone:
                rec = recs.get(vid)
                if rec is not None:
                    self.ended[vid] = (rec.outcome, rec.route, float(rec.depart_time or 0.0),
                                       float(rec.end_time or 0.0))
        while self._k < len(self.order) and not self.done:
            vid = self.order[self._k]
            end = self.ended.get(vid)
            if end is None:
                break
            if end[0] == "arrived" and self.acc[vid][0] >= self.min_steps:
                self.selected.append(vid)
            self._k += 1

    def behaviour(self, vid: str) -> dict[str, float]:
        n, vs, tgs, tgn, acs, ac2 = self.acc[vid]
        var = max(ac2 / n - (acs / n) ** 2, 0.0) * n / (n - 1) if n > 1 else float("nan")
        return {"mean_speed_mps": vs / n, "mean_time_gap_s": tgs / tgn if tgn else float("nan"),
                "accel_std_mps2": math.sqrt(var)}


@dataclass(frozen=True)
class DriverJob:
    """One run: a driver type in the base scenario (picklable, for worker processes)."""

    driver: DriverType
    cfg: ScenarioConfig  # the base scenario (vtypes: the file the driver types came from)
    vehicles: int
    min_steps: int
    max_steps: int


def run_driver_type(job: DriverJob) -> dict[str, Any]:
    """Simulate one driver type; its selected vehicles' estimates and behaviour.

    Returns:
        ``{"driver_type", "rows": [VEHICLE_COLUMNS dicts], "steps_run", "complete",
        "observed", "counts": {...}, "wall_time_s"}`` (plain data). ``complete`` is False
        when ``max_steps`` ran out before ``vehicles`` vehicles qualified.
    """
    import torch

    from charsim.network import shipped_file
    from charsim.pipeline import build_session

    d = job.driver
    source = Path(job.cfg.vtypes) if job.cfg.vtypes else shipped_file("vtypes.add.xml")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory(prefix="charsim-drivers-") as tmp:
            vt = write_vtypes(d, source, Path(tmp) / f"{d.name}.add.xml")
            cfg = override(job.cfg, vtypes=str(vt), **{
                "sim.steps": job.max_steps, "demand.controlled_share": 0.0,
                "demand.controlled_count": None, "control.controller": "sumo",
                "inference.enabled": True, "inference.publish": False,
                "observer.targets": "all"})
            # a base scenario that keeps a count of controlled vehicles: none here either
            cfg = cfg.model_copy(update={"demand": cfg.demand.model_copy(
                update={"controlled_count": None})})
            session = build_session(cfg, record=False)
            probe = _Probe(job.vehicles, job.min_steps)
            session.add_hook(probe, "drivers")
            with session:
                for _ in session.steps():
                    if probe.done:
                        break
                steps_run = session.index
                counts = session.world.counts
                final = session.hooks["inference"].final_frame()
    finally:
        torch.set_num_threads(threads)
    est = final.set_index("vehicle_id")
    rows = []
    for vid in probe.selected:
        outcome, route, dep, end = probe.ended[vid]
        e = est.loc[vid]
        row = {"driver_type": d.name, "family": d.family, "speed_factor": d.speed_factor,
               "tau": d.tau, "vehicle_id": vid, "route": route, "depart_time": dep,
               "end_time": end, "outcome": outcome, "steps_observed": int(e["steps"])}
        for c in (*schema.mu_hat_cols(), *schema.sigma_hat_cols()):
            row[c] = float(e[c])
        row.update(probe.behaviour(vid))
        rows.append(row)
    return {"driver_type": d.name, "rows": rows, "steps_run": int(steps_run),
            "complete": probe.done, "observed": len(probe.order),
            "counts": {"inserted": counts.inserted, "arrived": counts.arrived,
                       "collisions": counts.collisions, "teleports": counts.teleports},
            "wall_time_s": round(time.perf_counter() - t0, 2)}


# ------------------------------------------------------------------ statistics
def kendall_tau_b(x: Sequence[float], y: Sequence[float]) -> float:
    """Kendall's tau-b of two equally long sequences (ties in either count as in tau-b).

    tau_b = (C - D) / sqrt((P - T_x) (P - T_y)), over the P = n (n - 1) / 2 pairs: C
    concordant, D discordant, T_x (T_y) tied in x (y). Written out (O(n^2)) because the
    report shows it per pair count; it equals ``scipy.stats.kendalltau`` (a test says so).

    Returns:
        tau_b in [-1, 1]; NaN if fewer than two values, or x or y is constant.

    Raises:
        ValueError: the lengths differ or a value is not finite.
    """
    xa, ya = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if xa.shape != ya.shape or xa.ndim != 1:
        raise ValueError(f"kendall_tau_b needs two 1-d sequences of equal length; got "
                         f"{xa.shape} and {ya.shape}")
    if not (np.isfinite(xa).all() and np.isfinite(ya).all()):
        raise ValueError("kendall_tau_b needs finite values")
    n = len(xa)
    iu = np.triu_indices(n, k=1)
    dx = np.sign(xa[iu[1]] - xa[iu[0]])
    dy = np.sign(ya[iu[1]] - ya[iu[0]])
    pairs = len(dx)
    s = float((dx * dy).sum())  # C - D
    denom = math.sqrt(float((dx != 0).sum()) * float((dy != 0).sum()))
    if pairs == 0 or denom == 0.0:
        return float("nan")
    return s / denom


def type_table(vehicles: pd.DataFrame) -> pd.DataFrame:
    """One row per driver type (in first-seen order): its parameters, vehicles, and per
    character component the mean, std (ddof 1), 10 % and 90 % quantile of ĉ_mu, the mean
    ĉ_sigma, and the mean behaviour (speed [m/s], time gap [s], accel std [m/s^2])."""
    rows = []
    for name, g in vehicles.groupby("driver_type", sort=False):
        r: dict[str, Any] = {"driver_type": name, "family": g.family.iloc[0],
                             "speed_factor": float(g.speed_factor.iloc[0]),
                             "tau": float(g.tau.iloc[0]), "vehicles": int(len(g))}
        for c in schema.mu_hat_cols():
            v = g[c].to_numpy(dtype=float)
            r[f"{c}_mean"] = float(v.mean())
            r[f"{c}_std"] = float(v.std(ddof=1)) if len(v) > 1 else float("nan")
            r[f"{c}_p10"] = float(np.quantile(v, 0.1))
            r[f"{c}_p90"] = float(np.quantile(v, 0.9))
        for c in schema.sigma_hat_cols():
            r[f"{c}_mean"] = float(g[c].mean())
        for c in ("mean_speed_mps", "mean_time_gap_s", "accel_std_mps2", "steps_observed"):
            r[c] = float(g[c].mean())
        rows.append(r)
    return pd.DataFrame(rows)


def _tau_or_nan(x: pd.Series, y: pd.Series) -> float:
    ok = x.notna() & y.notna()
    return kendall_tau_b(x[ok], y[ok]) if ok.sum() >= 2 else float("nan")


def order_agreement(types: pd.DataFrame) -> dict[str, Any]:
    """Kendall tau-b over the driver types: the goal's two (mean ĉ_1 vs speedFactor, mean
    ĉ_2 vs tau), each per family, every component against both parameters and against the
    behaviour it stands for, and the design's own tau(speedFactor, tau)."""
    c1, c2, c3 = (f"{c}_mean" for c in schema.mu_hat_cols())
    out: dict[str, Any] = {
        "tau_c1_speed_factor": json_float(_tau_or_nan(types.speed_factor, types[c1])),
        "tau_c2_tau": json_float(_tau_or_nan(types.tau, types[c2])),
    }
    out["goal_c1_met"] = bool(out["tau_c1_speed_factor"] is not None
                              and out["tau_c1_speed_factor"] >= GOAL_TAU)
    out["goal_c2_met"] = bool(out["tau_c2_tau"] is not None and out["tau_c2_tau"] >= GOAL_TAU)
    out["goal_met"] = out["goal_c1_met"] and out["goal_c2_met"]
    out["by_family"] = {
        fam: {"types": int(len(g)),
              "tau_c1_speed_factor": json_float(_tau_or_nan(g.speed_factor, g[c1])),
              "tau_c2_tau": json_float(_tau_or_nan(g.tau, g[c2]))}
        for fam, g in types.groupby("family", sort=False)}
    out["matrix"] = {
        f"c{j + 1}": {"speed_factor": json_float(_tau_or_nan(types.speed_factor, types[c])),
                      "tau": json_float(_tau_or_nan(types.tau, types[c])),
                      "mean_speed": json_float(_tau_or_nan(types.mean_speed_mps, types[c])),
                      "mean_time_gap": json_float(_tau_or_nan(types.mean_time_gap_s, types[c])),
                      "accel_std": json_float(_tau_or_nan(types.accel_std_mps2, types[c]))}
        for j, c in enumerate((c1, c2, c3))}
    out["behaviour"] = {
        "tau_speed_factor_mean_speed": json_float(_tau_or_nan(types.speed_factor,
                                                              types.mean_speed_mps)),
        "tau_tau_mean_time_gap": json_float(_tau_or_nan(types.tau, types.mean_time_gap_s)),
    }
    out["design_tau_speed_factor_tau"] = json_float(_tau_or_nan(types.speed_factor, types.tau))
    return out


# ------------------------------------------------------------------ the report
def drivers_report(out: str | Path, cfg: ScenarioConfig, types: list[DriverType], *,
                   vehicles: int = 50, min_steps: int = 100, max_steps: int = 6000,
                   workers: int = 1, overwrite: bool = False, command: str = "",
                   progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    """Run every driver type and write the report directory ``out``.

    Writes (atomically: the directory appears complete or not at all) REPORT.md,
    drivers.png, vehicles.csv (one row per selected vehicle), types.csv (one per type),
    summary.json and config.yaml (the base scenario).

    Args:
        out: the report directory (new or empty, or replaced with ``overwrite``).
        cfg: the base scenario; its seed is every run's root seed.
        types: the driver types (:func:`driver_types`).
        vehicles: vehicles per type [veh], >= 1.
        min_steps: shortest observation of a selected vehicle [steps], >= 1.
        max_steps: longest run per type [steps], >= 1.
        workers: runs in parallel (processes; libsumo runs one simulation per process).
        overwrite: replace a non-empty ``out`` once the new report is complete.
        command: the command line, for the report.
        progress: called ``(done, total, type name)`` after each finished type.

    Returns:
        The summary (also in summary.json).

    Raises:
        ValueError: a count below its minimum, or no types.
        OutputError: ``out`` cannot become the report directory (checked before any run).
    """
    for name, v, low in (("vehicles", vehicles, 1), ("min_steps", min_steps, 1),
                         ("max_steps", max_steps, 1), ("workers", workers, 1)):
        if int(v) < low:
            raise ValueError(f"{name} {v}; need an integer >= {low}")
    if not types:
        raise ValueError("no driver types to run")
    io.check_out_dir(out, overwrite)  # before the simulations, not after
    from charsim.parallel import imap

    jobs = [DriverJob(t, cfg, int(vehicles), int(min_steps), int(max_steps)) for t in types]
    t0 = time.perf_counter()
    results: dict[int, dict[str, Any]] = {}
    for k, res in imap(run_driver_type, jobs, workers):
        results[k] = res
        if progress is not None:
            progress(len(results), len(jobs), res["driver_type"])
    wall = time.perf_counter() - t0
    runs = [results[k] for k in range(len(jobs))]
    veh = pd.DataFrame([r for res in runs for r in res["rows"]], columns=VEHICLE_COLUMNS)
    if veh.empty:
        raise ValueError(f"no vehicle arrived after >= {min_steps} observed steps within "
                         f"{max_steps} steps; raise --max-steps")
    table = type_table(veh)
    run_info = {res["driver_type"]: res for res in runs}
    table["sim_steps"] = [run_info[n]["steps_run"] for n in table.driver_type]
    table["complete"] = [run_info[n]["complete"] for n in table.driver_type]
    table["collisions"] = [run_info[n]["counts"]["collisions"] for n in table.driver_type]
    table["teleports"] = [run_info[n]["counts"]["teleports"] for n in table.driver_type]
    missing = [t.name for t in types if t.name not in set(table.driver_type)]
    agree = order_agreement(table)
    summary = {
        "command": command,
        "scenario": cfg.name, "seed": cfg.sim.seed, "density_veh_h_per_entry": cfg.demand.density,
        "step_length_s": cfg.sim.step_length, "iin": cfg.inference.model or "the shipped LSTM",
        "observer_noise": cfg.observer.noise,
        "vehicles_requested": int(vehicles), "min_steps": int(min_steps),
        "max_steps": int(max_steps),
        "estimate": "final: the online IIN's estimate at the vehicle's last observed step",
        "selection": (f"per type, the first {vehicles} vehicles by departure that arrived at "
                      f"their exit after >= {min_steps} observed steps"),
        "vehicles_min_per_type": int(table.vehicles.min()),
        "types_short": [n for n in table.driver_type[~table.complete]] + missing,
        "goal_tau": GOAL_TAU,
        **agree,
        "types": [{k: (json_float(v) if isinstance(v, float) else v) for k, v in r.items()}
                  for r in table.to_dict("records")],
        "wall_time_s": round(wall, 1), "workers": int(workers),
    }
    with io.staged_dir(out, overwrite) as tmp:
        veh.to_csv(tmp / "vehicles.csv", index=False, float_format="%.6g")
        table.to_csv(tmp / "types.csv", index=False, float_format="%.6g")
        (tmp / "config.yaml").write_text(cfg.to_yaml())
        io.write_json(tmp / "summary.json", summary)
        plot_drivers(veh, table, tmp / "drivers.png")
        (tmp / "REPORT.md").write_text(report_markdown(summary, table, types))
    return summary


def plot_drivers(veh: pd.DataFrame, table: pd.DataFrame, path: str | Path) -> Path:
    """drivers.png: top, per type the spread of ĉ_1..3 (box: quartiles, whiskers 10-90 %,
    dot: mean); bottom, mean ĉ_1 vs speedFactor, mean ĉ_2 vs tau (± std), one marker per
    family."""
    from charsim.plots import NAMES, pyplot

    plt = pyplot()
    names = list(table.driver_type)
    fam_marker = {"Krauss": "o", "IDM": "s", "ACC": "^"}
    fam_colour = {"Krauss": "tab:blue", "IDM": "tab:orange", "ACC": "tab:green"}
    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    for j, c in enumerate(schema.mu_hat_cols()):
        ax = axes[0, j]
        data = [veh.loc[veh.driver_type == n, c].to_numpy() for n in names]
        bp = ax.boxplot(data, whis=(10, 90), showfliers=False, patch_artist=True)
        for patch, fam in zip(bp["boxes"], table.family):
            patch.set_facecolor(fam_colour.get(fam, "tab:grey"))
            patch.set_alpha(0.45)
        ax.plot(range(1, len(names) + 1), table[f"{c}_mean"], "k.", ms=7)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=60, ha="right", fontsize=7)
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"ĉ_{j + 1} ({NAMES[j]}) per driver type")
        ax.grid(alpha=0.3, axis="y")
    for ax, x, c, xl in ((axes[1, 0], "speed_factor", schema.mu_hat_cols()[0], "speedFactor [-]"),
                         (axes[1, 1], "tau", schema.mu_hat_cols()[1], "tau [s]")):
        for fam, g in table.groupby("family", sort=False):
            ax.errorbar(g[x], g[f"{c}_mean"], yerr=g[f"{c}_std"], fmt=fam_marker.get(fam, "o"),
                        color=fam_colour.get(fam, "tab:grey"), capsize=3, label=fam)
        ax.set_xlabel(xl)
        ax.set_ylabel(f"mean {c.replace('c_mu_hat_', 'ĉ_')} (± std over vehicles)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    ax = axes[1, 2]
    for fam, g in table.groupby("family", sort=False):
        ax.scatter(g.mean_time_gap_s, g[f"{schema.mu_hat_cols()[1]}_mean"],
                   marker=fam_marker.get(fam, "o"), color=fam_colour.get(fam, "tab:grey"),
                   label=fam)
    ax.set_xlabel("mean time gap to the leader, measured [s]")
    ax.set_ylabel("mean ĉ_2")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    axes[1, 0].set_title("desired speed vs ĉ_1")
    axes[1, 1].set_title("desired headway vs ĉ_2")
    axes[1, 2].set_title("headway shown vs ĉ_2")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _f(v: Any, fmt: str = ".3f") -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def report_markdown(s: dict[str, Any], table: pd.DataFrame, types: list[DriverType]) -> str:
    """REPORT.md of :func:`drivers_report` from its summary and type table."""
    c1, c2, c3 = schema.mu_hat_cols()
    lines = [
        "# What SUMO's own drivers read as",
        "",
        f"Produced by `{s['command']}` in {s['wall_time_s'] / 60:.1f} min "
        f"({s['workers']} worker(s)); every number here is in `types.csv`, `vehicles.csv` "
        "and `summary.json` of this directory.",
        "",
        f"Scenario `{s['scenario']}` with no controlled vehicle: every vehicle is a SUMO "
        f"driver, observed and inferred by the online IIN ({s['iin']}, observer noise "
        f"{s['observer_noise']:g}) as a `background` vehicle. One run per driver type, every "
        f"vehicle of that type; density {s['density_veh_h_per_entry']:g} veh/h per entry, step "
        f"{s['step_length_s']:g} s, the same root seed {s['seed']} for every type (same arrivals "
        f"and routes). Vehicles: {s['selection']} (at most {s['max_steps']} steps). Estimate: "
        f"{s['estimate']} (the whole trajectory, entry to exit).",
        "",
        "Driver types: the scenario's `background` vTypeDistribution (five Krauss drivers, "
        "timid to aggressive: speedFactor rises while tau falls) and, for contrast, SUMO's IDM "
        "and ACC at the four corners of speedFactor {0.85, 1.2} × tau {0.8, 2.0} s, so within "
        "each contrast model the two are not confounded (Kendall tau-b of speedFactor vs tau "
        f"over all the types: {_f(s['design_tau_speed_factor_tau'], '+.2f')}).",
        "",
        "![ĉ per driver type](drivers.png)",
        "",
        "## Per driver type",
        "",
        "ĉ: mean ± std over the vehicles [10 %, 90 % quantiles]; speed, time gap (to a leader "
        "within 100 m while moving), accel std: means over the vehicles of what they did.",
        "",
        "| type | model | speedFactor | tau [s] | vehicles | ĉ_1 (speed) | ĉ_2 (safety) | "
        "ĉ_3 (comfort) | speed [m/s] | time gap [s] | accel std [m/s²] |",
        "|---|---|---:|---:|---:|---|---|---|---:|---:|---:|",
    ]
    for r in table.to_dict("records"):
        cells = [f"`{r['driver_type']}`", r["family"], f"{r['speed_factor']:g}", f"{r['tau']:g}",
                 str(r["vehicles"]) + ("" if r["complete"] else " (short)")]
        for c in (c1, c2, c3):
            cells.append(f"{r[c + '_mean']:.3f} ± {_f(r[c + '_std'])} "
                         f"[{r[c + '_p10']:.2f}, {r[c + '_p90']:.2f}]")
        cells += [f"{r['mean_speed_mps']:.2f}", _f(r["mean_time_gap_s"], ".2f"),
                  f"{r['accel_std_mps2']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    short = s["types_short"]
    if short:
        lines += ["", f"**Fewer than {s['vehicles_requested']} vehicles** within "
                  f"{s['max_steps']} steps: {', '.join(f'`{n}`' for n in short)}."]
    ok1, ok2 = s["goal_c1_met"], s["goal_c2_met"]
    lines += [
        "",
        "## Goal: the orders agree (Kendall tau-b over the driver types, >= "
        f"{s['goal_tau']:g} each)",
        "",
        "| order | Kendall tau-b | goal |",
        "|---|---:|---|",
        f"| mean ĉ_1 vs speedFactor | {_f(s['tau_c1_speed_factor'], '+.3f')} | "
        f"{'met' if ok1 else 'NOT met'} |",
        f"| mean ĉ_2 vs tau | {_f(s['tau_c2_tau'], '+.3f')} | {'met' if ok2 else 'NOT met'} |",
        "",
        "Per model (few types each, so coarse: with IDM's or ACC's four corners tau-b is one "
        "of 0, ±0.5, ±1):",
        "",
        "| model | types | ĉ_1 vs speedFactor | ĉ_2 vs tau |",
        "|---|---:|---:|---:|",
    ]
    for fam, e in s["by_family"].items():
        lines.append(f"| {fam} | {e['types']} | {_f(e['tau_c1_speed_factor'], '+.3f')} | "
                     f"{_f(e['tau_c2_tau'], '+.3f')} |")
    m = s["matrix"]
    lines += [
        "",
        "Every component against both parameters and against what the drivers did "
        "(Kendall tau-b over the types):",
        "",
        "| | speedFactor | tau | mean speed | mean time gap | accel std |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for k, e in m.items():
        lines.append(f"| mean ĉ_{k[1:]} | {_f(e['speed_factor'], '+.2f')} | "
                     f"{_f(e['tau'], '+.2f')} | "
                     f"{_f(e['mean_speed'], '+.2f')} | {_f(e['mean_time_gap'], '+.2f')} | "
                     f"{_f(e['accel_std'], '+.2f')} |")
    b = s["behaviour"]
    lines += [
        "",
        f"The parameters in the drivers' behaviour: tau-b(speedFactor, mean speed) = "
        f"{_f(b['tau_speed_factor_mean_speed'], '+.2f')}, tau-b(tau, mean time gap) = "
        f"{_f(b['tau_tau_mean_time_gap'], '+.2f')}.",
        "",
        "## Where it holds and where it does not",
        "",
    ]
    lines += _reading(s)
    lines += [
        "",
        "Why it need not hold: the IIN was trained on (o, a) pairs of the universal policy "
        "Π(a | o; c) only, and reads a vehicle as the character whose policy would act most like "
        "it. SUMO's drivers are out of that distribution: Krauss dawdles at random (its `sigma`), "
        "IDM and ACC follow their own control laws, none of them weighs speed, safety and "
        "comfort as the policy's reward does, and their actions are read as realised "
        "accelerations scaled by the `charsim_rl` vType's accel/decel. What they read as is a "
        "projection of their behaviour onto the policy's character space, not a measurement of "
        "speedFactor or tau.",
        "",
    ]
    return "\n".join(lines)


def _reading(s: dict[str, Any]) -> list[str]:
    """Plain statements of what held, computed from the numbers."""
    out = []
    t1, t2 = s["tau_c1_speed_factor"], s["tau_c2_tau"]
    b = s["behaviour"]
    m = s["matrix"]
    if t1 is not None:
        line = (f"- **ĉ_1 vs speedFactor**: tau-b {t1:+.3f}, the goal is "
                f"{'met' if s['goal_c1_met'] else 'not met'}.")
        sp = b["tau_speed_factor_mean_speed"]
        if not s["goal_c1_met"] and sp is not None:
            line += (f" speedFactor in the speeds the drivers kept: tau-b(speedFactor, mean "
                     f"speed) {sp:+.2f}; ĉ_1 against that mean speed: "
                     f"{_f(m['c1']['mean_speed'], '+.2f')}.")
        out.append(line)
    if t2 is not None:
        verdict = "met" if s["goal_c2_met"] else "not met"
        line = f"- **ĉ_2 vs tau**: tau-b {t2:+.3f}, the goal is {verdict}."
        tg = b["tau_tau_mean_time_gap"]
        c2_tg = m["c2"]["mean_time_gap"]
        c2_sf = m["c2"]["speed_factor"]
        if s["goal_c2_met"] and tg is not None and tg < GOAL_TAU:
            line += (f" tau itself shows only weakly in the mean time gap the drivers kept "
                     f"(tau-b(tau, mean time gap) {tg:+.2f}; ĉ_2 against that time gap "
                     f"{_f(m['c2']['mean_time_gap'], '+.2f')}): ĉ_2 orders the types by more of "
                     "their driving than that mean.")
        if not s["goal_c2_met"] and tg is not None:
            if tg < GOAL_TAU:
                line += (f" tau shows only weakly in the time gaps the drivers kept (tau-b(tau, "
                         f"mean time gap) {tg:+.2f}): ĉ_2 cannot order what the behaviour does "
                         "not show.")
            if c2_tg is not None:
                line += (f" ĉ_2 against the time gap the drivers kept: {c2_tg:+.2f}; against "
                         f"speedFactor: {_f(c2_sf, '+.2f')}.")
        out.append(line)
    fam = s["by_family"]
    for name, e in fam.items():
        bits = []
        for key, label in (("tau_c1_speed_factor", "ĉ_1 vs speedFactor"),
                           ("tau_c2_tau", "ĉ_2 vs tau")):
            v = e[key]
            if v is not None and v < GOAL_TAU:
                bits.append(f"{label} {v:+.3f}")
        if bits:
            out.append(f"- {name} alone falls short: {', '.join(bits)}.")
    return out
