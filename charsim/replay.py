"""Replay recorded trajectories in SUMO and infer each track's character.

Every frame (0.1 s) each track of an INTERACTION CSV file (:mod:`charsim.interaction`) is
placed in SUMO with ``vehicle.moveToXY`` on its route (``keepRoute=1``: mapped onto the
closest position on the route's lanes), the world builds the observations of every vehicle
exactly as in a run, the actions are what each track did (its realised acceleration and
lane change, :meth:`World.watch <charsim.sim.world.World.watch>`), and the online IIN
infers each track's character: a run directory with estimates.parquet, vehicles.parquet,
tracks.parquet, summary.json and estimates.png.

    df = read_tracks("tracks.csv")
    replay(df, "sumo_nets/roundabout.net.xml", "runs/replay")

A track's route is the network's entry -> exit route (:func:`charsim.network.inspect_net`)
closest to all of its points; every point must lie within :data:`MATCH_M` of a lane.
Everything is checked before SUMO starts, and the run directory appears only once complete.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from charsim.errors import ConfigError
from charsim.interaction import angle_from_psi, front_of

log = logging.getLogger(__name__)

MATCH_M = 5.0
"""[m] a track's front bumper farther than this from every lane is off the network."""
ROUTE_FIT_M = 12.0
"""[m] a track's point farther than this from every edge of its best route fits no route."""
FRAME_S = 0.1
"""[s] between frames."""
REPLAY_TYPE = "charsim_replay"
"""vType of replayed tracks (charsim_rl's, with room for any recorded speed at insertion)."""


@dataclass(frozen=True)
class TrackPlan:
    """Where each track goes: its route (index into the network's routes) and its frames."""

    route: dict[int, int]  # track_id -> route index
    first: int  # first frame_id
    last: int  # last frame_id


def _lane_segments(net: object) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
    """Every lane's shape as segments: start points (S, 2), end points (S, 2), the edge ids
    and, per segment, the index of its edge in that list."""
    starts, ends, owner = [], [], []
    edges: list[str] = []
    index: dict[str, int] = {}
    for edge in net.getEdges(withInternal=True):  # type: ignore[attr-defined]
        eid = edge.getID()
        k = index.setdefault(eid, len(edges))
        if k == len(edges):
            edges.append(eid)
        for lane in edge.getLanes():
            shape = lane.getShape()
            for a, b in zip(shape, shape[1:]):
                starts.append(a[:2])
                ends.append(b[:2])
                owner.append(k)
    return (np.array(starts, dtype=float), np.array(ends, dtype=float), edges,
            np.array(owner, dtype=np.int64))


def _edge_distances(px: np.ndarray, py: np.ndarray, seg: tuple) -> np.ndarray:
    """(P, E) distance [m] of each point to each edge's lanes (centre lines)."""
    a, b, edges, owner = seg
    p = np.stack([px, py], axis=1)[:, None, :]  # (P, 1, 2)
    ab = (b - a)[None, :, :]
    ap = p - a[None, :, :]
    den = np.maximum((ab ** 2).sum(-1), 1e-12)
    t = np.clip((ap * ab).sum(-1) / den, 0.0, 1.0)
    d = np.linalg.norm(ap - t[..., None] * ab, axis=-1)  # (P, S)
    out = np.full((len(px), len(edges)), np.inf)
    np.minimum.at(out.T, owner, d.T)
    return out


def plan_tracks(tracks: pd.DataFrame, net_path: str | Path) -> TrackPlan:
    """Choose each track's route and check that it stays on the network.

    Raises:
        ConfigError: a track is off the network at a frame (no lane within
            :data:`MATCH_M`), or no entry -> exit route of the network covers its points.
        NetworkError: the network cannot be read or has no routes.
    """
    from charsim.network import inspect_net, load_net

    info = inspect_net(net_path)
    net = load_net(net_path, with_internal=True)
    seg = _lane_segments(net)
    edges = seg[2]
    col = {e: j for j, e in enumerate(edges)}
    members = [np.array([col[e] for e in r.edges if e in col], dtype=np.int64) for r in info.routes]
    psi = tracks["psi_rad"].to_numpy(dtype=float)
    fx, fy = front_of(tracks["x"].to_numpy(dtype=float), tracks["y"].to_numpy(dtype=float), psi,
                      tracks["length"].to_numpy(dtype=float))
    route: dict[int, int] = {}
    tid_all = tracks["track_id"].to_numpy()
    frames = tracks["frame_id"].to_numpy()
    for tid in pd.unique(tid_all):
        rows = np.flatnonzero(tid_all == tid)
        d = _edge_distances(fx[rows], fy[rows], seg)
        near = d.min(axis=1)
        off = near > MATCH_M
        if off.any():
            i = rows[int(np.flatnonzero(off)[0])]
            raise ConfigError(f"track {tid} is off the network at frame {frames[i]}: its front "
                              f"({fx[i]:.1f}, {fy[i]:.1f}) is {near[off][0]:.1f} m from the "
                              f"nearest lane of '{Path(net_path).name}' (at most {MATCH_M:g} m); "
                              "is it the network the tracks were recorded on?")
        fit = np.stack([d[:, m].min(axis=1) if len(m) else np.full(len(rows), np.inf)
                        for m in members], axis=1)  # (P, routes)
        score = fit.sum(axis=0)
        # a track cut off before its exit fits every route on from where it ends: its exit is
        # unknown, and it takes the shortest of those routes
        tied = np.flatnonzero(score <= score.min() + 1e-6 * len(rows) + 1e-9)
        k = int(min(tied, key=lambda i: info.routes[i].length_m))
        worst = fit[:, k] > ROUTE_FIT_M
        if worst.any():
            j = int(np.flatnonzero(worst)[0])
            i = rows[j]
            raise ConfigError(f"track {tid} at frame {frames[i]} (on edge "
                              f"'{edges[int(np.argmin(d[j]))]}') follows no entry -> exit route of "
                              f"'{Path(net_path).name}' that also covers its other points")
        route[int(tid)] = k
    return TrackPlan(route, int(frames.min()), int(frames.max()))


def replay_config(net: str | Path, frames: int, model: str | None = None, seed: int = 0):  # noqa: ANN201
    """The scenario of a replay: no traffic of charsim's own, nothing driven, every vehicle
    observed and inferred (no observer noise), no collisions or teleports of SUMO's."""
    from charsim.config import build_config
    from charsim.sim.backend import TRAINED_STEP_S

    return build_config({
        "name": "replay", "net": str(net),
        "sim": {"backend": "libsumo", "step_length": TRAINED_STEP_S, "steps": int(frames) + 1,
                "seed": int(seed), "collision_action": "none", "time_to_teleport": -1.0},
        "demand": {"density": 0.0, "controlled_share": 0.0},
        "control": {"controller": "sumo"},
        "observer": {"targets": "all", "noise": 0.0},
        "inference": {"enabled": True, "model": model, "publish": False},
    }, source="replay")


def track_vehicle(tid: int) -> str:
    """SUMO id (and ``vehicle_id`` in the run's tables) of track ``tid``."""
    return f"track_{tid}"


def replay(tracks: pd.DataFrame, net: str | Path, out: str | Path, overwrite: bool = False,
           model: str | None = None, plot: bool = True) -> Path:
    """Replay checked tracks (:func:`charsim.interaction.read_tracks`) on ``net`` and write
    the run directory ``out`` (only once complete). Returns ``out``.

    Raises:
        ConfigError: see :func:`plan_tracks`; SUMO refuses to place a track (naming it and
            the frame); ``out`` cannot be written.
    """
    from charsim.io import check_out_dir
    from charsim.pipeline import build_session

    out = Path(out)
    check_out_dir(out, overwrite)
    plan = plan_tracks(tracks, net)
    n_frames = plan.last - plan.first + 1
    session = build_session(replay_config(net, n_frames, model=model))
    psi = tracks["psi_rad"].to_numpy(dtype=float)
    length = tracks["length"].to_numpy(dtype=float)
    fx, fy = front_of(tracks["x"].to_numpy(dtype=float), tracks["y"].to_numpy(dtype=float), psi, length)
    frame = pd.DataFrame({"frame_id": tracks["frame_id"].to_numpy(),
                          "vid": [track_vehicle(t) for t in tracks["track_id"]],
                          "tid": tracks["track_id"].to_numpy(), "x": fx, "y": fy,
                          "angle": angle_from_psi(psi),
                          "speed": np.hypot(tracks["vx"].to_numpy(dtype=float),
                                            tracks["vy"].to_numpy(dtype=float)),
                          "length": length, "width": tracks["width"].to_numpy(dtype=float)})
    # each frame's acceleration [m/s^2], from the recorded speeds (0 at a track's first frame)
    frame["accel"] = frame.groupby("tid", sort=False)["speed"].diff().fillna(0.0) / FRAME_S
    by_frame = {int(f): g for f, g in frame.groupby("frame_id", sort=True)}
    with session:
        session.start()
        w = session.world
        api = w.api
        errors = w._sumo_errors  # noqa: SLF001 - the world's own SUMO exception types
        api.vehicletype.copy("charsim_rl", REPLAY_TYPE)
        api.vehicletype.setSpeedFactor(REPLAY_TYPE, 3.0)  # any recorded speed can depart
        route_ids = list(w.routes)
        present: set[str] = set()
        for k in range(n_frames + 1):
            f = plan.first + k
            g = by_frame.get(f)
            now = set(g["vid"]) if g is not None else set()
            if present - now:
                here = set(api.vehicle.getIDList())
                for vid in present - now:  # its track ended at the last frame
                    if vid in here:  # (SUMO may have ended it at its route's end already)
                        api.vehicle.unsubscribe(vid)  # SUMO would update it after the removal
                        api.vehicle.remove(vid)
                    w.retire(vid)
            if g is not None:
                for r in g.itertuples(index=False):
                    try:
                        if r.vid not in present:
                            api.vehicle.add(r.vid, route_ids[plan.route[int(r.tid)]],
                                            typeID=REPLAY_TYPE, depart="now",
                                            departSpeed=f"{max(r.speed, 0.0):.6f}")
                            api.vehicle.setSpeedMode(r.vid, 0)  # the recorded speed, unbounded
                            api.vehicle.setLength(r.vid, float(r.length))
                            api.vehicle.setWidth(r.vid, float(r.width))
                        api.vehicle.moveToXY(r.vid, "", -1, float(r.x), float(r.y),
                                             float(r.angle), 1, 2.0 * MATCH_M)
                        # the recorded speed, not SUMO's distance / step (a mean over the frame)
                        api.vehicle.setSpeed(r.vid, float(r.speed))
                    except errors as exc:
                        raise ConfigError(f"track {r.tid} at frame {f}: SUMO cannot place it "
                                          f"at ({r.x:.1f}, {r.y:.1f}) on its route: "
                                          f"{str(exc).strip().splitlines()[0]}") from None
            present = now
            session.step()
        session.leave()
    session.save(out, overwrite=overwrite, plot=plot, complete=True)
    return out
