"""Run a sweep: validate, resume, execute the missing cells, write the report."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from charsim import __version__, io
from charsim.config import ScenarioConfig
from charsim.errors import ConfigError
from charsim.evaluation.sweep.backends import BACKENDS
from charsim.evaluation.sweep.cells import base_config, make_cells, net_label
from charsim.evaluation.sweep.report import write_report
from charsim.evaluation.sweep.spec import SweepSpec
from charsim.evaluation.sweep.store import (
    CELLS_DIR,
    FORMAT,
    SPEC_FILE,
    check_out,
    clean_stale,
    clear_but_lock,
    finished_cells,
    locked,
    sha256,
)

log = logging.getLogger(__name__)

__all__ = ["Progress", "SweepResult", "fingerprint_inputs", "run_sweep"]

Progress = Callable[[int, int, "str | None"], None]
"""``progress(done, total, cell_id)``: called once at the start (``cell_id=None``, done =
cells already finished) and after every cell that finishes."""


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


def fingerprint_inputs(spec: SweepSpec, base: ScenarioConfig) -> dict[str, Any]:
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
        nets[net_label(n)] = sha256(p)
    if base.vtypes and not Path(base.vtypes).is_file():
        raise ConfigError(f"vtypes file '{base.vtypes}' does not exist")
    return {
        "policy_sha256": sha256(Path(spec.policy) if spec.policy else shipped_policy_path()),
        "iin_sha256": sha256(resolve_model_path(iin_path)),
        "net_sha256": nets,
    }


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
    models = fingerprint_inputs(spec, base)
    record = {
        "format": FORMAT, "spec": spec.model_dump(mode="json"),
        "scenario": base.model_dump(mode="json"), "models": models,
        "cells": [c.id for c in cells],
    }
    resume = check_out(out, record, overwrite)
    with backend_cm(int(workers), address) as execute:  # Ray starts before anything is written
        out.mkdir(parents=True, exist_ok=True)
        with locked(out):
            if not resume and overwrite:
                clear_but_lock(out)
            cdir = out / CELLS_DIR
            cdir.mkdir(exist_ok=True)
            clean_stale(out)  # temp files of a killed run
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

