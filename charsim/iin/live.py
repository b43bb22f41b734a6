"""Live character inference in a running session: observer -> online IIN -> sinks.

:class:`LiveInference` is a :class:`~charsim.session.Session` hook. Every simulation step
it hands the controlled vehicles' (o_t, a_t) to the :class:`~charsim.observer.Observer`,
feeds the noisy pairs of the vehicles it sees to the :class:`~charsim.iin.OnlineIIN` (one
batched step), records the running estimates, and every ``publish_interval`` writes them
into SUMO as vehicle parameters ``charsim.c_mu.<j>``, ``charsim.c_sigma.<j>`` and
``charsim.steps`` (readable by any TraCI client: ``vehicle.getParameter(vid,
"charsim.c_mu.1")``) and, for sumo-gui, colours each vehicle by one component of its
estimate (:func:`character_colour`). Vehicles that leave keep their final estimate.

    session = build_session(cfg)              # charsim.pipeline: attached when cfg.inference.enabled
    live = session.hooks["inference"]
    live.estimates_frame()                    # one row per vehicle and step
    live.accuracy_frame(session.world)        # final estimate vs truth per vehicle
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from charsim import schema
from charsim.config import ScenarioConfig
from charsim.errors import ConfigError
from charsim.iin.model import IINNet, check_compatible, load_iin, shipped_iin_path
from charsim.iin.online import OnlineIIN
from charsim.observer import Observer

if TYPE_CHECKING:
    from charsim.records import RecordTable
    from charsim.session import Session, SessionStep

PARAM_PREFIX = "charsim"
INFERENCE_MIN_STEPS = 50  # [steps] vehicles seen shorter are left out of the accuracy summary

COLOUR_COMPONENTS = {"speed": 0, "safety": 1, "comfort": 2}
"""``inference.gui_colour`` -> the component j of ĉ_mu that colours a vehicle (c_1, c_2, c_3)."""

COLOUR_MAP: tuple[tuple[float, tuple[int, int, int]], ...] = (
    (0.0, (0, 0, 255)),    # low: blue
    (0.5, (0, 255, 0)),    # middle of the character box: green
    (1.0, (255, 0, 0)),    # high: red
)
"""Colour stops (share of the character box [low, high], RGB); linear in between."""


def character_colour(value: float, low: float = 0.0, high: float = 1.0) -> tuple[int, int, int, int]:
    """RGBA colour of an estimated component ``value`` in the box [``low``, ``high``] on
    :data:`COLOUR_MAP` (clipped to the box; alpha 255)."""
    x = 0.0 if high <= low else min(1.0, max(0.0, (float(value) - low) / (high - low)))
    for (x0, c0), (x1, c1) in zip(COLOUR_MAP, COLOUR_MAP[1:]):
        if x <= x1:
            f = (x - x0) / (x1 - x0)
            r, g, b = (int(round(a + f * (b_ - a))) for a, b_ in zip(c0, c1))
            return (r, g, b, 255)
    r, g, b = COLOUR_MAP[-1][1]  # pragma: no cover - x <= 1 always hits a segment
    return (r, g, b, 255)


def param_keys(n: int) -> list[str]:
    """SUMO parameter names the estimates are published under."""
    return ([f"{PARAM_PREFIX}.c_mu.{j + 1}" for j in range(n)]
            + [f"{PARAM_PREFIX}.c_sigma.{j + 1}" for j in range(n)] + [f"{PARAM_PREFIX}.steps"])


class LiveInference:
    """Observer + online IIN attached to a session.

    Args:
        net: the IIN.
        observer: the meta-agent.
        window: sliding window of the running average [steps]; ``None`` = all.
        publish_every: publish SUMO parameters every this many steps (0 = never) [steps].
        record: keep one row per vehicle and step for :meth:`estimates_frame`.
        colour_component: colour each published vehicle by this component of ĉ_mu
            (:func:`character_colour`, for sumo-gui); ``None`` = leave SUMO's colours.
        box: the character box (low, high) the colour map spans [-].
    """

    def __init__(self, net: IINNet, observer: Observer, window: int | None = None,
                 publish_every: int = 10, record: bool = True,
                 colour_component: int | None = None,
                 box: tuple[float, float] = (0.0, 1.0)) -> None:
        self.net = net
        self.observer = observer
        self.online = OnlineIIN(net, window=window)
        self.publish_every = int(publish_every)
        self.record = record
        self.keys = param_keys(net.n)
        self._table: RecordTable | None = None
        self.last: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.steps_done = 0
        if colour_component is not None and not 0 <= colour_component < net.n:
            raise ConfigError(f"colour component {colour_component} is not one of the IIN's "
                              f"{net.n} character components (0..{net.n - 1})")
        self.colour_component = colour_component
        self.box = (float(box[0]), float(box[1]))

    @classmethod
    def from_config(cls, cfg: ScenarioConfig, centre: tuple[float, float] | None = None,
                    record: bool = True) -> LiveInference:
        """Build from a scenario's ``observer`` and ``inference`` sections."""
        from charsim import spaces

        inf, oc = cfg.inference, cfg.observer
        net = load_iin(inf.model if inf.model is not None else shipped_iin_path("lstm"))
        check_compatible(net, spaces.OBS_DIM, spaces.ACTION_DIM, source="simulation")
        if inf.window is not None and net.spec.readout == "last":
            raise ConfigError(f"inference.window={inf.window}, but the IIN '{inf.model or 'shipped'}' "
                              "reads its estimate from its latest output (readout 'last'), not an "
                              "average; leave inference.window unset or use an IIN with readout 'mean'")
        pos = oc.position if oc.position is not None else centre
        observer = Observer(oc.noise, oc.noise_action, oc.sensing_range,
                            pos if oc.sensing_range is not None else None, seed=cfg.sim.seed)
        every = max(1, int(round(inf.publish_interval / cfg.sim.step_length))) if inf.publish else 0
        colour = COLOUR_COMPONENTS.get(inf.gui_colour) if cfg.sim.gui else None
        if colour is not None and not every:  # colours ride on publishing: keep its cadence
            every = max(1, int(round(inf.publish_interval / cfg.sim.step_length)))
        return cls(net, observer, window=inf.window, publish_every=every, record=record,
                   colour_component=colour, box=(cfg.character.low, cfg.character.high))

    # ------------------------------------------------------------------ the session's calls
    def estimate_columns(self) -> list[str]:
        return schema.estimate_columns(self.net.n)

    def attach(self, session: Session) -> None:
        """Keep the per-step estimates in the session's ``estimates`` table (streamed to
        disk with the run's other records)."""
        if self.record:
            self._table = session.table("estimates", columns=self.estimate_columns())

    def reset(self, seed: int) -> None:
        self.observer.reset(seed)

    # ------------------------------------------------------------------ the hook
    def __call__(self, session: Session, step: SessionStep) -> None:
        ob, tr = step.observation, step.transition
        if len(ob):
            pos = session.world.positions(ob.ids) if self.observer.needs_positions else None
            seen = self.observer.observe(ob.ids, ob.obs, tr.actions, pos)
            if len(seen):
                dec = None
                if self.net.spec.uses_decisions and step.decided is not None:
                    dec = step.decided[seen.index]
                mu, sg = self.online.update(seen.ids, seen.pairs(), dec)
                for i, vid in enumerate(seen.ids):
                    self.last[vid] = (mu[i], sg[i])
                if self.record:
                    n = len(seen)
                    row: dict[str, np.ndarray] = {
                        "step": np.full(n, step.index, dtype=np.int64),
                        "time": np.full(n, step.time - session.world.dt),
                        "vehicle_id": np.array(seen.ids, dtype=object),
                    }
                    for j, c in enumerate(schema.mu_hat_cols(self.net.n)):
                        row[c] = mu[:, j]
                    for j, c in enumerate(schema.sigma_hat_cols(self.net.n)):
                        row[c] = sg[:, j]
                    self._rows().append(row)
            done = [vid for vid, d in zip(tr.ids, tr.done) if d]
            if len(seen) and self.publish_every and step.index % self.publish_every == 0:
                # only vehicles still in SUMO: one that just left would make SUMO print
                # "Vehicle ... is not known" for every parameter
                gone = set(done)
                keep = [i for i, vid in enumerate(seen.ids) if vid not in gone]
                if keep:
                    self._publish(session, [seen.ids[i] for i in keep], mu[keep], sg[keep])
            if done:
                self.online.finish(done)
        self.steps_done += 1

    def _publish(self, session: Session, ids: list[str], mu: np.ndarray, sg: np.ndarray) -> None:
        w = session.world
        keys = self.keys
        n = self.net.n
        for i, vid in enumerate(ids):
            vals = [*mu[i], *sg[i]]
            for k in range(2 * n):
                w.set_parameter(vid, keys[k], f"{vals[k]:.4f}")
            est = self.online.estimate(vid)
            w.set_parameter(vid, keys[-1], str(est.steps if est else 0))
            if self.colour_component is not None:
                w.set_colour(vid, character_colour(mu[i][self.colour_component], *self.box))

    def _rows(self) -> RecordTable:
        if self._table is None:  # used without a session table (kept in memory)
            from charsim.records import RecordTable

            self._table = RecordTable("estimates", columns=self.estimate_columns())
        return self._table

    # ------------------------------------------------------------------ results
    def estimates_frame(self) -> pd.DataFrame:
        """One row per observed vehicle and step: step, time, vehicle_id, c_mu_hat_*, c_sigma_hat_*."""
        return self._rows().frame()

    def vehicle_columns(self, session: Session) -> pd.DataFrame | None:
        """Final estimate, steps observed and accuracy per controlled vehicle, for
        ``vehicles.parquet``."""
        acc = self.accuracy_frame(session.world)
        if acc.empty:
            return None
        keep = ["vehicle_id", "steps"] + [c for c in acc.columns if "_hat_" in c] \
            + ["accuracy", "prior_accuracy"]
        return acc[keep].rename(columns={"steps": "steps_observed"})

    def write(self, session: Session, directory: Path, vehicles: pd.DataFrame, plot: bool) -> None:
        """The run directory's estimates.png (estimates.parquet is the session's table)."""
        if self.record and plot:
            from charsim.plots import plot_estimates

            plot_estimates(self.estimates_frame(), vehicles, Path(directory) / "estimates.png")

    def accuracy_frame(self, world: Any) -> pd.DataFrame:
        """Per controlled vehicle: true c_mu/c_sigma, final estimate, steps seen, paper accuracy
        1 - ||c_mu - ĉ_mu||^2 / N, and the prior-mean guess's accuracy."""
        space = world.space
        prior = space.prior_mean()
        rows = []
        for vid, est in self.online.estimates().items():
            rec = world.records.get(vid)
            if rec is None or rec.character is None:
                continue
            mu = np.asarray(rec.character.mu, dtype=float)
            sg = np.asarray(rec.character.sigma, dtype=float)
            row: dict[str, Any] = {"vehicle_id": vid, "steps": est.steps,
                                   "outcome": rec.outcome if rec.outcome != "running" else "unfinished"}
            for j, (c, ch) in enumerate(zip(schema.mu_cols(space.n), schema.mu_hat_cols(space.n))):
                row[c] = mu[j]
                row[ch] = est.mu[j]
            for j, (c, ch) in enumerate(zip(schema.sigma_cols(space.n), schema.sigma_hat_cols(space.n))):
                row[c] = sg[j]
                row[ch] = est.sigma[j]
            row["accuracy"] = float(space.accuracy(mu, est.mu))
            row["prior_accuracy"] = float(space.accuracy(mu, prior))
            rows.append(row)
        return pd.DataFrame(rows)

    def summary(self, session: Session) -> dict[str, Any]:
        """The ``inference`` entry of ``summary.json``: :meth:`accuracy_summary` over vehicles
        seen at least :data:`INFERENCE_MIN_STEPS` steps."""
        return self.accuracy_summary(session.world, INFERENCE_MIN_STEPS)

    def accuracy_summary(self, world: Any, min_steps: int = 1) -> dict[str, Any]:
        """Overall accuracy of the final estimates (vehicles seen >= ``min_steps``)."""
        acc = self.accuracy_frame(world)
        if not acc.empty:
            acc = acc[acc.steps >= min_steps]
        if acc.empty:
            return {"vehicles": 0, "accuracy_mean": None, "prior_accuracy_mean": None}
        return {
            "vehicles": int(len(acc)),
            "min_steps": int(min_steps),
            "accuracy_mean": float(acc.accuracy.mean()),
            "accuracy_std": float(acc.accuracy.std(ddof=0)),
            "prior_accuracy_mean": float(acc.prior_accuracy.mean()),
            "mean_steps": float(acc.steps.mean()),
            "noise": self.observer.sigma_obs,
        }
