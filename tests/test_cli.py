"""The ``charsim`` CLI: help and version, short runs and their files, one-line errors.

libsumo allows one simulation per process; ``charsim run`` closes its simulation before
it returns, so the runs here follow each other in this process.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from pandas.testing import assert_frame_equal
from typer.testing import Result

import charsim
from charsim import spaces
from charsim.config import ScenarioConfig, example_scenarios, load_config, override
from charsim.controllers import CONTROLLERS
from charsim.errors import CharsimError
from tests.cli_helpers import invoke, stderr_of

RUN_FILES = {"config.yaml", "steps.parquet", "vehicles.parquet", "summary.json",
             "estimates.parquet", "estimates.png", "tracks.parquet"}  # the shipped scenarios run the online IIN
STEP_COLUMNS = (
    ["step", "time", "vehicle_id"]
    + [f"c_mu_{j}" for j in (1, 2, 3)]
    + [f"c_sigma_{j}" for j in (1, 2, 3)]
    + [f"c_{j}" for j in (1, 2, 3)]
    + [f"obs_{j}" for j in range(spaces.OBS_DIM)]
    + ["act_0", "act_1", "speed", "accel", "lane", "gap_leader", "time_gap_leader", "in_ring",
       "lane_change", "collision", "teleport"]
    + [f"r_{c}" for c in load_config(example_scenarios()["default"]).reward.components]
    + ["reward"]
)
OBS_COLUMNS = [f"obs_{j}" for j in range(spaces.OBS_DIM)]
SUMMARY_KEYS = {
    "inserted", "inserted_controlled", "arrived", "arrived_controlled", "collisions",
    "collisions_controlled", "teleports", "teleports_controlled", "mean_speed_controlled_mps",
    "steps", "sim_time_s", "seed", "controller", "scenario",
}



def stdout_of(result: Result) -> str:
    try:
        return result.stdout
    except ValueError:
        return result.output


def flat(text: str) -> str:
    """Help text with its line wrapping undone."""
    return " ".join(text.split())


def run_ok(out: Path, *args: str) -> Path:
    result = invoke("run", *args, "--out", str(out), "--quiet")
    assert result.exit_code == 0, (result.output, result.exception)
    return out


def read_run(out: Path) -> tuple[pd.DataFrame, pd.DataFrame, dict, ScenarioConfig]:
    steps = pd.read_parquet(out / "steps.parquet")
    vehicles = pd.read_parquet(out / "vehicles.parquet")
    summary = json.loads((out / "summary.json").read_text())
    return steps, vehicles, summary, load_config(out / "config.yaml")


# ---------------------------------------------------------------------------- help, version


def test_root_help_lists_commands_and_options() -> None:
    result = invoke("--help")
    assert result.exit_code == 0
    out = result.output
    for word in ("run", "net", "--debug", "--version", "--help"):
        assert word in out
    assert "SUMO roundabout" in flat(out)


def test_no_args_shows_help() -> None:
    result = invoke()
    assert "Usage" in result.output and "run" in result.output


def test_run_help_lists_options_with_units() -> None:
    result = invoke("run", "--help")
    assert result.exit_code == 0
    text = flat(result.output)
    for opt in ("--config", "-c", "--net", "--density", "--total-density", "--controlled-share",
                "--steps", "--seed", "--step-length", "--backend", "--gui", "--no-gui",
                "--controller", "--out", "-o", "--quiet"):
        assert re.search(rf"(^|[\s,]){re.escape(opt)}\b", text), opt
    assert "[veh/h per entry]" in text
    assert "[veh/h]" in text
    assert "[s]" in text
    assert "[steps]" in text
    for name in ("default", "dense", "traci"):  # shipped scenarios named in --config help
        assert name in text


def test_run_help_lists_every_registered_controller() -> None:
    text = flat(invoke("run", "--help").output)
    m = re.search(r"--controller\s+\S+\s+(.*?)(?=\s-o,|\s--out)", text)
    assert m is not None
    for name in CONTROLLERS.names():
        assert name in m.group(1), name


def test_version() -> None:
    result = invoke("--version")
    assert result.exit_code == 0
    assert result.output.strip() == f"charsim {charsim.__version__}"


def test_python_m_charsim_help() -> None:
    proc = subprocess.run([sys.executable, "-m", "charsim", "--help"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "Usage" in proc.stdout and "run" in proc.stdout


def test_console_script_version() -> None:
    exe = Path(sys.executable).with_name("charsim")
    assert exe.is_file(), f"console script missing next to {sys.executable}"
    proc = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert charsim.__version__ in proc.stdout
    assert proc.stdout.strip() == f"charsim {charsim.__version__}"


WIDE_TABLE = """
from rich.table import Table
from cli.common import console
t = Table()
for k in range(11):
    t.add_column(f"column_{k}")
t.add_row(*[f"0.{k}2345" for k in range(11)])
console.print(t)
"""


@pytest.mark.parametrize("columns, cut", [(None, False), ("80", True)])
def test_tables_into_a_pipe_are_not_cut_at_80_columns(columns: str | None, cut: bool) -> None:
    """A pipe or a log has no width: the tables get 160 columns (rich assumed 80 and cut a
    wide table's cells, as in `make demo`'s log); a COLUMNS the user set is kept."""
    import os

    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    if columns:
        env["COLUMNS"] = columns
    proc = subprocess.run([sys.executable, "-c", WIDE_TABLE], capture_output=True, text=True,
                          timeout=60, env=env, cwd=Path(charsim.__file__).parents[1])
    assert proc.returncode == 0, proc.stderr
    assert ("…" in proc.stdout) is cut, proc.stdout
    assert ("0.102345" in proc.stdout) is not cut

# ---------------------------------------------------------------------------- happy runs


@pytest.fixture(scope="module")
def base_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``charsim run --steps 200 --seed 3`` (default scenario, sumo controller)."""
    return run_ok(tmp_path_factory.mktemp("base") / "run", "--steps", "200", "--seed", "3")


def test_run_writes_the_run_files(base_run: Path) -> None:
    assert {p.name for p in base_run.iterdir()} == RUN_FILES
    # staged and renamed: no temporary sibling left next to the run directory
    assert [p.name for p in base_run.parent.iterdir()] == ["run"]


def test_run_prints_a_summary(tmp_path: Path) -> None:
    result = invoke("run", "--steps", "20", "--seed", "1", "--out", str(tmp_path / "r"), "-q")
    assert result.exit_code == 0
    out = stdout_of(result)
    assert "inserted" in out and "collisions" in out and str(tmp_path / "r") in flat(out)


def test_config_yaml_is_the_resolved_config(base_run: Path) -> None:
    cfg = load_config(base_run / "config.yaml")
    assert cfg.sim.seed == 3
    assert cfg.sim.steps == 200
    expected = override(load_config(example_scenarios()["default"]),
                        **{"sim.seed": 3, "sim.steps": 200})
    assert cfg == expected
    assert load_config(base_run / "config.yaml").to_yaml() == (base_run / "config.yaml").read_text()


def test_steps_parquet_schema_and_ranges(base_run: Path) -> None:
    steps, _, _, cfg = read_run(base_run)
    assert list(steps.columns) == STEP_COLUMNS
    assert len(steps) > 0
    assert steps["step"].min() >= 0 and steps["step"].max() < 200
    assert not steps.duplicated(["step", "vehicle_id"]).any()  # one row per vehicle and step
    assert np.allclose(steps["time"], steps["step"] * cfg.sim.step_length)
    obs = steps[OBS_COLUMNS].to_numpy()
    assert np.isfinite(obs).all()
    assert obs.min() >= -2.0 and obs.max() <= 3.0
    for j in (1, 2, 3):
        assert steps[f"c_mu_{j}"].between(cfg.character.low, cfg.character.high).all()
        assert steps[f"c_sigma_{j}"].between(cfg.character.sigma_low,
                                             cfg.character.sigma_high).all()
    assert steps[["act_0", "act_1"]].abs().max().max() <= 1.0
    assert (steps["speed"] >= 0).all()
    assert set(steps["in_ring"].unique()) <= {0, 1}
    assert set(steps["lane_change"].unique()) <= {-1, 0, 1}
    assert steps["collision"].dtype == bool and steps["teleport"].dtype == bool
    assert np.isfinite(steps[[c for c in steps.columns if c.startswith("r")]].to_numpy()).all()
    assert steps["vehicle_id"].str.startswith("rl_").all()


def test_summary_consistent_with_tables(base_run: Path) -> None:
    steps, vehicles, s, _ = read_run(base_run)
    assert SUMMARY_KEYS <= set(s)
    assert (s["seed"], s["steps"], s["controller"]) == (3, 200, "policy")  # the shipped default
    assert s["sim_time_s"] == pytest.approx(20.0)
    departed = vehicles[vehicles["depart_time"].notna()]
    assert s["inserted"] == len(departed) > 0
    assert s["inserted_controlled"] == int(departed["controlled"].sum()) > 0
    assert s["mean_speed_controlled_mps"] == pytest.approx(steps["speed"].mean(), rel=1e-9)
    # every recorded vehicle is a controlled vehicle of vehicles.parquet, with its character
    ctrl = vehicles[vehicles["controlled"]].set_index("vehicle_id")
    assert set(steps["vehicle_id"]) <= set(ctrl.index)
    first = steps.groupby("vehicle_id").first()
    for j in (1, 2, 3):
        assert np.allclose(first[f"c_mu_{j}"], ctrl.loc[first.index, f"c_mu_{j}"])


def _assert_counts_match(vehicles: pd.DataFrame, s: dict) -> None:
    departed = vehicles[vehicles["depart_time"].notna()]
    ctrl = vehicles["controlled"]
    assert s["inserted"] == len(departed)
    assert s["inserted_controlled"] == int(departed["controlled"].sum())
    for outcome, key in (("arrived", "arrived"), ("collision", "collisions"),
                         ("teleport", "teleports")):
        assert s[key] == int((vehicles["outcome"] == outcome).sum()), key
        assert s[f"{key}_controlled"] == int(((vehicles["outcome"] == outcome) & ctrl).sum()), key


@pytest.mark.slow
def test_counts_match_vehicles_table_with_arrivals(tmp_path: Path) -> None:
    out = run_ok(tmp_path / "run", "--steps", "900", "--seed", "1", "--density", "900",
                 "--controlled-share", "0.5")
    steps, vehicles, s, cfg = read_run(out)
    assert cfg.demand.density == pytest.approx(900.0)
    assert cfg.demand.controlled_share == pytest.approx(0.5)
    assert s["arrived_controlled"] > 0  # long enough that controlled vehicles leave
    _assert_counts_match(vehicles, s)
    arrived = vehicles[vehicles["outcome"] == "arrived"]
    assert (arrived["end_time"] > arrived["depart_time"]).all()
    assert set(vehicles["outcome"]) <= {"arrived", "collision", "teleport", "unfinished"}
    # a controlled vehicle that arrived is recorded up to (not after) its end time
    last_t = steps.groupby("vehicle_id")["time"].max()
    for vid, row in arrived[arrived["controlled"]].set_index("vehicle_id").iterrows():
        assert last_t[vid] < row["end_time"] + 1e-9


def test_same_seed_identical_different_seed_different(base_run: Path, tmp_path: Path) -> None:
    again = run_ok(tmp_path / "again", "--steps", "200", "--seed", "3")
    other = run_ok(tmp_path / "other", "--steps", "200", "--seed", "4")
    a = pd.read_parquet(base_run / "steps.parquet")
    b = pd.read_parquet(again / "steps.parquet")
    assert_frame_equal(a, b)
    assert_frame_equal(pd.read_parquet(base_run / "vehicles.parquet"),
                       pd.read_parquet(again / "vehicles.parquet"))
    c = pd.read_parquet(other / "steps.parquet")
    assert not (a.shape == c.shape and a.equals(c))
    assert not np.allclose(a["c_mu_1"].iloc[0], c["c_mu_1"].iloc[0])
    assert json.loads((other / "summary.json").read_text())["seed"] == 4


def test_controller_random_records_spread_actions(tmp_path: Path) -> None:
    out = run_ok(tmp_path / "r1", "--steps", "200", "--seed", "3", "--controller", "random")
    steps, _, s, cfg = read_run(out)
    assert s["controller"] == "random" and cfg.control.controller == "random"
    assert len(steps) > 100
    for col in ("act_0", "act_1"):
        a = steps[col].to_numpy()
        assert a.min() >= -1.0 and a.max() <= 1.0
        assert a.min() < -0.8 and a.max() > 0.8
        assert abs(a.std() - 1 / np.sqrt(3)) < 0.1  # uniform on [-1, 1]
        assert abs(a.mean()) < 0.15
    # random accelerations change the speed of the vehicles they drive
    assert steps.groupby("vehicle_id")["speed"].std().max() > 0.5
    # seeded: the same actions again
    again = pd.read_parquet(run_ok(tmp_path / "r2", "--steps", "200", "--seed", "3",
                                   "--controller", "random") / "steps.parquet")
    assert_frame_equal(steps, again)


def test_controller_keep_records_zero_actions_and_holds_speed(tmp_path: Path) -> None:
    free = tmp_path / "free.yaml"  # the shipped scenario caps actions (guard full): lift it
    free.write_text("control: {guard: none}\n")
    out = run_ok(tmp_path / "k", "--steps", "200", "--seed", "3", "--controller", "keep",
                 "--config", str(free))
    steps, _, s, cfg = read_run(out)
    assert s["controller"] == "keep" and cfg.control.controller == "keep"
    assert len(steps) > 0
    assert (steps["act_0"] == 0).all() and (steps["act_1"] == 0).all()
    assert (steps["lane_change"] == 0).all()
    # zero acceleration command: each vehicle keeps the speed it departed with
    assert steps.groupby("vehicle_id")["speed"].std().fillna(0).max() < 1e-6


def test_shipped_config_name_with_override(tmp_path: Path) -> None:
    out = run_ok(tmp_path / "d", "--config", "dense", "--steps", "50")
    _, vehicles, s, cfg = read_run(out)
    assert cfg.name == "dense"
    assert cfg.sim.steps == 50
    assert cfg.demand.density == pytest.approx(900.0)
    assert cfg.demand.controlled_share == pytest.approx(0.2)
    assert cfg == override(load_config(example_scenarios()["dense"]), **{"sim.steps": 50})
    assert s["steps"] == 50 and s["scenario"] == "dense"
    assert s["sim_time_s"] == pytest.approx(5.0)
    _assert_counts_match(vehicles, s)


def test_config_file_with_cli_overrides(tmp_path: Path) -> None:
    cfg_file = tmp_path / "mine.yaml"
    cfg_file.write_text("name: mine\nsim:\n  seed: 7\n  steps: 30\n  step_length: 0.2\n"
                        "demand:\n  density: 600\n")
    out = run_ok(tmp_path / "m", "-c", str(cfg_file), "--seed", "9", "--total-density", "1000")
    _, _, s, cfg = read_run(out)
    assert (cfg.name, cfg.sim.seed, cfg.sim.steps) == ("mine", 9, 30)
    assert cfg.sim.step_length == pytest.approx(0.2)
    assert cfg.demand.density == pytest.approx(600.0)
    assert cfg.demand.total_density == pytest.approx(1000.0)
    assert s["seed"] == 9 and s["steps"] == 30
    assert s["sim_time_s"] == pytest.approx(6.0)


def test_existing_empty_out_dir_is_accepted(tmp_path: Path) -> None:
    out = tmp_path / "empty"
    out.mkdir()
    run_ok(out, "--steps", "10", "--seed", "2")
    assert {p.name for p in out.iterdir()} == RUN_FILES


# ---------------------------------------------------------------------------- bad input


def _files(root: Path) -> dict[str, bytes | None]:
    """Every entry under ``root`` (directories as None) with its content."""
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(root.rglob("*"))}


def _setup_bad(tmp_path: Path) -> dict[str, Path]:
    (tmp_path / "malformed.yaml").write_text("sim:\n  steps: 10\n  seed: a: b\n")
    (tmp_path / "unknown.yaml").write_text("sim:\n  stepp_length: 0.1\n")
    (tmp_path / "box.yaml").write_text("character:\n  low: 0.8\n  high: 0.2\n")
    (tmp_path / "text.net.xml").write_text("this is not xml at all\n")
    (tmp_path / "other.net.xml").write_text('<?xml version="1.0"?>\n<routes><vType id="a"/></routes>\n')
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("precious\n")
    (tmp_path / "somefile").write_text("a regular file\n")
    return {"malformed": tmp_path / "malformed.yaml", "unknown": tmp_path / "unknown.yaml",
            "box": tmp_path / "box.yaml", "text": tmp_path / "text.net.xml",
            "other": tmp_path / "other.net.xml", "full": tmp_path / "full",
            "somefile": tmp_path / "somefile", "missing": tmp_path / "missing.net.xml"}


# (id, args given the files, out given tmp_path, substrings the message must hold)
BadCase = tuple[str, Callable[[dict[str, Path]], list[str]], Callable[[Path], Path],
                Callable[[dict[str, Path]], list[str]]]

BAD_CASES: list[BadCase] = [
    ("malformed-yaml", lambda f: ["-c", str(f["malformed"])], lambda t: t / "run",
     lambda f: [str(f["malformed"]), "YAML", "line 3"]),
    ("unknown-key", lambda f: ["-c", str(f["unknown"])], lambda t: t / "run",
     lambda f: [str(f["unknown"]), "unknown key", "sim.stepp_length"]),
    ("negative-density", lambda f: ["--density", "-5"], lambda t: t / "run",
     lambda f: ["demand.density", "-5"]),
    ("character-box", lambda f: ["-c", str(f["box"])], lambda t: t / "run",
     lambda f: [str(f["box"]), "0.8", "0.2"]),
    ("net-missing", lambda f: ["--net", str(f["missing"])], lambda t: t / "run",
     lambda f: [str(f["missing"]), "does not exist"]),
    ("net-not-xml", lambda f: ["--net", str(f["text"])], lambda t: t / "run",
     lambda f: [str(f["text"]), "not XML"]),
    ("net-not-sumo", lambda f: ["--net", str(f["other"])], lambda t: t / "run",
     lambda f: [str(f["other"]), "not a SUMO net"]),
    ("controller-bogus", lambda f: ["--controller", "bogus"], lambda t: t / "run",
     lambda f: ["'bogus'", *CONTROLLERS.names()]),
    ("step-length-zero", lambda f: ["--step-length", "0"], lambda t: t / "run",
     lambda f: ["sim.step_length", "0"]),
    ("steps-zero", lambda f: ["--steps", "0"], lambda t: t / "run",
     lambda f: ["sim.steps", "0"]),
    ("gui-libsumo", lambda f: ["--gui"], lambda t: t / "run",
     lambda f: ["gui", "traci"]),
    ("port-libsumo", lambda f: ["--port", "8873"], lambda t: t / "run",
     lambda f: ["--port", "--backend traci", "libsumo"]),
    ("order-libsumo", lambda f: ["--order", "2", "--port", "8873"], lambda t: t / "run",
     lambda f: ["--port and --order are", "--backend traci"]),
    ("config-unknown-name", lambda f: ["-c", "no_such_scenario"], lambda t: t / "run",
     lambda f: ["no_such_scenario", "default", "dense", "traci"]),
    ("config-missing-file", lambda f: ["-c", str(f["missing"].with_suffix(".yaml"))],
     lambda t: t / "run", lambda f: [str(f["missing"].with_suffix(".yaml")), "does not exist"]),
    ("out-not-empty", lambda f: [], lambda t: t / "full",
     lambda f: [str(f["full"]), "not empty"]),
    ("out-under-file", lambda f: [], lambda t: t / "somefile" / "run",
     lambda f: [str(f["somefile"]), "not a directory"]),
]


@pytest.mark.parametrize(("args", "out", "expect"), [c[1:] for c in BAD_CASES],
                         ids=[c[0] for c in BAD_CASES])
def test_bad_input_one_line_exit_2_no_output(
    tmp_path: Path,
    args: Callable[[dict[str, Path]], list[str]],
    out: Callable[[Path], Path],
    expect: Callable[[dict[str, Path]], list[str]],
) -> None:
    files = _setup_bad(tmp_path)
    before = _files(tmp_path)
    out_dir = out(tmp_path)
    result = invoke("run", "--steps", "20", *args(files), "--out", str(out_dir), "--quiet")
    assert result.exit_code == 2, (result.output, result.exception)
    err = stderr_of(result).strip()
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    assert "Traceback" not in result.output
    for needle in expect(files):
        assert needle in lines[0], (needle, lines[0])
    assert "inserted" not in stdout_of(result)  # no summary table
    # nothing created, nothing touched (existing out content and files included)
    assert _files(tmp_path) == before


@pytest.mark.parametrize(("args", "needle"), [
    (["infer", "--data", "{d}", "--out", "{t}/e.parquet", "--noise-action", "-1"],
     "error: --noise-action -1.0; need >= 0"),
    (["infer", "--data", "{d}", "--out", "{t}/e.parquet", "--seed", "-1"],
     "error: --seed -1; need >= 0"),
    # the shipped LSTM reads its latest output: there is nothing to average
    (["infer", "--data", "{d}", "--out", "{t}/e.parquet", "--window", "50"],
     "leave --window out"),
    (["net", "build", "--out", "{t}/afile/n.net.xml"], "'{t}/afile' is not a directory"),
    (["train", "policy", "--resume", "{t}/nowhere"], "'{t}/nowhere' does not exist"),
    (["train", "policy", "--steps", "10", "--out", "{t}/full"],
     "choose another --out, or remove it first"),
])
def test_more_bad_options_name_the_option(tmp_path: Path, args: list[str], needle: str) -> None:
    (tmp_path / "afile").write_text("a file\n")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("precious\n")
    (tmp_path / "d.parquet").write_bytes(b"")  # never read: the options fail first
    before = _files(tmp_path)
    fill = {"t": str(tmp_path), "d": str(tmp_path / "d.parquet")}
    result = invoke(*(a.format(**fill) for a in args))
    assert result.exit_code == 2, result.output
    lines = stderr_of(result).strip().splitlines()
    assert len(lines) == 1 and needle.format(**fill) in lines[0], lines
    assert _files(tmp_path) == before


def test_gui_without_a_display_is_one_line_before_sumo_starts(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    result = invoke("run", "--backend", "traci", "--gui", "--steps", "5",
                    "--out", str(tmp_path / "run"), "--quiet")
    assert result.exit_code == 2
    line = stderr_of(result).strip()
    assert line.startswith("error: --gui") and "DISPLAY is not set" in line and "\n" not in line
    assert not (tmp_path / "run").exists()


def test_bad_net_leaves_no_parent_directories(tmp_path: Path) -> None:
    out = tmp_path / "deep" / "er" / "run"
    result = invoke("run", "--steps", "20", "--net", str(tmp_path / "missing.net.xml"),
                    "--out", str(out), "--quiet")
    assert result.exit_code == 2
    assert not (tmp_path / "deep").exists()


def test_run_failing_inside_session_is_one_line_exit_2(tmp_path: Path) -> None:
    # passes config validation, fails when the world builds the character space
    cfg_file = tmp_path / "gamma.yaml"
    cfg_file.write_text("character:\n  family: gamma\n  low: 0.0\n")
    result = invoke("run", "-c", str(cfg_file), "--steps", "10", "--out", str(tmp_path / "run"),
                    "-q")
    assert result.exit_code == 2
    lines = stderr_of(result).strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert "gamma" in lines[0] and "low" in lines[0]
    assert not (tmp_path / "run").exists()


def test_debug_shows_the_exception(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = invoke("--debug", "run", "--density", "-5", "--out", str(out), "--quiet")
    assert result.exit_code != 2
    assert isinstance(result.exception, CharsimError)
    assert "demand.density" in str(result.exception) and "-5" in str(result.exception)
    assert not out.exists()
    # --debug does not stick: the next invocation is back to the one-line error
    again = invoke("run", "--density", "-5", "--out", str(out), "--quiet")
    assert again.exit_code == 2
    assert stderr_of(again).strip().startswith("error: ")


def test_debug_traceback_in_subprocess(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "charsim", "--debug", "run", "--density", "-5",
         "--out", str(tmp_path / "run"), "--quiet"],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode not in (0, 2)
    assert "Traceback" in proc.stderr
    assert "ConfigError" in proc.stderr and "demand.density" in proc.stderr
    assert not (tmp_path / "run").exists()


def test_error_without_debug_in_subprocess(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "charsim", "run", "--controller", "bogus",
         "--out", str(tmp_path / "run"), "--quiet"],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "bogus" in lines[0]
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "run").exists()


def test_two_runs_started_in_the_same_second_get_their_own_default_directories(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "charsim", "run", "--steps", "30", "-q"]
    procs = [subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    made = sorted(d.name for d in (tmp_path / "runs").iterdir())
    assert len(made) == 2 and not [d for d in made if d.endswith(".partial")], made
    for d in made:
        assert (tmp_path / "runs" / d / "summary.json").is_file()


def test_a_default_run_directory_taken_meanwhile_becomes_the_next_free_one(tmp_path: Path) -> None:
    """Only a default name another live run is writing moves on; a name the user gave, or
    any other refusal, is the error it was."""
    from charsim.cli.common import record_to_free
    from charsim.errors import OutputError, OutputInUse

    class Session:
        def __init__(self, *errors: Exception) -> None:
            self.errors = list(errors)
            self.asked: list[Path] = []

        def record_to(self, out: Path, overwrite: bool) -> None:
            self.asked.append(out)
            if self.errors:
                raise self.errors.pop(0)

    base = tmp_path / "20261222-010203"
    s = Session(OutputInUse("taken"))
    (tmp_path / "20261222-010203.partial").mkdir()  # the other run's
    assert record_to_free(s, base, given=False, overwrite=False) == base.with_name(base.name + "-2")
    assert s.asked == [base, base.with_name(base.name + "-2")]
    with pytest.raises(OutputInUse):
        record_to_free(Session(OutputInUse("taken")), base, given=True, overwrite=False)
    with pytest.raises(OutputError, match="read-only"):
        record_to_free(Session(OutputError("read-only")), base, given=False, overwrite=False)


def test_the_next_free_default_name_skips_taken_and_partial_ones(tmp_path: Path) -> None:
    from charsim.cli.common import next_free_dir

    base = tmp_path / "20261222-010203"
    assert next_free_dir(base) == base
    base.mkdir()
    (tmp_path / "20261222-010203-2.partial").mkdir()
    assert next_free_dir(base) == tmp_path / "20261222-010203-3"
