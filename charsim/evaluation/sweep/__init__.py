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

Modules: :mod:`~.spec` (what to sweep), :mod:`~.cells` (the cells and one cell's
simulation; its measures are :mod:`charsim.evaluation.metrics`), :mod:`~.backends` (local
processes or Ray, through :mod:`charsim.parallel`), :mod:`~.store` (the directory: layout,
lock, resume), :mod:`~.run` (:func:`run_sweep`) and :mod:`~.report` (tables, plots,
``SUMMARY.md``).
"""

from __future__ import annotations

from charsim.evaluation.sweep.backends import BACKENDS
from charsim.evaluation.sweep.cells import (
    Cell,
    base_config,
    cell_id,
    make_cells,
    net_label,
    run_cell,
)
from charsim.evaluation.sweep.report import combine, plot_sweep, summary_markdown, write_report
from charsim.evaluation.sweep.run import Progress, SweepResult, run_sweep
from charsim.evaluation.sweep.spec import (
    DEFAULT_DENSITIES,
    DEFAULT_SEEDS,
    SweepSpec,
    build_sweep,
    load_sweep_data,
    sweep_from,
)
from charsim.evaluation.sweep.store import (
    FORMAT,
    QUANTILE_COLUMNS,
    RESULT_COLUMNS,
    WALL_COLUMNS,
    finished_cells,
)

__all__ = [
    "BACKENDS", "Cell", "DEFAULT_DENSITIES", "DEFAULT_SEEDS", "FORMAT", "QUANTILE_COLUMNS",
    "RESULT_COLUMNS", "Progress", "SweepResult", "SweepSpec", "WALL_COLUMNS", "base_config",
    "build_sweep", "cell_id", "combine", "finished_cells", "load_sweep_data", "make_cells",
    "net_label", "plot_sweep", "run_cell", "run_sweep", "summary_markdown", "sweep_from",
    "write_report",
]
