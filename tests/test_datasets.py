"""Trajectory datasets (charsim.datasets, ``charsim data generate``).

Tiny episodes (20 s of simulated time, 600 veh/h per entry, the IDM controller) keep the
whole file fast. libsumo allows one simulation per process: ``workers=1`` runs the
episodes here one after the other; ``workers=2`` spawns two processes.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from pandas.testing import assert_frame_equal
from typer.testing import CliRunner

import charsim
from charsim import datasets, spaces
from charsim.cli.data import app
from charsim.config import ScenarioConfig, build_config, override
from charsim.datasets import episode_seed, generate, read_metadata, sidecar_path
from charsim.errors import CharsimError, ConfigError

EPISODE_S = 20.0
DENSITIES = [600.0, 300.0]
_DEFAULT_COMPONENTS = ScenarioConfig().reward.components  # the tests' scenario (build_config)

COLUMNS = (
    ["traj_id", "episode", "vehicle_id", "step", "time", "density", "mode"]
    + [f"c_mu_{j}" for j in (1, 2, 3)] + [f"c_sigma_{j}" for j in (1, 2, 3)]
    + [f"c_{j}" for j in (1, 2, 3)]
    + [f"obs_{j}" for j in range(spaces.OBS_DIM)] + [f"act_{j}" for j in range(spaces.ACTION_DIM)]
    + ["speed", "accel", "lane", "gap_leader", "time_gap_leader", "lane_change", "in_ring",
       "collision", "teleport"]
    + [f"r_{c}" for c in _DEFAULT_COMPONENTS]
    + ["reward", "outcome"]
)
runner = CliRunner()


def base_cfg() -> ScenarioConfig:
    return build_config({"control": {"controller": "idm"}, "demand": {"controlled_share": 0.5}})


def make(out: Path, seed: int = 5, episodes: int = 3, **kw: object) -> datasets.DatasetSummary:
    kw.setdefault("density", DENSITIES)
    kw.setdefault("episode_s", EPISODE_S)
    return generate(base_cfg(), episodes=episodes, seed=seed, out=out, **kw)


@pytest.fixture(scope="module")
def ds(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, datasets.DatasetSummary, list]:
    out = tmp_path_factory.mktemp("ds") / "a.parquet"
    calls: list[tuple[int, int]] = []
    summary = make(out, progress=lambda d, n: calls.append((d, n)))
    return out, summary, calls


@pytest.fixture(scope="module")
def frame(ds: tuple) -> pd.DataFrame:
    return pd.read_parquet(ds[0])


# ---------------------------------------------------------------------------- schema
def test_schema_columns_and_dtypes(frame: pd.DataFrame) -> None:
    assert list(frame.columns) == COLUMNS
    assert len(frame) > 100
    for c in ("traj_id", "episode", "step"):
        assert frame[c].dtype == np.int64, c
    for c in [f"obs_{j}" for j in range(spaces.OBS_DIM)] + ["act_0", "act_1"]:
        assert frame[c].dtype == np.float32, c
    for c in ["time", "density", "speed", "reward", "c_mu_1", "c_1", "r_safety"]:
        assert frame[c].dtype == np.float64, c
    for c in ("lane", "lane_change"):
        assert frame[c].dtype == np.int8, c
    for c in ("in_ring", "collision", "teleport"):
        assert frame[c].dtype == bool, c
    for c in ("vehicle_id", "mode", "outcome"):
        assert pd.api.types.is_string_dtype(frame[c]), c
    assert set(frame["mode"]) == {"expected"}
    assert set(frame["outcome"]) <= {"arrived", "collision", "teleport", "unfinished"}
    assert frame["time"].max() < EPISODE_S
    assert frame[[f"act_{j}" for j in range(2)]].abs().max().max() <= 1.0


def test_traj_ids_are_dense_and_one_per_vehicle_and_episode(frame: pd.DataFrame) -> None:
    per_pair = frame.groupby(["episode", "vehicle_id"]).traj_id.nunique()
    assert (per_pair == 1).all()
    pairs = frame.drop_duplicates("traj_id")[["episode", "vehicle_id"]]
    assert not pairs.duplicated().any()  # and one pair per id
    # dense, in (episode, first appearance) order
    first = frame.drop_duplicates("traj_id")
    assert first["traj_id"].tolist() == list(range(frame["traj_id"].nunique()))
    assert first["episode"].is_monotonic_increasing
    assert frame["episode"].is_monotonic_increasing
    # each trajectory is one vehicle's consecutive decision steps, constant character
    for _, g in frame.groupby("traj_id"):
        assert (np.diff(g["step"].to_numpy()) == 1).all()
        assert g[["c_mu_1", "c_mu_2", "c_mu_3", "c_sigma_1", "outcome"]].nunique().max() == 1
        # expected mode: the reward's weights are the (constant) expected character
        assert g[["c_1", "c_2", "c_3"]].nunique().max() == 1


def test_density_column_follows_the_episode(frame: pd.DataFrame, ds: tuple) -> None:
    assert sorted(frame["episode"].unique()) == [0, 1, 2]
    for k, g in frame.groupby("episode"):
        assert set(g["density"]) == {DENSITIES[k % len(DENSITIES)]}


def test_summary_progress_and_metadata(frame: pd.DataFrame, ds: tuple) -> None:
    out, summary, calls = ds
    assert calls == [(0, 3), (1, 3), (2, 3), (3, 3)]
    assert summary.trajectories == frame["traj_id"].nunique()
    assert summary.rows == len(frame)
    assert summary.mean_length == pytest.approx(len(frame) / summary.trajectories)
    assert sum(summary.outcomes.values()) == summary.trajectories
    md = read_metadata(out)
    side = json.loads(sidecar_path(out).read_text())
    assert sidecar_path(out).name == "a.parquet.json"
    for m in (md, side):
        assert m["seed"] == 5 and m["episodes"] == 3
        assert m["densities"] == DENSITIES
        assert m["mode"] == "expected" and m["controller"] == "idm"
        assert m["net"] is None
        assert m["obs_names"] == list(spaces.OBS_NAMES)
        assert m["charsim_version"] == charsim.__version__
        assert m["episode_s"] == EPISODE_S
    assert side["summary"]["trajectories"] == summary.trajectories
    assert side["summary"]["rows"] == len(frame)
    assert summary.metadata == md


def test_episode_equals_a_plain_session_run(frame: pd.DataFrame) -> None:
    """Episode 1 is exactly the session a user would run with its seed and density."""
    from charsim.session import Session

    cfg = override(base_cfg(), **{"sim.seed": episode_seed(5, 1), "sim.steps": 200,
                                  "demand.density": DENSITIES[1]})
    s = Session(cfg)
    with s:
        s.run()
        steps, vehicles = s.steps_frame(), s.vehicles_frame()
    ep = frame[frame["episode"] == 1].reset_index(drop=True)
    cols = ["vehicle_id", "step", "time", "c_mu_1", "c_2", "obs_0", "obs_8", "act_0", "reward"]
    assert_frame_equal(ep[cols], steps[cols], check_dtype=False)
    outcome = dict(zip(vehicles["vehicle_id"], vehicles["outcome"]))
    assert (ep["outcome"] == ep["vehicle_id"].map(outcome)).all()


# ---------------------------------------------------------------------------- determinism
def test_same_seed_same_dataset_and_workers_do_not_matter(frame: pd.DataFrame,
                                                          tmp_path: Path) -> None:
    make(tmp_path / "again.parquet")
    assert_frame_equal(pd.read_parquet(tmp_path / "again.parquet"), frame)
    make(tmp_path / "two.parquet", workers=2)
    assert_frame_equal(pd.read_parquet(tmp_path / "two.parquet"), frame)
    assert read_metadata(tmp_path / "two.parquet") == read_metadata(tmp_path / "again.parquet")


def test_ray_backend_makes_the_same_dataset(frame: pd.DataFrame, ds: tuple,
                                           tmp_path: Path) -> None:
    """Episodes as Ray tasks on a local 2-CPU instance (loopback): the same rows, the same
    metadata as local workers, and the instance this call started is shut down."""
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized()
    calls: list[tuple[int, int]] = []
    summary = make(tmp_path / "ray.parquet", workers=2, backend="ray",
                   progress=lambda d, n: calls.append((d, n)))
    assert not ray.is_initialized()
    assert_frame_equal(pd.read_parquet(tmp_path / "ray.parquet"), frame)
    assert read_metadata(tmp_path / "ray.parquet") == read_metadata(ds[0])
    assert summary.rows == ds[1].rows and summary.trajectories == ds[1].trajectories
    assert calls == [(k, 3) for k in range(4)]


def test_other_seed_other_dataset(frame: pd.DataFrame, tmp_path: Path) -> None:
    make(tmp_path / "b.parquet", seed=6)
    other = pd.read_parquet(tmp_path / "b.parquet")
    assert not other[["c_mu_1", "obs_0"]].head(50).equals(frame[["c_mu_1", "obs_0"]].head(50))
    assert episode_seed(5, 0) != episode_seed(6, 0) != episode_seed(5, 1)


# ---------------------------------------------------------------------------- options
def test_sampled_mode_redraws_c_within_a_trajectory(tmp_path: Path) -> None:
    out = tmp_path / "s.parquet"
    make(out, episodes=1, density=600, mode="sampled", controller="random")
    df = pd.read_parquet(out)
    assert set(df["mode"]) == {"sampled"}
    assert read_metadata(out)["controller"] == "random"
    resample_s = base_cfg().character.resample_s
    varied = 0
    for _, g in df.groupby("traj_id"):
        assert g[["c_mu_1", "c_mu_2", "c_mu_3"]].nunique().max() == 1
        if g["time"].iloc[-1] - g["time"].iloc[0] > resample_s:
            varied += g["c_1"].nunique() > 1
    assert varied >= 1


def test_min_steps_drops_short_trajectories(frame: pd.DataFrame, tmp_path: Path) -> None:
    lengths = frame.groupby("traj_id").size()
    cut = int(lengths.median()) + 1
    summary = make(tmp_path / "m.parquet", min_steps=cut)
    df = pd.read_parquet(tmp_path / "m.parquet")
    assert df.groupby("traj_id").size().min() >= cut
    assert summary.trajectories == int((lengths >= cut).sum()) == df["traj_id"].nunique()
    assert summary.dropped == int((lengths < cut).sum()) > 0
    assert df["traj_id"].max() == summary.trajectories - 1  # still dense


# ---------------------------------------------------------------------------- bad inputs
BAD = [
    ({"episodes": -3}, "episodes=-3"),
    ({"episodes": 0}, "episodes=0"),
    ({"workers": 0}, "workers=0"),
    ({"mode": "bogus"}, "mode='bogus'"),
    ({"density": -5.0}, "density=-5.0"),
    ({"density": [600, -1]}, "density=-1"),
    ({"density": []}, "density list is empty"),
    ({"episode_s": 0.0}, "episode_s=0.0"),
    ({"min_steps": 0}, "min_steps=0"),
    ({"seed": -1}, "seed=-1"),
    ({"backend": "slurm"}, "backend='slurm'"),
    ({"address": "10.0.0.1:6379"}, "only used by the ray backend"),
]


def _no_output(d: Path) -> None:
    assert [p.name for p in d.iterdir() if p.name != "plain.txt"] == []


@pytest.mark.parametrize(("kw", "named"), BAD, ids=[b[1] for b in BAD])
def test_bad_arguments_name_the_value_and_write_nothing(kw: dict, named: str,
                                                        tmp_path: Path) -> None:
    args = {"episodes": 1, "seed": 0, "density": 600.0, "episode_s": EPISODE_S, **kw}
    with pytest.raises(ConfigError, match=None) as exc:
        generate(base_cfg(), out=tmp_path / "x.parquet", **args)
    msg = str(exc.value)
    assert named in msg and "\n" not in msg
    _no_output(tmp_path)


def test_bad_output_paths(tmp_path: Path) -> None:
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    with pytest.raises(ConfigError, match="is not a directory") as exc:
        make(plain / "x.parquet", episodes=1)
    assert str(plain) in str(exc.value)
    with pytest.raises(ConfigError, match=r"must end in \.parquet"):
        make(tmp_path / "x.csv", episodes=1)
    (tmp_path / "d.parquet").mkdir()
    with pytest.raises(ConfigError, match="is a directory"):
        make(tmp_path / "d.parquet", episodes=1)
    (tmp_path / "d.parquet").rmdir()
    _no_output(tmp_path)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root ignores permissions")
def test_unwritable_output_directory(tmp_path: Path) -> None:
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(ConfigError, match="not writable"):
            make(locked / "x.parquet", episodes=1)
        assert list(locked.iterdir()) == []
    finally:
        locked.chmod(0o700)


def test_output_directory_without_write_permission(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """The same check as above, also where the tests run as root (who may write anywhere)."""
    import charsim.io

    real = os.access
    monkeypatch.setattr(charsim.io.os, "access",
                        lambda p, mode: False if Path(p) == tmp_path else real(p, mode))
    with pytest.raises(ConfigError, match=f"'{tmp_path}' is not writable"):
        make(tmp_path / "x.parquet", episodes=1)
    _no_output(tmp_path)


def test_existing_output_needs_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "x.parquet"
    out.write_text("precious")
    with pytest.raises(ConfigError, match="already exists"):
        make(out, episodes=1)
    assert out.read_text() == "precious"
    make(out, episodes=1, overwrite=True)
    assert len(pd.read_parquet(out)) > 0


def test_unknown_controller_and_net(tmp_path: Path) -> None:
    with pytest.raises(CharsimError, match="'nope'.*valid: .*idm"):
        make(tmp_path / "x.parquet", episodes=1, controller="nope")
    with pytest.raises(CharsimError, match="missing.net.xml"):
        make(tmp_path / "x.parquet", episodes=1, net=str(tmp_path / "missing.net.xml"))
    _no_output(tmp_path)


def test_error_mid_run_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = datasets._run_episode

    def flaky(ep: datasets._Episode) -> pd.DataFrame:
        if ep.index == 1:
            raise RuntimeError("SUMO died")
        return real(ep)

    monkeypatch.setattr(datasets, "_run_episode", flaky)
    with pytest.raises(RuntimeError, match="SUMO died"):
        make(tmp_path / "x.parquet", episodes=2)
    assert list(tmp_path.iterdir()) == []  # no parquet, no sidecar, no temp file


# ---------------------------------------------------------------------------- CLI
def test_cli_generate_writes_the_dataset(tmp_path: Path) -> None:
    out = tmp_path / "cli.parquet"
    res = runner.invoke(app, ["generate", "--episodes", "2", "--seed", "3", "--density",
                              "600,300", "--episode-s", "20", "--controller", "idm",
                              "--min-steps", "5", "--out", str(out)])
    assert res.exit_code == 0, res.output
    df = pd.read_parquet(out)
    from charsim.config import example_scenarios, load_config

    shipped = load_config(example_scenarios()["default"]).reward.components  # the CLI's default
    assert list(df.columns) == [c for c in COLUMNS if not c.startswith("r_")][:-2] + [
        f"r_{c}" for c in shipped] + ["reward", "outcome"]
    assert df.groupby("traj_id").size().min() >= 5
    assert set(df["density"]) == {600.0, 300.0}
    assert "trajectories" in res.output and str(df["traj_id"].nunique()) in res.output
    md = json.loads(sidecar_path(out).read_text())
    assert md["seed"] == 3 and md["min_steps"] == 5


@pytest.mark.parametrize(("args", "named"), [
    (["--episodes", "-3"], "episodes=-3"),
    (["--workers", "0"], "workers=0"),
    (["--mode", "bogus"], "mode='bogus'"),
    (["--density", "200,abc"], "'abc'"),
    (["--density", "-5"], "density=-5"),
    (["--controller", "nope"], "'nope'"),
    (["--backend", "slurm"], "'slurm'"),
    (["--address", "10.0.0.1:6379"], "ray backend"),
])
def test_cli_bad_input_exits_2_with_one_line(args: list[str], named: str, tmp_path: Path) -> None:
    out = tmp_path / "x.parquet"
    base = ["generate", "--episodes", "1", "--seed", "0", "--episode-s", "20", "--out", str(out)]
    res = runner.invoke(app, base + args)
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and named in lines[0], res.output
    assert list(tmp_path.iterdir()) == []


def test_cli_help_lists_options_with_units() -> None:
    res = runner.invoke(app, ["generate", "--help"])
    assert res.exit_code == 0
    for opt in ("--episodes", "--seed", "--density", "--net", "--mode", "--episode-s",
                "--controller", "--workers", "--config", "--min-steps", "--out"):
        assert opt in res.output
    assert "[veh/h per entry]" in res.output and "[s]" in res.output


def test_live_inference_is_off_while_generating(frame: pd.DataFrame, tmp_path: Path) -> None:
    """A scenario with the online IIN on (and a model that does not exist) still makes the
    same dataset: generating data never runs, or needs, an IIN."""
    cfg = override(base_cfg(), **{"inference.enabled": True, "inference.model": str(tmp_path / "none")})
    out = tmp_path / "b.parquet"
    generate(cfg, episodes=3, seed=5, out=out, density=DENSITIES, episode_s=EPISODE_S)
    assert_frame_equal(pd.read_parquet(out), frame)
    assert read_metadata(out)["config"]["inference"]["enabled"] is False
