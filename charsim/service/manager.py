"""Sessions of the service: their workers, states, requests and stream subscribers.

Runs in the API process (asyncio). Each session's worker is a spawned process (or a Ray
actor, :mod:`charsim.service.ray_backend`). A process worker's pipe is read and written by
the event loop itself, without blocking (:class:`_PipeProtocol`); a Ray worker is polled by
a reader thread that hands its messages to the loop. Frames fan out to bounded
per-subscriber queues: in realtime mode a full queue drops its oldest frame and counts it
for that subscriber alone; in lockstep mode the fan-out waits for room, so every frame
reaches every subscriber (and a slow subscriber slows the stepping, never loses frames).
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import multiprocessing as mp
import os
import pickle
import signal
import socket
import struct
import threading
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field
from multiprocessing.reduction import ForkingPickler as _ForkingPickler
from pathlib import Path
from typing import Any

from charsim.errors import CharsimError

_I32 = struct.Struct("!i")
_U64 = struct.Struct("!Q")

log = logging.getLogger(__name__)

SUBSCRIBER_QUEUE = 32  # [frames] per subscriber
REQUEST_TIMEOUT = 600.0  # [s] a command the worker does not answer fails after this
CLOSE_TIMEOUT = 60.0  # [s] a worker finalising its run directory gets this long at shutdown
STARTING_STOP_S = 1.0  # [s] a session deleted while it starts: then its worker is stopped
SLOW_SUBSCRIBER_S = 30.0  # [s] a lockstep subscriber with no room for a frame this long is dropped
KEEP_ENDED = 100  # closed or failed sessions still listed (older ones are forgotten)
_END = object()
TERMINAL = ("finished", "failed", "closed")


class ServiceError(CharsimError):
    """A request the service refuses: HTTP status, message, offending field."""

    def __init__(self, status: int, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.field = field


@dataclass(eq=False)
class Subscriber:
    """One stream client: its bounded queue of encoded frames and its dropped count."""

    every: int
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(SUBSCRIBER_QUEUE))
    dropped: int = 0
    closed: bool = False
    #: the stream handler's task, cancelled when the subscriber is dropped: a client that
    #: reads nothing leaves its handler waiting on the socket for good
    task: asyncio.Task | None = None


def _signal_name(code: int | None) -> str:
    if code is None:
        return "is gone"
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


class _PipeProtocol(asyncio.Protocol):
    """A process worker's pipe, read and written by the event loop itself.

    The bytes are :class:`multiprocessing.connection.Connection`'s, which the worker uses:
    each message is a 4-byte big-endian length (-1, then 8 bytes, past 2 GiB) and a pickle.
    Reading in the loop, not in a thread of its own, saves two thread hand-offs per batch
    of messages (the reader's wake-up, then the loop's); a message read in part waits in
    the buffer, so the loop never blocks on a worker that stops mid-write.
    """

    def __init__(self, on_messages: Any, on_lost: Any) -> None:
        self.on_messages = on_messages
        self.on_lost = on_lost
        self.transport: asyncio.Transport | None = None
        self.buf = bytearray()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def data_received(self, data: bytes) -> None:
        buf = self.buf
        buf += data
        msgs = []
        pos = 0
        end = len(buf)
        while end - pos >= 4:
            (size,) = _I32.unpack_from(buf, pos)
            head = 4
            if size == -1:  # multiprocessing's header of a message past 2 GiB
                if end - pos < 12:
                    break
                (size,) = _U64.unpack_from(buf, pos + 4)
                head = 12
            if end - pos - head < size:
                break
            try:
                msgs.append(pickle.loads(buf[pos + head: pos + head + size]))
            except Exception:  # not the worker's bytes: nothing more can be read
                log.exception("a session worker's pipe carried a message that does not load")
                if self.transport is not None:
                    self.transport.close()
                break
            pos += head + size
        if pos:
            del buf[:pos]
        if msgs:
            self.on_messages(msgs)

    def eof_received(self) -> bool:
        return False  # the transport closes; connection_lost follows

    def connection_lost(self, exc: Exception | None) -> None:
        on_lost = self.on_lost
        # the session's callbacks let go: nothing more comes, and the session (which holds
        # this protocol through its worker) is then freed when it is forgotten, not by the
        # cycle collector
        self.on_messages = self.on_lost = None
        on_lost()

    def send(self, obj: Any) -> None:
        body = _ForkingPickler.dumps(obj)
        n = len(body)
        head = _I32.pack(n) if n <= 0x7FFFFFFF else _I32.pack(-1) + _U64.pack(n)
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(head + bytes(body))


class ProcessWorker:
    """A session worker in a spawned process, talking over a duplex pipe that the event
    loop reads and writes once :meth:`open` has handed it over."""

    def __init__(self, cfg: dict[str, Any], mode: str, factor: float, run_dir: str) -> None:
        from charsim.service.worker import process_main  # light: no Session imported here

        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe(duplex=True)
        # beside the pipe: a long step reads no command until it is done, but sees this
        self._interrupt = ctx.Event()
        self.proc = ctx.Process(target=process_main, name="charsim-session",
                                args=(child, cfg, mode, factor, run_dir, os.getpid(),
                                      self._interrupt), daemon=True)
        self.proc.start()
        child.close()  # only the worker holds its end: its death reads as EOF here
        self._proto: _PipeProtocol | None = None
        self._exitcode: int | None = None  # once it has ended and its process is closed
        self._pid = self.proc.pid
        self._ending = threading.Lock()  # exit_reason and stop run in the loop's executor

    @property
    def pid(self) -> int | None:
        return self._pid

    async def open(self, loop: asyncio.AbstractEventLoop, on_messages: Any,
                   on_lost: Any) -> None:
        """Read and write the pipe from ``loop`` from now on: ``on_messages(list)`` gets
        each batch of messages read at once, ``on_lost()`` the worker's end."""
        sock = socket.socket(fileno=os.dup(self.conn.fileno()))
        _, proto = await loop.connect_accepted_socket(
            lambda: _PipeProtocol(on_messages, on_lost), sock)
        self._proto = proto

    def pause(self) -> None:
        """Read nothing more until :meth:`resume` (a lockstep subscriber has no room)."""
        self._proto.transport.pause_reading()

    def resume(self) -> None:
        self._proto.transport.resume_reading()

    def send(self, cmd: tuple) -> None:
        """A command to the worker (from the loop, after :meth:`open`)."""
        self._proto.send(cmd)

    def interrupt(self) -> None:
        """The session is being deleted: a step in progress stops at its next step."""
        self._interrupt.set()

    def exit_reason(self) -> str:
        with self._ending:
            if self._exitcode is None:
                self.proc.join(timeout=5.0)
                self._reap()
            code = self._exitcode if self._exitcode is not None else self.proc.exitcode
        return f"the session's worker (pid {self.pid}) {_signal_name(code)}"

    def stop(self, timeout: float) -> None:
        """Wait for the worker to end; terminate, then kill it if it does not."""
        with self._ending:
            if self._exitcode is None:
                self.proc.join(timeout)
                if self.proc.is_alive():
                    self.proc.terminate()
                    self.proc.join(5.0)
                if self.proc.is_alive():
                    self.proc.kill()
                    self.proc.join(5.0)
                self._reap()
        self.conn.close()

    def _reap(self) -> None:
        """An ended worker's files closed: its end of the pipe (the loop reads a copy) and
        its process object, with the two pipes multiprocessing keeps to every child it
        spawned. Now, not when the garbage collector meets the session: a server running
        for weeks would run out of file descriptors."""
        if not self.proc.is_alive():
            self._exitcode = self.proc.exitcode
            self.proc.close()
            self.conn.close()


class SessionHandle:
    """The API side of one session."""

    def __init__(self, manager: SessionManager, sid: str, cfg: dict[str, Any], mode: str,
                 factor: float, run_dir: Path) -> None:
        self.manager = manager
        self.loop = manager.loop
        self.id = sid
        self.cfg = cfg
        self.mode = mode
        self.factor = factor
        self.run_dir = run_dir
        self.state = "starting"
        self.error: str | None = None
        self.created = time.time()
        self.total_steps = int(cfg.get("sim", {}).get("steps", 0))
        self.warnings: list[str] = []  # the session's (Session.warnings), once it is ready
        self.status: dict[str, Any] = {"step": 0, "time": 0.0, "counts": {}, "lag_s": None,
                                       "steps_per_s": None}
        self.subs: list[Subscriber] = []
        self.closing = False  # being deleted: the lockstep fan-out waits for nobody
        self.ended_at: float | None = None  # [s, epoch] when it became finished, failed or closed
        self._pending: dict[int, asyncio.Future] = {}
        self._req = itertools.count(1)
        self.ended = asyncio.Event()
        self.worker: Any = None
        self.worker_pid: int | None = None
        # the worker's messages the loop got, not handled yet (see _drain)
        self._backlog: list[tuple] = []
        self._draining = False  # a lockstep fan-out waits for a subscriber's room
        self._lost = False  # the worker's pipe has ended (handled after the backlog)

    # ------------------------------------------------------------------ worker side
    async def attach(self, worker: Any) -> None:
        self.worker = worker
        self.worker_pid = getattr(worker, "pid", None)
        await worker.open(self.loop, self._on_messages, self._on_lost)

    # -- the worker's messages, as the loop gets them (a process worker's pipe, a Ray
    # worker's poll)
    def _on_messages(self, msgs: list[tuple]) -> None:
        self._backlog.extend(msgs)
        if not self._draining:
            self._drain()

    def _drain(self) -> None:
        """Handle the messages read, in order. In lockstep mode a frame that a subscriber
        has no room for stops the reading: the rest waits for that room in a task."""
        backlog = self._backlog
        i = 0
        while i < len(backlog):
            msg = backlog[i]
            i += 1
            if msg[0] != "frames":
                try:
                    self._on_message(msg)
                except Exception:  # as a loop callback's error would be: logged
                    log.exception("session %s: message %r", self.id, msg[0])
                continue
            frames = msg[1]
            if self.mode != "lockstep":
                self._fanout_drop(frames)
                continue
            k = self._fanout_now(frames)
            if k < len(frames):  # no room: read nothing more until there is
                del backlog[:i]
                self._draining = True
                self.worker.pause()
                self.loop.create_task(self._drain_later(frames[k:]))
                return
        backlog.clear()
        if self._lost:
            self._lost = False
            self.loop.create_task(self._gone_later())

    async def _drain_later(self, frames: list[tuple[str, int]]) -> None:
        try:
            await self._fanout_wait(frames)
        finally:
            self._draining = False
            self.worker.resume()
            self._drain()

    def _on_lost(self) -> None:
        self._lost = True
        if not self._draining:
            self._drain()

    async def _gone_later(self) -> None:
        reason = await self.loop.run_in_executor(None, self.worker.exit_reason)
        self._on_gone(reason)

    def _fanout_now(self, frames: list[tuple[str, int]]) -> int:
        """Lockstep: the frames every subscriber has room for, in order, queued at once;
        returns how many (the first frame someone has no room for is not queued)."""
        subs = self.subs
        for k, (body, step) in enumerate(frames):
            if not self.closing:
                for sub in subs:
                    if not sub.closed and not step % sub.every and sub.queue.full():
                        return k
            for sub in subs:
                if sub.closed or step % sub.every:
                    continue
                q = sub.queue
                if q.full():  # closing: nobody is waited for
                    q.get_nowait()
                    sub.dropped += 1
                q.put_nowait(body)
        return len(frames)

    def _on_message(self, msg: tuple) -> None:
        kind = msg[0]
        if kind == "reply":
            fut = self._pending.pop(msg[1], None)
            if fut is not None and not fut.done():
                if msg[2]:
                    fut.set_result(msg[3])
                else:
                    fut.set_exception(ServiceError(409, str(msg[3])))
        elif kind == "status":
            self._set_status(msg[1])
        elif kind == "ready":
            self.worker_pid = msg[1].get("pid")
            self.total_steps = int(msg[1]["total_steps"])
            self.warnings = [str(w) for w in msg[1].get("warnings", ())]
            if self.state == "starting":
                self.state = "ready" if self.mode == "lockstep" else "paused"
        elif kind == "finished":
            self._set_status(msg[1])
            self._end("finished")
        elif kind == "closed":
            self.status.update(msg[1])
            self._end("closed")
        elif kind == "failed":
            self.error = str(msg[1])
            self._end("failed")

    def _set_status(self, st: dict[str, Any]) -> None:
        self.status.update(st)
        if self.state in ("running", "paused") or (self.state == "ready" and self.mode == "realtime"):
            self.state = "running" if st.get("running") else "paused"

    def _on_gone(self, reason: str) -> None:
        if self.state not in TERMINAL:
            self.error = reason
            self._end("failed")
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(ServiceError(409, f"session {self.id} {self.state}: "
                                                    f"{self.error or 'its worker ended'}"))
        self._pending.clear()
        self.manager.release(self)

    def _end(self, state: str) -> None:
        if self.state in TERMINAL and not (self.state == "finished" and state == "closed"):
            return
        self.state = state
        self.ended_at = time.time()
        self.status["running"] = False
        if state == "failed":
            log.warning("session %s failed: %s", self.id, self.error)
        for sub in list(self.subs):
            self._push_end(sub)
        self.ended.set()

    # ------------------------------------------------------------------ fan-out
    async def _fanout_wait(self, frames: list[tuple[str, int]]) -> None:
        """Lockstep: every frame to every subscriber, waiting for room; a subscriber with
        no room for the manager's ``stream_timeout`` is dropped (its client reads nothing), and once
        the session is closing nobody is waited for (frames are dropped and counted)."""
        for body, step in frames:
            for sub in list(self.subs):
                if sub.closed or step % sub.every:
                    continue
                q = sub.queue
                if not q.full():
                    q.put_nowait(body)
                elif self.closing:
                    q.get_nowait()
                    sub.dropped += 1
                    q.put_nowait(body)
                else:
                    try:
                        await asyncio.wait_for(q.put(body), self.manager.stream_timeout)
                    except TimeoutError:
                        log.warning("session %s: a stream subscriber read no frame for %g s: "
                                    "dropped", self.id, self.manager.stream_timeout)
                        self.drop_subscriber(sub)

    def _fanout_drop(self, frames: list[tuple[str, int]]) -> None:
        for body, step in frames:
            for sub in self.subs:
                if sub.closed or step % sub.every:
                    continue
                q = sub.queue
                if q.full():
                    q.get_nowait()
                    sub.dropped += 1
                q.put_nowait(body)

    def drop_subscriber(self, sub: Subscriber) -> None:
        """End a subscriber that does not read: unsubscribed, its handler cancelled."""
        self.unsubscribe(sub)
        if sub.task is not None and not sub.task.done():
            sub.task.cancel()

    def stop_waiting(self) -> None:
        """The session is closing: its lockstep fan-out waits for no subscriber any more
        (a fan-out waiting for room now gets it, the oldest frame is dropped)."""
        self.closing = True
        for sub in self.subs:
            if sub.queue.full():
                sub.queue.get_nowait()
                sub.dropped += 1

    def _push_end(self, sub: Subscriber) -> None:
        q = sub.queue
        while q.full():
            q.get_nowait()
        q.put_nowait(_END)

    def subscribe(self, every: int) -> Subscriber:
        sub = Subscriber(every=max(1, int(every)))
        if self.state in TERMINAL:
            sub.queue.put_nowait(_END)
            return sub
        self.subs.append(sub)
        self._tell_subscribers()
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        sub.closed = True
        while not sub.queue.empty():  # releases a lockstep fan-out waiting for room
            sub.queue.get_nowait()
        if sub in self.subs:
            self.subs.remove(sub)
            self._tell_subscribers()

    def _tell_subscribers(self) -> None:
        if self.worker is not None and self.state not in TERMINAL:
            self.worker.send(("subscribers", len(self.subs)))

    @staticmethod
    def encode(sub: Subscriber, body: str) -> str:
        """A frame for ``sub``: the shared body with its own ``dropped`` count."""
        return f'{body[:-1]},"dropped":{sub.dropped}}}'

    def end_frame(self) -> str:
        return json.dumps({"end": True, "state": self.state, "error": self.error})

    # ------------------------------------------------------------------ requests
    async def request(self, op: str, *args: Any, timeout: float = REQUEST_TIMEOUT) -> Any:
        if self.state in ("failed", "closed"):
            raise ServiceError(409, f"session {self.id} is {self.state}"
                               + (f": {self.error}" if self.error else ""))
        req = next(self._req)
        fut = self.loop.create_future()
        self._pending[req] = fut
        self.worker.send((op, req, *args))
        try:
            return await asyncio.wait_for(fut, timeout)
        except TimeoutError:
            self._pending.pop(req, None)
            raise ServiceError(504, f"session {self.id} did not answer {op!r} within "
                                    f"{timeout:.0f} s") from None

    def describe(self) -> dict[str, Any]:
        st = self.status
        return {
            "id": self.id, "state": self.state, "mode": self.mode,
            "realtime_factor": self.factor, "scenario": str(self.cfg.get("name", "")),
            "seed": int(self.cfg.get("sim", {}).get("seed", 0)),
            "step": int(st.get("step", 0)), "total_steps": self.total_steps,
            "time": float(st.get("time", 0.0)), "counts": st.get("counts") or {},
            "lag_s": st.get("lag_s") if self.mode == "realtime" else None,
            "steps_per_s": st.get("steps_per_s"), "subscribers": len(self.subs),
            "run_dir": str(self.run_dir), "worker_pid": self.worker_pid, "error": self.error,
            "warnings": list(self.warnings), "created": self.created,
            "attach": ({k: self.cfg["attach"][k] for k in ("host", "port", "order")}
                       if "attach" in self.cfg else None),
        }


class SessionManager:
    """Every session of one server, at most ``max_sessions`` holding a slot at once.

    Args:
        max_sessions: slots (a session holds one until it is deleted, fails or closes).
        runs_dir: parent of the sessions' run directories (``<runs_dir>/<id>``).
        backend: ``process`` (spawned workers) or ``ray`` (one Ray actor per session).
        address: the Ray cluster's address for ``ray`` (``None``: a local instance).
        stream_timeout: [s] how long a lockstep fan-out waits for a subscriber's room.
        keep_ended: closed and failed sessions still listed and answered; beyond these the
            longest ended are forgotten (404; their run directories stay). A finished
            session holds its slot and stays until it is deleted.
    """

    def __init__(self, max_sessions: int, runs_dir: str | Path, backend: str = "process",
                 address: str | None = None, stream_timeout: float = SLOW_SUBSCRIBER_S,
                 keep_ended: int = KEEP_ENDED) -> None:
        if max_sessions < 1:
            raise ValueError(f"max_sessions={max_sessions}; need >= 1")
        if keep_ended < 0:
            raise ValueError(f"keep_ended={keep_ended}; need >= 0")
        self.keep_ended = int(keep_ended)
        if not stream_timeout > 0:
            raise ValueError(f"stream_timeout={stream_timeout}; need > 0 s")
        self.stream_timeout = float(stream_timeout)
        if backend not in ("process", "ray"):
            raise ValueError(f"backend {backend!r}; valid: process, ray")
        self.max_sessions = int(max_sessions)
        self.runs_dir = Path(runs_dir)
        self.backend = backend
        self.address = address
        self.sessions: dict[str, SessionHandle] = {}
        self._slots: set[str] = set()
        self.loop: asyncio.AbstractEventLoop | None = None
        self._ray: Any = None
        self.closing = False
        self.unfinalised: list[str] = []  # sessions whose close was not answered

    async def startup(self) -> None:
        self.loop = asyncio.get_running_loop()
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        if self.backend == "ray":
            from charsim.service.ray_backend import RayBackend

            # in the main thread: ray.init installs its signal handlers there
            self._ray = RayBackend(self.address)

    @property
    def active(self) -> int:
        return len(self._slots)

    async def create(self, cfg: dict[str, Any], mode: str, factor: float) -> SessionHandle:
        if self.closing:
            raise ServiceError(503, "the service is shutting down")
        if len(self._slots) >= self.max_sessions:
            held = Counter(self.sessions[sid].state for sid in self._slots)
            raise ServiceError(503, f"all {self.max_sessions} session slots are in use ("
                               + ", ".join(f"{n} {st}" for st, n in sorted(held.items()))
                               + "); delete one first (a finished session keeps its slot "
                                 "until it is deleted)")
        sid = uuid.uuid4().hex[:12]
        run_dir = self.runs_dir / sid
        h = SessionHandle(self, sid, cfg, mode, factor, run_dir)
        self.sessions[sid] = h
        self._slots.add(sid)
        try:
            if self._ray is not None:
                worker = await self.loop.run_in_executor(
                    None, self._ray.start, cfg, mode, factor, str(run_dir))
            else:
                worker = await self.loop.run_in_executor(
                    None, ProcessWorker, cfg, mode, factor, str(run_dir))
        except Exception as exc:  # noqa: BLE001 - spawn or Ray failing: answered 503
            h.error = f"the worker did not start: {exc}"
            h.state = "failed"
            h.ended_at = time.time()
            self.release(h)
            raise ServiceError(503, h.error) from None
        await h.attach(worker)
        return h

    def get(self, sid: str) -> SessionHandle:
        h = self.sessions.get(sid)
        if h is None:
            raise ServiceError(404, f"no session {sid!r}", field="id")
        return h

    def release(self, h: SessionHandle) -> None:
        self._slots.discard(h.id)
        self._forget_ended()

    def _forget_ended(self) -> None:
        """Keep :attr:`keep_ended` closed or failed sessions: a server that runs for weeks
        does not list (and hold) every session it ever had. One still streaming its end
        frame, or holding a slot, stays."""
        ended = [h for h in self.sessions.values()
                 if h.state in ("closed", "failed") and h.id not in self._slots and not h.subs]
        if len(ended) <= self.keep_ended:
            return
        ended.sort(key=lambda h: h.ended_at if h.ended_at is not None else h.created)
        for h in ended[: len(ended) - self.keep_ended]:
            del self.sessions[h.id]

    async def delete(self, sid: str) -> SessionHandle:
        """Stop a session, finalise its run directory and free its slot."""
        h = self.get(sid)
        if h.state in ("closed", "failed"):
            self.release(h)
            return h
        h.stop_waiting()  # a stream client that reads nothing cannot hold the close up
        if h.worker is not None:
            h.worker.interrupt()  # a lockstep step in progress stops (answered 409)
        if h.state == "starting":
            # still in its start (SUMO loading, or a co-simulation's SUMO waiting for its
            # other clients for up to sim.client_timeout): it reads no command until then,
            # and has nothing to finalise yet: stopped (SIGTERM; its SUMO goes with it)
            h._end("closed")  # first: the worker's end is then no failure
            await self.loop.run_in_executor(None, h.worker.stop, STARTING_STOP_S)
            self.release(h)
            return h
        try:
            await h.request("close", timeout=CLOSE_TIMEOUT)
        except ServiceError as exc:
            log.warning("session %s: close: %s", sid, exc)
            self.unfinalised.append(sid)
        await self.loop.run_in_executor(None, h.worker.stop, 10.0)
        h._end("closed")
        self.release(h)
        return h

    async def shutdown(self) -> None:
        """Close every session (finalising its run directory) and stop every worker; new
        sessions are refused from here on. Safe to call again."""
        self.closing = True
        live = [h for h in self.sessions.values() if h.state not in ("closed", "failed")]
        await asyncio.gather(*(self.delete(h.id) for h in live), return_exceptions=True)
        for h in self.sessions.values():
            if h.worker is not None:
                await self.loop.run_in_executor(None, h.worker.stop, 5.0)
        if self._ray is not None:
            self._ray.shutdown()
            self._ray = None

    async def streams_ended(self, timeout: float) -> None:
        """Wait up to ``timeout`` [s] for every stream to have sent its end frame and left;
        then drop those still there (their clients read nothing)."""
        end = self.loop.time() + timeout
        while any(h.subs for h in self.sessions.values()) and self.loop.time() < end:
            await asyncio.sleep(0.02)
        for h in self.sessions.values():
            for sub in list(h.subs):
                h.drop_subscriber(sub)


def default_max_sessions() -> int:
    return os.cpu_count() or 1
