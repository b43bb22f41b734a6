"""The cells of a sweep and the simulation of one cell."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from charsim.config import ScenarioConfig, build_config
from charsim.errors import ConfigError
from charsim.evaluation.metrics import (
    TrafficProbe,
    cell_metrics,
    quantile_rows,
    vehicle_behaviour,
    vehicle_rows,
)
from charsim.evaluation.sweep.spec import SweepSpec
from charsim.evaluation.sweep.store import RESULT_COLUMNS

__all__ = ["Cell", "base_config", "cell_id", "make_cells", "net_label", "number_label",
           "policy_controller", "resolve_scenario", "run_cell"]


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


def number_label(x: float) -> str:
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
    return f"d{number_label(density)}_n{number_label(noise)}_s{seed}_{net_label(net)}"


def resolve_scenario(name: str) -> ScenarioConfig:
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
    cfg = resolve_scenario(spec.scenario)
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


def policy_controller(path: str | None) -> Any:
    """The policy controller for ``path``, loaded once per process (it is stateless)."""
    from charsim.policy.controller import PolicyController, shipped_policy_path

    p = Path(path) if path is not None else shipped_policy_path()
    st = p.stat() if p.is_file() else None
    key = (str(p), st.st_mtime_ns if st else 0, st.st_size if st else 0)
    if key not in _POLICIES:
        _POLICIES.clear()
        _POLICIES[key] = PolicyController(path)
    return _POLICIES[key]


def run_cell(cell: Cell) -> dict[str, Any]:
    """Simulate one cell; its metrics, behaviour-by-quantile rows and scored vehicles.

    Deterministic for a cell (seeded world, observer and policy; torch on one thread).

    Returns:
        ``{"cell_id", "metrics": {RESULT_COLUMNS...}, "quantiles": [rows], "vehicles": [rows]}``
        (plain JSON data).
    """
    import torch

    from charsim.pipeline import build_session

    cfg = build_config(cell.config, source=f"cell {cell.id}")
    dt = cfg.sim.step_length
    warmup_steps = int(round(cell.warmup_s / dt))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        session = build_session(cfg, controller=policy_controller(cfg.control.model), record=True)
        probe = TrafficProbe(warmup_steps)
        session.add_hook(probe)
        with session:
            session.run()
            steps = session.steps_frame()
            acc = session.hooks["inference"].accuracy_frame(session.world)
            summ = session.summary()
            space = session.world.space
            box = (cfg.character.low, cfg.character.high)
            n_char = space.n
    finally:
        torch.set_num_threads(threads)
    wall = time.perf_counter() - t0

    beh = vehicle_behaviour(steps, warmup_steps)
    measured, scored = cell_metrics(steps, acc, summ, probe, dt=dt, warmup_steps=warmup_steps,
                                    min_steps=cell.min_steps, n_char=n_char)
    head = {"cell_id": cell.id, "density": cell.density, "noise": cell.noise, "seed": cell.seed,
            "net": net_label(cell.net)}
    metrics = {**head, **measured, "wall_time_s": round(wall, 3)}
    metrics = {k: metrics[k] for k in RESULT_COLUMNS}
    # per vehicle: the scored ones with their behaviour (characters come from the truth)
    veh, vehicles = vehicle_rows(scored, beh)
    quant = quantile_rows(head, veh, box, n_char, cell.quantiles)
    return {"cell_id": cell.id, "metrics": metrics, "quantiles": quant, "vehicles": vehicles}
