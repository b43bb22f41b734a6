"""Does the policy's behaviour carry the character? The measured bar of the shipped policy.

Three measurements on fresh simulations (seeds not used in training):

1. **Character shows in behaviour** (deployed setting, observed every 0.1 s step):
   Spearman rho between c_mu_1 and a trajectory's mean speed, c_mu_2 and its mean time gap
   to the leader, c_mu_3 and its acceleration std, over trajectories of >= ``min_steps``.
   The time gap gap/v is a car-following measure: it is averaged over the steps with a
   leader within 100 m while the vehicle moves (v >= ``MOVING_SPEED``). At a standstill
   gap/v is undefined (gap / 0.1 m/s = 30-50 s in a queue) and such steps would make the
   mean a measure of queueing time; the all-steps mean is reported beside it
   (``rho_c2_time_gap_all``).
2. **The policy is universal**: each vehicle drives twice in the same traffic stream (same
   seed, same route, same true character c): once conditioned on c, once on a random other
   character c'. Both runs are scored with c's own reward (the training objective: the
   discounted return over its decisions). The paired difference must be > 0 with a 95%
   bootstrap interval above 0.
3. **It drives**: the share of controlled vehicles reaching their exit without collision or
   teleport, beside the collision rate of SUMO's own drivers in the same simulations.

The behaviour signatures themselves live in :mod:`charsim.evaluation.metrics`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from charsim import seeding
from charsim.config import ScenarioConfig
from charsim.evaluation.metrics import MOVING_MPS, behaviour_correlations, trajectory_metrics
from charsim.types import Observation

__all__ = [
    "MOVING_SPEED", "bar_of", "behaviour_correlations", "behaviour_report", "bootstrap_ci",
    "evaluate_policy", "trajectory_metrics", "universality_report",
]

MOVING_SPEED = MOVING_MPS
"""Slowest speed at which a step's time gap gap/v counts in ``mean_time_gap`` [m/s]; the
same rule as the traffic measures of ``charsim eval densities``."""


class _Conditioned:
    """Policy inputs with each vehicle's character replaced by a fixed random other one."""

    def __init__(self, policy: Any, space: Any, seed: int) -> None:
        self.policy = policy
        self.space = space
        self.rng = seeding.stream(seed, "universality")
        self.fake: dict[str, np.ndarray] = {}

    def act(self, ob: Observation) -> np.ndarray:
        pc = ob.policy_character.copy()
        n = self.space.n
        for i, vid in enumerate(ob.ids):
            if vid not in self.fake:
                mu, sigma = self.space.sample_params(self.rng, 1)
                self.fake[vid] = np.concatenate([mu[0], sigma[0]]).astype(np.float32)
            pc[i, : 2 * n] = self.fake[vid]
        return self.policy.act(Observation(ob.ids, ob.obs, pc, ob.raw))


def _decision_returns(cfg: ScenarioConfig, policy: Any, gamma: float, swap_seed: int | None
                      ) -> dict[str, float]:
    """Discounted true-character return of every controlled vehicle, decision by decision."""
    from charsim.sim.world import World

    w = World(cfg, controller_drives=True)
    ctrl = policy if swap_seed is None else _Conditioned(policy, w.space, swap_seed)
    ret: dict[str, float] = {}
    disc: dict[str, float] = {}
    try:
        w.start()
        while not w.finished:
            ob = w.observe()
            if len(ob):
                w.act(ob.ids, ctrl.act(ob))
            tr = w.advance()
            for vid, r in zip(tr.ids, tr.reward):
                d = disc.get(vid, 1.0)
                ret[vid] = ret.get(vid, 0.0) + d * float(r)
                disc[vid] = d * gamma
        # only vehicles that finished in both runs are comparable: keep the finished ones
        done = {v for v, rec in w.records.items() if rec.outcome in ("arrived", "collision", "teleport")}
    finally:
        w.close()
    return {v: r for v, r in ret.items() if v in done}


def bootstrap_ci(x: np.ndarray, rng: np.random.Generator, n: int = 5000) -> tuple[float, float]:
    """95% percentile bootstrap interval of the mean."""
    means = rng.choice(x, size=(n, len(x)), replace=True).mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def _seeded(cfg: ScenarioConfig, seed: int) -> ScenarioConfig:
    return cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"seed": int(seed)})})


def behaviour_report(cfg: ScenarioConfig, policy: Any, seeds: list[int], min_steps: int = 200,
                     progress: Callable[[str, int, int], None] | None = None) -> dict[str, Any]:
    """Measurements 1 and 3 (character in behaviour; driving): one simulation per seed.

    About a third of :func:`evaluate_policy`'s cost; :func:`universality_report` adds
    measurement 2. Returns the correlations, trajectory count and the outcome rates.
    """
    from charsim.session import Session

    trajs, vehicles = [], []
    for k, seed in enumerate(seeds):
        with Session(_seeded(cfg, seed), controller=policy) as s:
            s.run()
            trajs.append(trajectory_metrics(s.steps_frame(), min_steps))
            vf = s.vehicles_frame()
            vf["seed"] = seed
            vehicles.append(vf)
        if progress:
            progress("behaviour", k + 1, len(seeds))
    traj = pd.concat(trajs, ignore_index=True)
    veh = pd.concat(vehicles, ignore_index=True)
    ctrl = veh[veh.controlled & veh.outcome.isin(["arrived", "collision", "teleport"])]
    bg = veh[~veh.controlled & (veh.depart_time.notna())]
    return {
        "trajectories": int(len(traj)),
        "min_steps": int(min_steps),
        **behaviour_correlations(traj),
        "finished_controlled": int(len(ctrl)),
        "success_rate_controlled": float((ctrl.outcome == "arrived").mean()) if len(ctrl) else float("nan"),
        "collision_rate_controlled": float((ctrl.outcome == "collision").mean()) if len(ctrl) else float("nan"),
        "teleport_rate_controlled": float((ctrl.outcome == "teleport").mean()) if len(ctrl) else float("nan"),
        "collision_rate_background": float((bg.outcome == "collision").mean()) if len(bg) else float("nan"),
        "seeds": [int(s) for s in seeds],
        "density": cfg.demand.density,
    }


def universality_report(cfg: ScenarioConfig, policy: Any, seeds: list[int], gamma: float = 0.95,
                        progress: Callable[[str, int, int], None] | None = None) -> dict[str, Any]:
    """Measurement 2: paired return gain of conditioning on c vs a random c' (two runs per seed)."""
    diffs = []
    for k, seed in enumerate(seeds):
        c = _seeded(cfg, seed)
        own = _decision_returns(c, policy, gamma, None)
        if progress:
            progress("universality", 2 * k + 1, 2 * len(seeds))
        other = _decision_returns(c, policy, gamma, swap_seed=int(seed) + 7919)
        if progress:
            progress("universality", 2 * k + 2, 2 * len(seeds))
        diffs += [own[v] - other[v] for v in own if v in other]
    d = np.asarray(diffs, dtype=float)
    lo, hi = bootstrap_ci(d, seeding.stream(0, "bootstrap")) if len(d) else (float("nan"), float("nan"))
    return {"universality_pairs": int(len(d)),
            "universality_mean_gain": float(d.mean()) if len(d) else float("nan"),
            "universality_ci95": [lo, hi]}


def bar_of(report: dict[str, Any]) -> dict[str, bool]:
    """The measured bar of issue 3, item by item (a full report: behaviour + universality)."""
    return {
        "rho_c1_speed>=0.5": report["rho_c1_speed"] >= 0.5,
        "rho_c2_time_gap>=0.3": report["rho_c2_time_gap"] >= 0.3,
        "rho_c3_accel_std<=-0.3": report["rho_c3_accel_std"] <= -0.3,
        "universal_ci_above_0": bool(report["universality_ci95"][0] > 0),
        "success>=0.95": report["success_rate_controlled"] >= 0.95,
        "trajectories>=200": report["trajectories"] >= 200,
        "pairs>=100": report["universality_pairs"] >= 100,
    }


def evaluate_policy(cfg: ScenarioConfig, policy: Any, seeds: list[int], min_steps: int = 200,
                    gamma: float = 0.95, progress: Callable[[str, int, int], None] | None = None
                    ) -> dict[str, Any]:
    """Run the three measurements over simulations with the given seeds.

    Args:
        cfg: the deployed scenario (density, decision interval, rewards).
        policy: a controller (``PolicyController``).
        seeds: one simulation per seed for each measurement.
        min_steps: shortest trajectory counted in the correlations [steps].
        gamma: discount of the universality return per decision.
        progress: ``progress(stage, done, total)`` over all 3 x len(seeds) simulations.

    Returns:
        A report dict (numbers only; the CLI prints it and writes it as JSON).
    """
    n = len(seeds)
    b_prog = (lambda st, k, _t: progress(st, k, 3 * n)) if progress else None
    u_prog = (lambda st, k, _t: progress(st, n + k, 3 * n)) if progress else None
    beh = behaviour_report(cfg, policy, seeds, min_steps, b_prog)
    uni = universality_report(cfg, policy, seeds, gamma, u_prog)
    keys = list(beh)
    report = {k: beh[k] for k in keys[: keys.index("finished_controlled")]}
    report.update(uni)
    report.update({k: beh[k] for k in keys[keys.index("finished_controlled"):]})
    report["bar"] = bar_of(report)
    report["bar_met"] = all(report["bar"].values())
    return report
