"""The SUMO connection: libsumo in-process or TraCI over a socket, behind one interface.

Both modules expose the same domain API (``conn.vehicle.getSpeed``...), so the world
holds a ``conn`` object and never asks which backend it is.  libsumo allows one
simulation per process; opening a second one raises a clear error instead of
silently sharing state.
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from types import ModuleType
from typing import Any

from charsim.errors import SimulationError, SimulationLost
from charsim.sumo_paths import sumo_binary, sumo_home

log = logging.getLogger(__name__)

_libsumo_lock = threading.Lock()
_libsumo_owner: list[weakref.ref[Any]] = []  # the live libsumo Connection, weakly
_label_counter = [0]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


_DRAIN = ("import socket, sys\n"
          "s = socket.socket(fileno=int(sys.argv[1]))\n"
          "s.settimeout(None)\n"
          "try:\n"
          "    while s.recv(65536):\n"
          "        pass\n"
          "except OSError:\n"
          "    pass\n")


def _drain_until_sumo_closes(fd: int) -> None:
    """Hand a connection (its file descriptor) that SUMO has yet to answer to a small
    process of its own, which reads (and drops) whatever SUMO still sends and exits when
    SUMO closes the connection: SUMO never writes to a closed socket, however long its
    other clients hold it up."""
    try:
        subprocess.Popen([sys.executable, "-c", _DRAIN, str(fd)],
                         pass_fds=(fd,), stdin=subprocess.DEVNULL,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)  # Ctrl-C in the terminal is not for it
    except OSError as exc:
        log.warning("could not hand the connection to SUMO over before leaving: %s", exc)


class Connection:
    """An open SUMO simulation.

    Attributes:
        api: the module-like object with ``vehicle``, ``simulation``, ``lane``... domains.
        tc: the TraCI constants module.
        backend: ``"libsumo"`` or ``"traci"``.
        port: the TraCI port (``None`` for libsumo).
        attached: joined a SUMO someone else started (:meth:`attach`); never stopped here.
    """

    attached = False
    #: How long closing an attached connection may wait for SUMO's answer [s].
    CLOSE_TIMEOUT_S = 5.0

    def __init__(self, backend: str, cmd: list[str], port: int | None = None,
                 num_clients: int = 1, order: int = 1, client_timeout: float = 60.0) -> None:
        sumo_home()
        self.backend = backend
        self.port: int | None = None
        self.num_clients = int(num_clients)
        self._closed = False
        if backend == "libsumo":
            if num_clients > 1:  # config validation refuses it; a direct caller gets this
                raise SimulationError(f"num_clients={num_clients} needs backend 'traci': other "
                                      "clients connect over a TraCI socket, libsumo opens none")
            if _libsumo_running():
                gc.collect()  # a dropped, unclosed session in a reference cycle ends here
            with _libsumo_lock:
                if _libsumo_running():
                    raise SimulationError(
                        "a libsumo simulation is already running in this process "
                        "(libsumo allows one per process); close it first or use backend 'traci'"
                    )
                import libsumo

                _start_libsumo(libsumo, cmd)
                _libsumo_owner[:] = [weakref.ref(self)]
            # a connection dropped without close() (a session forgotten in a notebook)
            # stops its simulation when it is collected, or at the interpreter's exit
            self._finalizer = weakref.finalize(self, _close_libsumo, libsumo)
            self.api: Any = libsumo
            self.fast_vehicle: Any = _raw_libsumo_vehicle()
            import traci.constants as tc  # the same numbers serve libsumo

            self.tc: ModuleType = tc
        elif backend == "traci":
            if port is not None:
                check_port_free(port)  # before SUMO starts: a foreign listener would hang us
            self.port = port or _free_port()
            _label_counter[0] += 1
            self.label = f"charsim-{_label_counter[0]}"
            if num_clients > 1:
                cmd = [*cmd, "--num-clients", str(num_clients)]
            from charsim.io import interrupts_held

            self.api = None
            try:
                self.api = _start_traci(cmd, self.port, self.label, handshake=num_clients == 1)
                if num_clients > 1:
                    _join_lockstep(self.api, self.port, num_clients, order, client_timeout)
                # connected: SUMO ends with its clients. The watcher goes and the finalizer
                # comes as one: an interrupt between them left SUMO owned by neither
                with interrupts_held():
                    self.api._process.start_watch.release()
                    self._finalizer = weakref.finalize(self, _close_traci, self.api,
                                                       self.api._process)
            except BaseException:  # an error, a timeout, Ctrl-C, SIGTERM: SUMO must not outlive it
                if self.api is not None:
                    self._detach_finalizer()
                    _stop_process(self.api._process, grace_s=0.0)
                raise
            _guard_traci(self.api, self.port)
            self.fast_vehicle = self.api.vehicle
            import traci.constants as tc

            self.tc = tc
        else:  # pragma: no cover - config validation forbids it
            raise SimulationError(f"unknown backend {backend!r}; valid: libsumo, traci")

    @classmethod
    def attach(cls, port: int, host: str = "localhost", order: int = 1,
               timeout_s: float = 60.0) -> Connection:
        """Join a SUMO someone else started (``sumo --remote-port PORT --num-clients N``)
        as one more TraCI client with ``order``; charsim never stops that SUMO.

        Raises:
            SimulationError: nothing listens on ``host:port`` within ``timeout_s``, the
                order is refused, or SUMO closed the connection.
        """
        from traci.connection import Connection as TraCIConnection

        self = cls.__new__(cls)
        self.backend = "traci"
        self.port = int(port)
        self.num_clients = 2  # at least: someone else runs SUMO; leave() never stops it
        self.attached = True
        self._closed = False
        _label_counter[0] += 1
        self.label = f"charsim-attach-{_label_counter[0]}"
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                api = TraCIConnection(host, int(port), None, None, True, self.label)
                break
            except OSError as exc:
                if time.monotonic() > deadline:
                    raise SimulationError(f"no SUMO listens on {host}:{port} (waited "
                                          f"{timeout_s:g} s: {exc.strerror or exc}); start it "
                                          "with --remote-port and --num-clients") from None
                time.sleep(0.1)
        self.api = api
        try:
            _join_lockstep(api, int(port), None, order, timeout_s)
        except BaseException:  # an error, a timeout, Ctrl-C, SIGTERM: leave at once
            try:
                # SUMO answers nothing before all its clients are there: a close command
                # would wait for good (Ctrl-C while joining hung attach)
                api._socket.settimeout(1.0)
                api.close(wait=False)
            except Exception:  # noqa: BLE001 - the connection is already broken
                pass
            raise
        _guard_traci(api, int(port))
        self.fast_vehicle = api.vehicle
        import traci.constants as tc

        self.tc = tc
        return self

    def load(self, args: list[str]) -> None:
        """Restart the simulation in place with new arguments (cheaper than close+start)."""
        self.api.load(args)

    def close(self) -> None:
        """Stop SUMO. Never raises, and never leaves the ``sumo`` process of the traci
        backend running: it gets the close command, then SIGTERM, then SIGKILL (to its
        whole process group). With other clients still connected SUMO would run on for
        them; this is the abort path (error, Ctrl-C, SIGTERM), so it is stopped at once.
        To end a co-simulation normally, :meth:`leave` first."""
        if self._closed:
            return
        if self.attached:  # someone else's SUMO: only our connection ends
            self.leave()
            return
        self._closed = True
        self._detach_finalizer()
        proc = getattr(self.api, "_process", None) if self.backend == "traci" else None
        try:
            if proc is not None:
                # traci's close waits for SUMO's answer, which in a co-simulation comes only
                # in this client's turn (the others may be slow, or gone): bounded, as SUMO
                # is stopped below anyway
                self.api._socket.settimeout(1.0)
                self.api.close(wait=False)  # we wait below, with a timeout
            else:
                self.api.close()
        except Exception as exc:  # closing a dead connection must not mask the real error
            log.debug("closing SUMO: %s", exc)
        finally:
            if proc is not None:
                _stop_process(proc, grace_s=5.0 if self.num_clients == 1 else 0.0)
            if self.backend == "libsumo":
                with _libsumo_lock:
                    _libsumo_owner[:] = [r for r in _libsumo_owner if r() not in (None, self)]

    def leave(self) -> None:
        """End this client's part normally: close the connection without waiting.

        Alone (``num_clients == 1``) SUMO ends with the connection, as in :meth:`close`.
        In a co-simulation the other clients go on: SUMO runs on in lockstep with them and
        exits when the last one closes; charsim neither waits for that nor stops it.
        """
        if self._closed:
            return
        if self.backend != "traci" or self.num_clients == 1:
            self.close()
            return
        self._closed = True
        self._detach_finalizer()  # SUMO runs on for the other clients
        # An exchange cut short (Ctrl-C or SIGTERM between traci's send and its reply)
        # leaves its command in traci's outgoing buffer, and close() would send it again in
        # front of the close command: a second simulationStep in a co-simulation makes SUMO
        # end (or crash) for every client. What was sent was sent; drop the rest.
        if hasattr(self.api, "_string"):
            self.api._string = b""
            self.api._queue = []
        keep = None  # our end of the connection, open whatever traci's close does with it
        try:
            sock = getattr(self.api, "_socket", None)
            if sock is not None:  # an interrupted exchange must not leave us waiting for SUMO
                sock.settimeout(self.CLOSE_TIMEOUT_S)
                keep = os.dup(sock.fileno())
            self.api.close(wait=False)
        except Exception as exc:
            log.debug("leaving the co-simulation: %s", exc)
            if keep is not None:
                # SUMO did not answer the close (in time, or in order): the other clients hold
                # its step up (a paused sumo-gui), or an exchange was cut short. SUMO still
                # answers this connection once they go on, and a closed socket would kill it
                # (SIGPIPE), and the simulation of every client with it
                _drain_until_sumo_closes(keep)
            try:
                if sock is not None:
                    sock.close()
            except OSError:
                pass
        finally:
            if keep is not None:
                os.close(keep)
        log.info("left the co-simulation on port %s; SUMO runs on for the other clients",
                 self.port)

    @property
    def closed(self) -> bool:
        return self._closed

    def _detach_finalizer(self) -> None:
        fin = getattr(self, "_finalizer", None)
        if fin is not None:
            fin.detach()


def _libsumo_running() -> bool:
    return any(r() is not None for r in _libsumo_owner)


def _close_libsumo(libsumo: Any) -> None:
    """Finalizer of a libsumo connection nobody closed. Takes no lock: it may run inside
    any allocation (the cyclic collector), also while this thread holds one."""
    try:
        libsumo.close()
    except Exception:  # noqa: BLE001 - nothing to report to: its owner is gone
        pass


def _close_traci(api: Any, proc: subprocess.Popen) -> None:
    """Finalizer of a traci connection nobody closed: close it, stop its SUMO."""
    try:
        api.close(wait=False)
    except Exception:  # noqa: BLE001 - nothing to report to: its owner is gone
        pass
    _stop_process(proc, grace_s=1.0)


_HOT_VEHICLE_CALLS = ("getSpeed", "getAcceleration", "getRoadID", "getLaneID", "getLanePosition",
                      "getRouteIndex", "getLeader", "getFollower", "getNeighbors", "setSpeed",
                      "getPosition", "getAngle")


def _raw_libsumo_vehicle() -> Any:
    """The per-step vehicle calls bound straight to libsumo's C functions.

    libsumo's Python class wraps each C function in a static method; on the per-vehicle,
    per-step path that wrapper is a third of the call's cost. Semantics are identical,
    except that getLeader returns ("", -1) rather than None when there is no leader.
    """
    from types import SimpleNamespace

    import libsumo

    raw = getattr(libsumo, "_libsumo", None)
    if raw is None:  # pragma: no cover - other libsumo builds
        return libsumo.vehicle
    fns = {}
    for name in _HOT_VEHICLE_CALLS:
        fn = getattr(raw, f"vehicle_{name}", None)
        fns[name] = fn if fn is not None else getattr(libsumo.vehicle, name)
    return SimpleNamespace(**fns)


#: How long SUMO may take to open its TraCI port [s].
_TRACI_CONNECT_S = 60.0


def _start_traci(cmd: list[str], port: int, label: str, handshake: bool = True) -> Any:
    """Start ``sumo --remote-port PORT`` and connect to it; the connection (a traci
    ``Connection`` registered under ``label``).

    Done here rather than with ``traci.start``: that one loses the ``sumo`` process when the
    connection attempt is interrupted (Ctrl-C, SIGTERM while SUMO loads), and prints
    "Retrying in 1 seconds" on stdout while it waits a whole second between attempts.

    Raises:
        SimulationError: SUMO could not be run, exited early or never opened the port
            (SUMO is stopped before the error is raised).
    """
    from traci.connection import Connection as TraCIConnection

    from charsim.io import interrupts_held

    proc: subprocess.Popen | None = None
    try:
        # SUMO and its watcher start with SIGINT and SIGTERM held: an interrupt in between
        # (while the watcher's shell was being forked) left SUMO running, watched by nobody
        with interrupts_held():
            # its own process group: a terminal's Ctrl-C reaches charsim only, and charsim
            # stops SUMO (and anything it forked) as one group on every exit path
            # SUMO's output goes to a file, not to charsim's stdout/stderr: a SUMO that runs
            # on for other clients must not hold charsim's pipes open (``charsim run | tee``
            # and a parent reading them would wait for SUMO), nor print into its terminal
            out = tempfile.TemporaryFile(prefix="charsim-sumo-")
            proc = subprocess.Popen([*cmd, "--remote-port", str(port)], start_new_session=True,
                                    stdin=subprocess.DEVNULL, stdout=out,
                                    stderr=subprocess.STDOUT)
            proc.output = out  # type: ignore[attr-defined]
            proc.start_watch = _StartWatch(proc)  # type: ignore[attr-defined]
    except OSError as exc:
        raise SimulationError(f"SUMO (traci) failed to start: {exc.strerror or exc}") from None
    except BaseException:  # the interrupt held above, arriving now
        if proc is not None:
            _stop_process(proc, grace_s=0.0)
        raise
    try:
        deadline = time.monotonic() + _TRACI_CONNECT_S
        while True:
            try:
                api = TraCIConnection("localhost", port, proc, None, True, label)
                break
            except OSError:
                if proc.poll() is not None:
                    raise SimulationError(f"SUMO (traci) failed to start: it exited with code "
                                          f"{proc.returncode} before opening port {port}"
                                          f"{sumo_said(proc)}") from None
                if time.monotonic() > deadline:
                    raise SimulationError(f"SUMO (traci) failed to start: port {port} not open "
                                          f"after {_TRACI_CONNECT_S:g} s") from None
                time.sleep(0.05)
        if handshake:  # a co-simulation's SUMO answers only once every client is there
            try:
                api.getVersion()
            except Exception as exc:  # SUMO opened the port, then failed to load: its reason
                if type(exc).__name__ != "FatalTraCIError" and not isinstance(exc, OSError):
                    raise
                try:
                    proc.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    pass
                raise SimulationError(
                    f"SUMO (traci) failed to start{sumo_said(proc, first=True) or ': ' + _first_line(exc)}"
                ) from None
        return api
    except BaseException:  # an error or an interrupt: SUMO must not outlive it
        _stop_process(proc, grace_s=0.0)
        raise


class _StartWatch:
    """While charsim connects to the SUMO it started, a watcher that kills SUMO if charsim
    dies (SIGKILL, the OOM killer: nothing of charsim runs then).

    SUMO loading, or waiting for all of a co-simulation's clients, sits in ``accept()``
    and never notices that charsim is gone: it stayed on its port. The watcher is a shell
    in a session of its own (a signal to charsim's process group misses it) reading a
    pipe only charsim holds: end of file without ``release`` kills SUMO's process group.
    It is released once the connection stands; from then on SUMO ends with its
    connections, as it always does (alone, when charsim's closes; in a co-simulation it
    runs on for the other clients, also after charsim has left).
    """

    _SCRIPT = 'read x; [ "$x" = release ] || kill -KILL "-$1" 2>/dev/null'

    def __init__(self, proc: subprocess.Popen) -> None:
        self._watch: subprocess.Popen | None = None
        if os.name != "posix" or not os.path.exists("/bin/sh"):
            return
        try:
            self._watch = subprocess.Popen(
                ["/bin/sh", "-c", self._SCRIPT, "charsim-sumo-watch", str(proc.pid)],
                stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True)
        except OSError as exc:  # pragma: no cover - no shell: nothing watches
            log.debug("no watcher for SUMO: %s", exc)

    def release(self) -> None:
        """charsim is connected (or has stopped SUMO itself): the watcher exits."""
        w, self._watch = self._watch, None
        if w is None:
            return
        try:
            w.stdin.write(b"release\n")  # type: ignore[union-attr]
            w.stdin.close()  # type: ignore[union-attr]
        except OSError:
            pass
        try:
            w.wait(timeout=2.0)
        except subprocess.TimeoutExpired:  # pragma: no cover
            w.kill()
            w.wait()


def _guard_traci(api: Any, port: int | None) -> None:
    """Turn a broken TraCI connection into :class:`SimulationLost` at its one choke point.

    Every TraCI command goes through the connection's ``_sendExact``; when SUMO dies the
    socket read comes back empty (traci raises ``FatalTraCIError``) or the send fails
    (``BrokenPipeError``). Raised from here, the error is a :class:`CharsimError` for the
    CLI's one-line message, and it is not one of the TraCI exceptions the world catches
    to skip a vehicle that just left, so the run stops at the first broken call.
    """
    import traci.exceptions as te

    send = api._sendExact

    def guarded() -> Any:
        try:
            return send()
        except te.FatalTraCIError as exc:
            raise SimulationLost(f"lost the connection to SUMO (traci, port {port}): "
                                 f"{_first_line(exc)} SUMO has stopped or crashed") from None
        except OSError as exc:
            raise SimulationLost(f"lost the connection to SUMO (traci, port {port}): "
                                 f"{exc.strerror or exc}; SUMO has stopped or crashed") from None

    api._sendExact = guarded


def _stop_process(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """Wait ``grace_s`` for ``proc`` to exit after its close command; then SIGTERM, then
    SIGKILL its process group (SUMO runs in a group of its own); then release its start
    watcher, if it still has one."""
    try:
        _stop_group(proc, grace_s)
    finally:
        watch = getattr(proc, "start_watch", None)
        if watch is not None:
            watch.release()


def _stop_group(proc: subprocess.Popen, grace_s: float) -> None:
    try:
        proc.wait(timeout=grace_s)
        return
    except subprocess.TimeoutExpired:
        if grace_s > 0:
            log.warning("SUMO (pid %d) did not exit after close; terminating it", proc.pid)
    # SIGTERM only asks: SUMO serving a TraCI client says it will "exit gracefully" and
    # goes on serving the others. On the abort path (grace_s 0: a co-simulation's SUMO
    # stopped at once) the others must not run on alone: SIGKILL follows soon.
    term_s = 5.0 if grace_s > 0 else 0.5
    for sig, wait_s in ((signal.SIGTERM, term_s), (signal.SIGKILL, None)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:  # already gone
            pass
        except PermissionError:  # pragma: no cover - not our group after all
            proc.send_signal(sig)
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


def sumo_said(proc: subprocess.Popen, first: bool = False) -> str:
    """``": <SUMO's last error line>"`` (``first``: its first, the cause of a failed load)
    from its output file, or ``""``."""
    out = getattr(proc, "output", None)
    if out is None:
        return ""
    try:
        out.seek(0)
        line = _error_line(out.read(), first)
    except (OSError, ValueError):
        return ""
    return f": {line}" if line else ""


def _error_line(said: bytes, first: bool = False) -> str | None:
    """SUMO's first (or last) ``Error...`` line in what it printed; without one, its last
    line that is no warning (sumo-gui's ``FXApp::openDisplay: unable to open display``)."""
    lines = [ln.strip() for ln in said.decode(errors="replace").splitlines()]
    errors = [ln for ln in lines if ln.startswith("Error")]
    if errors:
        return errors[0] if first else errors[-1]
    rest = [ln for ln in lines if ln and not ln.startswith(("Warning", "Loading", "Retrying"))]
    return rest[-1] if rest else None


def _start_libsumo(libsumo: Any, cmd: list[str]) -> None:
    """``libsumo.start(cmd)``, with SUMO's reason in the error when it fails to load.

    In process, SUMO prints why (``Error: Unknown edge ...``) on the process's stderr and
    libsumo raises a bare "Process Error". So stderr (file descriptor 2, where SUMO's C++
    writes) goes to a temporary file while SUMO loads: on failure its first error line is
    the message (and nothing else is printed); on success what SUMO printed is passed on.

    Raises:
        SimulationError: SUMO failed to load.
    """
    cap = saved = None
    try:
        sys.stderr.flush()
        saved = os.dup(2)
        cap = tempfile.TemporaryFile(prefix="charsim-sumo-")
    except (OSError, ValueError):  # no usable stderr (or no temporary file): no capture
        if saved is not None:
            os.close(saved)
        cap = saved = None
    failure: BaseException | None = None
    try:
        if saved is not None:
            os.dup2(cap.fileno(), 2)  # type: ignore[union-attr]
        try:
            libsumo.start(cmd)
        except Exception as exc:  # libsumo raises its own TraCIException
            failure = exc
        finally:
            if saved is not None:
                os.dup2(saved, 2)
                os.close(saved)
        said = b""
        if cap is not None:
            cap.seek(0)
            said = cap.read()
    finally:
        if cap is not None:
            cap.close()
    if failure is None:
        if said:
            os.write(2, said)
        return
    raise SimulationError(f"SUMO failed to start: {_error_line(said, first=True) or _first_line(failure)}")


def check_port_free(port: int) -> None:
    """Refuse a TCP port something already listens on (before SUMO is started on it).

    Raises:
        SimulationError: the port is taken (another program, or a SUMO left running).
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as SUMO binds it
        try:
            s.bind(("", int(port)))
        except OSError as exc:
            raise SimulationError(
                f"TraCI port {port} is in use ({exc.strerror or exc}): another program or a "
                "SUMO still running listens on it; pick another --port or stop that process"
            ) from None


def _join_lockstep(api: Any, port: int, num_clients: int | None, order: int,
                   timeout_s: float) -> None:
    """Take TraCI client ``order`` and wait, at most ``timeout_s``, for the other clients
    (``num_clients``: how many SUMO waits for; None: someone else's SUMO, not known).

    SUMO answers no client's command before all ``num_clients`` have connected, so the
    first command (``getVersion``) blocks until then; a read timeout bounds that wait.

    Raises:
        SimulationError: the order is taken, the others did not connect in time, or SUMO
            ended while waiting.
    """
    import traci.exceptions as te

    others = None if num_clients is None else num_clients - 1
    log.info("waiting up to %g s on port %d for %s other TraCI client(s)", timeout_s, port,
             "the" if others is None else others)
    proc = getattr(api, "_process", None)
    sock = api._socket
    sock.settimeout(timeout_s)  # traci reports a timed-out read as "connection closed"
    t0 = time.monotonic()
    step = "waiting for the other clients"
    try:
        api.getVersion()  # answered once all clients are connected
        step = f"asking for client order {order}"
        api.setOrder(int(order))
        api.simulation.getTime()
    except Exception as exc:
        # SUMO answered with an error (the order is taken): a TraCIException, matched by name
        # since traci's exception classes can be loaded twice (traci and libsumo's traci)
        if type(exc).__name__ != "TraCIException" and not isinstance(exc, te.TraCIException):
            if not isinstance(exc, (te.FatalTraCIError, OSError)) \
                    and type(exc).__name__ != "FatalTraCIError":
                raise
            _lost(exc, proc, t0, timeout_s, port, others, num_clients, step)
        raise SimulationError(f"TraCI client order {order} on port {port} is refused by SUMO "
                              f"({_first_line(exc)}); give charsim another --order") from None
    finally:
        try:
            sock.settimeout(None)
        except OSError:
            pass
    log.info("all %d TraCI clients connected on port %d", num_clients, port)


#: The cadence the shipped IIN and policy were trained at [s].
TRAINED_STEP_S = 0.1



def _lost(exc: BaseException, proc: Any, t0: float, timeout_s: float, port: int,
          others: int | None, num_clients: int | None, step: str) -> None:
    """Raise the SimulationError for a connection lost while joining the lockstep."""
    code = proc.poll() if proc is not None else None
    if code is None and time.monotonic() - t0 >= timeout_s - 0.05 and num_clients is None:
        raise SimulationError(  # attached: someone else's SUMO waits for clients of its own
            f"waited {timeout_s:g} s on port {port} for the other TraCI clients that SUMO "
            f"waits for (its --num-clients); not all came: start them, or raise "
            f"--client-timeout") from None
    if code is None and time.monotonic() - t0 >= timeout_s - 0.05:
        raise SimulationError(
            f"waited {timeout_s:g} s on port {port} for {others} other TraCI client(s) "
            f"(--num-clients {num_clients}); none came: start them with "
            f"traci.init(port={port}) and setOrder, or raise sim.client_timeout"
        ) from None
    how = f"exited with code {code}" if code is not None else "closed the connection"
    hint = "; is the order taken by another client? give charsim another --order" \
        if step.startswith("asking") else ""
    raise SimulationError(f"SUMO on port {port} {how} while {step} "
                          f"({_first_line(exc)}){hint}") from None


def observe_stride(step_length: float, cadence: float = TRAINED_STEP_S) -> int:
    """SUMO steps per observation so that charsim observes at ``cadence`` [s].

    Raises:
        SimulationError: ``step_length`` does not divide ``cadence`` (the IIN would read
            (o, a) pairs at another time step than it was trained on).
    """
    ratio = cadence / float(step_length)
    k = int(round(ratio))
    if k < 1 or abs(ratio - k) > 1e-6:
        raise SimulationError(
            f"SUMO's step length {step_length:g} s does not divide the {cadence:g} s cadence the "
            f"IIN was trained at ({cadence:g} / {step_length:g} = {ratio:.3g} steps); run SUMO with a "
            f"--step-length of {cadence:g} s divided by a whole number (0.1, 0.05, 0.02, 0.01 ...)"
        )
    return k


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def sumo_command(gui: bool = False) -> str:
    """Path of the ``sumo`` (or ``sumo-gui``) binary of the installed SUMO."""
    return sumo_binary("sumo-gui" if gui else "sumo")


def exception_types() -> tuple[type[BaseException], ...]:
    """The exception classes SUMO raises for a failed command (both backends)."""
    sumo_home()  # before libsumo's import, which sets SUMO_HOME to a data-only copy
    types: list[type[BaseException]] = []
    try:
        # libsumo's import replaces traci.exceptions.TraCIException with its own class; a
        # traci connection raises the class its module held when it was imported (either)
        import traci.connection as tconn
        import traci.exceptions as te

        types += [te.TraCIException, te.FatalTraCIError,
                  tconn.TraCIException, tconn.FatalTraCIError]
    except ImportError:  # pragma: no cover
        pass
    try:
        import libsumo

        types.append(libsumo.TraCIException)
    except (ImportError, AttributeError):  # pragma: no cover
        pass
    return tuple(dict.fromkeys(types))
