"""Train an IIN on recorded trajectories (paper Algorithm 2).

Each batch: windows of ``length`` consecutive steps drawn at random from the training
trajectories, observer noise N(0, noise) added on the fly (a fresh draw every time the
window is used), per-step outputs averaged over the window, and the loss between the true
and the inferred character distribution of the configured family: cross-entropy
``H(p_true, q)`` (default; true c_sigma may be 0), KL (needs c_sigma > 0), or MSE on
(c_mu, c_sigma) for deterministic characters (paper Remark 3.2). The feed-forward IIN is
trained on single pairs (``length = 1``).

The split is by trajectory; validation windows and their noise are drawn once (seeded),
so the validation loss is comparable between epochs; the best epoch is kept (early
stopping after ``patience`` epochs without improvement).

Output directory: ``iin.pt`` (best weights), ``train.yaml`` (the config and data path),
``training.json`` (history, wall time, best validation metrics).
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

from charsim import seeding
from charsim.character import CharacterSpace
from charsim.config import load_model
from charsim.observer import add_pair_noise
from charsim.errors import ConfigError
from charsim.iin.data import TrajectorySet, read_pairs
from charsim.iin.model import STD_FLOOR, IINNet, IINSpec, prefix_readout, readout, save_iin

log = logging.getLogger(__name__)


class IINTrainConfig(BaseModel):
    """What ``charsim train iin`` runs."""

    model_config = ConfigDict(extra="forbid")

    arch: Literal["lstm", "ff"] = "lstm"
    """Network: ``lstm`` (many-to-many) or ``ff`` (one pair at a time)."""
    hidden: int = Field(64, ge=4, le=1024)
    """LSTM state / hidden layer width [units]."""
    layers: int = Field(1, ge=1, le=4)
    """LSTM layers (ff: hidden layers) [-]."""
    length: int | None = Field(None, ge=1)
    """Training window l_train [steps]; ``None`` = 200 for lstm, 1 for ff."""
    length_min: int | None = Field(None, ge=1)
    """If set, every batch draws its window length uniformly from [length_min, length]
    (the running average is then trained for short windows too); validation stays at
    ``length`` [steps]."""
    noise: float = Field(0.0, ge=0.0)
    """sigma_train: observer noise injected on the observations [normalised units]."""
    noise_action: float | None = Field(None, ge=0.0)
    """Noise on the actions [normalised units]; ``None`` = ``noise``."""
    loss: Literal["ce", "kl", "mse"] = "ce"
    """Training loss: cross-entropy, KL, or MSE of (c_mu, c_sigma)."""
    lr: float = Field(2e-3, gt=0.0)
    """Adam step size [-] (cosine-decayed to 5% over ``epochs``)."""
    batch: int = Field(64, ge=1)
    """Windows per gradient step [windows]."""
    epochs: int = Field(30, ge=1)
    """Maximum epochs [-]."""
    batches_per_epoch: int = Field(200, ge=1)
    """Gradient steps per epoch [-]."""
    patience: int = Field(6, ge=1)
    """Stop after this many epochs without a better validation loss [-]."""
    val_fraction: float = Field(0.1, gt=0.0, lt=1.0)
    """Share of trajectories held out for validation [-]."""
    val_windows: int = Field(1024, ge=1)
    """Validation windows (drawn once) [windows]."""
    seed: int = Field(0, ge=0)
    """Root seed (split, windows, noise, initial weights)."""
    threads: int = Field(1, ge=1)
    """torch CPU threads [-]."""
    max_minutes: float | None = Field(None, gt=0.0)
    """Stop after this much wall time [min] (the best epoch so far is kept)."""
    grad_clip: float = Field(1.0, gt=0.0)
    """Gradient norm clip [-]."""
    relabel: float = Field(0.0, ge=0.0, le=1.0)
    """Share of each batch whose actions are recomputed by the universal policy for a fresh
    random character (counterfactual relabelling, :mod:`charsim.iin.relabel`) [-]."""
    policy: str | None = None
    """Policy that drove the dataset, for ``relabel`` [default: the dataset's, else shipped]."""
    encoder: int = Field(0, ge=0, le=4)
    """LSTM only: per-step ReLU layers before the LSTM [-] (see :class:`IINSpec`)."""
    supervise: Literal["end", "every_step", "both"] = "end"
    """Where the loss is taken: on the running average at the end of each window only
    (``end``, the paper's Algorithm 2), or on the running average after every step of the
    window, averaged over the steps (``every_step``: each prefix is a shorter window, so one
    window trains every l from 1 to ``length`` — the estimate the online IIN reports after
    each new pair), or the sum of the two (``both``: every l is trained and the full window
    keeps the weight it has under ``end``). The validation loss uses the same rule;
    validation accuracy is always the end-of-window one."""
    prefix_weight: float = Field(0.0, ge=0.0, le=2.0)
    """With ``supervise`` ``every_step`` or ``both``: the loss on the estimate after t
    valid steps is weighted by t ** ``prefix_weight`` (0 = every prefix alike). The
    squared error of a good estimate falls about as 1/t, so under equal weights the short
    prefixes dominate the gradient; 1 gives every prefix about the same relative weight,
    0.5 is in between [-]."""
    readout: Literal["mean", "last"] = "mean"
    """How the estimate after t steps is read from the per-step outputs: their running
    average (``mean``, paper Algorithms 2 and 3) or the latest output (``last``, LSTM only;
    see :class:`~charsim.iin.model.IINSpec`). The losses (``supervise``) are taken on that
    estimate; the model remembers its readout."""
    policy_inputs: Literal[0, 1, 9] = 0
    """LSTM only, beyond the paper: give the net the residuals ã − Π(õ_d, c_j) of the
    universal policy ``policy`` at this many anchor characters (see
    :class:`~charsim.iin.model.IINSpec`): 0 = off, 1 = the box centre, 9 = the centre and
    the 8 corners of the inner box [a + 0.2 (b − a), a + 0.8 (b − a)]^N; c_sigma of every
    anchor at the middle of its range. Needs a dataset with charsim metadata (its
    decision interval) [-]."""
    init: str | None = None
    """Start from the weights of this saved IIN (a model directory or ``iin.pt``; fine-tuning)
    instead of random ones; its architecture must be the one this config builds [-]."""
    ema: float | None = Field(None, gt=0.0, lt=1.0)
    """If set, keep an exponential moving average of the weights (decay per gradient
    step, e.g. 0.999) and validate and save the averaged net: it averages out the
    gradient noise of the last steps (Polyak averaging) [-]."""
    decision_input: bool = False
    """Give the net the decision flag of every step (did the driver choose a new action
    here, or hold the last one?) as one more input; needs a dataset with charsim metadata
    (its decision interval) [-]."""

    @model_validator(mode="after")
    def _length(self) -> IINTrainConfig:
        if self.length is None:
            self.length = 200 if self.arch == "lstm" else 1
        if self.length_min is not None and self.length_min > self.length:
            raise ValueError(f"length_min={self.length_min} > length={self.length}; "
                             "need length_min <= length")
        if self.prefix_weight > 0 and self.supervise == "end":
            raise ValueError(f"prefix_weight={self.prefix_weight:g} needs supervise 'every_step' or "
                             "'both' (it weights the per-step losses), got supervise='end'")
        if self.policy_inputs and self.arch != "lstm":
            raise ValueError(f"policy_inputs={self.policy_inputs} needs arch 'lstm', got arch={self.arch!r}")
        if self.readout == "last" and self.arch != "lstm":
            raise ValueError(f"readout 'last' needs arch 'lstm', got arch={self.arch!r}")
        return self

    @property
    def window(self) -> int:
        assert self.length is not None
        return self.length


def load_iin_train_config(path: str | Path | None, **overrides: Any) -> IINTrainConfig:
    """Read a YAML training config (or defaults), then apply non-None ``overrides``.

    A ``data`` key (the dataset a saved ``train.yaml`` was trained on) is ignored."""
    return load_model(IINTrainConfig, path, "IIN training config", drop=("data",), **overrides)


def character_space_of(data: Path) -> dict[str, Any]:
    """The character section a dataset was generated with (from its metadata)."""
    from charsim.schema import read_metadata

    try:
        meta = read_metadata(data)
    except Exception:  # a parquet without our metadata: fall back to the defaults
        meta = {}
    ch = (meta.get("config") or {}).get("character") or {}
    return {k: ch[k] for k in ("family", "low", "high", "sigma_low", "sigma_high") if k in ch}


def decision_repeat_of(meta: dict[str, Any], data: Path | str = "dataset",
                       field: str = "decision_input") -> int:
    """Simulation steps per decision of a dataset, from its metadata (``field``: the
    training field that needs it, named in the error)."""
    try:
        return max(1, int(round(float(meta["decision_interval_s"]) / float(meta["step_length_s"]))))
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        raise ConfigError(f"{field} needs the dataset's decision interval; '{data}' has no "
                          "charsim metadata (decision_interval_s, step_length_s)") from None


def prefix_average(values: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Running average after every step: (B, T, K) values -> (B, T, K), entry t the mean of
    the valid (``mask`` (B, T)) steps up to and including t."""
    return prefix_readout(values, mask, "mean")


def window_loss(net: IINNet, x: torch.Tensor, mask: torch.Tensor, mu: torch.Tensor,
                sigma: torch.Tensor, loss: str,
                decision: torch.Tensor | None = None,
                supervise: str = "end",
                prefix_weight: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss, ĉ_mu of each window): the estimate of each window read from the per-step
    outputs by the net's readout (averaged over the valid steps, or the last one); the
    loss on that end-of-window estimate (``supervise="end"``), the mean over the valid
    steps of the loss on the estimate after each step (``"every_step"``), or the sum of
    the two (``"both"``); under ``"every_step"``/``"both"`` the loss after t valid steps
    weighs t ** ``prefix_weight`` in that mean."""
    m_t, s_t, _ = net(x, decision=decision)
    how = net.spec.readout
    m_hat = readout(m_t, mask, how)

    def value(m_p: torch.Tensor, s_p: torch.Tensor, tgt_mu: torch.Tensor, tgt_sig: torch.Tensor) -> torch.Tensor:
        if loss == "mse":
            return ((m_p - tgt_mu) ** 2).sum(-1) + ((s_p - tgt_sig) ** 2).sum(-1)
        dist = net.spec.space().dist
        if loss == "kl":
            return dist.torch_kl((tgt_mu, tgt_sig), (m_p, s_p)).sum(-1)
        return dist.torch_cross_entropy((tgt_mu, tgt_sig), (m_p, s_p)).sum(-1)

    total = m_hat.new_zeros(())
    if supervise in ("end", "both"):
        total = total + value(m_hat, readout(s_t, mask, how), mu, sigma).mean()
    if supervise in ("every_step", "both"):
        w = mask.to(m_t.dtype)
        if prefix_weight > 0:
            w = w * w.cumsum(dim=1).clamp_min(1.0) ** prefix_weight
        val = value(prefix_readout(m_t, mask, how), prefix_readout(s_t, mask, how),
                    mu.unsqueeze(1), sigma.unsqueeze(1))
        total = total + (val * w).sum() / w.sum().clamp_min(1.0)
    return total, m_hat


def feature_stats(ts: TrajectorySet, noise_obs: float, noise_act: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of the (noisy) training features, std floored at ``STD_FLOOR``."""
    x = ts.x
    mean = x.mean(axis=0, dtype=np.float64)
    var = x.var(axis=0, dtype=np.float64)
    var[: ts.obs_dim] += noise_obs**2
    var[ts.obs_dim:] += noise_act**2
    return mean.astype(np.float32), np.maximum(np.sqrt(var), STD_FLOOR).astype(np.float32)


def policy_mlp(policy: str | Path | None, n_in: int, n_out: int) -> dict[str, Any]:
    """The actor of a SAC ``policy.zip`` (``None``: the shipped one) as plain weights:
    ``{"layers": sizes, "weights": [(W, b), ...], "low", "high"}`` (its observation bounds).

    Raises:
        ConfigError: the actor is not an MLP from ``n_in`` inputs to ``n_out`` tanh actions.
    """
    from charsim.policy.controller import load_policy

    model = load_policy(policy)
    actor = model.policy.actor
    lin = [m for m in actor.latent_pi if isinstance(m, torch.nn.Linear)]
    others = [m for m in actor.latent_pi if not isinstance(m, (torch.nn.Linear, torch.nn.ReLU))]
    if not lin or others or not isinstance(actor.mu, torch.nn.Linear) or getattr(actor, "use_sde", False):
        raise ConfigError("policy_inputs need a SAC actor made of Linear and ReLU layers with a "
                          f"linear mean head (policy '{policy or 'shipped'}' has {actor})")
    lin.append(actor.mu)
    sizes = (lin[0].in_features, *(m.out_features for m in lin))
    if sizes[0] != n_in or sizes[-1] != n_out:
        raise ConfigError(f"policy '{policy or 'shipped'}' maps {sizes[0]} inputs to {sizes[-1]} "
                          f"actions; the dataset needs {n_in} -> {n_out}")
    return {"layers": tuple(int(v) for v in sizes),
            "weights": [(m.weight.detach().clone(), m.bias.detach().clone()) for m in lin],
            "low": torch.as_tensor(model.observation_space.low, dtype=torch.float32),
            "high": torch.as_tensor(model.observation_space.high, dtype=torch.float32)}


def set_policy(net: IINNet, pol: dict[str, Any]) -> None:
    """Copy the weights and bounds of :func:`policy_mlp` into ``net``'s frozen policy."""
    assert net.policy is not None
    with torch.no_grad():
        for m, (w, b) in zip([m for m in net.policy if isinstance(m, torch.nn.Linear)], pol["weights"]):
            m.weight.copy_(w)
            m.bias.copy_(b)
        net.policy_low.copy_(pol["low"])
        net.policy_high.copy_(pol["high"])


def anchor_characters(space: CharacterSpace, k: int) -> tuple[tuple[float, ...], ...]:
    """The ``k`` (1 or 9) anchor characters (c_mu, c_sigma) of ``policy_inputs``."""
    a, b = float(space.low), float(space.high)
    sig = 0.5 * (float(space.sigma_low) + float(space.sigma_high))
    n = space.n
    pts = [[0.5 * (a + b)] * n]
    if k == 9:
        import itertools

        lv = (a + 0.2 * (b - a), a + 0.8 * (b - a))
        pts += [list(c) for c in itertools.product(lv, repeat=n)]
    return tuple(tuple(float(v) for v in p) + (sig,) * n for p in pts)


def _load_init(net: IINNet, init: str | Path) -> None:
    """Copy the weights of the saved IIN ``init`` into ``net`` (same architecture)."""
    from charsim.iin.model import load_iin

    src = load_iin(init)
    mine, theirs = asdict(net.spec), asdict(src.spec)
    diff = [k for k in mine if k not in ("obs_names", "action_names") and mine[k] != theirs.get(k)]
    if diff:
        shown = ", ".join(f"{k}={theirs.get(k)!r} (config: {mine[k]!r})" for k in diff)
        raise ConfigError(f"init model '{init}' has another architecture: {shown}; "
                          "use the config it was trained with")
    net.load_state_dict(src.state_dict())


def train_iin(data: str | Path, cfg: IINTrainConfig, out: str | Path,
              report: Callable[[dict[str, Any]], None] | None = None,
              overwrite: bool = False) -> dict[str, Any]:
    """Train an IIN on dataset ``data``; write ``out`` (see module docstring).

    Args:
        report: called after every gradient step with ``{"epoch", "batch", "loss"}`` and
            after every epoch with ``{"epoch", "val_loss", "val_accuracy", "best"}``.

    Returns:
        The training summary (also ``out/training.json``); ``"interrupted": true`` after
        Ctrl-C (the best weights so far are saved).
    """
    from charsim.io import check_out_dir, write_json, write_text

    data = Path(data)
    out = Path(out)
    check_out_dir(out, overwrite)
    ts = read_pairs(data)
    ch = character_space_of(data)
    if cfg.loss == "kl" and float(ts.sigma.min()) <= 0:
        raise ConfigError("loss 'kl' needs c_sigma > 0 for every trajectory, but the dataset has "
                          "c_sigma = 0 (deterministic characters); use loss 'ce' or 'mse'")
    from charsim.schema import read_metadata

    try:
        meta = read_metadata(data)
    except ConfigError:
        meta = {}
    repeat = 0
    if cfg.decision_input or cfg.policy_inputs:
        repeat = decision_repeat_of(meta, data, "decision_input" if cfg.decision_input
                                    else f"policy_inputs: {cfg.policy_inputs}")
    pol = None
    anchors: tuple[tuple[float, ...], ...] = ()
    if cfg.policy_inputs:
        pol = policy_mlp(cfg.policy or ((meta.get("config") or {}).get("control") or {}).get("model"),
                         ts.obs_dim + 2 * ts.mu.shape[1], ts.act_dim)
        anchors = anchor_characters(CharacterSpace(**ch), cfg.policy_inputs)
    spec = IINSpec(arch=cfg.arch, obs_dim=ts.obs_dim, act_dim=ts.act_dim, hidden=cfg.hidden,
                   layers=cfg.layers, obs_names=tuple(meta.get("obs_names", ())),
                   action_names=tuple(meta.get("action_names", ())), decision_repeat=repeat,
                   encoder=cfg.encoder if cfg.arch == "lstm" else 0, readout=cfg.readout,
                   policy_layers=pol["layers"] if pol else (), policy_anchors=anchors, **ch)
    space = spec.space()
    if cfg.relabel > 0 and not meta:
        raise ConfigError(f"relabel needs a dataset with charsim metadata; '{data}' has none")
    train, val = ts.split(cfg.val_fraction, seed=int(seeding.stream(cfg.seed, "iin-split").integers(2**31)))
    na = cfg.noise if cfg.noise_action is None else cfg.noise_action
    x_mean, x_std = feature_stats(train, cfg.noise, na)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(seeding.torch_seed(cfg.seed))
    net = IINNet(spec, x_mean, x_std)
    if pol is not None:
        set_policy(net, pol)
    if cfg.init is not None:
        _load_init(net, cfg.init)
    ema_net: IINNet | None = None
    if cfg.ema is not None:
        ema_net = copy.deepcopy(net)
        ema_net.requires_grad_(False)
    relabeller = None
    if cfg.relabel > 0:
        from charsim.iin.relabel import relabeller_for

        relabeller = relabeller_for(data, train, meta, cfg.policy)
    k_relabel = int(round(cfg.relabel * cfg.batch))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    total = cfg.epochs * cfg.batches_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: 0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(k / total, 1.0))))
    rng = seeding.stream(cfg.seed, "iin-windows")
    gen = torch.Generator().manual_seed(seeding.torch_seed(cfg.seed) % 2**63)
    # validation windows and noise drawn once
    # A window wider than every trajectory is padding past the end (masked): its arrays are
    # cut to the longest trajectory, the same windows (--length 100000 filled 24 GB before)
    train_longest = int(train.lengths.max())
    vidx, vmask, vtraj = val.sample_index(seeding.stream(cfg.seed, "iin-val"), cfg.val_windows,
                                          min(cfg.window, int(val.lengths.max())))
    vx, vmu, vsig = val.x[vidx], val.mu[vtraj], val.sigma[vtraj]
    tflags = train.decision_flags(repeat) if repeat else None
    vdec_t = torch.from_numpy(val.decision_flags(repeat)[vidx]) if repeat else None
    vgen = torch.Generator().manual_seed(1234567 + cfg.seed)
    vx_t = add_pair_noise(torch.from_numpy(vx), ts.obs_dim, cfg.noise, na, vgen)
    vmask_t = torch.from_numpy(vmask)
    vmu_t = torch.from_numpy(vmu).float()
    vsig_t = torch.from_numpy(vsig).float()
    prior = space.prior_mean()
    prior_acc = float(np.mean(space.accuracy(vmu, np.broadcast_to(prior, vmu.shape))))

    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "train.yaml", yaml.safe_dump(
        {"data": str(data), **cfg.model_dump(mode="json")}, sort_keys=False))
    history: list[dict[str, Any]] = []
    best = {"val_loss": float("inf"), "epoch": -1, "val_accuracy": None}
    best_state: dict[str, torch.Tensor] | None = None
    t0 = time.time()
    interrupted = False
    stale = 0
    stopped = "epochs"
    try:
        for epoch in range(cfg.epochs):
            net.train()
            losses = []
            for b in range(cfg.batches_per_epoch):
                ln = cfg.window if cfg.length_min is None else int(rng.integers(cfg.length_min, cfg.window + 1))
                idx, mask, traj = train.sample_index(rng, cfg.batch, min(ln, train_longest))
                x, mu, sig = train.x[idx], train.mu[traj], train.sigma[traj]
                if relabeller is not None and k_relabel:
                    m2, s2 = space.sample_params(rng, k_relabel)
                    mu, sig = mu.copy(), sig.copy()
                    mu[:k_relabel], sig[:k_relabel] = m2, s2
                    x[:k_relabel, :, ts.obs_dim:] = relabeller.actions(idx[:k_relabel], m2, s2)
                xt = add_pair_noise(torch.from_numpy(x), ts.obs_dim, cfg.noise, na, gen)
                dec = torch.from_numpy(tflags[idx]) if tflags is not None else None
                loss, _ = window_loss(net, xt, torch.from_numpy(mask), torch.from_numpy(mu).float(),
                                      torch.from_numpy(sig).float(), cfg.loss, dec, cfg.supervise,
                                      cfg.prefix_weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
                opt.step()
                sched.step()
                if ema_net is not None:
                    with torch.no_grad():
                        for pe, pn in zip(ema_net.parameters(), net.parameters()):
                            pe.lerp_(pn, 1.0 - cfg.ema)
                losses.append(float(loss.detach()))
                if report is not None:
                    report({"epoch": epoch, "batch": b, "loss": losses[-1]})
            net.eval()
            judged = net if ema_net is None else ema_net
            judged.eval()
            with torch.inference_mode():
                vl, vm = window_loss(judged, vx_t, vmask_t, vmu_t, vsig_t, cfg.loss, vdec_t, cfg.supervise,
                                     cfg.prefix_weight)
            vacc = float(np.mean(space.accuracy(vmu, vm.numpy())))
            rec = {"epoch": epoch, "train_loss": float(np.mean(losses)), "val_loss": float(vl),
                   "val_accuracy": vacc, "wall_s": round(time.time() - t0, 1)}
            history.append(rec)
            if float(vl) < best["val_loss"]:
                best = {"val_loss": float(vl), "epoch": epoch, "val_accuracy": vacc}
                best_state = {k: v.detach().clone() for k, v in judged.state_dict().items()}
                save_iin(judged, out, extra={"epoch": epoch})
                stale = 0
            else:
                stale += 1
            if report is not None:
                report({**rec, "best": best})
            if epoch + 1 == cfg.epochs:  # every epoch ran: nothing else stopped it
                break
            if stale >= cfg.patience:
                stopped = "early stopping"
                break
            if cfg.max_minutes is not None and time.time() - t0 > 60 * cfg.max_minutes:
                stopped = "max_minutes"
                break
    except KeyboardInterrupt:
        interrupted = True
        stopped = "interrupted"
        log.info("interrupted in epoch %d; keeping the best epoch so far", len(history))  # the CLI says it
    if best_state is None:  # interrupted before the first epoch ended: save what there is
        save_iin(net if ema_net is None else ema_net, out, extra={"epoch": None})
    else:
        net.load_state_dict(best_state)
    summary = {
        "data": str(data),
        "arch": cfg.arch,
        "trajectories": {"train": len(train), "val": len(val)},
        "rows": {"train": train.rows, "val": val.rows},
        "epochs_run": len(history),
        "stopped": stopped,
        "interrupted": interrupted,
        "best_epoch": best["epoch"],
        "val_loss": best["val_loss"] if best["epoch"] >= 0 else None,
        "val_accuracy": best["val_accuracy"],
        "val_prior_accuracy": prior_acc,
        "wall_time_s": round(time.time() - t0, 1),
        "seed": cfg.seed,
        "torch_threads": cfg.threads,
        "history": history,
    }
    write_json(out / "training.json", summary)
    return summary
