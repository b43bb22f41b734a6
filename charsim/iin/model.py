"""The Instant Inference Network (paper section 3): LSTM and feed-forward variants.

Input per step: the observer's noisy pair x_t = (õ_t, ã_t) (``obs_dim + act_dim``
features), standardised with the training data's mean and std (stored in the model).
Output per step: (ĉ_mu,t, ĉ_sigma,t), ĉ_mu,t in the character box [a, b] (scaled
sigmoid), ĉ_sigma,t > 0 (softplus + 1e-3; for families whose sigma is derived from mu, e.g.
Poisson, the derived value). The estimate after t steps is the running average of the
per-step outputs (paper Algorithm 3, ``readout="mean"``) or, for an LSTM trained so, its
latest per-step output (``readout="last"``, see :class:`IINSpec`); the LSTM carries its
hidden state between steps, the feed-forward variant sees one pair at a time (paper
"Proposed (Feedforward)").

A saved model (:func:`save_iin` / :func:`load_iin`) is one ``iin.pt`` file holding only
tensors and plain values (loaded with ``weights_only=True``): the weights, the
architecture, the normalisation, the character space and the obs/action names it was
trained for.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from charsim.character import CharacterSpace
from charsim.errors import CharsimError, ModelError

FORMAT = "charsim-iin/1"
MODEL_FILE = "iin.pt"
SIGMA_MIN = 1e-3  # [-] floor of the inferred c_sigma: the divergences need sigma > 0
STD_FLOOR = 0.05  # [normalised units] floor of a feature's std (constant features)

Arch = Literal["lstm", "ff"]
Readout = Literal["mean", "last"]
READOUTS = ("mean", "last")


@dataclass(frozen=True)
class IINSpec:
    """Architecture and interface of an IIN (what a saved model must reproduce).

    Attributes:
        arch: ``lstm`` (many-to-many, carries state) or ``ff`` (one pair at a time).
        obs_dim: observation features [-]; act_dim: action components [-].
        hidden: width of the LSTM state / feed-forward layers [units].
        layers: LSTM layers (ff: hidden layers) [-].
        family, low, high, sigma_low, sigma_high: the character space it infers.
        obs_names, action_names: the feature names it was trained on.
        decision_repeat: 0, or the simulation steps per driver decision of the data it
            was trained on [steps]; then the net gets one more input per step, the flag
            d_t = 1 where the driver chose a new action (``step % repeat == 0`` or its
            first step) and 0 where it held the previous one. The observer knows the
            decision schedule (it is part of the universal policy it models), and the
            flag tells the net which pairs (o_t, a_t) are a choice made from o_t.
        encoder: LSTM only: ReLU layers of width ``hidden`` applied to every step's input
            before the LSTM [-] (0 = the input goes straight into the LSTM, as in the paper).
            Inverting the policy at one step is a nonlinear map, which the LSTM's linear
            input gates learn slowly; the per-step encoder gives it one.
        readout: how the per-step outputs make the estimate after t steps: ``mean``, their
            running average (paper Algorithm 3), or ``last`` (LSTM only), the output at
            step t itself. The LSTM's output at t already depends on every pair up to t;
            averaging it with the outputs of the first steps, made on a few pairs, drags
            the estimate of a long window towards what the first pairs said (the outputs
            are bounded to the box, so the net cannot undo that). Same network, same cost.
        policy_layers, policy_anchors: policy inputs (beyond the paper; empty = off). The
            universal policy Π (an MLP of these layer sizes, ReLU between, tanh-squashed
            deterministic action: a SAC actor's) is part of the net, frozen; every step the
            net gets besides (õ_t, ã_t) the residuals ã_t − Π(õ_d, c_j) at the K anchor
            characters c_j = (c_mu, c_sigma) of ``policy_anchors``, õ_d the observation at
            the last decision step (the action held since; the first step the net sees
            counts as one). The meta-agent knows Π — IRC inverts it — and at the true
            character the residual is 0 at every step, so the net need not learn the
            policy to read the character. Needs decision flags (``decision_repeat``); the
            policy runs once per decision, not per step. The state carries the held
            actions: (h, c, p), p of shape (B, K · act_dim).
    """

    arch: Arch = "lstm"
    obs_dim: int = 20
    act_dim: int = 2
    hidden: int = 64
    layers: int = 1
    family: str = "truncnorm"
    low: float = 0.0
    high: float = 1.0
    sigma_low: float = 0.0
    sigma_high: float = 0.2
    obs_names: tuple[str, ...] = field(default_factory=tuple)
    action_names: tuple[str, ...] = field(default_factory=tuple)
    decision_repeat: int = 0
    encoder: int = 0
    readout: Readout = "mean"
    policy_layers: tuple[int, ...] = ()
    policy_anchors: tuple[tuple[float, ...], ...] = ()

    def __post_init__(self) -> None:
        if self.readout not in READOUTS:
            raise ModelError(f"IIN readout {self.readout!r}; valid: {', '.join(READOUTS)}")
        if self.uses_policy:
            n2 = 2 * self.space().n
            if self.arch != "lstm" or self.decision_repeat <= 0:
                raise ModelError("IIN policy inputs need arch 'lstm' and decision flags "
                                 f"(decision_repeat > 0), got arch={self.arch!r}, "
                                 f"decision_repeat={self.decision_repeat}")
            if len(self.policy_layers) < 2 or self.policy_layers[0] != self.obs_dim + n2 \
                    or self.policy_layers[-1] != self.act_dim:
                raise ModelError(f"IIN policy_layers {list(self.policy_layers)}: need "
                                 f"[{self.obs_dim + n2}, ..., {self.act_dim}] (observation + "
                                 "character inputs, ..., action outputs)")
            if any(len(a) != n2 for a in self.policy_anchors):
                raise ModelError(f"IIN policy_anchors need {n2} values each (c_mu, c_sigma)")
        if self.readout == "last" and self.arch != "lstm":
            raise ModelError(f"IIN readout 'last' needs arch 'lstm' (got {self.arch!r}): a "
                             "feed-forward IIN's output at a step knows only that step's pair")

    @property
    def in_dim(self) -> int:
        """Features of one pair (õ_t, ã_t) [-] (the decision flag is not counted)."""
        return self.obs_dim + self.act_dim

    @property
    def uses_decisions(self) -> bool:
        return self.decision_repeat > 0

    @property
    def uses_policy(self) -> bool:
        """Does the net get the policy residuals as inputs (see :class:`IINSpec`)?"""
        return len(self.policy_anchors) > 0

    @property
    def n_policy_inputs(self) -> int:
        """Extra per-step inputs from the policy: K anchors x act_dim residuals [-]."""
        return len(self.policy_anchors) * self.act_dim

    def space(self) -> CharacterSpace:
        return CharacterSpace(family=self.family, low=self.low, high=self.high,
                              sigma_low=self.sigma_low, sigma_high=self.sigma_high)


class IINNet(nn.Module):
    """Per-step character outputs from a sequence of pairs.

    ``forward(x, state)`` takes x of shape (B, T, in_dim) (raw noisy pairs, normalised
    inside) and returns (mu, sigma, state) with mu, sigma of shape (B, T, N). For the LSTM
    ``state`` is the (h, c) tuple of :class:`torch.nn.LSTM`; the feed-forward net ignores it.
    """

    def __init__(self, spec: IINSpec, x_mean: np.ndarray | None = None,
                 x_std: np.ndarray | None = None) -> None:
        super().__init__()
        self.spec = spec
        space = spec.space()
        self.n = space.n
        self.sigma_derived = space.dist.sigma_derived
        d = spec.in_dim
        self.register_buffer("x_mean", torch.as_tensor(
            np.zeros(d) if x_mean is None else x_mean, dtype=torch.float32).reshape(d))
        self.register_buffer("x_std", torch.as_tensor(
            np.ones(d) if x_std is None else x_std, dtype=torch.float32).reshape(d))
        self.register_buffer("low", torch.tensor(float(spec.low)))
        self.register_buffer("span", torch.tensor(float(spec.high - spec.low)))
        h = spec.hidden
        d_net = d + (1 if spec.uses_decisions else 0) + spec.n_policy_inputs
        self.policy: nn.Sequential | None = None
        if spec.uses_policy:
            sizes = spec.policy_layers
            mods_p: list[nn.Module] = []
            for i in range(len(sizes) - 1):
                mods_p.append(nn.Linear(sizes[i], sizes[i + 1]))
                if i < len(sizes) - 2:
                    mods_p.append(nn.ReLU())
            self.policy = nn.Sequential(*mods_p)
            self.policy.requires_grad_(False)
            self.register_buffer("anchors", torch.tensor(spec.policy_anchors, dtype=torch.float32))
            # the policy's observation-space bounds (its inputs are clipped to them)
            self.register_buffer("policy_low", torch.full((sizes[0],), -torch.inf))
            self.register_buffer("policy_high", torch.full((sizes[0],), torch.inf))
        if spec.arch == "lstm":
            pre: list[nn.Module] = []
            for i in range(spec.encoder):
                pre += [nn.Linear(d_net if i == 0 else h, h), nn.ReLU()]
            self.pre: nn.Module | None = nn.Sequential(*pre) if pre else None
            self.rnn: nn.LSTM | None = nn.LSTM(h if pre else d_net, h, num_layers=spec.layers,
                                               batch_first=True)
            self.enc: nn.Module | None = None
        elif spec.arch == "ff":
            self.pre = None
            self.rnn = None
            mods: list[nn.Module] = []
            for i in range(max(spec.layers, 1)):
                mods += [nn.Linear(d_net if i == 0 else h, h), nn.ReLU()]
            self.enc = nn.Sequential(*mods)
        else:
            raise ModelError(f"IIN arch {spec.arch!r}; valid: lstm, ff")
        self.head = nn.Sequential(nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 2 * self.n))

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.x_mean) / self.x_std

    def outputs(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Head: features (..., hidden) -> (mu, sigma), each (..., N), constrained."""
        # the head's layers called functionally: the same numbers as ``self.head(feat)``
        # without nn.Module's per-call dispatch (~10 us at B = 1, paid every online step)
        l1, l2 = self.head[0], self.head[2]
        z = nn.functional.linear(torch.relu(nn.functional.linear(feat, l1.weight, l1.bias)),
                                 l2.weight, l2.bias)
        mu = self.low + self.span * torch.sigmoid(z[..., : self.n])
        if self.sigma_derived:
            sigma = torch.sqrt(mu)
        else:
            sigma = nn.functional.softplus(z[..., self.n:]) + SIGMA_MIN
        return mu, sigma

    def policy_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """Π(o, c_j) at every anchor: obs (M, obs_dim) raw -> (M, K, act_dim)."""
        assert self.policy is not None
        k, od = len(self.anchors), self.spec.obs_dim
        lo, hi = self.policy_low, self.policy_high
        first = self.policy[0]
        with torch.no_grad():
            o = torch.maximum(torch.minimum(obs, hi[:od]), lo[:od])
            c = torch.maximum(torch.minimum(self.anchors, hi[od:]), lo[od:])
            # first layer split: W_o o (once per row) + W_c c_j (once per anchor)
            z = (o @ first.weight[:, :od].T + first.bias).unsqueeze(-2) + c @ first.weight[:, od:].T
            for m in list(self.policy)[1:]:
                z = m(z)
            return torch.tanh(z).reshape(len(obs), k, -1)

    def _policy_residuals(self, x: torch.Tensor, decision: torch.Tensor,
                          held: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(residuals (B, T, K·A), held actions after the last step (B, K·A)) for a window
        x (B, T, in_dim); ``held`` the actions held before it (``None``: its first step
        counts as a decision)."""
        b, t = x.shape[:2]
        od = self.spec.obs_dim
        dec = decision.to(torch.bool).reshape(b, t).clone()
        if held is None:
            dec[:, 0] = True
        ka = self.spec.n_policy_inputs
        acts = x.new_zeros(b, t, ka)
        if bool(dec.any()):
            acts[dec] = self.policy_actions(x[..., :od][dec]).reshape(-1, ka)
        steps = torch.arange(t).expand(b, t)
        last = torch.where(dec, steps, torch.full_like(steps, -1)).cummax(dim=1).values
        h = torch.gather(acts, 1, last.clamp_min(0).unsqueeze(-1).expand(b, t, ka))
        if held is not None:
            h = torch.where((last < 0).unsqueeze(-1), held.reshape(b, 1, ka), h)
        a = x[..., od:].repeat(1, 1, len(self.anchors))
        return a - h, h[:, -1]

    def forward(self, x: torch.Tensor, state: Any = None,
                decision: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, Any]:
        """x (B, T, in_dim) raw pairs; ``decision`` (B, T) flags, needed iff
        ``spec.decision_repeat > 0`` (see :class:`IINSpec`). For a net with policy inputs
        the state is (h, c, p) (p: the held policy actions, see :class:`IINSpec`)."""
        z = self.normalise(x)
        if self.spec.uses_decisions:
            if decision is None:
                raise ValueError("this IIN was trained with decision flags; pass decision (B, T)")
            z = torch.cat([z, torch.as_tensor(decision).to(z.dtype).reshape(*z.shape[:-1], 1)], dim=-1)
        held = None
        if self.policy is not None:
            assert decision is not None
            if state is not None:
                state, held = (state[0], state[1]), state[2]
            res, held = self._policy_residuals(x, torch.as_tensor(decision), held)
            z = torch.cat([z, res], dim=-1)
        if self.rnn is not None:
            if self.pre is not None:
                z = self.pre(z)
            feat, state = self.rnn(z, state)
            if held is not None:
                state = (state[0], state[1], held)
        else:
            assert self.enc is not None
            feat = self.enc(z)
        mu, sigma = self.outputs(feat)
        return mu, sigma, state


    def step(self, x_t: torch.Tensor, state: Any = None,
             decision: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, Any]:
        """One step of :meth:`forward` for x_t (B, in_dim): (mu, sigma) (B, N) and the state.

        The same numbers as ``forward(x_t[:, None], state)`` with the LSTM unrolled as
        ``torch.lstm_cell`` per layer: at B = 1 one cell call costs ~20 us against ~115 us
        for ``nn.LSTM`` on a length-1 sequence (its per-call set-up), which is what the
        online observer pays every step. ``state`` has :class:`torch.nn.LSTM`'s layout.
        """
        z = self.normalise(x_t)
        if self.spec.uses_decisions:
            if decision is None:
                raise ValueError("this IIN was trained with decision flags; pass decision (B,)")
            z = torch.cat([z, torch.as_tensor(decision).to(z.dtype).reshape(len(z), 1)], dim=-1)
        held = None
        if self.policy is not None:
            assert decision is not None
            p_old = None
            if state is not None:
                state, p_old = (state[0], state[1]), state[2]
            res, held = self._policy_residuals(x_t[:, None], torch.as_tensor(decision).reshape(-1, 1), p_old)
            z = torch.cat([z, res[:, 0]], dim=-1)
        if self.rnn is None:
            assert self.enc is not None
            mu, sigma = self.outputs(self.enc(z))
            return mu, sigma, state
        if self.pre is not None:
            z = self.pre(z)
        rnn = self.rnn
        if state is None:
            zeros = z.new_zeros(rnn.num_layers, len(z), rnn.hidden_size)
            state = (zeros, zeros)
        hs, cs = [], []
        for k in range(rnn.num_layers):
            w = [getattr(rnn, f"{n}_l{k}") for n in ("weight_ih", "weight_hh")]
            b = [getattr(rnn, f"{n}_l{k}") for n in ("bias_ih", "bias_hh")] if rnn.bias else [None, None]
            h, c = torch.lstm_cell(z, (state[0][k], state[1][k]), w[0], w[1], b[0], b[1])
            hs.append(h)
            cs.append(c)
            z = h
        mu, sigma = self.outputs(z)
        if len(hs) == 1:  # a view instead of a copy
            new: tuple[torch.Tensor, ...] = (hs[0].unsqueeze(0), cs[0].unsqueeze(0))
        else:
            new = (torch.stack(hs), torch.stack(cs))
        return mu, sigma, new if held is None else (*new, held)


def running_average(values: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over the time axis of (B, T, K) values, counting only ``mask`` (B, T) steps."""
    if mask is None:
        return values.mean(dim=1)
    m = mask.to(values.dtype).unsqueeze(-1)
    return (values * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)


def last_valid(values: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """(B, T, K) values at each row's last ``mask`` (B, T) step (zeros where none is)."""
    if mask is None:
        return values[:, -1]
    m = mask.to(torch.bool)
    t = torch.arange(m.shape[1], device=values.device).expand_as(m)
    last = torch.where(m, t, torch.full_like(t, -1)).max(dim=1).values  # (B,)
    out = values[torch.arange(len(values), device=values.device), last.clamp_min(0)]
    return torch.where((last >= 0)[:, None], out, torch.zeros_like(out))


def readout(values: torch.Tensor, mask: torch.Tensor | None = None,
            how: Readout = "mean") -> torch.Tensor:
    """The estimate of each window from per-step outputs (B, T, K) -> (B, K)
    (:class:`IINSpec` ``readout``); windows are padded at their end (``mask``)."""
    return last_valid(values, mask) if how == "last" else running_average(values, mask)


def prefix_readout(values: torch.Tensor, mask: torch.Tensor | None = None,
                   how: Readout = "mean") -> torch.Tensor:
    """The estimate after every step (B, T, K): the running average up to step t
    (``mean``), or the output at t itself (``last``; padded steps are not meaningful)."""
    if how == "last":
        return values
    m = values.new_ones(values.shape[:2]) if mask is None else mask.to(values.dtype)
    m = m.unsqueeze(-1)
    return (values * m).cumsum(dim=1) / m.cumsum(dim=1).clamp_min(1.0)


def save_iin(net: IINNet, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Write ``net`` to ``path`` (a directory gets ``iin.pt``), atomically."""
    from charsim.io import atomic_path

    path = Path(path)
    if path.suffix != ".pt":
        path = path / MODEL_FILE
    spec = asdict(net.spec)
    spec["obs_names"] = list(spec["obs_names"])
    spec["action_names"] = list(spec["action_names"])
    spec["policy_layers"] = list(spec["policy_layers"])
    spec["policy_anchors"] = [list(a) for a in spec["policy_anchors"]]
    blob = {"format": FORMAT, "spec": spec, "state_dict": net.state_dict(), "extra": extra or {}}
    with atomic_path(path, suffix=".pt") as tmp, open(tmp, "wb") as fh:
        # a file object, not the path: torch names the archive's records after a path's
        # file name (here the random temporary one), so the same net made different files
        torch.save(blob, fh)
    return path


def resolve_model_path(path: str | Path) -> Path:
    """A model directory or ``iin.pt`` file -> the file; a clear error if it is missing."""
    p = Path(path)
    f = p / MODEL_FILE if p.is_dir() else p
    if not f.exists():
        hint = f" (no {MODEL_FILE} in that directory)" if p.is_dir() else ""
        raise ModelError(f"IIN model '{path}' not found{hint}; give a directory made by "
                         "'charsim train iin' or its iin.pt file")
    return f


def load_iin(path: str | Path) -> IINNet:
    """Load a saved IIN (eval mode, CPU).

    Raises:
        ModelError: the file is missing, is not an IIN saved by charsim, or is corrupt.
    """
    f = resolve_model_path(path)
    try:
        blob = torch.load(f, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a bad file
        raise ModelError(f"IIN model '{f}' cannot be read ({type(exc).__name__}); "
                         "is it an iin.pt written by 'charsim train iin'?") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ModelError(f"'{f}' is not a charsim IIN model (format {FORMAT} expected)")
    try:
        spec_d = dict(blob["spec"])
        spec_d["obs_names"] = tuple(spec_d.get("obs_names", ()))
        spec_d["action_names"] = tuple(spec_d.get("action_names", ()))
        spec_d["policy_layers"] = tuple(int(v) for v in spec_d.get("policy_layers", ()))
        spec_d["policy_anchors"] = tuple(tuple(float(v) for v in a) for a in spec_d.get("policy_anchors", ()))
        spec = IINSpec(**spec_d)
        net = IINNet(spec)
    except (KeyError, TypeError, ValueError) as exc:  # CharsimError subclasses pass through
        raise ModelError(f"IIN model '{f}' has a broken spec ({type(exc).__name__}: {exc})") from None
    except CharsimError as exc:
        raise ModelError(f"IIN model '{f}' has a broken spec: {exc}") from None
    try:
        net.load_state_dict(blob["state_dict"])
    except (RuntimeError, KeyError) as exc:
        raise ModelError(f"IIN model '{f}' does not match its own spec: {str(exc).splitlines()[0]}") from None
    net.extra = blob.get("extra", {})  # type: ignore[attr-defined]
    net.trained_noise = trained_noise(f)  # type: ignore[attr-defined]
    net.eval()
    return net


def noise_warning(net: IINNet, sigma_obs: float, sigma_act: float, option: str,
                  hint: str | None = None) -> str | None:
    """One line if the pairs' noise (``sigma_obs``, ``sigma_act``) is not the noise ``net``
    was trained at (when its files say it: :func:`trained_noise`); ``option``: where the
    user names another net; ``hint``: what to do instead, where no option names one."""
    noise = getattr(net, "trained_noise", None)
    here = (float(sigma_obs), float(sigma_act))
    if noise is None or all(abs(a - b) <= 1e-9 for a, b in zip(here, noise)):
        return None

    def text(v: tuple[float, float]) -> str:
        return f"{v[0]:g}" if v[0] == v[1] else f"{v[0]:g} (actions {v[1]:g})"

    return (f"observer noise {text(here)}, but the IIN was trained at noise {text(noise)}: its "
            f"accuracy at another noise can be far below its card's "
            f"({hint or f'give {option} a net trained at this noise'})")


def trained_noise(model_file: str | Path) -> tuple[float, float] | None:
    """The observer noise (on observations, on actions) an IIN was trained at, from the
    files beside its ``iin.pt``: ``train.yaml`` (what ``charsim train iin`` writes) or a
    model card's ``card.json`` (its ``train_config``); ``None`` where neither says."""
    import json

    import yaml

    d = Path(model_file).parent
    for name, read in (("train.yaml", yaml.safe_load),
                       ("card.json", lambda t: (json.loads(t) or {}).get("train_config"))):
        try:
            conf = read((d / name).read_text())
        except (OSError, ValueError, yaml.YAMLError, AttributeError):
            continue
        if not isinstance(conf, dict) or not isinstance(conf.get("noise"), int | float):
            continue
        obs = float(conf["noise"])
        act = conf.get("noise_action")
        return obs, (float(act) if isinstance(act, int | float) else obs)
    return None


def check_compatible(net: IINNet, obs_dim: int, act_dim: int, source: str = "data") -> None:
    """Raise a :class:`ModelError` if ``net`` was trained for another observation/action size."""
    s = net.spec
    if (s.obs_dim, s.act_dim) != (obs_dim, act_dim):
        raise ModelError(
            f"IIN model was trained for {s.obs_dim} observation + {s.act_dim} action features, "
            f"but the {source} has {obs_dim} + {act_dim}; retrain it on such data "
            "('charsim train iin')")


def shipped_iin_path(arch: Arch = "lstm") -> Path:
    """The IIN shipped with the package (``charsim/models/iin_<arch>/iin.pt``)."""
    from importlib import resources

    return Path(str(resources.files("charsim.models") / f"iin_{arch}" / MODEL_FILE))
