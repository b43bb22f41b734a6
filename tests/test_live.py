"""Online inference in a live simulation, and the IIN commands of the CLI.

A tiny IIN is trained once per module on a short policy dataset (seconds); the live
tests check the per-step records against offline inference on the same pairs, the SUMO
parameters, partial visibility and final estimates; the CLI tests run ``train iin``,
``infer``, ``eval iin`` and ``run`` with inference through CliRunner.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from charsim import datasets
from charsim.cli.app import app
from charsim.config import example_scenarios, load_config, override
from charsim.iin.data import pairs_from_frame, read_pairs
from charsim.iin.infer import infer_sequences
from charsim.iin.model import IINNet, IINSpec, load_iin, save_iin
from charsim.iin.train import IINTrainConfig, train_iin
from charsim.pipeline import build_session

runner = CliRunner()
TINY = IINTrainConfig(hidden=16, length=30, epochs=2, batches_per_epoch=15, batch=16,
                      val_windows=32, patience=5, lr=5e-3)


def default_cfg(**dotted: object):  # noqa: ANN201
    return override(load_config(example_scenarios()["default"]), **dotted)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data") / "d.parquet"
    datasets.generate(default_cfg(), episodes=2, seed=3, out=out, episode_s=40.0, min_steps=20,
                      density=[600.0])
    return out


@pytest.fixture(scope="module")
def model(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("iin") / "m"
    train_iin(dataset, TINY, out)
    return out


@pytest.fixture(scope="module")
def live_run(model: Path):  # noqa: ANN201
    cfg = default_cfg(**{"sim.steps": 300, "sim.seed": 4, "inference.enabled": True,
                         "inference.model": str(model), "inference.publish_interval": 0.1})
    session = build_session(cfg)
    published: dict[str, float] = {}
    with session:
        for st in session.steps():
            if st.index == 250:
                live = session.hooks["inference"]
                for vid in live.online.active[:3]:
                    published[vid] = float(session.world.api.vehicle.getParameter(vid, "charsim.c_mu.1"))
                expected = {vid: float(live.last[vid][0][0]) for vid in published}
    return session, published, expected


def test_live_estimates_equal_offline_inference_on_the_same_pairs(live_run) -> None:  # noqa: ANN001
    session, _, _ = live_run
    steps = session.steps_frame()
    est = session.hooks["inference"].estimates_frame()
    est = est[est.kind == "controlled"]
    assert len(est) == len(steps) > 100  # noise 0, no range: every controlled vehicle-step
    df = steps.assign(traj_id=pd.factorize(steps.vehicle_id)[0])
    ts = pairs_from_frame(df)
    mu, sg = infer_sequences(session.hooks["inference"].net, ts)
    off = pd.DataFrame({"vehicle_id": np.repeat(ts.vehicle_id, ts.lengths), "step": ts.steps,
                        "mu1": mu[:, 0], "sg3": sg[:, 2]})
    m = est.merge(off, on=["vehicle_id", "step"])
    assert len(m) == len(est)
    np.testing.assert_allclose(m.c_mu_hat_1, m.mu1, atol=1e-5)
    np.testing.assert_allclose(m.c_sigma_hat_3, m.sg3, atol=1e-5)


def test_estimates_are_published_as_sumo_parameters(live_run) -> None:  # noqa: ANN001
    _, published, expected = live_run
    assert published
    for vid, v in published.items():
        assert v == pytest.approx(expected[vid], abs=1e-4)


def test_estimates_stay_in_the_box_and_final_ones_are_kept(live_run) -> None:  # noqa: ANN001
    session, _, _ = live_run
    est = session.hooks["inference"].estimates_frame()
    mu = est[[f"c_mu_hat_{j}" for j in (1, 2, 3)]].to_numpy()
    assert mu.min() >= 0.0 and mu.max() <= 1.0
    assert est[[f"c_sigma_hat_{j}" for j in (1, 2, 3)]].to_numpy().min() > 0
    acc = session.hooks["inference"].accuracy_frame(session.world)
    n_seen = est[est.kind == "controlled"].groupby("vehicle_id").size()
    assert set(acc.vehicle_id) == set(n_seen.index)
    assert (acc.set_index("vehicle_id").steps == n_seen.reindex(acc.vehicle_id).to_numpy()).all()
    # accuracy column is the paper's formula on the final estimate
    r = acc.iloc[0]
    want = 1 - sum((r[f"c_mu_{j}"] - r[f"c_mu_hat_{j}"]) ** 2 for j in (1, 2, 3)) / 3
    assert r.accuracy == pytest.approx(want)
    s = session.summary()["inference"]
    assert s["vehicles"] == int((acc.steps >= 50).sum())


def test_partial_visibility_sees_only_vehicles_in_range(model: Path) -> None:
    cfg = default_cfg(**{"sim.steps": 200, "sim.seed": 4, "inference.enabled": True,
                         "inference.model": str(model), "observer.sensing_range": 40.0})
    session = build_session(cfg)
    rows_seen = 0
    with session:
        for st in session.steps():
            ids = st.observation.ids + (st.watched.observation.ids if st.watched else [])
            if ids:
                pos = session.world.positions(ids)
                centre = np.array(session.world.centre)
                inside = {v for v, p in zip(ids, pos) if np.hypot(*(p - centre)) <= 40.0}
                rows_seen += len(inside)
    est = session.hooks["inference"].estimates_frame()
    assert len(est) == rows_seen
    assert (est.kind == "controlled").sum() < len(session.steps_frame())


def test_observer_noise_changes_estimates_and_is_seeded(model: Path) -> None:
    def run(noise: float, seed: int) -> pd.DataFrame:
        cfg = default_cfg(**{"sim.steps": 120, "sim.seed": seed, "inference.enabled": True,
                             "inference.model": str(model), "observer.noise": noise})
        s = build_session(cfg)
        with s:
            s.run()
        return s.hooks["inference"].estimates_frame()

    a, b, c = run(0.1, 4), run(0.1, 4), run(0.0, 4)
    pd.testing.assert_frame_equal(a, b)
    assert not np.allclose(a.c_mu_hat_1, c.c_mu_hat_1)


def test_the_estimates_plot_reads_the_rows_of_the_vehicles_it_draws_only(
        model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """estimates.png draws the 4 longest-observed vehicles; only their rows are read (a
    long session's whole table of estimates, millions of rows, was read for it)."""
    import charsim.plots

    got: list[pd.DataFrame] = []
    monkeypatch.setattr(charsim.plots, "plot_estimates", lambda est, veh, path, k: got.append(est))
    cfg = default_cfg(**{"sim.steps": 400, "sim.seed": 2, "inference.enabled": True,
                         "inference.model": str(model)})
    with build_session(cfg) as s:
        s.record_to(tmp_path / "run", chunk_steps=100)
        s.run()
        s.save()
    every = pd.read_parquet(tmp_path / "run" / "estimates.parquet")
    longest = every.groupby("vehicle_id").size().sort_values(ascending=False)
    assert len(longest) > 4 and longest.iloc[3] > longest.iloc[4]  # no tie at the cut
    (est,) = got
    assert set(est.vehicle_id) == set(longest.index[:4])
    want = every[every.vehicle_id.isin(longest.index[:4])][list(est.columns)]
    pd.testing.assert_frame_equal(est, want.reset_index(drop=True))


# ---------------------------------------------------------------------------- CLI


def test_cli_run_with_inference_writes_estimates_plot_and_accuracy(model: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", "--steps", "150", "--seed", "2", "--inference", "--iin", str(model),
                              "--noise", "0.05", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert {"estimates.parquet", "estimates.png", "summary.json", "steps.parquet"} <= {p.name for p in out.iterdir()}
    assert (out / "estimates.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["inference"]["noise"] == 0.05
    veh = pd.read_parquet(out / "vehicles.parquet")
    assert {"c_mu_hat_1", "accuracy", "prior_accuracy"} <= set(veh.columns)
    assert "prior-mean guess" in res.output or "no vehicle was observed" in res.output


@pytest.mark.parametrize("args, named", [
    (["--noise", "-1"], "noise"),
    (["--iin", "/nonexistent/iin"], "/nonexistent/iin"),
    (["--window", "0"], "window"),
])
def test_cli_run_bad_inference_input(args: list[str], named: str, tmp_path: Path) -> None:
    out = tmp_path / "r"
    res = runner.invoke(app, ["run", "--steps", "5", "--inference", "--out", str(out), *args])
    assert res.exit_code == 2
    assert named in res.output and "Traceback" not in res.output
    assert not out.exists()


def test_cli_run_refuses_a_window_for_a_last_readout_iin(tmp_path: Path) -> None:
    """An IIN that reads its estimate from the latest output has no average to window."""
    torch.manual_seed(0)
    save_iin(IINNet(IINSpec(hidden=8, readout="last")), tmp_path / "m")
    out = tmp_path / "r"
    res = runner.invoke(app, ["run", "--steps", "5", "--inference", "--iin", str(tmp_path / "m"),
                              "--window", "20", "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "inference.window=20" in res.output and "readout 'last'" in res.output
    assert "Traceback" not in res.output and not out.exists()
    res = runner.invoke(app, ["run", "--steps", "5", "--inference", "--iin", str(tmp_path / "m"),
                              "--out", str(out)])
    assert res.exit_code == 0, res.output


def test_cli_train_iin_infer_and_eval(dataset: Path, tmp_path: Path) -> None:
    m = tmp_path / "m"
    res = runner.invoke(app, ["train", "iin", "--data", str(dataset), "--hidden", "8", "--length", "20",
                              "--epochs", "1", "--out", str(m)])
    assert res.exit_code == 0, res.output
    assert {"iin.pt", "train.yaml", "training.json"} == {p.name for p in m.iterdir()}
    assert load_iin(m).spec.readout == "mean"
    res = runner.invoke(app, ["train", "iin", "--data", str(dataset), "--hidden", "8", "--length", "20",
                              "--epochs", "1", "--readout", "last", "--out", str(tmp_path / "m_last")])
    assert res.exit_code == 0, res.output
    assert load_iin(tmp_path / "m_last").spec.readout == "last"
    est = tmp_path / "est.parquet"
    res = runner.invoke(app, ["infer", "--model", str(m), "--data", str(dataset), "--out", str(est)])
    assert res.exit_code == 0, res.output
    df = pd.read_parquet(est)
    assert list(df.columns) == (["traj_id", "vehicle_id", "step"] + [f"c_mu_hat_{j}" for j in (1, 2, 3)]
                                + [f"c_sigma_hat_{j}" for j in (1, 2, 3)])
    assert len(df) == len(pd.read_parquet(dataset, columns=["step"]))
    rep = tmp_path / "rep.json"
    res = runner.invoke(app, ["eval", "iin", "--model", str(m), "--data", str(dataset), "--n", "40",
                              "--lengths", "5,20", "--noises", "0,0.1", "--robust-length", "20",
                              "--out", str(rep)])
    assert res.exit_code == 0, res.output
    r = json.loads(rep.read_text())
    assert [c["l"] for c in r["by_length"]] == [5, 20]
    assert [c["noise"] for c in r["robustness"]] == [0.0, 0.1]
    assert all(c["n"] == 40 for c in r["by_length"])


def test_cli_iin_bad_input(dataset: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    save_iin(IINNet(IINSpec(obs_dim=19)), other)
    cases = [
        (["train", "iin", "--data", str(dataset), "--noise", "-1", "--out", str(tmp_path / "a")], "noise"),
        (["train", "iin", "--data", str(tmp_path / "missing.parquet"), "--out", str(tmp_path / "b")], "missing.parquet"),
        (["train", "iin", "--data", str(dataset), "--arch", "cnn", "--out", str(tmp_path / "c")], "arch"),
        (["train", "iin", "--data", str(dataset), "--readout", "median", "--out", str(tmp_path / "h")], "readout"),
        (["train", "iin", "--data", str(dataset), "--arch", "ff", "--readout", "last", "--out", str(tmp_path / "i")],
         "readout 'last' needs arch 'lstm'"),
        (["infer", "--model", str(other), "--data", str(dataset), "--out", str(tmp_path / "e.parquet")], "19"),
        (["infer", "--model", str(tmp_path / "nope"), "--data", str(dataset), "--out", str(tmp_path / "f.parquet")], "nope"),
        (["infer", "--data", str(dataset), "--noise", "-0.5", "--out", str(tmp_path / "g.parquet")], "noise"),
        (["eval", "iin", "--data", str(dataset), "--lengths", "0", "--model", str(other)], "--lengths"),
    ]
    for args, named in cases:
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        assert named in res.output, (args, res.output)
        assert len(res.output.strip().splitlines()) == 1, res.output
    for name in ("a", "b", "c", "h", "i", "e.parquet", "f.parquet", "g.parquet"):
        assert not (tmp_path / name).exists(), name


def test_dataset_pairs_are_what_the_session_observed(dataset: Path) -> None:
    ts = read_pairs(dataset)
    df = pd.read_parquet(dataset)
    one = df[df.traj_id == ts.traj_id[0]].sort_values("step")
    np.testing.assert_array_equal(ts.x[: ts.lengths[0], :20], one[[f"obs_{j}" for j in range(20)]].to_numpy(np.float32))
    np.testing.assert_array_equal(ts.x[: ts.lengths[0], 20:], one[["act_0", "act_1"]].to_numpy(np.float32))
    assert ts.mu[0].tolist() == one[["c_mu_1", "c_mu_2", "c_mu_3"]].iloc[0].tolist()


def test_saved_model_reloads_with_identical_outputs(model: Path) -> None:
    net = load_iin(model)
    x = torch.randn(2, 7, net.spec.in_dim)
    a = net(x)[0]
    b = load_iin(model / "iin.pt")(x)[0]
    assert torch.equal(a, b)


def test_relabelling_with_the_true_character_reproduces_the_recorded_actions(dataset: Path) -> None:
    from charsim.datasets import read_metadata
    from charsim.iin.relabel import relabeller_for

    ts = read_pairs(dataset)
    rl = relabeller_for(dataset, ts, read_metadata(dataset), None)
    rng = np.random.default_rng(0)
    idx, mask, traj = ts.sample_index(rng, 32, 40)
    a = rl.actions(idx, ts.mu[traj], ts.sigma[traj])
    np.testing.assert_allclose(a, ts.x[idx][:, :, 20:], atol=1e-5)
    # another character gives other actions: the policy's actions carry the character
    other = rl.actions(idx, 1.0 - ts.mu[traj], ts.sigma[traj])
    assert np.abs(other[:, :, 0] - a[:, :, 0]).mean() > 0.02


def test_relabel_training_runs_and_rejects_non_policy_data(dataset: Path, tmp_path: Path) -> None:
    cfg = TINY.model_copy(update={"relabel": 0.5, "epochs": 1})
    s = train_iin(dataset, cfg, tmp_path / "m")
    assert s["epochs_run"] == 1 and (tmp_path / "m" / "iin.pt").is_file()
    df = pd.read_parquet(dataset)
    plain = tmp_path / "plain.parquet"
    df.to_parquet(plain)  # same rows, no charsim metadata: the policy is unknown
    from charsim.errors import ConfigError

    with pytest.raises(ConfigError, match="metadata"):
        train_iin(plain, cfg, tmp_path / "m2")
    assert not (tmp_path / "m2").exists()


def test_decision_flags_and_encoder_live_equals_offline(dataset: Path, tmp_path: Path) -> None:
    """A net that takes the decision flags (and a per-step encoder) gets the session's own
    decision schedule live, and the same flags offline (from step % repeat and first rows)."""
    torch.set_num_threads(1)
    cfg = TINY.model_copy(update={"decision_input": True, "encoder": 1})
    train_iin(dataset, cfg, tmp_path / "m")
    net = load_iin(tmp_path / "m")
    meta = datasets.read_metadata(dataset)
    repeat = round(meta["decision_interval_s"] / meta["step_length_s"])
    assert net.spec.decision_repeat == repeat == 5 and net.spec.encoder == 1
    x = torch.zeros(2, 4, net.spec.in_dim)
    with pytest.raises(ValueError, match="decision"):
        net(x)
    # the flag is an input: flipping it changes the outputs
    a = net(x, decision=torch.ones(2, 4, dtype=torch.bool))[0]
    b = net(x, decision=torch.zeros(2, 4, dtype=torch.bool))[0]
    assert not torch.allclose(a, b)
    scen = default_cfg(**{"sim.steps": 200, "sim.seed": 5, "inference.enabled": True,
                          "inference.model": str(tmp_path / "m")})
    seen: set[str] = set()
    with build_session(scen) as session:
        for st in session.steps():
            ids = st.observation.ids
            if len(ids):
                assert st.decided is not None and len(st.decided) == len(ids)
                want = [st.index % repeat == 0 or v not in seen for v in ids]
                assert st.decided.tolist() == want
                seen.update(ids)
        steps = session.steps_frame()
        est = session.hooks["inference"].estimates_frame()
        est = est[est.kind == "controlled"]
    ts = pairs_from_frame(steps.assign(traj_id=pd.factorize(steps.vehicle_id)[0]))
    mu, _ = infer_sequences(net, ts)
    off = pd.DataFrame({"vehicle_id": np.repeat(ts.vehicle_id, ts.lengths), "step": ts.steps, "mu": mu[:, 0]})
    m = est.merge(off, on=["vehicle_id", "step"])
    assert len(m) == len(est) > 100
    np.testing.assert_allclose(m["c_mu_hat_1"], m["mu"], atol=1e-5)


def test_policy_inputs_are_zero_at_the_true_character_and_live_equals_offline(
        dataset: Path, tmp_path: Path) -> None:
    """policy_inputs: the residual ã − Π(õ_d, c) against the shipped policy at a
    trajectory's own character is 0 at every step (actions held between decisions); a net
    trained with them infers the same live (held actions carried per vehicle) as offline."""
    from charsim.errors import ConfigError
    from charsim.iin.train import anchor_characters, policy_mlp, set_policy

    torch.set_num_threads(1)
    ts = read_pairs(dataset)
    meta = datasets.read_metadata(dataset)
    repeat = round(meta["decision_interval_s"] / meta["step_length_s"])
    pol = policy_mlp(None, ts.obs_dim + 6, ts.act_dim)
    assert pol["layers"][0] == 26 and pol["layers"][-1] == 2
    flags = ts.decision_flags(repeat)
    for j in range(min(3, len(ts))):
        s, n = int(ts.starts[j]), int(ts.lengths[j])
        own = (tuple(float(v) for v in ts.mu[j]) + tuple(float(v) for v in ts.sigma[j]),)
        spec = IINSpec(arch="lstm", obs_dim=ts.obs_dim, act_dim=ts.act_dim, hidden=8, encoder=1,
                       decision_repeat=repeat, policy_layers=pol["layers"], policy_anchors=own)
        net = IINNet(spec)
        set_policy(net, pol)
        x = torch.from_numpy(ts.x[s:s + n])[None]
        res, _ = net._policy_residuals(x, torch.from_numpy(flags[s:s + n])[None], None)
        assert float(res.abs().max()) < 1e-5
        other = IINNet(IINSpec(**{**spec.__dict__, "policy_anchors": anchor_characters(spec.space(), 1)}))
        set_policy(other, pol)
        res_c, _ = other._policy_residuals(x, torch.from_numpy(flags[s:s + n])[None], None)
        assert float(res_c.abs().mean()) > 1e-3  # another character: the actions differ
    cfg = TINY.model_copy(update={"policy_inputs": 9, "encoder": 1})
    train_iin(dataset, cfg, tmp_path / "m")
    net = load_iin(tmp_path / "m")
    assert len(net.spec.policy_anchors) == 9 and net.spec.decision_repeat == repeat
    assert net.spec.policy_anchors[0] == (0.5, 0.5, 0.5, 0.1, 0.1, 0.1)
    scen = default_cfg(**{"sim.steps": 200, "sim.seed": 5, "inference.enabled": True,
                          "inference.model": str(tmp_path / "m")})
    with build_session(scen) as session:
        for _ in session.steps():
            pass
        steps = session.steps_frame()
        est = session.hooks["inference"].estimates_frame()
        est = est[est.kind == "controlled"]
    live = pairs_from_frame(steps.assign(traj_id=pd.factorize(steps.vehicle_id)[0]))
    mu, _ = infer_sequences(net, live)
    off = pd.DataFrame({"vehicle_id": np.repeat(live.vehicle_id, live.lengths), "step": live.steps,
                        "mu": mu[:, 0]})
    m = est.merge(off, on=["vehicle_id", "step"])
    assert len(m) == len(est) > 100
    np.testing.assert_allclose(m["c_mu_hat_1"], m["mu"], atol=1e-5)
    from charsim.iin.train import load_iin_train_config

    with pytest.raises(ConfigError, match="policy_inputs=9 needs arch 'lstm'"):
        load_iin_train_config(None, arch="ff", policy_inputs=9)
    with pytest.raises(ConfigError, match="policy_inputs"):
        load_iin_train_config(None, policy_inputs=4)
    plain = tmp_path / "plain.parquet"
    pd.read_parquet(dataset).to_parquet(plain)  # no charsim metadata: no decision interval
    # named by the field set (it said decision_input, which this config does not set)
    with pytest.raises(ConfigError, match="^policy_inputs: 9 needs the dataset's decision interval"):
        train_iin(plain, cfg, tmp_path / "m2")
    assert not (tmp_path / "m2").exists()


# ---------------------------------------------------------------------------- every vehicle


def _run_all(model: Path, steps: int = 250, **dotted: object):  # noqa: ANN202
    cfg = default_cfg(**{"sim.steps": steps, "sim.seed": 6, "inference.enabled": True,
                         "inference.model": str(model), "inference.publish_interval": 0.1,
                         **dotted})
    session = build_session(cfg)
    seen: list = []
    with session:
        for st in session.steps():
            seen.append(st)
            if st.index == steps - 1:
                w = session.world
                bg = [v for v in session.hooks["inference"].online.active if w.kind_of(v) == "background"]
                published = {v: w.api.vehicle.getParameter(v, "charsim.c_mu.1") for v in bg[:3]}
    return session, seen, published


def test_every_vehicle_is_inferred_with_its_kind_and_controlled_estimates_are_unchanged(
        model: Path, tmp_path: Path) -> None:
    s_all, _, published = _run_all(model, **{"observer.noise": 0.05})
    s_ctl, _, _ = _run_all(model, **{"observer.targets": "controlled", "observer.noise": 0.05})
    live = s_all.hooks["inference"]
    est = live.estimates_frame()
    assert set(est.kind) == {"controlled", "background"}
    n_bg = sum(1 for r in s_all.world.records.values() if r.kind == "background" and r.depart_time)
    assert est[est.kind == "background"].vehicle_id.nunique() == n_bg > 5
    # background vehicles do not change what the controlled ones read as (their own noise)
    ctl = s_ctl.hooks["inference"].estimates_frame()
    assert set(ctl.kind) == {"controlled"}
    pd.testing.assert_frame_equal(est[est.kind == "controlled"].reset_index(drop=True),
                                  ctl.reset_index(drop=True))
    # published on background vehicles too
    assert published and all(v != "" and 0.0 <= float(v) <= 1.0 for v in published.values())
    # summary: accuracy over controlled; counts per kind
    summ = s_all.summary()["inference"]
    # equal but for float32 rounding: the IIN's batch holds the background vehicles too,
    # and the CPU's matrix kernels round a bigger batch differently in the last bit
    assert summ["accuracy_mean"] == pytest.approx(s_ctl.summary()["inference"]["accuracy_mean"],
                                                  rel=0, abs=1e-7)
    by = summ["by_kind"]
    assert by["background"]["vehicles"] == n_bg and by["external"]["vehicles"] == 0
    assert by["controlled"]["vehicles"] == ctl.vehicle_id.nunique()
    assert "accuracy_mean" not in by["background"]
    out = s_all.save(tmp_path / "run", plot=False)
    veh = pd.read_parquet(out / "vehicles.parquet")
    assert set(veh.kind) == {"controlled", "background"}
    assert (veh.kind == "controlled").tolist() == veh.controlled.tolist()
    bgv = veh[(veh.kind == "background") & veh.steps_observed.notna()]
    assert len(bgv) == n_bg and bgv.accuracy.isna().all() and bgv.c_mu_hat_1.notna().all()
    assert pd.read_parquet(out / "estimates.parquet").kind.isin(["controlled", "background"]).all()


def test_a_background_vehicles_action_is_what_it_did(model: Path) -> None:
    from charsim import spaces

    session, seen, _ = _run_all(model, steps=200)
    w = session.world
    checked = 0
    for st, nxt in zip(seen, seen[1:]):
        ws, wn = st.watched, nxt.watched
        assert ws is not None and set(ws.kinds) <= {"background"}
        np.testing.assert_array_equal(ws.observation.policy_character, 0.0)
        row = {v: i for i, v in enumerate(wn.observation.ids)}
        for i, vid in enumerate(ws.observation.ids):
            j = row.get(vid)
            if j is None:
                continue
            acc = (wn.observation.raw["speed"][j] - ws.observation.raw["speed"][i]) / w.dt
            want = spaces.encode_accel(acc, w._accel_max, w._decel_max)  # noqa: SLF001
            assert ws.actions[i, 0] == pytest.approx(float(want), abs=1e-6)
            dl = wn.observation.raw["lane"][j] - ws.observation.raw["lane"][i]
            assert ws.actions[i, 1] in (-1.0, 0.0, 1.0)
            if ws.actions[i, 1] != 0:
                assert np.sign(dl) == ws.actions[i, 1]
            checked += 1
        assert not ws.done[[v in row for v in ws.observation.ids]].any()
    assert checked > 200
    # the observation means what it means for controlled vehicles: speed feature = speed
    ob = seen[-1].watched.observation
    np.testing.assert_allclose(ob.obs[:, 0] * spaces.V_REF, ob.raw["speed"], rtol=1e-5, atol=1e-4)


def test_opt_in_parameter_and_external_vehicles(model: Path) -> None:
    from charsim.sim.world import OBSERVE_PARAM, OPT_IN_EVERY

    cfg = default_cfg(**{"sim.steps": 200, "sim.seed": 6, "inference.enabled": True,
                         "inference.model": str(model), "observer.targets": "controlled"})
    session = build_session(cfg)
    with session:
        w = session.world
        it = session.steps()
        bgs: list[str] = []
        while not bgs:
            next(it)
            bgs = [v for v in w.api.vehicle.getIDList() if v.startswith("bg_")]
        bg = bgs[0]
        w.api.vehicle.setParameter(bg, OBSERVE_PARAM, "1")
        w.api.vehicle.add("ext_0", next(iter(w.routes)), typeID="background", depart="now")
        w.api.vehicle.setParameter("ext_0", OBSERVE_PARAM, "1")
        for _ in range(OPT_IN_EVERY + 40):
            next(it)
        live = session.hooks["inference"]
        assert w.records["ext_0"].kind == "external"
        kinds = live.final_frame().set_index("vehicle_id").kind
        assert kinds[bg] == "background" and kinds["ext_0"] == "external"
        assert set(kinds[kinds != "controlled"].index) == {bg, "ext_0"}
        assert w.kind_of("ext_0") == "external"
    assert session.vehicles_frame().set_index("vehicle_id").kind["ext_0"] == "external"


def test_observer_targets_is_validated() -> None:
    from charsim.errors import ConfigError

    with pytest.raises((ConfigError, ValueError), match="targets"):
        default_cfg(**{"observer.targets": "everyone"})
