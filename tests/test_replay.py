"""``charsim export --format interaction`` and ``charsim replay``: recorded tracks in SUMO.

Unit tests of the INTERACTION layout (heading conversions, the checks of a track file,
each bad file one ``error:`` line naming the track and frame, nothing written) and the
round trip: a run, exported, replayed, gives the same estimates (tolerance below).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from charsim import schema
from charsim.cli.app import app
from charsim.errors import ConfigError
from charsim.interaction import angle_from_psi, psi_from_angle, read_tracks
from tests.procs import finish, spawn
from tests.test_cli import invoke, stderr_of
from tests.test_cosim import LOAD_S, error_lines

NET = Path(__file__).resolve().parents[1] / "sumo_nets" / "roundabout.net.xml"

ROUND_TRIP_MEDIAN = 0.10
ROUND_TRIP_MAX = 0.35
"""Per vehicle, max_j |ĉ_mu,j(live) - ĉ_mu,j(replay)| [-] over the SUMO-driven (background)
vehicles whose whole track is in the run (they arrived): median and largest allowed.
Measured (seed 1, 600 steps): median 0.075, largest 0.313 over 7 vehicles; the rest comes
from follower gaps (docs/formats.md, "Round trip")."""

_ = app  # the CLI under test (tests.test_cli.invoke runs it)


def test_heading_conversions() -> None:
    sumo = np.array([0.0, 90.0, 180.0, 270.0, 45.0])  # north, east, south, west, north-east
    psi = psi_from_angle(sumo)
    assert np.allclose(psi, [np.pi / 2, 0.0, -np.pi / 2, np.pi, np.pi / 4])
    assert np.allclose(angle_from_psi(psi), sumo)


def _track_csv(path: Path, rows: list[dict]) -> Path:
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


def _rows(track: int = 1, frames: range = range(1, 6), x0: float = 10.0) -> list[dict]:
    return [{"track_id": track, "frame_id": f, "timestamp_ms": 100 * f, "agent_type": "car",
             "x": x0 + f, "y": 230.2, "vx": 10.0, "vy": 0.0, "psi_rad": 0.0, "length": 4.5,
             "width": 1.8} for f in frames]


@pytest.mark.parametrize("edit, match", [
    (lambda r: [{k: v for k, v in x.items() if k != "psi_rad"} for x in r],
     r"lacks the column\(s\) psi_rad"),
    (lambda r: [r[0], r[2], r[1], *r[3:]], r"track 1 frame 2 comes after frame 3"),
    (lambda r: [*r[:2], *r[3:]], r"track 1 skips from frame 2 to 4"),
    (lambda r: [*r[:2], {**r[2], "timestamp_ms": 350}, *r[3:]],
     r"track 1 frame 3 is 150 ms after frame 2"),
    (lambda r: [*r[:3], {**r[3], "x": "far"}, r[4]], r"track 1 frame 4 .*x='far' is not a finite"),
    (lambda r: [*r[:3], {**r[3], "vx": float("inf")}, r[4]], r"track 1 frame 4 .*: vx=inf is not a finite"),
    (lambda r: [{**r[0], "length": 0.0}, *r[1:]], r"track 1 frame 1: length=0 must be > 0"),
])
def test_bad_track_files_are_refused_naming_track_and_frame(tmp_path: Path, edit, match: str) -> None:  # noqa: ANN001
    path = _track_csv(tmp_path / "t.csv", edit(_rows()))
    with pytest.raises(ConfigError, match=match):
        read_tracks(path)


def test_cli_bad_tracks_one_error_line_nothing_written(tmp_path: Path) -> None:
    path = _track_csv(tmp_path / "t.csv", [*_rows(1), *_rows(2)[:2], *_rows(2)[3:]])
    out = tmp_path / "rep"
    res = invoke("replay", "--tracks", str(path), "--net", str(NET), "--out", str(out))
    assert res.exit_code == 2
    lines = error_lines(stderr_of(res))
    assert len(lines) == 1 and "track 2 skips from frame 2 to 4" in lines[0], stderr_of(res)
    assert not out.exists()


def test_cli_track_off_the_network(tmp_path: Path) -> None:
    rows = _rows(1, x0=10.0) + [{**r, "track_id": 7, "y": 230.2 + (40.0 if r["frame_id"] >= 3 else 0.0)}
                                for r in _rows(1, x0=10.0)]
    path = _track_csv(tmp_path / "t.csv", rows)
    out = tmp_path / "rep"
    res = invoke("replay", "--tracks", str(path), "--net", str(NET), "--out", str(out))
    assert res.exit_code == 2, stderr_of(res)
    lines = error_lines(stderr_of(res))
    assert len(lines) == 1 and "track 7 is off the network at frame 3" in lines[0], stderr_of(res)
    assert not out.exists()


def test_export_refuses_a_directory_without_tracks(tmp_path: Path) -> None:
    (tmp_path / "run").mkdir()
    res = invoke("export", "--format", "interaction", str(tmp_path / "run"))
    assert res.exit_code == 2 and "has no tracks.parquet" in stderr_of(res)
    res = invoke("export", "--format", "csv", str(tmp_path / "run"))
    assert res.exit_code == 2 and "valid: interaction" in stderr_of(res)


def test_round_trip_run_export_replay(tmp_path: Path) -> None:
    """A 60 s run, exported as INTERACTION tracks and replayed: same tracks, same frames,
    and for every background vehicle whose whole track is in the run the same final
    estimate within ROUND_TRIP_TOL."""
    live, csv, rep = tmp_path / "live", tmp_path / "tracks.csv", tmp_path / "rep"
    rc, o, e = finish(spawn(["run", "--steps", "600", "--seed", "1", "--out", str(live), "-q"]),
                      timeout=LOAD_S + 240)
    assert rc == 0, (o, e)
    rc, o, e = finish(spawn(["export", "--format", "interaction", str(live), "--out", str(csv)]),
                      timeout=LOAD_S)
    assert rc == 0, (o, e)
    tracks = pd.read_csv(csv)
    assert list(tracks.columns) == list(schema.INTERACTION_COLUMNS)
    rc, o, e = finish(spawn(["replay", "--tracks", str(csv), "--net", str(NET), "--out", str(rep)]),
                      timeout=LOAD_S + 240)
    assert rc == 0, (o, e)
    for f in ("estimates.parquet", "vehicles.parquet", "summary.json", "estimates.png",
              "tracks.parquet"):
        assert (rep / f).is_file(), f
    live_tr = pd.read_parquet(live / "tracks.parquet").sort_values("step", kind="stable")
    ids = {v: f"track_{i + 1}" for i, v in enumerate(live_tr.drop_duplicates("vehicle_id").vehicle_id)}
    lv = pd.read_parquet(live / "vehicles.parquet").set_index("vehicle_id")
    rv = pd.read_parquet(rep / "vehicles.parquet").set_index("vehicle_id")
    assert set(rv.index) == set(ids.values()) and set(rv.kind) == {"external"}
    # the replay placed every track where it was, at its speed: the same pose at every frame
    # (a track cut off by the run's end takes the shortest route on from where it is, and
    # keepRoute places it on that route: a few of its last frames may sit on another lane)
    rep_tr = pd.read_parquet(rep / "tracks.parquet")
    assert len(rep_tr) == len(live_tr)
    a = live_tr.assign(orig=live_tr.vehicle_id, vehicle_id=live_tr.vehicle_id.map(ids))
    a["seq"] = a.groupby("vehicle_id").cumcount()
    b = rep_tr.sort_values("step", kind="stable")
    b = b.assign(seq=b.groupby("vehicle_id").cumcount())
    m = a.merge(b, on=["vehicle_id", "seq"], suffixes=("_l", "_r"))
    assert len(m) == len(live_tr)
    dist = np.hypot(m.x_l - m.x_r, m.y_l - m.y_r).to_numpy()
    print(f"round trip: {int((dist > 1e-6).sum())} of {len(dist)} rows placed elsewhere")
    assert (dist <= 1e-6).mean() >= 0.999, int((dist > 1e-6).sum())
    done = m.orig.map(lv.outcome).eq("arrived").to_numpy()
    assert done.sum() > 1000 and dist[done].max() <= 1e-6
    assert np.abs(m.speed_l - m.speed_r).to_numpy()[done].max() <= 1e-6
    assert np.allclose(m.length_l, m.length_r) and np.allclose(m.width_l, m.width_r)
    cols = schema.mu_hat_cols()
    diffs = {}
    for vid, tid in ids.items():
        assert lv.loc[vid, "steps_observed"] == rv.loc[tid, "steps_observed"], vid
        diffs[vid] = float(np.abs(lv.loc[vid, cols].to_numpy(float)
                                  - rv.loc[tid, cols].to_numpy(float)).max())
    complete_bg = [v for v in ids if lv.loc[v, "kind"] == "background"
                   and lv.loc[v, "outcome"] == "arrived"]
    assert len(complete_bg) >= 5
    d = np.array([diffs[v] for v in complete_bg])
    print("round trip |dc_mu| of complete background tracks:", json.dumps(
        {v: round(diffs[v], 4) for v in complete_bg}), f"median {np.median(d):.4f} max {d.max():.4f}")
    assert np.median(d) <= ROUND_TRIP_MEDIAN and d.max() <= ROUND_TRIP_MAX, diffs


def test_vehicles_charsim_does_not_drive_read_bumper_to_bumper_gaps() -> None:
    """SUMO's leader gap is net of the ego's minGap and its follower gap net of the
    follower's: a watched (background) vehicle's gaps are the true bumper-to-bumper ones,
    whatever its and its follower's vType (the background types' minGap is 1.5..3 m), so
    replayed tracks (all of one vType) read the same gaps."""
    from charsim import spaces
    from charsim.config import build_config
    from charsim.sim.world import World

    cfg = build_config({"sim": {"steps": 800, "seed": 3}, "demand": {"density": 900.0},
                        "control": {"controller": "sumo"}})
    w = World(cfg, controller_drives=False)
    w.watch("all")
    w.start()
    try:
        checked_lead = checked_follow = 0
        for _ in range(700):
            w.advance(steps=1)
            ob = w.observe_watched()
            veh = w.api.vehicle
            for i, vid in enumerate(ob.ids):
                lead = veh.getLeader(vid, spaces.GAP_RANGE)
                if lead and lead[0] and lead[1] + veh.getMinGap(vid) < spaces.GAP_RANGE:
                    assert ob.raw["gap_leader"][i] == pytest.approx(lead[1] + veh.getMinGap(vid))
                    checked_lead += veh.getMinGap(vid) != 2.5
                fol = veh.getFollower(vid, spaces.GAP_RANGE)
                if fol and fol[0] and fol[1] + veh.getMinGap(fol[0]) < spaces.GAP_RANGE - 1:
                    want = (fol[1] + veh.getMinGap(fol[0])) / spaces.GAP_RANGE
                    assert ob.obs[i, 10] == pytest.approx(want, abs=1e-5)
                    checked_follow += veh.getMinGap(fol[0]) != 2.5
        assert checked_lead > 50 and checked_follow > 10, (checked_lead, checked_follow)
    finally:
        w.close()
