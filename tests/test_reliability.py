"""Every bad input and every unusable output answered with one ``error:`` line, exit 2,
and nothing half-written (issue 23): error text is never read as markup, usage errors,
NaN, empty YAML, unwritable and full outputs (a real tmpfs where it can be mounted),
``net build``'s outputs, the sweep lock.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import typer
from charsim.cli.common import errors_to_exit, fail
from typer.testing import Result

from charsim.errors import ConfigError, OutputError
from charsim.io import check_out_dir, check_out_file
from tests.cli_helpers import invoke, stderr_of
from tests.procs import pairs_frame


def stdout_of(result: Result) -> str:
    try:
        return result.stdout
    except ValueError:
        return ""


def one_error(result: Result) -> str:
    """The single ``error: ...`` line of a failed command (exit 2, nothing on stdout)."""
    assert result.exit_code == 2, (result.output, result.exception)
    lines = [ln for ln in stderr_of(result).splitlines() if ln.strip()]
    assert len(lines) == 1, stderr_of(result)
    assert lines[0].startswith("error: "), lines[0]
    assert "Traceback" not in result.output
    assert stdout_of(result).strip() == "", stdout_of(result)  # no progress bar, no table
    return lines[0]


def tree(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*")}


# ---------------------------------------------------------------------------- 1. markup

@pytest.mark.parametrize("msg", [
    "eval densities --backend ray needs Ray: pip install 'charsim[ray]'",
    "network 'my[red]net.net.xml' does not exist",
    "config: unknown key 'sim.steps[bold]'",
    "value 'a[/]b' is invalid",
    "[/]",
    "[bold red]not styled[/]",
])
def test_fail_prints_the_message_verbatim(capsys: pytest.CaptureFixture[str], msg: str) -> None:
    exit_ = fail(msg)
    assert exit_.exit_code == 2
    assert capsys.readouterr().err == f"error: {msg}\n"


def test_bracketed_path_and_key_reach_the_user_unchanged(tmp_path: Path) -> None:
    for name in ("my[red]net.net.xml", "a[/]b.net.xml"):
        line = one_error(invoke("run", "--net", str(tmp_path / name), "--steps", "5",
                                "--out", str(tmp_path / "run"), "--quiet"))
        assert f"'{tmp_path / name}'" in line and "does not exist" in line, line
    cfg = tmp_path / "s.yaml"
    cfg.write_text("sim:\n  steps[bold]: 3\n")
    line = one_error(invoke("run", "-c", str(cfg), "--out", str(tmp_path / "run"), "--quiet"))
    assert "unknown key 'sim.steps[bold]'" in line, line
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------------------- 2. OSError

def test_an_oserror_at_the_boundary_is_one_line_naming_path_and_reason(
        capsys: pytest.CaptureFixture[str]) -> None:
    local = typer.Typer()

    @local.command()
    @errors_to_exit
    def boom() -> None:
        raise PermissionError(13, "Permission denied", "/srv/out/x.parquet")

    with pytest.raises(typer.Exit) as exc:
        boom()
    assert exc.value.exit_code == 2
    assert capsys.readouterr().err == "error: '/srv/out/x.parquet': Permission denied\n"


def test_output_checks_write_for_real() -> None:
    # os.access says yes to root for /proc; only writing tells the truth
    with pytest.raises(OutputError, match=r"cannot write into '/proc': "):
        check_out_dir("/proc/x")
    with pytest.raises(OutputError, match=r"cannot write into '/proc': "):
        check_out_file("/proc/x.parquet")


def test_check_out_file_refuses_a_directory_and_an_existing_file(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    (tmp_path / "f.parquet").write_text("x")
    with pytest.raises(OutputError, match="is a directory"):
        check_out_file(tmp_path / "d")
    with pytest.raises(OutputError, match="already exists.*--overwrite"):
        check_out_file(tmp_path / "f.parquet")
    assert check_out_file(tmp_path / "f.parquet", overwrite=True) == tmp_path / "f.parquet"
    with pytest.raises(OutputError, match=r"must end in \.parquet"):
        check_out_file(tmp_path / "x.csv", suffix=".parquet")
    assert sorted(tree(tmp_path)) == ["d", "f.parquet"]  # the probe left nothing


def _commands(tmp: Path, out: Path) -> dict[str, list[str]]:  # keys: WRITERS
    """Every command that writes, with valid inputs and its output under ``out``."""
    data = tmp / "pairs.parquet"
    if not data.exists():
        pairs_frame(n_traj=6, length=20).to_parquet(data)
    cfg = tmp / "policy.yaml"
    cfg.write_text("steps: 100\nslots: 2\n")
    return {
        "run": ["run", "--steps", "5", "--out", str(out / "run"), "--quiet"],
        "infer": ["infer", "--data", str(data), "--out", str(out / "est.parquet")],
        "data generate": ["data", "generate", "--episodes", "1", "--seed", "1", "--episode-s", "5",
                          "--out", str(out / "d.parquet"), "--quiet"],
        "train iin": ["train", "iin", "--data", str(data), "--epochs", "1", "--out", str(out / "iin")],
        "train policy": ["train", "policy", "--config", str(cfg), "--out", str(out / "pol")],
        "eval policy": ["eval", "policy", "--seeds", "5", "--steps", "5", "--out", str(out / "r.json")],
        "eval iin": ["eval", "iin", "--data", str(data), "--n", "2", "--out", str(out / "r.json")],
        "eval paper": ["eval", "paper", "--quick", "--out", str(out / "paper")],
        "eval drivers": ["eval", "drivers", "--vehicles", "1", "--types", "bg_timid",
                         "--out", str(out / "drivers"), "--quiet"],
        "eval densities": ["eval", "densities", "--densities", "300", "--seeds", "1", "--steps", "5",
                           "--out", str(out / "sweep"), "-q"],
        "net build": ["net", "build", "--out", str(out / "n.net.xml")],
    }


WRITERS = ["run", "infer", "data generate", "train iin", "train policy", "eval policy", "eval iin",
           "eval paper", "eval drivers", "eval densities", "net build"]


@pytest.mark.parametrize("cmd", WRITERS)
def test_every_writing_command_refuses_an_impossible_out_before_working(tmp_path: Path,
                                                                         cmd: str) -> None:
    args = _commands(tmp_path, Path("/proc/x"))[cmd]
    before = tree(tmp_path)
    line = one_error(invoke(*args))
    if cmd == "net build":  # it needs an existing directory, and says so
        assert "'/proc/x' does not exist" in line, line
    else:
        assert "'/proc'" in line and "No such file or directory" in line, line
    assert tree(tmp_path) == before


def test_out_under_a_file_is_refused_by_every_writing_command(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for cmd, args in _commands(tmp_path, blocker / "sub").items():
        before = tree(tmp_path)
        line = one_error(invoke(*args))
        why = "does not exist" if cmd == "net build" else "is not a directory"
        assert why in line and str(blocker) in line, (cmd, line)
        assert tree(tmp_path) == before, cmd


def _can_mount() -> str | None:
    if os.geteuid() != 0:
        return "mounting a tmpfs needs root"
    if shutil.which("mount") is None:
        return "no mount program"
    return None


@pytest.fixture
def small_fs(tmp_path: Path) -> Iterator[Callable[[str], Path]]:
    """Mount tmpfs file systems of a given size (e.g. '64k') under tmp_path; unmount after."""
    why = _can_mount()
    if why:
        pytest.skip(why)
    mounted: list[Path] = []

    def mount(size: str) -> Path:
        mnt = tmp_path / f"fs{len(mounted)}"
        mnt.mkdir()
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
        mounted.append(mnt)
        return mnt

    yield mount
    for mnt in mounted:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(mnt: Path) -> None:
    try:
        with open(mnt / "filler", "wb", buffering=0) as f:  # unbuffered: no failing close
            while True:
                f.write(b"\0" * 65536)
    except OSError:
        pass


def test_every_writing_command_on_a_full_disk_fails_before_working(
        tmp_path: Path, small_fs: Callable[[str], Path]) -> None:
    mnt = small_fs("256k")
    _fill(mnt)
    for cmd, args in _commands(tmp_path, mnt).items():
        line = one_error(invoke(*args))
        assert "No space left on device" in line and str(mnt) in line, (cmd, line)
        assert sorted(p.name for p in mnt.iterdir()) == ["filler"], cmd


def test_eval_checkpoints_on_a_full_disk_fails_before_working(
        tmp_path: Path, small_fs: Callable[[str], Path]) -> None:
    """``eval checkpoints RUN`` writes into RUN (selection.json, policy_selected.zip)."""
    mnt = small_fs("256k")
    run = mnt / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "step_00000100.zip").write_bytes(b"not read before the check")
    _fill(mnt)
    line = one_error(invoke("eval", "checkpoints", str(run), "--seeds", "1", "--steps", "5"))
    assert "No space left on device" in line and str(run) in line, line
    assert sorted(p.name for p in run.iterdir()) == ["checkpoints"]


def test_disk_full_while_saving_a_run_leaves_nothing(tmp_path: Path,
                                                     small_fs: Callable[[str], Path]) -> None:
    mnt = small_fs("64k")  # the probe fits, the ~200 kB run does not
    line = one_error(invoke("run", "--steps", "300", "--out", str(mnt / "run"), "--quiet"))
    assert "No space left on device" in line, line
    assert list(mnt.iterdir()) == []  # nothing streamed yet: staging removed, no half run


def test_disk_full_while_writing_a_dataset_leaves_nothing(tmp_path: Path,
                                                          small_fs: Callable[[str], Path]) -> None:
    mnt = small_fs("16k")
    line = one_error(invoke("data", "generate", "--episodes", "1", "--seed", "3", "--episode-s", "60",
                            "--out", str(mnt / "d.parquet"), "--quiet"))
    assert "No space left on device" in line, line
    assert list(mnt.iterdir()) == []


# ---------------------------------------------------------------------------- 4. net build

def test_net_build_missing_sources_dir_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "n.net.xml"
    line = one_error(invoke("net", "build", "--out", str(out), "--sources", str(tmp_path / "nope")))
    assert f"sources directory '{tmp_path / 'nope'}' does not exist" in line, line
    assert list(tmp_path.iterdir()) == []


def test_net_build_refuses_an_existing_out_without_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "n.net.xml"
    out.write_text("mine")
    line = one_error(invoke("net", "build", "--arms", "3", "--out", str(out)))
    assert f"'{out}' already exists" in line and "--overwrite" in line, line
    assert out.read_text() == "mine"
    res = invoke("net", "build", "--arms", "3", "--out", str(out), "--overwrite")
    assert res.exit_code == 0, res.output
    assert out.read_text().lstrip().startswith("<?xml")


def test_net_build_out_is_a_directory(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    line = one_error(invoke("net", "build", "--out", str(tmp_path / "d")))
    assert f"'{tmp_path / 'd'}' is a directory" in line, line
    assert tree(tmp_path) == {"d"}


def test_net_build_sources_are_written_with_the_net_and_not_overwritten(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    res = invoke("net", "build", "--arms", "3", "--out", str(tmp_path / "n.net.xml"), "--sources", str(src))
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in src.iterdir()) == ["roundabout.edg.xml", "roundabout.nod.xml"]
    line = one_error(invoke("net", "build", "--out", str(tmp_path / "m.net.xml"), "--sources", str(src)))
    assert "roundabout.nod.xml' already exists" in line, line
    assert not (tmp_path / "m.net.xml").exists()


# ---------------------------------------------------------------------------- 7. usage errors & values

@pytest.mark.parametrize(("args", "needles"), [
    (["run", "--density", "lots"], ["'--density'", "'lots'", "charsim run --help"]),
    (["run", "--steps", "abc"], ["'--steps'", "'abc'", "charsim run --help"]),
    (["run", "--no-such-option"], ["No such option: --no-such-option"]),
    (["train", "iin", "--epochs", "x", "--data", "d"], ["'--epochs'", "'x'", "charsim train iin --help"]),
    (["net", "build", "--arms", "2.5"], ["'--arms'", "'2.5'"]),
    (["net", "check"], ["Missing argument", "charsim net check --help"]),
    (["frobnicate"], ["No such command", "frobnicate"]),
])
def test_usage_errors_are_one_error_line_exit_2(args: list[str], needles: list[str]) -> None:
    line = one_error(invoke(*args))
    for n in needles:
        assert n in line, (n, line)
    assert "Usage:" not in line


def test_bare_command_groups_still_show_their_help() -> None:
    res = invoke("net")
    assert "Usage" in res.output and "build" in res.output


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_option_says_must_be_finite(tmp_path: Path, value: str) -> None:
    line = one_error(invoke("run", "--density", value, "--out", str(tmp_path / "r"), "--quiet"))
    assert f"demand.density={value}" in line and "must be a finite number" in line, line
    line = one_error(invoke("run", "--noise", value, "--out", str(tmp_path / "r"), "--quiet"))
    assert "observer.noise" in line and "must be a finite number" in line, line


def test_nan_is_refused_before_the_bound_is_checked() -> None:
    from charsim.config import build_config

    with pytest.raises(ConfigError, match=r"demand\.density=nan: must be a finite number$"):
        build_config({"demand": {"density": float("nan")}})


def test_empty_scenario_file_is_refused_by_the_cli(tmp_path: Path) -> None:
    cfg = tmp_path / "empty.yaml"
    cfg.write_text("")
    line = one_error(invoke("run", "-c", str(cfg), "--out", str(tmp_path / "r"), "--quiet"))
    assert f"'{cfg}' is empty" in line and "{}" in line, line


def test_train_iin_input_error_prints_no_progress_bar(tmp_path: Path) -> None:
    bad = tmp_path / "bad.parquet"
    pairs_frame(n_traj=4, length=5).drop(columns=["c_mu_2"]).to_parquet(bad)
    line = one_error(invoke("train", "iin", "--data", str(bad), "--out", str(tmp_path / "o")))
    assert "c_mu_2" in line, line
    line = one_error(invoke("train", "iin", "--data", str(tmp_path / "missing.parquet"),
                            "--out", str(tmp_path / "o")))
    assert "missing.parquet' does not exist; make one with 'charsim data generate'" in line, line
    assert not (tmp_path / "o").exists()


def test_train_policy_input_error_prints_no_progress_bar(tmp_path: Path) -> None:
    cfg = tmp_path / "t.yaml"
    cfg.write_text("steps: 0\n")
    line = one_error(invoke("train", "policy", "--config", str(cfg), "--out", str(tmp_path / "o")))
    assert "steps" in line
    assert not (tmp_path / "o").exists()


def test_sweep_lock_is_removed_when_the_sweep_ends(tmp_path: Path) -> None:
    from charsim.evaluation.sweep.store import LOCK_FILE as _LOCK
    from charsim.evaluation.sweep.store import locked as _locked

    with _locked(tmp_path):
        assert (tmp_path / _LOCK).is_file()
        with pytest.raises(ConfigError, match="another sweep is running"):
            with _locked(tmp_path):
                pass
        assert (tmp_path / _LOCK).is_file()  # the refused one did not remove the holder's lock
    assert not (tmp_path / _LOCK).exists()
    with _locked(tmp_path):  # and the next sweep takes it again
        pass
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- staging litter

def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_clean_staging_removes_only_what_dead_writers_left(tmp_path: Path) -> None:
    from charsim.io import clean_staging, staging_prefix

    dead = _dead_pid()
    (tmp_path / f".d.parquet.charsim-{dead}.ab12.parquet").write_text("half a dataset")
    (tmp_path / f".run.charsim-{dead}.cd34").mkdir()
    (tmp_path / f".run.charsim-{dead}.cd34" / "steps.parquet").write_text("x")
    (tmp_path / f".run.charsim-{dead}.old.ef56").mkdir()
    (tmp_path / f".d.parquet.charsim-{os.getppid()}.gh78.parquet").write_text("a live writer's")
    (tmp_path / (staging_prefix("d.parquet") + "ij90.parquet")).write_text("our own")
    (tmp_path / ".hidden-but-not-ours").write_text("user file")
    (tmp_path / "d.parquet").write_text("the output")
    removed = clean_staging(tmp_path, "run")
    assert sorted(p.name for p in removed) == [f".run.charsim-{dead}.cd34", f".run.charsim-{dead}.old.ef56"]
    removed = clean_staging(tmp_path)
    assert [p.name for p in removed] == [f".d.parquet.charsim-{dead}.ab12.parquet"]
    assert sorted(tree(tmp_path)) == sorted([
        f".d.parquet.charsim-{os.getppid()}.gh78.parquet", staging_prefix("d.parquet") + "ij90.parquet",
        ".hidden-but-not-ours", "d.parquet"])


def test_output_checks_clean_a_killed_writers_litter_at_start(tmp_path: Path) -> None:
    dead = _dead_pid()
    (tmp_path / f".est.parquet.charsim-{dead}.ab12.parquet").write_text("half")
    (tmp_path / f".other.parquet.charsim-{dead}.ab12.parquet").write_text("another output's")
    check_out_file(tmp_path / "est.parquet")
    assert tree(tmp_path) == {f".other.parquet.charsim-{dead}.ab12.parquet"}
    run = tmp_path / "run"
    run.mkdir()
    (run / f".iin.pt.charsim-{dead}.x.pt").write_text("half a model")
    (run / "train.yaml").write_text("x")
    (tmp_path / f".run.charsim-{dead}.old.y").mkdir()
    check_out_dir(run, overwrite=True)
    assert sorted(tree(tmp_path)) == [f".other.parquet.charsim-{dead}.ab12.parquet", "run",
                                      "run/train.yaml"]
