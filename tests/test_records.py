"""Records streamed to disk in chunks: bounded memory, nothing lost, same files as in memory."""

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

from charsim.errors import ConfigError, OutputInUse
from charsim.pipeline import build_session
from charsim.records import RecordTable
from charsim.session import INCOMPLETE
from tests.conftest import make_cfg


def _block(k: int, n: int = 3) -> dict[str, np.ndarray]:
    return {"step": np.full(n, k, dtype=np.int64), "vehicle_id": np.array([f"v{i}" for i in range(n)], dtype=object),
            "x": np.arange(n, dtype=np.float32) + k}


def test_streamed_table_equals_the_in_memory_one_and_parts_are_readable(tmp_path: Path) -> None:
    mem, disk = RecordTable("t"), RecordTable("t", tmp_path, chunk_steps=3)
    for k in range(10):
        mem.append(_block(k))
        disk.append(_block(k))
    parts = sorted((tmp_path / "t.parts").glob("part-*.parquet"))
    assert len(parts) == 3 and len(disk._blocks) == 1  # 3 full chunks on disk, one block held
    assert len(pd.read_parquet(tmp_path / "t.parts")) == 27  # readable before the end
    pd.testing.assert_frame_equal(disk.frame(), mem.frame())
    out = disk.finish()
    assert out == tmp_path / "t.parquet" and not (tmp_path / "t.parts").exists()
    pd.testing.assert_frame_equal(pd.read_parquet(out), mem.frame())
    pd.testing.assert_frame_equal(disk.frame(), mem.frame())


def test_a_tables_rows_of_some_vehicles_are_read_alike_from_memory_parts_and_the_merge(
        tmp_path: Path) -> None:
    rng = np.random.default_rng(3)

    def blocks():  # noqa: ANN202
        for step in range(23):
            ids = rng.choice(["a", "b", "c", "d"], size=3, replace=False)
            yield {"step": np.full(3, step), "vehicle_id": ids.astype(object), "x": rng.normal(size=3)}

    mem, disk = RecordTable("t"), RecordTable("t", tmp_path, chunk_steps=5)
    for b in blocks():
        mem.append(b)
        disk.append(b)
    whole = mem.frame()
    want = whole[whole.vehicle_id.isin(["b", "d"])][["vehicle_id", "x"]].reset_index(drop=True)
    assert len(want) > 10
    for t in (mem, disk):  # disk: 4 parts and 3 steps still in memory
        pd.testing.assert_frame_equal(t.read(["vehicle_id", "x"], where=("vehicle_id", ["b", "d"])), want)
        pd.testing.assert_frame_equal(t.read(), whole)
    disk.finish()
    pd.testing.assert_frame_equal(disk.read(["vehicle_id", "x"], where=("vehicle_id", ["b", "d"])), want)
    none = disk.read(["vehicle_id", "x"], where=("vehicle_id", []))
    assert none.empty and list(none.columns) == ["vehicle_id", "x"]


def test_empty_table_keeps_its_columns(tmp_path: Path) -> None:
    t = RecordTable("e", tmp_path, columns=["a", "b"])
    t.finish()
    assert list(pd.read_parquet(tmp_path / "e.parquet").columns) == ["a", "b"]
    with pytest.raises(ValueError, match="chunk_steps=0"):
        RecordTable("e", chunk_steps=0)


def _cfg(steps: int = 160) -> object:
    return make_cfg(sim={"steps": steps, "seed": 3}, demand={"density": 600},
                    inference={"enabled": True, "publish": False})


def test_streamed_run_writes_the_same_directory_as_an_in_memory_one(tmp_path: Path) -> None:
    with build_session(_cfg()) as s:
        s.run()
        s.save(tmp_path / "mem", plot=False)
    with build_session(_cfg()) as s:
        staging = s.record_to(tmp_path / "disk", chunk_steps=40)
        assert staging == tmp_path / "disk.partial" and (staging / INCOMPLETE).is_file()
        for st in s.steps():
            if st.index == 100:  # parts on disk while running, at most one chunk in memory
                assert len(list((staging / "steps.parts").glob("*.parquet"))) == 2
                assert len(list((staging / "estimates.parts").glob("*.parquet"))) == 2
                assert len(s.table("steps")._blocks) < 40
        assert s.save(plot=False) == tmp_path / "disk"
    assert not (tmp_path / "disk.partial").exists() and not (tmp_path / "disk" / INCOMPLETE).exists()
    assert not list((tmp_path / "disk").glob("*.parts"))
    for name in ("steps", "vehicles", "estimates"):
        a = pd.read_parquet(tmp_path / "mem" / f"{name}.parquet")
        b = pd.read_parquet(tmp_path / "disk" / f"{name}.parquet")
        assert len(a) > (5 if name == "vehicles" else 100)
        pd.testing.assert_frame_equal(a, b)
    sa = json.loads((tmp_path / "mem" / "summary.json").read_text())
    sb = json.loads((tmp_path / "disk" / "summary.json").read_text())
    assert sa.pop("wall_time_s") >= 0 and sb.pop("wall_time_s") >= 0
    assert sa == sb and sa["complete"] is True and sa["inference"]["vehicles"] >= 0


def test_a_run_cut_short_stays_partial_and_readable_and_the_next_run_replaces_it(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with build_session(_cfg()) as s:
        s.record_to(out, chunk_steps=40)
        for st in s.steps():
            if st.index == 90:
                break
        kept = s.save(complete=False, plot=False)
    assert kept == tmp_path / "run.partial" and not out.exists()
    assert (kept / INCOMPLETE).is_file()
    summary = json.loads((kept / "summary.json").read_text())
    assert summary["complete"] is False and summary["steps"] == 91
    steps = pd.read_parquet(kept / "steps.parquet")
    assert steps["step"].max() == 90
    # the next run to the same --out replaces the partial one left there
    with build_session(_cfg(20)) as s:
        s.record_to(out)
        s.run()
        s.save(plot=False)
    assert out.is_dir() and not kept.exists()
    assert json.loads((out / "summary.json").read_text())["steps"] == 20


def test_an_abandoned_run_says_why_and_what_it_kept(tmp_path: Path) -> None:
    with build_session(_cfg()) as s:
        staging = s.record_to(tmp_path / "a", chunk_steps=40)
        for st in s.steps():
            if st.index == 50:
                break
        assert s.abandon("SimulationError: SUMO failed") == staging
    assert (staging / INCOMPLETE).read_text() == (
        "this run failed before it was saved (SimulationError: SUMO failed): its records up "
        "to the last chunk are in *.parts/\n")
    assert len(pd.read_parquet(next(staging.glob("tracks.parts/part-*.parquet")))) > 0
    with build_session(_cfg()) as s:  # nothing reached disk: nothing is left
        staging = s.record_to(tmp_path / "b", chunk_steps=40)
        assert s.abandon() is None and not staging.exists()
    with build_session(_cfg()) as s:  # a service session's own directory stays, marked
        s.record_to(tmp_path / "c", in_place=True)
        assert s.abandon() == tmp_path / "c"
    assert (tmp_path / "c" / INCOMPLETE).read_text() == (
        "this run failed before it was saved: it recorded nothing\n")


def test_a_partial_directory_of_a_live_process_or_a_foreign_one_is_not_touched(tmp_path: Path) -> None:
    live = tmp_path / "a.partial"
    live.mkdir()
    (live / INCOMPLETE).write_text(f"pid {os.getppid()}\n")
    s = build_session(make_cfg(sim={"steps": 5}))
    with pytest.raises(OutputInUse, match="being written by a running process"):
        s.record_to(tmp_path / "a")
    foreign = tmp_path / "b.partial"
    foreign.mkdir()
    (foreign / "data.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not a partial charsim run"):
        s.record_to(tmp_path / "b")
    assert (foreign / "data.txt").read_text() == "mine"
    s.close()


def _default_signals() -> None:
    # a background job of a non-interactive shell inherits SIG_IGN for SIGINT
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_cli_run_interrupted_keeps_what_it_recorded(tmp_path: Path, sig: int, code: int) -> None:
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "charsim", "run", "--steps", "100000", "--no-inference",
                          "--out", str(out), "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env, preexec_fn=_default_signals)
    partial = tmp_path / "run.partial"
    deadline = time.monotonic() + 120
    while not (partial / "steps.parts").exists() and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.2)
    assert (partial / "steps.parts").exists(), p.communicate(timeout=30)
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == code, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    name = "SIGINT" if sig == signal.SIGINT else "SIGTERM"
    assert len(lines) == 1 and lines[0].startswith(f"interrupted ({name}): stopped at step"), err
    assert str(partial) in lines[0]
    summary = json.loads((partial / "summary.json").read_text())
    assert summary["complete"] is False and summary["steps"] >= 500
    assert len(pd.read_parquet(partial / "steps.parquet")) > 0 and not out.exists()


@pytest.mark.parametrize("bad", [0, -5, 2.5, True])
def test_record_to_refuses_a_chunk_size_below_one_before_anything_is_written(tmp_path: Path, bad) -> None:
    with build_session(_cfg(20)) as s:
        with pytest.raises(ConfigError, match=rf"chunk_steps={bad!r}; need an integer >= 1"):
            s.record_to(tmp_path / "x", chunk_steps=bad)
    assert not list(tmp_path.iterdir())


def test_a_loop_broken_off_early_saves_a_run_cut_short_unless_told_otherwise(tmp_path: Path) -> None:
    for complete, where in ((None, "a.partial"), (True, "b")):
        with build_session(_cfg(300)) as s:
            out = tmp_path / where.split(".")[0]
            s.record_to(out, chunk_steps=40)
            for st in s.steps():
                if st.index == 49:
                    break
            assert not s.finished
            assert s.save(plot=False, complete=complete) == tmp_path / where
        summary = json.loads((tmp_path / where / "summary.json").read_text())
        assert summary["steps"] == 50 and summary["complete"] is (complete is True)
    with build_session(_cfg(30)) as s:  # run to its end: complete by default
        s.run()
        s.save(tmp_path / "c", plot=False)
    assert json.loads((tmp_path / "c" / "summary.json").read_text())["complete"] is True


def test_a_hooks_vehicle_column_that_clashes_is_refused_not_mangled(tmp_path: Path) -> None:
    class Outcomes:
        def __call__(self, session, step) -> None:  # noqa: ANN001
            pass

        def vehicle_columns(self, session) -> pd.DataFrame:  # noqa: ANN001
            ids = session.vehicles_frame()["vehicle_id"]
            return pd.DataFrame({"vehicle_id": ids, "outcome": "mine", "mine_x": 1.0})

    cfg = make_cfg(sim={"steps": 200, "seed": 3}, demand={"density": 600})
    with build_session(cfg) as s:
        s.add_hook(Outcomes(), "mine")
        s.run()
        with pytest.raises(ValueError, match=r"hook 'mine': vehicle_columns\(\) gives columns "
                                             r"\['outcome'\] that vehicles.parquet already has"):
            s.save(tmp_path / "x", plot=False)
    assert not (tmp_path / "x").exists()
