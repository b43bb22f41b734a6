"""``charsim eval paper``: the quick reproduction through CliRunner (files, columns, numbers)
and bad input (one-line error naming the value, exit code 2, nothing half-written).

Two tiny policy datasets are generated once (seconds); the quick report trains its tiny
IINs itself and generates its own family datasets (well under a minute on 2 cores).
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
import torch
import yaml
from typer.testing import CliRunner

from charsim import datasets
from charsim.cli.app import app
from charsim.config import example_scenarios, load_config
from charsim.evaluation.paper import PAPER_TABLE1, quick_config
from charsim.iin.model import IINNet, IINSpec, save_iin


torch.set_num_threads(1)
runner = CliRunner()
N_QUICK = 40


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("paper")
    cfg = load_config(example_scenarios()["default"])
    tr, ho = root / "train.parquet", root / "held.parquet"
    datasets.generate(cfg, episodes=2, seed=11, out=tr, episode_s=60.0, min_steps=10, density=[600.0])
    datasets.generate(cfg, episodes=1, seed=12, out=ho, episode_s=60.0, min_steps=10, density=[600.0])
    short = root / "short.parquet"  # trajectories of <= 100 steps: too short for l = 200
    datasets.generate(cfg, episodes=1, seed=13, out=short, episode_s=10.0, min_steps=5, density=[600.0])
    return {"train": tr, "held": ho, "short": short, "root": root}


@pytest.fixture(scope="module")
def report(data: dict[str, Path]) -> tuple[Path, str]:
    out = data["root"] / "report"
    res = runner.invoke(app, ["eval", "paper", "--quick", "--train", str(data["train"]), "--held-out",
                              str(data["held"]), "--n", str(N_QUICK), "--out", str(out), "--seed", "3"])
    assert res.exit_code == 0, res.output
    return out, res.output


@pytest.mark.slow  # the quick report: trains small IINs, fits IRC/VI (~2 min)
def test_quick_report_writes_every_file(report: tuple[Path, str]) -> None:
    out, output = report
    names = {p.name for p in out.iterdir()}
    figs = {"fig2_robustness", "fig3_length", "fig4_true_vs_inferred", "fig5_families"}
    tables = {"table1", *figs, "fig5_families_binned"}
    assert {f"{f}.png" for f in figs} <= names
    assert {f"{t}.csv" for t in tables} | {f"{t}.parquet" for t in tables} <= names
    assert {"REPORT.md", "config.yaml", "summary.json", "estimates.parquet", "models"} <= names
    assert not any(n.startswith(".") for n in names)  # no temporary or work directory left
    for f in figs:
        assert (out / f"{f}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert {p.name for p in (out / "models").iterdir()} >= {"lstm", "ff", "lstm_l50_s0", "lstm_l50_s0.1",
                                                           "lstm_l10_s0", "lstm_gaussian", "lstm_poisson",
                                                           "lstm_gamma"}
    assert "Table 1" in output and "report in" in output


@pytest.mark.slow  # the quick report: trains small IINs, fits IRC/VI (~2 min)
def test_table1_columns_rows_and_paper_numbers(report: tuple[Path, str]) -> None:
    out, _ = report
    t1 = pd.read_parquet(out / "table1.parquet")
    pd.testing.assert_frame_equal(t1, pd.read_csv(out / "table1.csv"), check_dtype=False, check_exact=False)
    for col in ("method", "l", "in_paper", "accuracy_mean", "accuracy_std", "accuracy_3std", "accuracy_3se",
                "n", "prior_accuracy_mean", "seconds_per_inference", "latency_s", "complexity",
                "paper_accuracy_mean", "paper_accuracy_pm", "paper_runtime_s"):
        assert col in t1.columns, col
    cells = set(zip(t1.method, t1.l))
    assert set(PAPER_TABLE1) <= cells  # every cell of the paper's table, at the paper's l
    assert {("VI (trajectory)", 200), ("Proposed (Feedforward)", 200)} <= cells  # the extras
    assert (t1.n == N_QUICK).all()
    assert t1.accuracy_mean.between(0.5, 1.0).all()
    assert t1.accuracy_3std.to_numpy() == pytest.approx(3 * t1.accuracy_std.to_numpy())
    # the l_train = l rows come from Figure 3's networks (accuracy only)
    diag = t1[t1.method == "Proposed (LSTM, l_train = l)"]
    assert list(diag.l) == [10] and not diag.in_paper.any()
    timed = t1[t1.method != "Proposed (LSTM, l_train = l)"]
    assert (timed.seconds_per_inference > 0).all() and (timed.latency_s > 0).all()
    lstm = t1[(t1.method == "Proposed (LSTM)") & (t1.l == 200)].iloc[0]
    assert lstm.paper_accuracy_mean == 0.9633 and lstm.paper_runtime_s == 0.006
    irc = t1[(t1.method == "IRC") & (t1.l == 200)].iloc[0]
    assert irc.irc_loglik_last > irc.irc_loglik_first  # the likelihood rose
    # one online update (a new pair in, the estimate out) is cheaper than a 200-step window;
    # IRC and trajectory VI have no online step (per-point VI has: one fit per new pair)
    assert 0 < lstm.online_update_s < lstm.latency_s
    assert (timed[timed.method.isin(["Proposed (LSTM)", "Proposed (Feedforward)", "VI"])].online_update_s > 0).all()
    assert timed[timed.method.isin(["IRC", "VI (trajectory)"])].online_update_s.isna().all()
    assert irc.seconds_per_inference > lstm.seconds_per_inference  # the IIN is the fast one
    md = (out / "REPORT.md").read_text()
    assert "## Table 1" in md and "0.9633" in md and "91.472 s" in md and "Quick version" in md
    assert "online update (B=1)" in md and "over one online update of the LSTM" in md
    assert "timed in turn" in md and "79x per 200-sample trajectory" in md
    assert "charsim eval paper" in md and "--quick" in md  # the command that made it
    for f in ("fig2_robustness.png", "fig3_length.png", "fig4_true_vs_inferred.png", "fig5_families.png"):
        assert f"]({f})" in md


@pytest.mark.slow  # the quick report: trains small IINs, fits IRC/VI (~2 min)
def test_figure_tables_and_every_inference(report: tuple[Path, str]) -> None:
    out, _ = report
    q = quick_config()
    f2 = pd.read_csv(out / "fig2_robustness.csv")
    assert {"sigma_train", "sigma_test", "l", "accuracy_mean", "accuracy_3std"} <= set(f2.columns)
    assert len(f2) == len(q.sigma_train) * len(q.sigma_test)
    f3 = pd.read_csv(out / "fig3_length.csv")
    assert {"l_train", "l_test", "accuracy_mean"} <= set(f3.columns)
    assert sorted(set(f3.l_test)) == list(q.l_test)
    f4 = pd.read_csv(out / "fig4_true_vs_inferred.csv")
    assert set(f4.method) == {"Proposed (LSTM)", "Proposed (Feedforward)", "VI"}
    assert {"component", "true_mid", "inferred_mean", "inferred_std", "count"} <= set(f4.columns)
    assert set(f4.component) == {1, 2, 3}
    f5 = pd.read_csv(out / "fig5_families.csv")
    assert set(f5.family) == {"gaussian", "poisson", "gamma"} and set(f5.l) == set(q.family_lengths)
    est = pd.read_parquet(out / "estimates.parquet")
    assert {"experiment", "method", "l", "traj_id", "c_mu_1", "c_mu_hat_3", "c_sigma_hat_1", "accuracy"} <= set(est.columns)
    t1 = pd.read_csv(out / "table1.csv")
    assert (est.experiment == "table1").sum() == t1[t1.method != "Proposed (LSTM, l_train = l)"].n.sum()
    # a Table 1 cell is the mean of its inferences
    one = est[(est.experiment == "table1") & (est.method == "IRC") & (est.l == 100)]
    assert one.accuracy.mean() == pytest.approx(t1[(t1.method == "IRC") & (t1.l == 100)].accuracy_mean.iloc[0])
    s = json.loads((out / "summary.json").read_text())
    assert set(s["goals"]) == {"lstm_accuracy>=irc_at_every_l", "lstm>=1000x_faster_than_irc_per_inference",
                               "lstm_accuracy>=vi", "lstm_accuracy>=feedforward"}
    assert s["goals_met"] == all(s["goals"].values())
    assert set(s["informative"]) == {"lstm_window>=1000x_faster_than_irc_window_batched"}
    t1j = pd.DataFrame(s["table1"])
    lstm = t1j[t1j.method == "Proposed (LSTM)"].set_index("l")
    assert (lstm.interleaved_rounds == q.latency_repeats).all() and (lstm.interleaved_speedup > 1).all()
    assert s["goals"]["lstm>=1000x_faster_than_irc_per_inference"] == bool(
        (lstm.interleaved_speedup >= 1000).all())
    irc = t1j[t1j.method == "IRC"].set_index("l")
    assert s["informative"]["lstm_window>=1000x_faster_than_irc_window_batched"] == bool(
        (irc.seconds_per_inference >= 1000 * lstm.seconds_per_inference).all())
    assert s["quick"] is True and "REPORT.md" in s["files"]


@pytest.mark.slow  # the quick report: trains small IINs, fits IRC/VI (~2 min)
def test_non_empty_out_is_refused_and_overwrite_is_explicit(report: tuple[Path, str]) -> None:
    out, _ = report
    before = sorted(p.name for p in out.iterdir())
    res = runner.invoke(app, ["eval", "paper", "--quick", "--out", str(out)])
    assert res.exit_code == 2
    assert str(out) in res.output and "--overwrite" in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert sorted(p.name for p in out.iterdir()) == before


@pytest.mark.slow  # the quick report: trains small IINs, fits IRC/VI (~2 min)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(data: dict[str, Path], tmp_path: Path) -> None:
    ff = tmp_path / "ff_model"
    save_iin(IINNet(IINSpec(arch="ff", hidden=4)), ff)
    other = tmp_path / "obs19"
    save_iin(IINNet(IINSpec(arch="lstm", obs_dim=19, hidden=4)), other)
    h, tr = str(data["held"]), str(data["train"])
    cases = [
        (["--train", str(tmp_path / "missing.parquet"), "--held-out", h], "missing.parquet"),
        (["--train", tr, "--held-out", str(tmp_path / "gone.parquet")], "gone.parquet"),
        (["--train", tr, "--held-out", h, "--n", "1"], "--n 1; need an integer >= 2"),
        (["--train", tr, "--held-out", h, "--noise", "-0.5"], "--noise -0.5"),
        (["--train", tr, "--held-out", h, "--irc-k", "0"], "--irc-k 0"),
        (["--train", tr, "--held-out", h, "--seed", "-1"], "--seed -1"),
        (["--train", tr, "--held-out", h, "--lstm", str(ff)], "'ff' IIN"),
        (["--train", tr, "--held-out", h, "--lstm", str(other)], "19"),
        (["--train", tr, "--held-out", h, "--lstm", str(tmp_path / "nope")], "nope"),
        (["--train", tr, "--held-out", str(data["short"])], ">= 200 steps"),
        (["--train", tr, "--held-out", h, "--iin-config", str(tmp_path / "no.yaml")], "no.yaml"),
    ]
    for args, named in cases:
        out = tmp_path / "rep"
        res = runner.invoke(app, ["eval", "paper", "--quick", "--out", str(out), *args])
        assert res.exit_code == 2, (args, res.output)
        assert named in res.output, (args, res.output)
        assert len(res.output.strip().splitlines()) == 1, res.output
        assert not out.exists(), args
        assert not any(p.name.startswith(".rep") for p in tmp_path.iterdir()), args


@pytest.mark.slow  # the quick report: trains small IINs, fits IRC/VI (~2 min)
def test_overwrite_replaces_a_non_empty_out(data: dict[str, Path], report: tuple[Path, str],
                                           tmp_path: Path) -> None:
    out = tmp_path / "old"
    out.mkdir()
    (out / "stale.txt").write_text("from an earlier run")
    models = report[0] / "models"  # given IINs and --table1-only: no training data is needed or generated
    res = runner.invoke(app, ["eval", "paper", "--quick", "--held-out", str(data["held"]), "--lstm",
                              str(models / "lstm"), "--ff", str(models / "ff"), "--n", "10", "--out", str(out),
                              "--overwrite", "--table1-only", "--noise", "0.1"])
    assert res.exit_code == 0, res.output
    assert not (out / "stale.txt").exists() and (out / "REPORT.md").is_file()
    t1 = pd.read_csv(out / "table1.csv")
    assert (t1.n == 10).all()
    # --table1-only: every method of Table 1 (no l_train = l rows: those come from Figure 3), no figures 2, 3, 5
    assert set(t1.method) == {"Proposed (LSTM)", "IRC", "Proposed (Feedforward)", "VI", "VI (trajectory)"}
    assert (out / "fig4_true_vs_inferred.png").is_file()
    assert not any((out / f"{f}.png").exists() for f in ("fig2_robustness", "fig3_length", "fig5_families"))
    assert pd.read_csv(out / "fig2_robustness.csv").empty and pd.read_csv(out / "fig5_families.csv").empty
    assert not any((out / "models").iterdir())  # nothing trained
    assert yaml.safe_load((out / "config.yaml").read_text())["train"] == "(not needed)"
    md = (out / "REPORT.md").read_text()
    assert "--table1-only" in md and "sigma_test = 0.1" in md and "## Figure 2" not in md
    est = pd.read_parquet(out / "estimates.parquet")
    assert set(est.experiment) == {"table1"} and (est.noise == 0.1).all()


class _CountingOnline:
    """An online estimator stand-in that records every step and reset it is given."""

    online = True

    def __init__(self) -> None:
        self.steps: list[tuple[int, float]] = []
        self.resets = 0

    def reset(self, batch: int) -> None:
        assert batch == 1
        self.resets += 1

    def step(self, x_t, decision=None) -> None:  # noqa: ANN001
        assert x_t.shape[0] == 1
        self.steps.append((self.resets, float(x_t[0, 0])))


def test_online_update_times_the_same_number_of_steps_for_any_window_length() -> None:
    """_online_update: exactly ``steps`` timed updates over the windows in turn (a fresh
    state per window, round again when they hold fewer), valid steps only; None offline."""
    import numpy as np

    from charsim.evaluation.paper.timing import online_update as _online_update

    x = np.arange(3 * 4 * 2, dtype=np.float32).reshape(3, 4, 2)
    mask = np.array([[1, 1, 1, 0], [1, 1, 0, 0], [1, 1, 1, 1]], dtype=bool)
    dec = np.ones((3, 4), dtype=bool)
    est = _CountingOnline()
    got, n = _online_update(est, x, mask, dec, 11)  # type: ignore[arg-type]
    assert isinstance(got, float) and got >= 0.0
    assert len(est.steps) == 11 == n
    # windows 0, 1, 2 (3 + 2 + 4 valid steps), then window 0 again for the last 2
    assert est.resets == 4
    assert [v for _, v in est.steps] == [0, 2, 4, 8, 10, 16, 18, 20, 22, 0, 2]
    assert _online_update(est, x, np.zeros_like(mask), dec, 5) == (None, 0)  # type: ignore[arg-type]
    offline = _CountingOnline()
    offline.online = False
    assert _online_update(offline, x, mask, dec, 5) == (None, 0)  # type: ignore[arg-type]
    assert offline.steps == []
    # a time budget stops it early, but not before min_steps
    slow = _CountingOnline()
    _, n = _online_update(slow, x, mask, dec, 1000, budget_s=0.0, min_steps=4)  # type: ignore[arg-type]
    assert n == 4 == len(slow.steps)


class _Refit:
    """An offline estimator stand-in whose fit takes a set wall time."""

    online = False

    def __init__(self, wall: float) -> None:
        self.wall = wall
        self.windows: list[float] = []

    def estimate(self, x, mask, dec):  # noqa: ANN001
        import types
        self.windows.append(float(x[0, 0, 0]))
        return types.SimpleNamespace(wall_s=self.wall)


def test_interleaved_speedup_alternates_one_fit_and_a_block_of_updates() -> None:
    """_interleaved_speedup: per round one refit of window i, then ``block`` updates on
    window i's valid pairs (a fresh state when they run out); the ratio of medians."""
    import numpy as np

    from charsim.evaluation.paper.timing import interleaved_speedup as _interleaved_speedup

    x = np.arange(3 * 4 * 2, dtype=np.float32).reshape(3, 4, 2)
    mask = np.array([[1, 1, 1, 0], [1, 1, 0, 0], [1, 1, 1, 1]], dtype=bool)
    dec = np.ones((3, 4), dtype=bool)
    on, refit = _CountingOnline(), _Refit(wall=0.5)
    got = _interleaved_speedup(on, refit, x, mask, dec, rounds=4, block=5)  # type: ignore[arg-type]
    assert refit.windows == [0, 8, 16, 0]  # windows 0, 1, 2, 0
    assert len(on.steps) == 20
    # round 2 (window 1, 2 valid pairs): 2 + 2 + 1 updates, a reset each time they run out
    assert [v for _, v in on.steps[5:10]] == [8, 10, 8, 10, 8]
    assert on.resets == 2 + 3 + 2 + 2  # 3, 2, 4, 3 valid pairs for 5 updates each
    assert got["interleaved_rounds"] == 4 and got["interleaved_irc_s"] == 0.5
    assert got["interleaved_speedup"] == pytest.approx(0.5 / got["interleaved_update_s"], rel=0.5)
    assert got["interleaved_speedup"] > 1.0
