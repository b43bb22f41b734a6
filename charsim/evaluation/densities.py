"""Batch evaluation over traffic densities (``charsim eval densities``).

A *sweep* is the cartesian product densities x noises x seeds x nets. Each *cell* is one
fresh simulation of the base scenario with the universal policy driving the controlled
vehicles and the online IIN inferring every one of them (observer noise = the cell's
noise). A cell is a pure function of its definition: the same cell gives the same
numbers in any process, on any worker, in any order (tested).

    spec = sweep_from("sweep.yaml", seeds=[1, 2])      # YAML + overrides, validated
    res = run_sweep(spec, "runs/dens", workers=2)      # or backend="ray", address=...
    res.results                                        # one row per cell (DataFrame)

Output directory::

    sweep.json            the resolved spec, the base scenario, model/net hashes, cell ids
    cells/<cell_id>.json  one file per finished cell, written atomically the moment it ends
    results.parquet/.csv  one row per cell (columns: :data:`RESULT_COLUMNS`)
    quantiles.parquet/.csv behaviour per character quantile (:data:`QUANTILE_COLUMNS`)
    vehicles.parquet      per scored vehicle: true and final inferred character, behaviour
    SUMMARY.md            tables and the plots below
    accuracy_vs_density.png, traffic_vs_density.png

An interrupted sweep (Ctrl-C, a killed process, a lost Ray node) loses at most the cells
that were running: a rerun with the same spec and output directory skips every cell whose
file exists. A *different* spec (or changed model/net/scenario files) in an existing sweep
directory is refused unless ``overwrite`` (which empties the directory first).

Choices, documented once:

- **Accuracy** is the paper's ``1 - ||c_mu - ĉ_mu||^2 / N`` of each vehicle's *final*
  running estimate, i.e. at the end of its trajectory (when it left the network, or at the
  end of the run for vehicles still driving), over vehicles observed for at least
  ``min_steps`` steps. ``mse = 1 - accuracy``; the *prior* is the centre of the c_mu box
  (the best guess without observations); ``mse_ratio = mse / prior_mse`` (< 1: the IIN
  beats the prior).
- **Traffic measures** skip the first ``warmup_s`` seconds (the network starts empty):
  ``mean_speed_mps`` is the space-mean speed of *all* vehicles (every vehicle-step after
  warm-up), ``throughput_veh_h`` the vehicles (all) that reached their exit per hour of
  simulated time after warm-up, network total. Collisions and teleports count the whole
  run. ``mean_time_gap_s`` is over controlled vehicle-steps with a leader within 100 m
  while moving (>= 1 m/s; a stopped vehicle's time gap is undefined).
- **Character quantiles**: for each component j, c_mu_j is binned into ``quantiles`` equal
  bins of the character box [low, high]. c_mu is drawn uniformly from that box, so these
  are the prior quantiles, with the same edges in every cell (cells stay comparable).
  Per bin: vehicles, mean of their mean speed, mean time gap, acceleration std, accuracy.
- Each cell runs torch on one thread (cells run in parallel processes; it also makes the
  numbers independent of the thread count).
- Parallelism is processes (libsumo allows one simulation per process): ``local`` is a
  :class:`~concurrent.futures.ProcessPoolExecutor` with ``spawn`` (``workers=1`` runs in
  this process), ``ray`` submits cells as Ray tasks and collects them with ``ray.wait``.
  On a Ray cluster every node needs charsim installed and the model/net paths readable
  at the same absolute paths (shared filesystem or identical install).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from charsim import __version__, io
from charsim.config import ScenarioConfig, _format_validation_error, build_config, read_yaml_mapping
from charsim.errors import ConfigError
from charsim.registry import Registry

log = logging.getLogger(__name__)

FORMAT = "charsim-density-sweep/1"
"""Identifier of the sweep directory layout, stored in ``sweep.json``."""
SPEC_FILE = "sweep.json"
CELLS_DIR = "cells"
_LOCK = ".sweep.lock"
_OWNED = (SPEC_FILE, CELLS_DIR, _LOCK, "results.parquet", "results.csv", "quantiles.parquet",
          "quantiles.csv", "vehicles.parquet", "SUMMARY.md", "accuracy_vs_density.png",
          "traffic_vs_density.png")
GAP_RANGE_M = 100.0  # [m] a leader farther than this does not count for the time gap
MOVING_MPS = 1.0  # [m/s] slower vehicle-steps have no meaningful time gap
DEFAULT_DENSITIES = (200.0, 400.0, 800.0, 1200.0)  # [veh/h per entry]
DEFAULT_SEEDS = (1001,)  # evaluation seeds, outside the training seeds (as `eval policy`)
WALL_COLUMNS = ("wall_time_s",)
"""Columns that measure the machine, not the simulation (differ between reruns)."""

RESULT_COLUMNS = (
    "cell_id", "density", "noise", "seed", "net", "steps", "sim_time_s", "warmup_s",
    "inserted", "inserted_controlled", "arrived", "arrived_controlled",
    "throughput_veh_h", "mean_speed_mps", "mean_speed_controlled_mps", "mean_time_gap_s",
    "collisions", "collisions_controlled", "teleports", "teleports_controlled",
    "vehicles_scored", "finished_scored", "accuracy_mean", "accuracy_std", "prior_accuracy_mean",
    "mse", "prior_mse", "mse_ratio", "sigma_mae", "mean_steps_observed", "wall_time_s",
)
"""Columns of ``results.parquet`` (units: density [veh/h per entry], noise [normalised
units], times [s], speeds [m/s], throughput [veh/h], counts [veh], accuracy/mse [-])."""

QUANTILE_COLUMNS = (
    "cell_id", "density", "noise", "seed", "net", "component", "name", "quantile",
    "c_low", "c_high", "vehicles", "mean_speed_mps", "mean_time_gap_s", "accel_std_mps2",
    "accuracy_mean",
)
"""Columns of ``quantiles.parquet``: one row per cell, character component and bin."""

Progress = Callable[[int, int, "str | None"], None]
"""``progress(done, total, cell_id)``: called once at the start (``cell_id=None``, done =
cells already finished) and after every cell that finishes."""


# ---------------------------------------------------------------------------- the spec
# per list: (what one value is called, is it valid, what is valid)
_RANGES = {
    "densities": ("density {} veh/h per entry", lambda d: math.isfinite(d) and d >= 0,
                  "need a finite number >= 0"),
    "noises": ("noise {}", lambda s: math.isfinite(s) and s >= 0,
               "need a finite number >= 0 [normalised units]"),
    "seeds": ("seed {}", lambda s: 0 <= s <= 2**31 - 1, "need an integer in [0, 2147483647]"),
}


class SweepSpec(BaseModel):
    """What to sweep (validated; unknown keys rejected). YAML keys = these fields.

    Relative paths are taken from the current directory (as in scenario files) and
    stored resolved.
    """

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    densities: list[float] = Field(default_factory=lambda: list(DEFAULT_DENSITIES))
    """Arrival rates to sweep [veh/h per entry], each finite and >= 0."""
    noises: list[float] = Field(default_factory=lambda: [0.0])
    """Observer noise levels sigma [normalised units], each finite and >= 0."""
    seeds: list[int] = Field(default_factory=lambda: list(DEFAULT_SEEDS))
    """Root seeds of the simulations [-], each in [0, 2^31 - 1]."""
    nets: list[str | None] = Field(default_factory=lambda: [None])
    """SUMO networks (.net.xml); ``null`` = the scenario's (shipped roundabout if unset)."""
    steps: int | None = Field(None, ge=1)
    """Simulation steps per cell [steps]; ``None`` = the scenario's ``sim.steps``."""
    scenario: str = "default"
    """Base scenario: a shipped name (``default``, ``dense``...) or a YAML file."""
    policy: str | None = None
    """Policy model (``policy.zip``) driving the controlled vehicles; ``None`` = shipped."""
    iin: str | None = None
    """IIN model (directory or ``iin.pt``); ``None`` = the shipped LSTM IIN."""
    min_steps: int = Field(50, ge=1)
    """Shortest observation that counts in the accuracy [steps]."""
    quantiles: int = Field(4, ge=1, le=20)
    """Bins per character component in the behaviour table [-]."""
    warmup_s: float = Field(0.0, ge=0.0)
    """Simulated time left out of the traffic measures (network filling up) [s]."""

    @field_validator("densities", "noises", "seeds", "nets")
    @classmethod
    def _non_empty_unique(cls, v: list[Any], info: Any) -> list[Any]:
        if not v:
            raise ValueError(f"{info.field_name} is empty; give at least one value")
        seen: set[Any] = set()
        for x in v:
            if x in seen:
                raise ValueError(f"{info.field_name} lists {x!r} twice; each value once")
            seen.add(x)
        return v

    @field_validator("densities", "noises", "seeds")
    @classmethod
    def _in_range(cls, v: list[Any], info: Any) -> list[Any]:
        what, ok, valid = _RANGES[info.field_name]
        for x in v:
            if not ok(x):
                raise ValueError(f"{what.format(x)} is invalid; {valid}")
        return v

    @field_validator("warmup_s")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError(f"warmup_s={v} must be a finite duration [s]")
        return v

    @model_validator(mode="after")
    def _names(self) -> SweepSpec:
        for n in self.nets:
            if n is not None and not n.strip():
                raise ValueError("nets holds an empty path; give a .net.xml file or null")
        return self

    def resolved(self) -> SweepSpec:
        """The same spec with file paths made absolute (what ``sweep.json`` stores)."""
        def absolute(p: str | None) -> str | None:
            return None if p is None else str(Path(p).expanduser().resolve())

        from charsim.config import example_scenarios

        sp = Path(self.scenario)
        if self.scenario in example_scenarios() and not sp.exists():
            scen = self.scenario  # a shipped name
        elif sp.exists() or sp.suffix in (".yaml", ".yml"):
            scen = str(absolute(self.scenario))
        else:
            scen = self.scenario  # neither: base_config names it in its error
        return self.model_copy(update={
            "nets": [absolute(n) for n in self.nets], "policy": absolute(self.policy),
            "iin": absolute(self.iin), "scenario": scen,
        })


def _spec_error(exc: ValidationError, source: str) -> ConfigError:
    err = exc.errors()[0]
    whole_list = len(err["loc"]) == 1 and isinstance(err.get("input"), list)
    if err["type"] != "extra_forbidden" and whole_list:
        # list validators name the bad element themselves
        return ConfigError(f"{source}: {err['loc'][0]}: {err['msg'].removeprefix('Value error, ')}")
    if err["type"] == "extra_forbidden":
        valid = ", ".join(SweepSpec.model_fields)
        return ConfigError(f"{_format_validation_error(exc, source)}; valid keys: {valid}")
    return ConfigError(_format_validation_error(exc, source))


def build_sweep(data: dict[str, Any] | None = None, source: str = "sweep") -> SweepSpec:
    """Validate a plain dict into a :class:`SweepSpec`.

    Raises:
        ConfigError: unknown key, wrong type or bad value; the message names it.
    """
    try:
        return SweepSpec.model_validate(data or {})
    except ValidationError as exc:
        raise _spec_error(exc, source) from None


def load_sweep_data(path: str | Path) -> dict[str, Any]:
    """Read a sweep YAML file into a plain mapping (not yet validated).

    Raises:
        ConfigError: missing file, not UTF-8, malformed YAML or not a mapping.
    """
    return read_yaml_mapping(path, "sweep file")


def sweep_from(path: str | Path | None = None, **overrides: Any) -> SweepSpec:
    """A spec from an optional YAML file with ``field=value`` overrides (``None`` skipped).

    Raises:
        ConfigError: as :func:`load_sweep_data` and :func:`build_sweep`.
    """
    data = load_sweep_data(path) if path is not None else {}
    data.update({k: v for k, v in overrides.items() if v is not None})
    source = str(path) if path is not None else "sweep"
    if path is not None and any(v is not None for v in overrides.values()):
        source = f"{path} + options"
    return build_sweep(data, source=source)


# ---------------------------------------------------------------------------- cells
@dataclass(frozen=True)
class Cell:
    """One simulation of a sweep (picklable: it travels to worker processes and Ray tasks).

    Attributes:
        id: stable id, e.g. ``d400_n0.1_s1001_default`` (net: ``default`` or
            ``<stem>-<hash of the path>``).
        density: [veh/h per entry]; noise: observer sigma [normalised units]; seed: root seed.
        net: absolute network path, ``None`` = the scenario's.
        config: the cell's complete scenario (``ScenarioConfig.model_dump(mode="json")``).
        min_steps, quantiles, warmup_s: see :class:`SweepSpec`.
    """

    id: str
    density: float
    noise: float
    seed: int
    net: str | None
    config: dict[str, Any] = field(repr=False, compare=True)
    min_steps: int = 50
    quantiles: int = 4
    warmup_s: float = 0.0


def _num(x: float) -> str:
    return f"{x:.12g}"


def net_label(net: str | None) -> str:
    """Short, stable, filename-safe label of a network path (``default`` for ``None``)."""
    if net is None:
        return "default"
    stem = Path(net).name.removesuffix(".gz").removesuffix(".xml").removesuffix(".net")
    stem = "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in stem) or "net"
    return f"{stem}-{hashlib.sha1(net.encode()).hexdigest()[:6]}"


def cell_id(density: float, noise: float, seed: int, net: str | None) -> str:
    """The id of a cell (also its file name under ``cells/``)."""
    return f"d{_num(density)}_n{_num(noise)}_s{seed}_{net_label(net)}"


def _resolve_scenario(name: str) -> ScenarioConfig:
    from charsim.config import example_scenarios, load_config

    examples = example_scenarios()
    p = Path(name)
    if p.exists() or p.suffix in (".yaml", ".yml"):
        return load_config(p)
    if name in examples:
        return load_config(examples[name])
    raise ConfigError(f"scenario '{name}' is neither a file nor a shipped scenario; "
                      f"shipped: {', '.join(sorted(examples))}")


def base_config(spec: SweepSpec) -> ScenarioConfig:
    """The scenario every cell starts from: ``spec.scenario`` with policy control and
    inference switched on, ``spec.steps`` / ``spec.policy`` / ``spec.iin`` applied."""
    spec = spec.resolved()
    cfg = _resolve_scenario(spec.scenario)
    data = cfg.model_dump(mode="json")
    if spec.steps is not None:
        data["sim"]["steps"] = spec.steps
    data["control"]["controller"] = "policy"
    data["control"]["model"] = spec.policy
    data["inference"]["enabled"] = True
    data["inference"]["model"] = spec.iin
    data["inference"]["publish"] = False  # nobody reads SUMO parameters in a batch run
    if data["sim"]["gui"]:
        raise ConfigError("the scenario has sim.gui=true; a sweep runs headless: set sim.gui=false")
    out = build_config(data, source="sweep")
    dur = out.sim.steps * out.sim.step_length
    if spec.warmup_s >= dur:
        raise ConfigError(f"warmup_s={spec.warmup_s:g} s is not shorter than a cell "
                          f"({out.sim.steps} steps x {out.sim.step_length:g} s = {dur:g} s)")
    return out


def make_cells(spec: SweepSpec) -> list[Cell]:
    """The cells of ``spec`` in a fixed order: nets, noises, seeds, densities (outer to
    inner) — the order of the combined tables.

    Raises:
        ConfigError: the scenario or a resulting cell config is invalid.
    """
    spec = spec.resolved()
    base = base_config(spec).model_dump(mode="json")
    cells = []
    for net in spec.nets:
        for noise in spec.noises:
            for seed in spec.seeds:
                for density in spec.densities:
                    data = json.loads(json.dumps(base))
                    data["sim"]["seed"] = int(seed)
                    data["demand"]["density"] = float(density)
                    data["demand"]["total_density"] = None
                    data["observer"]["noise"] = float(noise)
                    if net is not None:
                        data["net"] = net
                    cid = cell_id(density, noise, seed, net)
                    build_config(data, source=f"cell {cid}")  # fail here, not in a worker
                    cells.append(Cell(cid, float(density), float(noise), int(seed), net, data,
                                      spec.min_steps, spec.quantiles, spec.warmup_s))
    return cells


# ---------------------------------------------------------------------------- one cell
_POLICIES: dict[tuple[str, int, int], Any] = {}


def _policy_controller(path: str | None) -> Any:
    """The policy controller for ``path``, loaded once per process (it is stateless)."""
    from charsim.policy.controller import PolicyController, shipped_policy_path

    p = Path(path) if path is not None else shipped_policy_path()
    st = p.stat() if p.is_file() else None
    key = (str(p), st.st_mtime_ns if st else 0, st.st_size if st else 0)
    if key not in _POLICIES:
        _POLICIES.clear()
        _POLICIES[key] = PolicyController(path)
    return _POLICIES[key]


class _TrafficProbe:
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


def _f(x: Any) -> float | None:
    """A JSON-safe float (NaN/None -> None)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _behaviour(steps: pd.DataFrame, warmup_steps: int) -> pd.DataFrame:
    """Per controlled vehicle after warm-up: n_steps, mean_speed, mean_time_gap, accel_std."""
    cols = ["vehicle_id", "n_steps", "mean_speed", "mean_time_gap", "accel_std"]
    if steps.empty:
        return pd.DataFrame(columns=cols)
    df = steps[steps["step"] >= warmup_steps]
    ok = (df["gap_leader"] <= GAP_RANGE_M) & (df["speed"] >= MOVING_MPS)
    tg = df["time_gap_leader"].where(ok)
    df = df.assign(tg=tg)
    g = df.groupby("vehicle_id", sort=True)
    return g.agg(n_steps=("step", "size"), mean_speed=("speed", "mean"),
                 mean_time_gap=("tg", "mean"), accel_std=("accel", "std")).reset_index()


def run_cell(cell: Cell) -> dict[str, Any]:
    """Simulate one cell; its metrics, behaviour-by-quantile rows and scored vehicles.

    Deterministic for a cell (seeded world, observer and policy; torch on one thread).

    Returns:
        ``{"cell_id", "metrics": {RESULT_COLUMNS...}, "quantiles": [rows], "vehicles": [rows]}``
        (plain JSON data).
    """
    import torch

    from charsim.session import Session

    cfg = build_config(cell.config, source=f"cell {cell.id}")
    dt = cfg.sim.step_length
    warmup_steps = int(round(cell.warmup_s / dt))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        session = Session(cfg, controller=_policy_controller(cfg.control.model), record=True)
        probe = _TrafficProbe(warmup_steps)
        session.add_hook(probe)
        with session:
            session.run()
            steps = session.steps_frame()
            acc = session.inference.accuracy_frame(session.world)
            summ = session.summary()
            space = session.world.space
            box = (cfg.character.low, cfg.character.high)
            n_char = space.n
    finally:
        torch.set_num_threads(threads)
    wall = time.perf_counter() - t0

    beh = _behaviour(steps, warmup_steps)
    scored = acc[acc["steps"] >= cell.min_steps] if not acc.empty else acc
    sim_time = summ["steps"] * dt
    after = sim_time - warmup_steps * dt
    tg_all = pd.Series(dtype=float)
    if not steps.empty:
        s = steps[steps["step"] >= warmup_steps]
        tg_all = s["time_gap_leader"][(s["gap_leader"] <= GAP_RANGE_M) & (s["speed"] >= MOVING_MPS)]
    metrics: dict[str, Any] = {
        "cell_id": cell.id, "density": cell.density, "noise": cell.noise, "seed": cell.seed,
        "net": net_label(cell.net), "steps": int(summ["steps"]), "sim_time_s": _f(sim_time),
        "warmup_s": _f(warmup_steps * dt),
        "inserted": summ["inserted"], "inserted_controlled": summ["inserted_controlled"],
        "arrived": summ["arrived"], "arrived_controlled": summ["arrived_controlled"],
        "throughput_veh_h": _f((summ["arrived"] - probe.arrived_at_warmup) / after * 3600.0),
        "mean_speed_mps": _f(probe.speed_sum / probe.veh_steps) if probe.veh_steps else None,
        "mean_speed_controlled_mps": _f(steps.loc[steps["step"] >= warmup_steps, "speed"].mean())
        if not steps.empty else None,
        "mean_time_gap_s": _f(tg_all.mean()) if len(tg_all) else None,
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
            "accuracy_mean": _f(scored["accuracy"].mean()),
            "accuracy_std": _f(scored["accuracy"].std(ddof=0)),
            "prior_accuracy_mean": _f(scored["prior_accuracy"].mean()),
            "mse": _f(mse.mean()), "prior_mse": _f(prior_mse.mean()),
            "mse_ratio": _f(mse.mean() / prior_mse.mean()) if prior_mse.mean() > 0 else None,
            "sigma_mae": _f(sig_err.mean()),
            "mean_steps_observed": _f(scored["steps"].mean()),
        })
    else:
        metrics.update({k: None for k in ("accuracy_mean", "accuracy_std", "prior_accuracy_mean",
                                          "mse", "prior_mse", "mse_ratio", "sigma_mae",
                                          "mean_steps_observed")})
        metrics["finished_scored"] = 0
    metrics["wall_time_s"] = round(wall, 3)
    metrics = {k: metrics[k] for k in RESULT_COLUMNS}

    # per vehicle: the scored ones with their behaviour (characters come from the truth)
    veh = pd.DataFrame()
    if len(scored):
        veh = scored.merge(beh, on="vehicle_id", how="left").sort_values("vehicle_id")
    quant = _quantile_rows(cell, veh, box, n_char)
    vehicles = [] if veh.empty else [
        {k: (_f(v) if isinstance(v, (float, np.floating)) else
             int(v) if isinstance(v, (int, np.integer)) else v) for k, v in r.items()}
        for r in veh.to_dict("records")]
    return {"cell_id": cell.id, "metrics": metrics, "quantiles": quant, "vehicles": vehicles}


def _quantile_rows(cell: Cell, veh: pd.DataFrame, box: tuple[float, float], n_char: int
                   ) -> list[dict[str, Any]]:
    from charsim.plots import NAMES

    lo, hi = box
    q = cell.quantiles
    edges = [lo + (hi - lo) * k / q for k in range(q + 1)]
    rows = []
    for j in range(n_char):
        if not veh.empty:
            # bins of the box: k/q <= (c - lo) / (hi - lo) < (k + 1)/q, the top edge included
            b = np.clip(np.floor((veh[f"c_mu_{j + 1}"].to_numpy() - lo) / (hi - lo) * q), 0, q - 1)
        for k in range(q):
            d = veh[b == k] if not veh.empty else veh
            rows.append({
                "cell_id": cell.id, "density": cell.density, "noise": cell.noise,
                "seed": cell.seed, "net": net_label(cell.net), "component": j + 1,
                "name": NAMES[j] if j < len(NAMES) else f"c{j + 1}", "quantile": k + 1,
                "c_low": _f(edges[k]), "c_high": _f(edges[k + 1]), "vehicles": int(len(d)),
                "mean_speed_mps": _f(d["mean_speed"].mean()) if len(d) else None,
                "mean_time_gap_s": _f(d["mean_time_gap"].mean()) if len(d) else None,
                "accel_std_mps2": _f(d["accel_std"].mean()) if len(d) else None,
                "accuracy_mean": _f(d["accuracy"].mean()) if len(d) else None,
            })
    return rows


# ---------------------------------------------------------------------------- backends
OnResult = Callable[[dict[str, Any]], None]
Execute = Callable[[list[Cell], OnResult], None]
BACKENDS: Registry[Callable[..., contextlib.AbstractContextManager[Execute]]] = Registry(
    "sweep backend")
"""Sweep backends by name: ``backend(workers, address)`` is a context manager yielding
``execute(cells, on_result)``, which calls ``on_result(run_cell(cell))`` for every cell as
it finishes (in any order)."""


@BACKENDS.register("local")
@contextlib.contextmanager
def _local(workers: int, address: str | None = None) -> Iterator[Execute]:
    """Local processes: ``workers`` spawned processes (``1``: this process)."""
    if address is not None:
        raise ConfigError(f"address {address!r} is only used by the ray backend; "
                          "pass backend 'ray' or drop the address")

    def run(cells: list[Cell], on_result: OnResult) -> None:
        if workers <= 1 or len(cells) <= 1:
            for c in cells:
                on_result(run_cell(c))
            return
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        # 'spawn': fresh interpreters, no libsumo state inherited from this process
        ctx = multiprocessing.get_context("spawn")
        ex = ProcessPoolExecutor(max_workers=min(workers, len(cells)), mp_context=ctx)
        try:
            pending = {ex.submit(run_cell, c) for c in cells}
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    on_result(fut.result())  # re-raises a worker's error here
        finally:
            ex.shutdown(wait=True, cancel_futures=True)

    yield run


@BACKENDS.register("ray")
@contextlib.contextmanager
def _ray(workers: int, address: str | None = None) -> Iterator[Execute]:
    """Ray tasks: on the cluster at ``address``, or a local instance with ``workers`` CPUs.

    A local instance listens on loopback only and is shut down at the end; an instance
    that was already running (or a cluster) is left as it was.
    """
    try:
        import ray
    except ImportError:
        raise ConfigError("backend 'ray' needs the ray package: "
                          "pip install 'charsim[ray]'") from None
    started = False
    if not ray.is_initialized():
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                              "logging_level": logging.WARNING}
        try:
            if address is not None:
                ray.init(address=address, **kw)
            else:
                ray.init(num_cpus=workers, _node_ip_address="127.0.0.1",
                         object_store_memory=128 * 1024**2, **kw)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ConfigError(f"cannot connect to {where}: {msg}") from None
        started = True
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_cell)

        def run(cells: list[Cell], on_result: OnResult) -> None:
            refs = [task.remote(c) for c in cells]
            try:
                while refs:
                    ready, refs = ray.wait(refs, num_returns=1)
                    try:
                        res = ray.get(ready[0])
                    except ray.exceptions.RayTaskError as exc:
                        cause = getattr(exc, "cause", None)
                        if isinstance(cause, Exception):  # the cell's own error, not Ray's wrapper
                            raise cause from None
                        raise
                    on_result(res)
            finally:
                for r in refs:
                    ray.cancel(r, force=True)

        yield run
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------------- the sweep
@dataclass(frozen=True)
class SweepResult:
    """What :func:`run_sweep` did and wrote.

    Attributes:
        out: the sweep directory; cells: cells in the sweep; ran: cells simulated now;
        skipped: cells found finished; wall_time_s: wall time of this call [s];
        results, quantiles, vehicles: the combined tables (see :func:`combine`).
    """

    out: Path
    cells: int
    ran: int
    skipped: int
    wall_time_s: float
    results: pd.DataFrame = field(repr=False)
    quantiles: pd.DataFrame = field(repr=False)
    vehicles: pd.DataFrame = field(repr=False)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _validate_models_and_nets(spec: SweepSpec, base: ScenarioConfig) -> dict[str, Any]:
    """Load the models and inspect the nets once, before anything runs; their hashes."""
    from charsim import spaces
    from charsim.iin.model import check_compatible, load_iin, resolve_model_path, shipped_iin_path
    from charsim.network import default_net, inspect_net
    from charsim.policy.controller import load_policy, shipped_policy_path

    iin_path = spec.iin if spec.iin is not None else shipped_iin_path("lstm")
    net = load_iin(iin_path)
    check_compatible(net, spaces.OBS_DIM, spaces.ACTION_DIM, source="simulation")
    load_policy(spec.policy)
    nets: dict[str, str] = {}
    for n in spec.nets:
        p = Path(n) if n is not None else (Path(base.net) if base.net else default_net())
        inspect_net(p, allow_uturn=base.demand.allow_uturn)  # NetworkError names the file
        nets[net_label(n)] = _sha256(p)
    if base.vtypes and not Path(base.vtypes).is_file():
        raise ConfigError(f"vtypes file '{base.vtypes}' does not exist")
    return {
        "policy_sha256": _sha256(Path(spec.policy) if spec.policy else shipped_policy_path()),
        "iin_sha256": _sha256(resolve_model_path(iin_path)),
        "net_sha256": nets,
    }


def _check_out(out: Path, record: dict[str, Any], overwrite: bool) -> bool:
    """Can ``out`` take this sweep? Returns True when it holds the same sweep (resume).

    Raises:
        ConfigError: ``out`` is a file, a non-empty non-sweep directory, or holds another
            sweep (without ``overwrite``).
    """
    if out.exists() and not out.is_dir():
        raise ConfigError(f"output path '{out}' exists and is not a directory")
    io._check_parent(out, create=False, probe=True)
    if not out.exists() or not any(out.iterdir()):
        return False
    spec_file = out / SPEC_FILE
    if not spec_file.is_file():
        if overwrite:
            return False
        raise ConfigError(f"output directory '{out}' is not empty and holds no {SPEC_FILE}; "
                          "choose another --out or pass --overwrite")
    try:
        old = json.loads(spec_file.read_text())
    except (OSError, json.JSONDecodeError):
        old = {}
    same = all(old.get(k) == record[k] for k in ("format", "spec", "scenario", "models", "cells"))
    if same and not overwrite:
        return True
    if not overwrite:
        diff = [k for k in ("spec", "scenario", "models") if old.get(k) != record[k]]
        what = ", ".join(diff) or "format"
        raise ConfigError(f"output directory '{out}' holds a different sweep ({what} differ); "
                          "rerun with the same spec, choose another --out or pass --overwrite")
    return False


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    """One sweep per directory at a time (the OS drops the lock if the process dies).

    The lock file is removed when the sweep ends (while still held, so a sweep that opened
    it meanwhile sees that its file is gone and takes a fresh one).
    """
    path = out / _LOCK
    for _ in range(3):
        f = open(path, "a")  # noqa: SIM115 - held for the whole sweep
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            raise ConfigError(f"another sweep is running in '{out}'; wait for it or "
                              "choose another --out") from None
        try:
            same = os.fstat(f.fileno()).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        f.close()  # the sweep before us removed this file after we opened it: retry
    else:  # pragma: no cover - three sweeps finishing in a row under our feet
        raise ConfigError(f"another sweep is running in '{out}'; wait for it or choose another --out")
    try:
        yield
    finally:
        path.unlink(missing_ok=True)
        f.close()


def finished_cells(out: str | Path) -> set[str]:
    """Ids of the cells with a complete result file in ``out``."""
    d = Path(out) / CELLS_DIR
    if not d.is_dir():
        return set()
    return {p.stem for p in d.glob("*.json") if not p.name.startswith(".")}


def run_sweep(spec: SweepSpec, out: str | Path, *, workers: int = 1, backend: str = "local",
              address: str | None = None, overwrite: bool = False,
              progress: Progress | None = None) -> SweepResult:
    """Run every cell of ``spec`` not yet finished in ``out``; write and combine results.

    Args:
        spec: the sweep.
        out: the sweep directory (created; an existing one with the same sweep is resumed).
        workers: parallel cells, >= 1 (local processes, or the CPUs of a local Ray instance).
        backend: ``local`` or ``ray`` (:data:`BACKENDS`).
        address: Ray cluster address (``ray`` backend); ``None`` starts a local instance.
        overwrite: empty an ``out`` that holds another sweep (or other files) and start over.
        progress: see :data:`Progress`.

    Raises:
        ConfigError, ModelError, NetworkError, RegistryError: bad input, detected before
            anything is written.
        SimulationError: a cell failed (the cells finished before it are kept).
    """
    t0 = time.perf_counter()
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ConfigError(f"workers={workers!r} is invalid; need an integer >= 1")
    backend_cm = BACKENDS.get(backend)
    out = Path(out)
    spec = spec.resolved()
    base = base_config(spec)
    cells = make_cells(spec)
    models = _validate_models_and_nets(spec, base)
    record = {
        "format": FORMAT, "spec": spec.model_dump(mode="json"),
        "scenario": base.model_dump(mode="json"), "models": models,
        "cells": [c.id for c in cells],
    }
    resume = _check_out(out, record, overwrite)
    with backend_cm(int(workers), address) as execute:  # Ray starts before anything is written
        out.mkdir(parents=True, exist_ok=True)
        with _locked(out):
            if not resume and overwrite:
                _clear_but_lock(out)
            cdir = out / CELLS_DIR
            cdir.mkdir(exist_ok=True)
            for stale in cdir.glob(".*"):  # temp files of a killed run
                stale.unlink(missing_ok=True)
            for stale in out.glob(".*"):  # temp files of combined tables of a killed run
                if stale.is_file() and stale.name != _LOCK and stale.name[1:].startswith(_OWNED):
                    stale.unlink(missing_ok=True)
            if not resume:
                io.write_json(out / SPEC_FILE, {**record, "charsim_version": __version__})
            done = finished_cells(out) & set(record["cells"])
            todo = [c for c in cells if c.id not in done]
            total = len(cells)
            count = [len(done)]
            if progress is not None:
                progress(count[0], total, None)

            def on_result(res: dict[str, Any]) -> None:
                io.write_json(cdir / f"{res['cell_id']}.json", res)
                count[0] += 1
                if progress is not None:
                    progress(count[0], total, res["cell_id"])

            log.info("sweep %s: %d cells, %d finished before, %d to run (%s, %d workers)",
                     out, total, len(done), len(todo), backend, workers)
            if todo:
                execute(todo, on_result)
            results, quantiles, vehicles = write_report(out)
    return SweepResult(out, len(cells), len(todo), len(done), round(time.perf_counter() - t0, 3),
                       results, quantiles, vehicles)


def _clear_but_lock(out: Path) -> None:
    for p in out.iterdir():
        if p.name == _LOCK:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


# ---------------------------------------------------------------------------- report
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


def summary_markdown(results: pd.DataFrame, quantiles: pd.DataFrame, record: dict[str, Any],
                     plots: Sequence[str] = ()) -> str:
    """The ``SUMMARY.md`` text of a sweep."""
    spec = record["spec"]
    sim = record["scenario"]["sim"]
    lines = ["# Density sweep", ""]
    n_cells = len(record["cells"])
    lines += [f"{len(results)} of {n_cells} cells finished. Spec (`sweep.json` holds it all):", ""]
    lines += [f"- densities [veh/h per entry]: {', '.join(_num(d) for d in spec['densities'])}",
              f"- observer noise [normalised units]: {', '.join(_num(n) for n in spec['noises'])}",
              f"- seeds: {', '.join(str(s) for s in spec['seeds'])}",
              f"- nets: {', '.join(n or 'scenario default' for n in spec['nets'])}",
              f"- scenario: {spec['scenario']}; steps per cell: "
              f"{sim['steps']} x {sim['step_length']:g} s;"
              f" warm-up {spec['warmup_s']:g} s",
              f"- policy: {spec['policy'] or 'shipped'}; IIN: {spec['iin'] or 'shipped LSTM'}; "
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


__all__ = [
    "BACKENDS", "Cell", "DEFAULT_DENSITIES", "DEFAULT_SEEDS", "FORMAT", "QUANTILE_COLUMNS",
    "RESULT_COLUMNS", "SweepResult", "SweepSpec", "WALL_COLUMNS", "base_config", "build_sweep",
    "cell_id", "combine", "finished_cells", "load_sweep_data", "make_cells", "net_label",
    "plot_sweep", "run_cell", "run_sweep", "summary_markdown", "sweep_from", "write_report",
]
