"""Inference as a service: the shipped IINs on (o, a) pairs sent by a client.

:func:`infer_trajectories` is ``charsim infer`` on a request's trajectories (the same
:func:`~charsim.iin.infer.infer_sequences`, so the numbers are the same);
:class:`StreamInference` keeps one online IIN state per vehicle id for a WebSocket
connection (:class:`~charsim.iin.online.OnlineIIN`). Torch and the IIN live here; SUMO
does not.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from charsim import spaces

_NETS: dict[str, Any] = {}
_LOCK = threading.Lock()
NON_FINITE = "NaN, infinite or beyond float32's range (|x| <= 3.4e38) value"


def net_for(name: str) -> Any:
    """The shipped IIN ``lstm`` or ``ff`` (loaded once per process)."""
    from charsim.iin.model import check_compatible, load_iin, shipped_iin_path

    with _LOCK:
        net = _NETS.get(name)
        if net is None:
            net = load_iin(shipped_iin_path(name))  # type: ignore[arg-type]
            check_compatible(net, spaces.OBS_DIM, spaces.ACTION_DIM, source="the service")
            _NETS[name] = net
    return net


def infer_trajectories(model: str, trajectories: list[dict[str, Any]],
                       every_step: bool = False) -> list[dict[str, Any]]:
    """Estimates of each trajectory after its last pair (and after every pair).

    Args:
        trajectories: ``{"id", "pairs": (L, OBS_DIM + ACTION_DIM), "steps": (L,) | None}``.

    Raises:
        ValueError: a pair of the wrong width or a non-finite value (the message names the
            trajectory and row).
    """
    d = spaces.OBS_DIM + spaces.ACTION_DIM
    xs, steps, lengths = [], [], []
    for k, tr in enumerate(trajectories):
        rows = tr["pairs"]
        bad = next((i for i, r in enumerate(rows) if len(r) != d), None)
        if bad is not None:
            raise ValueError(f"trajectories.{k}.pairs.{bad}: {len(rows[bad])} values; need {d} "
                             f"({spaces.OBS_DIM} observation, {spaces.ACTION_DIM} action)")
        x = np.asarray(rows, dtype=np.float32)
        if not np.isfinite(x).all():
            i = int(np.flatnonzero(~np.isfinite(x).all(axis=1))[0])
            raise ValueError(f"trajectories.{k}.pairs.{i}: {NON_FINITE}")
        st = tr.get("steps")
        if st is not None and len(st) != len(rows):
            raise ValueError(f"trajectories.{k}.steps: {len(st)} steps for {len(rows)} pairs")
        xs.append(x)
        steps.append(np.asarray(st if st is not None else np.arange(len(rows)), dtype=np.int64))
        lengths.append(len(rows))
    # after the checks: bad input is answered without loading torch
    from charsim.iin.data import TrajectorySet
    from charsim.iin.infer import infer_sequences

    net = net_for(model)
    n = len(trajectories)
    lens = np.asarray(lengths, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    nan = np.full((n, net.n), np.nan)
    ts = TrajectorySet(np.concatenate(xs), starts, lens, nan, nan, np.arange(n), spaces.OBS_DIM,
                       spaces.ACTION_DIM, np.concatenate(steps),
                       np.asarray([t["id"] for t in trajectories], dtype=object))
    mu, sg = infer_sequences(net, ts)
    out = []
    for k, tr in enumerate(trajectories):
        last = starts[k] + lens[k] - 1
        row: dict[str, Any] = {"id": tr["id"], "c_mu_hat": mu[last].tolist(),
                               "c_sigma_hat": sg[last].tolist(), "steps": int(lens[k])}
        if every_step:
            sl = slice(starts[k], starts[k] + lens[k])
            row["per_step"] = np.concatenate([mu[sl], sg[sl]], axis=1).tolist()
        out.append(row)
    return out


class StreamInference:
    """One online IIN state per vehicle id, for one ``/v1/infer/stream`` connection."""

    def __init__(self, model: str = "lstm", precision: str = "float32") -> None:
        from charsim.iin.online import OnlineIIN

        self.net = net_for(model)
        self.online = OnlineIIN(self.net, precision=precision)
        self.repeat = int(self.net.spec.decision_repeat)
        self.seen: set[str] = set()

    def update(self, step: int, rows: list[Any], done: list[str]) -> list[dict[str, Any]]:
        """Advance the ids of ``rows`` by one pair each; returns their estimates.

        ``rows``: :class:`~charsim.service.models.InferRow` (``id``, ``o``, ``a``,
        ``decision``), as the endpoint validated them.

        Raises:
            ValueError: an id twice in one message, or a non-finite value.
        """
        ids = [r.id for r in rows]
        if len(set(ids)) != len(ids):
            dup = next(v for v in ids if ids.count(v) > 1)
            raise ValueError(f"rows: id {dup!r} appears twice in one step")
        out: list[dict[str, Any]] = []
        if rows:
            x = np.asarray([[*r.o, *r.a] for r in rows], dtype=np.float32)
            if not np.isfinite(x).all():
                i = int(np.flatnonzero(~np.isfinite(x).all(axis=1))[0])
                raise ValueError(f"rows.{i}: {NON_FINITE}")
            dec = None
            if self.net.spec.uses_decisions:
                due = self.repeat > 0 and step % self.repeat == 0
                seen = self.seen
                dec = np.array([r.decision if r.decision is not None
                                else (due or r.id not in seen) for r in rows], dtype=bool)
            mu, sg = self.online.update(ids, x, dec)
            self.seen.update(ids)
            steps = self.online.estimate_arrays(ids)[2].tolist()
            out = [{"id": vid, "c_mu_hat": m, "c_sigma_hat": s_, "steps": k}
                   for vid, m, s_, k in zip(ids, mu.tolist(), sg.tolist(), steps)]
        if done:
            self.online.finish(list(done))
            self.seen.difference_update(done)
        return out
