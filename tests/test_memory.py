"""Per-vehicle state of a long run is released when vehicles leave (issue 24, memory).

A 3000-step run (300 s) at a high arrival rate with continuous arrivals, the shipped policy
and the online IIN: at every check the session's per-vehicle dicts (world records and
agents, returns, vehicles that acted, the IIN's slots, final and last estimates) hold no more
entries than vehicles in the network or waiting to enter it, while far more vehicles
passed; the run directory still lists every vehicle. ``--no-record`` writes the summary only.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from charsim.cli.app import app
from charsim.config import build_config
from charsim.pipeline import build_session

runner = CliRunner()


def _cfg(steps: int, **extra: object):  # noqa: ANN202
    data = {"sim": {"steps": steps, "seed": 3}, "demand": {"density": 900.0},
            "inference": {"enabled": True}}
    for k, v in extra.items():
        sec, key = k.split(".")
        data.setdefault(sec, {})[key] = v
    return build_config(data)


def test_long_run_holds_state_only_for_vehicles_in_the_network(tmp_path: Path) -> None:
    session = build_session(_cfg(3000))
    out = tmp_path / "run"
    peak: dict[str, int] = {}
    with session:
        session.record_to(out, chunk_steps=200)
        for st in session.steps():
            if st.index % 100 == 99:
                here = int(session.world.api.simulation.getMinExpectedNumber())  # in + waiting
                for name, n in session.live_state().items():
                    peak[name] = max(peak.get(name, 0), n)
                    assert n <= here, (st.index, name, n, here)
        inserted = session.world.counts.inserted
        added = session.world._n_inserted  # noqa: SLF001 - every vehicle asked for
        session.save()
    assert set(peak) >= {"world.records", "world.agents", "session.return", "session.acted",
                         "inference.online.slots", "inference.online.final", "inference.last"}
    assert peak["inference.online.final"] == 0
    assert inserted > 3 * peak["world.records"], (inserted, peak)  # many more passed than stayed
    vehicles = pd.read_parquet(out / "vehicles.parquet")
    assert len(vehicles) == added and vehicles["vehicle_id"].is_unique
    order = [int(v.split("_")[1]) for v in vehicles["vehicle_id"] if v.startswith("rl_")]
    assert order == sorted(order)  # insertion order, as before
    assert (vehicles["outcome"] == "arrived").sum() > 100
    ctrl = vehicles[vehicles["controlled"]]
    assert ctrl["c_mu_1"].notna().all() and vehicles.loc[~vehicles["controlled"], "c_mu_1"].isna().all()
    seen = ctrl["steps_observed"].notna()
    assert seen.sum() > 50 and ctrl.loc[seen, "accuracy"].notna().all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["inference"]["vehicles"] > 50
    assert not list(out.glob("*.parts"))


def test_released_run_writes_what_a_run_that_keeps_everything_writes() -> None:
    frames = []
    for release in (True, False):
        session = build_session(_cfg(600))
        session.world.release_finished = release
        with session:
            session.run()
            live = session.hooks["inference"]
            frames.append((session.vehicles_frame(), session.summary(),
                           live.accuracy_frame(session.world), len(session.world.records)))
    (v1, s1, a1, n1), (v2, s2, a2, n2) = frames
    assert n1 < n2  # the released run really dropped the vehicles that left
    pd.testing.assert_frame_equal(v1, v2)
    pd.testing.assert_frame_equal(a1.sort_values("vehicle_id").reset_index(drop=True),
                                  a2.sort_values("vehicle_id").reset_index(drop=True),
                                  check_dtype=False)
    s1.pop("wall_time_s"), s2.pop("wall_time_s")
    assert s1 == s2


@pytest.mark.parametrize("inference", ["--inference", "--no-inference"])
def test_no_record_writes_only_the_summary(tmp_path: Path, inference: str) -> None:
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", "--steps", "300", "--density", "600", inference,
                              "--no-record", "-q", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml", "summary.json"]
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 300 and s["complete"] is True and s["inserted"] > 0
    assert ("inference" in s) == (inference == "--inference")
