"""Pick the checkpoint of a policy run that best carries the character (validation seeds).

SAC's behaviour drifts between checkpoints: in our runs the correlations of character and
behaviour rose and fell by 0.1 between snapshots 200k transitions apart, while the
returns kept rising. So the shipped policy is chosen the way any model is: every
snapshot ``RUN/checkpoints/step_*.zip`` (and the final ``RUN/policy.zip``) is measured by
:func:`~charsim.evaluation.policy.evaluate_policy` on *validation* seeds, and the best one
is copied to ``RUN/policy_selected.zip``. The model card then measures that one again on
separate held-out seeds, so the selection cannot flatter the reported numbers.

Score of a candidate: the smallest margin to the three correlation bars,
``min(rho_1 - 0.5, rho_2 - 0.3, -0.3 - rho_3)``, among the candidates that also are
universal (bootstrap CI above 0) and drive (success >= 0.95); if none of them does, the
best score among all that were tested for universality. The universality test costs two simulations per seed against one
for the behaviour, so it can be limited to the best few by score (``finalists``).
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from charsim import parallel
from charsim.errors import ModelError
from charsim.evaluation.metrics import json_safe
from charsim.io import atomic_path, write_json

_STEP = re.compile(r"step_(\d+)\.zip$")


def candidates(run: str | Path) -> list[tuple[int, Path]]:
    """(transitions, path) of every snapshot of ``run`` and its final policy, by steps."""
    run = Path(run)
    out: dict[int, Path] = {}
    for p in sorted((run / "checkpoints").glob("step_*.zip")):
        m = _STEP.search(p.name)
        if m:
            out[int(m.group(1))] = p
    final = run / "policy.zip"
    if final.is_file():
        summary = run / "training.json"
        steps = json.loads(summary.read_text())["steps"] if summary.is_file() else max(out, default=0) + 1
        out[int(steps)] = final  # the final policy replaces a snapshot at the same step
    if not out:
        raise ModelError(f"no policy checkpoints in '{run}' (expected checkpoints/step_*.zip or policy.zip)")
    return sorted(out.items())


def score(rep: dict[str, Any]) -> float:
    """Smallest margin to the three correlation bars (> 0: all three met)."""
    return min(rep["rho_c1_speed"] - 0.5, rep["rho_c2_time_gap"] - 0.3, -0.3 - rep["rho_c3_accel_std"])


def _rank(row: dict[str, Any]) -> tuple[float, int]:
    """Sort key of a candidate: its score (NaN, not measurable: last), then transitions."""
    s = row["score"]
    return (s if math.isfinite(s) else -math.inf), row["transitions"]


def _eligible(row: dict[str, Any]) -> bool:
    ci = row.get("universality_ci95")
    return bool(ci is not None and ci[0] > 0 and row["success_rate_controlled"] >= 0.95)


def _scenario(path: str, density: float, controlled_share: float, steps: int) -> Any:
    from charsim.config import override
    from charsim.policy.train import training_scenario_of

    return override(training_scenario_of(path), **{
        "demand.density": density, "demand.controlled_share": controlled_share, "sim.steps": steps,
        "control.controller": "policy", "control.model": path})


def _behaviour_one(job: tuple[Any, ...]) -> dict[str, Any]:
    from charsim.evaluation.policy import behaviour_report
    from charsim.policy.controller import PolicyController

    path, seeds, density, controlled_share, steps, min_steps = job
    cfg = _scenario(path, density, controlled_share, steps)
    return behaviour_report(cfg, PolicyController(path), seeds, min_steps=min_steps)


def _universality_one(job: tuple[Any, ...]) -> dict[str, Any]:
    from charsim.evaluation.policy import universality_report
    from charsim.policy.controller import PolicyController

    path, seeds, density, controlled_share, steps = job
    cfg = _scenario(path, density, controlled_share, steps)
    return universality_report(cfg, PolicyController(path), seeds)


def _map(fn: Callable[[tuple[Any, ...]], dict[str, Any]], jobs: list[tuple[Any, ...]],
         workers: int, tick: Callable[[], None]) -> list[dict[str, Any]]:
    """``fn(job)`` for every job, in job order, in ``workers`` spawn processes (libsumo: one
    sim each; ``1``: this process)."""
    with contextlib.closing(parallel.imap(fn, jobs, workers, ordered=True,
                                          on_done=lambda _k: tick())) as results:
        return [res for _, res in results]


def select_checkpoint(run: str | Path, seeds: list[int], *, density: float = 400.0,
                      controlled_share: float = 0.5, steps: int = 3000, min_steps: int = 200,
                      min_transitions: int = 0, finalists: int | None = None, workers: int = 1,
                      progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Measure the candidates of ``run`` on ``seeds``; copy the best to ``RUN/policy_selected.zip``.

    Two stages. (1) Behaviour — the three correlations and the success rate, one
    simulation per seed — for every candidate with at least ``min_transitions``.
    (2) Universality (two simulations per seed) for the ``finalists`` best of them by
    :func:`score` (``None``: all). The choice is the best score among the finalists that
    are universal (CI > 0) and drive (success >= 0.95), else among all finalists. Stage 2
    cannot change a finalist's correlations (same seeds), so it only screens them.

    Writes ``RUN/selection.json`` (every candidate's measurements, the scores and the
    choice; a measure that could not be taken, NaN in the result, is ``null`` there) and
    returns it. ``workers`` processes evaluate candidates in parallel.

    Raises:
        ValueError: no candidate could be scored (too few trajectories of >= ``min_steps``
            in ``steps``-step simulations); nothing is written.
    """
    import time

    run = Path(run)
    if not seeds:
        raise ValueError("need at least one validation seed")
    if workers < 1:
        raise ValueError(f"workers={workers}; need >= 1")
    if finalists is not None and finalists < 1:
        raise ValueError(f"finalists={finalists}; need >= 1 (or None: every candidate)")
    if min_steps < 0:
        raise ValueError(f"min_steps={min_steps}; need >= 0")
    every = candidates(run)
    cands = [(n, p) for n, p in every if n >= min_transitions]
    if not cands:
        raise ModelError(f"no checkpoint of '{run}' has >= {min_transitions} transitions "
                         f"(the latest has {every[-1][0]})")
    t0 = time.perf_counter()
    args = (list(seeds), float(density), float(controlled_share), int(steps))
    k_final = len(cands) if finalists is None else min(finalists, len(cands))
    total = len(cands) + k_final
    done = [0]

    def tick() -> None:
        done[0] += 1
        if progress:
            progress(done[0], total)

    beh = _map(_behaviour_one, [(str(p), *args, int(min_steps)) for _, p in cands], workers, tick)
    rows = []
    for (n, p), rep in zip(cands, beh):
        rows.append({"transitions": n, "path": str(p), "score": score(rep), "finalist": False,
                     "universality_mean_gain": None, "universality_ci95": None,
                     **{k: rep[k] for k in ("rho_c1_speed", "rho_c2_time_gap", "rho_c2_time_gap_all",
                                            "rho_c3_accel_std", "success_rate_controlled",
                                            "trajectories")}})
    if not any(math.isfinite(r["score"]) for r in rows):  # nothing to choose from: choose nothing
        found = ", ".join(f"{r['transitions']}: {r['trajectories']}" for r in rows)
        raise ValueError(f"no checkpoint could be scored: the correlations need trajectories of "
                         f">= {min_steps} steps and the {steps}-step simulations on seeds "
                         f"{list(seeds)} gave too few (by transitions: {found}); raise --steps, "
                         "lower --min-steps or add --seeds")
    top = sorted(rows, key=_rank, reverse=True)[:k_final]
    uni = _map(_universality_one, [(r["path"], *args) for r in top], workers, tick)
    for r, u in zip(top, uni):
        r.update(finalist=True, universality_mean_gain=u["universality_mean_gain"],
                 universality_ci95=u["universality_ci95"], universality_pairs=u["universality_pairs"])
    for r in rows:
        r["eligible"] = _eligible(r)
    pool_rows = [r for r in top if r["eligible"]] or top
    best = max(pool_rows, key=_rank)
    with atomic_path(run / "policy_selected.zip", suffix=".zip") as tmp:
        shutil.copyfile(best["path"], tmp)
    result = {"seeds": [int(s) for s in seeds], "density": float(density),
              "controlled_share": float(controlled_share), "steps": int(steps), "min_steps": int(min_steps),
              "min_transitions": int(min_transitions), "finalists": k_final,
              "rule": f"max min(rho1-0.5, rho2-0.3, -0.3-rho3) among the {k_final} best by that score "
                      "that are universal (CI>0) and drive (success>=0.95), else among those "
                      f"{k_final}; candidates with >= {min_transitions} transitions",
              "candidates": rows, "chosen": best["transitions"], "chosen_path": best["path"],
              "wall_time_s": time.perf_counter() - t0, "workers": int(workers)}
    write_json(run / "selection.json", json_safe(result))  # strict JSON: NaN as null
    return result
