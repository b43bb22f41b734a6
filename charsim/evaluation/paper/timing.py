"""Run-time measurements of the estimators: latency, online updates, the interleaved speed-up."""

from __future__ import annotations

import math
import time

import numpy as np

from charsim.estimators import Estimator

__all__ = ["interleaved_speedup", "latency", "online_update"]


def latency(est: Estimator, x: np.ndarray, mask: np.ndarray, dec: np.ndarray, repeats: int) -> float:
    """Median wall time of one window inferred alone [s]."""
    times = []
    for i in range(min(repeats, len(x))):
        times.append(est.estimate(x[i:i + 1], mask[i:i + 1], dec[i:i + 1]).wall_s)
    return float(np.median(times))


def online_update(est: Estimator, x: np.ndarray, mask: np.ndarray, dec: np.ndarray,
                   steps: int, budget_s: float = math.inf, min_steps: int = 1) -> tuple[float | None, int]:
    """Median wall time of one online update [s] and how many were timed: a new (õ, ã) pair
    of one vehicle in, the updated estimate out (``step`` at B = 1), over ``steps`` timed
    updates — the windows in turn from a fresh state each (and round again if they hold
    fewer steps) — or fewer once they took ``budget_s`` (at least ``min_steps``).

    ``(None, 0)`` for estimators without an online step (IRC and trajectory VI refit the
    whole window for a new estimate: their cost per new estimate is ``latency``).
    """
    if not est.online or not mask.any():
        return None, 0
    times: list[float] = []
    i = 0
    spent = 0.0
    while len(times) < steps and (spent < budget_s or len(times) < min_steps):
        w = i % len(x)
        i += 1
        est.reset(1)
        for t in np.flatnonzero(mask[w])[: steps - len(times)]:
            t0 = time.perf_counter()
            est.step(x[w:w + 1, t], decision=dec[w:w + 1, t])
            dt = time.perf_counter() - t0
            times.append(dt)
            spent += dt
            if spent >= budget_s and len(times) >= min_steps:
                break
    return float(np.median(times)), len(times)


def interleaved_speedup(online: Estimator, refit: Estimator, x: np.ndarray, mask: np.ndarray,
                         dec: np.ndarray, rounds: int, block: int) -> dict[str, float]:
    """IRC's time for one estimate over the LSTM's time for one online update, measured in
    turn so that both see the same machine: each round fits window i alone with ``refit``
    (B = 1), then times ``block`` online updates of ``online`` on window i's pairs; the
    ratio of the round's fit to the median of its updates, median over ``rounds`` rounds.

    A machine whose speed drifts over seconds (shared cores) moves both sides of a round
    together, where separately timed cells can land in different stretches.
    """
    ratios, fits, ups = [], [], []
    for r in range(rounds):
        i = r % len(x)
        steps = np.flatnonzero(mask[i])
        if not len(steps):
            continue
        fit = refit.estimate(x[i:i + 1], mask[i:i + 1], dec[i:i + 1]).wall_s
        times = []
        online.reset(1)
        for k in range(block):
            t = steps[k % len(steps)]
            if k and k % len(steps) == 0:
                online.reset(1)
            t0 = time.perf_counter()
            online.step(x[i:i + 1, t], decision=dec[i:i + 1, t])
            times.append(time.perf_counter() - t0)
        up = float(np.median(times))
        ratios.append(fit / up)
        fits.append(fit)
        ups.append(up)
    if not ratios:
        return {}
    return {"interleaved_speedup": float(np.median(ratios)), "interleaved_irc_s": float(np.median(fits)),
            "interleaved_update_s": float(np.median(ups)), "interleaved_rounds": len(ratios)}
