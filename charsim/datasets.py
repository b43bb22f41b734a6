"""Trajectory datasets of controlled vehicles (the paper's Appendix D role).

    from charsim.datasets import generate
    info = generate(cfg, episodes=200, seed=7, out=Path("data/train.parquet"),
                    workers=8, density=[200, 400, 800], mode="sampled")
    df = pandas.read_parquet("data/train.parquet")

An *episode* is one simulation of ``episode_s`` seconds of simulated time starting from an
empty network; every controlled vehicle in it is one *trajectory*. Episode ``k`` runs with
its own root seed :func:`episode_seed` ``(seed, k)`` and its own per-entry density
(``densities[k % len(densities)]``: several densities are cycled, so each gets the same
number of episodes). Episodes are spread over ``workers`` processes (libsumo allows one
simulation per process), but results are keyed by episode index and written in episode
order, so a dataset depends on its seed and settings only, never on the worker count.

Schema: one row per controlled vehicle and recorded step (the rows of
:meth:`charsim.session.Session.steps_frame`), in (episode, step, vehicle) order.

========================  ========  =====================================================
column                    dtype     meaning
========================  ========  =====================================================
``traj_id``               int64     trajectory id, dense 0..n-1 in (episode, first
                                    appearance) order, unique over the dataset
``episode``               int64     episode index k (0-based)
``vehicle_id``            string    SUMO id (``rl_<n>``), unique within an episode only
``step``                  int64     step index within the episode (as recorded by
                                    the session)
``time``                  float64   simulation time at the start of the step [s]
``density``               float64   the episode's arrival rate [veh/h per entry]
``mode``                  string    character mode: ``expected`` or ``sampled``
``c_mu_1..3``             float64   true character location c_mu (constant per traj.)
``c_sigma_1..3``          float64   true character scale c_sigma (constant per traj.)
``c_1..3``                float64   weights the reward used at this step: the expected
                                    character (``expected``) or the momentary c_t
                                    (``sampled``, redrawn every ``resample_s``)
``obs_0..obs_{d-1}``      float32   normalised observation o_t (names: ``obs_names``
                                    in the metadata, :data:`charsim.spaces.OBS_NAMES`)
``act_0..act_{k-1}``      float32   normalised action a_t in [-1, 1] (``accel``, ``lane``)
``speed``                 float64   own speed at the start of the step [m/s]
``accel``                 float64   own acceleration [m/s^2]
``lane``                  int8      lane index, 0 = rightmost
``gap_leader``            float64   bumper gap to the leader [m]
``time_gap_leader``       float64   time gap to the leader [s]
``lane_change``           int8      realised lane change in the step (+1 left, -1 right)
``in_ring``               bool      inside the roundabout ring
``collision``             bool      the vehicle collided in this step
``teleport``              bool      SUMO teleported the vehicle in this step
``r_<component>``         float64   reward components R_n (``r_speed``, ``r_safety``,
                                    ``r_comfort`` by default)
``reward``                float64   total reward of the step
``outcome``               string    the vehicle's final outcome in its episode:
                                    ``arrived``, ``collision``, ``teleport`` or
                                    ``unfinished`` (still driving at the episode's end)
========================  ========  =====================================================

Metadata (the JSON object under the key ``charsim`` of the parquet schema metadata, see
:func:`read_metadata`, and the sidecar :func:`sidecar_path` ``(out)`` = ``<out>.json``):
format, charsim version, seed, episodes, densities, density assignment, mode,
controller, net, episode length, step length, decision interval, min_steps, obs and
action names, reward components and the resolved base scenario. The sidecar adds the
summary counts (trajectories, rows, outcomes) and the wall time.

Both files are written to temporary names and renamed into place at the end: an error
or an interrupt leaves no partial dataset.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from charsim import __version__, io, parallel, spaces
from charsim.config import ScenarioConfig, build_config
from charsim.errors import ConfigError
from charsim.schema import DATASET_FORMAT as FORMAT
from charsim.schema import METADATA_KEY, OUTCOMES, read_metadata, sidecar_path
from charsim.schema import dataset_schema as schema

__all__ = ["FORMAT", "METADATA_KEY", "DatasetSummary", "episode_seed", "generate", "read_metadata",
           "schema", "sidecar_path"]

MODES = ("expected", "sampled")
BACKENDS = ("local", "ray")
"""Where episodes run: local processes or Ray tasks (both via :mod:`charsim.parallel`)."""
DEFAULT_EPISODE_S = 180.0
"""Default episode length [s]."""


Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class DatasetSummary:
    """What :func:`generate` wrote.

    Attributes:
        path: the parquet file.
        sidecar: the JSON sidecar (metadata and these counts).
        episodes: episodes simulated.
        trajectories: trajectories kept (at least ``min_steps`` long).
        rows: rows written (vehicle-steps).
        dropped: trajectories dropped for being shorter than ``min_steps``.
        mean_length: mean trajectory length [steps] (0 if none).
        outcomes: kept trajectories per final outcome.
        wall_time_s: wall time of the generation [s].
        metadata: the dataset metadata stored with the file.
    """

    path: Path
    sidecar: Path
    episodes: int
    trajectories: int
    rows: int
    dropped: int
    mean_length: float
    outcomes: dict[str, int]
    wall_time_s: float
    metadata: dict[str, Any] = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path), "episodes": self.episodes,
            "trajectories": self.trajectories, "rows": self.rows, "dropped": self.dropped,
            "mean_length": self.mean_length, "outcomes": dict(self.outcomes),
            "wall_time_s": self.wall_time_s,
        }


# ---------------------------------------------------------------------------- helpers
def episode_seed(seed: int, k: int) -> int:
    """Root seed (``sim.seed``) of episode ``k`` of a dataset with root ``seed``."""
    state = np.random.SeedSequence([int(seed), 0xDA7A, int(k)]).generate_state(1)[0]
    return int(state % (2**31 - 1))


@dataclass(frozen=True)
class _Episode:
    """Everything a worker needs to run one episode (picklable)."""

    index: int
    cfg: ScenarioConfig  # names the controller (control.controller, control.model)
    density: float


def _episode_config(base: dict[str, Any], seed: int, density: float | None) -> ScenarioConfig:
    data = json.loads(json.dumps(base))  # deep copy of plain data
    data["sim"]["seed"] = seed
    if density is not None:
        data["demand"]["density"] = density
        data["demand"]["total_density"] = None
    return build_config(data, source="dataset")


def _run_episode(ep: _Episode) -> pd.DataFrame:
    """Simulate one episode; its rows without ``traj_id`` (numbered by the parent)."""
    from charsim.session import Session

    # The session builds a fresh controller from the config for every episode: no
    # controller state can leak from one episode into the next, which would make the
    # dataset depend on how episodes are spread over the workers.
    session = Session(ep.cfg, record=True)
    with session:
        session.run()
        steps = session.steps_frame()
        vehicles = session.vehicles_frame()
    if steps.empty:
        return steps
    outcome = dict(zip(vehicles["vehicle_id"], vehicles["outcome"]))
    steps.insert(0, "episode", ep.index)
    steps.insert(4, "density", float(ep.density))
    steps.insert(5, "mode", ep.cfg.character.mode)
    steps["outcome"] = steps["vehicle_id"].map(outcome).fillna("unfinished")
    # exact conversions: the world reports the lane index and the ring flag as floats
    steps["lane"] = steps["lane"].astype(np.int8)
    steps["in_ring"] = steps["in_ring"].astype(bool)
    return steps


def _check_out(out: Path, overwrite: bool) -> None:
    if out.suffix != ".parquet":
        raise ConfigError(f"output file '{out}' must end in .parquet")
    for p in (out, sidecar_path(out)):
        if p.is_dir():
            raise ConfigError(f"output path '{p}' is a directory; give a .parquet file")
        if p.exists() and not overwrite:
            raise ConfigError(f"output file '{p}' already exists; "
                              "choose another --out or pass --overwrite")
    io._check_parent(out, create=False, probe=True)  # written to: a full disk fails here
    for p in (out, sidecar_path(out)):  # the temporary files of a run that was killed
        io.clean_staging(out.parent if str(out.parent) else Path("."), p.name)


def _densities(density: float | Sequence[float] | None, cfg: ScenarioConfig,
               n_entries: int) -> tuple[list[float], bool]:
    """The per-entry densities to cycle [veh/h per entry], and whether they override cfg."""
    if density is None:
        d = cfg.demand
        if d.total_density is not None:
            return [d.total_density / max(n_entries, 1)], False
        return [float(d.density)], False
    values = [density] if isinstance(density, (int, float)) else list(density)
    if not values:
        raise ConfigError("density list is empty; give at least one value [veh/h per entry]")
    out: list[float] = []
    for v in values:
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"density={v!r} is not a number [veh/h per entry]") from None
        if not math.isfinite(f) or f < 0:
            raise ConfigError(f"density={v} veh/h per entry is invalid; need a finite value >= 0")
        out.append(f)
    return out, True


# ---------------------------------------------------------------------------- generate
def generate(
    cfg: ScenarioConfig,
    episodes: int,
    seed: int,
    out: str | Path,
    workers: int = 1,
    density: float | Sequence[float] | None = None,
    mode: str | None = None,
    net: str | Path | None = None,
    episode_s: float | None = None,
    controller: str | None = None,
    min_steps: int = 1,
    progress: Progress | None = None,
    overwrite: bool = False,
    backend: str = "local",
    address: str | None = None,
) -> DatasetSummary:
    """Simulate ``episodes`` episodes and write their controlled-vehicle trajectories.

    Args:
        cfg: the base scenario (demand, characters, control, rewards...).
        episodes: number of episodes, >= 1.
        seed: dataset root seed, >= 0; episode ``k`` runs with :func:`episode_seed`.
        out: the ``.parquet`` file to write (plus the sidecar ``<out>.json``).
        workers: processes running episodes in parallel, >= 1 (1: this process).
        density: arrival rate(s) [veh/h per entry]; several are cycled over the episodes;
            ``None``: the scenario's.
        mode: character mode ``expected`` or ``sampled``; ``None``: the scenario's.
        net: SUMO network file; ``None``: the scenario's.
        episode_s: simulated time per episode [s]; default 180 s.
        controller: registered controller name; ``None``: the scenario's
            ``control.controller``.
        min_steps: drop trajectories shorter than this [steps], >= 1.
        progress: called as ``progress(done, total)`` [episodes] at the start and after
            each finished episode.
        overwrite: replace an existing ``out`` (only once the new dataset is complete).
        backend: where episodes run: ``local`` (``workers`` processes on this machine) or
            ``ray`` (one Ray task per episode, on the cluster at ``address`` or on a local
            instance with ``workers`` CPUs). The dataset is the same either way.
        address: Ray cluster address (``ray`` backend only); ``None`` starts a local one.

    Returns:
        A :class:`DatasetSummary` of what was written.

    Raises:
        ConfigError: a bad argument (named in the message); nothing is written.
        NetworkError, SimulationError: the network is unusable or SUMO failed.
    """
    from charsim.controllers import CONTROLLERS
    from charsim.network import default_net, inspect_net

    t0 = time.perf_counter()
    out = Path(out)
    # -- validate everything before the first simulation starts
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ConfigError(f"episodes={episodes!r} is invalid; need an integer >= 1")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ConfigError(f"workers={workers!r} is invalid; need an integer >= 1")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed={seed!r} is invalid; need an integer >= 0")
    if isinstance(min_steps, bool) or not isinstance(min_steps, (int, np.integer)) or min_steps < 1:
        raise ConfigError(f"min_steps={min_steps!r} is invalid; need an integer >= 1 [steps]")
    if mode is not None and mode not in MODES:
        raise ConfigError(f"mode={mode!r} is unknown; valid: {', '.join(MODES)}")
    if backend not in BACKENDS:
        raise ConfigError(f"backend={backend!r} is unknown; valid: {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ConfigError(f"address {address!r} is only used by the ray backend; "
                          "pass backend 'ray' or drop the address")
    ep_s = DEFAULT_EPISODE_S if episode_s is None else episode_s
    if not isinstance(ep_s, (int, float)) or not math.isfinite(ep_s) or ep_s <= 0:
        raise ConfigError(f"episode_s={episode_s!r} is invalid; need a duration > 0 [s]")
    n_sim = int(round(ep_s / cfg.sim.step_length))
    if n_sim < 1:
        raise ConfigError(f"episode_s={episode_s} s is shorter than one simulation step "
                          f"(sim.step_length={cfg.sim.step_length} s)")
    if cfg.sim.gui:
        raise ConfigError("sim.gui=true: datasets are generated headless; set sim.gui=false")
    _check_out(out, overwrite)

    base = cfg.model_dump(mode="json")
    base["sim"]["steps"] = n_sim
    # a dataset records the exact (o, a) pairs; live inference would only cost time (and
    # must not need a trained IIN to make the data the IIN is trained on)
    base.setdefault("inference", {})["enabled"] = False
    if mode is not None:
        base["character"]["mode"] = mode
    if net is not None:
        base["net"] = str(net)
    if controller is not None:
        base["control"]["controller"] = controller
    base_cfg = build_config(base, source="dataset")
    ctrl_name = base_cfg.control.controller
    CONTROLLERS.get(ctrl_name)  # unknown name: RegistryError listing the valid ones
    net_info = inspect_net(Path(base_cfg.net) if base_cfg.net else default_net(),
                           allow_uturn=base_cfg.demand.allow_uturn)
    if base_cfg.vtypes and not Path(base_cfg.vtypes).is_file():
        raise ConfigError(f"vtypes file '{base_cfg.vtypes}' does not exist")
    n_entries = len({r.entry for r in net_info.routes})
    dens, dens_override = _densities(density, base_cfg, n_entries)

    jobs = [
        _Episode(k, _episode_config(base, episode_seed(seed, k),
                                    dens[k % len(dens)] if dens_override else None),
                 dens[k % len(dens)])
        for k in range(episodes)
    ]
    metadata: dict[str, Any] = {
        "format": FORMAT,
        "charsim_version": __version__,
        "seed": int(seed),
        "episodes": int(episodes),
        "densities": dens,
        "density_unit": "veh/h per entry",
        "density_assignment": "cycle: episode k uses densities[k % len(densities)]",
        "episode_seed": "charsim.datasets.episode_seed(seed, k)",
        "mode": base_cfg.character.mode,
        "controller": ctrl_name,
        "net": base_cfg.net,
        "episode_s": float(ep_s),
        "step_length_s": base_cfg.sim.step_length,
        "decision_interval_s": base_cfg.control.decision_interval,
        "min_steps": int(min_steps),
        "obs_names": list(spaces.OBS_NAMES),
        "action_names": list(spaces.ACTION_NAMES),
        "reward_components": list(base_cfg.reward.components),
        "config": base_cfg.model_dump(mode="json"),
    }
    arrow_schema = schema(base_cfg.reward.components, metadata)

    # -- run and write, episode by episode in episode order
    state = {"next_id": 0, "rows": 0, "dropped": 0}
    outcomes = {o: 0 for o in OUTCOMES}

    def write(writer: pq.ParquetWriter, df: pd.DataFrame) -> None:
        if df.empty:
            return
        lengths = df.groupby("vehicle_id", sort=False).size()
        keep = lengths.index[lengths >= min_steps]
        state["dropped"] += int(len(lengths) - len(keep))
        df = df[df["vehicle_id"].isin(keep)]
        if df.empty:
            return
        first = pd.unique(df["vehicle_id"])  # order of first appearance
        ids = dict(zip(first, range(state["next_id"], state["next_id"] + len(first))))
        state["next_id"] += len(first)
        df = df.assign(traj_id=df["vehicle_id"].map(ids).astype(np.int64))
        for o in df.drop_duplicates("vehicle_id")["outcome"]:
            outcomes[o] = outcomes.get(o, 0) + 1
        state["rows"] += len(df)
        table = pa.Table.from_pandas(df[arrow_schema.names], schema=arrow_schema,
                                     preserve_index=False)
        writer.write_table(table)

    side = sidecar_path(out)
    side_written = False
    n_workers = min(int(workers), episodes)
    with contextlib.ExitStack() as stack:
        # Ray starts (or is reached) before anything is written: a missing package or an
        # unreachable cluster is one error and no file
        ray = (stack.enter_context(parallel.ray_session(int(workers), address))
               if backend == "ray" else None)
        try:
            with io.atomic_path(out, suffix=".parquet") as tmp:
                with pq.ParquetWriter(tmp, arrow_schema) as writer:
                    for df in _results(jobs, n_workers, progress, ray):
                        write(writer, df)
                n_traj = state["next_id"]
                summary = DatasetSummary(
                    path=out, sidecar=side, episodes=episodes, trajectories=n_traj,
                    rows=state["rows"], dropped=state["dropped"],
                    mean_length=(state["rows"] / n_traj) if n_traj else 0.0,
                    outcomes={k: v for k, v in outcomes.items() if v},
                    wall_time_s=round(time.perf_counter() - t0, 3), metadata=metadata,
                )
                # the sidecar lands first; renaming the parquet (same dir) completes the pair
                io.write_json(side, {**metadata, "summary": summary.to_dict()})
                side_written = True
        except BaseException:
            if side_written:  # the parquet could not be renamed into place: no lone sidecar
                side.unlink(missing_ok=True)
            raise
    return summary


def _results(jobs: list[_Episode], workers: int, progress: Progress | None,
             ray: Any = None) -> Iterator[pd.DataFrame]:
    """Yield the frames of ``jobs`` in episode order, computed by ``workers`` processes
    (or as Ray tasks when ``ray``, the module from :func:`charsim.parallel.ray_session`,
    is given)."""
    total = len(jobs)
    if progress is not None:
        progress(0, total)
    on_done = (lambda k: progress(k, total)) if progress is not None else None
    # at most 2 x workers episodes in flight or waiting to be written: bounds memory
    if ray is not None:
        cpus = max(int(ray.cluster_resources().get("CPU", workers)), 1)
        frames: Iterator[pd.DataFrame] = parallel.ray_imap(
            ray, _run_episode, jobs, ordered=True, window=2 * cpus)
        with contextlib.closing(frames):
            for k, df in enumerate(frames, 1):
                if on_done is not None:
                    on_done(k)
                yield df
        return
    with contextlib.closing(parallel.imap(_run_episode, jobs, workers, ordered=True,
                                          window=2 * workers, on_done=on_done)) as results:
        for _, df in results:
            yield df


__all__ = [
    "BACKENDS", "DEFAULT_EPISODE_S", "FORMAT", "METADATA_KEY", "MODES", "DatasetSummary", "episode_seed",
    "generate", "read_metadata", "schema", "sidecar_path",
]
