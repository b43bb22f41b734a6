"""Variational-inference baseline (Blei et al. 2017, as paper Section 4.2 describes it).

Approximate the posterior ``p(c | õ, ã) ∝ p(ã | õ, c) p(c)`` by ``q(c)`` minimising
``KL(q || p(c | õ, ã))``, i.e. maximising the ELBO

    ELBO(q) = E_q[log p(ã | õ, c)] + E_q[log p(c)] + H(q)

with reparameterised Monte Carlo samples of ``c ~ q`` (``samples`` per iteration, ``k``
Adam iterations, autograd through the policy; likelihood as in
:mod:`charsim.estimators.likelihood`).

Choices (documented here because the paper does not fix them):

- The latent ``c`` is the character the policy was conditioned on: ``c_mu`` for
  ``expected``-mode data (the policy's ``c_sigma`` input is held at the box centre of
  ``c_sigma``; poisson: ``sqrt(c)``), the momentary ``c_t`` for ``sampled``-mode data
  (input ``(c_t, 0)``).
- ``q(c)`` is a truncated normal on the character box ``[a, b]^N`` (independent
  components), parameterised as ``m = a + (b − a) sigmoid(θ_m)``, ``s = softplus(θ_s) +
  1e-3``; it starts at the box centre with ``s = (b − a) / 4``. (The character family
  itself need not be truncnorm: q is an approximation, "regardless of distribution type".) The prior ``p(c)`` is
  uniform on the box (datasets draw ``c_mu ~ U[a, b]``), so ``E_q[log p(c)] = −N log(b − a)``
  is a constant; ``H(q)`` is the closed-form truncated-normal entropy.
- The estimate is ``ĉ_mu = E_q[c]`` (the posterior mean) and ``ĉ_sigma = std_q(c)`` (the
  posterior spread; in expected mode c_sigma does not enter the latent).
- ``per="point"`` (the paper's VI, l = 1): one q per decision (its observation and the
  noisy actions recorded while it was held; at l = 1 that is exactly one (õ, ã) pair); a
  window's estimate is the average of its points' estimates, like the IIN's running
  average. Online. ``per="trajectory"``: one q per window, the likelihood of all its
  decisions (a stronger baseline than the paper's).
- The Monte Carlo noise is shared by all windows of a call, so each estimate depends on its
  own data only (chunking, batching and online stepping give the same numbers).
- ``info["elbo"]`` holds the ELBO per iteration and window (k, B) [nats] (per point: the sum
  over the window's points).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from charsim.character import CharacterSpace, TruncNormFamily
from charsim.errors import ConfigError
from charsim.estimators.base import Estimator, register_estimator
from charsim.estimators.irc import ascend_keep_best, policy_fit_setup
from charsim.estimators.likelihood import DecisionGroups, PolicyLikelihood, segment_sum
from charsim.estimators.reparam import truncnorm_rsample

PER = ("point", "trajectory")
Q_SIGMA_MIN = 1e-3  # [-] floor of q's scale


def truncnorm_entropy(m: torch.Tensor, s: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """Entropy [nats] of TN(m, s; [low, high]) summed over the last axis, for ``low <= m <= high``.

    ``H = log(s Z sqrt(2 pi e)) + (alpha phi(alpha) - beta phi(beta)) / (2 Z)``. With the
    location inside the box, ``Z >= Phi(0) - Phi(-(high - low)/s)`` never underflows, so the
    direct formula is accurate and much cheaper than the general tail-safe one of
    :class:`~charsim.character.TruncNormFamily` (which it equals there; a test checks).
    """
    alpha, beta = (low - m) / s, (high - m) / s
    z = (torch.special.ndtr(beta) - torch.special.ndtr(alpha)).clamp_min(1e-300)
    phi_a = torch.exp(-0.5 * alpha**2) / math.sqrt(2 * math.pi)
    phi_b = torch.exp(-0.5 * beta**2) / math.sqrt(2 * math.pi)
    h = 0.5 * math.log(2 * math.pi * math.e) + torch.log(s) + torch.log(z) + (alpha * phi_a - beta * phi_b) / (2 * z)
    return h.sum(dim=-1)


@register_estimator("vi")
class VI(Estimator):
    """Variational posterior of the character per point or per trajectory.

    Args:
        policy, space, noise_obs, noise_act, model_noise, mode, likelihood: as for
            :class:`~charsim.estimators.irc.IRC`.
        per: ``point`` (paper, online) or ``trajectory``.
        k: Adam iterations, >= 1.
        lr: Adam step size [-], > 0.
        samples: reparameterised draws of c ~ q per iteration, >= 1.
        chunk: windows per batch (bounds memory) [windows], >= 1.
        seed: seed of the Monte Carlo noise.
    """

    name = "vi"
    online = False

    def __init__(self, policy: Any = None, space: CharacterSpace | None = None,
                 noise_obs: float = 0.0, noise_act: float | None = None, per: str = "point",
                 k: int = 50, lr: float = 0.1, samples: int = 4, model_noise: float = 0.05,
                 mode: str = "expected", chunk: int = 128, seed: int = 0,
                 likelihood: PolicyLikelihood | None = None) -> None:
        if per not in PER:
            raise ConfigError(f"VI per={per!r} is unknown; valid: {', '.join(PER)}")
        self.per = per
        self.online = per == "point"
        self.label = "VI" if per == "point" else "VI (trajectory)"
        self.complexity = "O(d^2)" if per == "point" else "O(k l d^2)"
        policy_fit_setup(self, k=k, lr=lr, samples=samples, chunk=chunk, seed=seed,
                         likelihood=likelihood, policy=policy, space=space, noise_obs=noise_obs,
                         noise_act=noise_act, model_noise=model_noise, mode=mode)
        sp = self.space
        self.q_family = TruncNormFamily(sp.low, sp.high)
        self._lo, self._span = sp.low, sp.high - sp.low
        self._log_prior = -sp.n * math.log(self._span)
        self._sigma_in = float(sp.prior_params().sigma[0]) if not sp.dist.sigma_derived else None
        self._online: dict[str, Any] | None = None

    # ---- q and the ELBO -----------------------------------------------------------------

    def q_params(self, th: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(m, s) of q from logits (..., 2N)."""
        n = self.space.n
        m = self._lo + self._span * torch.sigmoid(th[..., :n].double())
        s = torch.nn.functional.softplus(th[..., n:].double()) + Q_SIGMA_MIN
        return m, s

    def _inputs(self, c: torch.Tensor) -> torch.Tensor:
        if self.lik.mode == "sampled":
            return self.lik.character_inputs(c, None)
        if self._sigma_in is None:  # derived sigma (poisson)
            return self.lik.character_inputs(c, torch.sqrt(c.clamp_min(0.0)))
        return self.lik.character_inputs(c, torch.full_like(c, self._sigma_in))

    def elbo(self, g: DecisionGroups, th: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """ELBO per unit [nats]: per decision (K,) for ``per=point``, per window (B,) otherwise.

        ``th`` holds q's logits per unit, (units, 2N); ``z`` (S, 1, N) the shared noise.
        """
        m, s = self.q_params(th)
        c = truncnorm_rsample(m, s, self.space.low, self.space.high, z)  # (S, units, N)
        if self.per == "trajectory":
            c = c[:, g.window]
        ll = self.lik.loglik(g, self._inputs(c))  # (S, K)
        if self.per == "trajectory":
            ll = segment_sum(ll, g.window, g.batch)
        return ll.mean(dim=0) + self._log_prior + truncnorm_entropy(m, s, self._lo, self._lo + self._span)

    def _fit(self, g: DecisionGroups) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Optimise q for every unit of ``g``; return (E_q c, std_q c) per unit and the ELBO history."""
        n = self.space.n
        units = len(g) if self.per == "point" else g.batch
        th0 = torch.zeros(2 * n, dtype=torch.float64)
        th0[n:] = math.log(math.expm1(self._span / 4 - Q_SIGMA_MIN))
        th = th0.expand(units, 2 * n).clone().requires_grad_(True)
        gen = torch.Generator().manual_seed(self.seed)
        z_all = torch.randn(self.k, self.samples, 1, n, generator=gen, dtype=torch.float64)
        best_th, _, hist = ascend_keep_best(th, lambda i, t: self.elbo(g, t, z_all[i]), self.k, self.lr)
        with torch.no_grad():
            m, s = self.q_params(best_th)
        m_np, s_np = m.numpy(), s.numpy()
        return (self.q_family.mean(m_np, s_np), self.q_family.std(m_np, s_np), hist.numpy())

    def _estimate(self, x: np.ndarray, mask: np.ndarray,
                  decision: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        mus, sgs, hist = [], [], []
        for s0 in range(0, len(x), self.chunk):
            d = None if decision is None else decision[s0:s0 + self.chunk]
            g = self.lik.groups(x[s0:s0 + self.chunk], mask[s0:s0 + self.chunk], d)
            m, sg, h = self._fit(g)
            if self.per == "point":  # a window's estimate: the average over its points
                w = g.window.numpy()
                cnt = np.bincount(w, minlength=g.batch)[:, None]
                m = np.stack([np.bincount(w, m[:, j], g.batch) for j in range(m.shape[1])], 1) / cnt
                sg = np.stack([np.bincount(w, sg[:, j], g.batch) for j in range(sg.shape[1])], 1) / cnt
                h = np.stack([np.bincount(w, hh, g.batch) for hh in h])
            mus.append(m)
            sgs.append(sg)
            hist.append(h)
        return np.concatenate(mus), np.concatenate(sgs), {"elbo": np.concatenate(hist, axis=1)}

    # ---- online (per point) ---------------------------------------------------------------

    def _not_online(self) -> str:
        return "VI per='trajectory' is not online; use estimate() or per='point'"

    def _reset(self, batch: int) -> None:
        n, d = self.space.n, self.in_dim
        self._online = {
            "sum": np.zeros((batch, 2 * n)),   # finished points' (mean, std) sums
            "done": np.zeros(batch),            # finished points
            "obs": np.zeros((batch, d), dtype=np.float32),  # open point: decision pair
            "act": np.zeros((batch, d - self.lik.obs_dim)),  # open point: action sum
            "cnt": np.zeros(batch),             # open point: steps
            "cur": np.zeros((batch, 2 * n)),    # open point's current estimate
        }

    def _step(self, xt: np.ndarray, valid: np.ndarray | None,
              decision: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Feed one step; a decision step (or a window's first valid step) opens a new point.

        ``decision=None``: every step is a decision (as in :meth:`estimate`). The open point
        is re-fitted with the actions seen so far, so after the last step the estimate
        equals :meth:`estimate` on the same window.
        """
        st = self._online
        assert st is not None  # reset() ran
        b = len(st["done"])
        v = np.ones(b, dtype=bool) if valid is None else valid
        dec = np.ones(b, dtype=bool) if decision is None else decision
        opens = v & (dec | (st["cnt"] == 0))
        close = opens & (st["cnt"] > 0)
        st["sum"][close] += st["cur"][close]
        st["done"][close] += 1
        st["obs"][opens] = xt[opens]
        st["act"][opens] = 0.0
        st["cnt"][opens] = 0
        od = self.lik.obs_dim
        st["act"][v] += xt[v, od:]
        st["cnt"][v] += 1
        act_rows = np.flatnonzero(v)
        if len(act_rows):
            od = self.lik.obs_dim
            k = len(act_rows)
            g = self.lik.make_groups(st["obs"][act_rows, :od], st["act"][act_rows] / st["cnt"][act_rows, None],
                                     st["cnt"][act_rows], np.arange(k), np.zeros(k, dtype=np.int64), k)
            m, s, _ = self._fit(g)
            st["cur"][act_rows] = np.concatenate([m, s], axis=1)
        n = self.space.n
        tot = (st["sum"] + np.where(st["cnt"][:, None] > 0, st["cur"], 0.0))
        cnt = (st["done"] + (st["cnt"] > 0))[:, None]
        avg = tot / np.maximum(cnt, 1)
        return avg[:, :n].copy(), avg[:, n:].copy()
