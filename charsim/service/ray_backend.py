"""``charsim serve --backend ray``: each session a Ray actor, spread over a Ray cluster.

The actor wraps the same :class:`~charsim.service.worker.SessionWorker` as a process
worker (one actor = one Ray worker process = one libsumo simulation). Commands go in with
a sequence number (a threaded actor may run calls out of order; the actor restores it), and
messages come back in batches from a blocking ``poll``. The API side object,
:class:`RayWorker`, has :class:`~charsim.service.manager.ProcessWorker`'s interface
(``open``, ``pause``, ``resume``, ``send``, ``interrupt``, ``exit_reason``, ``stop``): where
a process worker's pipe is read by the event loop, a thread of its own polls the actor and
hands each batch to the loop, so a session handles both kinds alike.
Ray ends the actors when the API process (their owner) dies.
"""

from __future__ import annotations

import asyncio
import logging
import os
import queue
import threading
import time
from typing import Any

log = logging.getLogger(__name__)

POLL_S = 0.5  # [s] longest a poll waits for a message


class _SessionActor:
    """Lives in a Ray worker process: a SessionWorker and its command loop."""

    def __init__(self, cfg: dict[str, Any], mode: str, factor: float, run_dir: str) -> None:
        from charsim.service.worker import SessionWorker

        self.inbox: dict[int, tuple] = {}
        self.next = 0
        self.cv = threading.Condition()
        self.out: queue.SimpleQueue = queue.SimpleQueue()
        self._interrupt = threading.Event()
        self.worker = SessionWorker(cfg, mode, factor, run_dir, self.out.put,
                                    interrupted=self._interrupt.is_set)
        self.alive = True
        threading.Thread(target=self._loop, daemon=True).start()

    def send(self, seq: int, cmd: tuple) -> None:
        with self.cv:
            self.inbox[seq] = cmd
            self.cv.notify_all()

    def interrupt(self) -> None:
        """The session is being deleted (see ``SessionWorker``'s ``interrupted``)."""
        self._interrupt.set()

    def _take(self, timeout: float | None) -> tuple | None:
        with self.cv:
            if self.next not in self.inbox:
                self.cv.wait(timeout)
            cmd = self.inbox.pop(self.next, None)
            if cmd is not None:
                self.next += 1
            return cmd

    def _loop(self) -> None:
        w = self.worker
        try:
            w.start()
        except Exception as exc:  # noqa: BLE001 - the session's failure reason
            self.out.put(("failed", w.fail(exc)))
            self.alive = False
            return
        try:
            running = True
            while running:
                if w.running:
                    cmd = self._take(w.wait_s())
                    if cmd is not None:
                        running = w.handle(cmd)
                    elif w.running:
                        w.realtime_step()
                else:
                    cmd = self._take(None)
                    if cmd is not None:
                        running = w.handle(cmd)
        except Exception as exc:  # noqa: BLE001
            self.out.put(("failed", w.fail(exc)))
        self.alive = False

    def poll(self, timeout: float = POLL_S) -> tuple[list[tuple], bool]:
        """Messages so far (waiting up to ``timeout`` [s] for the first); and whether the
        session loop still runs."""
        msgs: list[tuple] = []
        try:
            msgs.append(self.out.get(timeout=timeout))
            while True:
                msgs.append(self.out.get_nowait())
        except queue.Empty:
            pass
        return msgs, self.alive or not self.out.empty()

    def pid(self) -> int:
        return os.getpid()


class RayWorker:
    """API-side handle of one session actor (see the module's docstring)."""

    def __init__(self, actor: Any, closed: threading.Event | None = None) -> None:
        import ray

        self._ray = ray
        self.actor = actor
        self._closed = closed or threading.Event()  # the backend shut Ray down
        self._seq = 0
        self._lock = threading.Lock()
        # the poller's go-ahead: cleared while the loop has a batch to handle, or is paused
        self._go = threading.Event()
        self._go.set()
        self._paused = False
        self._poller: threading.Thread | None = None
        self._done = False
        self._error: str | None = None
        self.pid: int | None = None

    def send(self, cmd: tuple) -> None:
        with self._lock:
            seq = self._seq
            self._seq += 1
        self.actor.send.remote(seq, cmd)

    def interrupt(self) -> None:
        if not self._closed.is_set():
            self.actor.interrupt.remote()

    async def open(self, loop: asyncio.AbstractEventLoop, on_messages: Any,
                   on_lost: Any) -> None:
        """Poll the actor from a thread from now on: ``on_messages(list)`` gets each batch
        in ``loop``, in order, then ``on_lost()`` once the actor's loop has ended (or Ray
        was shut down, or the actor died)."""
        self._poller = threading.Thread(target=self._poll, args=(loop, on_messages, on_lost),
                                        name="charsim-ray-session", daemon=True)
        self._poller.start()

    def _poll(self, loop: asyncio.AbstractEventLoop, on_messages: Any, on_lost: Any) -> None:
        call = loop.call_soon_threadsafe
        try:
            # after the backend's shutdown no poll: it would auto-init a new local Ray
            while not self._done and not self._closed.is_set():
                if not self._go.wait(POLL_S):  # paused: a lockstep subscriber has no room
                    continue
                try:
                    msgs, alive = self._ray.get(self.actor.poll.remote(POLL_S))
                except Exception as exc:  # noqa: BLE001 - RayActorError and friends: it is gone
                    text = str(exc).strip()
                    self._error = f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}"
                    break
                if not alive:
                    self._done = True
                if msgs:
                    # the next poll waits for the loop to have handled this batch: a pause
                    # then holds every message that comes after it
                    self._go.clear()
                    call(self._deliver, on_messages, msgs)
            self._done = True
            call(on_lost)
        except RuntimeError:  # the loop is closed already (the server's shutdown)
            self._done = True

    def _deliver(self, on_messages: Any, msgs: list[tuple]) -> None:
        """In the loop: one polled batch handed on; the poller goes on unless paused."""
        try:
            on_messages(msgs)
        finally:
            if not self._paused:
                self._go.set()

    def pause(self) -> None:
        """Poll no more until :meth:`resume` (from the loop)."""
        self._paused = True
        self._go.clear()

    def resume(self) -> None:
        self._paused = False
        self._go.set()

    def exit_reason(self) -> str:
        return f"the session's Ray actor ended ({self._error or 'its loop stopped'})"

    def stop(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        while not self._done and time.monotonic() < end:
            time.sleep(0.05)
        try:
            self._ray.kill(self.actor)
        except Exception as exc:  # noqa: BLE001 - already gone
            log.debug("ray.kill: %s", exc)


class RayBackend:
    """Connects to Ray (``address``, or a local instance) and starts session actors."""

    def __init__(self, address: str | None = None) -> None:
        import ray

        self.ray = ray
        self._own = not ray.is_initialized()
        if self._own:
            from charsim.parallel import ray_init

            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                  "configure_logging": False}
            if address is None:
                kw["num_cpus"] = os.cpu_count() or 1
            # ray_init puts the SIGINT/SIGTERM handlers back: the server's own (uvicorn's
            # graceful shutdown, which closes every session) must stay in charge
            ray_init(ray, address, **kw)
        # set before ray.shutdown(): a session's reader thread still polling its actor would
        # otherwise make Ray start a new local instance (its auto-init), left orphaned
        self.closed = threading.Event()
        self._cls = ray.remote(num_cpus=1, max_concurrency=4)(_SessionActor)

    def start(self, cfg: dict[str, Any], mode: str, factor: float, run_dir: str) -> RayWorker:
        return RayWorker(self._cls.remote(cfg, mode, factor, run_dir), self.closed)

    def shutdown(self) -> None:
        self.closed.set()
        if self._own:
            self.ray.shutdown()
