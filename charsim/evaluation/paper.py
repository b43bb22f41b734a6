"""Paper reproduction (``charsim eval paper``): Table 1 and Figures 2–5 of the IIN paper.

:func:`paper_report` writes one report directory::

    REPORT.md                  Table 1 (ours beside the paper's), goals, figures, notes
    fig2_robustness.png        accuracy over sigma_test for several sigma_train (l = 100)
    fig3_length.png            accuracy over l_test for several l_train (sigma = 0)
    fig4_true_vs_inferred.png  true vs inferred c_1..c_3, 3-std bands: LSTM, FF IIN, VI
    fig5_families.png          LSTM IIN on the gaussian, poisson and gamma families
    table1.{csv,parquet}       every Table 1 cell (accuracy mean/std/3 std/3 s.e., times)
    fig2_robustness.{csv,parquet}, fig3_length.{csv,parquet}, fig4_true_vs_inferred.{csv,parquet},
    fig5_families.{csv,parquet}  the numbers behind each figure (binned where plotted so)
    estimates.parquet          every single inference (true and inferred character)
    config.yaml, summary.json  the resolved configuration, the goals and file list
    models/                    the IINs the report trained (variants for Figures 2, 3, 5)

What is measured (choices the paper leaves open are fixed here and repeated in REPORT.md):

- Accuracy is the paper's ``1 − ||c_mu − ĉ_mu||² / N`` per inference; a cell is ``n``
  inferences on random windows of ``l`` steps from held-out trajectories (trajectories
  drawn uniformly, then a start where a full window fits); all methods see the same
  windows with the same noise draw. We report mean, std, ``mean ± 3 std`` (the paper's
  stated band) and ``3 s.e.`` (``3 std / sqrt(n)``; the paper's bands are as narrow as
  that).
- Single-point methods (feed-forward IIN, VI, l = 1) are scored on decision steps (where
  the driver chose the action it then held), so the pair (õ, ã) belongs together.
- Table 1 uses the test noise ``noise`` (default 0, as Figure 3); the likelihood methods are
  told the noise level, the IINs are trained for it (``sigma_train = noise``).
- Run time: ``s/inference`` is the wall time of one batched call over all ``n`` windows
  divided by ``n``; ``latency`` is the median wall time of one window inferred alone
  (B = 1), the paper's per-sample setting. Both on this machine's CPU, 1 torch thread
  unless the caller set more.
- Figures 2/3/5 need IINs trained with other ``sigma_train``, ``l_train`` and character
  families; the report trains them itself with one budget (``train`` base config +
  ``train_minutes``), generating the family datasets with :func:`charsim.datasets.generate`.

The directory is assembled under a temporary name and renamed at the end
(:func:`charsim.io.staged_dir`): an interrupted or failed run leaves nothing behind.
"""

from __future__ import annotations

import logging
import math
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from charsim import seeding
from charsim.character import CharacterSpace
from charsim.config import _format_validation_error
from charsim.errors import ConfigError
from charsim.estimators import IRC, VI, Estimator, IINEstimator, PolicyLikelihood
from charsim.estimators.likelihood import decision_repeat, decision_rows
from charsim.iin.data import TrajectorySet, read_pairs
from charsim.iin.model import IINNet, check_compatible, load_iin, shipped_iin_path
from charsim.iin.train import IINTrainConfig

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]
"""``progress(stage, done, total)``: called before each job [jobs]."""

#: Paper Table 1: (method, l) -> (accuracy mean, the ± value, complexity, run time [s]).
PAPER_TABLE1: dict[tuple[str, int], tuple[float, float]] = {
    ("Proposed (LSTM)", 10): (0.9564, 0.0017),
    ("Proposed (LSTM)", 100): (0.9621, 0.0007),
    ("Proposed (LSTM)", 200): (0.9633, 0.0006),
    ("IRC", 10): (0.7874, 0.0883),
    ("IRC", 100): (0.9441, 0.0451),
    ("IRC", 200): (0.9604, 0.0344),
    ("Proposed (Feedforward)", 1): (0.9533, 0.0019),
    ("VI", 1): (0.8900, 0.0022),
}
PAPER_RUNTIME_S = {"Proposed (LSTM)": 0.006, "IRC": 91.472, "Proposed (Feedforward)": 0.003, "VI": 0.004}
PAPER_COMPLEXITY = {"Proposed (LSTM)": "O(ld^2)", "IRC": "O(kld^2)", "Proposed (Feedforward)": "O(d^2)",
                    "VI": "O(d^2)", "VI (trajectory)": "O(kld^2)"}
#: Figure 5: the character box of each family (gamma/poisson need c_mu > 0).
FAMILY_BOX = {"gaussian": (0.0, 1.0), "poisson": (0.1, 1.0), "gamma": (0.1, 1.0), "truncnorm": (0.0, 1.0)}
SPEEDUP_GOAL = 1000.0
#: Table 1's note: the LSTM's run time "is based on a sample (200 samples = 1.153s)".
PAPER_LSTM_200_SAMPLES_S = 1.153


class PaperConfig(BaseModel):
    """What ``charsim eval paper`` runs (defaults: the full version; see :func:`quick_config`)."""

    model_config = ConfigDict(extra="forbid")

    quick: bool = False
    """Small version of everything (minutes); numbers are not comparable to the paper's."""
    n: int = Field(1000, ge=2)
    """Inferences per cell [windows] (the paper: 10^3)."""
    lengths: tuple[int, ...] = (10, 100, 200)
    """Table 1 window lengths l for the LSTM IIN and IRC [steps]."""
    noise: float = Field(0.0, ge=0.0)
    """Test noise sigma_test of Table 1 and Figures 3–5 [normalised units]."""
    figures: bool = True
    """Figures 2, 3 and 5 (they train ten IINs and generate family data); ``False``: Table 1
    and Figure 4 only (minutes), e.g. to compare the methods at another noise level."""
    sigma_train: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2)
    """Figure 2: training noise levels [normalised units]."""
    sigma_test: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2, 0.3)
    """Figure 2: test noise levels [normalised units]."""
    robust_length: int = Field(100, ge=1)
    """Figure 2: l_train = l_test [steps]."""
    l_train: tuple[int, ...] = (10, 50, 100, 200)
    """Figure 3: training window lengths [steps]."""
    l_test: tuple[int, ...] = (10, 50, 100, 200, 300)
    """Figure 3: test window lengths [steps]."""
    families: tuple[str, ...] = ("gaussian", "poisson", "gamma")
    """Figure 5: character families."""
    family_lengths: tuple[int, ...] = (100, 200)
    """Figure 5: test window lengths [steps]."""
    family_l_train: int = Field(200, ge=1)
    """Figure 5: l_train of the family IINs [steps]."""
    episodes: int = Field(60, ge=1)
    """Episodes of each generated training dataset (main data if no --train, families) [-]."""
    held_out_episodes: int = Field(20, ge=1)
    """Episodes of each generated held-out dataset [-]."""
    episode_s: float = Field(180.0, gt=0.0)
    """Simulated time per generated episode [s]."""
    density: tuple[float, ...] = (200.0, 400.0)
    """Arrival rates cycled over generated episodes [veh/h per entry]."""
    workers: int = Field(1, ge=1)
    """Processes generating datasets [-]."""
    train_minutes: float = Field(10.0, gt=0.0)
    """Wall-time budget of each IIN the report trains [min]."""
    irc_k: int = Field(100, ge=1)
    """IRC gradient-ascent iterations k [-]."""
    irc_lr: float = Field(0.1, gt=0.0)
    """IRC Adam step [logit units]."""
    irc_restarts: int = Field(1, ge=1)
    """IRC starting points [-]."""
    vi_k: int = Field(100, ge=1)
    """VI iterations [-]."""
    vi_samples: int = Field(4, ge=1)
    """VI Monte Carlo draws per iteration [-]."""
    mc_samples: int = Field(16, ge=1)
    """IRC Monte Carlo draws per iteration on sampled-mode data [-]."""
    model_noise: float = Field(0.05, gt=0.0)
    """Likelihood noise floor sigma_model of IRC and VI [normalised action units]."""
    latency_repeats: int = Field(20, ge=1)
    """Single-window (B = 1) timings per method and l [-]; the median is reported."""
    online_steps: int = Field(1000, ge=1)
    """Timed online updates (B = 1) per online method and l, over as many windows as that
    takes (the cost of one update does not depend on l, so every cell gets the same
    number of samples) [-]; the median is reported."""
    online_budget_s: float = Field(10.0, gt=0.0)
    """Stop timing one method's online updates once they took this long (VI refits per new
    pair, ~0.2 s each), after at least ``latency_repeats`` of them [s]."""
    bins: int = Field(10, ge=2)
    """Bins of the true c_mu in Figures 4 and 5 [-]."""
    seed: int = Field(0, ge=0)
    """Root seed: windows, noise, generated data, trained IINs."""

    @field_validator("lengths", "l_train", "l_test", "family_lengths")
    @classmethod
    def _lengths(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if not v or any(x < 1 for x in v):
            raise ValueError(f"need a non-empty list of lengths >= 1 steps, got {list(v)}")
        return tuple(sorted(set(v)))

    @field_validator("sigma_train", "sigma_test")
    @classmethod
    def _noises(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v or any(not math.isfinite(x) or x < 0 for x in v):
            raise ValueError(f"need a non-empty list of noise levels >= 0, got {list(v)}")
        return tuple(sorted(set(v)))

    @field_validator("families")
    @classmethod
    def _families(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        bad = [f for f in v if f not in FAMILY_BOX]
        if bad:
            raise ValueError(f"unknown family {bad[0]!r}; valid: {', '.join(sorted(FAMILY_BOX))}")
        return v


def quick_config(**overrides: Any) -> PaperConfig:
    """The ``--quick`` version: tiny data, seconds of training, n = 200 (a few minutes)."""
    base: dict[str, Any] = dict(
        quick=True, n=200, lengths=(10, 100, 200), sigma_train=(0.0, 0.1), sigma_test=(0.0, 0.1, 0.2),
        robust_length=50, l_train=(10, 50), l_test=(10, 50, 100), family_lengths=(50, 100),
        family_l_train=50, episodes=1, held_out_episodes=1, episode_s=60.0, density=(600.0,),
        train_minutes=0.5, irc_k=30, vi_k=30, vi_samples=2, mc_samples=4, latency_repeats=2, online_steps=50, bins=5)
    base.update({k: v for k, v in overrides.items() if v is not None})
    return make_config(base)


def make_config(data: dict[str, Any]) -> PaperConfig:
    """Validate a dict into a :class:`PaperConfig` (one-line :class:`ConfigError` if bad)."""
    try:
        return PaperConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc, "paper report")) from None


def quick_train_config(seed: int) -> IINTrainConfig:
    """The tiny IIN budget of ``--quick`` (seconds per network)."""
    return IINTrainConfig(hidden=16, epochs=2, batches_per_epoch=15, batch=16, val_windows=32,
                          patience=5, lr=5e-3, seed=seed)


# --------------------------------------------------------------------------------------
# windows and scoring
# --------------------------------------------------------------------------------------


class _Held:
    """A held-out dataset ready for evaluation: pairs, decisions, character space."""

    def __init__(self, path: Path, space: CharacterSpace | None = None) -> None:
        from charsim.datasets import read_metadata
        from charsim.iin.train import character_space_of

        self.path = path
        self.ts: TrajectorySet = read_pairs(path)
        try:
            self.meta = read_metadata(path)
        except ConfigError:
            self.meta = {}
        self.dec = decision_rows(self.ts.steps, self.ts.starts, decision_repeat(self.meta))
        self.space = space if space is not None else CharacterSpace(**character_space_of(path))
        self.mode = str(self.meta.get("mode", "expected"))

    def need(self, length: int, what: str) -> None:
        if int(self.ts.lengths.max()) < length:
            raise ConfigError(f"held-out dataset '{self.path}' has no trajectory of >= {length} steps "
                              f"(longest: {int(self.ts.lengths.max())}), needed for {what}; "
                              "generate longer episodes or lower the lengths")

    def windows(self, n: int, length: int, seed: int, noise: float, tag: str
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(noisy x (n, l, D), mask, decision, trajectory) of ``n`` seeded windows.

        ``length = 1``: single decision steps (trajectory uniform, then a decision row).
        """
        ts = self.ts
        rng = seeding.stream(seed, f"paper-windows-{tag}-{length}")
        if length == 1:
            traj = rng.integers(0, len(ts), size=n)
            rows = np.empty(n, dtype=np.int64)
            for i, t in enumerate(traj):
                cand = ts.starts[t] + np.flatnonzero(self.dec[ts.starts[t]:ts.starts[t] + ts.lengths[t]])
                rows[i] = cand[rng.integers(0, len(cand))]
            idx, mask = rows[:, None], np.ones((n, 1), dtype=bool)
        else:
            idx, mask, traj = ts.sample_index(rng, n, length, min_length=length)
        x = ts.x[idx]
        if noise > 0:
            nrng = seeding.stream(seed, f"paper-noise-{tag}-{length}-{noise}")
            x = x + nrng.standard_normal(x.shape, dtype=np.float32) * np.float32(noise)
        return x.astype(np.float32), mask, self.dec[idx], traj


def _stats(acc: np.ndarray) -> dict[str, float]:
    m, s = float(acc.mean()), float(acc.std())
    return {"accuracy_mean": m, "accuracy_std": s, "accuracy_3std": 3 * s,
            "accuracy_3se": 3 * s / math.sqrt(len(acc)), "n": int(len(acc))}


def _records(exp: str, method: str, held: _Held, traj: np.ndarray, mu_hat: np.ndarray,
             sigma_hat: np.ndarray, space: CharacterSpace, **cols: Any) -> pd.DataFrame:
    ts = held.ts
    d: dict[str, Any] = {"experiment": exp, "method": method, **cols,
                         "window": np.arange(len(traj)), "traj_id": ts.traj_id[traj].astype(np.int64)}
    for j in range(space.n):
        d[f"c_mu_{j + 1}"] = ts.mu[traj, j]
    for j in range(space.n):
        d[f"c_sigma_{j + 1}"] = ts.sigma[traj, j]
    for j in range(space.n):
        d[f"c_mu_hat_{j + 1}"] = mu_hat[:, j]
    for j in range(space.n):
        d[f"c_sigma_hat_{j + 1}"] = sigma_hat[:, j]
    d["accuracy"] = space.accuracy(ts.mu[traj], mu_hat)
    return pd.DataFrame(d)


def _latency(est: Estimator, x: np.ndarray, mask: np.ndarray, dec: np.ndarray, repeats: int) -> float:
    """Median wall time of one window inferred alone [s]."""
    times = []
    for i in range(min(repeats, len(x))):
        times.append(est.estimate(x[i:i + 1], mask[i:i + 1], dec[i:i + 1]).wall_s)
    return float(np.median(times))


def _online_update(est: Estimator, x: np.ndarray, mask: np.ndarray, dec: np.ndarray,
                   steps: int, budget_s: float = math.inf, min_steps: int = 1) -> tuple[float | None, int]:
    """Median wall time of one online update [s] and how many were timed: a new (õ, ã) pair
    of one vehicle in, the updated estimate out (``step`` at B = 1), over ``steps`` timed
    updates — the windows in turn from a fresh state each (and round again if they hold
    fewer steps) — or fewer once they took ``budget_s`` (at least ``min_steps``).

    ``(None, 0)`` for estimators without an online step (IRC and trajectory VI refit the
    whole window for a new estimate: their cost per new estimate is ``_latency``).
    """
    if not est.online or not mask.any():
        return None, 0
    times: list[float] = []
    i = 0
    spent = 0.0
    while len(times) < steps and (spent < budget_s or len(times) < min_steps):
        w = i % len(x)
        i += 1
        est.reset(1)
        for t in np.flatnonzero(mask[w])[: steps - len(times)]:
            t0 = time.perf_counter()
            est.step(x[w:w + 1, t], decision=dec[w:w + 1, t])
            dt = time.perf_counter() - t0
            times.append(dt)
            spent += dt
            if spent >= budget_s and len(times) >= min_steps:
                break
    return float(np.median(times)), len(times)


def _interleaved_speedup(online: Estimator, refit: Estimator, x: np.ndarray, mask: np.ndarray,
                         dec: np.ndarray, rounds: int, block: int) -> dict[str, float]:
    """IRC's time for one estimate over the LSTM's time for one online update, measured in
    turn so that both see the same machine: each round fits window i alone with ``refit``
    (B = 1), then times ``block`` online updates of ``online`` on window i's pairs; the
    ratio of the round's fit to the median of its updates, median over ``rounds`` rounds.

    A machine whose speed drifts over seconds (shared cores) moves both sides of a round
    together, where separately timed cells can land in different stretches.
    """
    ratios, fits, ups = [], [], []
    for r in range(rounds):
        i = r % len(x)
        steps = np.flatnonzero(mask[i])
        if not len(steps):
            continue
        fit = refit.estimate(x[i:i + 1], mask[i:i + 1], dec[i:i + 1]).wall_s
        times = []
        online.reset(1)
        for k in range(block):
            t = steps[k % len(steps)]
            if k and k % len(steps) == 0:
                online.reset(1)
            t0 = time.perf_counter()
            online.step(x[i:i + 1, t], decision=dec[i:i + 1, t])
            times.append(time.perf_counter() - t0)
        up = float(np.median(times))
        ratios.append(fit / up)
        fits.append(fit)
        ups.append(up)
    if not ratios:
        return {}
    return {"interleaved_speedup": float(np.median(ratios)), "interleaved_irc_s": float(np.median(fits)),
            "interleaved_update_s": float(np.median(ups)), "interleaved_rounds": len(ratios)}


def binned(df: pd.DataFrame, n_char: int, bins: int, low: float, high: float,
           by: list[str]) -> pd.DataFrame:
    """Mean and std of ĉ_mu_j per bin of the true c_mu_j (Figures 4, 5), long format."""
    edges = np.linspace(low, high, bins + 1)
    rows = []
    for key, g in df.groupby(by, sort=False):
        key = key if isinstance(key, tuple) else (key,)
        for j in range(1, n_char + 1):
            t, h = g[f"c_mu_{j}"].to_numpy(), g[f"c_mu_hat_{j}"].to_numpy()
            b = np.clip(np.digitize(t, edges) - 1, 0, bins - 1)
            for k in range(bins):
                sel = b == k
                if not sel.any():
                    continue
                rows.append({**dict(zip(by, key)), "component": j, "bin": k,
                             "true_mid": 0.5 * (edges[k] + edges[k + 1]), "true_mean": float(t[sel].mean()),
                             "inferred_mean": float(h[sel].mean()), "inferred_std": float(h[sel].std()),
                             "count": int(sel.sum())})
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------------------


def paper_report(out: str | Path, cfg: PaperConfig | None = None, *, train: str | Path | None = None,
                 held_out: str | Path | None = None, lstm: str | Path | None = None,
                 ff: str | Path | None = None, policy: str | Path | None = None,
                 train_config: IINTrainConfig | None = None, command: str | None = None,
                 progress: Progress | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Reproduce the paper's Table 1 and Figures 2–5 into the directory ``out``.

    Args:
        out: report directory; must not exist or be empty (unless ``overwrite``).
        cfg: what to run (default: the full :class:`PaperConfig`).
        train: dataset the variant IINs (and missing main IINs) are trained on; ``None``:
            generated (``cfg.episodes`` episodes, seed ``cfg.seed``).
        held_out: dataset every method is scored on (a seed not used in training);
            ``None``: generated (seed ``cfg.seed + 1``).
        lstm, ff: the LSTM / feed-forward IIN of Table 1 and Figure 4; ``None``: the
            shipped IIN (full mode, if it exists), else one trained on ``train``.
        policy: the universal policy for IRC/VI; ``None``: the held-out data's, else shipped.
        train_config: base config of every IIN the report trains (``arch``, ``length``,
            ``noise`` and the seed are set per variant; ``max_minutes`` = ``cfg.train_minutes``).
        command: the command line, recorded in REPORT.md.
        progress: ``progress(stage, done, total)`` before each job.
        overwrite: replace an existing ``out`` once the new report is complete.

    Returns:
        The summary (also ``summary.json``): goals, Table 1 rows, files, wall time.

    Raises:
        ConfigError / ModelError: bad input, found before any long work starts where
            possible; nothing is left on disk.
    """
    from charsim.io import check_out_dir, staged_dir

    cfg = cfg if cfg is not None else PaperConfig()
    out = Path(out)
    check_out_dir(out, overwrite)
    t0 = time.time()
    torch_threads = torch.get_num_threads()
    # -- validate the inputs before the first long job
    for p, what in ((train, "training dataset"), (held_out, "held-out dataset")):
        if p is not None and not Path(p).is_file():
            raise ConfigError(f"{what} '{p}' not found; make one with 'charsim data generate'")
    nets: dict[str, IINNet | None] = {}
    for arch, given in (("lstm", lstm), ("ff", ff)):
        if given is not None:
            nets[arch] = load_iin(given)
        elif not cfg.quick and shipped_iin_path(arch).is_file():  # type: ignore[arg-type]
            nets[arch] = load_iin(shipped_iin_path(arch))  # type: ignore[arg-type]
        else:
            nets[arch] = None
    for arch, net in nets.items():
        if net is not None and net.spec.arch != arch:
            raise ConfigError(f"--{arch} model is a '{net.spec.arch}' IIN; give a '{arch}' one")
    base_train = train_config if train_config is not None else (
        quick_train_config(cfg.seed) if cfg.quick else IINTrainConfig())
    if held_out is not None:  # readable, with pairs, characters and long enough trajectories
        h0 = _Held(Path(held_out))
        h0.need(max(cfg.lengths), "Table 1")
        if cfg.figures:
            h0.need(max(cfg.l_test), "Figure 3")
            h0.need(cfg.robust_length, "Figure 2")
        for arch, net in nets.items():
            if net is not None:
                check_compatible(net, h0.ts.obs_dim, h0.ts.act_dim, source=f"held-out dataset '{held_out}'")
    if train is not None:
        read_pairs(train)

    # training data is needed by the figures and by a Table 1 IIN that is not given
    need_train = cfg.figures or any(net is None for net in nets.values())
    plan = _plan(cfg, train is None and need_train, held_out is None, nets)
    job = {"done": 0}

    def tick(stage: str) -> None:
        if progress is not None:
            progress(stage, job["done"], len(plan))
        job["done"] += 1

    with staged_dir(out, overwrite) as tmp:
        (tmp / "models").mkdir()
        work = tmp / ".work"
        work.mkdir()
        data_info: dict[str, Any] = {}
        base_scn = _base_scenario(train or held_out)
        if train is None and need_train:
            tick("generate training data")
            train = _generate(base_scn, cfg, cfg.episodes, cfg.seed, work / "train.parquet")
            data_info["train_generated"] = {"episodes": cfg.episodes, "seed": cfg.seed}
        if held_out is None:
            tick("generate held-out data")
            held_out = _generate(base_scn, cfg, cfg.held_out_episodes, cfg.seed + 1, work / "held_out.parquet")
            data_info["held_out_generated"] = {"episodes": cfg.held_out_episodes, "seed": cfg.seed + 1}
        train, held_out = (Path(train) if train is not None else None), Path(held_out)
        trained: dict[str, dict[str, Any]] = {}

        def get_iin(key: str, data: Path, **upd: Any) -> IINNet:
            """Train (once per key) an IIN variant on ``data`` with the base budget."""
            if key in trained:
                return load_iin(tmp / "models" / key)
            from charsim.iin.train import train_iin

            tick(f"train IIN {key}")
            c = base_train.model_copy(update={"max_minutes": cfg.train_minutes, "seed": cfg.seed,
                                              "threads": torch_threads, **upd})
            c = IINTrainConfig.model_validate(c.model_dump())  # re-run the length default
            s = train_iin(data, c, tmp / "models" / key)
            trained[key] = {"data": data.name, **{k: s[k] for k in ("arch", "epochs_run", "stopped", "val_accuracy",
                                                                     "wall_time_s")},
                            "length": c.window, "noise": c.noise}
            return load_iin(tmp / "models" / key)

        for arch in ("lstm", "ff"):
            if nets[arch] is None:
                nets[arch] = get_iin(arch, train, arch=arch, noise=cfg.noise,
                                     length=None if arch == "ff" else max(cfg.lengths))
        lstm_net, ff_net = nets["lstm"], nets["ff"]
        assert lstm_net is not None and ff_net is not None
        held = _Held(held_out, lstm_net.spec.space())
        for net in (lstm_net, ff_net):
            check_compatible(net, held.ts.obs_dim, held.ts.act_dim, source=f"held-out dataset '{held_out}'")
        held.need(max(cfg.lengths), "Table 1")
        if cfg.figures:
            held.need(max(cfg.l_test), "Figure 3")
            held.need(cfg.robust_length, "Figure 2")
        if policy is None:
            policy = ((held.meta.get("config") or {}).get("control") or {}).get("model")
        space = held.space
        seg = max(int(round(float(((held.meta.get("config") or {}).get("character") or {}).get("resample_s", 5.0))
                            / float(held.meta.get("decision_interval_s") or 0.5))), 1)
        lik = PolicyLikelihood(policy, space, cfg.noise, None, cfg.model_noise, held.mode)
        methods: dict[str, Estimator] = {
            "lstm": IINEstimator(lstm_net), "ff": IINEstimator(ff_net),
            "irc": IRC(likelihood=lik, k=cfg.irc_k, lr=cfg.irc_lr, restarts=cfg.irc_restarts,
                       samples=cfg.mc_samples, segment=seg, seed=cfg.seed),
            "vi": VI(likelihood=lik, per="point", k=cfg.vi_k, samples=cfg.vi_samples, seed=cfg.seed),
            "vi_traj": VI(likelihood=lik, per="trajectory", k=cfg.vi_k, samples=cfg.vi_samples, seed=cfg.seed),
        }
        est_frames: list[pd.DataFrame] = []

        # -- Table 1 (+ the extra rows: FF and trajectory VI over l)
        t1_rows: list[dict[str, Any]] = []
        cells = [(1, ["ff", "vi"])] + [(ln, ["lstm", "irc", "vi_traj", "ff"]) for ln in cfg.lengths]
        for ln, keys in cells:
            x, mask, dec, traj = held.windows(cfg.n, ln, cfg.seed, cfg.noise, "table1")
            for key in keys:
                est = methods[key]
                tick(f"Table 1: {est.label}, l={ln}")
                res = est.estimate(x, mask, dec)
                df = _records("table1", est.label, held, traj, res.mu, res.sigma, space, l=ln, noise=cfg.noise)
                est_frames.append(df)
                paper = PAPER_TABLE1.get((est.label, ln))
                in_paper = paper is not None
                t1_rows.append({
                    "method": est.label, "l": ln, "in_paper": in_paper, **_stats(df["accuracy"].to_numpy()),
                    "prior_accuracy_mean": float(space.accuracy(held.ts.mu[traj], np.broadcast_to(
                        space.prior_mean(), (len(traj), space.n))).mean()),
                    "seconds_per_inference": res.seconds_per_inference,
                    "latency_s": _latency(est, x, mask, dec, cfg.latency_repeats),
                    **dict(zip(("online_update_s", "online_updates"),
                               _online_update(est, x, mask, dec, cfg.online_steps, cfg.online_budget_s,
                                              cfg.latency_repeats))),
                    "complexity": PAPER_COMPLEXITY.get(est.label, est.complexity),
                    "paper_accuracy_mean": paper[0] if paper else None,
                    "paper_accuracy_pm": paper[1] if paper else None,
                    "paper_runtime_s": PAPER_RUNTIME_S.get(est.label) if in_paper else None,
                })
                if key == "irc":
                    ll = res.info["loglik"]
                    t1_rows[-1]["irc_loglik_first"] = float(ll[0].mean())
                    t1_rows[-1]["irc_loglik_last"] = float(ll[-1].mean())
            if "lstm" in keys and "irc" in keys:  # the online speed-up, timed in turn
                tick(f"Table 1: LSTM update vs IRC fit in turn, l={ln}")
                row = next(r for r in t1_rows if r["method"] == methods["lstm"].label and r["l"] == ln)
                row.update(_interleaved_speedup(methods["lstm"], methods["irc"], x, mask, dec,
                                                cfg.latency_repeats, max(cfg.online_steps // cfg.latency_repeats, 1)))

        # -- Figure 2: robustness, accuracy over sigma_test per sigma_train (l = robust_length)
        f2_rows = []
        rl = cfg.robust_length
        for st in cfg.sigma_train if cfg.figures else ():
            net = get_iin(f"lstm_l{rl}_s{st:g}", train, arch="lstm", length=rl, noise=st)
            est = IINEstimator(net)
            for se in cfg.sigma_test:
                tick(f"Figure 2: sigma_train={st:g}, sigma_test={se:g}")
                x, mask, dec, traj = held.windows(cfg.n, rl, cfg.seed, se, "fig2")
                res = est.estimate(x, mask, dec)
                df = _records("fig2", est.label, held, traj, res.mu, res.sigma, space, l=rl, noise=se,
                              sigma_train=st)
                est_frames.append(df)
                f2_rows.append({"sigma_train": st, "sigma_test": se, "l": rl, **_stats(df["accuracy"].to_numpy())})
        fig2 = pd.DataFrame(f2_rows, columns=None if f2_rows else ["sigma_train", "sigma_test", "l"])

        # -- Figure 3: accuracy over l_test per l_train (sigma = 0)
        f3_rows = []
        for lt in cfg.l_train if cfg.figures else ():
            net = get_iin(f"lstm_l{lt}_s0", train, arch="lstm", length=lt, noise=0.0)
            est = IINEstimator(net)
            for le in cfg.l_test:
                tick(f"Figure 3: l_train={lt}, l_test={le}")
                x, mask, dec, traj = held.windows(cfg.n, le, cfg.seed, 0.0, "fig3")
                res = est.estimate(x, mask, dec)
                df = _records("fig3", est.label, held, traj, res.mu, res.sigma, space, l=le, noise=0.0, l_train=lt)
                est_frames.append(df)
                f3_rows.append({"l_train": lt, "l_test": le, **_stats(df["accuracy"].to_numpy())})
        fig3 = pd.DataFrame(f3_rows, columns=None if f3_rows else ["l_train", "l_test"])
        # Table 1's own setting, l_train = l_test, where Figure 3 trained such an IIN (extra rows:
        # the main LSTM above is one network for every l, as deployed online)
        for r in f3_rows:
            if r["l_train"] == r["l_test"] and r["l_test"] in cfg.lengths:
                t1_rows.append({"method": "Proposed (LSTM, l_train = l)", "l": r["l_test"], "in_paper": False,
                                **{k: r[k] for k in ("accuracy_mean", "accuracy_std", "accuracy_3std",
                                                     "accuracy_3se", "n")},
                                "complexity": PAPER_COMPLEXITY["Proposed (LSTM)"]})
        table1 = pd.DataFrame(t1_rows)

        # -- Figure 4: true vs inferred from the Table 1 inferences
        t1_est = pd.concat([f for f in est_frames if f["experiment"].iat[0] == "table1"], ignore_index=True)
        l4 = max(cfg.lengths)
        sel4 = ((t1_est.method == "Proposed (LSTM)") & (t1_est.l == l4)) | (
            t1_est.method.isin(["Proposed (Feedforward)", "VI"]) & (t1_est.l == 1))
        fig4 = binned(t1_est[sel4], space.n, cfg.bins, space.low, space.high, ["method", "l"])

        # -- Figure 5: the LSTM IIN on other character families
        f5_acc, f5_est = [], []
        for fam in cfg.families if cfg.figures else ():
            lo, hi = FAMILY_BOX[fam]
            scn = _family_scenario(base_scn, fam, lo, hi)
            tick(f"Figure 5: generate {fam} data")
            ftrain = _generate(scn, cfg, cfg.episodes, cfg.seed + 100, work / f"{fam}_train.parquet")
            fheld_p = _generate(scn, cfg, cfg.held_out_episodes, cfg.seed + 101, work / f"{fam}_held.parquet")
            data_info[f"family_{fam}"] = {"episodes": cfg.episodes, "held_out_episodes": cfg.held_out_episodes,
                                          "seeds": [cfg.seed + 100, cfg.seed + 101], "box": [lo, hi]}
            net = get_iin(f"lstm_{fam}", ftrain, arch="lstm", length=cfg.family_l_train, noise=cfg.noise)
            fheld = _Held(fheld_p, net.spec.space())
            est = IINEstimator(net)
            for le in cfg.family_lengths:
                tick(f"Figure 5: {fam}, l_test={le}")
                fheld.need(le, f"Figure 5 ({fam})")
                x, mask, dec, traj = fheld.windows(cfg.n, le, cfg.seed, cfg.noise, f"fig5-{fam}")
                res = est.estimate(x, mask, dec)
                df = _records("fig5", est.label, fheld, traj, res.mu, res.sigma, fheld.space, l=le,
                              noise=cfg.noise, family=fam)
                est_frames.append(df)
                f5_est.append(df)
                f5_acc.append({"family": fam, "l": le, **_stats(df["accuracy"].to_numpy())})
        fig5 = pd.DataFrame(f5_acc, columns=None if f5_acc else ["family", "l"])
        fig5_bins = (binned(pd.concat(f5_est, ignore_index=True), space.n, cfg.bins,
                            min(FAMILY_BOX[f][0] for f in cfg.families),
                            max(FAMILY_BOX[f][1] for f in cfg.families), ["family", "l"])
                     if f5_est else pd.DataFrame())

        # -- write everything
        tick("write report")
        from charsim.evaluation import paper_plots as pp
        from charsim.io import write_json, write_parquet, write_text

        estimates = pd.concat(est_frames, ignore_index=True)
        tables = {"table1": table1, "fig2_robustness": fig2, "fig3_length": fig3,
                  "fig4_true_vs_inferred": fig4, "fig5_families": fig5, "fig5_families_binned": fig5_bins}
        for name, df in tables.items():
            write_parquet(tmp / f"{name}.parquet", df)
            write_text(tmp / f"{name}.csv", df.to_csv(index=False))
        write_parquet(tmp / "estimates.parquet", estimates)
        if cfg.figures:
            pp.fig2(fig2, tmp / "fig2_robustness.png")
            pp.fig3(fig3, tmp / "fig3_length.png")
            pp.fig5(fig5_bins, tmp / "fig5_families.png", space.n)
        pp.fig4(fig4, tmp / "fig4_true_vs_inferred.png", space.n)
        goals, informative = _goals(table1)
        env = {"python": sys.version.split()[0], "torch": torch.__version__, "torch_threads": torch_threads,
               "machine": platform.machine(), "processor": platform.processor() or platform.machine()}
        resolved = {"command": command, "paper": cfg.model_dump(mode="json"),
                    "train": ("(generated)" if "train_generated" in data_info else
                              str(train) if train is not None else "(not needed)"),
                    "held_out": str(held_out) if "held_out_generated" not in data_info else "(generated)",
                    "lstm": str(lstm) if lstm else ("(shipped)" if "lstm" not in trained else "(trained: models/lstm)"),
                    "ff": str(ff) if ff else ("(shipped)" if "ff" not in trained else "(trained: models/ff)"),
                    "policy": str(policy) if policy else "(shipped)", "data": data_info,
                    "iin_train_base": base_train.model_dump(mode="json"), "trained": trained,
                    "irc": {"k": cfg.irc_k, "lr": cfg.irc_lr, "restarts": cfg.irc_restarts,
                            "model_noise": cfg.model_noise, "mode": held.mode, "segment": seg},
                    "vi": {"k": cfg.vi_k, "samples": cfg.vi_samples, "model_noise": cfg.model_noise}}
        write_text(tmp / "config.yaml", yaml.safe_dump(resolved, sort_keys=False))
        write_text(tmp / "REPORT.md", _markdown(cfg, table1, fig2, fig3, fig5, goals, informative,
                                               resolved, env, held, time.time() - t0))
        import shutil

        shutil.rmtree(work)  # generated datasets: reproducible from config.yaml, too big to keep
        files = sorted(p.name for p in tmp.iterdir() if p.is_file())
        summary = {"goals": goals, "goals_met": all(goals.values()), "informative": informative,
                   "table1": t1_rows,
                   "wall_time_s": round(time.time() - t0, 1), "files": files + ["summary.json"],
                   "trained": trained, "environment": env, "quick": cfg.quick}
        write_json(tmp / "summary.json", summary)
        if progress is not None:
            progress("done", len(plan), len(plan))
    return summary


def _plan(cfg: PaperConfig, gen_train: bool, gen_held: bool, nets: dict[str, IINNet | None]) -> list[str]:
    """The job list (for progress totals)."""
    jobs = ["gen"] * (int(gen_train) + int(gen_held))
    jobs += ["train"] * sum(1 for v in nets.values() if v is None)
    jobs += ["t1"] * (2 + 4 * len(cfg.lengths))
    keys = {f"l{cfg.robust_length}_s{s:g}" for s in cfg.sigma_train} | {f"l{lt}_s0" for lt in cfg.l_train}
    if not cfg.figures:
        return jobs + ["write"]
    jobs += ["train"] * len(keys)
    jobs += ["f2"] * len(cfg.sigma_train) * len(cfg.sigma_test) + ["f3"] * len(cfg.l_train) * len(cfg.l_test)
    jobs += ["f5"] * len(cfg.families) * (2 + len(cfg.family_lengths))
    return jobs + ["write"]


def _base_scenario(data: str | Path | None) -> Any:
    """The scenario a dataset was generated with (its metadata), else the shipped default."""
    from charsim.config import build_config, example_scenarios, load_config
    from charsim.datasets import read_metadata

    if data is not None:
        try:
            conf = read_metadata(data).get("config")
            if conf:
                return build_config(conf, source=f"metadata of '{data}'")
        except ConfigError:
            pass
    return load_config(example_scenarios()["default"])


def _family_scenario(base: Any, family: str, low: float, high: float) -> Any:
    from charsim.config import override

    return override(base, **{"character.family": family, "character.low": low, "character.high": high})


def _generate(scn: Any, cfg: PaperConfig, episodes: int, seed: int, out: Path) -> Path:
    from charsim import datasets

    datasets.generate(scn, episodes=episodes, seed=seed, out=out, episode_s=cfg.episode_s,
                      density=list(cfg.density), workers=cfg.workers, min_steps=10)
    return out


def _goals(t1: pd.DataFrame) -> tuple[dict[str, bool], dict[str, bool]]:
    """(the issue's goals, informative comparisons beyond them)."""
    def acc(method: str, ln: int) -> float:
        r = t1[(t1.method == method) & (t1.l == ln)]
        return float(r.accuracy_mean.iloc[0])

    def spi(method: str, ln: int) -> float:
        r = t1[(t1.method == method) & (t1.l == ln)]
        return float(r.seconds_per_inference.iloc[0])

    def cell(method: str, ln: int, col: str) -> float:
        r = t1[(t1.method == method) & (t1.l == ln)]
        return float(r[col].iloc[0])

    ls = sorted(int(v) for v in t1[t1.method == "Proposed (LSTM)"].l.unique())
    lstm_acc = [acc("Proposed (LSTM)", ln) for ln in ls]
    goals = {
        "lstm_accuracy>=irc_at_every_l": all(acc("Proposed (LSTM)", ln) >= acc("IRC", ln) for ln in ls),
        # "per inference" as the paper times it (Table 1: 0.006 s vs 91.472 s, the LSTM's
        # time "based on a sample"): one online update of the LSTM (one new pair in, the
        # updated estimate out) against one IRC estimate (a k-iteration fit, B = 1), both
        # timed in turn (_interleaved_speedup)
        f"lstm>={SPEEDUP_GOAL:g}x_faster_than_irc_per_inference":
            all(cell("Proposed (LSTM)", ln, "interleaved_speedup") >= SPEEDUP_GOAL for ln in ls),
        "lstm_accuracy>=vi": min(lstm_acc) >= acc("VI", 1),
        "lstm_accuracy>=feedforward": min(lstm_acc) >= acc("Proposed (Feedforward)", 1),
    }
    informative = {
        # stricter than the paper: the LSTM's whole window at once against IRC's fit of it
        # (the paper's own ratio per 200-sample trajectory is 79x)
        f"lstm_window>={SPEEDUP_GOAL:g}x_faster_than_irc_window_batched":
            all(spi("IRC", ln) >= SPEEDUP_GOAL * spi("Proposed (LSTM)", ln) for ln in ls),
    }
    return goals, informative


def _fmt_acc(m: float | None, pm: float | None) -> str:
    if m is None or (isinstance(m, float) and math.isnan(m)):
        return ""
    return f"{m:.4f} ± {pm:.4f}"


def _markdown(cfg: PaperConfig, t1: pd.DataFrame, f2: pd.DataFrame, f3: pd.DataFrame, f5: pd.DataFrame,
              goals: dict[str, bool], informative: dict[str, bool], resolved: dict[str, Any],
              env: dict[str, Any], held: _Held,
              wall: float) -> str:
    lines = ["# Paper reproduction: Instant Inference Network (Table 1, Figures 2–5)", ""]
    if cfg.quick:
        lines += ["> **Quick version** (`--quick`): tiny data and seconds of training; the numbers only show "
                  "that the pipeline works and are not comparable to the paper's.", ""]
    lines += [f"Command: `{resolved['command'] or '(library call)'}`", "",
              f"Held-out data: {resolved['held_out']} ({len(held.ts)} trajectories, {held.ts.rows} steps, "
              f"{held.mode} mode); training data: {resolved['train']}; LSTM IIN: {resolved['lstm']}; "
              f"feed-forward IIN: {resolved['ff']}; policy: {resolved['policy']}.", "",
              f"{cfg.n} inferences per cell, test noise sigma_test = {cfg.noise:g}, seed {cfg.seed}; "
              f"IRC k = {cfg.irc_k}, VI k = {cfg.vi_k} ({cfg.vi_samples} samples). "
              f"Wall time {wall / 60:.1f} min on {env['processor']} ({env['torch_threads']} torch thread(s)).", "",
              "## Table 1", "",
              "Accuracy 1 − ‖c_mu − ĉ_mu‖²/N: mean ± 3 std over the inferences (3 s.e. in brackets); the paper's "
              "value beside it. Run time: s/inference of one batched call over all windows / median latency of "
              f"one window alone (B = 1, {cfg.latency_repeats} windows) / median time of one online update "
              f"({cfg.online_steps} updates, or as many as {cfg.online_budget_s:g} s allow, B = 1: one new pair in, the "
              "updated estimate out; online estimators only — IRC and trajectory VI refit the window for every "
              "new estimate); "
              "the paper's run time (for the LSTM \"based on a sample\": 200 samples = 1.153 s).", "",
              "| method | l | accuracy (ours) | paper | prior guess | s/inference (batched) | latency (B=1) "
              "| online update (B=1) | paper run time | complexity |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    main = t1[t1.in_paper]
    extra = t1[~t1.in_paper]
    for _, r in pd.concat([main, extra]).iterrows():
        name = r.method if r.in_paper else f"{r.method} *(extra)*"
        paper = _fmt_acc(r.paper_accuracy_mean, r.paper_accuracy_pm) if r.in_paper else ""
        prt = f"{r.paper_runtime_s:g} s" if r.in_paper and r.paper_runtime_s else ""
        lines.append(f"| {name} | {r.l} | {r.accuracy_mean:.4f} ± {r.accuracy_3std:.4f} ({r.accuracy_3se:.4f}) "
                     f"| {paper} | {_num(r.prior_accuracy_mean, '.4f')} | {_num(r.seconds_per_inference, '.2e', ' s')} "
                     f"| {_num(r.latency_s, '.2e', ' s')} | {_num(r.get('online_update_s'), '.2e', ' s')} "
                     f"| {prt} | {r.complexity} |")
    lines += ["", "*(extra)* rows are beyond the paper: the feed-forward IIN averaged over l steps, VI over a "
              "whole trajectory, and LSTM IINs trained at l_train = l (the Figure 3 networks, scored on the "
              "Figure 3 windows; the paper's Table 1 setting). The main LSTM rows use one network for every l, "
              "as the online IIN is deployed.", "", "## Goals", ""]
    for k, v in goals.items():
        lines.append(f"- {'met' if v else '**not met**'}: `{k}`")
    lines += ["", "`lstm>=1000x_faster_than_irc_per_inference` times an inference as the paper's Table 1 does "
              "(its LSTM run time is \"based on a sample\"): one online update of the LSTM against one IRC "
              "estimate, timed in turn. Beyond the goals, stricter than the paper (whose own ratio per "
              "200-sample trajectory is "
              f"{PAPER_RUNTIME_S['IRC'] / PAPER_LSTM_200_SAMPLES_S:.0f}x), informative:", ""]
    for k, v in informative.items():
        lines.append(f"- {'met' if v else 'not met'}: `{k}` (the LSTM's batched call on whole windows against "
                     "IRC's batched fit of them)")
    irc = t1[t1.method == "IRC"].set_index("l")
    lstm = t1[t1.method == "Proposed (LSTM)"].set_index("l")
    lines += ["", "Speed-up of the LSTM IIN over IRC per inference (batched / B = 1): " + ", ".join(
        f"l={ln}: {irc.at[ln, 'seconds_per_inference'] / lstm.at[ln, 'seconds_per_inference']:.0f}x / "
        f"{irc.at[ln, 'latency_s'] / lstm.at[ln, 'latency_s']:.0f}x" for ln in lstm.index) + "; IRC's estimate "
        "(B = 1) over one online update of the LSTM: " + ", ".join(
        f"l={ln}: {irc.at[ln, 'latency_s'] / lstm.at[ln, 'online_update_s']:.0f}x" for ln in lstm.index)
        + " (separately timed cells); timed in turn (each round: one IRC fit of a window, then "
        f"{max(cfg.online_steps // cfg.latency_repeats, 1)} LSTM updates on its pairs; median over "
        f"{cfg.latency_repeats} rounds of the fit over the updates' median): " + ", ".join(
        f"l={ln}: {lstm.at[ln, 'interleaved_speedup']:.0f}x ({lstm.at[ln, 'interleaved_irc_s']:.3f} s / "
        f"{lstm.at[ln, 'interleaved_update_s'] * 1e6:.0f} us)" for ln in lstm.index)
        + "; the paper: "
        f"{PAPER_RUNTIME_S['IRC'] / PAPER_RUNTIME_S['Proposed (LSTM)']:.0f}x per sample (its LSTM time is per "
        f"sample, an online update: {PAPER_RUNTIME_S['Proposed (LSTM)']:g} s against IRC's "
        f"{PAPER_RUNTIME_S['IRC']:g} s), {PAPER_RUNTIME_S['IRC'] / PAPER_LSTM_200_SAMPLES_S:.0f}x per "
        f"200-sample trajectory ({PAPER_LSTM_200_SAMPLES_S:g} s).", ""]
    if not cfg.figures:
        lines += ["Figures 2, 3 and 5 were not run (`--table1-only`).", ""]
    fig23 = ["## Figure 2: robustness to observation noise", "",
              f"Accuracy over sigma_test for IINs trained at several sigma_train (l_train = l_test = "
              f"{cfg.robust_length}); bands: ± 3 std.", "", "![Figure 2](fig2_robustness.png)", "",
              _pivot_md(f2, "sigma_train", "sigma_test"), "",
              "## Figure 3: trajectory length", "",
              "Accuracy over l_test for IINs trained at several l_train (sigma = 0); bands: ± 3 std.", "",
              "![Figure 3](fig3_length.png)", "", _pivot_md(f3, "l_train", "l_test"), ""]
    lines += fig23 if cfg.figures else []
    lines += ["## Figure 4: true vs inferred character", "",
              f"Mean inferred ĉ_mu per bin of the true c_mu (± 3 std bands): LSTM IIN at l = {max(cfg.lengths)}, "
              "feed-forward IIN and VI at l = 1 (the Table 1 inferences); dotted: the diagonal.", "",
              "![Figure 4](fig4_true_vs_inferred.png)", ""]
    fig5_md = ["## Figure 5: other character families", "",
              "The LSTM IIN trained and tested on each family (boxes: " + ", ".join(
                  f"{f} [{FAMILY_BOX[f][0]:g}, {FAMILY_BOX[f][1]:g}]" for f in cfg.families) + f"; l_train = "
              f"{cfg.family_l_train}); circles/solid: l_test = {min(cfg.family_lengths)}, squares/dotted: "
              f"l_test = {max(cfg.family_lengths)}.", "", "![Figure 5](fig5_families.png)", "",
              _pivot_md(f5, "family", "l") if len(f5) else "", ""]
    lines += fig5_md if cfg.figures else []
    lines += ["## How these numbers were made", "",
              "- Windows: trajectories drawn uniformly from the held-out set, a random start where the whole window "
              "fits; every method sees the same windows and noise draw. l = 1: single decision steps.",
              "- IRC: maximum likelihood of the observed actions under the universal policy over (c_mu, c_sigma), "
              f"{cfg.irc_k} Adam iterations from the box centre, autograd through the policy; Gaussian action "
              "likelihood with variance sigma_act²/n + sigma_obs²·‖∂Π/∂o‖² + sigma_model² "
              f"(sigma_model = {cfg.model_noise:g}); Monte Carlo over c ~ f on sampled-mode data.",
              "- VI: truncated-normal q(c) on the character box, uniform prior, reparameterised ELBO; per decision "
              "point (the paper's VI) and, as an extra, per whole window.",
              "- The paper's ± values are far narrower than 3 std of a per-inference accuracy; they match 3 s.e. "
              "better, so both are given.",
              "- Every number is in the CSV/parquet files next to this report; `estimates.parquet` holds every "
              "single inference.", ""]
    return "\n".join(lines)


def _num(v: Any, fmt: str, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:{fmt}}{unit}"


def _pivot_md(df: pd.DataFrame, rows: str, cols: str) -> str:
    if df.empty:
        return ""
    p = df.pivot(index=rows, columns=cols, values="accuracy_mean")
    head = f"| {rows} \\ {cols} | " + " | ".join(f"{c:g}" if isinstance(c, float) else str(c) for c in p.columns) + " |"
    sep = "|---|" + "---:|" * len(p.columns)
    body = [f"| {i:g} | " if isinstance(i, float) else f"| {i} | " for i in p.index]
    body = [b + " | ".join(f"{v:.4f}" for v in p.loc[i]) + " |" for b, i in zip(body, p.index)]
    return "\n".join([head, sep, *body])
