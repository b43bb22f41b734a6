"""The IIN (paper Section 3) behind the estimator interface: LSTM and feed-forward.

The estimate of a window is the running average of the network's per-step outputs over
its valid steps (paper Algorithm 3), or its output at the last valid step for a net with
``readout="last"``: exactly :func:`charsim.iin.infer.window_estimates`.
Online, the LSTM carries its (h, c) state between :meth:`IINEstimator.step` calls (windows
without a pair at a step keep their state), so the cost per step is one cell update for
the whole batch, independent of how long the vehicles have been observed.

A net trained with decision flags (``spec.decision_repeat > 0``, the shipped LSTM) takes
them as an input; without ``decision`` it uses its own cadence, as the online service
(:mod:`charsim.service.inference`) does: a decision at steps 0, repeat, 2·repeat, ... of
each window (online: steps since :meth:`~IINEstimator.reset`) and at each window's first
valid step. A net trained without flags ignores ``decision``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from charsim.errors import ConfigError
from charsim.estimators.base import Estimator, check_int, register_estimator
from charsim.iin.data import checked_pairs
from charsim.iin.infer import window_estimates
from charsim.iin.kernel import StepKernel
from charsim.iin.model import IINNet, load_iin, shipped_iin_path

ARCHS = ("lstm", "ff")


def cadence_decisions(mask: np.ndarray, repeat: int) -> np.ndarray:
    """Default decision flags (B, L) of windows with ``mask`` (B, L): steps 0, repeat,
    2·repeat, ... and each window's first valid step (``repeat`` >= 1)."""
    b, ln = mask.shape
    dec = np.zeros((b, ln), dtype=bool)
    dec[:, ::max(int(repeat), 1)] = True
    dec[np.arange(b), np.argmax(mask, axis=1)] = True
    return dec


@register_estimator("iin")
class IINEstimator(Estimator):
    """A trained IIN as an estimator (paper "Proposed (LSTM)" / "Proposed (Feedforward)").

    Args:
        model: an :class:`IINNet`, a model directory or ``iin.pt``; ``None`` = the shipped
            IIN of ``arch``.
        arch: which shipped IIN when ``model`` is ``None`` (``lstm`` or ``ff``).
        chunk: windows per forward pass (bounds memory) [windows], >= 1.

    Raises:
        ConfigError: an unknown ``arch``, a ``chunk`` that is not an integer >= 1, or a
            ``model`` of another type.
        ModelError: the model file is missing or unusable.
    """

    name = "iin"
    online = True

    def __init__(self, model: IINNet | str | Path | None = None, arch: str = "lstm",
                 chunk: int = 256) -> None:
        if not isinstance(arch, str) or arch not in ARCHS:
            raise ConfigError(f"iin arch={arch!r} is unknown; valid: {' | '.join(ARCHS)}")
        self.chunk = check_int("chunk", chunk, 1)
        if isinstance(model, IINNet):
            self.net = model.eval()
        elif model is None or isinstance(model, str | Path):
            self.net = load_iin(model if model is not None else shipped_iin_path(arch))  # type: ignore[arg-type]
        else:
            raise ConfigError(f"iin model={model!r}; need an IINNet, a model directory or iin.pt "
                              "path, or None (the shipped IIN of arch)")
        self.space = self.net.spec.space()
        self.in_dim = self.net.spec.in_dim
        self.lstm = self.net.rnn is not None
        self.label = "Proposed (LSTM)" if self.lstm else "Proposed (Feedforward)"
        self.complexity = "O(l d^2)" if self.lstm else "O(d^2)"
        self._state: Any = None
        self._kernel: StepKernel | None = None
        self._sums: np.ndarray | None = None
        self._counts: np.ndarray | None = None
        self._uses_decisions = self.net.spec.uses_decisions
        self._repeat = max(int(self.net.spec.decision_repeat), 1)
        self._t = 0  # steps since reset
        self._seen: np.ndarray | None = None  # (B,): windows that had a valid step
        self._readout_last = self.net.spec.readout == "last"
        self._n = self.net.n

    def _estimate(self, x: np.ndarray, mask: np.ndarray,
                  decision: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        if self._uses_decisions and decision is None:
            decision = cadence_decisions(mask, self._repeat)
        mu, sigma = window_estimates(self.net, x, mask, chunk=self.chunk, decision=decision)
        return mu, sigma, {}

    # ---- online ---------------------------------------------------------------------------

    def _reset(self, batch: int) -> None:
        self._state = None
        self._t = 0
        self._seen = np.zeros(int(batch), dtype=bool)
        self._kernel = StepKernel(self.net)  # a fresh weight snapshot per run of steps
        self._sums = np.zeros((int(batch), 2 * self.net.n))
        self._counts = np.zeros((int(batch), 1))

    def _step(self, xt: np.ndarray, valid: np.ndarray | None,
              decision: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        # the network's step in NumPy (StepKernel) and the running sums in NumPy: at B = 1
        # a NumPy op costs ~1 us, a torch op ~5 us
        sums, counts, seen = self._sums, self._counts, self._seen
        assert sums is not None and counts is not None and seen is not None  # reset() ran
        b = len(sums)
        xt = checked_pairs(xt, "IIN step")  # finite (checked); beyond PAIR_LIMIT clipped, as offline
        dec = None
        if self._uses_decisions:
            # the net's own cadence unless given: every repeat-th step and a first valid step
            dec = decision if decision is not None else (~seen if self._t % self._repeat
                                                         else np.ones(b, dtype=bool))
        if valid is None:
            seen[:] = True
        else:
            seen |= valid
        self._t += 1
        kernel = self._kernel
        if kernel is None:
            kernel = self._kernel = StepKernel(self.net)
        vals, state = kernel(xt, self._state, dec)
        if self.lstm and valid is None:  # every window has a pair: the new state is the state
            self._state = state
        elif self.lstm:  # windows without a pair keep their state
            assert state is not None
            v = valid[None, :, None]
            old = self._state if self._state is not None else kernel.zeros(b)
            kept = [np.where(v, state[0], old[0]), np.where(v, state[1], old[1])]
            if len(state) > 2:  # the held policy actions (B, K·A)
                kept.append(np.where(v[0], state[2], old[2]))
            self._state = tuple(kept)
        if self._readout_last:  # the latest output of each window with a pair
            if valid is None:
                sums[:] = vals
            else:
                sums[valid] = vals[valid]
            avg = sums.copy()
        else:
            if valid is None:
                sums += vals
                counts += 1.0
            else:
                vm = valid.astype(np.float64)[:, None]
                sums += vals * vm
                counts += vm
            avg = sums / np.maximum(counts, 1.0)
        n = self._n
        return avg[:, :n], avg[:, n:]
