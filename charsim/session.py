"""A scenario session: the one run loop that the CLI, the service and the evaluation drive.

    session = Session(cfg)                       # or Session(cfg, controller=my_policy)
    with session:
        for step in session.steps():             # one decision step at a time
            ...                                  # live view, streaming, early stop
    session.save("runs/x")                       # config.yaml, steps.parquet, summary.json

Hooks (``session.add_hook(fn)``) see every :class:`SessionStep`; the online IIN and
estimate publishers attach there without the loop knowing about them.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from charsim import io, spaces
from charsim.config import ScenarioConfig
from charsim.controllers import Controller, make_controller
from charsim.sim.world import World
from charsim.types import Observation, Transition


@dataclass(frozen=True)
class SessionStep:
    """One simulation step: what was observed, what was done, what came of it."""

    index: int
    time: float  # [s] simulation time after the step
    observation: Observation  # o_t of the vehicles that acted
    transition: Transition  # a_t, rewards, outcomes
    decided: np.ndarray | None = None  # (n,) bool: the vehicle chose a new action this step


Hook = Callable[["Session", SessionStep], None]

INFERENCE_MIN_STEPS = 50  # [steps] vehicles seen shorter are left out of the accuracy summary
_RAW_COLS = ("speed", "accel", "lane", "gap_leader", "time_gap_leader", "in_ring")


class Session:
    """Runs one scenario with one controller and records every controlled vehicle.

    Args:
        cfg: the scenario.
        controller: a controller object; default: the one named in ``cfg.control``.
        record: keep per-step rows for :meth:`steps_frame` / :meth:`save`.
        inference: a :class:`~charsim.live.LiveInference` hook; default: built from
            ``cfg.observer`` / ``cfg.inference`` when ``cfg.inference.enabled``.
    """

    def __init__(self, cfg: ScenarioConfig, controller: Controller | None = None,
                 record: bool = True, inference: Any = None) -> None:
        self.cfg = cfg
        self.controller = (controller if controller is not None
                           else make_controller(cfg.control.controller, cfg.control.model))
        self.world = World(cfg, controller_drives=self.controller.drives)
        self.record = record
        self._hooks: list[Hook] = []
        self._rows: list[dict[str, np.ndarray]] = []
        self._index = 0
        self._wall = 0.0
        self._started = False
        self._speed_sum = 0.0
        self._speed_n = 0
        self._return: dict[str, float] = {}
        self._acted: set[str] = set()
        if inference is None and cfg.inference.enabled:
            from charsim.live import LiveInference

            inference = LiveInference.from_config(cfg, centre=self.world.centre, record=record)
        self.inference = inference
        if inference is not None:
            self.add_hook(inference)

    # ------------------------------------------------------------------ lifecycle
    def add_hook(self, fn: Hook) -> None:
        """Call ``fn(session, step)`` after every decision step."""
        self._hooks.append(fn)

    def start(self) -> Session:
        if not self._started:
            self.controller.reset(self.cfg.sim.seed)
            if self.inference is not None:
                self.inference.reset(self.cfg.sim.seed)
            self.world.start()
            self._started = True
        return self

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> Session:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def total_steps(self) -> int:
        """Simulation steps this session will run."""
        return self.cfg.sim.steps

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
                w.act(due.ids, actions)
                self._acted.update(due.ids)
        tr = w.advance(steps=1)
        for vid, d in zip(tr.ids, tr.done):
            if d:
                self._acted.discard(vid)
        self._wall += time.perf_counter() - t0
        step = SessionStep(self._index, w.time, ob, tr, decided)
        self._index += 1
        if len(ob):
            self._speed_sum += float(ob.raw["speed"].sum())
            self._speed_n += len(ob)
            for vid, r in zip(tr.ids, tr.reward):
                self._return[vid] = self._return.get(vid, 0.0) + float(r)
            if self.record:
                self._record(step)
        for hook in self._hooks:
            hook(self, step)
        return step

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
        for j in range(nchar):
            row[f"c_mu_{j + 1}"] = mu[:, j]
        for j in range(nchar):
            row[f"c_sigma_{j + 1}"] = sigma[:, j]
        for j in range(nchar):
            row[f"c_{j + 1}"] = tr.weights[:, j]
        for j in range(ob.obs.shape[1]):
            row[f"obs_{j}"] = ob.obs[:, j]
        for j in range(tr.actions.shape[1]):
            row[f"act_{j}"] = tr.actions[:, j]
        for c in _RAW_COLS:
            row[c] = ob.raw[c]
        row["lane_change"] = tr.lane_change.astype(np.int8)
        row["collision"] = np.array([o == "collision" for o in tr.outcome])
        row["teleport"] = np.array([o == "teleport" for o in tr.outcome])
        for j, name in enumerate(self.cfg.reward.components):
            row[f"r_{name}"] = tr.components[:, j]
        row["reward"] = tr.reward
        self._rows.append(row)

    def steps_frame(self) -> pd.DataFrame:
        """Per-step records of every controlled vehicle (one row per vehicle and step)."""
        if not self._rows:
            return pd.DataFrame()
        cols = self._rows[0].keys()
        return pd.DataFrame({c: np.concatenate([r[c] for r in self._rows]) for c in cols})

    def vehicles_frame(self) -> pd.DataFrame:
        """One row per vehicle the run inserted (controlled and background)."""
        w = self.world
        rows = []
        for rec in w.records.values():
            row: dict[str, Any] = {
                "vehicle_id": rec.vehicle_id, "controlled": rec.controlled, "route": rec.route,
                "depart_time": rec.depart_time, "end_time": rec.end_time,
                "outcome": rec.outcome if rec.outcome != "running" else "unfinished",
                "return": self._return.get(rec.vehicle_id, np.nan),
            }
            if rec.character is not None:
                for j, (m, s) in enumerate(zip(rec.character.mu, rec.character.sigma)):
                    row[f"c_mu_{j + 1}"] = float(m)
                    row[f"c_sigma_{j + 1}"] = float(s)
            rows.append(row)
        return pd.DataFrame(rows)

    def summary(self) -> dict[str, Any]:
        """Counts and rates of the run so far (what ``summary.json`` holds)."""
        w = self.world
        c = w.counts
        sim_time = w.step_count * w.dt
        bg_inserted = c.inserted - c.inserted_controlled
        bg_coll = c.collisions - c.collisions_controlled
        return {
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
            "collision_rate_controlled": _rate(c.collisions_controlled, c.inserted_controlled),
            "collision_rate_background": _rate(bg_coll, bg_inserted),
            "mean_speed_controlled_mps": (self._speed_sum / self._speed_n) if self._speed_n else None,
            "obs_names": list(spaces.OBS_NAMES),
            "action_names": list(spaces.ACTION_NAMES),
            "inference": (self.inference.summary(w, min_steps=INFERENCE_MIN_STEPS)
                          if self.inference is not None else None),
        }

    def save(self, out: str | Path, overwrite: bool = False, plot: bool = True) -> Path:
        """Write the run directory atomically: config.yaml, steps.parquet,
        vehicles.parquet, summary.json; with inference also estimates.parquet (one row per
        vehicle and step), the final estimates in vehicles.parquet and estimates.png
        (``overwrite`` replaces an existing directory)."""
        summary = self.summary()
        steps = self.steps_frame()
        vehicles = self.vehicles_frame()
        live = self.inference
        if live is not None:
            acc = live.accuracy_frame(self.world)
            if not acc.empty:
                keep = ["vehicle_id", "steps"] + [c for c in acc.columns if "_hat_" in c] \
                    + ["accuracy", "prior_accuracy"]
                vehicles = vehicles.merge(acc[keep].rename(columns={"steps": "steps_observed"}),
                                          on="vehicle_id", how="left")
        with io.staged_dir(out, overwrite=overwrite) as tmp:
            (tmp / "config.yaml").write_text(self.cfg.to_yaml())
            steps.to_parquet(tmp / "steps.parquet", index=False)
            vehicles.to_parquet(tmp / "vehicles.parquet", index=False)
            if live is not None:
                est = live.estimates_frame()
                est.to_parquet(tmp / "estimates.parquet", index=False)
                if plot:
                    from charsim.plots import plot_estimates

                    plot_estimates(est, vehicles, tmp / "estimates.png")
            io.write_json(tmp / "summary.json", summary)
        return Path(out)


def _rate(k: int, n: int) -> float | None:
    return (k / n) if n else None
