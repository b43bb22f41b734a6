"""Fault injection with real processes and real signals.

Every case starts ``python -m charsim ...`` as a child with default signal dispositions
(:func:`tests.procs.spawn`), hits it with SIGINT, SIGTERM or a dead SUMO at start or
mid-run, and checks what a user sees and what is left: the exit code (130 SIGINT, 143
SIGTERM, 2 for a failure), one line on stderr, no process left behind (SUMO included),
and on disk either the complete output, a resumable checkpoint, or nothing at all (no
staging litter). Budgets are tiny: the whole file runs in about a minute on 2 cores.

SIGKILL, which no handler sees, is sent while each writing command saves its output
(polled for every millisecond: the moment its temporary file appears). Then: no process
of its session is left (workers, resource tracker, SUMO), the output is complete or
absent (a run's ``OUT.partial`` marked INCOMPLETE, every file in it readable), and the
next start of the same command removes the litter and finishes as an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from tests.procs import (
    alive,
    children,
    default_signals,
    finish,
    ignore_sigint,
    kill_when,
    pairs_frame,
    reaped,
    spawn,
    sumo_children,
    wait_for,
)

pytestmark = pytest.mark.slow  # real processes and signals, ~30 s each

EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143}


def _one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def _hidden(d: Path) -> list[str]:
    """Staging litter: hidden entries left anywhere under ``d``."""
    return sorted(str(p.relative_to(d)) for p in d.rglob(".*"))


def _libsumo_loaded(pid: int) -> bool:
    try:
        return "libsumo" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


# ---------------------------------------------------------------------------- run

def _assert_run_interrupted(line: str, name: str, out: Path) -> None:
    """``run``'s interrupt line: the step reached, SUMO stopped, and what was kept: the
    records so far in ``OUT.partial`` (``complete: false``), or, when the signal found SUMO
    still loading (a loaded machine), nothing."""
    partial = out.with_name(out.name + ".partial")
    nothing = re.fullmatch(rf"interrupted \({name}\): (stopped at step 0 of 1000000; )?SUMO stopped; "
                           rf"nothing was written to '{re.escape(str(out))}'", line)
    kept = re.fullmatch(rf"interrupted \({name}\): stopped at step (\d+) of 1000000; SUMO stopped; "
                        rf"what was recorded is in '{re.escape(str(partial))}' \(summary.json: "
                        r"complete false\)", line)
    assert nothing or kept, line
    assert not out.exists()
    if nothing:
        assert not partial.exists()
        return
    summary = json.loads((partial / "summary.json").read_text())
    assert summary["complete"] is False and summary["steps"] == int(kept.group(1))
    assert (partial / "steps.parquet").is_file() and (partial / "INCOMPLETE").is_file()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_run_interrupted_mid_run_says_so_and_keeps_what_it_recorded(tmp_path: Path, sig: int) -> None:
    out = tmp_path / "run"
    proc = spawn(["run", "--steps", "1000000", "--out", str(out), "--quiet"])
    wait_for(lambda: _libsumo_loaded(proc.pid), 60, "SUMO to start", proc)
    time.sleep(3.0)  # mid-run (on an idle machine the loop has run ~2 s by now)
    proc.send_signal(sig)
    code, stdout, err = finish(proc, timeout=60)
    assert code == EXIT[sig], (stdout, err)
    _assert_run_interrupted(_one_line(err), signal.Signals(sig).name, out)
    assert _hidden(tmp_path) == []


def test_run_into_one_log_starts_the_interrupt_line_on_a_line_of_its_own(tmp_path: Path) -> None:
    """`charsim run > log 2>&1`: the progress bar's last frame had no newline off a terminal,
    so the interrupt line was glued to it ("... 0:00:13interrupted (SIGINT): ...")."""
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("COLUMNS", None)
    proc = subprocess.Popen([sys.executable, "-m", "charsim", "run", "--steps", "1000000",
                             "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, env=env, preexec_fn=default_signals)
    wait_for(lambda: _libsumo_loaded(proc.pid), 60, "SUMO to start", proc)
    time.sleep(3.0)
    proc.send_signal(signal.SIGINT)
    log, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, log
    lines = log.decode().splitlines()
    assert lines[-1].startswith("interrupted (SIGINT): stopped at step"), lines[-3:]
    assert "steps" in lines[-2] and "run" in lines[-2]  # the bar's last frame, above it


def test_run_stops_on_sigint_even_when_started_with_sigint_ignored(tmp_path: Path) -> None:
    """The cause of the flaky Ctrl-C test: a background job of a non-interactive shell hands
    SIG_IGN for SIGINT down to its children, and Python then never raises KeyboardInterrupt.
    Every command installs its own handler, so Ctrl-C (kill -INT) still stops it."""
    out = tmp_path / "run"
    proc = spawn(["run", "--steps", "1000000", "--out", str(out), "--quiet"], preexec=ignore_sigint)
    wait_for(lambda: _libsumo_loaded(proc.pid), 60, "SUMO to start", proc)
    time.sleep(3.0)
    proc.send_signal(signal.SIGINT)
    code, stdout, err = finish(proc, timeout=60)
    assert code == 130, (stdout, err)
    _assert_run_interrupted(_one_line(err), "SIGINT", out)
    assert not out.exists()


@pytest.mark.parametrize("when", ["start", "mid-run"])
def test_run_traci_sigterm_stops_sumo(tmp_path: Path, when: str) -> None:
    out = tmp_path / "run"
    proc = spawn(["run", "-c", "traci", "--steps", "1000000", "--out", str(out), "--quiet"])
    sumo = wait_for(lambda: sumo_children(proc.pid), 60, "the sumo child", proc)
    assert isinstance(sumo, list) and len(sumo) == 1
    if when == "mid-run":
        time.sleep(2.0)
    proc.send_signal(signal.SIGTERM)
    code, stdout, err = finish(proc, timeout=60)
    assert code == 143, (stdout, err)
    _assert_run_interrupted(_one_line(err), "SIGTERM", out)
    assert not alive(sumo[0]), "sumo left running"
    assert not out.exists() and _hidden(tmp_path) == []


@pytest.mark.parametrize("at", ["the watcher's start", "the watcher's release"])
def test_an_interrupt_while_traci_sumo_starts_stops_it(monkeypatch: pytest.MonkeyPatch,
                                                      at: str) -> None:
    """Ctrl-C (or SIGTERM) landing as the traci backend starts SUMO's watcher, or releases
    it once connected, stops SUMO before the interrupt goes on. Both windows once left a
    SUMO that charsim no longer owned (CI under load: the SIGTERM test above found SUMO
    alive after charsim's exit 143)."""
    from charsim.sim import backend
    from charsim.sumo_paths import sumo_binary

    sumos: list[subprocess.Popen] = []
    init, release = backend._StartWatch.__init__, backend._StartWatch.release

    def interrupt() -> None:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # the signal arrives here, unless it is held

    def started(self: object, proc: subprocess.Popen) -> None:
        init(self, proc)
        sumos.append(proc)
        if at == "the watcher's start":
            interrupt()

    def released(self: object) -> None:
        release(self)
        if at == "the watcher's release":
            interrupt()

    monkeypatch.setattr(backend._StartWatch, "__init__", started)
    monkeypatch.setattr(backend._StartWatch, "release", released)
    net = Path(__file__).resolve().parents[1] / "sumo_nets" / "roundabout.net.xml"
    try:
        with pytest.raises(KeyboardInterrupt):
            backend.Connection("traci", [sumo_binary("sumo"), "-n", str(net), "--no-step-log", "true"])
        assert len(sumos) == 1
        assert sumos[0].poll() is not None, "sumo left running"
    finally:
        for p in sumos:
            if p.poll() is None:
                p.kill()
                p.wait()


def test_sumo_killed_mid_run_is_one_error_line_exit_2(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = spawn(["run", "-c", "traci", "--steps", "1000000", "--out", str(out), "--quiet"])
    sumo = wait_for(lambda: sumo_children(proc.pid), 60, "the sumo child", proc)
    assert isinstance(sumo, list)
    time.sleep(2.0)
    signal_pid = sumo[0]
    os.kill(signal_pid, signal.SIGKILL)
    code, stdout, err = finish(proc, timeout=60)
    assert code == 2, (stdout, err)
    line = _one_line(err)
    if "failed to start" in line:  # a loaded machine: SUMO was still loading when killed
        assert line.startswith("error: SUMO (traci) failed to start: "), line
    else:
        assert line.startswith("error: lost the connection to SUMO (traci, port "), line
        assert "SUMO has stopped or crashed" in line
    assert children(proc.pid) == [] and not alive(signal_pid)
    assert not out.exists() and _hidden(tmp_path) == []


# ---------------------------------------------------------------------------- train iin

@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_train_iin_interrupted_keeps_a_loadable_model(tmp_path: Path, sig: int) -> None:
    data = tmp_path / "d.parquet"
    pairs_frame(n_traj=40, length=60).to_parquet(data)
    out = tmp_path / "iin"
    proc = spawn(["train", "iin", "--data", str(data), "--out", str(out), "--epochs", "100000",
                  "--length", "20", "--hidden", "8"])
    wait_for(lambda: (out / "train.yaml").is_file(), 90, "training to start", proc)
    time.sleep(1.0)
    proc.send_signal(sig)
    code, stdout, err = finish(proc, timeout=60)
    assert code == EXIT[sig], (stdout, err)
    # before its first epoch ended there is no best epoch: the current weights are kept
    kept = ("no epoch had finished: the current weights kept in" if "after 0 epochs" in stdout
            else "best epoch kept in")
    assert "interrupted after" in stdout and kept in stdout, stdout
    assert "Traceback" not in err and err.strip() == "", err
    summary = json.loads((out / "training.json").read_text())
    assert summary["interrupted"] is True and summary["stopped"] == "interrupted"
    from charsim.iin.model import load_iin

    net = load_iin(out)
    assert net.spec.hidden == 8
    assert _hidden(tmp_path) == []


# ---------------------------------------------------------------------------- train policy

def test_train_policy_sigterm_saves_a_checkpoint_exit_143(tmp_path: Path) -> None:
    from tests.test_policy import tiny

    cfgfile = tmp_path / "train.yaml"
    cfgfile.write_text(yaml.safe_dump(tiny(steps=100_000).model_dump(mode="json")))
    out = tmp_path / "run"
    proc = spawn(["train", "policy", "--config", str(cfgfile), "--out", str(out)])
    wait_for(lambda: (out / "checkpoints" / "latest.zip").is_file(), 150, "the first checkpoint", proc)
    proc.send_signal(signal.SIGTERM)
    code, stdout, err = finish(proc, timeout=120)
    assert code == 143, (stdout, err)
    assert "checkpoint saved" in stdout and f"--resume {out}" in stdout, stdout
    assert "Traceback" not in err
    summary = json.loads((out / "training.json").read_text())
    assert summary["interrupted"] is True and 0 < summary["steps"] < 100_000
    assert not (out / "policy.zip").exists()
    assert [p.name for p in (out / "checkpoints").glob(".*")] == []  # no half-written checkpoint


def test_train_policy_interrupted_while_setting_up_writes_nothing(tmp_path: Path) -> None:
    """SIGTERM before SAC has started: SUMO stopped, no run directory left to block a rerun."""
    from tests.test_policy import tiny

    cfgfile = tmp_path / "train.yaml"
    cfgfile.write_text(yaml.safe_dump(tiny(steps=100_000).model_dump(mode="json")))
    out = tmp_path / "run"
    proc = spawn(["train", "policy", "--config", str(cfgfile), "--out", str(out)])
    wait_for(lambda: _libsumo_loaded(proc.pid), 90, "SUMO to start", proc)
    proc.send_signal(signal.SIGTERM)
    code, stdout, err = finish(proc, timeout=60)
    if code == 143 and "checkpoint saved" in stdout:  # a very fast machine got to SAC already
        pytest.skip("training had started before the signal arrived")
    assert code == 143, (stdout, err)
    assert _one_line(err).startswith("interrupted (SIGTERM): nothing was written")
    assert not out.exists()


# ---------------------------------------------------------------------------- data generate

@pytest.mark.parametrize("workers", [1, 2])
def test_data_generate_sigterm_leaves_no_dataset_no_staging_no_worker(tmp_path: Path,
                                                                     workers: int) -> None:
    out = tmp_path / "d.parquet"
    proc = spawn(["data", "generate", "--episodes", "1000", "--seed", "1", "--out", str(out),
                  "--episode-s", "60", "--workers", str(workers), "--quiet"])
    wait_for(lambda: _libsumo_loaded(proc.pid) or children(proc.pid), 60, "the simulation", proc)
    time.sleep(3.0)
    seen = children(proc.pid)  # the pool's workers (and its resource tracker), if any
    proc.send_signal(signal.SIGTERM)
    code, stdout, err = finish(proc, timeout=90)
    assert code == 143, (stdout, err)
    assert _one_line(err) == "interrupted (SIGTERM): nothing was written"
    assert list(tmp_path.iterdir()) == []
    wait_for(lambda: not any(alive(p) for p in seen), 15, "the workers to exit")


def test_data_generate_on_ray_sigterm_is_one_line_and_exit_143(tmp_path: Path) -> None:
    """SIGTERM with --backend ray: charsim's own handler ends it (ray.init had replaced it:
    Ray aborted with a stack dump, exit 1 or 134), and the local Ray instance is gone."""
    pytest.importorskip("ray", reason="needs Ray (the test extras)")
    out = tmp_path / "d.parquet"
    proc = spawn(["data", "generate", "--episodes", "1000", "--seed", "1", "--out", str(out),
                  "--episode-s", "60", "--backend", "ray", "--workers", "1", "--quiet"])
    wait_for(lambda: len(children(proc.pid)) >= 3, 120, "the Ray instance", proc)
    time.sleep(8.0)  # its tasks running
    seen = children(proc.pid)
    proc.send_signal(signal.SIGTERM)
    code, stdout, err = finish(proc, timeout=120)
    assert code == 143, (stdout, err)
    assert _one_line(err) == "interrupted (SIGTERM): nothing was written"
    assert not out.exists()
    wait_for(lambda: not any(alive(p) for p in seen), 30, "the Ray processes to exit")


def _sigterm_as_ray_starts(proc: subprocess.Popen) -> set[int]:
    """SIGTERM ``proc`` as soon as its first child (Ray's first process) is up; waits for
    it to end, and returns every process it started meanwhile (Ray goes on starting until
    the held SIGTERM arrives)."""
    deadline = time.monotonic() + 120
    while not children(proc.pid) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    seen = set(children(proc.pid))
    assert seen, "no Ray process started"
    proc.send_signal(signal.SIGTERM)
    while proc.poll() is None:
        for p in list(seen):
            seen.update(children(p))
        seen.update(children(proc.pid))
        time.sleep(0.05)
    return seen


def test_data_generate_sigterm_while_ray_starts_is_one_line_and_exit_143(tmp_path: Path) -> None:
    """SIGTERM while the local Ray instance is starting (its first process is up, ray.init
    has not returned): held until it stands, then charsim's one line, exit 143, and the
    instance gone. Before, Ray's own SIGTERM handler ended the command with exit 15 and no
    word, or the driver aborted in Ray's C++ start (exit -6, a stack dump)."""
    pytest.importorskip("ray", reason="needs Ray (the test extras)")
    out = tmp_path / "d.parquet"
    proc = spawn(["data", "generate", "--episodes", "50", "--seed", "1", "--out", str(out),
                  "--episode-s", "30", "--backend", "ray", "--workers", "1", "--quiet"])
    seen = _sigterm_as_ray_starts(proc)
    code, stdout, err = finish(proc, timeout=120)
    assert code == 143, (stdout, err)
    assert _one_line(err) == "interrupted (SIGTERM): nothing was written"
    assert not out.exists()
    wait_for(lambda: not any(alive(p) for p in seen), 30, "the Ray processes to exit")


def test_serve_sigterm_while_ray_starts_exits_143_and_leaves_no_process(tmp_path: Path) -> None:
    """``charsim serve --backend ray``, SIGTERM while its local Ray instance starts: the
    server's own graceful end once Ray stands (exit 143), not Ray's ``sys.exit(15)`` in the
    middle of the application's start-up (exit 3, a traceback, Ray's processes left for a
    minute)."""
    pytest.importorskip("ray", reason="needs Ray (the test extras)")
    from tests.test_cosim import free_port

    proc = spawn(["serve", "--backend", "ray", "--port", str(free_port()),
                  "--runs-dir", str(tmp_path / "runs")])
    seen = _sigterm_as_ray_starts(proc)
    code, stdout, err = finish(proc, timeout=120)
    assert code == 143, (stdout, err)
    assert "Traceback" not in err and "startup failed" not in err, err
    wait_for(lambda: not any(alive(p) for p in seen), 30, "the Ray processes to exit")


# ---------------------------------------------------------------------------- eval densities

def test_eval_densities_sigint_keeps_finished_cells_and_the_rerun_resumes(tmp_path: Path) -> None:
    import torch
    from typer.testing import CliRunner

    from charsim.cli.app import app
    from charsim.iin.model import IINNet, IINSpec, save_iin

    torch.manual_seed(0)
    iin = tmp_path / "iin"
    save_iin(IINNet(IINSpec(hidden=16)), iin)
    out = tmp_path / "sweep"
    args = ["eval", "densities", "--densities", "300,600,900", "--seeds", "2", "--steps", "150",
            "--iin", str(iin), "--out", str(out), "-q"]
    proc = spawn(args)
    wait_for(lambda: list((out / "cells").glob("*.json")), 150, "the first finished cell", proc)
    seen = children(proc.pid)
    proc.send_signal(signal.SIGINT)
    code, stdout, err = finish(proc, timeout=90)
    assert code == 130, (stdout, err)
    assert _one_line(err) == (f"interrupted (SIGINT): finished cells are kept in '{out / 'cells'}'; "
                              "rerun the same command to resume")
    kept = sorted(p.stem for p in (out / "cells").glob("*.json"))
    assert 1 <= len(kept) < 3
    assert _hidden(out) == []  # no lock, no temp file of a half-written cell
    wait_for(lambda: not any(alive(p) for p in seen), 15, "the workers to exit")
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert f"skipped {len(kept)} already finished" in res.output
    assert len(list((out / "cells").glob("*.json"))) == 3 and _hidden(out) == []


# ---------------------------------------------------------------------------- SIGKILL while saving

def _staging(d: Path, name: str) -> list[str]:
    """The temporary entries (charsim.io's names) of output ``name`` in ``d``."""
    try:
        return [n for n in os.listdir(d) if n.startswith(f".{name}.charsim-")]
    except OSError:
        return []


def _rerun(args: list[str], timeout: float = 240.0) -> str:
    proc = spawn(args)
    code, stdout, err = finish(proc, timeout=timeout)
    assert code == 0, (stdout, err)
    return stdout


def test_run_sigkill_during_save_keeps_a_readable_partial_and_the_rerun_replaces_it(
        tmp_path: Path) -> None:
    import pandas as pd

    out = tmp_path / "run"
    partial = tmp_path / "run.partial"
    args = ["run", "--steps", "600", "--out", str(out), "--quiet"]  # one 500-step chunk streams
    proc = spawn(args, new_session=True)

    def saving() -> bool:  # the merged tables (written last, atomically) are on their way
        try:
            names = os.listdir(partial)
        except OSError:
            return out.exists()
        return any(n.startswith(".") or n in ("steps.parquet", "vehicles.parquet") for n in names)

    kill_when(proc, saving, 180, "run's save")
    assert reaped(proc.pid) == set()
    if out.exists():  # the kill came after the final rename: complete
        assert json.loads((out / "summary.json").read_text())["complete"] is True
        assert not partial.exists() and not (out / "INCOMPLETE").exists()
    else:
        assert (partial / "INCOMPLETE").read_text().startswith(f"pid {proc.pid}\n")
        # whatever reached its name is readable: the chunks streamed so far, the tables
        # merged before the kill; the steps up to the last chunk are there, one way or other
        files = [p for p in partial.rglob("*.parquet") if not p.name.startswith(".")]
        rows = {p: len(pd.read_parquet(p)) for p in files}
        steps = [p for p in files if p.name == "steps.parquet" or p.parent.name == "steps.parts"]
        assert steps and sum(rows[p] for p in steps) > 0, sorted(partial.rglob("*"))
    _rerun(args)
    assert json.loads((out / "summary.json").read_text())["complete"] is True
    assert len(pd.read_parquet(out / "steps.parquet")) > 0
    assert not partial.exists() and _hidden(tmp_path) == []


@pytest.mark.parametrize("workers", [1, 2])
def test_data_generate_sigkill_while_writing_leaves_no_dataset_and_the_rerun_cleans_up(
        tmp_path: Path, workers: int) -> None:
    import pandas as pd

    out = tmp_path / "d.parquet"
    args = ["data", "generate", "--episodes", "6", "--seed", "1", "--episode-s", "20",
            "--workers", str(workers), "--out", str(out), "--quiet"]
    proc = spawn(args, new_session=True)

    def written() -> bool:  # an episode is in the temporary file (beyond parquet's 4-byte magic)
        return any((tmp_path / n).stat().st_size > 4 for n in _staging(tmp_path, out.name))

    kill_when(proc, written, 180, "the first episode written")
    assert reaped(proc.pid) == set(), "a worker or the resource tracker outlived its parent"
    assert not out.exists() and not (tmp_path / "d.parquet.json").exists()
    assert len(_staging(tmp_path, out.name)) == 1  # what the next start must clean
    _rerun(args)
    assert _hidden(tmp_path) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.parquet", "d.parquet.json"]
    meta = json.loads((tmp_path / "d.parquet.json").read_text())
    assert meta["summary"]["episodes"] == 6 and len(pd.read_parquet(out)) == meta["summary"]["rows"]


def test_train_iin_sigkill_while_saving_the_model_and_the_rerun_cleans_up(tmp_path: Path) -> None:
    from charsim.iin.model import load_iin

    data = tmp_path / "d.parquet"
    pairs_frame(n_traj=40, length=60).to_parquet(data)
    cfg = tmp_path / "iin.yaml"
    # a wide LSTM, so that saving it takes milliseconds; tiny epochs, so it saves often
    cfg.write_text("hidden: 256\nbatch: 8\nbatches_per_epoch: 2\nval_windows: 16\n")
    out = tmp_path / "iin"
    args = ["train", "iin", "--data", str(data), "--config", str(cfg), "--out", str(out),
            "--epochs", "20", "--length", "20"]
    proc = spawn(args, new_session=True)
    kill_when(proc, lambda: _staging(out, "iin.pt"), 180, "a model save")
    assert reaped(proc.pid) == set()
    assert not (out / "training.json").exists()
    if (out / "iin.pt").exists():  # an earlier best epoch, complete (saved atomically)
        assert load_iin(out).spec.hidden == 256
    assert len(_staging(out, "iin.pt")) == 1
    _rerun([*args, "--overwrite"])
    assert json.loads((out / "training.json").read_text())["interrupted"] is False
    assert load_iin(out).spec.hidden == 256
    assert _hidden(tmp_path) == []


def test_infer_sigkill_while_writing_leaves_no_output_and_the_rerun_cleans_up(
        tmp_path: Path) -> None:
    import pandas as pd

    data = tmp_path / "d.parquet"
    pairs_frame(n_traj=200, length=100).to_parquet(data)
    out = tmp_path / "est.parquet"
    args = ["infer", "--data", str(data), "--out", str(out)]
    proc = spawn(args, new_session=True)
    kill_when(proc, lambda: _staging(tmp_path, out.name), 180, "infer's write")
    assert reaped(proc.pid) == set()
    assert not out.exists() and len(_staging(tmp_path, out.name)) == 1
    _rerun(args)
    assert len(pd.read_parquet(out)) == 200 * 100
    assert _hidden(tmp_path) == []


def test_eval_densities_sigkill_during_the_report_and_the_rerun_resumes_to_the_same_result(
        tmp_path: Path) -> None:
    import pandas as pd
    import torch

    from charsim.evaluation.sweep.store import WALL_COLUMNS
    from charsim.iin.model import IINNet, IINSpec, save_iin

    torch.manual_seed(0)
    iin = tmp_path / "iin"
    save_iin(IINNet(IINSpec(hidden=16)), iin)

    def args(out: Path) -> list[str]:
        return ["eval", "densities", "--densities", "300,600", "--seeds", "1", "--steps", "100",
                "--iin", str(iin), "--out", str(out), "--workers", "2", "-q"]

    out = tmp_path / "sweep"
    proc = spawn(args(out), new_session=True)
    report = ("results.parquet", "results.csv", "quantiles.parquet", "vehicles.parquet")

    def reporting() -> bool:
        try:
            names = os.listdir(out)
        except OSError:
            return False
        return any(n.lstrip(".").startswith(report) for n in names)

    kill_when(proc, reporting, 240, "the sweep's report")
    assert reaped(proc.pid) == set(), "a worker or the resource tracker outlived its parent"
    assert sorted(p.stem for p in (out / "cells").glob("*.json")) != []
    stdout = _rerun(args(out))
    assert "skipped 2 already finished" in stdout, stdout
    assert _hidden(out) == []  # the dead run's lock and temporary files are gone
    ref = tmp_path / "ref"
    _rerun(args(ref))
    got, want = (pd.read_parquet(d / "results.parquet").drop(columns=list(WALL_COLUMNS), errors="ignore")
                 for d in (out, ref))
    pd.testing.assert_frame_equal(got, want)


def test_train_policy_sigkill_while_checkpointing_and_resume_finishes(tmp_path: Path) -> None:
    from stable_baselines3 import SAC

    from tests.test_policy import tiny

    cfgfile = tmp_path / "train.yaml"
    cfgfile.write_text(yaml.safe_dump(tiny(steps=600).model_dump(mode="json")))
    out = tmp_path / "run"
    ck = out / "checkpoints"
    proc = spawn(["train", "policy", "--config", str(cfgfile), "--out", str(out)], new_session=True)

    def checkpointing() -> bool:  # a second checkpoint on its way: the first one is complete
        return bool(list(ck.glob("step_*.zip"))) and bool(
            _staging(ck, "latest.zip") or _staging(ck, "replay_buffer.pkl") or [
                n for n in os.listdir(ck) if n.startswith(".step_")])

    kill_when(proc, checkpointing, 300, "the second checkpoint")
    assert reaped(proc.pid) == set(), "SUMO or a worker outlived its parent"
    assert not (out / "policy.zip").exists()
    assert [n for n in os.listdir(ck) if n.startswith(".")] != []  # the litter the resume cleans
    SAC.load(ck / "latest.zip", device="cpu")  # the last complete checkpoint loads
    stdout = _rerun(["train", "policy", "--resume", str(out)], timeout=300)
    summary = json.loads((out / "training.json").read_text())
    assert summary["interrupted"] is False and summary["steps"] == 600, stdout
    assert (out / "policy.zip").is_file()
    assert [n for d in (out, ck) for n in os.listdir(d) if n.startswith(".")] == []


def test_run_traci_sigkill_mid_run_leaves_no_sumo_and_the_rerun_replaces_the_partial(
        tmp_path: Path) -> None:
    """No handler runs: SUMO ends because its TraCI client's socket closed."""
    out = tmp_path / "run"
    args = ["run", "-c", "traci", "--steps", "600", "--out", str(out), "--quiet"]
    proc = spawn(args, new_session=True)
    sumo = wait_for(lambda: sumo_children(proc.pid), 60, "the sumo child", proc)
    assert isinstance(sumo, list) and len(sumo) == 1
    time.sleep(2.0)
    proc.kill()
    proc.communicate()
    assert reaped(proc.pid) == set(), "sumo outlived its killed client"
    assert not out.exists()
    _rerun(args)
    assert json.loads((out / "summary.json").read_text())["complete"] is True
    assert not (tmp_path / "run.partial").exists() and _hidden(tmp_path) == []
