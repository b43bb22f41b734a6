"""Offline inference and held-out evaluation of an IIN on recorded trajectories.

:func:`infer_frame` runs every trajectory of a dataset through the network from its first
step (what the online IIN does live) and returns one row per vehicle and step with the
running-average estimates. :func:`evaluate` draws ``n`` windows of ``l`` steps from
held-out trajectories and scores the estimate at each window's end: the paper's accuracy
1 - ||c_mu - ĉ_mu||^2 / N, the MSE against the prior-mean guess, R^2 per component and the
c_sigma error.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import torch

from charsim import schema, seeding
from charsim.iin.data import TrajectorySet, checked_pairs
from charsim.iin.model import IINNet, check_compatible, readout
from charsim.observer import add_pair_noise


def noisy_copy(ts: TrajectorySet, sigma_obs: float, sigma_act: float | None, seed: int) -> np.ndarray:
    """The set's pairs with observer noise added (seeded), float32 (rows, D)."""
    return add_pair_noise(ts.x, ts.obs_dim, sigma_obs, sigma_act, seeding.stream(seed, "infer-noise"))


def infer_sequences(net: IINNet, ts: TrajectorySet, x: np.ndarray | None = None,
                    window: int | None = None, batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """The estimate after every row of ``ts`` (trajectories from their start): the running
    average of the per-step outputs, or the output itself for a ``readout="last"`` net.

    Args:
        x: pairs to use instead of ``ts.x`` (e.g. a :func:`noisy_copy`).
        window: average only the last ``window`` per-step outputs (``mean`` readout only).

    Returns:
        (ĉ_mu, ĉ_sigma), each (rows, N), aligned with ``ts`` rows.
    """
    check_compatible(net, ts.obs_dim, ts.act_dim)
    last = net.spec.readout == "last"
    if last and window is not None:
        raise ValueError(f"window={window} averages the last per-step outputs, but this IIN reads "
                         "its estimate from the latest output (readout 'last'); use window=None")
    x = checked_pairs(ts.x if x is None else x, "IIN inference")
    n = net.n
    mu_out = np.zeros((len(x), n))
    sg_out = np.zeros((len(x), n))
    order = np.argsort(ts.lengths, kind="stable")
    flags = ts.decision_flags(net.spec.decision_repeat) if net.spec.uses_decisions else None
    with torch.inference_mode():
        for k in range(0, len(order), batch):
            which = order[k:k + batch]
            L = int(ts.lengths[which].max())
            idx, mask = ts.window_index(which, np.zeros(len(which), dtype=np.int64), L)
            dec = torch.from_numpy(flags[idx]) if flags is not None else None
            mu_t, sg_t, _ = net(torch.from_numpy(x[idx]), decision=dec)
            vals = torch.cat([mu_t, sg_t], dim=-1).double()
            csum = torch.cumsum(vals, dim=1)
            steps = torch.arange(1, L + 1, dtype=torch.float64)[None, :, None]
            if last:
                avg = vals
            elif window is None:
                avg = csum / steps
            else:
                lag = torch.zeros_like(csum)
                lag[:, window:] = csum[:, :-window]
                avg = (csum - lag) / steps.clamp(max=window)
            avg_np = avg.numpy()
            m = mask
            rows = idx[m]
            mu_out[rows] = avg_np[m][:, :n]
            sg_out[rows] = avg_np[m][:, n:]
    return mu_out, sg_out


def infer_frame(net: IINNet, ts: TrajectorySet, noise: float = 0.0, noise_action: float | None = None,
                seed: int = 0, window: int | None = None) -> pd.DataFrame:
    """One row per vehicle and step: traj_id, vehicle_id, step, c_mu_hat_*, c_sigma_hat_*."""
    x = noisy_copy(ts, noise, noise_action, seed)
    mu, sg = infer_sequences(net, ts, x, window=window)
    traj_row = np.repeat(np.arange(len(ts)), ts.lengths)
    df = pd.DataFrame({
        "traj_id": ts.traj_id[traj_row].astype(np.int64),
        "vehicle_id": ts.vehicle_id[traj_row].astype(str),
        "step": ts.steps.astype(np.int64),
    })
    for j, c in enumerate(schema.mu_hat_cols(net.n)):
        df[c] = mu[:, j]
    for j, c in enumerate(schema.sigma_hat_cols(net.n)):
        df[c] = sg[:, j]
    return df


def window_estimates(net: IINNet, x: np.ndarray, mask: np.ndarray | None = None,
                     chunk: int = 256, decision: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Estimates at the end of each window (B, L, D), read from the per-step outputs by the
    net's readout (their average, or the last valid one).

    ``decision`` (B, L): the decision flags, for a net that takes them."""
    x = checked_pairs(x, "IIN inference")
    mus, sgs = [], []
    if net.spec.uses_decisions and decision is None:
        raise ValueError("this IIN takes decision flags; pass decision (B, L)")
    with torch.inference_mode():
        for k in range(0, len(x), chunk):
            xt = torch.from_numpy(np.ascontiguousarray(x[k:k + chunk]))
            m = None if mask is None else torch.from_numpy(mask[k:k + chunk])
            dec = (torch.from_numpy(np.ascontiguousarray(decision[k:k + chunk]))
                   if net.spec.uses_decisions else None)
            mu_t, sg_t, _ = net(xt, decision=dec)
            mus.append(readout(mu_t, m, net.spec.readout).numpy())
            sgs.append(readout(sg_t, m, net.spec.readout).numpy())
    return np.concatenate(mus).astype(np.float64), np.concatenate(sgs).astype(np.float64)


def score(space: Any, mu: np.ndarray, mu_hat: np.ndarray, sigma: np.ndarray | None = None,
          sigma_hat: np.ndarray | None = None) -> dict[str, Any]:
    """Accuracy (mean, std, mean +- 3 std), MSE vs the prior-mean guess, R^2 per component."""
    acc = space.accuracy(mu, mu_hat)
    prior = np.broadcast_to(space.prior_mean(), mu.shape)
    mse = float(np.mean((mu_hat - mu) ** 2))
    mse_prior = float(np.mean((prior - mu) ** 2))
    sst = ((mu - mu.mean(axis=0)) ** 2).sum(axis=0)
    r2 = 1.0 - ((mu_hat - mu) ** 2).sum(axis=0) / np.maximum(sst, 1e-12)
    out: dict[str, Any] = {
        "n": int(len(mu)),
        "accuracy_mean": float(acc.mean()),
        "accuracy_std": float(acc.std()),
        "prior_accuracy_mean": float(space.accuracy(mu, prior).mean()),
        "mse": mse,
        "mse_prior": mse_prior,
        "mse_ratio": mse / mse_prior if mse_prior > 0 else None,
        "r2": [float(v) for v in r2],
        "mse_per_component": [float(v) for v in np.mean((mu_hat - mu) ** 2, axis=0)],
    }
    # the magnitude direction: error of the mean component (the (1,1,1) axis)
    out["mse_along_111"] = float(np.mean((mu_hat.mean(axis=1) - mu.mean(axis=1)) ** 2))
    out["mse_along_111_prior"] = float(np.mean((prior.mean(axis=1) - mu.mean(axis=1)) ** 2))
    if sigma is not None and sigma_hat is not None:
        ps = np.broadcast_to(space.prior_params().sigma, sigma.shape)
        out["sigma_mae"] = float(np.mean(np.abs(sigma_hat - sigma)))
        out["sigma_mae_prior"] = float(np.mean(np.abs(ps - sigma)))
        out["sigma_mse"] = float(np.mean((sigma_hat - sigma) ** 2))
        out["sigma_mse_prior"] = float(np.mean((ps - sigma) ** 2))
    return out


def evaluate(net: IINNet, ts: TrajectorySet, lengths: list[int], n: int = 2000,
             noise: float = 0.0, noise_action: float | None = None, seed: int = 0) -> list[dict[str, Any]]:
    """Score ``n`` random windows of each length (full windows only) at test noise ``noise``.

    Returns one dict per length: ``l`` and the :func:`score` fields.
    """
    check_compatible(net, ts.obs_dim, ts.act_dim)
    space = net.spec.space()
    na = noise if noise_action is None else noise_action
    flags = ts.decision_flags(net.spec.decision_repeat) if net.spec.uses_decisions else None
    res = []
    for ln in lengths:
        rng = seeding.stream(seed, f"iin-eval-{ln}")
        idx, mask, traj = ts.sample_index(rng, n, ln, min_length=ln)
        x, mu, sigma = ts.x[idx], ts.mu[traj], ts.sigma[traj]
        dec = flags[idx] if flags is not None else None
        gen = torch.Generator().manual_seed(seeding.torch_seed(seed) % 2**63 + ln)
        xt = add_pair_noise(torch.from_numpy(x), ts.obs_dim, noise, na, gen).numpy()
        m_hat, s_hat = window_estimates(net, xt, mask, decision=dec)
        res.append({"l": int(ln), "noise": float(noise), **score(space, mu, m_hat, sigma, s_hat)})
    return res
