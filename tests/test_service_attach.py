"""Attached sessions: ``charsim serve`` joins a SUMO someone else started (as ``charsim
attach`` does) and streams and serves its estimates over HTTP.

Each test starts ``sumo --num-clients 2`` itself (tests/test_attach.py's route file and
vType, nothing of charsim's), drives it from a plain traci client in its own process
(tests/attach_driver.py, order 1) and a real ``charsim serve`` on loopback that joins as
order 2. That SUMO is never stopped by charsim: its owner finishes its steps.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from charsim.client import ServiceError
from tests.test_attach import driver, own_sumo, stop
from tests.test_cosim import free_port
from tests.test_service import Server, serve

pytestmark = pytest.mark.slow  # a real server, SUMO and its owner in processes (~40 s)


def _complete(server: Server, sid: str, ended: str) -> dict:
    """The session's summary.json: complete, and left SUMO for ``ended``."""
    summary = json.loads((server.runs / sid / "summary.json").read_text())
    assert summary["complete"] is True and summary["attach"]["ended"] == ended
    return summary


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with serve(tmp_path_factory.mktemp("attach"), "--max-sessions", "2") as s:
        yield s


def test_an_attached_session_infers_a_foreign_sumo_and_leaves_it_running(
        server: Server, tmp_path: Path) -> None:
    port = free_port()
    log = tmp_path / "driver.json"
    sumo = own_sumo(tmp_path, port, 0.1)
    drv = driver(port, 1500, log)
    try:
        with server.client() as c:
            s = c.create(attach={"port": port, "order": 2})
            assert s["state"] == "ready" and s["scenario"] == "attach"
            assert s["attach"] == {"host": "localhost", "port": port, "order": 2}
            assert s["total_steps"] == 2**31 - 1  # until SUMO's traffic is over
            out = c.step(300)
            assert out["step"] == 300
            kinds = {v["kind"] for v in out["frame"]["vehicles"]}
            assert kinds == {"external"}, kinds  # the owner's and the route file's vehicles
            vs = c.vehicles()
            estimated = [v for v in vs if v["estimate"] is not None]
            assert len(estimated) >= 3
            for v in estimated:
                assert v["character"] is None and 0.0 <= min(v["estimate"]["c_mu"])
                assert max(v["estimate"]["c_mu"]) <= 1.0 and v["estimate"]["steps"] >= 1
            assert c.network()["lanes"]  # the network SUMO runs, read from its net-file
            closed = c.delete()
            assert closed["state"] == "closed" and closed["step"] == 300
        # the owner runs on to its last step, after charsim left
        assert drv.wait(timeout=300) == 0, drv.communicate()[1].decode()
        driven = json.loads(log.read_text())
        assert driven["steps"] == 1500 and not driven["ended_by_sumo"]
        assert len(driven["params"]) >= 3  # it read the estimates charsim published
        assert sumo.wait(timeout=30) == 0
    finally:
        stop(drv, sumo)
    run = server.runs / s["id"]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["complete"] is True and summary["steps"] == 300
    assert summary["attach"]["ended"] == "closed" and summary["attach"]["port"] == port
    veh = pd.read_parquet(run / "vehicles.parquet")
    assert set(veh.kind) == {"external"} and len(veh) >= 3
    assert not (run / "INCOMPLETE").exists()


def test_an_attached_session_ends_when_its_sumo_ends(server: Server, tmp_path: Path) -> None:
    """SUMO killed mid-run (its owner's problem, not the session's): the session finishes
    with what it read, its run directory complete, ``attach.ended`` "sumo"."""
    port = free_port()
    sumo = own_sumo(tmp_path, port, 0.1)
    drv = driver(port, 0, tmp_path / "driver.json")  # steps until SUMO ends
    try:
        with server.client() as c:
            s = c.create(attach={"port": port, "order": 2}, mode="realtime", realtime_factor=0)
            c.run()
            c.wait(lambda st: st["step"] >= 100, timeout=120)
            sumo.send_signal(signal.SIGKILL)
            end = c.wait(lambda st: st["state"] in ("finished", "failed"), timeout=120)
            assert end["state"] == "finished", end
            assert end["counts"]["vehicles"] == 0  # nothing is left to be in
            assert c.vehicles() == []
            # a finished session keeps its slot until deleted; the delete frees it
            assert c.delete()["state"] == "closed"
    finally:
        stop(drv, sumo)
    summary = _complete(server, s["id"], "sumo")
    assert summary["steps"] >= 100


def test_an_attached_session_that_finds_no_sumo_fails_with_the_reason(server: Server) -> None:
    with server.client() as c:
        with pytest.raises(ServiceError) as err:
            c.create(attach={"port": free_port(), "order": 2, "client_timeout": 1})
        assert "failed" in err.value.message and "SimulationError" in err.value.message
        assert "localhost:" in err.value.message


@pytest.mark.parametrize(("body", "field", "says"), [
    ({"attach": {"port": 8873}, "overrides": {"demand.density": 600}}, "overrides",
     "an attached session runs the scenario of the SUMO it joins"),
    ({"attach": {"port": 8873}, "scenario": "dense"}, "scenario",
     "an attached session runs the scenario of the SUMO it joins"),
    ({"attach": {"port": 0}}, "attach.port", "greater than or equal to 1"),
    ({"attach": {"port": 8873, "model": "big"}}, "attach.model", "'lstm' or 'ff'"),
    ({"attach": {"port": 8873, "net": "/etc/passwd"}}, "attach.net", "unknown field"),
])
def test_a_bad_attach_request_is_422_naming_the_field(server: Server, body: dict, field: str,
                                                       says: str) -> None:
    import httpx

    before = len(httpx.get(server.url + "/v1/sessions", timeout=30).json())
    r = httpx.post(server.url + "/v1/sessions", json=body, timeout=30)
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field and says in r.json()["error"], r.json()
    assert len(httpx.get(server.url + "/v1/sessions", timeout=30).json()) == before


def test_a_server_for_other_machines_attaches_only_when_allowed() -> None:
    from charsim.service import models as m
    from charsim.service.app import resolve_attach
    from charsim.service.manager import ServiceError as Refused

    body = m.SessionCreate.model_validate({"attach": {"port": 8873, "host": "sumo-box"}})
    with pytest.raises(Refused) as err:
        resolve_attach(body, allow_cosim=False)
    assert err.value.status == 422 and err.value.field == "attach"
    assert "--allow-cosim" in str(err.value)
    cfg = resolve_attach(body, allow_cosim=True)
    assert cfg["attach"]["host"] == "sumo-box" and cfg["attach"]["order"] == 1
    assert Path(cfg["attach"]["model"]).exists()  # the shipped LSTM


def test_an_attached_session_on_the_ray_backend(tmp_path: Path) -> None:
    """The same session as a Ray actor: it joins, reads the owner's vehicles, and its
    delete leaves the owner to finish."""
    pytest.importorskip("ray", reason="needs Ray (the test extras)")
    port = free_port()
    log = tmp_path / "driver.json"
    sumo = own_sumo(tmp_path, port, 0.1)
    drv = driver(port, 800, log)
    try:
        (tmp_path / "srv").mkdir()
        with serve(tmp_path / "srv", "--backend", "ray", "--max-sessions", "1") as srv:
            with srv.client() as c:
                s = c.create(attach={"port": port, "order": 2})
                assert s["worker_pid"] not in (None, srv.proc.pid)
                frame = c.step(200)["frame"]
                assert frame["vehicles"] and {v["kind"] for v in frame["vehicles"]} == {"external"}
                assert c.delete()["state"] == "closed"
            assert drv.wait(timeout=300) == 0, drv.communicate()[1].decode()
            assert json.loads(log.read_text())["steps"] == 800
            assert sumo.wait(timeout=30) == 0
            summary = json.loads((srv.runs / s["id"] / "summary.json").read_text())
            assert summary["attach"]["ended"] == "closed" and summary["steps"] == 200
    finally:
        stop(drv, sumo)


def _held(tmp_path: Path, server: Server, hold_s: float) -> tuple[Any, ...]:
    """A foreign SUMO whose owner holds the lockstep after its step 100 for ``hold_s``
    seconds (a paused sumo-gui), an attached lockstep session asked for 1000 steps in a
    thread of its own (it stops at step 100, held), and where that step request ended."""
    port = free_port()
    log = tmp_path / "driver.json"
    sumo = own_sumo(tmp_path, port, 0.1)
    drv = driver(port, 400, log, hold=(100, hold_s))
    c = server.client()
    s = c.create(attach={"port": port, "order": 2})
    failed: list[ServiceError] = []

    def step() -> None:
        with server.client() as other:
            try:
                other.step(1000, session=s["id"])
            except ServiceError as exc:
                failed.append(exc)

    t = threading.Thread(target=step, daemon=True)
    t.start()
    end = time.monotonic() + 60
    while not Path(str(log) + ".held").exists() and time.monotonic() < end:
        time.sleep(0.05)
    assert Path(str(log) + ".held").exists()
    time.sleep(0.5)  # the session's step 101 waits for the owner now
    return sumo, drv, log, c, s, t, failed


def _owner_finished(drv: Any, sumo: Any, log: Path) -> None:
    assert drv.wait(timeout=120) == 0, drv.communicate()[1].decode()
    driven = json.loads(log.read_text())
    assert driven["steps"] == 400 and not driven["ended_by_sumo"]  # it ran on after the hold
    assert sumo.wait(timeout=30) == 0


def test_a_delete_while_the_owner_holds_the_step_leaves_sumo_running(
        server: Server, tmp_path: Path) -> None:
    """The owner holds the lockstep for 20 s: the delete breaks the held step off after
    2 s instead of waiting (60 s, then killing the worker, which made SUMO end the
    simulation for every client), leaves SUMO and writes the run directory."""
    sumo, drv, log, c, s, t, failed = _held(tmp_path, server, 20.0)
    try:
        t0 = time.monotonic()
        closed = c.delete(s["id"])
        took = time.monotonic() - t0
        assert closed["state"] == "closed" and took < 15.0, took
        t.join(30)
        assert len(failed) == 1 and failed[0].status == 409
        assert "held its step up" in failed[0].message
        _owner_finished(drv, sumo, log)
    finally:
        c.close()
        stop(drv, sumo)
    summary = _complete(server, s["id"], "closed")
    assert 95 <= summary["steps"] <= 101


def test_sigterm_to_a_held_attached_worker_leaves_sumo_running(
        server: Server, tmp_path: Path) -> None:
    """SIGTERM (the server's last resort for a worker that does not answer) breaks the held
    step off too: the worker leaves SUMO, writes its run directory and ends the session as
    closed; SUMO and its owner run on."""
    sumo, drv, log, c, s, t, failed = _held(tmp_path, server, 10.0)
    try:
        os.kill(s["worker_pid"], signal.SIGTERM)
        end = c.wait(lambda st: st["state"] in ("closed", "failed"), timeout=60)
        assert end["state"] == "closed", end
        t.join(30)
        assert len(failed) == 1
        _owner_finished(drv, sumo, log)
    finally:
        c.close()
        stop(drv, sumo)
    _complete(server, s["id"], "SIGTERM")
