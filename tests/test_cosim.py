"""TraCI co-simulation: charsim as one of several clients of one SUMO, in lockstep.

The other client is the plain ``traci`` package in a process of its own
(tests/cosim_client.py); charsim runs as ``python -m charsim run`` (real processes and
signals). Every test checks that no ``sumo`` on its port outlives it.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from charsim.config import build_config
from charsim.errors import ConfigError, SimulationError
from tests.procs import finish, spawn, sumo_on, wait_for

CLIENT = Path(__file__).with_name("cosim_client.py")
LOAD_S = 240.0  # [s] a loaded 2-core CI box takes ~20-60 s to import torch and start SUMO


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def assert_no_sumo(port: int, within_s: float = 15.0) -> None:
    deadline = time.monotonic() + within_s
    while sumo_on(port) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = sumo_on(port)
    for pid in left:  # do not leave it to the next test
        subprocess.run(["kill", "-9", str(pid)], check=False)
    assert not left, f"sumo still running on port {port}: pids {left}"


def run_args(port: int, *extra: str, steps: int = 300) -> list[str]:
    return ["run", "--config", "traci", "--num-clients", "2", "--port", str(port),
            "--steps", str(steps), "-q", *extra]


def error_lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.startswith("error:")]


# ---------------------------------------------------------------------------- config
def test_config_defaults_and_libsumo_refused() -> None:
    cfg = build_config({"sim": {"backend": "traci", "num_clients": 2, "traci_port": 9999}})
    assert cfg.sim.order == 1 and cfg.sim.client_timeout == 60.0
    with pytest.raises(ConfigError, match=r"num_clients=2 needs sim.backend='traci'"):
        build_config({"sim": {"num_clients": 2, "traci_port": 9999}})
    with pytest.raises(ConfigError, match=r"needs sim.traci_port"):
        build_config({"sim": {"backend": "traci", "num_clients": 3}})
    with pytest.raises(ConfigError, match="client_timeout"):
        build_config({"sim": {"backend": "traci", "client_timeout": 0}})


def test_cli_refuses_num_clients_with_libsumo(tmp_path: Path) -> None:
    code, out, err = finish(spawn(["run", "--backend", "libsumo", "--num-clients", "2",
                                   "--port", str(free_port()), "--out", str(tmp_path / "r")]),
                            timeout=LOAD_S)
    assert code == 2, (out, err)
    lines = error_lines(err)
    assert len(lines) == 1 and "libsumo" in lines[0] and "traci" in lines[0], err
    assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------------------- faults
def test_busy_port_is_one_error_line_and_no_sumo(tmp_path: Path) -> None:
    port = free_port()
    with socket.socket() as listener:  # a foreign program listening on the port
        listener.bind(("", port))
        listener.listen(1)
        code, out, err = finish(spawn([*run_args(port), "--out", str(tmp_path / "r")]),
                                timeout=LOAD_S)
    assert code == 2, (out, err)
    lines = error_lines(err)
    assert len(lines) == 1 and f"port {port} is in use" in lines[0], err
    assert "Traceback" not in err and "waits up to" not in out, out  # not announced first
    assert_no_sumo(port, within_s=0.0)


def test_no_other_client_times_out_with_one_error_line_and_stops_sumo(tmp_path: Path) -> None:
    port = free_port()
    proc = spawn([*run_args(port), "--client-timeout", "3", "--out", str(tmp_path / "r")])
    code, out, err = finish(proc, timeout=LOAD_S)
    assert code == 2, (out, err)
    assert f"port {port}" in out and "waits up to 3 s" in out  # the CLI says where it waits
    lines = error_lines(err)
    assert len(lines) == 1 and f"waited 3 s on port {port}" in lines[0], err
    assert "Retrying" not in out + err and "Traceback" not in err
    assert_no_sumo(port)
    assert not (tmp_path / "r").exists() and not (tmp_path / "r.partial").exists()


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_while_waiting_stops_sumo(sig: signal.Signals, code: int, tmp_path: Path) -> None:
    port = free_port()
    proc = spawn([*run_args(port), "--out", str(tmp_path / "r")])
    wait_for(lambda: sumo_on(port), LOAD_S, f"sumo listening on port {port}", proc)
    time.sleep(1.0)  # charsim is now blocked waiting for the other client
    proc.send_signal(sig)
    rc, out, err = finish(proc, timeout=60)
    assert rc == code, (out, err)
    assert err.strip().splitlines()[-1].startswith(f"interrupted ({sig.name})"), err
    assert_no_sumo(port)


def test_ctrl_c_mid_cosimulation_stops_sumo_before_the_other_client_runs_on_alone(
        tmp_path: Path) -> None:
    """SUMO serving a TraCI client takes SIGTERM as "exit gracefully" and goes on serving
    the other one (for thousands of steps, 5 s before charsim's SIGKILL came)."""
    port = free_port()
    log = tmp_path / "client.json"
    client = subprocess.Popen([sys.executable, str(CLIENT), str(port), "100000", "2", str(log)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        proc = spawn([*run_args(port, steps=100_000), "--out", str(tmp_path / "r")])
        wait_for(lambda: sumo_on(port), LOAD_S, f"sumo listening on port {port}", proc)
        time.sleep(4.0)  # in lockstep by now, stepping
        proc.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        while sumo_on(port) and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        gone_after = time.monotonic() - t0
        rc, out, err = finish(proc, timeout=60)
        assert rc == 130, (out, err)
        assert "SUMO stopped" in err.strip().splitlines()[-1], err
        assert gone_after < 3.0, gone_after
        client.wait(timeout=30)  # its connection was closed by SUMO's end
    finally:
        if client.poll() is None:
            client.kill()
        client.communicate()
    assert_no_sumo(port, within_s=0.0)


def test_sigkill_while_waiting_takes_sumo_with_it(tmp_path: Path) -> None:
    """SUMO runs in a session of its own and, waiting for its other client, never noticed
    a SIGKILLed charsim: it stayed on its port (and ignored SIGTERM) until killed by hand."""
    port = free_port()
    proc = spawn([*run_args(port), "--out", str(tmp_path / "r")])
    wait_for(lambda: sumo_on(port), LOAD_S, f"sumo listening on port {port}", proc)
    time.sleep(1.0)
    proc.kill()
    proc.communicate()
    assert_no_sumo(port, within_s=5.0)


def test_sumo_dying_while_waiting_is_one_error_line(tmp_path: Path) -> None:
    port = free_port()
    proc = spawn([*run_args(port), "--out", str(tmp_path / "r")])
    pids = wait_for(lambda: sumo_on(port), LOAD_S, f"sumo listening on port {port}", proc)
    time.sleep(1.0)
    for pid in pids:  # type: ignore[union-attr]
        subprocess.run(["kill", "-9", str(pid)], check=True)
    rc, out, err = finish(proc, timeout=60)
    assert rc == 2, (out, err)
    lines = error_lines(err)
    assert len(lines) == 1 and f"SUMO on port {port}" in lines[0], err
    assert "Traceback" not in err


def test_taken_order_is_refused_with_a_clear_error() -> None:
    """charsim joining as the second client (the first took order 1) gets a clear error."""
    import traci

    from charsim.network import default_net, shipped_file
    from charsim.sim.backend import _join_lockstep, sumo_command

    port = free_port()
    sumo = subprocess.Popen([sumo_command(), "-n", str(default_net()), "-a",
                             str(shipped_file("vtypes.add.xml")), "--remote-port", str(port),
                             "--num-clients", "2", "--no-step-log", "true"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        first = wait_for(lambda: _try_connect(traci, port, "first"), 60, "sumo's port")
        second = traci.connect(port, numRetries=5, label="second")
        first.setOrder(1)  # type: ignore[union-attr]  # answered: both are connected
        with pytest.raises(SimulationError, match=r"order 1 on port \d+ .*another --order"):
            _join_lockstep(second, port, 2, 1, 10.0)
    finally:
        sumo.kill()
        sumo.wait()
        for label in ("first", "second"):
            try:
                traci.switch(label)
                traci.close(wait=False)
            except Exception:  # noqa: BLE001 - SUMO is gone
                pass


def _try_connect(traci, port: int, label: str):  # noqa: ANN001, ANN202
    try:
        return traci.connect(port, numRetries=0, label=label)
    except Exception:  # noqa: BLE001
        return None


# ---------------------------------------------------------------------------- lockstep
def test_two_clients_in_lockstep(tmp_path: Path) -> None:
    """charsim + a plain traci client (order 2) that adds a vehicle and removes one of
    charsim's: correct outcomes and counts, no SUMO error text (in either client), none of
    charsim's subscription results at the other client, estimates reach it, and charsim
    leaves (and exits) without waiting for the other to finish."""
    port = free_port()
    log = tmp_path / "client.json"
    client = subprocess.Popen([sys.executable, str(CLIENT), str(port), "1400", "2", str(log)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out_dir = tmp_path / "run"
    try:
        rc, out, err = finish(spawn([*run_args(port, steps=700), "--out", str(out_dir)]),
                              timeout=LOAD_S + 120)
        charsim_done = time.time()
        assert rc == 0, (out, err)
        c_out, c_err = client.communicate(timeout=120)
        assert client.returncode == 0, c_err.decode()
    finally:
        if client.poll() is None:
            client.kill()
            client.communicate()
    seen = json.loads(log.read_text())
    assert seen["steps"] == 1400
    # charsim left at step 700 and exited while the other client still had >= 21 s to go
    assert seen["finished_at"] > charsim_done
    assert "not known" not in out + err and "Error" not in out + err, (out, err)  # no SUMO text
    assert seen["params"], "the other client never read a published estimate"
    # SUMO shares subscriptions among clients (eclipse-sumo/sumo#4447): charsim subscribes
    # nothing in a co-simulation, so the other client gets none, and no "not known" errors
    # for the vehicles it removed
    assert seen["subscribed_max"] == 0
    assert b"not known" not in c_out + c_err and b"Error" not in c_out + c_err, (c_out, c_err)
    assert all(0.0 <= v <= 1.0 for v in seen["params"].values())

    veh = pd.read_parquet(out_dir / "vehicles.parquet").set_index("vehicle_id")
    summary = json.loads((out_dir / "summary.json").read_text())
    removed = seen["removed"]
    assert removed is not None and removed.startswith("rl_")
    assert veh.loc[removed, "outcome"] == "removed"
    removed_bg = seen["removed_bg"]
    assert removed_bg is not None and veh.loc[removed_bg, "outcome"] == "removed"
    assert summary["removed_controlled"] == 1 and summary["removed"] == 2
    assert summary["arrived"] >= 1  # the others reached their route's end: still arrivals
    # the other client's vehicle is recorded like every other one
    assert "ext_0" in veh.index and not veh.loc["ext_0", "controlled"]
    assert veh.loc["ext_0", "route"] == "ext_route"
    assert summary["inserted"] == int(veh.depart_time.notna().sum())
    assert summary["arrived"] == int((veh.outcome == "arrived").sum())
    arrived = veh[(veh.outcome == "arrived") & veh.controlled]
    assert len(arrived) == summary["arrived_controlled"]
    assert np.all(arrived.end_time >= arrived.depart_time)
    assert_no_sumo(port)


# ---------------------------------------------------------------------------- GUI colours
def test_colour_map_values() -> None:
    from charsim.iin.live import character_colour

    assert character_colour(0.0) == (0, 0, 255, 255)  # low: blue
    assert character_colour(0.5) == (0, 255, 0, 255)  # middle: green
    assert character_colour(1.0) == (255, 0, 0, 255)  # high: red
    assert character_colour(0.25) == (0, 128, 128, 255)
    assert character_colour(0.75) == (128, 128, 0, 255)
    assert character_colour(-3.0) == character_colour(0.0)  # clipped to the box
    assert character_colour(2.5, low=1.0, high=4.0) == (0, 255, 0, 255)


def test_gui_colour_config_picks_the_component() -> None:
    from charsim.iin.live import LiveInference

    cfg = build_config({"sim": {"backend": "traci", "gui": True},
                        "inference": {"enabled": True, "gui_colour": "safety"}})
    assert LiveInference.from_config(cfg).colour_component == 1
    cfg = build_config({"sim": {"backend": "traci", "gui": True},
                        "inference": {"enabled": True, "gui_colour": "none"}})
    assert LiveInference.from_config(cfg).colour_component is None
    cfg = build_config({"sim": {"backend": "traci"}, "inference": {"enabled": True}})
    assert LiveInference.from_config(cfg).colour_component is None  # no GUI: no colours
    with pytest.raises(ConfigError, match="gui_colour"):
        build_config({"inference": {"gui_colour": "mood"}})


def test_inference_precision_config_reaches_the_online_kernel() -> None:
    from charsim.iin.live import LiveInference

    assert LiveInference.from_config(build_config({})).online.kernel.precision == "float32"
    cfg = build_config({"inference": {"enabled": True, "precision": "bfloat16"}})
    assert LiveInference.from_config(cfg).online.kernel.precision == "bfloat16"
    with pytest.raises(ConfigError, match="inference.precision='fp16'"):
        build_config({"inference": {"precision": "fp16"}})


def test_published_colours_read_back_over_traci() -> None:
    """The publisher colours each vehicle by its estimate (read back with getColor; run
    with ``sumo``, so no display is needed)."""
    from charsim.config import example_scenarios, load_config, override
    from charsim.iin.live import character_colour
    from charsim.pipeline import build_session

    cfg = override(load_config(example_scenarios()["traci"]),
                   **{"sim.steps": 120, "sim.seed": 2, "demand.density": 600.0,
                      "inference.enabled": True})
    session = build_session(cfg)
    live = session.hooks["inference"]
    live.publish_every, live.colour_component = 1, 2  # every step, by ĉ_3 (comfort)
    checked = 0
    with session:
        for st in session.steps():
            if st.index < 100:
                continue
            veh = session.world.api.vehicle
            present = set(veh.getIDList())
            for vid in live.online.active:
                if vid in present and vid in live.last:
                    want = character_colour(float(live.last[vid][0][2]))
                    assert tuple(veh.getColor(vid)) == want, vid
                    checked += 1
    assert checked >= 20
    mu3 = [float(m[2]) for m, _ in live.last.values()]
    assert len({character_colour(v) for v in mu3}) > 1  # estimates differ: so do colours


# ---------------------------------------------------------------------------- attach (library)
def _own_sumo(tmp_path: Path, port: int, step_length: float) -> subprocess.Popen:
    """``sumo --num-clients 2`` on the shipped net with a route file and a vType of its own."""
    from charsim.network import default_net, inspect_net
    from charsim.sim.backend import sumo_command

    edges = " ".join(inspect_net(default_net()).routes[0].edges)
    routes = tmp_path / "own.rou.xml"
    routes.write_text(f"""<routes>
  <vType id="mine" accel="2.0" decel="4.0" sigma="0.3" length="4.5" maxSpeed="15" color="1,1,0"/>
  <route id="own_route" edges="{edges}"/>
  <flow id="own" type="mine" route="own_route" begin="0" end="100" period="2"/>
</routes>""")
    return subprocess.Popen([sumo_command(), "-n", str(default_net()), "-r", str(routes),
                             "--step-length", f"{step_length}", "--remote-port", str(port),
                             "--num-clients", "2", "--no-step-log", "true"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


@pytest.mark.parametrize("step_length, stride", [(0.05, 2), (0.1, 1), (0.03, None)])
def test_attach_joins_someone_elses_sumo_and_checks_the_step(tmp_path: Path, step_length: float,
                                                             stride: int | None) -> None:
    from charsim.sim.backend import Connection, observe_stride

    port = free_port()
    sumo = _own_sumo(tmp_path, port, step_length)
    driver = subprocess.Popen([sys.executable, "-c", (
        "import sys, time, traci\n"
        f"port = {port}\n"
        "for _ in range(600):\n"
        "    try:\n        traci.init(port=port, numRetries=0); break\n"
        "    except Exception:\n        time.sleep(0.05)\n"
        "traci.setOrder(1)\n"
        "for _ in range(200):\n    traci.simulationStep()\n"
        "traci.close()\n")], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        conn = Connection.attach(port, order=2, timeout_s=60.0)
        try:
            dt = float(conn.api.simulation.getDeltaT())
            assert dt == pytest.approx(step_length)
            if stride is None:
                with pytest.raises(SimulationError, match=r"step length 0.03 s does not divide"):
                    observe_stride(dt)
            else:
                assert observe_stride(dt) == stride
            for _ in range(40):
                conn.api.simulationStep()
            ids = conn.api.vehicle.getIDList()
            assert ids and all(v.startswith("own.") for v in ids)
            assert conn.api.vehicle.getTypeID(ids[0]) == "mine"
        finally:
            conn.leave()  # charsim leaves; the driver and its SUMO go on
        assert driver.wait(timeout=120) == 0, driver.communicate()[1].decode()
        assert sumo.wait(timeout=30) == 0  # SUMO ended with its last client, not before
    finally:
        for p in (driver, sumo):
            if p.poll() is None:
                p.kill()
                p.wait()


def test_attach_with_nobody_listening_is_a_clear_error() -> None:
    from charsim.sim.backend import Connection

    port = free_port()
    with pytest.raises(SimulationError, match=rf"no SUMO listens on localhost:{port}"):
        Connection.attach(port, timeout_s=0.5)


def test_a_gui_without_a_display_says_sumos_reason(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from charsim.sim.backend import _error_line

    assert _error_line(b"Warning: x\nFXApp::openDisplay: unable to open display :99\n") == \
        "FXApp::openDisplay: unable to open display :99"
    assert _error_line(b"Loading net\nError: Unknown edge 'e'\nQuitting (on error).\n") == \
        "Error: Unknown edge 'e'"
    port = free_port()
    monkeypatch.setenv("DISPLAY", ":99")  # set, but no X server behind it
    code, out, err = finish(spawn(["run", "--backend", "traci", "--gui", "--port", str(port),
                                   "--steps", "10", "-q", "--out", str(tmp_path / "r")]),
                            timeout=LOAD_S)
    assert code == 2, (out, err)
    lines = error_lines(err)
    assert len(lines) == 1 and "unable to open display :99" in lines[0], err
    assert not (tmp_path / "r").exists()
    assert_no_sumo(port, within_s=0.0)
