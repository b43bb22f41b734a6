"""Online inference: one batched LSTM step per simulation step for every observed vehicle.

Each vehicle owns a slot in preallocated state arrays (h, c); a step gathers the slots of
the vehicles seen now, runs one LSTM step on the batch (:class:`~charsim.iin.kernel.StepKernel`,
the network's step in NumPy: 4x cheaper than torch's dispatch at one vehicle, no slower at
hundreds), scatters the new state back and
adds the per-step output to the vehicle's running sum (paper Algorithm 3: the estimate is
the running average of per-step outputs; with ``window`` only the last ``window`` outputs
count), or, for a net with ``readout="last"``, keeps the latest output as the estimate.
The cost per step is constant in trajectory length and linear in vehicles; the hidden
state is carried, never recomputed from the trajectory.

A vehicle seen for the first time gets a fresh (zero) state; :meth:`OnlineIIN.finish`
keeps a leaving vehicle's final estimate and frees its slot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from charsim.iin.data import checked_pairs
from charsim.iin.kernel import StepKernel
from charsim.iin.model import IINNet


@dataclass(frozen=True)
class Estimate:
    """A vehicle's current character estimate.

    Attributes:
        mu: ĉ_mu, shape (N,) [-]; sigma: ĉ_sigma, shape (N,) [-].
        steps: pairs it is based on [steps].
    """

    mu: np.ndarray
    sigma: np.ndarray
    steps: int


class OnlineIIN:
    """Per-vehicle running character estimates from a stream of (õ, ã) pairs.

    Args:
        net: a trained :class:`IINNet` (lstm or ff); its weights are snapshotted here.
        window: average only the last ``window`` per-step outputs [steps]; ``None`` = all
            (a ``readout="last"`` net takes ``None`` only).
        capacity: initial number of vehicle slots (grows by doubling).
        precision: the step's matrix products, ``float32`` or ``bfloat16`` (see
            :class:`~charsim.iin.kernel.StepKernel`).
    """

    def __init__(self, net: IINNet, window: int | None = None, capacity: int = 64,
                 precision: str = "float32") -> None:
        if window is not None and window < 1:
            raise ValueError(f"online IIN window={window}; need >= 1 steps or None")
        self.last = net.spec.readout == "last"
        if self.last and window is not None:
            raise ValueError(f"online IIN window={window} averages the last per-step outputs, but "
                             "this IIN reads its estimate from the latest output (readout 'last'); "
                             "need window None")
        self.net = net.eval()
        self.n = net.n
        self.window = window
        self.lstm = net.rnn is not None
        self.kernel = StepKernel(self.net, precision)
        self._slot: dict[str, int] = {}
        self._free: list[int] = []
        self._cap = 0
        self.final: dict[str, Estimate] = {}
        self._last_ids: list[str] | None = None
        self._last_slots = np.empty(0, dtype=np.int64)
        self._grow(max(int(capacity), 1))

    # ------------------------------------------------------------------ storage
    def _grow(self, cap: int) -> None:
        old = self._cap
        k = 2 * self.n
        layers = self.net.spec.layers if self.lstm else 1
        hid = self.net.spec.hidden
        h = np.zeros((layers, cap, hid), dtype=np.float32)
        c = np.zeros((layers, cap, hid), dtype=np.float32)
        s = np.zeros((cap, k))
        cnt = np.zeros(cap, dtype=np.int64)
        buf = np.zeros((cap, self.window, k)) if self.window else None
        npol = self.net.spec.n_policy_inputs
        p = np.full((cap, npol), np.nan, dtype=np.float32) if npol else None
        if old:
            h[:, :old] = self.h
            c[:, :old] = self.c
            if p is not None:
                p[:old] = self.p
            s[:old] = self.sums
            cnt[:old] = self.counts
            if buf is not None:
                buf[:old] = self.buf
        self.h, self.c, self.sums, self.counts, self.buf, self.p = h, c, s, cnt, buf, p
        self._free.extend(range(cap - 1, old - 1, -1))
        self._cap = cap

    def _slots(self, ids: list[str]) -> np.ndarray:
        # the same vehicles as the step before, in the same order (the common case between
        # arrivals and departures): their slots are unchanged
        if self._last_ids is not None and ids == self._last_ids:
            return self._last_slots
        out = self._lookup(ids)
        self._last_ids, self._last_slots = list(ids), out
        return out

    def _lookup(self, ids: list[str]) -> np.ndarray:
        if len(set(ids)) != len(ids):
            raise ValueError("online IIN update got the same vehicle id twice in one step")
        slot = self._slot
        out = np.empty(len(ids), dtype=np.int64)
        for i, vid in enumerate(ids):
            s = slot.get(vid)
            if s is None:
                if not self._free:
                    self._grow(2 * self._cap)
                s = self._free.pop()
                slot[vid] = s
                self.h[:, s] = 0.0
                self.c[:, s] = 0.0
                if self.p is not None:
                    self.p[s] = np.nan  # no policy action held yet
                self.sums[s] = 0.0
                self.counts[s] = 0
                self.final.pop(vid, None)
            out[i] = s
        return out

    # ------------------------------------------------------------------ stepping
    @property
    def active(self) -> list[str]:
        """Vehicles with a live state."""
        return list(self._slot)

    def update(self, ids: list[str], pairs: np.ndarray,
               decision: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Advance the vehicles ``ids`` by one step with their pairs (n, obs_dim + act_dim)
        (and, for a net that takes them, their decision flags (n,)).

        Returns:
            (ĉ_mu, ĉ_sigma), each (n, N): the running averages after this step.

        Raises:
            ValueError: wrong shape, or a NaN/inf in ``pairs`` (named by row and column;
                no state changes). Finite values beyond ``charsim.iin.data.PAIR_LIMIT``
                are clipped to it.
        """
        ids = ids if isinstance(ids, list) else list(ids)
        n = len(ids)
        if n == 0:
            return np.zeros((0, self.n)), np.zeros((0, self.n))
        if np.shape(pairs) != (n, self.net.spec.in_dim):
            raise ValueError(f"online IIN update got pairs of shape {np.shape(pairs)}; need "
                             f"({n}, {self.net.spec.in_dim})")
        pairs = checked_pairs(pairs, "online IIN update")  # NaN/inf refused, absurd values clipped
        dec = None
        if self.net.spec.uses_decisions:
            if decision is None or np.shape(decision) != (n,):
                raise ValueError(f"this IIN takes decision flags; need decision of shape ({n},)")
            dec = np.asarray(decision, dtype=bool)
        slots = self._slots(ids)
        if self.lstm and self.p is not None:
            out, (h2, c2, p2) = self.kernel(pairs, (self.h[:, slots], self.c[:, slots], self.p[slots]), dec)
            self.h[:, slots] = h2
            self.c[:, slots] = c2
            self.p[slots] = p2
        elif self.lstm:
            out, (h2, c2) = self.kernel(pairs, (self.h[:, slots], self.c[:, slots]), dec)
            self.h[:, slots] = h2
            self.c[:, slots] = c2
        else:
            out, _ = self.kernel(pairs, None, dec)
        if self.last:  # the estimate is the latest output: keep it as a "sum" of one
            self.sums[slots] = out
            self.counts[slots] += 1
            avg = out
        elif self.window is None:
            self.sums[slots] += out
            self.counts[slots] += 1
            avg = self.sums[slots] / self.counts[slots][:, None]
        else:
            w = self.window
            pos = self.counts[slots] % w
            full = self.counts[slots] >= w
            self.sums[slots] += out - np.where(full[:, None], self.buf[slots, pos], 0.0)
            self.buf[slots, pos] = out
            self.counts[slots] += 1
            avg = self.sums[slots] / np.minimum(self.counts[slots], w)[:, None]
        return avg[:, : self.n], avg[:, self.n:]

    def estimate(self, vid: str) -> Estimate | None:
        """Current (or final, once it left) estimate of ``vid``; ``None`` if never seen."""
        s = self._slot.get(vid)
        if s is None:
            return self.final.get(vid)
        cnt = int(self.counts[s])
        if cnt == 0:
            return None
        d = 1 if self.last else min(cnt, self.window) if self.window else cnt
        avg = self.sums[s] / d
        return Estimate(avg[: self.n].copy(), avg[self.n:].copy(), cnt)

    def estimate_arrays(self, ids: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The estimates of ``ids`` at once, as arrays: ``mu``, ``sigma`` (n, N) and
        ``steps`` (n,) — the same numbers as :meth:`estimate`, a row of NaN (and 0 steps)
        where :meth:`estimate` gives ``None``. One gather for a live view's every frame."""
        m = len(ids)
        out = np.full((m, 2 * self.n), np.nan)
        steps = np.zeros(m, dtype=np.int64)
        slot = self._slot
        rows: list[int] = []
        where: list[int] = []
        for i, vid in enumerate(ids):
            s = slot.get(vid)
            if s is not None:
                rows.append(s)
                where.append(i)
            else:
                est = self.final.get(vid)
                if est is not None:
                    out[i, : self.n] = est.mu
                    out[i, self.n:] = est.sigma
                    steps[i] = est.steps
        if rows:
            r = np.asarray(rows, dtype=np.int64)
            w = np.asarray(where, dtype=np.int64)
            cnt = self.counts[r]
            if self.last:
                d = np.ones(len(r))
            elif self.window:
                d = np.minimum(cnt, self.window).astype(float)
            else:
                d = cnt.astype(float)
            seen = cnt > 0
            out[w[seen]] = self.sums[r[seen]] / d[seen, None]
            steps[w[seen]] = cnt[seen]
        return out[:, : self.n], out[:, self.n:], steps

    def finish(self, ids: list[str], keep: bool = True) -> dict[str, Estimate]:
        """Vehicles that left: free their slots; returns their final estimates (kept in
        :attr:`final` too unless ``keep=False``, which holds nothing for them)."""
        out: dict[str, Estimate] = {}
        for vid in ids:
            s = self._slot.get(vid)
            if s is None:
                continue
            est = self.estimate(vid)
            if est is not None:
                out[vid] = est
                if keep:
                    self.final[vid] = est
            del self._slot[vid]
            self._free.append(s)
            self._last_ids = None  # a freed slot may go to another vehicle
        return out

    def estimates(self) -> dict[str, Estimate]:
        """Every vehicle's estimate: final ones and those still driving."""
        out = dict(self.final)
        for vid in self._slot:
            e = self.estimate(vid)
            if e is not None:
                out[vid] = e
        return out
