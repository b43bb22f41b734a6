"""Live character inference in a running session: observer -> online IIN -> sinks.

:class:`LiveInference` is a :class:`~charsim.session.Session` hook. Every simulation step
it hands the observed vehicles' (o_t, a_t) to the :class:`~charsim.observer.Observer`:
the controlled vehicles' (their actions) and, with ``observer.targets: all`` or the
``charsim.observe=1`` opt-in, those charsim does not drive (``SessionStep.watched``: the
world's observation and their realised actions, see :meth:`World.watch
<charsim.sim.world.World.watch>`). It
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
from charsim.iin.model import (
    IINNet,
    check_compatible,
    load_iin,
    noise_warning,
    shipped_iin_path,
)
from charsim.iin.online import OnlineIIN
from charsim.observer import ObservedPairs, Observer

if TYPE_CHECKING:
    from charsim.iin.online import Estimate
    from charsim.records import RecordTable
    from charsim.session import Session, SessionStep

PARAM_PREFIX = "charsim"
INFERENCE_MIN_STEPS = 50  # [steps] vehicles seen shorter are left out of the accuracy summary

PLOTTED = 4  # vehicles in estimates.png: the longest observed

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
        targets: ``all`` (every vehicle) or ``controlled`` (charsim's and opted-in ones).
        colour_component: colour each published vehicle by this component of ĉ_mu
            (:func:`character_colour`, for sumo-gui); ``None`` = leave SUMO's colours.
        box: the character box (low, high) the colour map spans [-].
        precision: the online IIN's matrix products, ``float32`` or ``bfloat16``
            (:class:`~charsim.iin.kernel.StepKernel`).
    """

    def __init__(self, net: IINNet, observer: Observer, window: int | None = None,
                 publish_every: int = 10, record: bool = True, targets: str = "all",
                 colour_component: int | None = None,
                 box: tuple[float, float] = (0.0, 1.0), precision: str = "float32") -> None:
        self.net = net
        self.observer = observer
        # the same observer for the vehicles charsim does not drive, with its own noise stream
        self.others = Observer(observer.sigma_obs, observer.sigma_act, observer.sensing_range,
                               None if observer.position is None else tuple(observer.position),
                               seed=observer.seed, stream="observer-others")
        self.online = OnlineIIN(net, window=window, precision=precision)
        self.publish_every = int(publish_every)
        self.record = record
        self.keys = param_keys(net.n)
        self._table: RecordTable | None = None
        self.last: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.kinds: dict[str, str] = {}  # vehicle -> controlled / background / external
        self.targets = targets
        self.steps_done = 0
        self._finished = _new_finished_table()
        if colour_component is not None and not 0 <= colour_component < net.n:
            raise ConfigError(f"colour component {colour_component} is not one of the IIN's "
                              f"{net.n} character components (0..{net.n - 1})")
        self.colour_component = colour_component
        self.box = (float(box[0]), float(box[1]))
        # the noise warning's advice: where to name another net (the service has its own)
        self.noise_hint: str | None = None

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
                   targets=oc.targets, colour_component=colour,
                   box=(cfg.character.low, cfg.character.high), precision=inf.precision)

    # ------------------------------------------------------------------ the session's calls
    def warnings(self, cfg: ScenarioConfig) -> list[str]:
        """What makes the estimates of this run mean less than the IIN's card says, one
        line each: the scenario's characters reaching outside the box the IIN estimates in
        (or of another family), an observer noise other than the one it was trained at."""
        out = []
        mine, trained = cfg.character.space(), self.net.spec.space()
        what = None
        if mine.family != trained.family:
            what = (f"are {mine.family} ({mine.box_text()}), and the IIN was trained on "
                    f"{trained.family} ones ({trained.box_text()})")
        elif mine.beyond(trained):
            what = (f"({mine.box_text()}) reach outside the box the IIN was trained on "
                    f"({trained.box_text()}), where its estimates lie")
        if what is not None:
            out.append(f"the scenario's characters {what}: its accuracy here means less than "
                       "its card's")
        other = noise_warning(self.net, self.observer.sigma_obs, self.observer.sigma_act,
                              "inference.model (--iin)", self.noise_hint)
        if other is not None:
            out.append(other)
        return out

    def estimate_columns(self) -> list[str]:
        return schema.estimate_columns(self.net.n, kind=True)

    def attach(self, session: Session) -> None:
        """Ask the world to observe the vehicles it does not drive (``targets``) and keep the
        per-step estimates in the session's ``estimates`` table (streamed to disk with the
        run's other records)."""
        session.world.watch(self.targets)
        if self.record:
            self._table = session.table("estimates", columns=self.estimate_columns())

    def stream_to(self, directory: Path, chunk_steps: int) -> None:
        """The session streams its records to ``directory``: the accuracy rows of vehicles
        that left go there too (as parts, until the run is saved)."""
        self._finished.stream_to(directory, chunk_steps)

    def reset(self, seed: int) -> None:
        self.observer.reset(seed)
        self.others.reset(seed)

    # ------------------------------------------------------------------ the hook
    def __call__(self, session: Session, step: SessionStep) -> None:
        ob, tr = step.observation, step.transition
        w = session.world
        pos = w.positions(ob.ids) if self.observer.needs_positions else None
        seen = self.observer.observe(ob.ids, ob.obs, tr.actions, pos)
        kinds = ["controlled"] * len(seen)
        decided = step.decided
        done = [vid for vid, d in zip(tr.ids, tr.done) if d]
        ws = step.watched
        if ws is not None and len(ws.observation):
            # their own noise stream: what the controlled vehicles read as does not depend
            # on how many others are watched
            wo = ws.observation
            wpos = w.positions(wo.ids) if self.observer.needs_positions else None
            other = self.others.observe(wo.ids, wo.obs, ws.actions, wpos)
            n_c = len(ob)
            seen = ObservedPairs(ids=seen.ids + other.ids, obs=np.concatenate([seen.obs, other.obs]),
                                 act=np.concatenate([seen.act, other.act]),
                                 index=np.concatenate([seen.index, other.index + n_c]))
            kinds += [ws.kinds[i] for i in other.index]
            if decided is not None:  # every step of theirs is an action they took
                decided = np.concatenate([decided, np.ones(len(wo), dtype=bool)])
            done += [vid for vid, d in zip(wo.ids, ws.done) if d]
        if len(ob) or (ws is not None and len(ws.observation)):
            if len(seen):
                dec = None
                if self.net.spec.uses_decisions and decided is not None:
                    dec = decided[seen.index]
                mu, sg = self.online.update(seen.ids, seen.pairs(), dec)
                for i, vid in enumerate(seen.ids):
                    self.last[vid] = (mu[i], sg[i])
                    self.kinds[vid] = kinds[i]
                if self.record:
                    n = len(seen)
                    row: dict[str, np.ndarray] = {
                        "step": np.full(n, step.index, dtype=np.int64),
                        "time": np.full(n, step.time - session.world.dt),
                        "vehicle_id": np.array(seen.ids, dtype=object),
                        "kind": np.array(kinds, dtype=object),
                    }
                    for j, c in enumerate(schema.mu_hat_cols(self.net.n)):
                        row[c] = mu[:, j]
                    for j, c in enumerate(schema.sigma_hat_cols(self.net.n)):
                        row[c] = sg[:, j]
                    self._rows().append(row)
                if self.publish_every and step.index % self.publish_every == 0:
                    # only vehicles still in SUMO: one that just left would make SUMO print
                    # "Vehicle ... is not known" for every parameter
                    gone = set(done)
                    keep = [i for i, vid in enumerate(seen.ids) if vid not in gone]
                    if keep:
                        self._publish(session, [seen.ids[i] for i in keep], mu[keep], sg[keep])
            if done:
                # the final estimates of vehicles that left become accuracy rows now (the
                # world still has their records); nothing else is kept for them
                final = self.online.finish(done, keep=False)
                if final:
                    self._finished.append(self._final_block(session.world, final))
                for vid in done:
                    self.last.pop(vid, None)
        self.steps_done += 1

    def live_state(self) -> dict[str, int]:
        """Entries of per-vehicle state held now (slots, final estimates, last estimates)."""
        return {"online.slots": len(self.online._slot), "online.final": len(self.online.final),  # noqa: SLF001
                "last": len(self.last)}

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
        """Final estimate and steps observed per observed vehicle (every kind) and, for
        controlled ones, accuracy and prior accuracy, for ``vehicles.parquet``."""
        est = self.final_frame()
        if est.empty:
            return None
        acc = self.accuracy_frame(session.world)
        if not acc.empty:
            est = est.merge(acc[["vehicle_id", "accuracy", "prior_accuracy"]], on="vehicle_id",
                            how="left")
        else:
            est["accuracy"] = np.nan
            est["prior_accuracy"] = np.nan
        return est.drop(columns=["kind"]).rename(columns={"steps": "steps_observed"})

    def _final_block(self, world: Any, final: dict[str, Estimate]) -> dict[str, np.ndarray]:
        """The final estimates of vehicles that left, every kind, with the accuracy columns
        (NaN where a vehicle has no true character): one block of the ``finished`` table."""
        n = self.net.n
        acc = {r["vehicle_id"]: r for r in self._accuracy_rows(world, final)}
        nan = float("nan")
        cols: dict[str, list[Any]] = {c: [] for c in _FINISHED_COLUMNS(n)}
        for vid, est in final.items():
            a = acc.get(vid, {})
            rec = world.records.get(vid)
            row = {"vehicle_id": vid, "kind": self.kinds.get(vid, "controlled"), "steps": est.steps,
                   "outcome": a.get("outcome", rec.outcome if rec is not None else "unfinished")}
            for c, ch, v in zip(schema.mu_cols(n), schema.mu_hat_cols(n), est.mu):
                row[c], row[ch] = a.get(c, nan), float(v)
            for c, ch, v in zip(schema.sigma_cols(n), schema.sigma_hat_cols(n), est.sigma):
                row[c], row[ch] = a.get(c, nan), float(v)
            row["accuracy"] = a.get("accuracy", nan)
            row["prior_accuracy"] = a.get("prior_accuracy", nan)
            for c in cols:
                cols[c].append(row[c])
        return {c: np.array(v, dtype=object if c in ("vehicle_id", "kind", "outcome") else
                            (np.int64 if c == "steps" else float)) for c, v in cols.items()}

    def final_frame(self, finished: bool = True) -> pd.DataFrame:
        """Per observed vehicle (every kind), those that left first: ``vehicle_id``,
        ``kind``, ``steps`` seen and the final estimate (c_mu_hat_*, c_sigma_hat_*);
        ``finished=False``: only those still driving (no read of the streamed rows)."""
        n = self.net.n
        keep = ["vehicle_id", "kind", "steps", *schema.mu_hat_cols(n), *schema.sigma_hat_cols(n)]
        rows = (self._finished.frame()[keep].to_dict("records")
                if finished and self._finished.rows else [])
        for vid, est in self.online.estimates().items():
            row: dict[str, Any] = {"vehicle_id": vid, "kind": self.kinds.get(vid, "controlled"),
                                   "steps": est.steps}
            row.update(zip(schema.mu_hat_cols(n), np.asarray(est.mu, dtype=float).tolist()))
            row.update(zip(schema.sigma_hat_cols(n), np.asarray(est.sigma, dtype=float).tolist()))
            rows.append(row)
        return pd.DataFrame(rows, columns=["vehicle_id", "kind", "steps", *schema.mu_hat_cols(n),
                                           *schema.sigma_hat_cols(n)])

    def write(self, session: Session, directory: Path, vehicles: pd.DataFrame, plot: bool) -> None:
        """The run directory's estimates.png (estimates.parquet is the session's table)."""
        if self.record and plot:
            from charsim.plots import plot_estimates

            # the rows of the vehicles plotted only (the PLOTTED longest observed), not the
            # whole table: a long session's estimates are millions of rows
            ids: list[str] = []
            if "steps_observed" in vehicles:
                seen = vehicles[["vehicle_id", "steps_observed"]].dropna()
                seen = seen.sort_values("steps_observed", ascending=False, kind="stable")
                ids = seen["vehicle_id"].head(PLOTTED).tolist()
            cols = ["vehicle_id", "time", *schema.mu_hat_cols(self.net.n)]
            rows = self._rows().read(cols, where=("vehicle_id", ids))
            plot_estimates(rows, vehicles, Path(directory) / "estimates.png", k=PLOTTED)

    def accuracy_frame(self, world: Any, finished: bool = True) -> pd.DataFrame:
        """Per controlled vehicle: true c_mu/c_sigma, final estimate, steps seen, paper accuracy
        1 - ||c_mu - ĉ_mu||^2 / N, and the prior-mean guess's accuracy (vehicles that left
        first, in the order they left, then those still driving; ``finished=False``: only
        those still driving)."""
        frames = []
        if finished and self._finished.rows:
            done = self._finished.frame()
            done = done[done["accuracy"].notna()].drop(columns=["kind"])
            if not done.empty:
                frames.append(done[_ACCURACY_COLUMNS(self.net.n)].reset_index(drop=True))
        live = self._accuracy_rows(world, self.online.estimates())
        if live:
            frames.append(pd.DataFrame(live))
        if not frames:
            return pd.DataFrame()
        return pd.concat(frames, ignore_index=True) if len(frames) > 1 else frames[0]

    def _accuracy_rows(self, world: Any, estimates: dict[str, Estimate]) -> list[dict[str, Any]]:
        space = world.space
        prior = space.prior_mean()
        rows = []
        for vid, est in estimates.items():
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
        return rows

    def summary(self, session: Session) -> dict[str, Any]:
        """The ``inference`` entry of ``summary.json``: :meth:`accuracy_summary` (controlled
        vehicles, the only ones with a true character) over vehicles seen at least
        :data:`INFERENCE_MIN_STEPS` steps, and ``by_kind``: per kind the vehicles observed
        (``vehicles``), those seen >= the minimum (``scored``) and, for controlled, the
        accuracy."""
        out = self.accuracy_summary(session.world, INFERENCE_MIN_STEPS)
        out["targets"] = self.targets
        fin = self.final_frame()
        by: dict[str, dict[str, Any]] = {}
        for kind in ("controlled", "background", "external"):
            rows = fin[fin.kind == kind]
            entry: dict[str, Any] = {"vehicles": int(len(rows)),
                                     "scored": int((rows.steps >= INFERENCE_MIN_STEPS).sum())}
            if kind == "controlled":
                entry["accuracy_mean"] = out.get("accuracy_mean")
            by[kind] = entry
        out["by_kind"] = by
        return out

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


def _ACCURACY_COLUMNS(n: int) -> list[str]:  # noqa: N802 - a column list, like a constant
    """Columns of :meth:`LiveInference.accuracy_frame`, in order."""
    return ["vehicle_id", "steps", "outcome",
            *[c for pair in zip(schema.mu_cols(n), schema.mu_hat_cols(n)) for c in pair],
            *[c for pair in zip(schema.sigma_cols(n), schema.sigma_hat_cols(n)) for c in pair],
            "accuracy", "prior_accuracy"]


def _FINISHED_COLUMNS(n: int) -> list[str]:  # noqa: N802
    """Columns of the table of vehicles that left: the accuracy columns plus ``kind``."""
    return ["vehicle_id", "kind", *_ACCURACY_COLUMNS(n)[1:]]


def _new_finished_table() -> RecordTable:
    from charsim.records import RecordTable

    return RecordTable("inference.finished")
