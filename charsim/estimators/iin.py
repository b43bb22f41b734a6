"""The IIN (paper Section 3) behind the estimator interface: LSTM and feed-forward.

The estimate of a window is the running average of the network's per-step outputs over
its valid steps (paper Algorithm 3), or its output at the last valid step for a net with
``readout="last"``: exactly :func:`charsim.iin.infer.window_estimates`.
Online, the LSTM carries its (h, c) state between :meth:`IINEstimator.step` calls (windows
without a pair at a step keep their state), so the cost per step is one cell update for
the whole batch, independent of how long the vehicles have been observed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from charsim.estimators.base import Estimator, register_estimator
from charsim.iin.infer import window_estimates
from charsim.iin.kernel import StepKernel
from charsim.iin.model import IINNet, load_iin, shipped_iin_path


@register_estimator("iin")
class IINEstimator(Estimator):
    """A trained IIN as an estimator (paper "Proposed (LSTM)" / "Proposed (Feedforward)").

    Args:
        model: an :class:`IINNet`, a model directory or ``iin.pt``; ``None`` = the shipped
            IIN of ``arch``.
        arch: which shipped IIN when ``model`` is ``None`` (``lstm`` or ``ff``).
        chunk: windows per forward pass (bounds memory) [windows].
    """

    name = "iin"
    online = True

    def __init__(self, model: IINNet | str | Path | None = None, arch: str = "lstm",
                 chunk: int = 256) -> None:
        if isinstance(model, IINNet):
            self.net = model.eval()
        else:
            self.net = load_iin(model if model is not None else shipped_iin_path(arch))  # type: ignore[arg-type]
        self.space = self.net.spec.space()
        self.in_dim = self.net.spec.in_dim
        self.chunk = int(chunk)
        self.lstm = self.net.rnn is not None
        self.label = "Proposed (LSTM)" if self.lstm else "Proposed (Feedforward)"
        self.complexity = "O(l d^2)" if self.lstm else "O(d^2)"
        self._state: Any = None
        self._kernel: StepKernel | None = None
        self._sums: np.ndarray | None = None
        self._counts: np.ndarray | None = None
        self._uses_decisions = self.net.spec.uses_decisions
        self._readout_last = self.net.spec.readout == "last"
        self._n = self.net.n

    def _estimate(self, x: np.ndarray, mask: np.ndarray,
                  decision: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        if self.net.spec.uses_decisions and decision is None:
            raise ValueError(f"{self.name}: this IIN takes decision flags; pass decision (B, L)")
        mu, sigma = window_estimates(self.net, x, mask, chunk=self.chunk, decision=decision)
        return mu, sigma, {}

    # ---- online ---------------------------------------------------------------------------

    def reset(self, batch: int) -> None:
        if batch < 1:
            raise ValueError(f"batch={batch}; need >= 1 windows")
        self._state = None
        self._kernel = StepKernel(self.net)  # a fresh weight snapshot per run of steps
        self._sums = np.zeros((int(batch), 2 * self.net.n))
        self._counts = np.zeros((int(batch), 1))

    def step(self, x_t: Any, valid: Any = None,
             decision: Any = None) -> tuple[np.ndarray, np.ndarray]:
        # the network's step in NumPy (StepKernel) and the running sums in NumPy: at B = 1
        # a NumPy op costs ~1 us, a torch op ~5 us
        sums, counts = self._sums, self._counts
        if sums is None or counts is None:
            raise RuntimeError("call reset(batch) before step()")
        b = len(sums)
        xt = np.asarray(x_t, dtype=np.float32)
        if xt.shape != (b, self.in_dim):
            raise ValueError(f"step input has shape {tuple(xt.shape)}; need (B, D) = {(b, self.in_dim)}")
        dec = None
        if self._uses_decisions:
            if decision is None:
                raise ValueError(f"{self.name}: this IIN takes decision flags; pass decision (B,)")
            dec = np.asarray(decision, dtype=bool).reshape(b)
        kernel = self._kernel
        if kernel is None:
            kernel = self._kernel = StepKernel(self.net)
        vals, state = kernel(xt, self._state, dec)
        if self.lstm and valid is None:  # every window has a pair: the new state is the state
            self._state = state
        elif self.lstm:  # windows without a pair keep their state
            assert state is not None
            v = np.asarray(valid, dtype=bool)[None, :, None]
            old = self._state if self._state is not None else kernel.zeros(b)
            kept = [np.where(v, state[0], old[0]), np.where(v, state[1], old[1])]
            if len(state) > 2:  # the held policy actions (B, K·A)
                kept.append(np.where(v[0], state[2], old[2]))
            self._state = tuple(kept)
        if self._readout_last:  # the latest output of each window with a pair
            if valid is None:
                sums[:] = vals
            else:
                v = np.asarray(valid, dtype=bool)
                sums[v] = vals[v]
            avg = sums.copy()
        else:
            if valid is None:
                sums += vals
                counts += 1.0
            else:
                vm = np.asarray(valid, dtype=np.float64)[:, None]
                sums += vals * vm
                counts += vm
            avg = sums / np.maximum(counts, 1.0)
        n = self._n
        return avg[:, :n], avg[:, n:]
