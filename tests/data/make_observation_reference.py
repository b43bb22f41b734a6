"""Writes observations_d800.npz: the observations of a fixed run, the reference that
tests/test_world.py::test_bulk_observations_equal_the_reference compares against.

Generated from the per-vehicle observation loop of main at 5df726c (before subscriptions),
on the development machine of 2026-12-16 (SUMO's floating-point results differ in the
last digits from one CPU to another: the test compares them within a tolerance there, and
bit for bit against the single calls of the same run):

    .venv/bin/python tests/data/make_observation_reference.py [--backend libsumo]
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).parent
STEPS = 300


def reference_run(backend: str = "libsumo", steps: int = STEPS,
                  each_step: Callable[[Any, Any], None] | None = None) -> dict[str, np.ndarray]:
    """The fixed run: density 800, half controlled, IDM on the observation, 300 steps
    (``each_step(world, observation)`` is called after each step's observation)."""
    from charsim.config import build_config
    from charsim.controllers import IdmController
    from charsim.sim.world import World

    cfg = build_config({"sim": {"backend": backend, "steps": 2000, "seed": 3},
                        "demand": {"density": 800, "controlled_share": 0.5},
                        "control": {"controller": "idm", "guard": "full"}})
    ctrl = IdmController(T=1.0, s0=2.5)
    ctrl.reset(3)
    ids: list[str] = []
    step: list[int] = []
    obs: list[np.ndarray] = []
    raw: dict[str, list[np.ndarray]] = {}
    with World(cfg) as w:
        w.run_to(300)
        for k in range(steps):
            ob = w.observe()
            if each_step is not None:
                each_step(w, ob)
            ids += ob.ids
            step += [k] * len(ob)
            obs.append(ob.obs)
            for key, v in ob.raw.items():
                raw.setdefault(key, []).append(np.asarray(v, dtype=float))
            if len(ob):
                w.act(ob.ids, ctrl.act(ob))
            w.advance()
    out = {"ids": np.array(ids), "step": np.array(step), "obs": np.concatenate(obs)}
    out.update({f"raw_{k}": np.concatenate(v) for k, v in raw.items()})
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--backend", default="libsumo")
    args = ap.parse_args()
    np.savez_compressed(HERE / "observations_d800.npz", **reference_run(args.backend))


if __name__ == "__main__":
    main()
