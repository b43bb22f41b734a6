"""The session worker: the one place where the service touches Session, World and the live IIN.

Every session lives in a worker of its own (libsumo allows one simulation per process):
a spawned process (:func:`process_main`) or a Ray actor (:mod:`charsim.service.ray_backend`),
both around a :class:`SessionWorker`. The API process never imports this module's
dependencies (``charsim.session`` and below are imported inside the functions), so it never
loads libsumo.

Protocol (plain tuples, pickled over a pipe):

- commands in: ``("step", req, n)``, ``("run", req)``, ``("pause", req)``,
  ``("vehicles", req)``, ``("network", req)``, ``("close", req)``, ``("subscribers", n)``;
- messages out: ``("ready", info)``, ``("status", status)``, ``("frames", [(json_text, step),
  ...])``, ``("reply", req, ok, payload)``, ``("finished", status)``, ``("closed", status)``,
  ``("failed", reason)``.

Frames of consecutive steps go up together, at most :data:`FLUSH_S` after the first of them
was built (and always before the worker waits, answers or ends): one message per frame cost
~0.1 ms of the worker's time a step on the 2-core VM, most of it the write itself.

Stream frames are JSON text, encoded once in the worker (:class:`~charsim.service.models.Frame`
without ``dropped``, which the server appends per subscriber); the ``step`` reply is JSON text
too (a :class:`~charsim.service.models.StepOut`, sent on by the server as it is); the other
replies carry JSON-ready dicts.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
import xml.etree.ElementTree as ET
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from charsim.errors import SimulationLost

log = logging.getLogger(__name__)

Emit = Callable[[tuple], None]
BREAK_AFTER_S = 2.0
"""[s] An attached session being deleted waits this long for its step to come back (SUMO's
other clients may hold it up for good: a paused sumo-gui) before it breaks it off."""
# the noise warning's advice in a service session, which cannot name an IIN file
SERVICE_NOISE_HINT = ("the service runs its shipped IINs only: train one at this noise with "
                      "charsim train iin --noise, and run it with charsim run --iin")
STATUS_INTERVAL = 0.25  # [s] wall time between status messages while stepping
FLUSH_S = 0.008  # [s] longest a built frame waits to go up with the next ones


class StepBroken(BaseException):
    """An attached session's exchange with SUMO broken off (its delete while SUMO's other
    clients held its step up, or SIGTERM): nothing more is asked of that SUMO; the session
    leaves it, which lets it run on for the others. Killing the worker instead would drop
    the connection, and SUMO ends the simulation for every client when one vanishes."""


def _r(v: float, nd: int = 4) -> float:
    return round(float(v), nd)


def encode(obj: Any) -> str:
    """Compact JSON text (orjson: ~15x faster than ``json.dumps`` on a frame; NaN -> null)."""
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY).decode()


class SessionWorker:
    """Owns one :class:`~charsim.session.Session` and answers the service's commands.

    Args:
        cfg: the scenario as a plain dict (already validated by the API).
        mode: ``lockstep`` or ``realtime``.
        realtime_factor: simulated seconds per wall second in realtime mode (0 = flat out).
        run_dir: the run directory (finalised with the files of ``charsim run``).
        emit: sends one message up to the API.
        interrupted: True once the session is being deleted (set by the API beside the
            command queue): a lockstep ``step`` of many steps stops at the next step
            instead of running them all before the close behind it is read.
    """

    def __init__(self, cfg: dict[str, Any], mode: str, realtime_factor: float, run_dir: str,
                 emit: Emit, interrupted: Callable[[], bool] | None = None) -> None:
        self.cfg_dict = cfg
        self.interrupted = interrupted or (lambda: False)
        self.mode = mode
        self.factor = float(realtime_factor)
        self.run_dir = Path(run_dir)
        self.emit = emit
        self.session: Any = None
        self.running = False
        self.subscribers = 0
        self.done = False  # finished and saved
        self.lag: float | None = None
        self._anchor_wall = 0.0
        self._anchor_sim = 0.0
        self._last_status = 0.0
        self._rate: deque[tuple[float, int]] = deque(maxlen=64)
        self._final: tuple[dict[str, Any], dict[str, Any], dict[str, Any]] | None = None
        self._frames: list[tuple[str, int]] = []  # built, not yet sent
        self._frames_t0 = 0.0  # when the oldest of them was built
        self._step_s = 0.0  # wall time of the last step [s]
        self.lost = False  # attached: the SUMO it joined has ended, or the exchange was broken
        self.in_step = False  # inside the session's step (where SUMO's other clients hold us)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Build and start the session (or join someone else's SUMO: the ``attach`` entry
        of the config), mark the run directory incomplete, emit ``ready``."""
        a = self.cfg_dict.get("attach")
        if a is not None:
            from charsim.pipeline import attach_session

            self.session = attach_session(a["port"], host=a["host"], order=a["order"],
                                          steps=a["steps"], timeout_s=a["client_timeout"],
                                          model=a["model"])
        else:
            from charsim.config import build_config
            from charsim.pipeline import build_session

            self.session = build_session(build_config(self.cfg_dict, source="session"))
        live = self.session.hooks.get("inference")
        if live is not None:  # the service takes shipped IINs only: no file to name here
            live.noise_hint = SERVICE_NOISE_HINT
        # records stream into the run directory in chunks (marked INCOMPLETE until
        # finalised): a worker that is killed loses at most the last chunk
        self.session.record_to(self.run_dir, overwrite=True, in_place=True)
        self.session.start()
        self.emit(("ready", {"total_steps": int(self.session.cfg.sim.steps), "pid": os.getpid(),
                             "warnings": self.session.warnings}))
        self.emit(("status", self.status()))

    @property
    def attached(self) -> dict[str, Any] | None:
        """The ``attach`` entry of ``summary.json`` of an attached session (else None)."""
        hook = self.session.hooks.get("attach") if self.session is not None else None
        return getattr(hook, "info", None)

    def finalise(self, ended: str | None = None) -> None:
        """Write the run directory (the same files as ``charsim run``); idempotent.
        ``ended``: why an attached session left (its ``attach.ended``)."""
        if self.done or self.session is None:
            return
        info = self.attached
        if info is not None and info.get("ended") is None:
            info["ended"] = ended or ("empty" if self.session.world.sumo_empty else "steps")
        # what the API may still ask once SUMO is left (save leaves it first)
        self._final = (self.status(), self.frame(), self.vehicles())
        self.session.save(complete=True)  # a session ends where its client ends it
        self.done = True

    def close(self) -> None:
        if self.session is not None:
            try:
                self.finalise("closed")
            finally:
                self.session.close()

    def fail(self, exc: BaseException) -> str:
        """The session failed (in its start or a step): its run directory marked with the
        reason (what was recorded up to the last chunk stays), SUMO stopped; the reason."""
        reason = failure_reason(exc)
        if self.session is not None:
            try:
                self.session.abandon(reason)
            except OSError:  # the disk refused the marker: the failure is the news
                log.debug("session: marking its run directory failed", exc_info=True)
            finally:
                self.session.close()
        return reason

    # ------------------------------------------------------------------ reporting
    def status(self) -> dict[str, Any]:
        if self.done and self._final is not None:
            return {**self._final[0], "running": False}
        s = self.session
        w = s.world
        c = w.counts
        gone = self.lost  # an attached session whose SUMO ended: nothing left to ask it
        now = time.perf_counter()
        self._rate.append((now, w.step_count))
        t0, k0 = self._rate[0]
        rate = (w.step_count - k0) / (now - t0) if now - t0 > 0.2 else None
        return {
            "step": int(w.step_count), "time": _r(w.time),
            "counts": {"vehicles": 0 if gone else w.vehicle_count(),
                       "controlled": 0 if gone else len(w.observe()),
                       "inserted": c.inserted, "inserted_controlled": c.inserted_controlled,
                       "arrived": c.arrived, "collisions": c.collisions, "teleports": c.teleports},
            "lag_s": None if self.lag is None else _r(self.lag, 3),
            "steps_per_s": None if rate is None else _r(rate, 1),
            "running": self.running,
        }

    def _estimate(self, vid: str) -> Any:
        live = self.session.hooks.get("inference")
        return live.online.estimate(vid) if live is not None else None

    def frame(self) -> dict[str, Any]:
        """Every vehicle now with its live estimate, and the last step's events.

        Built column-wise (one gather of the estimates, NumPy rounding): it is built every
        step a stream subscriber listens, on the worker's own clock.
        """
        if self.done and self._final is not None:
            return self._final[1]
        if self.lost:
            return self._empty()
        snap = self.session.world.snapshot()
        ids = snap.ids
        live = self.session.hooks.get("inference")
        n = len(ids)
        if live is not None and n:
            mu, sigma, seen = live.online.estimate_arrays(ids)
            has = (seen > 0).tolist()
            mus = np.round(mu, 4).tolist()
            sigmas = np.round(sigma, 4).tolist()
            seen_l = seen.tolist()
        else:
            has, mus, sigmas, seen_l = [False] * n, [None] * n, [None] * n, [0] * n
        xs = np.round(np.asarray(snap.x, dtype=float), 2).tolist()
        ys = np.round(np.asarray(snap.y, dtype=float), 2).tolist()
        angles = np.round(np.asarray(snap.angle, dtype=float), 1).tolist()
        speeds = np.round(np.asarray(snap.speed, dtype=float), 3).tolist()
        vehicles = [
            {"id": vid, "kind": kind, "x": x, "y": y, "angle": ang, "speed": sp, "lane": lane,
             "c_mu_hat": m if h else None, "c_sigma_hat": sg if h else None,
             "steps_seen": k if h else 0}
            for vid, kind, x, y, ang, sp, lane, h, m, sg, k in zip(
                ids, snap.kind, xs, ys, angles, speeds, snap.lane, has, mus, sigmas, seen_l)
        ]
        events = [{"vehicle_id": v, "event": e} for v, e in snap.events]
        return {"step": snap.step, "time": _r(snap.time), "vehicles": vehicles, "events": events,
                "wall_time": time.time()}

    def _empty(self) -> dict[str, Any]:
        """The frame of a network that is gone (an attached session's SUMO ended)."""
        w = self.session.world
        return {"step": int(w.step_count), "time": _r(w.time), "vehicles": [], "events": [],
                "wall_time": time.time()}

    def vehicles(self) -> dict[str, Any]:
        if self.done and self._final is not None:
            return self._final[2]
        if self.lost:
            return {k: v for k, v in self._empty().items() if k in ("step", "time", "vehicles")}
        w = self.session.world
        snap = w.snapshot()
        out = []
        for i, vid in enumerate(snap.ids):
            kind = snap.kind[i]
            row: dict[str, Any] = {
                "id": vid, "kind": kind, "x": snap.x[i], "y": snap.y[i], "angle": snap.angle[i],
                "speed": snap.speed[i], "lane": snap.lane[i], "edge": snap.edge[i],
                "character": None, "estimate": None,
            }
            rec = w.records.get(vid)
            if kind == "controlled" and rec is not None and rec.character is not None:
                row["character"] = {"c_mu": [float(v) for v in rec.character.mu],
                                    "c_sigma": [float(v) for v in rec.character.sigma]}
            est = self._estimate(vid)  # every observed vehicle (observer.targets)
            if est is not None:
                row["estimate"] = {"c_mu": [float(v) for v in est.mu],
                                   "c_sigma": [float(v) for v in est.sigma],
                                   "steps": int(est.steps)}
            out.append(row)
        return {"step": snap.step, "time": _r(snap.time), "vehicles": out}

    def network(self) -> dict[str, Any]:
        return read_network(self.session.world.net_path)

    # ------------------------------------------------------------------ stepping
    def step_once(self, frame: bool) -> tuple[dict[str, Any], str] | None:
        """One simulation step; emits its frame when subscribed; finalises at the end.

        Returns the frame and its JSON text when one was built (``frame`` or subscribers).
        """
        t = time.perf_counter()
        self.in_step = True
        try:
            self.session.step()
        except SimulationLost:
            if self.attached is None:
                raise
            self.lost = True  # SUMO ended the simulation (or died): the session ends here
        finally:
            self.in_step = False
        self._step_s = time.perf_counter() - t
        out = None
        if (frame or self.subscribers) and not self.lost:
            fr = self.frame()
            # encoded here, once: the server forwards the text to every subscriber as it is
            # (pickling a str costs nothing; the nested dict cost the server ~2 ms a frame)
            out = (fr, encode(fr))
            if self.subscribers:
                self._queue_frame(out[1], fr["step"])
        now = time.perf_counter()
        if now - self._last_status >= STATUS_INTERVAL:
            self._last_status = now
            self.emit(("status", self.status()))
        if self.session.finished or self.lost:
            self.running = False
            self.flush()
            self.finalise("sumo" if self.lost else None)
            self.emit(("finished", self.status()))
        return out

    def _queue_frame(self, text: str, step: int) -> None:
        now = time.perf_counter()
        if not self._frames:
            self._frames_t0 = now
        self._frames.append((text, step))
        # send now if the next step's frame would be built later than FLUSH_S after the first
        if now - self._frames_t0 + self._step_s >= FLUSH_S:
            self.flush()

    def flush(self) -> None:
        """Send the frames built so far (one message)."""
        if self._frames:
            frames, self._frames = self._frames, []
            self.emit(("frames", frames))

    def step(self, n: int) -> str:
        """Run ``n`` steps; the reply as JSON text (:class:`~charsim.service.models.StepOut`).

        Text, not a dict: the server answers with it as it is, instead of validating and
        encoding a frame of every vehicle once more per request.
        """
        if self.done:
            raise ValueError("the session has finished; no steps are left to run")
        if self.mode != "lockstep":
            raise ValueError("step is for lockstep sessions; this one is realtime (use run/pause)")
        out: tuple[dict[str, Any], str] | None = None
        for k in range(n):
            if self.interrupted():  # DELETE: the close queued behind this request comes next
                self.flush()
                raise ValueError(f"the session was deleted after {k} of the {n} steps asked")
            out = self.step_once(frame=k == n - 1 or self.session.finished)
            if self.done:
                break
        if out is None:  # it finished before the n-th step
            fr = self.frame()
            out = (fr, encode(fr))
        self.flush()
        self.emit(("status", self.status()))
        fr, text = out
        return (f'{{"step":{int(fr["step"])},"time":{encode(fr["time"])},'
                f'"frame":{text[:-1]},"dropped":0}}}}')

    def set_running(self, on: bool) -> dict[str, Any]:
        if self.mode != "realtime":
            raise ValueError("run/pause are for realtime sessions; this one is lockstep (use step)")
        if self.done:
            raise ValueError("the session has finished")
        if on and not self.running:
            self._anchor_wall = time.perf_counter()
            self._anchor_sim = self.session.world.time
        self.running = on
        if not on:
            self.lag = None
            self.flush()
        st = self.status()
        self.emit(("status", st))
        return st

    def wait_s(self) -> float:
        """Wall seconds until the next realtime step is due (0 = now); frames not sent yet
        go up first when there is a wait (the caller waits for a command meanwhile)."""
        if self.factor <= 0:
            return 0.0
        w = self.session.world
        due = self._anchor_wall + (w.time - self._anchor_sim) / self.factor
        wait = max(0.0, due - time.perf_counter())
        if wait > 0:
            self.flush()
        return wait

    def realtime_step(self) -> None:
        if self.factor > 0:
            w = self.session.world
            due = self._anchor_wall + (w.time - self._anchor_sim) / self.factor
            self.lag = max(0.0, time.perf_counter() - due)
        self.step_once(frame=False)

    def broken(self) -> None:
        """The exchange with SUMO was broken off (:class:`StepBroken`): ask SUMO nothing
        more; the close that follows leaves it and writes the run directory."""
        self.lost = True
        self.running = False
        self.flush()

    # ------------------------------------------------------------------ commands
    def handle(self, cmd: tuple) -> bool:
        """Answer one command; False once the worker should stop."""
        op = cmd[0]
        if op == "subscribers":
            self.subscribers = int(cmd[1])
            return True
        req = cmd[1]
        try:
            if op == "step":
                payload: Any = self.step(int(cmd[2]))
            elif op == "run":
                payload = self.set_running(True)
            elif op == "pause":
                payload = self.set_running(False)
            elif op == "vehicles":
                payload = self.vehicles()
            elif op == "network":
                payload = self.network()
            elif op == "close":
                self.running = False
                self.flush()
                self.close()
                self.emit(("closed", self.status()))  # where it stopped: the final state
                self.emit(("reply", req, True, None))
                return False
            else:
                raise ValueError(f"unknown command {op!r}")
        except ValueError as exc:  # a request the session cannot do now: the client's error
            self.emit(("reply", req, False, str(exc)))
            return True
        except StepBroken:  # attached: its delete broke off a step SUMO's other clients held
            self.broken()
            self.emit(("reply", req, False, ("the session was deleted while SUMO's other "
                                             "clients held its step up")))
            return True
        self.emit(("reply", req, True, payload))
        return True


def read_network(net_path: str | Path) -> dict[str, Any]:
    """Lane shapes of a SUMO ``.net.xml`` (plain XML: no SUMO call needed) [m]."""
    lanes = []
    xs: list[float] = []
    ys: list[float] = []
    for _, el in ET.iterparse(str(net_path), events=("end",)):
        if el.tag != "edge":
            continue
        internal = el.get("function") == "internal"
        for ln in el.findall("lane"):
            pts = [[float(a) for a in p.split(",")[:2]] for p in ln.get("shape", "").split()]
            if len(pts) < 2:
                continue
            xs += [p[0] for p in pts]
            ys += [p[1] for p in pts]
            lanes.append({"id": ln.get("id", ""), "shape": pts,
                          "width": float(ln.get("width", 3.2)), "internal": internal})
        el.clear()
    bbox = [min(xs), min(ys), max(xs), max(ys)] if xs else [0.0, 0.0, 1.0, 1.0]
    return {"bbox": bbox, "lanes": lanes}


# ---------------------------------------------------------------------- process backend
def _watch_parent(parent: int, grace: float = 10.0) -> None:
    """Exit the worker if the API process is gone (a SIGKILLed server leaves no orphans)."""
    while True:
        time.sleep(0.5)
        if os.getppid() != parent:
            time.sleep(grace)  # the main loop sees the closed pipe and finalises first
            os._exit(3)


def process_main(conn: Any, cfg: dict[str, Any], mode: str, realtime_factor: float,
                 run_dir: str, parent: int, interrupt: Any = None) -> None:
    """Entry point of a spawned session worker: serve commands from ``conn`` until closed
    (``interrupt``: a multiprocessing Event the API sets when it deletes the session)."""
    # Ctrl-C in a terminal reaches the whole process group: the server closes its sessions
    # in order, so the worker must not die first. SIGTERM (the server's last resort) stays.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()
    lock = threading.Lock()

    def emit(msg: tuple) -> None:
        with lock:
            conn.send(msg)

    worker = SessionWorker(cfg, mode, realtime_factor, run_dir, emit,
                           interrupted=None if interrupt is None else interrupt.is_set)
    terminated = threading.Event()
    if cfg.get("attach") is not None:
        _break_steps_off(worker, interrupt, terminated)
    try:
        worker.start()
    except StepBroken:  # SIGTERM while joining: what was opened is left
        _send_quietly(conn, ("failed", worker.fail(SimulationLost("stopped while joining SUMO"))))
        return
    except Exception as exc:  # anything that stops the session starting is its failure reason
        log.debug("session start failed", exc_info=True)
        _send_quietly(conn, ("failed", worker.fail(exc)))
        return
    try:
        alive = True
        while alive:
            try:
                if worker.running:
                    if conn.poll(worker.wait_s()):
                        alive = worker.handle(conn.recv())
                    elif worker.running:
                        worker.realtime_step()
                else:
                    alive = worker.handle(conn.recv())
            except StepBroken:  # a realtime step broken off: the close comes next
                worker.broken()
            if terminated.is_set():  # SIGTERM (the server's last resort): leave and write
                worker.broken()
                try:
                    worker.finalise("SIGTERM")
                    worker.close()
                except Exception:  # noqa: BLE001 - a save cut short: SUMO was left first
                    log.debug("session close after SIGTERM", exc_info=True)
                _send_quietly(conn, ("closed", worker.status()))
                return
    except (EOFError, BrokenPipeError, ConnectionResetError):  # the API process is gone
        worker.close()
    except Exception as exc:  # a simulation error: the session fails with its reason
        log.debug("session failed", exc_info=True)
        _send_quietly(conn, ("failed", worker.fail(exc)))


def _break_steps_off(worker: SessionWorker, interrupt: Any, terminated: threading.Event) -> None:
    """An attached session's worker is never killed in a step: that would drop its
    connection, and SUMO would end the simulation for every client. A delete
    (``interrupt``) that finds a step still held up after :data:`BREAK_AFTER_S`, and
    SIGTERM at any time, raise :class:`StepBroken` in the main thread instead, which breaks
    the exchange off; the session then leaves SUMO (which runs on for its other clients)
    and writes its run directory."""
    main = threading.main_thread().ident

    def on_signal(signum: int, _frame: Any) -> None:
        if signum == signal.SIGTERM:
            terminated.set()
            raise StepBroken
        if worker.in_step:  # SIGUSR1 from the watcher: only a step is broken off
            raise StepBroken

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGUSR1, on_signal)
    if interrupt is None:
        return

    def watch() -> None:
        interrupt.wait()
        end = time.monotonic() + BREAK_AFTER_S
        while worker.in_step and time.monotonic() < end:
            time.sleep(0.02)
        if worker.in_step and main is not None:
            signal.pthread_kill(main, signal.SIGUSR1)

    threading.Thread(target=watch, name="charsim-break-steps", daemon=True).start()


def failure_reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _send_quietly(conn: Any, msg: tuple) -> None:
    try:
        conn.send(msg)
    except OSError:
        pass
