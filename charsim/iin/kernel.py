"""One IIN step in NumPy: the online path's kernel.

:meth:`IINNet.step` is a handful of small torch ops; at the batch sizes the online
observer runs (one to a few hundred vehicles a step) their per-call dispatch dominates.
:class:`StepKernel` snapshots a trained net's weights as float32 arrays, rearranged so
that one step is as few NumPy calls as the arithmetic allows (each costs ~1-3 us at one
vehicle, more than its arithmetic), and runs the same computation:

- the input normalisation, the decision flag's weight, the policy residuals' tiled action
  (ã repeated over the K anchors) and the layer's bias fold into the first layer's
  weights, so the first layer is one matmul of the raw row [x, decision, held actions, 1];
- the LSTM's two gate matrices and biases are stacked into one, its gates reordered to
  (i, f, o, g) with i, f, o pre-scaled by -1 and g by -2, so one ``exp`` and one
  reciprocal over all four gates give the three sigmoids σ(x) = 1 / (1 + e^-x) and
  σ(2x) = (1 + tanh x) / 2, the cell input's tanh in one more affine map (NumPy's float32
  ``exp`` costs about half its ``tanh``); below :data:`EXP_GATES_FROM` rows, where each
  call costs more than its arithmetic, one ``tanh`` of the gates times -1/2 gives the
  sigmoids as (1 + tanh(x / 2)) / 2 and the cell input in fewer calls;
- the head's mean outputs are pre-scaled the same way, so ĉ_mu = low + span σ(y) is one
  ``tanh`` and one affine map.

The same float32 numbers as the torch step to ~1e-6 (the folding reorders a few sums).
It is a snapshot: build a new one after changing the net.

With ``precision="bfloat16"`` the products after the first layer (the LSTM's, the head's,
the frozen policy's hidden layers) run through torch in bfloat16 when they are big enough
to gain (:data:`BF16_MIN_MACS`): oneDNN sums in float32 and rounds the result to bfloat16
(8 significant bits).
The first layer stays float32, because its inputs are raw (a position of 150.3 m would
become 150). The state (h, c) and every elementwise pass stay float32. On a CPU with
native bfloat16 (AVX512-BF16, AMX) the products run about 3x faster, the step about 1.5x
at 100 vehicles; without it, oneDNN emulates them and the step gets slower.
"""

from __future__ import annotations

import math

import numpy as np

from charsim.iin.model import SIGMA_MIN, IINNet

F32 = np.float32
# fold the input mean into the first layer's bias only while |mean / std| stays below
# this (beyond it the folded sum cancels badly in float32: centre explicitly instead)
_FOLD_MEAN_MAX = 64.0


EXP_GATES_FROM = 32
"""Batch size from which the LSTM gates go through ``exp`` (fewer rows: ``tanh``, in fewer
calls; both give the same numbers to float32 rounding)."""


PRECISIONS = ("float32", "bfloat16")
"""The precisions the kernel's matrix products can run in (see :class:`StepKernel`)."""

BF16_MIN_MACS = 2**21
"""``precision="bfloat16"`` runs a product in bfloat16 from this many multiply-adds on
(rows x inner x outer; ~2 M: the shipped LSTM's from 16 vehicles, the policy's hidden
layer from 4 vehicles deciding at its 9 anchors). A smaller one stays float32: torch's
call and the two conversions (~20 us) cost more than bfloat16 saves there."""

BF16_ROWS = 16
"""The bfloat16 products' rows are padded to a multiple of this (see :meth:`StepKernel._mm`)."""


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float64)


def _linear(mod) -> tuple[np.ndarray, np.ndarray]:
    """(W^T (in, out), b (out,)) of an nn.Linear, float64 for folding."""
    return _np(mod.weight).T.copy(), _np(mod.bias).copy()


class StepKernel:
    """:meth:`IINNet.step` for NumPy inputs, from a snapshot of ``net``'s weights.

    ``kernel(x, state, decision)`` with x (B, in_dim) raw pairs, ``state`` an (h, c) tuple
    of (layers, B, hidden) float32 arrays (for a net with policy inputs (h, c, p), p (B,
    K · act_dim) the held policy actions, NaN rows: none held yet) or ``None`` (zeros),
    ``decision`` (B,) flags iff the net takes them; returns (out, state): out (B, 2N) =
    [ĉ_mu, ĉ_sigma] of this step, float32, and the new state (``None`` for the
    feed-forward net). ``precision``: one of :data:`PRECISIONS` (module docstring).
    """

    def __init__(self, net: IINNet, precision: str = "float32") -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"IIN kernel precision={precision!r}; valid: {', '.join(PRECISIONS)}")
        self.precision = precision
        self._bf_in: dict[tuple[int, int], object] = {}
        spec = net.spec
        self.n = n = net.n
        self.in_dim = d = spec.in_dim
        self.uses_decisions = spec.uses_decisions
        self.sigma_derived = net.sigma_derived
        self.obs_dim, self.n_pol = od, npol = spec.obs_dim, spec.n_policy_inputs
        self.k = len(spec.policy_anchors)
        mean = _np(net.x_mean)
        inv_std = 1.0 / _np(net.x_std)
        fold_mean = bool(np.all(np.abs(mean * inv_std) <= _FOLD_MEAN_MAX))
        self.center = None if fold_mean else mean.astype(F32)

        # the layers before the head: [(W, b, kind)], kind "relu" or "lstm"
        layers: list[list] = []
        seq = net.pre if net.rnn is not None else net.enc
        if seq is not None:
            layers += [[*_linear(m), "relu"] for m in seq if hasattr(m, "weight")]
        self.layers, self.hidden = 1, spec.hidden
        rnn = net.rnn
        if rnn is not None:
            self.layers = rnn.num_layers
            hs = rnn.hidden_size
            for k in range(rnn.num_layers):
                wih = _np(getattr(rnn, f"weight_ih_l{k}")).T
                whh = _np(getattr(rnn, f"weight_hh_l{k}")).T
                b = np.zeros(4 * hs)
                if rnn.bias:
                    b = _np(getattr(rnn, f"bias_ih_l{k}")) + _np(getattr(rnn, f"bias_hh_l{k}"))
                w = np.concatenate([wih, whh], axis=0)
                # torch's gate order (i, f, g, o) -> (i, f, o, g); i, f, o negated, g
                # doubled and negated (σ(x) = 1 / (1 + e^-x), tanh(x) = 2 σ(2x) - 1)
                idx = np.r_[0:2 * hs, 3 * hs:4 * hs, 2 * hs:3 * hs]
                scale = np.r_[np.full(3 * hs, -1.0), np.full(hs, -2.0)]
                w, b = w[:, idx] * scale, b[idx] * scale
                if k or layers:  # the bias as a last row, fed by a constant 1 (layer 0: below)
                    w, b = np.concatenate([w, b[None]], axis=0), None
                layers.append([w, b, "lstm"])

        # fold the raw input row u = [x, decision, held, 1] into the first layer:
        # its input is [(x - mean) / std, decision, tile(x_act, K) - held]
        w0, b0 = layers[0][0], layers[0][1]
        n_in = d + (1 if self.uses_decisions else 0) + npol  # rows of w0 fed by the input
        wx = w0[:d] * inv_std[:, None]
        bias = b0 - (0.0 if not fold_mean else (mean * inv_std) @ w0[:d])
        rows = [wx]
        if self.uses_decisions:
            rows.append(w0[d:d + 1])
        if npol:
            wr = w0[n_in - npol:n_in]  # (K·A, out): the residual's rows
            wa = wr.reshape(self.k, d - od, -1).sum(axis=0)  # the tiled action's rows
            wx[od:] += wa
            if not fold_mean:  # the row is fed x - mean: add the action's mean back
                bias = bias + mean[od:] @ wa
            rows.append(-wr)
        rows.append(bias[None])
        rest = w0[n_in:]  # an LSTM's hidden rows stay below
        layers[0][0] = np.concatenate(rows[:-1] + [rest, rows[-1]], axis=0)
        layers[0][1] = None  # the bias is the last row, fed by the constant 1
        self.net_layers = [(np.ascontiguousarray(w.astype(F32)),
                            None if b is None else b.astype(F32), kind) for w, b, kind in layers]
        # the products that may run in bfloat16: every one but the first layer's (its raw
        # inputs -- positions, speeds -- would lose their low digits)
        self.net_bf = [None] + [self._bf(w) for w, _, _ in self.net_layers[1:]]

        (hw1, hb1), (hw2, hb2) = _linear(net.head[0]), _linear(net.head[2])
        hw2[:, :n] *= 0.5
        hb2[:n] *= 0.5
        self.head = [(np.ascontiguousarray(hw1.astype(F32)), hb1.astype(F32)),
                     (np.ascontiguousarray(hw2.astype(F32)), hb2.astype(F32))]
        self.head_bf = [self._bf(w) for w, _ in self.head]
        lo, span = float(net.low), float(net.span)
        # constants as 0-d arrays: a ufunc takes them ~1 us faster than a scalar
        self.mu_scale, self.mu_offset = np.array(span / 2, F32), np.array(lo + span / 2, F32)
        self._zero, self._unit, self._two = np.array(0.0, F32), np.array(1.0, F32), np.array(2.0, F32)
        self._half, self._minus_half = np.array(0.5, F32), np.array(-0.5, F32)
        self.exp_gates_from = EXP_GATES_FROM
        self._sigma_min = np.array(SIGMA_MIN, F32)
        self._ones: dict[int, np.ndarray] = {}

        # policy inputs: the frozen policy, first layer split into its observation part and
        # a constant per anchor (clipped to the policy's bounds), see IINSpec
        if net.policy is not None:
            lin = [_linear(m) for m in net.policy if hasattr(m, "weight")]
            pw0, pb0 = lin[0]
            plo, phi = _np(net.policy_low), _np(net.policy_high)
            anchors = np.clip(_np(net.anchors), plo[od:], phi[od:])
            self.pol_w0o = np.ascontiguousarray(pw0[:od].astype(F32))
            self.pol_hc = (anchors @ pw0[od:] + pb0).astype(F32)  # (K, H1)
            self.pol_rest = [(np.ascontiguousarray(w.astype(F32)), b.astype(F32)) for w, b in lin[1:]]
            self.pol_bf = [self._bf(w) for w, _ in self.pol_rest]
            self.pol_clip = bool(np.isfinite(plo[:od]).any() or np.isfinite(phi[:od]).any())
            self.pol_lo, self.pol_hi = plo[:od].astype(F32), phi[:od].astype(F32)

    def _bf(self, w: np.ndarray):  # noqa: ANN202
        if self.precision != "bfloat16":
            return None
        import torch

        return torch.from_numpy(w).to(torch.bfloat16)

    def _mm(self, a: np.ndarray, w: np.ndarray, wbf) -> np.ndarray:  # noqa: ANN001
        """a @ w; with ``precision="bfloat16"`` and from :data:`BF16_MIN_MACS` multiply-adds
        on, in bfloat16 (float32 accumulation, the result rounded to bfloat16), its rows
        padded to a multiple of :data:`BF16_ROWS` (oneDNN builds a kernel per shape, ~0.5
        ms each)."""
        m = len(a)
        if wbf is None or m * w.shape[0] * w.shape[1] < BF16_MIN_MACS:
            return a @ w
        import torch

        rows = -(-m // BF16_ROWS) * BF16_ROWS
        key = (rows, a.shape[1])
        buf = self._bf_in.get(key)
        if buf is None:  # the padding rows keep whatever was there: their outputs are dropped
            buf = self._bf_in[key] = torch.zeros(key, dtype=torch.bfloat16)
        buf[:m].copy_(torch.from_numpy(a))
        return torch.mm(buf, wbf)[:m].float().numpy()

    @property
    def recurrent(self) -> bool:
        return any(kind == "lstm" for *_, kind in self.net_layers)

    def zeros(self, batch: int) -> tuple[np.ndarray, ...]:
        """A fresh (h, c) state for ``batch`` windows ((h, c, p) with policy inputs, p NaN:
        no action held yet)."""
        z = np.zeros((self.layers, batch, self.hidden), dtype=F32)
        if self.n_pol:
            return z, z.copy(), np.full((batch, self.n_pol), np.nan, dtype=F32)
        return z, z.copy()

    def _one(self, b: int) -> np.ndarray:
        one = self._ones.get(b)
        if one is None:
            one = self._ones[b] = np.ones((b, 1), dtype=F32)
        return one

    def policy_actions(self, obs: np.ndarray) -> np.ndarray:
        """Π(o, c_j) at every anchor: obs (M, obs_dim) raw -> (M, K · act_dim)."""
        o = np.asarray(obs, dtype=F32)
        if self.pol_clip:
            o = np.minimum(np.maximum(o, self.pol_lo), self.pol_hi)
        # (M, K, H1) laid out as (M·K, H1): one BLAS call per layer, not M small ones
        z = ((o @ self.pol_w0o)[:, None, :] + self.pol_hc[None]).reshape(len(o) * self.k, -1)
        np.maximum(z, self._zero, out=z)
        last = len(self.pol_rest) - 1
        for i, (w, b) in enumerate(self.pol_rest):
            z = self._mm(z, w, self.pol_bf[i])
            z += b
            if i < last:
                np.maximum(z, self._zero, out=z)
        return np.tanh(z, out=z).reshape(len(o), -1)

    def __call__(self, x: np.ndarray, state: tuple[np.ndarray, ...] | None = None,
                 decision: np.ndarray | None = None
                 ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        x = np.asarray(x, dtype=F32)
        bsz = len(x)
        one = self._one(bsz)
        parts = [x if self.center is None else x - self.center]
        if self.uses_decisions:
            if decision is None:
                raise ValueError("this IIN was trained with decision flags; pass decision (B,)")
            parts.append(np.asarray(decision, dtype=F32).reshape(bsz, 1))
        held = None
        if self.n_pol:
            if state is None:
                state = self.zeros(bsz)
            held = state[2]
            if bsz == 1:  # the common online case: Python scalars, no mask arrays
                if bool(np.asarray(decision).reshape(-1)[0]) or math.isnan(held[0, 0]):
                    held = self.policy_actions(x[:, : self.obs_dim])
            else:
                need = np.asarray(decision, dtype=bool).reshape(-1) | np.isnan(held[:, 0])
                if need.all():
                    held = self.policy_actions(x[:, : self.obs_dim])
                elif need.any():
                    held = held.copy()
                    held[need] = self.policy_actions(x[need, : self.obs_dim])
            parts.append(held)
        hs: list[np.ndarray] = []
        cs: list[np.ndarray] = []
        H = self.hidden
        li = 0
        z = None
        for i, (w, b, kind) in enumerate(self.net_layers):
            if kind == "lstm":
                if state is None:
                    state = self.zeros(bsz)
                g = self._mm(np.concatenate((parts if i == 0 else [z]) + [state[0][li], one], axis=1),
                             w, self.net_bf[i])
                if bsz >= self.exp_gates_from:
                    with np.errstate(over="ignore"):  # e^-x = inf for a saturated gate: σ = 0
                        np.exp(g, out=g)
                    g += self._unit
                    np.divide(self._unit, g, out=g)  # i, f, o: σ; the cell input: σ(2x)
                    cell = g[:, 3 * H:]
                    cell *= self._two
                    cell -= self._unit  # tanh
                else:  # few rows: fewer calls (each costs more than its arithmetic here)
                    g *= self._minus_half  # i, f, o: x / 2; the cell input: x
                    np.tanh(g, out=g)
                    s = g[:, :3 * H]
                    s *= self._half
                    s += self._half  # σ(x) = (1 + tanh(x / 2)) / 2
                    cell = g[:, 3 * H:]
                c = g[:, H:2 * H] * state[1][li]
                c += g[:, :H] * cell
                z = np.tanh(c)
                z *= g[:, 2 * H:3 * H]
                hs.append(z)
                cs.append(c)
                li += 1
            else:
                if i == 0:
                    z = np.concatenate(parts + [one], axis=1) @ w
                else:
                    z = self._mm(z, w, self.net_bf[i])
                    z += b
                np.maximum(z, self._zero, out=z)
        new_state = None
        if hs:
            if len(hs) == 1:
                h2, c2 = hs[0][None], cs[0][None]
            else:
                h2, c2 = np.stack(hs), np.stack(cs)
            new_state = (h2, c2) if held is None else (h2, c2, held)
        (w1, b1), (w2, b2) = self.head
        y = self._mm(z, w1, self.head_bf[0])
        y += b1
        np.maximum(y, self._zero, out=y)
        y = self._mm(y, w2, self.head_bf[1])
        y += b2
        n = self.n
        mu = y[:, :n]
        np.tanh(mu, out=mu)
        mu *= self.mu_scale
        mu += self.mu_offset
        if self.sigma_derived:
            np.sqrt(mu, out=y[:, n:])
        else:
            sg = y[:, n:]
            np.logaddexp(self._zero, sg, out=sg)
            sg += self._sigma_min
        return y, new_state
