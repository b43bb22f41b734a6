"""``charsim eval densities``: sweep specs, cells, resuming, backends, files and columns.

The sweeps are tiny (3 cells of 30 s simulated time). The IIN is an *untrained* net saved
the way ``charsim train iin`` saves one: the sweep machinery needs a valid model file, not
a good one, and training one would triple this file's run time on 2 cores. One
uninterrupted CLI sweep (module fixture) is the reference the interrupted+resumed run and
the Ray run must reproduce number for number.
"""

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
import torch
from typer.testing import CliRunner

from charsim.cli.app import app
from charsim.errors import ConfigError
from charsim.evaluation import sweep as dens
from charsim.iin.model import IINNet, IINSpec, save_iin

runner = CliRunner()
DENSITIES = (300, 600, 900)
STEPS = 300


@pytest.fixture(scope="module")
def iin(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("iin") / "m"
    save_iin(IINNet(IINSpec(hidden=16)), out)
    return out


def sweep_args(iin: Path, densities: tuple[int, ...] = DENSITIES) -> list[str]:
    return ["eval", "densities", "--densities", ",".join(map(str, densities)), "--seeds", "2",
            "--noise", "0.05", "--steps", str(STEPS), "--warmup", "5", "--iin", str(iin), "-q"]


@pytest.fixture(scope="module")
def full(iin: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sweep") / "full"
    res = runner.invoke(app, [*sweep_args(iin), "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out


def tables(out: Path) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    r = pd.read_parquet(out / "results.parquet").drop(columns=list(dens.WALL_COLUMNS))
    return r, pd.read_parquet(out / "quantiles.parquet"), pd.read_parquet(out / "vehicles.parquet")


# ---------------------------------------------------------------------------- spec & cells


def test_cells_are_the_product_with_stable_ids_in_fixed_order(tmp_path: Path) -> None:
    net = tmp_path / "my.net.xml"
    spec = dens.build_sweep({"densities": [200, 400.5], "noises": [0, 0.1], "seeds": [3],
                             "nets": [None, str(net)], "steps": 20})
    cells = dens.make_cells(spec)
    assert len(cells) == 2 * 2 * 1 * 2
    assert [c.id for c in cells[:4]] == ["d200_n0_s3_default", "d400.5_n0_s3_default",
                                         "d200_n0.1_s3_default", "d400.5_n0.1_s3_default"]
    label = dens.net_label(str(net.resolve()))
    assert label.startswith("my-") and cells[-1].id == f"d400.5_n0.1_s3_{label}"
    assert [c.id for c in dens.make_cells(spec)] == [c.id for c in cells]  # stable
    c = cells[-1]
    assert c.config["net"] == str(net.resolve())
    assert c.config["demand"]["density"] == 400.5 and c.config["observer"]["noise"] == 0.1
    assert c.config["sim"]["seed"] == 3 and c.config["sim"]["steps"] == 20
    assert c.config["control"]["controller"] == "policy" and c.config["inference"]["enabled"]


@pytest.mark.parametrize("data, named", [
    ({"densities": [300, -5]}, "-5"),
    ({"densities": []}, "densities is empty"),
    ({"densities": [300, 300]}, "300.0 twice"),
    ({"noises": [float("nan")]}, "noise nan"),
    ({"seeds": [True]}, "seeds.0=True"),
    ({"steps": "100"}, "steps='100'"),
    ({"densitys": [1]}, "unknown key 'densitys'"),
    ({"quantiles": 0}, "quantiles=0"),
])
def test_bad_spec_values_name_the_value(data: dict, named: str) -> None:
    with pytest.raises(ConfigError, match=None) as exc:
        dens.build_sweep(data, source="s.yaml")
    assert named in str(exc.value) and str(exc.value).startswith("s.yaml")


def test_library_module_does_not_import_libsumo() -> None:
    code = "import sys, charsim.evaluation.sweep; print('libsumo' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.stdout.strip() == "False", proc.stderr


def test_sweep_lock_is_exclusive_and_removed_when_the_sweep_ends(tmp_path: Path) -> None:
    from charsim.evaluation.sweep.store import LOCK_FILE, locked

    with locked(tmp_path):
        assert (tmp_path / LOCK_FILE).is_file()
        with pytest.raises(ConfigError, match="another sweep is running"):
            with locked(tmp_path):
                pass
        assert (tmp_path / LOCK_FILE).is_file()  # the refused one leaves the holder's lock
    assert not (tmp_path / LOCK_FILE).exists()
    with pytest.raises(RuntimeError, match="cell failed"):
        with locked(tmp_path):
            raise RuntimeError("cell failed")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- the CLI sweep


def test_finished_sweep_leaves_no_lock_file(full: Path) -> None:
    assert (full / "results.parquet").is_file()
    assert not (full / ".sweep.lock").exists()


def test_cli_sweep_writes_files_columns_and_consistent_numbers(full: Path) -> None:
    names = {p.name for p in full.iterdir() if not p.name.startswith(".")}
    assert names == {"sweep.json", "cells", "results.parquet", "results.csv", "quantiles.parquet",
                     "quantiles.csv", "vehicles.parquet", "SUMMARY.md", "accuracy_vs_density.png",
                     "traffic_vs_density.png"}
    record = json.loads((full / "sweep.json").read_text())
    ids = record["cells"]
    assert ids == [f"d{d}_n0.05_s2_default" for d in DENSITIES]
    assert sorted(p.name for p in (full / "cells").iterdir()) == sorted(f"{i}.json" for i in ids)
    for png in ("accuracy_vs_density.png", "traffic_vs_density.png"):
        assert (full / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (full / "SUMMARY.md").read_text()
    assert "](accuracy_vs_density.png)" in md and "## Behaviour per character quantile" in md

    res = pd.read_parquet(full / "results.parquet")
    assert list(res.columns) == list(dens.RESULT_COLUMNS)
    assert list(res.cell_id) == ids and list(res.density) == [float(d) for d in DENSITIES]
    assert (res.steps == STEPS).all() and (res.sim_time_s == STEPS * 0.1).all()
    assert (res.warmup_s == 5.0).all() and (res.noise == 0.05).all()
    csv = pd.read_csv(full / "results.csv")
    assert list(csv.columns) == list(res.columns)
    np.testing.assert_allclose(csv.accuracy_mean, res.accuracy_mean)
    # more demand, more vehicles; measures in their ranges
    assert res.inserted.iloc[-1] > res.inserted.iloc[0]
    assert (res.vehicles_scored > 0).all()
    assert res.accuracy_mean.between(0, 1).all() and res.prior_accuracy_mean.between(0, 1).all()
    np.testing.assert_allclose(res.mse, 1 - res.accuracy_mean)
    np.testing.assert_allclose(res.prior_mse, 1 - res.prior_accuracy_mean)
    np.testing.assert_allclose(res.mse_ratio, res.mse / res.prior_mse)
    assert res.mean_speed_mps.between(0, 20).all() and (res.throughput_veh_h >= 0).all()
    assert (res.mean_time_gap_s > 0).all()

    veh = pd.read_parquet(full / "vehicles.parquet")
    assert {"cell_id", "vehicle_id", "steps", "accuracy", "prior_accuracy", "c_mu_1", "c_mu_hat_1",
            "mean_speed", "mean_time_gap", "accel_std"} <= set(veh.columns)
    assert (veh.steps >= 50).all()  # only vehicles observed >= min_steps are scored
    paper = 1 - sum((veh[f"c_mu_{j}"] - veh[f"c_mu_hat_{j}"]) ** 2 for j in (1, 2, 3)) / 3
    np.testing.assert_allclose(veh.accuracy, paper)
    by_cell = veh.groupby("cell_id", sort=False)
    np.testing.assert_allclose(by_cell.accuracy.mean().reindex(ids), res.accuracy_mean)
    assert by_cell.size().reindex(ids).tolist() == res.vehicles_scored.tolist()

    q = pd.read_parquet(full / "quantiles.parquet")
    assert list(q.columns) == list(dens.QUANTILE_COLUMNS)
    assert len(q) == len(ids) * 3 * 4
    assert sorted(q.c_low.unique()) == [0.0, 0.25, 0.5, 0.75]
    per = q.groupby(["cell_id", "component"]).vehicles.sum().unstack()
    assert (per.reindex(ids).to_numpy() == res.vehicles_scored.to_numpy()[:, None]).all()
    # a bin's mean speed is the mean over its vehicles' mean speeds
    one = q[(q.cell_id == ids[-1]) & (q.component == 1) & (q.vehicles > 0)].iloc[0]
    v = veh[(veh.cell_id == ids[-1]) & veh.c_mu_1.between(one.c_low, one.c_high, inclusive="left")]
    assert len(v) == one.vehicles
    assert one.mean_speed_mps == pytest.approx(v.mean_speed.mean())


@pytest.mark.slow
def test_interrupted_sweep_resumes_and_equals_an_uninterrupted_one(full: Path, iin: Path,
                                                                  tmp_path: Path) -> None:
    out = tmp_path / "killed"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "charsim", *sweep_args(iin), "--out", str(out)],
                            cwd=tmp_path, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    try:
        while not dens.finished_cells(out):
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, "no cell finished in time"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and anything it started
        proc.wait()
    done = dens.finished_cells(out)
    assert 1 <= len(done) < len(DENSITIES), "the kill came too late to interrupt the sweep"
    stamps = {c: (out / "cells" / f"{c}.json").stat().st_mtime_ns for c in done}
    assert not (out / "results.parquet").exists()  # combined only at the end

    res = runner.invoke(app, [*sweep_args(iin), "--out", str(out)])
    assert res.exit_code == 0, res.output
    said = " ".join(res.output.split())
    assert f"ran {len(DENSITIES) - len(done)} cells, skipped {len(done)}" in said
    assert {c: (out / "cells" / f"{c}.json").stat().st_mtime_ns for c in done} == stamps
    assert not [p for p in (out / "cells").iterdir() if p.name.startswith(".")]
    for a, b in zip(tables(out), tables(full)):
        pd.testing.assert_frame_equal(a, b)
    # a third run finds everything done and simulates nothing
    res = runner.invoke(app, [*sweep_args(iin), "--out", str(out)])
    assert "ran 0 cells, skipped 3" in " ".join(res.output.split())


@pytest.mark.slow
def test_ray_backend_runs_two_cells_on_a_local_instance(full: Path, iin: Path,
                                                        tmp_path: Path) -> None:
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized()
    out = tmp_path / "ray"
    res = runner.invoke(app, [*sweep_args(iin, (300, 900)), "--backend", "ray", "--workers", "2",
                              "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert not ray.is_initialized()  # the instance this sweep started is shut down
    got = tables(out)[0]
    want = tables(full)[0]
    want = want[want.density.isin([300.0, 900.0])].reset_index(drop=True)
    pd.testing.assert_frame_equal(got, want)


def test_other_spec_in_a_sweep_dir_is_refused_unless_overwrite(full: Path, iin: Path,
                                                              tmp_path: Path) -> None:
    stamps = {p.name: p.stat().st_mtime_ns for p in (full / "cells").iterdir()}
    res = runner.invoke(app, [*sweep_args(iin), "--noise", "0.1", "--out", str(full)])
    assert res.exit_code == 2
    assert "different sweep" in res.output and str(full) in " ".join(res.output.split())
    assert {p.name: p.stat().st_mtime_ns for p in (full / "cells").iterdir()} == stamps

    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("x")
    res = runner.invoke(app, [*sweep_args(iin, (300,)), "--out", str(other)])
    assert res.exit_code == 2 and "holds no sweep.json" in res.output

    small = tmp_path / "small"
    args = ["eval", "densities", "--densities", "300", "--seeds", "2", "--iin", str(iin), "-q",
            "--out", str(small)]
    assert runner.invoke(app, [*args, "--steps", "60"]).exit_code == 0
    res = runner.invoke(app, [*args, "--steps", "80", "--overwrite"])
    assert res.exit_code == 0, res.output
    r = pd.read_parquet(small / "results.parquet")
    assert r.steps.tolist() == [80]


def test_yaml_sweep_over_two_networks(iin: Path, tmp_path: Path) -> None:
    from charsim.network import RoundaboutSpec, build_roundabout

    small = build_roundabout(RoundaboutSpec(arms=3, ring_lanes=1, radius=25.0), tmp_path / "s.net.xml")
    spec = tmp_path / "sweep.yaml"
    spec.write_text(f"densities: [600]\nnets: [null, {small}]\nseeds: [5]\nsteps: 100\n"
                    f"iin: {iin}\nquantiles: 2\n")
    out = tmp_path / "two"
    res = runner.invoke(app, ["eval", "densities", "--sweep", str(spec), "--out", str(out), "-q"])
    assert res.exit_code == 0, res.output
    r = pd.read_parquet(out / "results.parquet")
    label = dens.net_label(str(small))
    assert r.net.tolist() == ["default", label] and label.startswith("s-")
    assert r.cell_id.tolist() == ["d600_n0_s5_default", f"d600_n0_s5_{label}"]
    assert (r.steps == 100).all()
    assert len(pd.read_parquet(out / "quantiles.parquet")) == 2 * 3 * 2
    record = json.loads((out / "sweep.json").read_text())
    assert set(record["models"]["net_sha256"]) == {"default", label}


def _yaml(tmp_path: Path, text: str) -> str:
    p = tmp_path / "sweep.yaml"
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize("make_args, named", [
    (lambda t: ["--sweep", _yaml(t, "densities: [300\n")], "not valid YAML"),
    (lambda t: ["--sweep", _yaml(t, "densities: [300]\ncolour: red\n")], "unknown key 'colour'"),
    (lambda t: ["--sweep", _yaml(t, "densities: [300, -5]\n")], "-5"),
    (lambda t: ["--sweep", _yaml(t, "- 300\n")], "mapping"),
    (lambda t: ["--sweep", str(t / "missing.yaml")], "missing.yaml"),
    (lambda t: ["--densities", "-5"], "-5"),
    (lambda t: ["--densities", "300,lots"], "300,lots"),
    (lambda t: ["--seeds", "1.5"], "--seeds"),
    (lambda t: ["--iin", str(t / "no_iin")], "no_iin"),
    (lambda t: ["--policy", str(t / "no_policy.zip")], "no_policy.zip"),
    (lambda t: ["--net", str(t / "no.net.xml")], "no.net.xml"),
    (lambda t: ["--config", "nope"], "nope"),
    (lambda t: ["--backend", "slurm"], "slurm"),
    (lambda t: ["--address", "10.0.0.1:6379"], "ray"),
    (lambda t: ["--workers", "0"], "workers=0"),
    (lambda t: ["--warmup", "40"], "warmup_s=40"),
])
def test_bad_sweep_input_is_one_line_exit_2_and_writes_nothing(make_args, named: str, iin: Path,
                                                               tmp_path: Path) -> None:
    out = tmp_path / "out"
    extra = make_args(tmp_path)
    args = ["eval", "densities", "--steps", "300", "--iin", str(iin), "--out", str(out), "-q"]
    if "--sweep" not in extra:  # options override the file's keys
        args += ["--densities", "300"]
    res = runner.invoke(app, [*args, *extra])
    assert res.exit_code == 2, res.output
    assert named in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1, res.output
    assert "Traceback" not in res.output
    assert not out.exists()
