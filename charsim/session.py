"""A scenario session: the one run loop that the CLI, the service and the evaluation drive.

    session = build_session(cfg)                 # charsim.pipeline: + the hooks cfg asks for
    session.record_to("runs/x")                  # optional: stream records to disk as it goes
    with session:
        for step in session.steps():             # one simulation step at a time
            ...                                  # live view, streaming, early stop
    session.save("runs/x")                       # config.yaml, steps.parquet, summary.json...

The loop knows nothing of what watches it. Hooks (``session.add_hook(hook)``) see every
:class:`SessionStep`; a hook may also bring its own records (``session.table(name)``), a
``summary(session)`` entry for ``summary.json``, ``vehicle_columns(session)`` to merge into
``vehicles.parquet`` and ``write(session, directory, vehicles, plot)`` for its own files
(the online IIN, :class:`charsim.iin.live.LiveInference`, is one).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd

from charsim import io, schema, spaces
from charsim.config import ScenarioConfig
from charsim.controllers import Controller, make_controller
from charsim.errors import ConfigError, OutputInUse, SimulationError
from charsim.parallel import threads_limited
from charsim.records import CHUNK_STEPS, RecordTable
from charsim.sim.backend import Connection
from charsim.sim.world import WatchedStep, World
from charsim.types import Observation, Transition, VehicleRecord

_VEHICLE_BASE = ["vehicle_id", "controlled", "kind", "route", "depart_time", "end_time", "outcome",
                 "return", "order"]


@dataclass(frozen=True)
class SessionStep:
    """One simulation step: what was observed, what was done, what came of it."""

    index: int
    time: float  # [s] simulation time after the step
    observation: Observation  # o_t of the vehicles that acted
    transition: Transition  # a_t, rewards, outcomes
    decided: np.ndarray | None = None  # (n,) bool: the vehicle chose a new action this step
    watched: WatchedStep | None = None  # observed vehicles charsim does not drive (World.watch)


class SessionHook(Protocol):
    """What a session calls on a hook; every method but ``__call__`` is optional."""

    def __call__(self, session: Session, step: SessionStep) -> None: ...


Hook = Callable[["Session", SessionStep], None]

INCOMPLETE = "INCOMPLETE"
"""Marker file in a run directory that is still being written (or was cut short)."""


class Session:
    """Runs one scenario with one controller and records every controlled vehicle.

    Args:
        cfg: the scenario.
        controller: a controller object; default: the one named in ``cfg.control``.
        record: keep per-step rows for :meth:`steps_frame` / :meth:`save` and the rows of
            :meth:`vehicles_frame`; ``False`` keeps only what :meth:`summary` needs.
        hooks: hooks to attach, by name (see :meth:`add_hook`).
        threads: threads of torch and of NumPy's BLAS while the session runs (from
            :meth:`start` to :meth:`close`; ``None`` leaves them alone). Default 1: a step's
            matrices are small (one row per vehicle), and more threads only spin against
            SUMO and other processes (the online IIN ran 4.5x slower with OpenBLAS's
            default threads on a loaded 2-core machine).
        connection: run on this connection to a SUMO someone else started
            (:meth:`Connection.attach <charsim.sim.backend.Connection.attach>`) instead of
            starting one; ``stride`` SUMO steps make one session step.
    """

    def __init__(self, cfg: ScenarioConfig, controller: Controller | None = None,
                 record: bool = True, hooks: dict[str, Hook] | None = None,
                 threads: int | None = 1, connection: Connection | None = None,
                 stride: int = 1) -> None:
        self.cfg = cfg
        self.threads = threads
        self._threads_cm: contextlib.AbstractContextManager[None] | None = None
        self.controller = (controller if controller is not None
                           else make_controller(cfg.control.controller, cfg.control.model))
        name = getattr(self.controller, "name", None)
        if controller is not None and isinstance(name, str) and name != cfg.control.controller:
            # config.yaml says what drove the run (a given controller object, not cfg's)
            cfg = cfg.model_copy(update={"control": cfg.control.model_copy(
                update={"controller": name})})
            self.cfg = cfg
        self.world = World(cfg, controller_drives=self.controller.drives, connection=connection,
                           stride=stride)
        # vehicles that ended leave the world after each step; their vehicles.parquet rows
        # go to _done (streamed with the other records after record_to)
        self.world.release_finished = True
        self.record = record
        self.hooks: dict[str, Hook] = {}
        self._anon = 0
        self._tables: dict[str, RecordTable] = {}
        self._stream: tuple[Path, Path, bool, int] | None = None  # staging, out, overwrite, chunk
        self._in_place = False
        self._index = 0
        self._wall = 0.0
        self._started = False
        self._closed = False
        self._speed_sum = 0.0
        self._speed_n = 0
        self._return: dict[str, float] = {}
        self._acted: set[str] = set()
        self._done = RecordTable("vehicles.done", columns=_VEHICLE_BASE)
        for name, hook in (hooks or {}).items():
            self.add_hook(hook, name)

    # ------------------------------------------------------------------ lifecycle
    def add_hook(self, fn: Hook, name: str | None = None) -> None:
        """Call ``fn(session, step)`` after every step; ``fn.attach(session)`` now, if it has
        one. ``name`` keys it in :attr:`hooks` and its ``summary`` in :meth:`summary`."""
        if name is None:
            name = f"_hook{self._anon}"
            self._anon += 1
        if name in self.hooks:
            raise ValueError(f"a hook named '{name}' is already attached")
        self.hooks[name] = fn
        attach = getattr(fn, "attach", None)
        if attach is not None:
            attach(self)

    @property
    def warnings(self) -> list[str]:
        """What may make this run's numbers mean less than they seem, one line each: the
        network's (no roundabout, unreachable entries), then the controller's and each
        hook's ``warnings(cfg)`` (a character box or an observer noise other than the one a
        model was trained on). ``charsim run`` prints them; ``summary.json`` and the
        service's session keep them."""
        out = list(self.world.net_info.warnings)
        for part in (self.controller, *self.hooks.values()):
            fn = getattr(part, "warnings", None)
            if callable(fn):
                out.extend(fn(self.cfg))
        return out

    def start(self) -> Session:
        if self._closed:  # its SUMO is gone and its records may be saved: no second life
            raise SimulationError("this session is closed (its SUMO was stopped); build a new "
                                  "one to run again")
        if not self._started:
            if self.threads is not None and self._threads_cm is None:
                self._threads_cm = threads_limited(self.threads)
                self._threads_cm.__enter__()
            self.controller.reset(self.cfg.sim.seed)
            for hook in self.hooks.values():
                reset = getattr(hook, "reset", None)
                if reset is not None:
                    reset(self.cfg.sim.seed)
            self.world.start()
            self._started = True
        return self

    def close(self) -> None:
        """Stop SUMO (every exit path; a co-simulation's SUMO too). The session cannot run
        again after it (:meth:`start` and :meth:`step` raise); :meth:`save` still works."""
        self._closed = True
        try:
            self.world.close()
        finally:
            cm, self._threads_cm = self._threads_cm, None
            if cm is not None:
                cm.__exit__(None, None, None)

    def leave(self) -> None:
        """End the simulation normally: leave SUMO (in a co-simulation: its lockstep, without
        waiting for the other clients). :meth:`save` does it first, so no other client
        waits while the run directory is written. The session cannot run again after it."""
        self._closed = True
        self.world.leave()

    def __enter__(self) -> Session:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def total_steps(self) -> int:
        """Simulation steps this session will run."""
        return self.cfg.sim.steps

    @property
    def index(self) -> int:
        """Steps run so far."""
        return self._index

    @property
    def finished(self) -> bool:
        return self.world.finished

    # ------------------------------------------------------------------ loop
    def step(self) -> SessionStep:
        """Run one simulation step: observe, act, advance, record, call hooks.

        The controller decides every ``control.decision_interval`` (all vehicles together)
        and for a vehicle at its first observation; in between the actions are held.
        Observation and records stay at every step: the observer sees every step.
        """
        self.start()
        t0 = time.perf_counter()
        w = self.world
        ob = w.observe()
        decided = np.zeros(len(ob), dtype=bool)
        if len(ob):
            if w.step_count % self.cfg.action_repeat == 0:
                due = ob
                decided[:] = True
            else:
                new = [v for v in ob.ids if v not in self._acted]
                due = ob.subset(new) if new else None
                if new:
                    fresh = set(new)
                    decided[:] = [v in fresh for v in ob.ids]
            if due is not None:
                actions = np.asarray(self.controller.act(due), dtype=np.float32)
                if actions.shape != (len(due), spaces.ACTION_DIM):
                    raise ValueError(f"controller {self.controller.name!r}: act() returned "
                                     f"shape {actions.shape} for {len(due)} vehicles; need "
                                     f"({len(due)}, {spaces.ACTION_DIM}): "
                                     f"({', '.join(spaces.ACTION_NAMES)}) per vehicle")
                w.act(due.ids, actions)
                self._acted.update(due.ids)
        tr = w.advance(steps=1)
        for vid, d in zip(tr.ids, tr.done):
            if d:
                self._acted.discard(vid)
        step = SessionStep(self._index, w.time, ob, tr, decided, w.watched_step)
        self._index += 1
        if self.record:
            self._record_tracks(step)
        if len(ob):
            self._speed_sum += float(ob.raw["speed"].sum())
            self._speed_n += len(ob)
            for vid, r in zip(tr.ids, tr.reward):
                self._return[vid] = self._return.get(vid, 0.0) + float(r)
            if self.record:
                self._record(step)
        for hook in self.hooks.values():
            hook(self, step)
        self._release()
        self._wall += time.perf_counter() - t0  # the whole step: SUMO, control, records, hooks
        return step

    def _release(self) -> None:
        """Move the vehicles that ended this step out of the world: their
        ``vehicles.parquet`` rows into the ``_done`` table (``record=True``), nothing kept."""
        done = self.world.pop_finished()
        if not done:
            return
        if self.record:
            self._done.append(self._vehicle_block(done))
        for rec in done:
            self._return.pop(rec.vehicle_id, None)
            self._acted.discard(rec.vehicle_id)

    def live_state(self) -> dict[str, int]:
        """Entries of the per-vehicle state this session holds now (for memory checks):
        world records and agents, returns, vehicles that acted, and each hook's own
        ``live_state()``."""
        out = {"world.records": len(self.world.records), "world.agents": len(self.world.agents),
               "world.dims": len(self.world.dims),
               "session.return": len(self._return), "session.acted": len(self._acted)}
        for name, hook in self.hooks.items():
            fn = getattr(hook, "live_state", None)
            if fn is not None:
                out.update({f"{name}.{k}": v for k, v in fn().items()})
        return out

    def steps(self) -> Iterator[SessionStep]:
        """Iterate simulation steps until the configured number has run."""
        self.start()
        while not self.world.finished:
            yield self.step()

    def run(self, callback: Callable[[SessionStep], None] | None = None) -> dict[str, Any]:
        """Run to the end; returns :meth:`summary`."""
        for step in self.steps():
            if callback is not None:
                callback(step)
        return self.summary()

    # ------------------------------------------------------------------ records
    def table(self, name: str, columns: list[str] | None = None) -> RecordTable:
        """The record table ``name`` of this run (created on first use; streamed to disk
        after :meth:`record_to`). Written as ``<name>.parquet`` by :meth:`save`."""
        t = self._tables.get(name)
        if t is None:
            if self._stream is not None:
                t = RecordTable(name, self._stream[0], self._stream[3], columns)
            else:
                t = RecordTable(name, columns=columns)
            self._tables[name] = t
        return t

    def record_to(self, out: str | Path, overwrite: bool = False,
                  chunk_steps: int = CHUNK_STEPS, in_place: bool = False) -> Path:
        """Stream this run's records to disk as it goes, into ``<out>.partial/``.

        Every ``chunk_steps`` steps the records so far are written as parquet parts, so
        memory stays bounded and a crash loses at most one chunk. :meth:`save` (with no
        ``out``) then completes the directory and moves it to ``out``, or, for a run cut
        short (``complete=False``), leaves it complete-but-partial at ``<out>.partial``.
        A ``.partial`` directory left by a run that was killed is replaced. With
        ``in_place`` the records stream into ``out`` itself (the service's session
        directories), marked by an ``INCOMPLETE`` file until :meth:`save`.

        Raises:
            ConfigError: ``out`` cannot become a run directory, or another live run is
                writing ``<out>.partial``; ``record_to`` after the first step;
                ``chunk_steps`` < 1.
        """
        if self._index or any(t.rows for t in self._tables.values()):
            raise ConfigError("record_to must be called before the session's first step")
        if isinstance(chunk_steps, bool) or int(chunk_steps) != chunk_steps or chunk_steps < 1:
            raise ConfigError(f"chunk_steps={chunk_steps!r}; need an integer >= 1 (steps per "
                              "written part)")
        out = io.check_out_dir(out, overwrite)
        staging = out if in_place else out.parent / f"{out.name}.partial"
        if not in_place:
            _clear_stale_partial(staging)
        io.ensure_dir(staging)
        (staging / INCOMPLETE).write_text(f"pid {os.getpid()}\nthis run has not finished: its "
                                          "records so far are in *.parts/\n")
        (staging / "config.yaml").write_text(self.cfg.to_yaml())
        self._stream = (staging, out, overwrite, int(chunk_steps))
        self._in_place = in_place
        self._done.stream_to(staging, int(chunk_steps))
        for hook in self.hooks.values():  # hooks' own per-vehicle rows (the online IIN's)
            stream = getattr(hook, "stream_to", None)
            if stream is not None:
                stream(staging, int(chunk_steps))
        for t in self._tables.values():  # tables hooks opened at attach: stream them too
            t.stream_to(staging, int(chunk_steps))
        return staging

    def abandon(self, reason: str | None = None) -> Path | None:
        """A streamed run that failed or was stopped before :meth:`save`: keep its
        ``.partial`` directory if records reached disk (each part readable, the marker file
        says the run is incomplete, and ``reason`` if given) and return it; otherwise remove
        it and return ``None``. An ``in_place`` directory is kept, marked, either way."""
        if self._stream is None:
            return None
        staging = self._stream[0]
        self._stream = None
        parts = staging.exists() and _has_parts(staging)
        if staging.exists() and (parts or self._in_place):
            why = f" ({reason})" if reason else ""
            kept = ("its records up to the last chunk are in *.parts/" if parts
                    else "it recorded nothing")
            (staging / INCOMPLETE).write_text(f"this run failed before it was saved{why}: "
                                              f"{kept}\n")
            return staging
        shutil.rmtree(staging, ignore_errors=True)
        return None

    @property
    def run_dir(self) -> Path | None:
        """Where :meth:`record_to` is writing (the ``.partial`` directory), if anywhere."""
        return self._stream[0] if self._stream is not None else None

    def _record(self, st: SessionStep) -> None:
        ob, tr = st.observation, st.transition
        n = len(ob)
        nchar = self.world.space.n
        mu = np.array([self.world.character_of(v).mu for v in ob.ids]).reshape(n, nchar)
        sigma = np.array([self.world.character_of(v).sigma for v in ob.ids]).reshape(n, nchar)
        row: dict[str, np.ndarray] = {
            "step": np.full(n, st.index, dtype=np.int64),
            "time": np.full(n, st.time - self.world.dt, dtype=np.float64),
            "vehicle_id": np.array(ob.ids, dtype=object),
        }
        for j, c in enumerate(schema.mu_cols(nchar)):
            row[c] = mu[:, j]
        for j, c in enumerate(schema.sigma_cols(nchar)):
            row[c] = sigma[:, j]
        for j, c in enumerate(schema.weight_cols(nchar)):
            row[c] = tr.weights[:, j]
        for j, c in enumerate(schema.obs_cols(ob.obs.shape[1])):
            row[c] = ob.obs[:, j]
        for j, c in enumerate(schema.act_cols(tr.actions.shape[1])):
            row[c] = tr.actions[:, j]
        for c in schema.RAW_COLUMNS:
            row[c] = ob.raw[c]
        row["lane_change"] = tr.lane_change.astype(np.int8)
        row["collision"] = np.array([o == "collision" for o in tr.outcome])
        row["teleport"] = np.array([o == "teleport" for o in tr.outcome])
        for j, name in enumerate(self.cfg.reward.components):
            row[schema.reward_col(name)] = tr.components[:, j]
        row["reward"] = tr.reward
        self.table("steps").append(row)

    def _record_tracks(self, st: SessionStep) -> None:
        """The pose of every observed vehicle at the step's start (``tracks.parquet``)."""
        parts = [(st.observation, ["controlled"] * len(st.observation))]
        if st.watched is not None:
            parts.append((st.watched.observation, list(st.watched.kinds)))
        dims = self.world.dims
        for ob, kinds in parts:
            n = len(ob)
            if not n:
                continue
            lw = np.array([dims.get(v, (np.nan, np.nan)) for v in ob.ids], dtype=float).reshape(n, 2)
            self.table("tracks", columns=list(schema.TRACK_COLUMNS)).append({
                "step": np.full(n, st.index, dtype=np.int64),
                "time": np.full(n, st.time - self.world.dt, dtype=np.float64),
                "vehicle_id": np.array(ob.ids, dtype=object),
                "kind": np.array(kinds, dtype=object),
                "x": ob.raw["x"], "y": ob.raw["y"], "angle": ob.raw["angle"],
                "speed": ob.raw["speed"], "length": lw[:, 0], "width": lw[:, 1],
            })

    def steps_frame(self) -> pd.DataFrame:
        """Per-step records of every controlled vehicle (one row per vehicle and step)."""
        return self.table("steps").frame()

    def vehicles_frame(self) -> pd.DataFrame:
        """One row per vehicle that was in the run, inserted by it (controlled, background)
        or not (external), in order of appearance: those that ended (kept by the session
        as they left) and those still here."""
        live = list(self.world.records.values())
        frames = [self._done.frame()] if self._done.rows else []
        if live:
            frames.append(pd.DataFrame(self._vehicle_block(live)))
        if not frames:
            return pd.DataFrame()
        df = pd.concat(frames, ignore_index=True) if len(frames) > 1 else frames[0]
        df = df.sort_values("order", kind="stable").drop(columns="order").reset_index(drop=True)
        if not df["controlled"].any():  # character columns only where a vehicle has one
            df = df.drop(columns=[c for c in df.columns if c.startswith("c_")])
        return df

    def _vehicle_block(self, recs: list[VehicleRecord]) -> dict[str, np.ndarray]:
        """``vehicles.parquet`` columns of ``recs`` (plus ``order``, the insertion order)."""
        nchar = self.world.space.n
        nan = np.full(nchar, np.nan)
        mu = np.array([r.character.mu if r.character is not None else nan for r in recs],
                      dtype=float).reshape(len(recs), nchar)
        sg = np.array([r.character.sigma if r.character is not None else nan for r in recs],
                      dtype=float).reshape(len(recs), nchar)

        def num(x: float | None) -> float:
            return np.nan if x is None else float(x)

        block: dict[str, np.ndarray] = {
            "vehicle_id": np.array([r.vehicle_id for r in recs], dtype=object),
            "controlled": np.array([r.controlled for r in recs], dtype=bool),
            "kind": np.array([r.kind for r in recs], dtype=object),
            "route": np.array([r.route for r in recs], dtype=object),
            "depart_time": np.array([num(r.depart_time) for r in recs], dtype=float),
            "end_time": np.array([num(r.end_time) for r in recs], dtype=float),
            "outcome": np.array([r.outcome if r.outcome != "running" else "unfinished"
                                 for r in recs], dtype=object),
            "return": np.array([self._return.get(r.vehicle_id, np.nan) for r in recs],
                               dtype=float),
        }
        for j, (cm, cs) in enumerate(zip(schema.mu_cols(nchar), schema.sigma_cols(nchar))):
            block[cm] = mu[:, j]
            block[cs] = sg[:, j]
        block["order"] = np.array([r.order for r in recs], dtype=np.int64)
        return block

    def summary(self) -> dict[str, Any]:
        """Counts and rates of the run so far (what ``summary.json`` holds); each named
        hook with a ``summary(session)`` adds its entry under its name."""
        w = self.world
        c = w.counts
        sim_time = w.step_count * w.dt
        bg_inserted = c.inserted - c.inserted_controlled
        bg_coll = c.collisions - c.collisions_controlled
        out: dict[str, Any] = {
            "scenario": self.cfg.name,
            "seed": self.cfg.sim.seed,
            "controller": self.controller.name,
            "backend": self.cfg.sim.backend,
            "steps": w.step_count,
            "sim_time_s": round(sim_time, 6),
            "wall_time_s": round(self._wall, 3),
            "inserted": c.inserted,
            "inserted_controlled": c.inserted_controlled,
            "arrived": c.arrived,
            "arrived_controlled": c.arrived_controlled,
            "collisions": c.collisions,
            "collisions_controlled": c.collisions_controlled,
            "teleports": c.teleports,
            "teleports_controlled": c.teleports_controlled,
            "removed": c.removed,
            "removed_controlled": c.removed_controlled,
            "collision_rate_controlled": _rate(c.collisions_controlled, c.inserted_controlled),
            "collision_rate_background": _rate(bg_coll, bg_inserted),
            "mean_speed_controlled_mps": (self._speed_sum / self._speed_n) if self._speed_n else None,
            "obs_names": list(spaces.OBS_NAMES),
            "action_names": list(spaces.ACTION_NAMES),
            "warnings": self.warnings,
        }
        for name, hook in self.hooks.items():
            fn = getattr(hook, "summary", None)
            if fn is not None and not name.startswith("_"):
                out[name] = fn(self)
        return out

    def save(self, out: str | Path | None = None, overwrite: bool = False, plot: bool = True,
             complete: bool | None = None) -> Path:
        """Write the run directory: config.yaml, steps.parquet, vehicles.parquet,
        summary.json, and each hook's tables and files (the online IIN: estimates.parquet,
        its final estimates in vehicles.parquet, estimates.png). A session with
        ``record=False`` writes config.yaml and summary.json only.

        Without :meth:`record_to` the directory is assembled under a temporary name and
        renamed to ``out`` (``overwrite`` replaces an existing one only then). After
        :meth:`record_to`, ``out`` is the one given there: the streamed parts are merged
        and the directory moved into place; with ``complete=False`` (a run cut short) it
        stays at ``<out>.partial``, readable, with ``"complete": false`` in its summary.
        Returns where the directory is.

        ``complete`` defaults to whether the run reached its end (:attr:`finished`): a
        loop broken off early saves a run cut short unless ``complete=True`` says otherwise.

        SUMO is done with first: a complete run leaves it (:meth:`leave`), a run cut short
        stops it (:meth:`close`), so in a co-simulation the other clients never wait for
        the writing and an aborted charsim leaves no SUMO behind.
        """
        if complete is None:
            complete = self.finished
        if complete:
            self.leave()
        else:
            self.close()
        summary = self.summary()
        summary["complete"] = bool(complete)
        if self.record:
            vehicles = self.vehicles_frame()
            for name, hook in self.hooks.items():
                cols = getattr(hook, "vehicle_columns", None)
                extra = cols(self) if cols is not None else None
                if extra is not None and not extra.empty:
                    if "vehicle_id" not in extra.columns:
                        raise ValueError(f"hook {name!r}: vehicle_columns() needs a "
                                         "'vehicle_id' column to join on")
                    clash = sorted(set(extra.columns) & set(vehicles.columns) - {"vehicle_id"})
                    if clash:
                        raise ValueError(f"hook {name!r}: vehicle_columns() gives columns "
                                         f"{clash} that vehicles.parquet already has; name "
                                         "them apart (e.g. prefixed with the hook's name)")
                    vehicles = vehicles.merge(extra, on="vehicle_id", how="left")
            self.table("steps")  # every run has its steps table, if empty
            self.table("tracks", columns=list(schema.TRACK_COLUMNS))

        def fill(d: Path) -> None:
            (d / "config.yaml").write_text(self.cfg.to_yaml())
            if self.record:  # record=False: the summary only
                for t in self._tables.values():
                    if t.directory is not None:
                        t.finish()
                    else:
                        t.write(d / f"{t.name}.parquet")
                vehicles.to_parquet(d / "vehicles.parquet", index=False)
                for hook in self.hooks.values():
                    write = getattr(hook, "write", None)
                    if write is not None:
                        write(self, d, vehicles, plot)
            for parts in d.glob("*.parts"):  # private rows (now in vehicles.parquet, summary)
                shutil.rmtree(parts, ignore_errors=True)
            io.write_json(d / "summary.json", summary)

        if self._stream is None:
            if out is None:
                raise ValueError("save() needs an output directory (or record_to() first)")
            with io.staged_dir(out, overwrite=overwrite) as tmp:
                fill(tmp)
            return Path(out)
        staging, target, over, _ = self._stream
        if out is not None and Path(out) != target:
            raise ValueError(f"this session records to '{target}'; save() got '{out}'")
        fill(staging)
        if not complete:
            (staging / INCOMPLETE).write_text("this run was cut short: what it recorded up to "
                                              "then is here; summary.json says complete: false\n")
            return staging
        (staging / INCOMPLETE).unlink(missing_ok=True)
        if self._in_place:
            return target
        io.replace_dir(staging, target, overwrite=over or overwrite)
        for t in self._tables.values():
            t.moved(target)
        return target


def _has_parts(staging: Path) -> bool:
    return any(staging.glob("*.parts/part-*.parquet"))


def _clear_stale_partial(staging: Path) -> None:
    """Remove a ``.partial`` run directory left by a run that is no longer alive."""
    marker = staging / INCOMPLETE
    if not staging.exists():
        return
    if not marker.is_file():
        raise ConfigError(f"'{staging}' exists and is not a partial charsim run; move it away")
    first = marker.read_text().split("\n", 1)[0]
    if first.startswith("pid "):
        try:
            pid = int(first[4:])
        except ValueError:
            pid = -1
        if pid > 0 and pid != os.getpid() and _alive(pid):
            raise OutputInUse(f"'{staging}' is being written by a running process (pid {pid})")
    shutil.rmtree(staging)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _rate(k: int, n: int) -> float | None:
    return (k / n) if n else None
