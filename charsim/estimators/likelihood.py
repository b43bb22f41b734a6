"""The likelihood of observed actions under the universal policy, for IRC and VI.

The recorded drivers act with the universal policy's deterministic action
``a_k = Π(o_k; c)`` chosen at decision step ``k`` and held until the next decision; the
meta-agent sees ``õ = o + N(0, σ_obs²)`` and ``ã = a + N(0, σ_act²)`` at every step. So the
evidence a window holds about ``c`` is, per decision ``k``: its observation ``õ_k`` and the
mean ``ā_k`` of the ``n_k`` noisy actions recorded while ``a_k`` was held. We model

    ā_k ~ N(Π(õ_k; c), v_k),   v_k = σ_act² / n_k + σ_obs² ||∂Π/∂o (õ_k)||² + σ_model²

per action component: the action noise averages over the held steps; the observation
noise enters through the policy's input, propagated to first order with the policy's
Jacobian (evaluated once per window at the prior-centre character and held fixed); and
``σ_model`` is a floor for everything else (the policy seen through noisy features is not
exactly the driver's). This is how the likelihood accounts for the observation noise.

A window's first valid step always starts a group, even if it is not a decision: its
action was chosen from an observation at most ``repeat − 1`` steps older, outside the
window, and the first step's observation stands in for it (the ``σ_model`` floor covers
the small mismatch). This keeps every pair in the evidence (l = 1 windows included) and
lets online estimators, which cannot look back, give exactly the offline numbers.

The policy is the SB3 SAC actor; its deterministic action is ``tanh(mean)`` computed by
the actor network itself, so autograd reaches the character inputs. The character inputs
are ``(c_mu, c_sigma)`` (``expected`` mode data) or ``(c_t, 0)`` (``sampled`` mode), clipped
by the caller to the policy's input box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from charsim import spaces
from charsim.character import CharacterSpace
from charsim.errors import ConfigError
from charsim.estimators.base import check_number

MODES = ("expected", "sampled")


@dataclass
class DecisionGroups:
    """The evidence of B windows, one row per decision ``k`` (K in all).

    Attributes:
        obs: õ_k, clipped to the policy's observation box, (K, obs_dim) float32.
        act: ā_k, mean noisy action over the steps the decision was held, (K, A) float64.
        var: v_k, the likelihood variance per action component, (K, A) float64.
        window: the window each decision belongs to, (K,) int64.
        index: position of the decision within its window's decisions (0, 1, ...), (K,).
        count: n_k, steps whose action is a_k, (K,).
        batch: B.
    """

    obs: torch.Tensor
    act: torch.Tensor
    var: torch.Tensor
    window: torch.Tensor
    index: torch.Tensor
    count: torch.Tensor
    batch: int

    def __len__(self) -> int:
        return int(len(self.window))


def decision_groups_np(x: np.ndarray, mask: np.ndarray, decision: np.ndarray | None,
                       obs_dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Group the valid steps of windows by the decision whose action they hold (numpy).

    Returns:
        (obs (K, obs_dim), mean action (K, A), count (K,), window (K,), index (K,)).
    """
    b, ln, _ = x.shape
    dec = mask.copy() if decision is None else (decision & mask)
    # a window's first valid step always starts a group (its decision may lie before the window)
    dec[np.arange(b), np.argmax(mask, axis=1)] = True
    cum = np.cumsum(dec, axis=1)  # decisions so far (inclusive), per window
    use = mask & (cum > 0)
    per_win = dec.sum(axis=1)
    offset = np.concatenate([[0], np.cumsum(per_win)[:-1]])
    k_total = int(per_win.sum())
    gid = offset[:, None] + cum - 1  # (B, L) decision id of every used step
    obs = x[dec][:, :obs_dim]  # row-major: same order as the ids
    act_rows = x[use][:, obs_dim:].astype(np.float64)
    g_rows = gid[use]
    count = np.bincount(g_rows, minlength=k_total).astype(np.float64)
    act = np.zeros((k_total, x.shape[2] - obs_dim))
    np.add.at(act, g_rows, act_rows)
    act /= count[:, None]
    window = np.repeat(np.arange(b), per_win)
    index = (cum[dec] - 1).astype(np.int64)
    return obs, act, count, window, index


class PolicyLikelihood:
    """``log p(ã | õ, c)`` of windows under the universal policy (see the module docstring).

    Args:
        policy: the SB3 SAC model, or a ``policy.zip`` path; ``None`` = the shipped policy.
            It must be the policy that drove the data.
        space: the character space (its box bounds the characters searched over).
        noise_obs: σ_obs, the meta-agent's observation noise [normalised units], >= 0.
        noise_act: σ_act, its action noise [normalised units], >= 0; ``None`` = ``noise_obs``.
        model_noise: σ_model, the likelihood's noise floor [normalised action units], > 0.
        mode: ``expected`` (the policy sees (c_mu, c_sigma)) or ``sampled`` (it sees (c_t, 0)).
    """

    def __init__(self, policy: Any = None, space: CharacterSpace | None = None,
                 noise_obs: float = 0.0, noise_act: float | None = None,
                 model_noise: float = 0.05, mode: str = "expected") -> None:
        from charsim.policy.controller import load_policy

        noise_obs = check_number("noise_obs", noise_obs, 0.0, strict=False, what="noise std",
                                 unit="normalised units")
        noise_act = noise_obs if noise_act is None else check_number(
            "noise_act", noise_act, 0.0, strict=False, what="noise std", unit="normalised units")
        model_noise = check_number("model_noise", model_noise, 0.0, strict=True, what="std",
                                   unit="normalised action units")
        if not isinstance(mode, str) or mode not in MODES:
            raise ConfigError(f"mode={mode!r} is unknown; valid: {', '.join(MODES)}")
        model = load_policy(policy) if policy is None or isinstance(policy, str | Path) else policy
        self.model = model
        self.actor = model.policy.actor
        self.actor.set_training_mode(False)
        for p in self.actor.parameters():
            p.requires_grad_(False)
        self.space = space if space is not None else CharacterSpace()
        n = self.space.n
        low = np.asarray(model.observation_space.low, dtype=np.float32)
        high = np.asarray(model.observation_space.high, dtype=np.float32)
        self.obs_dim = int(low.shape[0]) - 2 * n
        if self.obs_dim != spaces.OBS_DIM:
            raise ConfigError(f"policy expects {low.shape[0]} inputs; with N={n} characters that is "
                              f"{self.obs_dim} observation features, not {spaces.OBS_DIM}")
        self.act_dim = int(model.action_space.shape[0])
        self.obs_low = torch.from_numpy(low[: self.obs_dim])
        self.obs_high = torch.from_numpy(high[: self.obs_dim])
        self.char_low = torch.from_numpy(low[self.obs_dim:])
        self.char_high = torch.from_numpy(high[self.obs_dim:])
        self.noise_obs = float(noise_obs)
        self.noise_act = float(noise_act)
        self.model_noise = float(model_noise)
        self.mode = mode

    @property
    def in_dim(self) -> int:
        return self.obs_dim + self.act_dim

    # ---- evidence ---------------------------------------------------------------------

    def prior_inputs(self, k: int) -> torch.Tensor:
        """Character inputs (K, 2N) at the centre of the box (the Jacobian's linearisation point)."""
        mu, sigma = self.space.prior_params()
        if self.mode == "sampled":
            sigma = np.zeros_like(sigma)
        c = torch.as_tensor(np.concatenate([mu, sigma]), dtype=torch.float32)
        return c.expand(k, -1)

    def groups(self, x: np.ndarray, mask: np.ndarray, decision: np.ndarray | None) -> DecisionGroups:
        """The per-decision evidence of windows ``x`` (B, L, D) (see :class:`DecisionGroups`)."""
        obs, act, count, window, index = decision_groups_np(x, mask, decision, self.obs_dim)
        return self.make_groups(obs, act, count, window, index, int(x.shape[0]))

    def make_groups(self, obs: np.ndarray, act: np.ndarray, count: np.ndarray, window: np.ndarray,
                    index: np.ndarray, batch: int) -> DecisionGroups:
        """:class:`DecisionGroups` from per-decision arrays: clips õ_k, computes v_k."""
        obs_t = torch.maximum(torch.minimum(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)),
                                            self.obs_high), self.obs_low)
        count = np.asarray(count, dtype=np.float64)
        var = np.full(act.shape, self.model_noise**2) + self.noise_act**2 / count[:, None]
        if self.noise_obs > 0 and len(obs):
            var += self.noise_obs**2 * self._jacobian_sq(obs_t).numpy()
        return DecisionGroups(obs_t, torch.from_numpy(np.asarray(act, dtype=np.float64)),
                              torch.from_numpy(var), torch.from_numpy(np.asarray(window, dtype=np.int64)),
                              torch.from_numpy(np.asarray(index, dtype=np.int64)),
                              torch.from_numpy(count), int(batch))

    def _jacobian_sq(self, obs: torch.Tensor) -> torch.Tensor:
        """``||∂Π_a/∂o||²`` per decision and action component, (K, A), at the prior character."""
        o = obs.clone().requires_grad_(True)
        with torch.enable_grad():
            a = self.actor(torch.cat([o, self.prior_inputs(len(o))], dim=1), deterministic=True)
            out = []
            for j in range(a.shape[1]):  # rows are independent: grad of the sum is per row
                (g,) = torch.autograd.grad(a[:, j].sum(), o, retain_graph=j + 1 < a.shape[1])
                out.append((g.double() ** 2).sum(dim=1))
        return torch.stack(out, dim=1).detach()

    # ---- likelihood -------------------------------------------------------------------

    def clip_character(self, c: torch.Tensor) -> torch.Tensor:
        """Character inputs clipped into the policy's input box (what it was trained on)."""
        return torch.maximum(torch.minimum(c, self.char_high), self.char_low)

    def actions(self, g: DecisionGroups, c_in: torch.Tensor) -> torch.Tensor:
        """Π(õ_k; c) for character inputs ``c_in`` of shape (..., K, 2N) -> (..., K, A)."""
        lead = c_in.shape[:-2]
        obs = g.obs.expand(*lead, *g.obs.shape)
        inp = torch.cat([obs, self.clip_character(c_in.float())], dim=-1)
        a = self.actor(inp.reshape(-1, inp.shape[-1]), deterministic=True)
        return a.reshape(*lead, len(g), self.act_dim)

    def loglik(self, g: DecisionGroups, c_in: torch.Tensor) -> torch.Tensor:
        """``log N(ā_k; Π(õ_k; c), v_k)`` summed over action components, (..., K) [nats]."""
        a = self.actions(g, c_in).double()
        r2 = (g.act - a) ** 2 / g.var
        return -0.5 * (r2 + torch.log(2.0 * math.pi * g.var)).sum(dim=-1)

    def character_inputs(self, c_mu: torch.Tensor, c_sigma: torch.Tensor | None) -> torch.Tensor:
        """Policy character inputs (..., 2N): (c_mu, c_sigma) or, in sampled mode, (c, 0)."""
        if c_sigma is None or self.mode == "sampled":
            c_sigma = torch.zeros_like(c_mu)
        return torch.cat([c_mu, c_sigma], dim=-1)


def segment_sum(values: torch.Tensor, seg: torch.Tensor, n_seg: int) -> torch.Tensor:
    """Sum (..., K) values into (..., n_seg) segments ``seg`` (K,) (differentiable)."""
    out = torch.zeros(*values.shape[:-1], n_seg, dtype=values.dtype)
    return out.index_add(values.dim() - 1, seg, values)


def decision_repeat(meta: dict[str, Any]) -> int:
    """Simulation steps per decision of a dataset, from its metadata [steps] (1 if unknown)."""
    step = float(meta.get("step_length_s") or 0.1)
    di = meta.get("decision_interval_s")
    return 1 if di is None else max(int(round(float(di) / step)), 1)


def decision_rows(steps: np.ndarray, starts: np.ndarray, repeat: int) -> np.ndarray:
    """Which rows of a :class:`~charsim.iin.data.TrajectorySet` are decisions, (rows,) bool.

    A row is a decision when its ``step`` is a multiple of ``repeat`` or it is its
    trajectory's first row (as in :class:`charsim.iin.relabel.Relabeller`).
    """
    dec = np.asarray(steps) % max(int(repeat), 1) == 0
    dec[np.asarray(starts, dtype=np.int64)] = True
    return dec
