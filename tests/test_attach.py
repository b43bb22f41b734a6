"""``charsim attach``: charsim joins a SUMO someone else started and reads every vehicle.

The test starts ``sumo --num-clients 2`` itself on the shipped network with a route file
and a vType of its own (nothing of charsim's: no ``charsim_rl``, no ``background``),
drives it from a plain traci client in a process of its own (tests/attach_driver.py) and
runs ``python -m charsim attach`` as a real process.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from charsim import schema
from tests.procs import finish, spawn, wait_for
from tests.test_cosim import LOAD_S, assert_no_sumo, error_lines, free_port

DRIVER = Path(__file__).with_name("attach_driver.py")


def own_sumo(tmp_path: Path, port: int, step_length: float,
             flow_end: float = 200.0, clients: int = 2) -> subprocess.Popen:
    """``sumo --num-clients CLIENTS`` on the shipped net with its own vType and route file."""
    from charsim.network import default_net, inspect_net
    from charsim.sim.backend import sumo_command

    info = inspect_net(default_net())
    r0, r1 = info.routes[0], info.routes[-1]
    routes = tmp_path / "own.rou.xml"
    routes.write_text(f"""<routes>
  <vType id="mine" accel="2.0" decel="4.0" sigma="0.3" length="4.5" maxSpeed="15" color="1,1,0"/>
  <vType id="quick" accel="3.0" decel="5.0" sigma="0.1" length="4.0" maxSpeed="20" tau="0.8"/>
  <route id="own_route" edges="{' '.join(r0.edges)}"/>
  <route id="other_route" edges="{' '.join(r1.edges)}"/>
  <flow id="own" type="mine" route="own_route" begin="0" end="{flow_end}" period="3"/>
  <flow id="fast" type="quick" route="other_route" begin="1" end="{flow_end}" period="4"/>
</routes>""")
    cmd = [sumo_command(), "-n", str(default_net()), "-r", str(routes),
           "--step-length", f"{step_length}", "--remote-port", str(port), "--num-clients", str(clients),
           "--no-step-log", "true", "--no-warnings", "true"]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def driver(port: int, steps: int, log: Path,
           hold: tuple[int, float] | None = None) -> subprocess.Popen:
    """SUMO's owner (tests/attach_driver.py); ``hold``: (after step, seconds) it holds the
    lockstep, as a paused sumo-gui does."""
    extra = [str(hold[0]), str(hold[1])] if hold else []
    return subprocess.Popen([sys.executable, str(DRIVER), str(port), str(steps), str(log),
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def stop(*procs: subprocess.Popen) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.communicate()


def attach_args(port: int, out: Path, *extra: str) -> list[str]:
    return ["attach", "--port", str(port), "--order", "2", "--out", str(out), "-q", *extra]


def test_attach_reads_every_vehicle_of_a_foreign_sumo(tmp_path: Path) -> None:
    """SUMO at 0.05 s: charsim observes every 2nd step (0.1 s), infers each of the route
    file's and the driver's vehicles (kind external), publishes the estimates to the
    driver, leaves at --steps and exits; SUMO and the driver go on to their end."""
    port = free_port()
    log = tmp_path / "driver.json"
    sumo = own_sumo(tmp_path, port, 0.05)
    drv = driver(port, 1200, log)
    out = tmp_path / "run"
    try:
        rc, o, e = finish(spawn(attach_args(port, out, "--steps", "300")), timeout=LOAD_S)
        assert rc == 0, (o, e)
        assert drv.wait(timeout=120) == 0, drv.communicate()[1].decode()
        assert sumo.wait(timeout=30) == 0  # SUMO ended with its owner, never stopped by charsim
    finally:
        stop(drv, sumo)
    seen = json.loads(log.read_text())
    assert seen["steps"] == 1200  # the driver ran to its end after charsim left
    assert "Traceback" not in e and not error_lines(e), e
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True
    assert summary["steps"] == 300 and summary["sim_time_s"] == pytest.approx(30.0)
    a = summary["attach"]
    assert a["stride"] == 2 and a["sumo_step_length_s"] == pytest.approx(0.05)
    assert a["ended"] == "steps" and a["order"] == 2
    assert a["net"].endswith("roundabout.net.xml")  # read from SUMO's own net-file option
    est = pd.read_parquet(out / "estimates.parquet")
    assert set(est.kind) == {"external"}
    ids = set(est.vehicle_id)
    assert {v.split(".")[0] for v in ids if "." in v} == {"own", "fast"}
    assert "drv_0" in ids  # the driver's own vehicle too
    assert np.isfinite(est[schema.mu_hat_cols()].to_numpy()).all()
    assert est[schema.mu_hat_cols()].to_numpy().min() >= 0.0
    assert est[schema.mu_hat_cols()].to_numpy().max() <= 1.0
    # observed at 0.1 s cadence: consecutive rows of a vehicle are 0.1 s apart
    dts = est.sort_values(["vehicle_id", "step"]).groupby("vehicle_id")["time"].diff().dropna()
    assert np.allclose(dts, 0.1, atol=1e-6)
    veh = pd.read_parquet(out / "vehicles.parquet").set_index("vehicle_id")
    assert set(veh.kind) == {"external"} and not veh.controlled.any()
    assert veh.loc["drv_0", "route"] == "own_route"
    assert veh.steps_observed.max() >= 100
    assert summary["inference"]["by_kind"]["external"]["vehicles"] == len(ids)
    assert (out / "estimates.png").is_file() and (out / "config.yaml").is_file()
    # the driver read charsim's published estimates of its vehicles
    assert len(seen["params"]) >= 5 and all(0.0 <= v <= 1.0 for v in seen["params"].values())
    assert_no_sumo(port)


def test_attach_leaves_when_sumo_has_no_vehicles_left(tmp_path: Path) -> None:
    """No --steps: charsim runs until SUMO's traffic is over (its flows end at 20 s and
    every vehicle has left: getMinExpectedNumber() == 0), then writes the directory."""
    port = free_port()
    log = tmp_path / "driver.json"
    sumo = own_sumo(tmp_path, port, 0.1, flow_end=20.0)
    drv = driver(port, 1500, log)
    out = tmp_path / "run"
    try:
        rc, o, e = finish(spawn(attach_args(port, out)), timeout=LOAD_S)
        assert rc == 0, (o, e)
        assert "SUMO has no vehicles left" in o, o
        assert drv.wait(timeout=120) == 0, drv.communicate()[1].decode()
        assert sumo.wait(timeout=30) == 0
    finally:
        stop(drv, sumo)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["attach"]["ended"] == "empty" and summary["attach"]["stride"] == 1
    assert summary["complete"] is True
    veh = pd.read_parquet(out / "vehicles.parquet")
    assert len(veh) >= 5 and (veh.outcome == "arrived").all()  # every one drove to its end
    assert summary["steps"] < 1500  # it left before the driver ended
    assert_no_sumo(port)


def test_attach_sigterm_writes_the_directory_and_leaves_sumo_running(tmp_path: Path) -> None:
    port = free_port()
    log = tmp_path / "driver.json"
    sumo = own_sumo(tmp_path, port, 0.1)
    # long enough that the simulation still runs when charsim is stopped (attached over
    # traci, charsim steps at a few ms per step)
    drv = driver(port, 10000, log)
    out = tmp_path / "run"
    try:
        proc = spawn(["attach", "--port", str(port), "--order", "2", "--out", str(out)])
        wait_for(lambda: (out.parent / "run.partial" / "config.yaml").is_file(), LOAD_S,
                 "charsim attached", proc)
        time.sleep(1.5)
        proc.send_signal(signal.SIGTERM)
        rc, o, e = finish(proc, timeout=60)
        assert rc == 143, (o, e)
        assert e.strip().splitlines()[-1].startswith("interrupted (SIGTERM): left SUMO"), e
        # someone else's SUMO runs on and its owner finishes (on a loaded machine it may
        # have done so before charsim has written its directory and exited)
        assert drv.wait(timeout=300) == 0
        assert sumo.wait(timeout=30) == 0
    finally:
        stop(drv, sumo)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["attach"]["ended"] == "SIGTERM" and summary["complete"] is True
    # the owner made all its steps, the later ones after charsim had left
    driven = json.loads(log.read_text())
    assert driven["steps"] == 10000 and not driven["ended_by_sumo"]
    assert 0 < summary["steps"] < 10000
    assert len(pd.read_parquet(out / "estimates.parquet")) > 0
    assert not (tmp_path / "run.partial").exists()
    assert_no_sumo(port)


def test_attach_sigterm_while_the_owner_holds_the_step_leaves_sumo_running(
        tmp_path: Path) -> None:
    """The owner holds the lockstep (a paused sumo-gui) when charsim is stopped: charsim's
    step and its close go unanswered. SUMO answers them once the owner goes on, and a
    closed socket then killed it (SIGPIPE, every client's simulation with it). A small
    process now holds charsim's end until SUMO closes it."""
    port = free_port()
    log = tmp_path / "driver.json"
    sumo = own_sumo(tmp_path, port, 0.1)
    drv = driver(port, 400, log, hold=(100, 8.0))
    out = tmp_path / "run"
    try:
        proc = spawn(attach_args(port, out))
        wait_for(lambda: Path(str(log) + ".held").exists(), LOAD_S, "the owner's hold", proc)
        time.sleep(1.0)  # charsim's step 101 waits for the owner now
        proc.send_signal(signal.SIGTERM)
        rc, o, e = finish(proc, timeout=60)
        assert rc == 143, (o, e)
        assert drv.wait(timeout=120) == 0, drv.communicate()[1].decode()
        assert json.loads(log.read_text())["steps"] == 400  # it ran on after the hold
        assert sumo.wait(timeout=30) == 0
    finally:
        stop(drv, sumo)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["attach"]["ended"] == "SIGTERM" and summary["complete"] is True
    assert_no_sumo(port)


@pytest.mark.parametrize("command", ["simulationStep", "getIDList"])
def test_leaving_after_an_interrupted_exchange_leaves_sumo_running(tmp_path: Path,
                                                                   command: str) -> None:
    """Ctrl-C or SIGTERM between traci's send and SUMO's reply (here: the reply's read
    raises KeyboardInterrupt): leaving must not send the command again with the close (a
    second simulationStep made SUMO end for every client). SUMO and its owner run on."""
    from charsim.sim.backend import Connection

    port = free_port()
    log = tmp_path / "driver.json"
    sumo = own_sumo(tmp_path, port, 0.1)
    drv = driver(port, 300, log)
    try:
        conn = Connection.attach(port, order=2, timeout_s=LOAD_S)
        for _ in range(20):
            conn.api.simulationStep()

        def interrupted_read() -> None:
            raise KeyboardInterrupt

        conn.api._recvExact = interrupted_read
        with pytest.raises(KeyboardInterrupt):
            conn.api.simulationStep() if command == "simulationStep" else conn.api.vehicle.getIDList()
        del conn.api._recvExact  # the close command's own exchange is real
        conn.leave()
        assert drv.wait(timeout=120) == 0
        assert sumo.wait(timeout=30) == 0  # SUMO ended with its owner, not with charsim
    finally:
        stop(drv, sumo)
    seen = json.loads(log.read_text())
    assert seen["steps"] == 300 and seen["ended_by_sumo"] is False


def test_attach_keeps_what_it_read_when_sumo_dies(tmp_path: Path) -> None:
    """SUMO killed mid-run: charsim's connection breaks; it writes what it read, exit 0."""
    port = free_port()
    log = tmp_path / "driver.json"
    sumo = own_sumo(tmp_path, port, 0.1)
    drv = driver(port, 3000, log)
    out = tmp_path / "run"
    try:
        proc = spawn(attach_args(port, out))
        wait_for(lambda: (out.parent / "run.partial" / "config.yaml").is_file(), LOAD_S,
                 "charsim attached", proc)
        time.sleep(3.0)
        sumo.kill()
        rc, o, e = finish(proc, timeout=60)
        assert rc == 0, (o, e)
        assert "SUMO closed the connection" in o and "Traceback" not in e, (o, e)
    finally:
        stop(drv, sumo)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["attach"]["ended"] == "sumo" and summary["steps"] > 0
    assert len(pd.read_parquet(out / "estimates.parquet")) > 0
    assert_no_sumo(port)


def test_attach_refuses_a_step_that_does_not_divide_the_cadence(tmp_path: Path) -> None:
    port = free_port()
    log = tmp_path / "driver.json"
    sumo = own_sumo(tmp_path, port, 0.03)
    drv = driver(port, 300, log)
    out = tmp_path / "run"
    try:
        rc, o, e = finish(spawn(attach_args(port, out)), timeout=LOAD_S)
        assert rc == 2, (o, e)
        lines = error_lines(e)
        assert len(lines) == 1 and "step length 0.03 s does not divide" in lines[0], e
        assert "Traceback" not in e
        assert not out.exists() and not (tmp_path / "run.partial").exists()
        # charsim left; SUMO and its owner go on without it
        assert drv.wait(timeout=120) == 0, drv.communicate()[1].decode()
        assert sumo.wait(timeout=30) == 0
    finally:
        stop(drv, sumo)
    assert json.loads(log.read_text())["steps"] == 300
    assert_no_sumo(port)


def test_attach_with_nothing_listening_is_one_error_line(tmp_path: Path) -> None:
    port = free_port()
    out = tmp_path / "run"
    rc, o, e = finish(spawn(attach_args(port, out, "--client-timeout", "1")), timeout=LOAD_S)
    assert rc == 2, (o, e)
    lines = error_lines(e)
    assert len(lines) == 1 and f"no SUMO listens on localhost:{port}" in lines[0], e
    assert "Traceback" not in e and not out.exists()


def _sockets_of(pid: int) -> int:
    import os

    try:
        return sum(os.readlink(f"/proc/{pid}/fd/{fd}").startswith("socket:")
                   for fd in os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return 0


def test_attach_to_a_sumo_still_waiting_for_its_clients(tmp_path: Path) -> None:
    """SUMO waits for 3 clients; its owner and charsim come. The wait ends at
    --client-timeout with a line that fits attach, and Ctrl-C ends it at once (a close
    command that SUMO would never answer hung it)."""
    for case in ("timeout", "sigint"):
        port = free_port()
        sumo = own_sumo(tmp_path, port, 0.1, clients=3)
        drv = driver(port, 100, tmp_path / f"{case}.json")
        out = tmp_path / case
        try:
            timeout = "4" if case == "timeout" else "120"
            proc = spawn(attach_args(port, out, "--client-timeout", timeout))
            if case == "timeout":
                rc, o, e = finish(proc, timeout=LOAD_S)
                assert rc == 2, (o, e)
                lines = error_lines(e)
                assert len(lines) == 1 and "not all came" in lines[0], e
                assert "--client-timeout" in lines[0] and "--num-clients 2" not in lines[0], e
            else:
                # listening socket + the owner + charsim: charsim waits in the join
                wait_for(lambda: _sockets_of(sumo.pid) >= 3, LOAD_S, "charsim connected", proc)
                time.sleep(1.0)
                proc.send_signal(signal.SIGINT)
                t0 = time.monotonic()
                rc, o, e = finish(proc, timeout=60)
                assert rc == 130, (o, e)
                assert time.monotonic() - t0 < 15.0
                assert e.strip().splitlines()[-1].startswith("interrupted (SIGINT)"), e
            assert not out.exists() and not out.with_name(out.name + ".partial").exists()
        finally:
            stop(drv, sumo)
        assert_no_sumo(port)
