"""Pick the checkpoint of a policy run that best carries the character (validation seeds).

SAC's behaviour drifts between checkpoints: in our runs the correlations of character and
behaviour rose and fell by 0.1 between snapshots 200k transitions apart, while the
returns kept rising. So the shipped policy is chosen the way any model is: every
snapshot ``RUN/checkpoints/step_*.zip`` (and the final ``RUN/policy.zip``) is measured by
:func:`~charsim.policy.evaluate.evaluate_policy` on *validation* seeds, and the best one
is copied to ``RUN/policy_selected.zip``. The model card then measures that one again on
separate held-out seeds, so the selection cannot flatter the reported numbers.

Score of a candidate: the smallest margin to the three correlation bars,
``min(rho_1 - 0.5, rho_2 - 0.3, -0.3 - rho_3)``, among the candidates that also are
universal (bootstrap CI above 0) and drive (success >= 0.95); if none of them does, the
best score among all.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from charsim.errors import ModelError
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


def _eligible(rep: dict[str, Any]) -> bool:
    return bool(rep["bar"]["universal_ci_above_0"] and rep["bar"]["success>=0.95"])


def _evaluate_one(path: str, seeds: list[int], density: float, controlled_share: float, steps: int,
                  min_steps: int) -> dict[str, Any]:
    from charsim.config import override
    from charsim.policy.controller import PolicyController
    from charsim.policy.evaluate import evaluate_policy
    from charsim.policy.train import training_scenario_of

    cfg = override(training_scenario_of(path), **{
        "demand.density": density, "demand.controlled_share": controlled_share, "sim.steps": steps,
        "control.controller": "policy", "control.model": path})
    return evaluate_policy(cfg, PolicyController(path), seeds, min_steps=min_steps)


def select_checkpoint(run: str | Path, seeds: list[int], *, density: float = 400.0,
                      controlled_share: float = 0.5, steps: int = 3000, min_steps: int = 200,
                      workers: int = 1, progress: Callable[[int, int], None] | None = None
                      ) -> dict[str, Any]:
    """Evaluate every candidate of ``run`` on ``seeds``; copy the best to ``RUN/policy_selected.zip``.

    Writes ``RUN/selection.json`` (every candidate's measurements, the scores and the
    choice) and returns it. ``workers`` processes evaluate candidates in parallel
    (libsumo allows one simulation per process).
    """
    import time

    run = Path(run)
    if not seeds:
        raise ValueError("need at least one validation seed")
    if workers < 1:
        raise ValueError(f"workers={workers}; need >= 1")
    cands = candidates(run)
    t0 = time.perf_counter()
    reports: dict[int, dict[str, Any]] = {}
    args = (list(seeds), float(density), float(controlled_share), int(steps), int(min_steps))
    if workers == 1:
        for k, (n, p) in enumerate(cands):
            reports[n] = _evaluate_one(str(p), *args)
            if progress:
                progress(k + 1, len(cands))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            futs = {pool.submit(_evaluate_one, str(p), *args): n for n, p in cands}
            for k, f in enumerate(futs):
                reports[futs[f]] = f.result()
                if progress:
                    progress(k + 1, len(cands))
    rows = []
    for n, p in cands:
        rep = reports[n]
        rows.append({"transitions": n, "path": str(p), "score": score(rep), "eligible": _eligible(rep),
                     **{k: rep[k] for k in ("rho_c1_speed", "rho_c2_time_gap", "rho_c3_accel_std",
                                            "universality_mean_gain", "universality_ci95",
                                            "success_rate_controlled", "trajectories")}})
    pool_rows = [r for r in rows if r["eligible"]] or rows
    best = max(pool_rows, key=lambda r: (r["score"], r["transitions"]))
    with atomic_path(run / "policy_selected.zip", suffix=".zip") as tmp:
        shutil.copyfile(best["path"], tmp)
    result = {"seeds": [int(s) for s in seeds], "density": float(density),
              "controlled_share": float(controlled_share), "steps": int(steps), "min_steps": int(min_steps),
              "rule": "max min(rho1-0.5, rho2-0.3, -0.3-rho3) among universal (CI>0) and driving "
                      "(success>=0.95) candidates, else among all",
              "candidates": rows, "chosen": best["transitions"], "chosen_path": best["path"],
              "wall_time_s": time.perf_counter() - t0, "workers": int(workers)}
    write_json(run / "selection.json", result)
    return result
