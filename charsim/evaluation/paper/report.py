"""The paper report (``charsim eval paper``): :func:`paper_report` and its steps.

One report runs, in order: check the inputs; generate the datasets it lacks; get the
main LSTM and feed-forward IINs (given, shipped or trained); Table 1 (every method on the
same held-out windows); Figures 2 and 3 (IIN variants trained here); Figure 4 (from the
Table 1 inferences); Figure 5 (other character families); write the tables, figures,
``REPORT.md``, ``config.yaml`` and ``summary.json``. Each step is a function below; the
state they share is a :class:`_Run`.
"""

from __future__ import annotations

import logging
import platform
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
import yaml

from charsim.errors import ConfigError, ModelError
from charsim.estimators import IRC, VI, Estimator, IINEstimator, PolicyLikelihood
from charsim.evaluation.paper.config import (
    FAMILY_BOX,
    PAPER_COMPLEXITY,
    PAPER_RUNTIME_S,
    PAPER_TABLE1,
    PaperConfig,
    quick_train_config,
)
from charsim.evaluation.metrics import json_safe
from charsim.evaluation.paper.markdown import goals_of, report_markdown
from charsim.evaluation.paper.scoring import HeldOut, accuracy_stats, binned, estimate_records
from charsim.evaluation.paper.timing import interleaved_speedup, latency, online_update
from charsim.iin.data import read_pairs
from charsim.iin.model import IINNet, check_compatible, load_iin, shipped_iin_path
from charsim.iin.train import IINTrainConfig
from charsim.io import not_there

log = logging.getLogger(__name__)

__all__ = ["Progress", "paper_report"]

Progress = Callable[[str, int, int], None]
"""``progress(stage, done, total)``: called before each job [jobs]."""


@dataclass
class _Run:
    """What the steps of one report share."""

    cfg: PaperConfig
    tmp: Path
    """The report directory being assembled (renamed into place at the end)."""
    work: Path
    """Scratch directory for generated datasets (removed before the rename)."""
    base_train: IINTrainConfig
    torch_threads: int
    tick: Callable[[str], None]
    trained: dict[str, dict[str, Any]] = field(default_factory=dict)
    data_info: dict[str, Any] = field(default_factory=dict)
    est_frames: list[pd.DataFrame] = field(default_factory=list)

    def get_iin(self, key: str, data: Path, **upd: Any) -> IINNet:
        """Train (once per key) an IIN variant on ``data`` with the base budget."""
        if key in self.trained:
            return load_iin(self.tmp / "models" / key)
        from charsim.iin.train import train_iin

        cfg = self.cfg
        self.tick(f"train IIN {key}")
        c = self.base_train.model_copy(update={"max_minutes": cfg.train_minutes, "seed": cfg.seed,
                                               "threads": self.torch_threads, **upd})
        c = IINTrainConfig.model_validate(c.model_dump())  # re-run the length default
        s = train_iin(data, c, self.tmp / "models" / key)
        self.trained[key] = {"data": data.name, **{k: s[k] for k in ("arch", "epochs_run", "stopped",
                                                                      "val_accuracy", "wall_time_s")},
                             "length": c.window, "noise": c.noise}
        return load_iin(self.tmp / "models" / key)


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
    nets, base_train = _check_inputs(cfg, train, held_out, lstm, ff, train_config, policy)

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
        run = _Run(cfg, tmp, work, base_train, torch_threads, tick)
        base_scn = _base_scenario(train or held_out)
        train, held_out = _datasets(run, base_scn, train, held_out, need_train)
        for arch in ("lstm", "ff"):
            if nets[arch] is None:
                nets[arch] = run.get_iin(arch, train, arch=arch, noise=cfg.noise,
                                         length=None if arch == "ff" else max(cfg.lengths))
        lstm_net, ff_net = nets["lstm"], nets["ff"]
        assert lstm_net is not None and ff_net is not None
        held = _held_out(cfg, held_out, lstm_net, ff_net)
        if policy is None:
            policy = ((held.meta.get("config") or {}).get("control") or {}).get("model")
        methods, seg = _methods(cfg, held, lstm_net, ff_net, policy)

        t1_rows = _table1(run, held, methods)
        fig2 = _figure2(run, held, train)
        fig3, f3_rows = _figure3(run, held, train)
        t1_rows += _table1_l_train_rows(cfg, f3_rows)
        table1 = pd.DataFrame(t1_rows)
        fig4 = _figure4(run, held.space)
        fig5, fig5_bins = _figure5(run, base_scn, held.space)

        tick("write report")
        tables = {"table1": table1, "fig2_robustness": fig2, "fig3_length": fig3,
                  "fig4_true_vs_inferred": fig4, "fig5_families": fig5, "fig5_families_binned": fig5_bins}
        resolved = {"command": command, "paper": cfg.model_dump(mode="json"),
                    "train": ("(generated)" if "train_generated" in run.data_info else
                              str(train) if train is not None else "(not needed)"),
                    "held_out": str(held_out) if "held_out_generated" not in run.data_info else "(generated)",
                    "lstm": str(lstm) if lstm else ("(shipped)" if "lstm" not in run.trained
                                                    else "(trained: models/lstm)"),
                    "ff": str(ff) if ff else ("(shipped)" if "ff" not in run.trained else "(trained: models/ff)"),
                    "policy": str(policy) if policy else "(shipped)", "data": run.data_info,
                    "iin_train_base": base_train.model_dump(mode="json"), "trained": run.trained,
                    "irc": {"k": cfg.irc_k, "lr": cfg.irc_lr, "restarts": cfg.irc_restarts,
                            "model_noise": cfg.model_noise, "mode": held.mode, "segment": seg},
                    "vi": {"k": cfg.vi_k, "samples": cfg.vi_samples, "model_noise": cfg.model_noise}}
        summary = _write(run, tables, t1_rows, resolved, held, t0)
        if progress is not None:
            progress("done", len(plan), len(plan))
    return summary


def _check_inputs(cfg: PaperConfig, train: str | Path | None, held_out: str | Path | None,
                  lstm: str | Path | None, ff: str | Path | None,
                  train_config: IINTrainConfig | None, policy: str | Path | None = None
                  ) -> tuple[dict[str, IINNet | None], IINTrainConfig]:
    """Validate the inputs before the first long job; the main IINs found (``None``: to
    train) and the base training config."""
    from charsim.policy.controller import load_policy

    for p, what in ((train, "training dataset"), (held_out, "held-out dataset")):
        why = None if p is None else not_there(p)
        if why:
            raise ConfigError(f"{what} '{p}' {why}; make one with 'charsim data generate'")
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
        h0 = HeldOut(Path(held_out))
        h0.need(max(cfg.lengths), "Table 1")
        if cfg.figures:
            h0.need(max(cfg.l_test), "Figure 3")
            h0.need(cfg.robust_length, "Figure 2")
        for net in nets.values():
            if net is not None:
                check_compatible(net, h0.ts.obs_dim, h0.ts.act_dim, source=f"held-out dataset '{held_out}'")
    if train is not None:
        read_pairs(train)
    if policy is not None:  # loadable and made for these spaces, not only present
        load_policy(policy)
    elif held_out is not None:  # the policy that drove the held-out data (its metadata)
        drove = ((h0.meta.get("config") or {}).get("control") or {}).get("model")
        if drove and not Path(drove).is_file():
            raise ModelError(f"policy model '{drove}' of held-out dataset '{held_out}' (its "
                             "metadata) does not exist; give the policy that drove it with --policy")
    return nets, base_train


def _datasets(run: _Run, base_scn: Any, train: str | Path | None, held_out: str | Path | None,
              need_train: bool) -> tuple[Path | None, Path]:
    """The training (if needed) and held-out datasets, generated where not given."""
    cfg = run.cfg
    if train is None and need_train:
        run.tick("generate training data")
        train = _generate(base_scn, cfg, cfg.episodes, cfg.seed, run.work / "train.parquet")
        run.data_info["train_generated"] = {"episodes": cfg.episodes, "seed": cfg.seed}
    if held_out is None:
        run.tick("generate held-out data")
        held_out = _generate(base_scn, cfg, cfg.held_out_episodes, cfg.seed + 1, run.work / "held_out.parquet")
        run.data_info["held_out_generated"] = {"episodes": cfg.held_out_episodes, "seed": cfg.seed + 1}
    return (Path(train) if train is not None else None), Path(held_out)


def _held_out(cfg: PaperConfig, path: Path, lstm_net: IINNet, ff_net: IINNet) -> HeldOut:
    """The held-out dataset, checked against the main IINs and the lengths it must hold."""
    held = HeldOut(path, lstm_net.spec.space())
    for net in (lstm_net, ff_net):
        check_compatible(net, held.ts.obs_dim, held.ts.act_dim, source=f"held-out dataset '{path}'")
    held.need(max(cfg.lengths), "Table 1")
    if cfg.figures:
        held.need(max(cfg.l_test), "Figure 3")
        held.need(cfg.robust_length, "Figure 2")
    return held


def _methods(cfg: PaperConfig, held: HeldOut, lstm_net: IINNet, ff_net: IINNet,
             policy: str | Path | None) -> tuple[dict[str, Estimator], int]:
    """The estimators of Table 1 by key, and IRC's character segment [decisions]."""
    seg = max(int(round(float(((held.meta.get("config") or {}).get("character") or {}).get("resample_s", 5.0))
                        / float(held.meta.get("decision_interval_s") or 0.5))), 1)
    lik = PolicyLikelihood(policy, held.space, cfg.noise, None, cfg.model_noise, held.mode)
    methods: dict[str, Estimator] = {
        "lstm": IINEstimator(lstm_net), "ff": IINEstimator(ff_net),
        "irc": IRC(likelihood=lik, k=cfg.irc_k, lr=cfg.irc_lr, restarts=cfg.irc_restarts,
                   samples=cfg.mc_samples, segment=seg, seed=cfg.seed),
        "vi": VI(likelihood=lik, per="point", k=cfg.vi_k, samples=cfg.vi_samples, seed=cfg.seed),
        "vi_traj": VI(likelihood=lik, per="trajectory", k=cfg.vi_k, samples=cfg.vi_samples, seed=cfg.seed),
    }
    return methods, seg


def _table1(run: _Run, held: HeldOut, methods: dict[str, Estimator]) -> list[dict[str, Any]]:
    """Table 1 (+ the extra rows: FF and trajectory VI over l): every method on the same windows."""
    cfg, space = run.cfg, held.space
    t1_rows: list[dict[str, Any]] = []
    cells = [(1, ["ff", "vi"])] + [(ln, ["lstm", "irc", "vi_traj", "ff"]) for ln in cfg.lengths]
    for ln, keys in cells:
        x, mask, dec, traj = held.windows(cfg.n, ln, cfg.seed, cfg.noise, "table1")
        for key in keys:
            est = methods[key]
            run.tick(f"Table 1: {est.label}, l={ln}")
            res = est.estimate(x, mask, dec)
            df = estimate_records("table1", est.label, held, traj, res.mu, res.sigma, space, l=ln,
                                  noise=cfg.noise)
            run.est_frames.append(df)
            paper = PAPER_TABLE1.get((est.label, ln))
            in_paper = paper is not None
            t1_rows.append({
                "method": est.label, "l": ln, "in_paper": in_paper, **accuracy_stats(df["accuracy"].to_numpy()),
                "prior_accuracy_mean": float(space.accuracy(held.ts.mu[traj], np.broadcast_to(
                    space.prior_mean(), (len(traj), space.n))).mean()),
                "seconds_per_inference": res.seconds_per_inference,
                "latency_s": latency(est, x, mask, dec, cfg.latency_repeats),
                **dict(zip(("online_update_s", "online_updates"),
                           online_update(est, x, mask, dec, cfg.online_steps, cfg.online_budget_s,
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
            run.tick(f"Table 1: LSTM update vs IRC fit in turn, l={ln}")
            row = next(r for r in t1_rows if r["method"] == methods["lstm"].label and r["l"] == ln)
            row.update(interleaved_speedup(methods["lstm"], methods["irc"], x, mask, dec,
                                           cfg.latency_repeats, max(cfg.online_steps // cfg.latency_repeats, 1)))
    return t1_rows


def _figure2(run: _Run, held: HeldOut, train: Path | None) -> pd.DataFrame:
    """Figure 2: robustness, accuracy over sigma_test per sigma_train (l = robust_length)."""
    cfg = run.cfg
    f2_rows = []
    rl = cfg.robust_length
    for st in cfg.sigma_train if cfg.figures else ():
        net = run.get_iin(f"lstm_l{rl}_s{st:g}", train, arch="lstm", length=rl, noise=st)
        est = IINEstimator(net)
        for se in cfg.sigma_test:
            run.tick(f"Figure 2: sigma_train={st:g}, sigma_test={se:g}")
            x, mask, dec, traj = held.windows(cfg.n, rl, cfg.seed, se, "fig2")
            res = est.estimate(x, mask, dec)
            df = estimate_records("fig2", est.label, held, traj, res.mu, res.sigma, held.space, l=rl,
                                  noise=se, sigma_train=st)
            run.est_frames.append(df)
            f2_rows.append({"sigma_train": st, "sigma_test": se, "l": rl,
                            **accuracy_stats(df["accuracy"].to_numpy())})
    return pd.DataFrame(f2_rows, columns=None if f2_rows else ["sigma_train", "sigma_test", "l"])


def _figure3(run: _Run, held: HeldOut, train: Path | None) -> tuple[pd.DataFrame, list[dict[str, Any]]]:
    """Figure 3: accuracy over l_test per l_train (sigma = 0); the table and its rows."""
    cfg = run.cfg
    f3_rows = []
    for lt in cfg.l_train if cfg.figures else ():
        net = run.get_iin(f"lstm_l{lt}_s0", train, arch="lstm", length=lt, noise=0.0)
        est = IINEstimator(net)
        for le in cfg.l_test:
            run.tick(f"Figure 3: l_train={lt}, l_test={le}")
            x, mask, dec, traj = held.windows(cfg.n, le, cfg.seed, 0.0, "fig3")
            res = est.estimate(x, mask, dec)
            df = estimate_records("fig3", est.label, held, traj, res.mu, res.sigma, held.space, l=le,
                                  noise=0.0, l_train=lt)
            run.est_frames.append(df)
            f3_rows.append({"l_train": lt, "l_test": le, **accuracy_stats(df["accuracy"].to_numpy())})
    return pd.DataFrame(f3_rows, columns=None if f3_rows else ["l_train", "l_test"]), f3_rows


def _table1_l_train_rows(cfg: PaperConfig, f3_rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Table 1's own setting, l_train = l_test, where Figure 3 trained such an IIN (extra
    rows: the main LSTM is one network for every l, as deployed online)."""
    rows = []
    for r in f3_rows:
        if r["l_train"] == r["l_test"] and r["l_test"] in cfg.lengths:
            rows.append({"method": "Proposed (LSTM, l_train = l)", "l": r["l_test"], "in_paper": False,
                         **{k: r[k] for k in ("accuracy_mean", "accuracy_std", "accuracy_3std",
                                              "accuracy_3se", "n")},
                         "complexity": PAPER_COMPLEXITY["Proposed (LSTM)"]})
    return rows


def _figure4(run: _Run, space: Any) -> pd.DataFrame:
    """Figure 4: true vs inferred, binned, from the Table 1 inferences."""
    cfg = run.cfg
    t1_est = pd.concat([f for f in run.est_frames if f["experiment"].iat[0] == "table1"], ignore_index=True)
    l4 = max(cfg.lengths)
    sel4 = ((t1_est.method == "Proposed (LSTM)") & (t1_est.l == l4)) | (
        t1_est.method.isin(["Proposed (Feedforward)", "VI"]) & (t1_est.l == 1))
    return binned(t1_est[sel4], space.n, cfg.bins, space.low, space.high, ["method", "l"])


def _figure5(run: _Run, base_scn: Any, space: Any) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Figure 5: the LSTM IIN on other character families (data generated, IINs trained
    here); the accuracy table and the binned true-vs-inferred table."""
    cfg = run.cfg
    f5_acc, f5_est = [], []
    for fam in cfg.families if cfg.figures else ():
        lo, hi = FAMILY_BOX[fam]
        scn = _family_scenario(base_scn, fam, lo, hi)
        run.tick(f"Figure 5: generate {fam} data")
        ftrain = _generate(scn, cfg, cfg.episodes, cfg.seed + 100, run.work / f"{fam}_train.parquet")
        fheld_p = _generate(scn, cfg, cfg.held_out_episodes, cfg.seed + 101, run.work / f"{fam}_held.parquet")
        run.data_info[f"family_{fam}"] = {"episodes": cfg.episodes, "held_out_episodes": cfg.held_out_episodes,
                                          "seeds": [cfg.seed + 100, cfg.seed + 101], "box": [lo, hi]}
        net = run.get_iin(f"lstm_{fam}", ftrain, arch="lstm", length=cfg.family_l_train, noise=cfg.noise)
        fheld = HeldOut(fheld_p, net.spec.space())
        est = IINEstimator(net)
        for le in cfg.family_lengths:
            run.tick(f"Figure 5: {fam}, l_test={le}")
            fheld.need(le, f"Figure 5 ({fam})")
            x, mask, dec, traj = fheld.windows(cfg.n, le, cfg.seed, cfg.noise, f"fig5-{fam}")
            res = est.estimate(x, mask, dec)
            df = estimate_records("fig5", est.label, fheld, traj, res.mu, res.sigma, fheld.space, l=le,
                                  noise=cfg.noise, family=fam)
            run.est_frames.append(df)
            f5_est.append(df)
            f5_acc.append({"family": fam, "l": le, **accuracy_stats(df["accuracy"].to_numpy())})
    fig5 = pd.DataFrame(f5_acc, columns=None if f5_acc else ["family", "l"])
    fig5_bins = (binned(pd.concat(f5_est, ignore_index=True), space.n, cfg.bins,
                        min(FAMILY_BOX[f][0] for f in cfg.families),
                        max(FAMILY_BOX[f][1] for f in cfg.families), ["family", "l"])
                 if f5_est else pd.DataFrame())
    return fig5, fig5_bins


def _write(run: _Run, tables: dict[str, pd.DataFrame], t1_rows: list[dict[str, Any]],
           resolved: dict[str, Any], held: HeldOut, t0: float) -> dict[str, Any]:
    """Write the tables, estimates, figures, ``config.yaml``, ``REPORT.md`` and
    ``summary.json`` into the staged directory; drop the scratch data; the summary."""
    from charsim.evaluation.paper import plots as pp
    from charsim.io import write_json, write_parquet, write_text

    cfg, tmp = run.cfg, run.tmp
    estimates = pd.concat(run.est_frames, ignore_index=True)
    for name, df in tables.items():
        write_parquet(tmp / f"{name}.parquet", df)
        write_text(tmp / f"{name}.csv", df.to_csv(index=False))
    write_parquet(tmp / "estimates.parquet", estimates)
    n_char = held.space.n
    if cfg.figures:
        pp.fig2(tables["fig2_robustness"], tmp / "fig2_robustness.png")
        pp.fig3(tables["fig3_length"], tmp / "fig3_length.png")
        pp.fig5(tables["fig5_families_binned"], tmp / "fig5_families.png", n_char)
    pp.fig4(tables["fig4_true_vs_inferred"], tmp / "fig4_true_vs_inferred.png", n_char)
    table1 = tables["table1"]
    goals, informative = goals_of(table1)
    env = {"python": sys.version.split()[0], "torch": torch.__version__, "torch_threads": run.torch_threads,
           "machine": platform.machine(), "processor": platform.processor() or platform.machine()}
    write_text(tmp / "config.yaml", yaml.safe_dump(resolved, sort_keys=False))
    write_text(tmp / "REPORT.md", report_markdown(cfg, table1, tables["fig2_robustness"], tables["fig3_length"],
                                                  tables["fig5_families"], goals, informative, resolved, env,
                                                  held, time.time() - t0))
    shutil.rmtree(run.work)  # generated datasets: reproducible from config.yaml, too big to keep
    files = sorted(p.name for p in tmp.iterdir() if p.is_file())
    summary = {"goals": goals, "goals_met": all(goals.values()), "informative": informative,
               "table1": t1_rows,
               "wall_time_s": round(time.time() - t0, 1), "files": files + ["summary.json"],
               "trained": run.trained, "environment": env, "quick": cfg.quick}
    write_json(tmp / "summary.json", json_safe(summary))  # strict JSON: NaN as null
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
    from charsim.config import build_config, resolve_scenario
    from charsim.datasets import read_metadata

    if data is not None:
        try:
            conf = read_metadata(data).get("config")
            if conf:
                return build_config(conf, source=f"metadata of '{data}'")
        except ConfigError:
            pass
    return resolve_scenario()


def _family_scenario(base: Any, family: str, low: float, high: float) -> Any:
    from charsim.config import override

    return override(base, **{"character.family": family, "character.low": low, "character.high": high})


def _generate(scn: Any, cfg: PaperConfig, episodes: int, seed: int, out: Path) -> Path:
    from charsim import datasets

    datasets.generate(scn, episodes=episodes, seed=seed, out=out, episode_s=cfg.episode_s,
                      density=list(cfg.density), workers=cfg.workers, min_steps=10)
    return out

