"""IRC baseline (Kwon et al. 2020, as paper Section 4.2 describes it): maximum likelihood.

Find the character distribution that best explains a window's actions under the universal
policy: maximise ``log p(ã | õ; c_mu, c_sigma)`` (:mod:`charsim.estimators.likelihood`,
which accounts for the observation and action noise) over ``(c_mu, c_sigma)`` by gradient
ascent with ``k`` Adam iterations, autograd through the policy network.

- Parameterisation: ``c_mu = a + (b − a) sigmoid(θ_mu)`` and ``c_sigma = s_lo + (s_hi − s_lo)
  sigmoid(θ_sigma)``, so every iterate lies in the character box; iteration 0 is the box
  centre; ``restarts > 1`` adds seeded random starts and keeps the best.
- ``expected``-mode data (the policy saw ``(c_mu, c_sigma)``): the likelihood is a
  deterministic function of the parameters, no sampling needed.
- ``sampled``-mode data (the policy saw ``(c_t, 0)``, ``c_t ~ f`` redrawn every
  ``resample_s``): the likelihood of each segment of ``segment`` consecutive decisions
  (one character draw) is the Monte Carlo average over ``samples`` reparameterised draws
  of ``c`` from ``f(c; c_mu, c_sigma)``: ``log (1/S) Σ_s Π_k N(ā_k; Π(õ_k; c_s), v_k)``.
  Segment boundaries are counted from the window's first decision (the true redraw times
  are not observed), an approximation.
- Batched: all windows of a chunk are optimised at once; Adam is element-wise, so each
  window's optimisation is independent of the others (and the Monte Carlo noise is shared),
  hence results do not depend on the chunking.
- The estimate is the best iterate seen; ``info["loglik"]`` holds the objective per
  iteration and window (k, B) [nats] of the restart that ended best.

Time per inference grows as ``O(k l d²)`` (paper Table 1).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from charsim.character import CharacterSpace
from charsim.estimators.base import Estimator, check_int, check_number, register_estimator
from charsim.estimators.likelihood import DecisionGroups, PolicyLikelihood, segment_sum
from charsim.estimators.reparam import check_reparam, rsample

SIGMA_FLOOR = 1e-3  # [-] smallest c_sigma searched in sampled mode (the samples need sigma > 0)


def _check_int(name: str, v: Any, low: int) -> int:
    return check_int(name, v, low)


def policy_fit_setup(est: Estimator, *, k: Any, lr: Any, samples: Any, chunk: Any, seed: Any,
                     likelihood: PolicyLikelihood | None, policy: Any, space: CharacterSpace | None,
                     noise_obs: float, noise_act: float | None, model_noise: float, mode: str) -> None:
    """What IRC and VI share: checked iteration settings and the policy likelihood."""
    est.k = _check_int("k", k, 1)
    est.lr = _check_pos("lr", lr)
    est.samples = _check_int("samples", samples, 1)
    est.chunk = _check_int("chunk", chunk, 1)
    est.seed = _check_int("seed", seed, 0)
    est.lik = likelihood if likelihood is not None else PolicyLikelihood(
        policy, space, noise_obs, noise_act, model_noise, mode)
    est.space = est.lik.space
    est.in_dim = est.lik.in_dim


def ascend_keep_best(th: torch.Tensor, objective: Any, k: int,
                     lr: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """k Adam steps maximising ``objective(i, th)`` (one value per unit, shape ``th.shape[:-1]``).

    Returns (best scored parameters, their objective, history (k, *units)); the final step's
    parameters are never scored, so the best scored iterate is what counts."""
    units = th.shape[:-1]
    opt = torch.optim.Adam([th], lr=lr)
    hist = torch.empty(k, *units, dtype=torch.float64)
    best = torch.full(units, -math.inf, dtype=torch.float64)
    best_th = th.detach().clone()
    for i in range(k):
        val = objective(i, th)
        opt.zero_grad(set_to_none=True)
        (-val.sum()).backward()
        with torch.no_grad():
            v = val.detach()
            hist[i] = v
            better = v > best
            best = torch.where(better, v, best)
            best_th = torch.where(better[..., None], th.detach(), best_th)
        opt.step()
    return best_th, best, hist


def _check_pos(name: str, v: Any) -> float:
    return check_number(name, v, 0.0, strict=True)


@register_estimator("irc")
class IRC(Estimator):
    """Maximum-likelihood character inference by gradient ascent through the policy.

    Args:
        policy: SB3 SAC model or ``policy.zip`` that drove the data; ``None`` = shipped.
        space: character space (box searched over); default :class:`CharacterSpace()`.
        noise_obs, noise_act: the meta-agent's noise σ_obs, σ_act [normalised units].
        k: gradient-ascent iterations, >= 1.
        lr: Adam step size in logit units [-], > 0.
        samples: Monte Carlo draws of c per iteration (sampled mode), >= 1.
        mode: ``expected`` or ``sampled``: what the policy saw when it drove the data.
        segment: decisions per character draw in sampled mode (resample_s /
            decision_interval) [decisions], >= 1.
        model_noise: σ_model, the likelihood's noise floor [action units], > 0.
        restarts: starting points (the first is the box centre), >= 1.
        chunk: windows optimised at once (bounds memory) [windows], >= 1.
        seed: seed of the restarts and Monte Carlo noise.
        likelihood: a ready :class:`PolicyLikelihood` (overrides policy/space/noise/mode).
    """

    name = "irc"
    label = "IRC"
    online = False
    complexity = "O(k l d^2)"

    def __init__(self, policy: Any = None, space: CharacterSpace | None = None,
                 noise_obs: float = 0.0, noise_act: float | None = None, k: int = 100,
                 lr: float = 0.1, samples: int = 16, mode: str = "expected", segment: int = 10,
                 model_noise: float = 0.05, restarts: int = 1, chunk: int = 128, seed: int = 0,
                 likelihood: PolicyLikelihood | None = None) -> None:
        self.segment = _check_int("segment", segment, 1)
        self.restarts = _check_int("restarts", restarts, 1)
        policy_fit_setup(self, k=k, lr=lr, samples=samples, chunk=chunk, seed=seed,
                         likelihood=likelihood, policy=policy, space=space, noise_obs=noise_obs,
                         noise_act=noise_act, model_noise=model_noise, mode=mode)
        if self.lik.mode == "sampled":
            check_reparam(self.space, "IRC on sampled-mode data")
        sp = self.space
        self._mu_lo, self._mu_span = sp.low, sp.high - sp.low
        s_lo = max(sp.sigma_low, SIGMA_FLOOR) if self.lik.mode == "sampled" else sp.sigma_low
        s_hi = max(sp.sigma_high, s_lo)
        self._s_lo, self._s_span = s_lo, s_hi - s_lo

    def params(self, th_mu: torch.Tensor, th_s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(c_mu, c_sigma) of logits (in the box; poisson: c_sigma = sqrt(c_mu))."""
        mu = self._mu_lo + self._mu_span * torch.sigmoid(th_mu)
        if self.space.dist.sigma_derived:
            return mu, torch.sqrt(mu)
        return mu, self._s_lo + self._s_span * torch.sigmoid(th_s)

    def objective(self, g: DecisionGroups, mu: torch.Tensor, sigma: torch.Tensor,
                  z: torch.Tensor | None = None) -> torch.Tensor:
        """Log-likelihood [nats] per window, shape (*lead, B), of parameters (*lead, B, N).

        ``z`` (S, ..., N) is the standard normal base noise of the Monte Carlo draws in
        sampled mode (ignored in expected mode).
        """
        w = g.window
        if self.lik.mode == "expected":
            c_in = self.lik.character_inputs(mu, sigma)[..., w, :]  # (*lead, K, 2N)
            return segment_sum(self.lik.loglik(g, c_in), w, g.batch)
        assert z is not None
        c = rsample(self.space, mu, sigma, z)  # (S, *lead, B, N)
        c_in = self.lik.character_inputs(c, None)[..., w, :]
        ll = self.lik.loglik(g, c_in)  # (S, *lead, K)
        n_seg = int(g.index.max()) // self.segment + 1 if len(g) else 1
        seg = w * n_seg + g.index // self.segment
        seg_ll = segment_sum(ll, seg, g.batch * n_seg)  # (S, *lead, B * n_seg)
        mc = torch.logsumexp(seg_ll, dim=0) - math.log(self.samples)
        return mc.reshape(*mc.shape[:-1], g.batch, n_seg).sum(dim=-1)

    def _estimate(self, x: np.ndarray, mask: np.ndarray,
                  decision: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        mus, sgs, hist = [], [], []
        for s in range(0, len(x), self.chunk):
            d = None if decision is None else decision[s:s + self.chunk]
            m, sg, h = self._fit(self.lik.groups(x[s:s + self.chunk], mask[s:s + self.chunk], d))
            mus.append(m)
            sgs.append(sg)
            hist.append(h)
        return np.concatenate(mus), np.concatenate(sgs), {"loglik": np.concatenate(hist, axis=1)}

    def _fit(self, g: DecisionGroups) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r, b, n = self.restarts, g.batch, self.space.n
        gen = torch.Generator().manual_seed(self.seed)
        init = torch.zeros(r, 1, 2 * n, dtype=torch.float64)
        if r > 1:
            init[1:] = 1.5 * torch.randn(r - 1, 1, 2 * n, generator=gen, dtype=torch.float64)
        th = init.expand(r, b, 2 * n).clone().requires_grad_(True)
        z_all = (torch.randn(self.k + 1, self.samples, r, 1, n, generator=gen, dtype=torch.float64)
                 if self.lik.mode == "sampled" else None)

        def loglik(i: int, t: torch.Tensor) -> torch.Tensor:
            return self.objective(g, *self.params(t[..., :n], t[..., n:]),
                                  None if z_all is None else z_all[i])

        best_th, best, hist = ascend_keep_best(th, loglik, self.k, self.lr)
        pick = torch.argmax(best, dim=0)  # best restart per window
        ar = torch.arange(b)
        th_b = best_th[pick, ar]
        with torch.no_grad():
            mu, sigma = self.params(th_b[:, :n], th_b[:, n:])
        h = hist[:, pick, ar].numpy()
        return mu.numpy(), sigma.numpy(), h
