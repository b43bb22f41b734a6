"""The co-simulation service against a real ``charsim serve`` process on a free loopback port.

One server (3 session slots) serves most tests; tests that stop or kill a server start
their own. Every server is started in its own process group and killed with it at teardown,
so no worker or SUMO outlives a test.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
import pandas as pd
import pytest
import websockets

from charsim import spaces
from charsim.client import Client, ServiceError
from tests.procs import sumo_on

pytestmark = pytest.mark.slow  # real servers and session workers (~10 min)

STEPS = 240  # [steps] of the sessions below (24 s of simulated time)
BUSY = {"sim.steps": STEPS, "demand.density": 900, "demand.controlled_share": 0.6}  # vehicles (and estimates) early


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, proc: subprocess.Popen, url: str, runs: Path, log: Path,
                 token: str | None) -> None:
        self.proc, self.url, self.runs, self.log, self.token = proc, url, runs, log, token

    def client(self, token: str | None = ...) -> Client:  # type: ignore[assignment]
        return Client(self.url, token=self.token if token is ... else token, timeout=120)


def _env(token: str | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "CHARSIM_TOKEN"}
    if token is not None:
        env["CHARSIM_TOKEN"] = token
    return env


def _descendants(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-e", "-o", "pid=,ppid="], capture_output=True, text=True).stdout
    kids: dict[int, list[int]] = {}
    for line in out.splitlines():
        p, pp = map(int, line.split())
        kids.setdefault(pp, []).append(p)
    found, todo = [], [pid]
    while todo:
        for k in kids.get(todo.pop(), []):
            found.append(k)
            todo.append(k)
    return found


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purposes
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


@contextmanager
def serve(tmp: Path, *args: str, token: str | None = None) -> Iterator[Server]:
    """``charsim serve`` on a free port; always killed (with its process group) at exit."""
    port = _free_port()
    runs = tmp / "runs"
    log = tmp / "server.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "charsim", "serve", "--port", str(port),
                                 "--runs-dir", str(runs), *args], stdout=fh, stderr=subprocess.STDOUT,
                                env=_env(token), start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        end = time.monotonic() + 90
        while True:
            if proc.poll() is not None:
                pytest.fail(f"charsim serve exited with {proc.returncode}:\n{log.read_text()}")
            try:
                h = {"Authorization": f"Bearer {token}"} if token else {}
                if httpx.get(url + "/v1/health", headers=h, timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > end:
                pytest.fail(f"charsim serve did not answer within 90 s:\n{log.read_text()}")
            time.sleep(0.2)
        yield Server(proc, url, runs, log, token)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                pass
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(10)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with serve(tmp_path_factory.mktemp("service"), "--max-sessions", "3") as s:
        yield s


def _collect(client: Client, out: list[dict], n: int, ready: threading.Event, **kw: object) -> threading.Thread:
    def run() -> None:
        it = client.stream(**kw)
        ready.set()
        for fr in it:
            out.append(fr)
            if len(out) >= n:
                break

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


# ---------------------------------------------------------------------- the life of a session
def test_session_lifecycle_step_vehicles_stream_delete(server: Server) -> None:
    with server.client() as c:
        s = c.create("default", overrides={**BUSY, "sim.seed": 5})
        assert s["state"] == "ready" and s["mode"] == "lockstep" and s["total_steps"] == STEPS
        out = c.step(100)
        assert out["step"] == 100 and out["time"] == pytest.approx(10.0)
        assert out["frame"]["step"] == 100 and out["frame"]["dropped"] == 0
        st = c.state()
        assert st["step"] == 100 and st["counts"]["inserted"] > 0

        vehicles = c.vehicles()
        assert len(vehicles) == st["counts"]["vehicles"] > 0
        kinds = {v["kind"] for v in vehicles}
        assert kinds <= {"controlled", "background", "external"} and "controlled" in kinds
        for v in vehicles:
            if v["kind"] == "controlled":
                assert len(v["character"]["c_mu"]) == 3
                assert all(0.0 <= x <= 1.0 for x in v["character"]["c_mu"])
            else:  # no true character; an estimate once observed (observer.targets: all)
                assert v["character"] is None
                assert v["estimate"] is None or len(v["estimate"]["c_mu"]) == 3
            assert v["lane"].startswith(v["edge"]) and v["speed"] >= 0
        est = [v["estimate"] for v in vehicles if v["estimate"]]
        assert est and all(1 <= e["steps"] <= 100 for e in est)

        frames: list[dict] = []
        ready = threading.Event()
        t = _collect(c, frames, 10_000, ready)  # until the end frame
        ready.wait(30)
        time.sleep(1.0)  # the subscription is registered before the steps below
        c.step(STEPS - 100)
        t.join(60)
        assert not t.is_alive()
        assert len(frames) == STEPS - 100  # lockstep: every frame, in order
        assert [f["step"] for f in frames] == list(range(101, STEPS + 1))
        with_est = [f for f in frames if any(v["c_mu_hat"] for v in f["vehicles"])]
        assert len(with_est) >= 100
        v = next(v for f in with_est for v in f["vehicles"] if v["c_mu_hat"])
        assert len(v["c_mu_hat"]) == 3 and v["steps_seen"] >= 1
        assert v["kind"] in ("controlled", "background", "external")  # every vehicle is read
        assert all(f["dropped"] == 0 for f in frames)
        assert c.state()["state"] == "finished"
        with pytest.raises(ServiceError) as err:
            c.step(1)
        assert err.value.status == 409 and "finished" in err.value.message

        run_dir = Path(c.state()["run_dir"])
        gone = c.delete()
        assert gone["state"] == "closed"
    names = {p.name for p in run_dir.iterdir()}
    assert {"config.yaml", "steps.parquet", "vehicles.parquet", "estimates.parquet",
            "summary.json"} <= names and "INCOMPLETE" not in names
    assert json.loads((run_dir / "summary.json").read_text())["steps"] == STEPS


def test_delete_stops_a_long_step_at_its_next_step(server: Server) -> None:
    """A DELETE while a lockstep step of many steps runs stops it there (the step is answered
    409 with how far it got), not after all of them; the subscriber gets its end frame."""
    with server.client() as c:
        sid = c.create("default", overrides={**BUSY, "sim.steps": 100_000})["id"]
        frames: list[dict] = []
        ready = threading.Event()
        t = _collect(c, frames, 100_000, ready)
        ready.wait(30)
        c.wait(lambda st: st["subscribers"] == 1, session=sid, timeout=30)
        answer: list[object] = []

        def long_step() -> None:
            with server.client() as other:
                try:
                    answer.append(other.step(20_000 // 2, session=sid))
                except ServiceError as exc:
                    answer.append(exc)

        stepper = threading.Thread(target=long_step, daemon=True)
        stepper.start()
        c.wait(lambda st: st["step"] >= 50, session=sid, timeout=120)
        gone = c.delete(session=sid)
        stepper.join(60)
        t.join(60)
    assert not stepper.is_alive() and not t.is_alive()
    assert gone["state"] == "closed"
    err = answer[0]
    assert isinstance(err, ServiceError) and err.status == 409, err
    done = int(err.message.split("deleted after ")[1].split()[0])
    assert 50 <= done < 10_000 and "of the 10000 steps asked" in err.message
    assert gone["step"] == done  # nothing ran after the interrupted step
    # every frame up to there, but for those a subscriber that fell behind lost once the
    # delete began (it waits for nobody: the frames the worker had sent ahead drop the
    # oldest of a full queue), each of them counted in "dropped" (CI, 2026-12-25: 30)
    steps = [f["step"] for f in frames]
    assert steps == sorted(set(steps)) and steps[-1] == done
    assert len(steps) + frames[-1]["dropped"] == done
    summary = json.loads((Path(gone["run_dir"]) / "summary.json").read_text())
    assert summary["steps"] == done


def _waiting_cosim(c: Client, port: int) -> str:
    """A session whose SUMO waits (up to 300 s) for a second TraCI client that never comes."""
    sid = c.create("traci", overrides={"sim.num_clients": 2, "sim.traci_port": port,
                                       "sim.client_timeout": 300}, wait=False)["id"]
    end = time.monotonic() + 120
    while not sumo_on(port) and time.monotonic() < end:
        time.sleep(0.2)
    assert sumo_on(port), "the session's SUMO never listened"
    time.sleep(1.0)  # its worker is now blocked in the start, waiting
    return sid


def test_delete_while_waiting_for_cosim_clients_is_prompt_and_stops_sumo(server: Server) -> None:
    """The worker, blocked in its start, read no 'close': the DELETE took 70 s (the close
    timeout), the session ended 'failed', and its SUMO stayed on the port."""
    port = _free_port()
    with server.client() as c:
        sid = _waiting_cosim(c, port)
        t0 = time.monotonic()
        gone = c.delete(session=sid)
        took = time.monotonic() - t0
    assert gone["state"] == "closed" and gone["error"] is None, gone
    assert took < 15.0, took
    end = time.monotonic() + 10
    while sumo_on(port) and time.monotonic() < end:
        time.sleep(0.1)
    assert not sumo_on(port)


def test_a_session_that_fails_to_start_marks_its_run_directory_with_the_reason(
        server: Server) -> None:
    with server.client() as c:
        sid = c.create("traci", overrides={"sim.num_clients": 2, "sim.traci_port": _free_port(),
                                           "sim.client_timeout": 2}, wait=False)["id"]
        s = c.wait(lambda st: st["state"] == "failed", session=sid, timeout=60)
        assert "client" in s["error"], s
        marker = (Path(s["run_dir"]) / "INCOMPLETE").read_text()
        # the marker said "this run has not finished", with the dead worker's pid
        assert marker == f"this run failed before it was saved ({s['error']}): it recorded nothing\n"
        c.delete(session=sid)


def test_a_noisy_sessions_warning_says_what_the_service_can_do(server: Server) -> None:
    """The service names no IIN file: its noise warning points to charsim run --iin, not to
    an option it refuses; the session's state and its summary.json keep the same line."""
    with server.client() as c:
        sid = c.create("default", overrides={"sim.steps": 20, "observer.noise": 0.1})["id"]
        assert c.state(sid)["warnings"] == [
            "observer noise 0.1, but the IIN was trained at noise 0: its accuracy at another "
            "noise can be far below its card's (the service runs its shipped IINs only: train "
            "one at this noise with charsim train iin --noise, and run it with charsim run "
            "--iin)"]
        c.step(20, session=sid)
        st = c.wait(lambda st: st["state"] == "finished", session=sid, timeout=60)
        summary = json.loads((Path(st["run_dir"]) / "summary.json").read_text())
        assert summary["warnings"] == st["warnings"]
        c.delete(session=sid)


def test_three_sessions_one_killed_the_others_finish(server: Server) -> None:
    with server.client() as c:
        ids = [c.create("default", overrides={"sim.steps": 120, "sim.seed": k}, wait=False)["id"]
               for k in range(3)]  # the three workers start at once
        for sid in ids:
            assert c.wait(lambda st: st["state"] != "starting", session=sid)["state"] == "ready"
        assert c.health()["sessions"] == 3
        with pytest.raises(ServiceError) as full:
            c.create("default", wait=False)
        assert full.value.status == 503 and "all 3 session slots" in full.value.message
        assert "(3 ready)" in full.value.message
        victim = c.state(ids[0])
        os.kill(victim["worker_pid"], signal.SIGKILL)
        s = c.wait(lambda st: st["state"] == "failed", session=ids[0], timeout=30)
        assert s["state"] == "failed" and "SIGKILL" in s["error"]
        assert c.health()["sessions"] == 2  # its slot is free
        assert (Path(s["run_dir"]) / "INCOMPLETE").exists()  # marked, not finalised
        for sid in ids[1:]:
            assert c.step(120, session=sid)["step"] == 120
            assert c.state(sid)["state"] == "finished"
        with pytest.raises(ServiceError) as err:
            c.step(1, session=ids[0])
        assert err.value.status == 409
        c.create("default", overrides={"sim.steps": 120})  # the killed one's slot
        with pytest.raises(ServiceError) as full:  # says what holds the slots
            c.create("default", wait=False)
        assert "(2 finished, 1 ready)" in full.value.message
        assert "keeps its slot until it is deleted" in full.value.message
        c.delete()
        for sid in ids:
            c.delete(sid)
        assert c.health()["sessions"] == 0


def test_ended_sessions_leave_no_open_file_in_the_server(server: Server) -> None:
    """A session deleted, or one whose worker died, holds no file descriptor of the API
    process any more: not its pipe, nor the two pipes multiprocessing keeps per spawned
    child until its process object is closed (a server running for weeks ran out)."""
    def fds() -> int:
        """The server's pipes and Unix sockets (a worker's: TCP is the clients')."""
        d = Path(f"/proc/{server.proc.pid}")
        unix = {line.split()[6] for line in (d / "net/unix").read_text().splitlines()[1:]}
        n = 0
        for fd in d.joinpath("fd").iterdir():
            try:
                link = os.readlink(fd)
            except OSError:  # closed meanwhile
                continue
            n += link.startswith("pipe:") or link.startswith("socket:[") and link[8:-1] in unix
        return n

    with server.client() as c:
        def one(killed: bool) -> None:
            s = c.create("default", overrides={"sim.steps": 50})
            c.step(5)
            if killed:
                os.kill(s["worker_pid"], signal.SIGKILL)
                c.wait(lambda st: st["state"] == "failed", timeout=30)
            c.delete()

        one(False)
        one(True)
        before = fds()
        for k in range(4):
            one(killed=k % 2 == 1)
        end = time.monotonic() + 10  # a worker's pipe closes once the loop reads its end
        while fds() > before and time.monotonic() < end:
            time.sleep(0.1)
        assert fds() == before


def test_slow_subscriber_in_realtime_drops_frames_not_steps(server: Server) -> None:
    from websockets.sync.client import connect

    with server.client() as c:
        sid = c.create("default", overrides={"sim.steps": 100_000, "demand.density": 900},
                       mode="realtime", realtime_factor=0)["id"]
        assert c.state()["state"] == "paused"
        c.run()
        time.sleep(1.0)
        a = c.state()
        time.sleep(2.0)
        b = c.state()
        alone = (b["step"] - a["step"]) / 2.0
        # a subscriber that stops reading for a while (4 KiB receive buffer, one frame queued)
        sock = socket.create_connection(("127.0.0.1", int(server.url.rsplit(":", 1)[1])))
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        with connect(c._ws_url(f"/v1/sessions/{sid}/stream"), sock=sock, max_queue=1,
                     max_size=None, ping_interval=None) as ws:
            first = json.loads(ws.recv(timeout=10))
            a = c.state()
            time.sleep(2.0)
            b = c.state()
            with_sub = (b["step"] - a["step"]) / 2.0
            time.sleep(4.0)  # stalled for 6 s in all (the server's keepalive allows 20 s)
            frames = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < 30:
                fr = json.loads(ws.recv(timeout=10))
                frames.append(fr)
                if fr["dropped"]:
                    break
        steps = [f["step"] for f in frames]
        assert frames[-1]["dropped"] > 0
        assert steps == sorted(steps) and len(set(steps)) == len(steps)
        # frames were lost for this subscriber: it saw fewer than the steps that ran
        assert frames[-1]["step"] - first["step"] > len(frames)
        assert frames[-1]["step"] - first["step"] - len(frames) >= frames[-1]["dropped"] - 1
        # the simulation did not wait for the subscriber: its frames were dropped (above),
        # and the session ran on at a rate bounded by the frames' own cost (every step's
        # frame of ~100 vehicles built, encoded and sent or dropped, on 2 shared cores:
        # CI saw 153 against 314 steps/s alone)
        assert with_sub > 0.3 * alone, (alone, with_sub)
        c.pause()
        p = c.state()["step"]
        time.sleep(0.5)
        assert c.state()["step"] == p and c.state()["state"] == "paused"
        with pytest.raises(ServiceError) as err:
            c.step(1)
        assert err.value.status == 409 and "realtime" in err.value.message


# ---------------------------------------------------------------------- bad input
def test_errors_are_json_4xx(server: Server) -> None:
    u = server.url
    r = httpx.get(u + "/v1/sessions/nope")
    assert r.status_code == 404 and r.json() == {"error": "no session 'nope'", "field": "id"}
    assert httpx.get(u + "/v1/nothing").status_code == 404
    r = httpx.post(u + "/v1/sessions", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and "JSON" in r.json()["error"]
    r = httpx.post(u + "/v1/sessions", json={"scenario": "default", "colour": 1})
    assert r.status_code == 422 and r.json()["field"] == "colour"
    r = httpx.post(u + "/v1/sessions", json={"overrides": {"demand.density": -1}})
    assert r.status_code == 422 and r.json()["field"] == "overrides.demand.density"
    assert "-1" in r.json()["error"]
    r = httpx.post(u + "/v1/sessions", json={"scenario": {"sim": {"stepz": 3}}})
    assert r.status_code == 422 and r.json()["field"] == "scenario.sim.stepz"
    r = httpx.post(u + "/v1/sessions", json={"scenario": "nowhere"})
    assert r.status_code == 422 and "default" in r.json()["error"]
    r = httpx.post(u + "/v1/sessions", json={"overrides": {"net": "/etc/passwd"}})
    assert r.status_code == 422 and r.json()["field"] == "overrides.net"
    # named where the request set them, like every other field (they were bare keys)
    r = httpx.post(u + "/v1/sessions", json={"overrides": {"inference.model": "runs/iin"}})
    assert r.status_code == 422 and r.json()["field"] == "overrides.inference.model", r.text
    r = httpx.post(u + "/v1/sessions", json={"scenario": {"sim": {"gui": True, "backend": "traci"}}})
    assert r.status_code == 422 and r.json()["field"] == "scenario.sim.gui", r.text
    r = httpx.post(u + "/v1/sessions/x/step", json={"steps": 0})
    assert r.status_code == 422 and r.json()["field"] == "steps"
    big = json.dumps({"trajectories": [{"id": "a", "pairs": [[0.0] * 22] * 12000}]}).encode()
    assert len(big) > 1 << 20
    r = httpx.post(u + "/v1/infer", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "bytes" in r.json()["error"]
    # chunked: no Content-Length, counted as it arrives
    r = httpx.post(u + "/v1/infer", content=iter([big[:600_000], big[600_000:]]),
                   headers={"content-type": "application/json"})
    assert r.status_code == 413
    r = httpx.post(u + "/v1/infer", json={"trajectories": [{"id": "a", "pairs": [[0.0] * 21]}]},
                   timeout=60)
    assert r.status_code == 422 and r.json()["field"] == "trajectories.0.pairs.0"
    for bad in (1e300, -1e39):  # no float32 holds them: they would be read as inf
        pairs = [[0.0] * 22, [0.0] * 21 + [bad]]
        r = httpx.post(u + "/v1/infer", content=json.dumps({"trajectories": [
            {"id": "a", "pairs": pairs}]}), headers={"content-type": "application/json"},
            timeout=60)
        assert r.status_code == 422 and "pairs.1" in r.json()["error"], r.text
        assert "beyond float32's range" in r.json()["error"]
    assert httpx.get(u + "/v1/health").json()["sessions"] == 0  # nothing was started


@pytest.mark.parametrize(("body", "field", "needle"), [
    # a whole section overridden may not reach a file on the server either
    ({"overrides": {"control": {"model": "/etc/passwd", "controller": "policy"}}},
     "overrides.control", "sets control.model"),
    ({"overrides": {"sim": {"gui": True, "backend": "traci"}}}, "overrides.sim", "sim.gui=true"),
    ({"overrides": {"sim": 5}}, "overrides.sim", "valid dictionary"),
    ({"overrides": {"inference": None}}, "overrides.inference", "valid dictionary"),
    # refused here, not by a worker started for nothing
    ({"overrides": {"control.controller": "nope"}}, "overrides.control.controller", "valid: idm"),
    ({"overrides": {"sim.step_length": 1e-300}}, "overrides.sim.step_length", "0.001"),
    ({"overrides": {"sim.time_to_teleport": 1e300}}, "overrides.sim.time_to_teleport", "less than"),
    ({"overrides": {"sim.client_timeout": 1e300}}, "overrides.sim.client_timeout", "less than"),
    ({"overrides": {"observer.sensing_range": 1e308}}, "overrides.observer.sensing_range", "less than"),
    ({"overrides": {"inference.window": 50}}, "overrides.inference.window", "latest output"),
    ({"realtime_factor": "NaN"}, "realtime_factor", "need a finite number"),
    ({"scenario": 5}, "scenario", "valid"),
])
def test_more_bad_sessions_are_422_naming_the_field(server: Server, body: dict, field: str,
                                                    needle: str) -> None:
    with httpx.Client(timeout=60) as h:
        r = h.post(server.url + "/v1/sessions", json=body)
        assert r.status_code == 422 and r.json()["field"] == field, r.text
        assert needle in r.json()["error"], r.text
        assert h.get(server.url + "/v1/health").json()["status"] == "ok"  # the connection lives
    r = httpx.post(server.url + "/v1/sessions", content=b"", headers={"content-type": "application/json"})
    assert r.status_code == 422 and "needs a JSON body" in r.json()["error"]


def test_bad_inference_input_is_422_and_a_binary_frame_is_told_why(server: Server) -> None:
    from websockets.sync.client import connect

    with httpx.Client(timeout=60) as h:
        for steps in ([2**63], [10**30], [-1]):
            r = h.post(server.url + "/v1/infer", json={"trajectories": [
                {"id": "a", "pairs": [[0.1] * 22], "steps": steps}]})
            assert r.status_code == 422 and r.json()["field"] == "trajectories.0.steps.0", r.text
        r = h.post(server.url + "/v1/sessions/x/step", json={"steps": True})
        assert r.status_code == 422 and r.json()["field"] == "steps", r.text
    ws_url = server.url.replace("http", "ws", 1)
    with connect(ws_url + "/v1/infer/stream", open_timeout=30) as ws:
        ws.send(b'{"step": 5, "rows": []}')
        assert "binary frame" in json.loads(ws.recv(timeout=60))["error"]
        ws.send(json.dumps({"step": 5, "rows": []}))  # and the connection goes on
        assert json.loads(ws.recv(timeout=60)) == {"step": 5, "estimates": []}
    with server.client() as c:
        sid = c.create("default", overrides={"sim.steps": 50})["id"]
        with connect(ws_url + f"/v1/sessions/{sid}/stream?every=%C2%B2", open_timeout=30) as ws:
            end = json.loads(ws.recv(timeout=30))
        assert end["end"] is True and end["field"] == "every", end


def test_a_bad_stream_request_is_told_why(server: Server) -> None:
    """A refused stream is accepted, told why in its end frame (naming the field) and closed
    with 1008, not refused at the handshake with a bare 403."""
    from websockets.sync.client import connect

    with server.client() as c:
        sid = c.create("default", overrides={"sim.steps": 50})["id"]
        ws_url = server.url.replace("http", "ws", 1) + f"/v1/sessions/{sid}/stream"
        for every in ("0", "-3", "abc", "100001", "2.5", ""):
            with connect(f"{ws_url}?every={every}", open_timeout=30) as ws:
                end = json.loads(ws.recv(timeout=30))
                with pytest.raises(websockets.ConnectionClosed) as closed:
                    ws.recv(timeout=30)
            assert end["end"] is True and end["field"] == "every", every
            assert f"every={every!r}" in end["error"] and "1 to 100000" in end["error"]
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
        with pytest.raises(ServiceError) as err:
            next(c.stream(every=0))
        assert err.value.status == 422 and err.value.field == "every"
        with pytest.raises(ServiceError) as err:
            next(c.stream(session="nope"))
        assert err.value.status == 404 and "no session 'nope'" in err.value.message
        # a good stride still streams
        out = c.step(10)
        assert out["step"] == 10 and c.state()["state"] == "ready"


def test_every_form_of_a_step_request_answers_as_the_route_does(server: Server) -> None:
    # the plain forms take the fast path (charsim.service.app.LockstepFastPath), the others
    # FastAPI's route: the same answers and errors either way
    from charsim.service.models import StepOut

    with server.client() as c:
        sid = c.create("default", overrides={**BUSY, "sim.seed": 2})["id"]
        u = f"{server.url}/v1/sessions/{sid}/step"
        with httpx.Client(timeout=60) as h:
            step = 0
            for kw, n in [({}, 1), ({"json": {}}, 1), ({"json": {"steps": 3}}, 3),
                          ({"json": {"steps": "2"}}, 2), ({"json": {"steps": 2.0}}, 2)]:
                r = h.post(u, **kw)
                step += n
                assert r.status_code == 200, (kw, r.text)
                assert r.headers["content-type"] == "application/json"
                out = StepOut.model_validate(r.json())
                assert out.step == step == out.frame.step and out.frame.dropped == 0
                assert out.time == pytest.approx(0.1 * step)
            for body, field in [({"steps": 0}, "steps"), ({"steps": 10_001}, "steps"),
                                ({"steps": 2, "extra": 1}, "extra"), ({"steps": [1]}, "steps")]:
                r = h.post(u, json=body)
                assert r.status_code == 422 and r.json()["field"] == field, (body, r.text)
            r = h.post(u, content=b"{not json", headers={"content-type": "application/json"})
            assert r.status_code == 422 and "JSON" in r.json()["error"]
            r = h.post(f"{server.url}/v1/sessions/nope/step", json={"steps": 1})
            assert r.status_code == 404 and r.json()["field"] == "id"
            assert c.state()["step"] == step  # no refused request stepped it
            c.step(STEPS - step)
            r = h.post(u, json={"steps": 1})  # finished: the session's own 409, as JSON
            assert r.status_code == 409 and "finished" in r.json()["error"]


def test_plain_step_bodies() -> None:
    from charsim.service.app import _plain_steps

    js = b"application/json"
    assert _plain_steps(None, b"") == 1 and _plain_steps(js, b"  ") == 1
    assert _plain_steps(js, b'{"steps": 7}') == 7 and _plain_steps(js, b"{}") == 1
    assert _plain_steps(b"application/json; charset=utf-8", b'{"steps":10000}') == 10_000
    for body in (b'{"steps": 0}', b'{"steps": 10001}', b'{"steps": true}', b'{"steps": "7"}',
                 b'{"steps": 7.0}', b'{"steps": 7, "x": 1}', b"[7]", b"7", b"{bad"):
        assert _plain_steps(js, body) is None, body
    assert _plain_steps(b"text/plain", b'{"steps": 7}') is None
    assert _plain_steps(None, b'{"steps": 7}') is None


def test_the_loops_pipe_reads_and_writes_multiprocessings_bytes() -> None:
    """A process worker's pipe, read by the event loop: the worker's ``Connection.send``
    bytes, cut anywhere (a header too), give back its messages in order, in batches; what
    the loop sends, a ``Connection.recv`` reads; a message past 2 GiB's header is parsed."""
    import multiprocessing as mp
    import struct

    from charsim.service.manager import _PipeProtocol

    frame = json.dumps({"vehicles": [{"id": f"v{i}", "x": i / 7} for i in range(400)]})
    msgs = [("status", {"step": 3}), ("frames", [(frame, 4), (frame, 5)]), ("reply", 1, True, None),
            ("frames", [("{}", 6)]), ("reply", 2, False, "x" * 70_000)]
    worker_end, api_end = mp.Pipe(duplex=True)
    sender = threading.Thread(target=lambda: [worker_end.send(m) for m in msgs])
    sender.start()
    raw = b""
    while api_end.poll(2.0):  # until 2 s without a byte (the sender is done)
        raw += os.read(api_end.fileno(), 1 << 16)
    sender.join()
    got: list[list[tuple]] = []
    lost: list[bool] = []
    rng = np.random.default_rng(0)
    for cut_at in (1, 3, 4, 5, 17, 4096, 0):  # 0: all the bytes at once
        proto = _PipeProtocol(got.append, lambda: lost.append(True))
        got.clear()
        pos = 0
        while pos < len(raw):
            k = int(rng.integers(1, cut_at + 1)) if cut_at else len(raw)
            proto.data_received(raw[pos:pos + k])
            pos += k
        assert [m for batch in got for m in batch] == msgs, cut_at
        assert not proto.buf
    assert len(got) == 1  # all at once: one batch

    class Sink:
        data = b""

        def write(self, b: bytes) -> None:
            self.data += b

        def is_closing(self) -> bool:
            return False

    proto = _PipeProtocol(got.append, lambda: None)
    proto.transport = Sink()  # type: ignore[assignment]
    cmds = [("step", 7, 10), ("subscribers", 2), ("close", 8)]
    for c in cmds:
        proto.send(c)
    os.write(api_end.fileno(), proto.transport.data)  # type: ignore[union-attr]
    assert [worker_end.recv() for _ in cmds] == cmds

    import pickle

    body = pickle.dumps(("status", {"step": 9}))
    got.clear()
    proto = _PipeProtocol(got.append, lambda: None)
    proto.data_received(struct.pack("!i", -1) + struct.pack("!Q", len(body))[:5])
    assert not got
    proto.data_received(struct.pack("!Q", len(body))[5:] + body)
    assert got == [[("status", {"step": 9})]]
    worker_end.close()
    api_end.close()


def test_a_forgotten_session_is_freed_without_the_cycle_collector(tmp_path: Path) -> None:
    """Once deleted and forgotten (``keep_ended``), nothing holds a session: its handle,
    worker and pipe go when the last reference does, not when the cycle collector runs."""
    import asyncio
    import gc
    import weakref

    from charsim.config import example_scenarios, load_config, override
    from charsim.service.manager import SessionManager

    cfg = override(load_config(example_scenarios()["default"]), **{"sim.steps": 50})
    refs: list[weakref.ref] = []

    async def run() -> None:
        m = SessionManager(max_sessions=1, runs_dir=tmp_path / "runs", keep_ended=0)
        await m.startup()
        for _ in range(2):
            h = await m.create(cfg.model_dump(mode="json"), "lockstep", 1.0)
            await h.request("step", 5)
            await m.delete(h.id)
            refs.append(weakref.ref(h))
            refs.append(weakref.ref(h.worker))
            del h
        await asyncio.sleep(0.5)  # the pipes' ends read by the loop
        assert not m.sessions
        await m.shutdown()

    gc.collect()
    gc.disable()
    try:
        asyncio.run(run())
        assert [r() for r in refs] == [None] * 4
    finally:
        gc.enable()


def test_the_clients_messages_are_jsons_text_or_equal_to_it() -> None:
    """The infer stream's messages go as orjson's text, which loads to json's values, and
    as json's own text where orjson would write something else (NaN, which the service
    names as not finite instead of as null; a null of the message's; an integer past 64
    bits)."""
    from charsim.client import _dumps

    rng = np.random.default_rng(1)
    msg = {"step": 3, "rows": [{"id": f"v{i}", "o": rng.normal(size=20).tolist(),
                                "a": [1e-300, -2.5e17], "decision": True} for i in range(50)],
           "done": ["w"]}
    text = _dumps(msg)
    assert isinstance(text, str) and json.loads(text) == msg and text != json.dumps(msg)
    for other in ({**msg, "rows": [{**msg["rows"][0], "o": [float("nan")] * 20}]},
                  {**msg, "rows": [{**msg["rows"][0], "decision": None}]},
                  {**msg, "step": 2**70}):
        assert _dumps(other) == json.dumps(other)
    with pytest.raises(TypeError):  # as json.dumps: a NumPy scalar is the caller's to convert
        _dumps({"step": np.int64(3), "rows": [], "done": []})


def test_the_images_healthcheck_command_works(server: Server) -> None:
    text = (Path(__file__).resolve().parents[1] / "docker" / "Dockerfile").read_text()
    cmd = json.loads(text.split("HEALTHCHECK", 1)[1].split("CMD", 1)[1].split("\n\n")[0]
                     .replace("\\\n", " "))
    port = server.url.rsplit(":", 1)[1]
    cmd = [sys.executable if c == "python" else c.replace(":8000/", f":{port}/") for c in cmd]
    assert subprocess.run(cmd, env=_env(None), timeout=30).returncode == 0
    dead = [c.replace(f":{port}/", f":{_free_port()}/") for c in cmd]
    assert subprocess.run(dead, env=_env(None), capture_output=True, timeout=30).returncode != 0


def test_no_libsumo_in_the_api_process(server: Server) -> None:
    # the module server has run sessions by now; its own address space never mapped libsumo
    maps = Path(f"/proc/{server.proc.pid}/maps").read_text()
    assert "_libsumo" not in maps and "libsumo" not in maps
    code = ("import sys\nfrom charsim.service.app import create_app\nimport charsim.client\n"
            "import charsim.service.worker, charsim.service.inference\ncreate_app()\n"
            "print(sorted(m for m in ('libsumo', 'traci', 'charsim.session') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# ---------------------------------------------------------------------- inference
def _dataset(path: Path, lengths: list[int], seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = sum(lengths)
    d: dict[str, object] = {
        "traj_id": np.repeat(np.arange(len(lengths)), lengths),
        "step": np.concatenate([np.arange(7 * k, 7 * k + n) for k, n in enumerate(lengths)]),
        "vehicle_id": np.repeat([f"rl_{k}" for k in range(len(lengths))], lengths),
    }
    for j in range(1, 4):
        d[f"c_mu_{j}"] = np.repeat(rng.uniform(0, 1, len(lengths)), lengths)
        d[f"c_sigma_{j}"] = np.repeat(rng.uniform(0, 0.2, len(lengths)), lengths)
    obs = rng.uniform(spaces.OBS_LOW, spaces.OBS_HIGH, size=(rows, spaces.OBS_DIM))
    act = rng.uniform(-1, 1, size=(rows, spaces.ACTION_DIM))
    for j in range(spaces.OBS_DIM):
        d[f"obs_{j}"] = obs[:, j].astype(np.float32)
    for j in range(spaces.ACTION_DIM):
        d[f"act_{j}"] = act[:, j].astype(np.float32)
    df = pd.DataFrame(d)
    df.to_parquet(path, index=False)
    return df


def test_infer_equals_charsim_infer(server: Server, tmp_path: Path) -> None:
    df = _dataset(tmp_path / "data.parquet", [30, 55, 12])
    subprocess.run([sys.executable, "-m", "charsim", "infer", "--data", str(tmp_path / "data.parquet"),
                    "--out", str(tmp_path / "est.parquet")], check=True, capture_output=True)
    ref = pd.read_parquet(tmp_path / "est.parquet")
    obs_c = [f"obs_{j}" for j in range(spaces.OBS_DIM)]
    act_c = [f"act_{j}" for j in range(spaces.ACTION_DIM)]
    trajs = [{"id": str(tid), "pairs": g[obs_c + act_c].to_numpy().tolist(),
              "steps": g["step"].tolist()} for tid, g in df.groupby("traj_id")]
    with server.client() as c:
        got = c.infer(trajs, every_step=True)
    hat = [f"c_mu_hat_{j}" for j in range(1, 4)] + [f"c_sigma_hat_{j}" for j in range(1, 4)]
    for e in got:
        mine = np.asarray(e["per_step"])
        theirs = ref[ref.traj_id == int(e["id"])].sort_values("step")[hat].to_numpy()
        assert mine.shape == theirs.shape
        np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-9)
        np.testing.assert_allclose(e["c_mu_hat"] + e["c_sigma_hat"], theirs[-1], atol=1e-9)
        assert e["steps"] == len(theirs)


def test_infer_stream_in_bfloat16_is_close_to_float32_and_a_bad_precision_is_named(
        server: Server) -> None:
    """``?precision=bfloat16``: 100 vehicles' estimates (big enough products to run in
    bfloat16) within 0.02 of float32's, not equal to them; an unknown precision or model is
    refused naming the field (the client raises the server's reason)."""
    rng = np.random.default_rng(4)
    lo, hi = np.asarray(spaces.OBS_LOW), np.asarray(spaces.OBS_HIGH)
    o = rng.uniform(lo, hi, size=(8, 100, spaces.OBS_DIM))
    a = rng.uniform(-1, 1, size=(8, 100, spaces.ACTION_DIM))
    got = {}
    with server.client() as c:
        for precision in ("float32", "bfloat16"):
            with c.infer_stream(precision=precision) as s:
                for k in range(8):
                    est = s.push(k, [{"id": str(i), "o": o[k, i], "a": a[k, i]} for i in range(100)])
            got[precision] = np.asarray([e["c_mu_hat"] + e["c_sigma_hat"] for e in est])
        diff = np.abs(got["bfloat16"] - got["float32"])
        assert 0 < diff.max() < 0.02, diff.max()
        with pytest.raises(ServiceError) as e, c.infer_stream(precision="float16") as s:
            s.push(0, [{"id": "0", "o": o[0, 0], "a": a[0, 0]}])
        assert e.value.field == "precision" and "valid: float32, bfloat16" in str(e.value)
        with pytest.raises(ServiceError) as e, c.infer_stream(model="gru") as s:
            s.push(0, [{"id": "0", "o": o[0, 0], "a": a[0, 0]}])
        assert e.value.field == "model" and "valid: lstm, ff" in str(e.value)


def test_the_services_precisions_are_the_kernels() -> None:
    from charsim.iin.kernel import PRECISIONS
    from charsim.service.app import INFER_PRECISIONS

    assert INFER_PRECISIONS == PRECISIONS


def test_the_serve_commands_defaults_are_the_services() -> None:
    from charsim.cli import serve as cli_serve
    from charsim.service import manager

    assert cli_serve.STREAM_TIMEOUT_S == manager.SLOW_SUBSCRIBER_S
    assert cli_serve.KEEP_ENDED == manager.KEEP_ENDED


def test_infer_stream_keeps_one_state_per_id(server: Server, tmp_path: Path) -> None:
    df = _dataset(tmp_path / "d.parquet", [40, 40])
    obs_c = [f"obs_{j}" for j in range(spaces.OBS_DIM)]
    act_c = [f"act_{j}" for j in range(spaces.ACTION_DIM)]
    with server.client() as c:
        batch = c.infer([{"id": str(t), "pairs": g[obs_c + act_c].to_numpy().tolist(),
                          "steps": list(range(40))} for t, g in df.groupby("traj_id")],
                        every_step=True)
        a = df[df.traj_id == 0][obs_c + act_c].to_numpy()
        b = df[df.traj_id == 1][obs_c + act_c].to_numpy()
        with c.infer_stream() as s:
            for k in range(40):
                rows = [{"id": "0", "o": a[k, :20], "a": a[k, 20:]}]
                if k >= 10:  # vehicle 1 joins later: its own fresh state
                    rows.append({"id": "1", "o": b[k - 10, :20], "a": b[k - 10, 20:]})
                est = s.push(k, rows)
                assert [e["id"] for e in est] == [r["id"] for r in rows]
            assert est[0]["steps"] == 40 and est[1]["steps"] == 30
            with pytest.raises(ServiceError):
                s.push(40, [{"id": "0", "o": [0.0] * 3, "a": [0.0, 0.0]}])
            with pytest.raises(ServiceError, match="rows.0.o.0: Input should be a finite number"):
                s.push(40, [{"id": "0", "o": [float("nan")] * 20, "a": [0.0, 0.0]}])
    np.testing.assert_allclose(est[0]["c_mu_hat"] + est[0]["c_sigma_hat"],
                               batch[0]["per_step"][39], atol=1e-5)
    # vehicle 1's stream started at step 10, so its decision schedule differs from the batch
    # call's (steps 0..29); the per-step estimates stay close
    assert np.allclose(est[1]["c_mu_hat"], batch[1]["per_step"][29][:3], atol=0.2)


# ---------------------------------------------------------------------- the same as charsim run
def test_service_session_equals_charsim_run(server: Server, tmp_path: Path) -> None:
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "charsim", "run", "--steps", "200", "--seed", "3",
                            "--out", str(out), "-q"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        with server.client() as c:
            c.create("default", overrides={"sim.steps": 200, "sim.seed": 3})
            c.step(150)
            c.step(50)
            run_dir = Path(c.state()["run_dir"])
            assert c.state()["state"] == "finished"
        assert run.wait(300) == 0, run.stderr.read().decode() if run.stderr else ""
    finally:
        if run.poll() is None:
            run.kill()
    for name in ("steps.parquet", "vehicles.parquet", "estimates.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(run_dir / name), pd.read_parquet(out / name))
    assert (run_dir / "config.yaml").read_text() == (out / "config.yaml").read_text()
    assert len(pd.read_parquet(out / "estimates.parquet")) > 0


def test_a_server_forgets_the_longest_ended_sessions_beyond_keep_ended(tmp_path: Path) -> None:
    """``--keep-ended 1``: of three sessions deleted in turn only the last is still listed;
    the others answer 404 and keep their run directories. A finished session holds its slot
    and stays until it is deleted."""
    with serve(tmp_path, "--max-sessions", "2", "--keep-ended", "1") as srv, srv.client() as c:
        ids = []
        for _ in range(3):
            sid = c.create("default", overrides={"sim.steps": 20})["id"]
            ids.append(sid)
            c.step(5, session=sid)
            c.delete(sid)
        listed = {s["id"]: s["state"] for s in c.sessions()}
        assert listed == {ids[2]: "closed"}
        for sid in ids[:2]:
            with pytest.raises(ServiceError) as e:
                c.state(sid)
            assert e.value.status == 404
        for sid in ids:
            assert (srv.runs / sid / "summary.json").is_file()
        done = c.create("default", overrides={"sim.steps": 20})["id"]
        c.step(20, session=done)
        assert c.state(done)["state"] == "finished"
        other = c.create("default", overrides={"sim.steps": 20})["id"]
        c.delete(other)  # ends after `done`, which is finished and still holds its slot
        assert {s["id"]: s["state"] for s in c.sessions()} == {done: "finished", other: "closed"}


# ---------------------------------------------------------------------- auth and binding
@pytest.mark.parametrize(("args", "needle"), [
    (["--host", "0.0.0.0"], "token"),
    (["--host", "192.168.1.7"], "token"),
    (["--port", "70000"], "0..65535"),
    (["--max-sessions", "0"], ">= 1"),
    (["--backend", "k8s"], "process, ray"),
    (["--log-level", "loud"], "valid"),
    (["--keep-ended", "-1"], "--keep-ended -1; need a number of sessions >= 0"),
    (["--runs-dir", str(Path(__file__).resolve())], "is a file; need a directory"),
    (["--runs-dir", str(Path(__file__).resolve() / "runs")], "cannot create it"),
])
def test_bad_serve_options_are_one_error_line(args: list[str], needle: str) -> None:
    res = subprocess.run([sys.executable, "-m", "charsim", "serve", *args], capture_output=True,
                         text=True, env=_env(None), timeout=60)
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], res.stderr


def test_token_is_required_everywhere(tmp_path: Path) -> None:
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    with serve(tmp_path, "--max-sessions", "1", token="s3cret") as srv:
        u = srv.url
        assert httpx.get(u + "/v1/health").status_code == 401
        assert httpx.get(u + "/v1/health", headers={"Authorization": "Bearer wrong"}).status_code == 401
        r = httpx.get(u + "/v1/health", headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 200 and r.json()["max_sessions"] == 1
        assert httpx.get(u + "/v1/sessions").json()["error"].startswith("missing or wrong token")
        assert httpx.get(u + "/v1/sessions?token=s3cret").status_code == 401  # API: header only
        assert httpx.get(u + "/?token=s3cret").status_code == 200  # pages take ?token=
        assert httpx.get(u + "/").status_code == 401
        assert httpx.get(u + "/openapi.json").status_code == 200  # the schema holds no data
        ws_url = u.replace("http", "ws") + "/v1/sessions/none/stream"
        with pytest.raises(InvalidStatus) as err:
            connect(ws_url, open_timeout=10)
        assert err.value.response.status_code in (401, 403)
        with connect(ws_url + "?token=s3cret", open_timeout=10) as ws:
            assert json.loads(ws.recv(timeout=10))["end"] is True
        with connect(ws_url, additional_headers={"Authorization": "Bearer s3cret"}) as ws:
            assert json.loads(ws.recv(timeout=10))["end"] is True
        with Client(u, token="s3cret") as c:
            assert c.health()["status"] == "ok"
        with Client(u) as c, pytest.raises(ServiceError) as e:
            c.health()
        assert e.value.status == 401
        with Client(u, token="wrong") as c:  # the WebSockets say it as the HTTP calls do
            for opened in (lambda: next(c.stream(session="none")), lambda: c.infer_stream()):
                with pytest.raises(ServiceError) as e:
                    opened()
                assert e.value.status == 401 and "token" in e.value.message
        # reachable from other machines: no co-simulation session without --allow-cosim
        r = httpx.post(u + "/v1/sessions", headers={"Authorization": "Bearer s3cret"},
                       json={"overrides": {"sim.backend": "traci", "sim.num_clients": 2,
                                           "sim.traci_port": _free_port()}})
        assert r.status_code == 200 or r.status_code == 201, r.text  # loopback: allowed
        httpx.delete(u + f"/v1/sessions/{r.json()['id']}", headers={"Authorization": "Bearer s3cret"},
                     timeout=60)


def test_a_server_for_other_machines_takes_no_cosim_session_unless_allowed(tmp_path: Path) -> None:
    from charsim.service import models as m
    from charsim.service.app import resolve_scenario
    from charsim.service.manager import ServiceError as Refused

    body = m.SessionCreate.model_validate({"overrides": {"sim": {
        "backend": "traci", "num_clients": 2, "traci_port": 30011}}})
    with pytest.raises(Refused) as err:
        resolve_scenario(body, allow_cosim=False)
    assert err.value.status == 422 and err.value.field == "overrides.sim"
    assert "overrides.sim: sim.num_clients=2: this server takes no co-simulation sessions" in str(err.value)
    assert "--allow-cosim" in str(err.value)
    assert resolve_scenario(body, allow_cosim=True)["sim"]["num_clients"] == 2
    # and charsim serve decides it from --host: a non-loopback host needs the flag
    env = _env("s3cret")
    out = subprocess.run([sys.executable, "-m", "charsim", "serve", "--help"], env=env,
                         capture_output=True, text=True, timeout=60).stdout
    assert "--allow-cosim" in out


# ---------------------------------------------------------------------- nothing left behind
def test_ctrl_c_closes_every_session_and_leaves_no_child(tmp_path: Path) -> None:
    with serve(tmp_path, "--max-sessions", "2") as srv:
        c = srv.client()
        b = c.create("default", overrides={**BUSY, "sim.steps": 100_000}, mode="realtime",
                     realtime_factor=0, wait=False)["id"]
        a = c.create("default", overrides={**BUSY, "sim.steps": 500})["id"]
        c.step(100)
        c.wait(lambda st: st["state"] != "starting", session=b)
        c.run(session=b)
        time.sleep(1.0)
        c.close(delete=False)  # leave them to the server's shutdown
        kids = _descendants(srv.proc.pid)
        assert len(kids) >= 2
        os.killpg(srv.proc.pid, signal.SIGINT)  # Ctrl-C: the whole process group gets it
        assert srv.proc.wait(90) == 130, srv.log.read_text()
        assert "every session closed" in srv.log.read_text()
        end = time.monotonic() + 10
        while any(_alive(k) for k in kids) and time.monotonic() < end:
            time.sleep(0.2)
        assert not [k for k in kids if _alive(k)]
        for sid, steps in ((a, 100), (b, None)):
            d = srv.runs / sid
            assert not (d / "INCOMPLETE").exists(), sid
            summary = json.loads((d / "summary.json").read_text())
            assert summary["steps"] > 0 and (steps is None or summary["steps"] == steps)
            rows = pd.read_parquet(d / "steps.parquet")
            assert rows.empty or rows["step"].max() < summary["steps"]
        assert len(pd.read_parquet(srv.runs / a / "steps.parquet")) > 0


def _reads_nothing(c: Client, sid: str, port: int):  # noqa: ANN202
    """A stream client that never reads (4 KiB receive buffer): lockstep frames pile up."""
    from websockets.sync.client import connect

    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    ws = connect(c._ws_url(f"/v1/sessions/{sid}/stream"), sock=sock, max_queue=1,
                 max_size=None, ping_interval=None)
    return ws.__enter__()  # closed by the test (entered: no legacy-use warning)


def test_a_stream_client_that_reads_nothing_holds_up_neither_steps_nor_delete_nor_shutdown(
        tmp_path: Path) -> None:
    with serve(tmp_path, "--max-sessions", "2", "--stream-timeout", "15") as srv:
        port = int(srv.url.rsplit(":", 1)[1])
        c = srv.client()
        # 1. the stepping waits for it at most --stream-timeout, then drops it
        a = c.create("default", overrides={**BUSY, "sim.steps": 3000})["id"]
        ws = _reads_nothing(c, a, port)
        c.wait(lambda st: st["subscribers"] == 1, session=a)
        t0 = time.monotonic()
        assert c.step(600, session=a)["step"] == 600
        assert time.monotonic() - t0 >= 14.0  # it did wait for the subscriber
        assert c.state(session=a)["subscribers"] == 0
        assert srv.log.read_text().count("read no frame for 15 s: dropped") == 1
        ws.close()
        # 2. a delete frees the stalled step at once and finalises the run directory
        b, ws, stepper = _a_stalled_step(c, srv, port)
        t0 = time.monotonic()
        c.delete(session=b)
        took = time.monotonic() - t0
        assert took < 14.0, took  # not the stream timeout's drop: the delete itself
        stepper.join(30)
        assert not stepper.is_alive()
        assert (srv.runs / b / "summary.json").is_file()
        assert not (srv.runs / b / "INCOMPLETE").exists()
        assert srv.log.read_text().count("dropped") == 1
        ws.close()
        # 3. Ctrl-C with such a client on a stalled session: prompt, and finalised
        d, ws, stepper = _a_stalled_step(c, srv, port)
        c.close(delete=False)
        t0 = time.monotonic()
        os.killpg(srv.proc.pid, signal.SIGINT)
        assert srv.proc.wait(60) == 130, srv.log.read_text()
        assert time.monotonic() - t0 < 14.0, srv.log.read_text()
        assert "every session closed and its run directory finalised" in srv.log.read_text()
        assert (srv.runs / d / "summary.json").is_file()
        assert not (srv.runs / d / "INCOMPLETE").exists()
        try:
            ws.close()
        except Exception:  # noqa: BLE001 - the server is gone
            pass


def _a_stalled_step(c: Client, srv: Server, port: int):  # noqa: ANN202
    """A lockstep session, a stream client on it that reads nothing, and a long step (in a
    thread) stalled on that client by the time this returns."""
    sid = c.create("default", overrides={**BUSY, "sim.steps": 3000})["id"]
    ws = _reads_nothing(c, sid, port)
    c.wait(lambda st: st["subscribers"] == 1, session=sid)
    stepper = threading.Thread(target=lambda: _step_quietly(srv, sid), daemon=True)
    stepper.start()
    c.wait(lambda st: st["step"] > 0, session=sid)
    time.sleep(1.0)  # stalled on the subscriber by now
    return sid, ws, stepper


def _step_quietly(srv: Server, sid: str) -> None:
    """A long lockstep step (its 409 when the session is deleted under it is expected)."""
    with srv.client() as c2:
        try:
            c2.step(2500, session=sid)
        except (ServiceError, OSError):
            pass
        except Exception:  # noqa: BLE001 - the server stopping under the request
            pass


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_shutdown_sends_every_stream_its_end_frame(tmp_path: Path, sig: signal.Signals) -> None:
    """Ctrl-C or SIGTERM: the sessions close before the connections, so a subscriber reads
    the final ``{"end": true, "state": "closed"}`` (not only a close code 1012)."""
    with serve(tmp_path, "--max-sessions", "1") as srv:
        c = srv.client()
        c.create("default", overrides={**BUSY, "sim.steps": 100_000}, mode="realtime",
                 realtime_factor=0)
        c.run()
        frames: list[dict] = []
        ready = threading.Event()
        t = _collect(c, frames, 10**9, ready, every=20, include_end=True)
        ready.wait(30)
        c.wait(lambda st: st["subscribers"] == 1 and st["step"] >= 200)
        end = time.monotonic() + 30
        while not frames and time.monotonic() < end:
            time.sleep(0.1)
        c.close(delete=False)
        srv.proc.send_signal(sig)
        t.join(60)
        srv.proc.wait(60)
    assert not t.is_alive()
    assert len(frames) >= 2 and "vehicles" in frames[0]
    assert frames[-1] == {"end": True, "state": "closed", "error": None}


def test_sigkill_of_the_server_leaves_no_worker(tmp_path: Path) -> None:
    """...nor the SUMO of a co-simulation session still waiting for its clients (the worker
    exited, its SUMO stayed on the port)."""
    port = _free_port()
    with serve(tmp_path, "--max-sessions", "2") as srv:
        c = srv.client()
        _waiting_cosim(c, port)
        sid = c.create("default", overrides={"sim.steps": 100_000}, mode="realtime",
                       realtime_factor=0)["id"]
        c.run(session=sid)
        c.close(delete=False)
        kids = _descendants(srv.proc.pid)
        assert kids
        srv.proc.kill()
        srv.proc.wait(10)
        end = time.monotonic() + 30
        while (any(_alive(k) for k in kids) or sumo_on(port)) and time.monotonic() < end:
            time.sleep(0.2)
        assert not [k for k in kids if _alive(k)]
        assert not sumo_on(port)


# ---------------------------------------------------------------------- the web view
CHROMIUM = next((p for p in ("/usr/bin/chromium", "/usr/bin/chromium-browser") if Path(p).exists()), None)
CHROMEDRIVER = next((p for p in ("/usr/bin/chromedriver",) if Path(p).exists()), None)


@pytest.mark.skipif(CHROMIUM is None or CHROMEDRIVER is None,
                    reason="needs Debian's chromium and chromium-driver (apt-get install chromium "
                    "chromium-driver; make test installs them as root)")
def test_web_view_in_headless_chromium(server: Server, tmp_path: Path) -> None:
    selenium = pytest.importorskip("selenium", reason="needs selenium (the test extras)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    assert selenium
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              "--window-size=1280,900"):
        opts.add_argument(a)
    with server.client() as c:
        sid = c.create("default", overrides={**BUSY, "sim.steps": 100_000}, mode="realtime",
                       realtime_factor=5)["id"]
        driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
        try:
            driver.get(f"{server.url}/")
            WebDriverWait(driver, 10).until(
                lambda d: sid in d.find_element(By.CSS_SELECTOR, "#sessions tbody").text)
            driver.get(f"{server.url}/sessions/{sid}/view?autorun=1")
            t0 = time.monotonic()

            def shows_vehicles(d: object) -> bool:
                rows = driver.find_elements(By.CSS_SELECTOR, "#vehicles tbody tr")
                return (driver.execute_script("return document.body.dataset.connected") == "1"
                        and int(driver.find_element(By.ID, "stepno").text) > 0 and len(rows) >= 1)

            WebDriverWait(driver, 10).until(shows_vehicles)
            assert time.monotonic() - t0 < 10
            assert c.state()["state"] == "running"  # the page's autorun started it
            shot = tmp_path / "view.png"
            driver.save_screenshot(str(shot))
            assert shot.stat().st_size > 10_000
            # vehicles are drawn: the canvas has pixels other than lanes and background
            colours = driver.execute_script(
                "const c = document.getElementById('canvas').getContext('2d');"
                "const d = c.getImageData(0, 0, 640, 640).data; const s = new Set();"
                "for (let i = 0; i < d.length; i += 4 * 7) s.add(d[i] + ',' + d[i+1] + ',' + d[i+2]);"
                "return s.size;")
            assert colours > 5
            # every vehicle with an estimate is coloured by it, not only the controlled ones
            def fills(d: object) -> list | None:
                got = driver.execute_script(
                    "return frame.vehicles.filter((v) => v.c_mu_hat)"
                    ".map((v) => [v.kind, fillOf(v, 0), colour(v.c_mu_hat[0])]);")
                return got if {k for k, _, _ in got} >= {"controlled", "background"} else None

            got = WebDriverWait(driver, 30).until(fills)
            assert all(f == want and f.startswith("rgb(") for _, f, want in got)
        finally:
            driver.quit()


# ---------------------------------------------------------------------- Ray backend
def test_ray_backend_sessions_are_actors(tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="needs Ray (the test extras)")
    with serve(tmp_path, "--backend", "ray", "--max-sessions", "2", "--stream-timeout", "5") as srv:
        c = srv.client()
        a = c.create("default", overrides={**BUSY, "sim.steps": 120})
        assert a["worker_pid"] not in (None, srv.proc.pid)
        assert c.step(60)["step"] == 60
        assert any(v["kind"] == "controlled" for v in c.vehicles())
        frames: list[dict] = []
        ready = threading.Event()
        t = _collect(c, frames, 10_000, ready)
        ready.wait(30)
        time.sleep(1.0)
        c.step(60)
        t.join(60)
        assert [f["step"] for f in frames] == list(range(61, 121))
        assert c.state()["state"] == "finished"
        # a stream client that reads nothing holds the lockstep steps up, as on a process
        # worker: for --stream-timeout, then it is dropped and the step goes on
        b = c.create("default", overrides={**BUSY, "sim.steps": 3000})
        ws = _reads_nothing(c, b["id"], int(srv.url.rsplit(":", 1)[1]))
        c.wait(lambda st: st["subscribers"] == 1)
        t0 = time.monotonic()
        assert c.step(600)["step"] == 600
        assert time.monotonic() - t0 >= 4.5  # it did wait for the subscriber
        assert c.state()["subscribers"] == 0
        assert srv.log.read_text().count("read no frame for 5 s: dropped") == 1
        ws.close()
        os.kill(b["worker_pid"], signal.SIGKILL)  # the actor's process
        s = c.wait(lambda st: st["state"] == "failed", timeout=60)
        assert s["state"] == "failed" and "Ray actor" in s["error"]
        assert c.health()["sessions"] == 1
        c.close(delete=False)
        kids = _descendants(srv.proc.pid)
        ray_dirs = set(Path("/tmp/ray").glob(f"session_*_{srv.proc.pid}"))
        assert len(ray_dirs) == 1, ray_dirs  # its local Ray instance
        srv.proc.send_signal(signal.SIGTERM)
        # uvicorn (or, on this backend, Ray's driver) may see the signal first: it ends
        # cleanly (0), by the signal, or as charsim's interrupt (130/143)
        assert srv.proc.wait(90) in (0, -signal.SIGTERM, 130, 143), srv.log.read_text()
        d = srv.runs / a["id"]
        assert not (d / "INCOMPLETE").exists()
        assert json.loads((d / "summary.json").read_text())["steps"] == 120
        end = time.monotonic() + 30
        while any(_alive(k) for k in kids) and time.monotonic() < end:
            time.sleep(0.3)
        assert not [k for k in kids if _alive(k)]
        # no second instance: a reader polling its actor after Ray's shutdown started one
        # (Ray's auto-init), and its agents outlived the server
        assert set(Path("/tmp/ray").glob(f"session_*_{srv.proc.pid}")) == ray_dirs
