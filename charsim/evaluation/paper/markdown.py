"""The goals of the paper reproduction and its ``REPORT.md``."""

from __future__ import annotations

import math
from typing import Any

import pandas as pd

from charsim.evaluation.paper.config import (
    FAMILY_BOX,
    PAPER_LSTM_200_SAMPLES_S,
    PAPER_RUNTIME_S,
    SPEEDUP_GOAL,
    PaperConfig,
)
from charsim.evaluation.paper.scoring import HeldOut

__all__ = ["goals_of", "report_markdown"]


def goals_of(t1: pd.DataFrame) -> tuple[dict[str, bool], dict[str, bool]]:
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
        # timed in turn (interleaved_speedup)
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


def report_markdown(cfg: PaperConfig, t1: pd.DataFrame, f2: pd.DataFrame, f3: pd.DataFrame, f5: pd.DataFrame,
              goals: dict[str, bool], informative: dict[str, bool], resolved: dict[str, Any],
              env: dict[str, Any], held: HeldOut,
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
