"""One IIN step in NumPy: the online path's kernel.

:meth:`IINNet.step` is a handful of small torch ops; at the batch sizes the online
observer runs (one to a few hundred vehicles a step) their per-call dispatch dominates
(~150 us for one vehicle through torch against ~35 us here for the shipped LSTM, the same
float32 numbers to ~1e-6). :class:`StepKernel` snapshots a trained net's weights as
float32 arrays (the LSTM's two gate matrices stacked into one, its two biases summed) and
runs the same computation: normalise, encoder layers, LSTM cells (or the feed-forward
layers), head, constraints. It is a snapshot: build a new one after changing the net.
"""

from __future__ import annotations

import numpy as np

from charsim.iin.model import SIGMA_MIN, IINNet

F32 = np.float32


def _sigmoid(x: np.ndarray) -> np.ndarray:
    # 0.5 (1 + tanh(x / 2)): one ufunc, no overflow for large |x|
    return F32(0.5) * (F32(1.0) + np.tanh(F32(0.5) * x))


def _linear(mod) -> tuple[np.ndarray, np.ndarray]:
    w = mod.weight.detach().cpu().numpy().astype(F32)
    b = mod.bias.detach().cpu().numpy().astype(F32)
    return np.ascontiguousarray(w.T), b.copy()


class StepKernel:
    """:meth:`IINNet.step` for NumPy inputs, from a snapshot of ``net``'s weights.

    ``kernel(x, state, decision)`` with x (B, in_dim) raw pairs, ``state`` an (h, c) tuple
    of (layers, B, hidden) float32 arrays (for a net with policy inputs (h, c, p), p (B,
    K · act_dim) the held policy actions, NaN rows: none held yet) or ``None`` (zeros),
    ``decision`` (B,) flags iff
    the net takes them; returns (out, state): out (B, 2N) = [ĉ_mu, ĉ_sigma] of this step,
    float32, and the new state (``None`` for the feed-forward net).
    """

    def __init__(self, net: IINNet) -> None:
        spec = net.spec
        self.n = net.n
        self.in_dim = spec.in_dim
        self.uses_decisions = spec.uses_decisions
        self.sigma_derived = net.sigma_derived
        self.x_mean = net.x_mean.detach().cpu().numpy().astype(F32)
        self.x_inv_std = (1.0 / net.x_std.detach().cpu().numpy()).astype(F32)
        self.low = F32(float(net.low))
        self.span = F32(float(net.span))
        self.relu_layers: list[tuple[np.ndarray, np.ndarray]] = []
        seq = net.pre if net.rnn is not None else net.enc
        if seq is not None:
            self.relu_layers = [_linear(m) for m in seq if hasattr(m, "weight")]
        self.cells: list[tuple[np.ndarray, np.ndarray]] = []
        self.layers, self.hidden = 1, spec.hidden
        rnn = net.rnn
        if rnn is not None:
            self.layers = rnn.num_layers
            for k in range(rnn.num_layers):
                wih = getattr(rnn, f"weight_ih_l{k}").detach().cpu().numpy().astype(F32)
                whh = getattr(rnn, f"weight_hh_l{k}").detach().cpu().numpy().astype(F32)
                w = np.ascontiguousarray(np.concatenate([wih.T, whh.T], axis=0))
                b = np.zeros(4 * rnn.hidden_size, dtype=F32)
                if rnn.bias:
                    b = (getattr(rnn, f"bias_ih_l{k}") + getattr(rnn, f"bias_hh_l{k}")).detach().cpu().numpy().astype(F32)
                self.cells.append((w, b))
        self.head = [_linear(net.head[0]), _linear(net.head[2])]
        # policy inputs: the frozen policy, first layer split into its observation part and
        # a constant per anchor (clipped to the policy's bounds), see IINSpec
        self.obs_dim, self.n_pol = spec.obs_dim, spec.n_policy_inputs
        self.k = len(spec.policy_anchors)
        if net.policy is not None:
            od = spec.obs_dim
            lin = [_linear(m) for m in net.policy if hasattr(m, "weight")]
            w0, b0 = lin[0]
            lo = net.policy_low.detach().cpu().numpy().astype(F32)
            hi = net.policy_high.detach().cpu().numpy().astype(F32)
            anchors = np.clip(net.anchors.detach().cpu().numpy().astype(F32), lo[od:], hi[od:])
            self.pol_w0o = np.ascontiguousarray(w0[:od])
            self.pol_hc = (anchors @ w0[od:] + b0).astype(F32)  # (K, H1)
            self.pol_rest = lin[1:]
            self.pol_lo, self.pol_hi = lo[:od], hi[:od]

    @property
    def recurrent(self) -> bool:
        return bool(self.cells)

    def zeros(self, batch: int) -> tuple[np.ndarray, ...]:
        """A fresh (h, c) state for ``batch`` windows ((h, c, p) with policy inputs, p NaN:
        no action held yet)."""
        z = np.zeros((self.layers, batch, self.hidden), dtype=F32)
        if self.n_pol:
            return z, z.copy(), np.full((batch, self.n_pol), np.nan, dtype=F32)
        return z, z.copy()

    def policy_actions(self, obs: np.ndarray) -> np.ndarray:
        """Π(o, c_j) at every anchor: obs (M, obs_dim) raw -> (M, K · act_dim)."""
        o = np.clip(np.asarray(obs, dtype=F32), self.pol_lo, self.pol_hi)
        z = np.maximum((o @ self.pol_w0o)[:, None, :] + self.pol_hc[None], F32(0.0))
        last = len(self.pol_rest) - 1
        for i, (w, b) in enumerate(self.pol_rest):
            z = z @ w + b
            if i < last:
                z = np.maximum(z, F32(0.0))
        return np.tanh(z).reshape(len(o), -1)

    def __call__(self, x: np.ndarray, state: tuple[np.ndarray, ...] | None = None,
                 decision: np.ndarray | None = None
                 ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        x = np.asarray(x, dtype=F32)
        z = (x - self.x_mean) * self.x_inv_std
        if self.uses_decisions:
            if decision is None:
                raise ValueError("this IIN was trained with decision flags; pass decision (B,)")
            z = np.concatenate([z, np.asarray(decision, dtype=F32).reshape(len(z), 1)], axis=1)
        held = None
        if self.n_pol:
            assert decision is not None
            if state is None:
                state = self.zeros(len(z))
            held = state[2].copy()
            need = np.asarray(decision, dtype=bool).reshape(-1) | np.isnan(held[:, 0])
            if need.any():
                held[need] = self.policy_actions(x[need, : self.obs_dim])
            res = np.tile(x[:, self.obs_dim:], self.k) - held
            z = np.concatenate([z, res], axis=1)
        for w, b in self.relu_layers:
            z = np.maximum(z @ w + b, F32(0.0))
        new_state = None
        if self.cells:
            if state is None:
                state = self.zeros(len(z))
            h0, c0 = state[0], state[1]
            H = self.hidden
            hs, cs = [], []
            for k, (w, b) in enumerate(self.cells):
                g = np.concatenate([z, h0[k]], axis=1) @ w + b
                i = _sigmoid(g[:, :H])
                f = _sigmoid(g[:, H:2 * H])
                c = f * c0[k] + i * np.tanh(g[:, 2 * H:3 * H])
                z = _sigmoid(g[:, 3 * H:]) * np.tanh(c)
                hs.append(z)
                cs.append(c)
            new_state = (np.stack(hs), np.stack(cs)) if held is None else (np.stack(hs), np.stack(cs), held)
        (w1, b1), (w2, b2) = self.head
        y = np.maximum(z @ w1 + b1, F32(0.0)) @ w2 + b2
        n = self.n
        mu = self.low + self.span * _sigmoid(y[:, :n])
        sigma = np.sqrt(mu) if self.sigma_derived else np.logaddexp(F32(0.0), y[:, n:]) + F32(SIGMA_MIN)
        return np.concatenate([mu, sigma], axis=1), new_state
