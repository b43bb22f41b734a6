"""Universal policy: slot VecEnv, training loop, checkpoints/resume, Ctrl-C, controller, bar."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from charsim import spaces
from charsim.cli.app import app
from charsim.errors import ConfigError, ModelError
from charsim.policy.controller import PolicyController, load_policy, shipped_policy_path
from charsim.evaluation.metrics import behaviour_correlations, trajectory_metrics
from charsim.policy.train import TrainConfig, default_training_scenario, train_policy
from charsim.policy.vecenv import SlotReplayBuffer, SlotVecEnv
from charsim.session import Session
from tests.conftest import make_cfg
from tests.procs import default_signals

TINY_SAC = {"learning_starts": 64, "buffer_size": 4000, "batch_size": 32, "net_arch": [32, 32],
            "gradient_steps": 1}


def tiny(steps: int = 400, **kw) -> TrainConfig:  # noqa: ANN003
    sc = default_training_scenario().model_copy(
        update={"sim": default_training_scenario().sim.model_copy(update={"steps": 600})})
    return TrainConfig(scenario=sc, steps=steps, slots=4, densities=[500.0], checkpoint_every=200,
                       sac=TINY_SAC, **kw)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("train") / "run"
    summary = train_policy(tiny(), out)
    assert summary["steps"] == 400 and not summary["interrupted"]
    return out


def test_slot_vecenv_reports_only_real_transitions() -> None:
    cfg = default_training_scenario()
    env = SlotVecEnv(cfg, slots=6, densities=[600.0], seed=3)
    try:
        obs = env.reset()
        assert obs.shape == (6, spaces.OBS_DIM + 6)
        buf = SlotReplayBuffer(10_000, env.observation_space, env.action_space, n_envs=6)
        stored = 0
        done_seen = 0
        rng = np.random.default_rng(0)
        for _ in range(300):
            a = rng.uniform(-1, 1, size=(6, 2)).astype(np.float32)
            nxt, rew, dones, infos = env.step(a)
            assert env.observation_space.contains(nxt[0])
            for i, info in enumerate(infos):
                if info.get("idle"):
                    assert rew[i] == 0.0 and not dones[i]
                if dones[i]:
                    done_seen += 1
                    assert "terminal_observation" in info and "episode" in info
            before = buf.size()
            buf.add(obs, nxt, a, rew, dones, infos)
            added = buf.size() - before
            assert added == sum(not i.get("idle") for i in infos)
            stored += added
            obs = nxt
        assert stored > 300 and done_seen > 0
        assert buf.n_envs == 1
        # idle slots are zero observations
        idle_rows = [i for i, v in enumerate(env._slot) if v is None]  # noqa: SLF001
        assert all(not obs[i].any() for i in idle_rows)
    finally:
        env.close()


def test_training_writes_run_directory(trained: Path) -> None:
    assert (trained / "policy.zip").is_file()
    assert (trained / "checkpoints" / "latest.zip").is_file()
    assert (trained / "checkpoints" / "replay_buffer.pkl").is_file()
    tb = list((trained / "tb").rglob("events.out.tfevents*"))
    assert tb, "TensorBoard events written"
    cfg = yaml.safe_load((trained / "train.yaml").read_text())
    assert cfg["steps"] == 400 and cfg["slots"] == 4
    summary = json.loads((trained / "training.json").read_text())
    assert summary["steps"] == 400 and summary["wall_time_s"] > 0


def test_resume_continues_from_checkpoint(trained: Path, tmp_path: Path) -> None:
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    before = {p.name for p in (run / "checkpoints").glob("step_*.zip")}
    summary = train_policy(None, run, resume=True, steps=600)
    assert summary["steps"] == 600
    assert int((run / "checkpoints" / "steps.txt").read_text()) == 600
    # every 200 transitions, counted from the run's start: one new snapshot (not one a step
    # from 400 on, as when the count started again at the resume)
    made = sorted({p.name for p in (run / "checkpoints").glob("step_*.zip")} - before)
    assert made == ["step_00000600.zip"], made
    with pytest.raises(ConfigError, match="already has 600"):
        train_policy(None, run, resume=True, steps=500)


def test_resume_without_checkpoint_is_a_model_error(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="no checkpoint"):
        train_policy(None, tmp_path, resume=True)


def test_policy_controller_acts_within_bounds_and_deterministically(trained: Path) -> None:
    ctrl = PolicyController(trained / "policy.zip")
    cfg = make_cfg(sim={"steps": 300, "seed": 2}, demand={"density": 600, "controlled_share": 0.5},
                   control={"decision_interval": 0.5})
    with Session(cfg, controller=ctrl) as s:
        acts = []
        for st in s.steps():
            if len(st.observation):
                a1 = ctrl.act(st.observation)
                np.testing.assert_array_equal(a1, ctrl.act(st.observation))
                acts.append(a1)
    a = np.concatenate(acts)
    assert a.shape[1] == 2 and np.all(np.abs(a) <= 1.0)


def test_session_uses_policy_by_name_with_model_path(trained: Path) -> None:
    cfg = make_cfg(sim={"steps": 200}, demand={"density": 600, "controlled_share": 0.5},
                   control={"controller": "policy", "model": str(trained / "policy.zip")})
    with Session(cfg) as s:
        summary = s.run()
    assert summary["controller"] == "policy" and summary["inserted_controlled"] > 0


def test_bad_models_are_rejected(tmp_path: Path, trained: Path) -> None:
    with pytest.raises(ModelError, match="does not exist"):
        load_policy(tmp_path / "nope.zip")
    junk = tmp_path / "junk.zip"
    junk.write_text("not a model")
    with pytest.raises(ModelError, match="cannot be loaded"):
        load_policy(junk)
    # a model trained for another observation size
    from stable_baselines3 import SAC

    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    other = tmp_path / "pendulum.zip"
    SAC("MlpPolicy", env, buffer_size=100, policy_kwargs={"net_arch": [8]}).save(other)
    with pytest.raises(ModelError, match="trained for observations of shape"):
        load_policy(other)


def test_shipped_policy_matches_env_spaces() -> None:
    path = shipped_policy_path()
    if not path.is_file():
        pytest.skip("no shipped policy in this tree yet")
    from charsim.envs import RoundaboutEnv

    model = load_policy(path)
    env = RoundaboutEnv(default_training_scenario(), max_episode_steps=5)
    try:
        assert model.observation_space.shape == env.observation_space.shape
        np.testing.assert_allclose(model.observation_space.low, env.observation_space.low)
        np.testing.assert_allclose(model.observation_space.high, env.observation_space.high)
        assert model.action_space.shape == env.action_space.shape
    finally:
        env.close()


@pytest.mark.slow
def test_ctrl_c_saves_a_checkpoint_and_resume_finishes(tmp_path: Path) -> None:
    cfgfile = tmp_path / "train.yaml"
    tc = tiny(steps=100_000)
    cfgfile.write_text(yaml.safe_dump(tc.model_dump(mode="json")))
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # default dispositions: under 'make test &' (a background job of a non-interactive
    # shell) the child would inherit SIG_IGN for SIGINT (charsim installs its own handler
    # too, see tests/test_faults.py, but the test must not depend on how it was started)
    proc = subprocess.Popen([sys.executable, "-m", "charsim", "train", "policy", "--config", str(cfgfile),
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                            preexec_fn=default_signals)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "checkpoints" / "latest.zip").is_file():
        time.sleep(0.5)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    try:
        output, _ = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:  # show what it was doing instead of a bare timeout
        proc.kill()
        output, _ = proc.communicate()
        pytest.fail("train policy did not stop within 120 s of SIGINT (checkpoint seen: "
                    f"{(out / 'checkpoints' / 'latest.zip').is_file()}):\n{output.decode()[-2000:]}")
    assert proc.returncode == 130, output.decode()[-2000:]
    assert b"checkpoint saved" in output
    summary = json.loads((out / "training.json").read_text())
    assert summary["interrupted"] is True and 0 < summary["steps"] < 100_000
    assert not (out / "policy.zip").exists()
    res = CliRunner().invoke(app, ["train", "policy", "--resume", str(out), "--steps", str(summary["steps"] + 200)])
    assert res.exit_code == 0, res.output
    assert (out / "policy.zip").is_file()
    assert json.loads((out / "training.json").read_text())["steps"] == summary["steps"] + 200


class _SignalledMidSave:
    """A model whose save gets ``signum`` half-way through writing (as Ctrl-C can land while
    torch writes a checkpoint, whose zip writer then raised RuntimeError, not the interrupt)."""

    num_timesteps = 1234

    def __init__(self, signum: int) -> None:
        self.signum = signum

    def save(self, path: Path, exclude: list[str] | None = None) -> None:
        with open(path, "wb") as fh:
            fh.write(b"first half;")
            os.kill(os.getpid(), self.signum)
            time.sleep(0.05)  # the signal is delivered here, if it is not held
            fh.write(b"second half")

    def save_replay_buffer(self, path: Path) -> None:
        Path(path).write_bytes(b"buffer")


def test_ctrl_c_during_a_checkpoint_arrives_after_it_is_written(tmp_path: Path) -> None:
    from charsim.policy.train import save_checkpoint

    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(_SignalledMidSave(signal.SIGINT), tmp_path)
    ck = tmp_path / "checkpoints"
    assert (ck / "latest.zip").read_bytes() == b"first half;second half"
    assert (ck / "step_00001234.zip").read_bytes() == b"first half;second half"
    assert (ck / "steps.txt").read_text() == "1234\n"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


def test_sigterm_during_a_checkpoint_reaches_the_handler_after_it(tmp_path: Path) -> None:
    from charsim.policy.train import save_checkpoint

    latest = tmp_path / "checkpoints" / "latest.zip"
    seen: list[tuple[int, bool]] = []  # the signal, and whether the checkpoint was there
    old = signal.signal(signal.SIGTERM,
                        lambda signum, _frame: seen.append((signum, latest.exists())))
    try:
        save_checkpoint(_SignalledMidSave(signal.SIGTERM), tmp_path)
        assert seen == [(signal.SIGTERM, True)]  # once, after the write
        assert latest.read_bytes() == b"first half;second half"
    finally:
        signal.signal(signal.SIGTERM, old)


def test_cli_train_and_eval_policy(tmp_path: Path, trained: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["train", "policy", "--steps", "0", "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "steps" in res.output
    report = tmp_path / "rep.json"
    res = runner.invoke(app, ["eval", "policy", "--model", str(trained / "policy.zip"), "--seeds", "5",
                              "--steps", "600", "--min-steps", "20", "--density", "700", "--out", str(report)])
    assert res.exit_code == 0, res.output
    rep = json.loads(report.read_text())
    for key in ("rho_c1_speed", "rho_c2_time_gap", "rho_c3_accel_std", "universality_mean_gain",
                "success_rate_controlled", "collision_rate_background", "bar", "bar_met"):
        assert key in rep
    assert rep["trajectories"] > 0 and rep["universality_pairs"] > 0
    res = runner.invoke(app, ["eval", "policy", "--model", str(tmp_path / "missing.zip")])
    assert res.exit_code == 2 and "does not exist" in res.output


def test_trajectory_metrics_and_correlations_on_known_data() -> None:
    rng = np.random.default_rng(0)
    rows = []
    for k in range(60):
        c = rng.uniform(0, 1, 3)
        for t in range(50):
            rows.append({"vehicle_id": f"rl_{k}", "step": t, "c_mu_1": c[0], "c_mu_2": c[1], "c_mu_3": c[2],
                         "c_sigma_1": 0.1, "c_sigma_2": 0.1, "c_sigma_3": 0.1,
                         "speed": 5 + 8 * c[0] + rng.normal(0, 0.1), "gap_leader": 30.0,
                         "time_gap_leader": 1 + 3 * c[1] + rng.normal(0, 0.1),
                         "accel": rng.normal(0, 2.0 - 1.5 * c[2])})
    traj = trajectory_metrics(pd.DataFrame(rows), min_steps=40)
    assert len(traj) == 60
    r = behaviour_correlations(traj)
    assert r["rho_c1_speed"] > 0.95 and r["rho_c2_time_gap"] > 0.95 and r["rho_c3_accel_std"] < -0.8
    assert r["rho_c2_time_gap_all"] == pytest.approx(r["rho_c2_time_gap"])  # nobody stopped
    assert trajectory_metrics(pd.DataFrame(rows), min_steps=51).empty


def test_time_gap_counts_moving_steps_only() -> None:
    """A queue (v < 1 m/s: gap / 0.1 m/s = 30-50 s) does not swamp the car-following gap."""
    rng = np.random.default_rng(1)
    rows = []
    for k in range(40):
        c = rng.uniform(0, 1, 3)
        queued = int(rng.integers(0, 30))  # steps waiting at the entry: traffic, not character
        for t in range(60):
            stopped = t < queued
            v = 0.1 if stopped else 8.0
            tg = rng.uniform(30, 50) if stopped else 1 + 3 * c[1]
            rows.append({"vehicle_id": f"rl_{k}", "step": t, "c_mu_1": c[0], "c_mu_2": c[1], "c_mu_3": c[2],
                         "c_sigma_1": 0.0, "c_sigma_2": 0.0, "c_sigma_3": 0.0, "speed": v,
                         "gap_leader": tg * max(v, 0.1), "time_gap_leader": tg, "accel": rng.normal()})
    traj = trajectory_metrics(pd.DataFrame(rows))
    moving = traj.set_index("vehicle_id").mean_time_gap
    want = pd.Series({f"rl_{k}": 1 + 3 * float(traj.c_mu_2[k]) for k in range(40)})
    assert np.allclose(moving.loc[want.index], want)
    r = behaviour_correlations(traj)
    assert r["rho_c2_time_gap"] == pytest.approx(1.0)
    assert r["rho_c2_time_gap_all"] < 0.6  # the all-steps mean mostly measures the queueing time


def test_shipped_default_scenario_is_the_policy_training_scenario() -> None:
    """`charsim run` deploys the policy in the scenario it was trained for (no drift)."""
    from importlib import resources

    from charsim.config import example_scenarios, load_config
    from charsim.policy.train import load_train_config

    train = load_train_config(Path(str(resources.files("charsim.models") / "policy.train.yaml")))
    default = load_config(example_scenarios()["default"])
    assert default.control.controller == "policy"
    for section in ("control", "reward", "character"):
        assert getattr(default, section) == getattr(train.scenario, section), section
    assert default.sim.step_length == train.scenario.sim.step_length


def test_model_card_is_built_from_recorded_files(tmp_path: Path, trained: Path) -> None:
    import shutil

    from charsim.policy.card import build_card, card_markdown, ship

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    with pytest.raises(ModelError, match="eval.json"):
        build_card(run, "cmd")
    ev = {"trajectories": 210, "min_steps": 200, "rho_c1_speed": 0.61, "rho_c2_time_gap": 0.35,
          "rho_c3_accel_std": -0.31, "universality_pairs": 150, "universality_mean_gain": 0.4,
          "universality_ci95": [0.1, 0.7], "success_rate_controlled": 0.99,
          "collision_rate_controlled": 0.01, "collision_rate_background": 0.02, "seeds": [1001],
          "density": 400.0, "bar": {"rho_c1_speed>=0.5": True, "rho_c2_time_gap>=0.3": True,
                                    "rho_c3_accel_std<=-0.3": True, "universal_ci_above_0": True,
                                    "success>=0.95": True, "trajectories>=200": True, "pairs>=100": True},
          "bar_met": True, "model": str(run / "other.zip")}
    (run / "eval.json").write_text(json.dumps(ev))
    with pytest.raises(ModelError, match="not the shipped"):  # measured another file
        build_card(run, "cmd")
    ev["model"] = str(run / "policy.zip")
    (run / "eval.json").write_text(json.dumps(ev))
    card = build_card(run, "charsim train policy ...")
    summary = json.loads((run / "training.json").read_text())
    assert card["transitions"] == summary["steps"] == 400
    assert card["held_out"] == ev and card["seed"] == 0
    md = card_markdown(card)
    assert "0.610" in md and "Bar met: yes" in md and "charsim train policy ..." in md
    # eval.json writes a measure it could not take as null (strict JSON): the card says n/a
    nulls = {**card, "held_out": {**ev, "rho_c2_time_gap": None, "universality_ci95": [None, None]}}
    md = card_markdown(nulls)
    assert "while moving) | n/a |" in md and "[95% CI n/a, n/a]" in md
    dest = tmp_path / "models"
    dest.mkdir()
    ship(run, dest, "cmd")
    assert (dest / "policy.zip").read_bytes() == (run / "policy.zip").read_bytes()
    assert json.loads((dest / "policy.card.json").read_text())["held_out"]["rho_c1_speed"] == 0.61
    # measured again later: beside the card's figures, never instead of them
    from charsim.policy.card import remeasure

    again = {**ev, "rho_c1_speed": 0.655, "model": str(dest / "policy.zip")}
    (tmp_path / "again.json").write_text(json.dumps(again))
    remeasure(tmp_path / "again.json", dest, "charsim eval policy --model X")
    card2 = json.loads((dest / "policy.card.json").read_text())
    assert card2["held_out"]["rho_c1_speed"] == 0.61
    assert card2["remeasured"]["held_out"]["rho_c1_speed"] == 0.655
    md = (dest / "policy.card.md").read_text()
    assert "## Held-out evaluation, measured again" in md
    assert "| rho c1 speed | 0.610 | 0.655 |" in md and "charsim eval policy --model X" in md
    for bad, needle in (({"model": str(run / "policy.zip")}, "not the shipped"),
                        ({"seeds": [1002]}, "seeds=")):
        (tmp_path / "bad.json").write_text(json.dumps({**again, **bad}))
        with pytest.raises(ModelError, match=needle):
            remeasure(tmp_path / "bad.json", dest, "cmd")


def test_eval_uses_the_models_own_training_scenario(trained: Path, tmp_path: Path) -> None:
    """A run's policy (or one of its checkpoints) is scored with the reward it was trained for."""
    import shutil

    from charsim.policy.train import training_scenario_of

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    data = yaml.safe_load((run / "train.yaml").read_text())
    data["scenario"]["reward"]["components"] = ["speed_linear", "safety_headway", "comfort_accel"]
    (run / "train.yaml").write_text(yaml.safe_dump(data))
    ck = sorted((run / "checkpoints").glob("step_*.zip"))[0]
    for model in (run / "policy.zip", ck):
        assert training_scenario_of(model).reward.components[1] == "safety_headway"
    assert training_scenario_of(None) == default_training_scenario()
    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copy(run / "policy.zip", lone / "policy.zip")
    assert training_scenario_of(lone / "policy.zip") == default_training_scenario()


@pytest.mark.slow
def test_checkpoint_selection_measures_every_snapshot_and_ships_the_best(trained: Path, tmp_path: Path) -> None:
    import shutil

    from charsim.policy.card import build_card, shipped_file
    from charsim.evaluation.checkpoints import candidates, score, select_checkpoint

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    cands = candidates(run)
    assert [n for n, _ in cands] == [200, 400] and cands[-1][1] == run / "policy.zip"
    res = select_checkpoint(run, [5], density=700.0, steps=600, min_steps=20, workers=2)
    rows = {r["transitions"]: r for r in res["candidates"]}
    assert set(rows) == {200, 400}
    for r in rows.values():
        assert r["score"] == pytest.approx(score(r))
        assert -1.0 <= r["rho_c1_speed"] <= 1.0 and r["trajectories"] > 0
    pool = [r for r in rows.values() if r["eligible"]] or list(rows.values())
    assert res["chosen"] == max(pool, key=lambda r: (r["score"], r["transitions"]))["transitions"]
    chosen = rows[res["chosen"]]["path"]
    assert (run / "policy_selected.zip").read_bytes() == Path(chosen).read_bytes()
    assert json.loads((run / "selection.json").read_text())["chosen"] == res["chosen"]
    assert all(r["finalist"] and r["universality_ci95"] is not None for r in rows.values())
    # workers=1 measures the same numbers (each simulation is seeded)
    res1 = select_checkpoint(run, [5], density=700.0, steps=600, min_steps=20, workers=1)
    assert [r["rho_c1_speed"] for r in res1["candidates"]] == [r["rho_c1_speed"] for r in res["candidates"]]
    # one finalist: only the best by behaviour gets the (costlier) universality test
    res2 = select_checkpoint(run, [5], density=700.0, steps=600, min_steps=20, finalists=1)
    fin = [r for r in res2["candidates"] if r["finalist"]]
    assert len(fin) == 1 and fin[0]["transitions"] == max(rows.values(), key=lambda r: (r["score"], r["transitions"]))["transitions"]
    assert res2["chosen"] == fin[0]["transitions"]
    other = [r for r in res2["candidates"] if not r["finalist"]][0]
    assert other["universality_ci95"] is None and not other["eligible"]
    assert other["rho_c1_speed"] == rows[other["transitions"]]["rho_c1_speed"]
    # skip the early snapshots
    res3 = select_checkpoint(run, [5], density=700.0, steps=600, min_steps=20, min_transitions=300)
    assert [r["transitions"] for r in res3["candidates"]] == [400] and res3["chosen"] == 400
    with pytest.raises(ModelError, match=">= 1000 transitions"):
        select_checkpoint(run, [5], density=700.0, steps=600, min_steps=20, min_transitions=1000)
    res = select_checkpoint(run, [5], density=700.0, steps=600, min_steps=20, workers=2)  # back to the full one
    # the card ships the selected file and says so
    assert shipped_file(run) == run / "policy_selected.zip"
    runner = CliRunner()
    out = runner.invoke(app, ["eval", "policy", "--model", str(run / "policy_selected.zip"), "--seeds", "5",
                              "--steps", "600", "--min-steps", "20", "--out", str(run / "eval.json")])
    assert out.exit_code == 0, out.output
    card = build_card(run, "cmd")
    assert card["selection"]["chosen"] == res["chosen"]
    assert card["total_time_min"] >= card["wall_time_min"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ModelError, match="no policy checkpoints"):
        candidates(empty)


def test_cli_checkpoints_bad_input(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["eval", "checkpoints", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "does not exist" in res.output
    res = runner.invoke(app, ["eval", "checkpoints", str(tmp_path), "--seeds", "a,b"])
    assert res.exit_code == 2 and "comma list of integers" in res.output
    res = runner.invoke(app, ["eval", "checkpoints", str(tmp_path)])
    assert res.exit_code == 2 and "no policy checkpoints" in res.output
    assert not (tmp_path / "selection.json").exists()
    res = runner.invoke(app, ["eval", "checkpoints", str(tmp_path), "--finalists", "0"])
    assert res.exit_code == 2 and "--finalists 0" in res.output
    res = runner.invoke(app, ["eval", "checkpoints", str(tmp_path), "--min-transitions", "-5"])
    assert res.exit_code == 2 and "--min-transitions -5" in res.output


def test_the_direct_actor_path_acts_as_sb3_predict() -> None:
    """PolicyController computes SAC's deterministic action without predict(): the same
    actions, bit for bit, on recorded observations of the shipped policy's own run."""
    import torch

    path = shipped_policy_path()
    if not path.is_file():
        pytest.skip("no shipped policy in this tree yet")
    ctrl = PolicyController(path)
    assert ctrl._direct  # noqa: SLF001 - the shipped SAC takes the direct path
    cfg = make_cfg(sim={"steps": 200, "seed": 5}, demand={"density": 900, "controlled_share": 0.6})
    rows = []
    with Session(cfg, controller=ctrl) as s:
        for st in s.steps():
            if len(st.observation):
                rows.append(ctrl.inputs(st.observation))
    x = np.concatenate(rows)
    assert len(x) > 1000
    got = ctrl.act_rows(x)
    with torch.no_grad():
        want, _ = ctrl.model.predict(x, deterministic=True)
    np.testing.assert_array_equal(got, want)
    for i in (0, 7, len(x) - 1):  # one row at a time too (BLAS rounds M = 1 its own way)
        with torch.no_grad():
            one, _ = ctrl.model.predict(x[i:i + 1], deterministic=True)
        np.testing.assert_array_equal(ctrl.act_rows(x[i:i + 1]), one)
    assert np.abs(got).max() <= 1.0 and got.std(axis=0).min() > 0.05
