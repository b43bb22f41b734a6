"""Run independent jobs in worker processes (or on Ray), the one pool helper of charsim.

Dataset generation, density sweeps and checkpoint selection each run many independent
simulations. libsumo allows one simulation per process, so the work goes to processes:

- :func:`imap` maps a picklable function over jobs in ``spawn``-started processes
  (fresh interpreters: no libsumo state inherited), yielding results as they finish or
  in job order; ``workers <= 1`` runs everything in this process.
- :func:`ray_session` and :func:`ray_imap` do the same on a Ray cluster (or a local
  instance) for ``charsim eval densities --backend ray`` and
  ``charsim data generate --backend ray``. Their tasks are not cancelled on an early
  exit; they end with the job (:func:`ray_imap`).

Every child has an owner (DESIGN rule 13):

- An error in a job, an error in the caller's loop, Ctrl-C (``KeyboardInterrupt``) or the
  caller closing the generator cancels what has not started and interrupts the running
  jobs (SIGINT, so their ``finally`` blocks close SUMO; SIGTERM, then SIGKILL, after a
  grace period), then re-raises. Nothing is left running.
- Workers watch their parent: a worker whose parent dies (even by SIGKILL, which no
  ``finally`` survives) interrupts itself and exits within about a second; once every
  worker is gone, multiprocessing's resource tracker (which only waits for its pipe to
  close) exits too.
- A map that nobody closed (the generator held by a global, or by a traceback, when the
  program ends) is stopped the same way at interpreter exit, before concurrent.futures'
  own exit hook, which would otherwise wait for every running job to finish.
- A worker that dies on its own (killed for memory, say) fails the map with
  :class:`WorkerDied` naming it, even when it died in the middle of sending a result.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

from charsim.errors import ConfigError, SimulationError

log = logging.getLogger(__name__)

J = TypeVar("J")
R = TypeVar("R")

PARENT_POLL_S = 0.2
"""How often a worker checks that its parent is alive [s]."""
GRACE_S = 5.0
"""How long an interrupted worker may take to finish its ``finally`` blocks [s]."""
ORPHAN_GRACE_S = 2.0
"""How long a worker whose parent died may take to finish its ``finally`` blocks [s]."""
MANAGER_JOIN_S = 1.0
"""The least time [s] a stopped pool's manager thread is given to end (it reaps workers)."""
DEAD_WORKER_POLL_S = 1.0
"""How often :func:`imap` checks, while no job finishes, that no worker has died [s]."""

__all__ = ["DEAD_WORKER_POLL_S", "GRACE_S", "ORPHAN_GRACE_S", "PARENT_POLL_S", "WorkerDied", "imap",
           "ray_imap", "ray_session", "threads_limited", "watch_parent"]


class WorkerDied(SimulationError, BrokenProcessPool):
    """A worker process of :func:`imap` died while its jobs ran (killed for memory, say):
    the CLI's one ``error:`` line, and still the ``BrokenProcessPool`` of concurrent.futures."""


@contextlib.contextmanager
def threads_limited(n: int = 1) -> Iterator[None]:
    """Run torch (if loaded) and NumPy's BLAS / OpenMP on ``n`` threads inside the block,
    and restore their thread counts after it.

    A simulation loop multiplies small matrices every step (one row per vehicle); BLAS
    threads that spin-wait for such work only compete with SUMO and with other processes.
    Parallelism in charsim is processes (:func:`imap`), one simulation each.
    """
    import sys

    from threadpoolctl import threadpool_limits

    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    if torch is not None:
        torch.set_num_threads(n)
    try:
        with threadpool_limits(limits=n):
            yield
    finally:
        if torch is not None and before is not None:
            torch.set_num_threads(before)


def watch_parent(parent_pid: int, poll_s: float = PARENT_POLL_S,
                 grace_s: float = ORPHAN_GRACE_S) -> None:
    """Exit this process once its parent ``parent_pid`` is gone (a daemon thread polls).

    The parent's death reparents this process, so ``os.getppid()`` changes. The watcher
    then raises SIGINT in this process (its job's ``finally`` blocks close SUMO) and, if
    the process still runs after ``grace_s``, ends it with ``os._exit``.
    """

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        log.warning("worker %d: parent %d is gone; exiting", os.getpid(), parent_pid)
        with contextlib.suppress(OSError):
            os.kill(os.getpid(), signal.SIGINT)
        time.sleep(grace_s)
        os._exit(1)

    threading.Thread(target=watch, name="charsim-parent-watch", daemon=True).start()


_busy = False  # in a worker: a job is running


def _on_sigint(signum: int, frame: Any) -> None:
    if _busy:
        raise KeyboardInterrupt  # the job's finally blocks run (SUMO is closed)
    os._exit(1)  # idle: nothing to clean up; exit quietly rather than print a traceback


def _init_worker(parent_pid: int) -> None:
    # Our own handler also replaces an inherited SIG_IGN (a parent started as a background
    # job of a non-interactive shell ignores SIGINT, and spawned children inherit that).
    signal.signal(signal.SIGINT, _on_sigint)
    watch_parent(parent_pid)


def _run_job(fn: Callable[[J], R], job: J) -> R:
    """Run one job in a worker, marked busy (see :func:`_on_sigint`)."""
    global _busy
    _busy = True
    try:
        return fn(job)
    finally:
        _busy = False


def _stop_workers(ex: ProcessPoolExecutor, grace_s: float) -> None:
    """Cancel queued jobs and interrupt the running ones; every worker is gone afterwards,
    and so is the executor's manager thread (joined with a bound). Safe to call twice."""
    # ``_processes``, ``_executor_manager_thread`` and ``_result_queue`` are the executor's
    # own (CPython 3.9+); the public API can neither interrupt a running job nor shut down
    # a pool whose manager thread is blocked (below). shutdown() drops them: read them first.
    procs = list((getattr(ex, "_processes", None) or {}).values())
    manager: threading.Thread | None = getattr(ex, "_executor_manager_thread", None)
    results = getattr(ex, "_result_queue", None)
    ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            with contextlib.suppress(OSError):
                os.kill(p.pid, signal.SIGINT)
    deadline = time.monotonic() + grace_s
    for p in procs:
        p.join(max(deadline - time.monotonic(), 0.0))
    for p in procs:
        if p.is_alive():
            p.terminate()
            p.join(1.0)
        if p.is_alive():
            p.kill()
            p.join(1.0)
    # A worker that ended while sending a result (an idle worker exits at once on SIGINT;
    # terminate() and kill() above) leaves half a message on the result pipe, and the
    # manager thread blocks reading the rest of it. It never sees EOF, because this process
    # holds the pipe's write end too; joining it (in shutdown(wait=True), or at exit in
    # concurrent.futures' hook) then hangs for ever. No worker is left to write: close our
    # write end, so that read ends (EOFError, which the thread takes for a broken pool).
    if results is not None:
        with contextlib.suppress(OSError, AttributeError):
            results._writer.close()
    # The manager thread, seeing the pipe end, reaps the workers too (``terminate_broken``
    # joins them). Until it has, this thread's own poll of a worker can race its waitpid:
    # the loser gets ECHILD, which multiprocessing reads as "still running" (a dead worker
    # then shows in ``active_children()``). So it gets a moment even when grace_s is 0.
    if manager is not None and manager.is_alive():
        bound = max(grace_s, MANAGER_JOIN_S)
        manager.join(bound)
        if manager.is_alive():
            log.warning("the process pool's manager thread did not stop within %.0f s", bound)
    _live.discard(ex)


_live: set[ProcessPoolExecutor] = set()
"""The pools of :func:`imap` generators that have neither finished nor been closed."""


def _stop_live_pools() -> None:
    """At interpreter exit: stop the pools of maps that nobody closed.

    A generator held by a global (or by a saved traceback) is closed only when the
    interpreter tears its module down, long after concurrent.futures' exit hook has joined
    the pool's manager thread, which waits for every running job (minutes, for a
    simulation) -- the Ctrl-C'd program would hang that long.
    """
    for ex in list(_live):
        log.warning("a parallel map was not closed before exit; stopping its workers")
        _stop_workers(ex, ORPHAN_GRACE_S)


# threading's exit hooks (the one concurrent.futures uses) run before the interpreter
# joins its threads, last registered first: registered after concurrent.futures.process
# (imported above, for BrokenProcessPool) registered its own, this one runs before it.
# The atexit module would run too late, after those joins.
_register_exit = getattr(threading, "_register_atexit", None)
if _register_exit is not None:
    _register_exit(_stop_live_pools)


def _check_workers(ex: ProcessPoolExecutor, wait_s: float = 0.0) -> None:
    """Raise if a worker has died while its pool runs (the executor's own check cannot
    report it when the worker died in the middle of sending a result: see
    :func:`_stop_workers`). With ``wait_s``, wait that long [s] for one to be reaped (a
    dying process closes its pipes a moment before it can be waited for).

    Raises:
        WorkerDied: naming the worker and how it ended.
    """
    procs = list((getattr(ex, "_processes", None) or {}).values())
    deadline = time.monotonic() + wait_s
    dead = [p for p in procs if p.exitcode is not None]
    while not dead and time.monotonic() < deadline:
        time.sleep(0.01)
        dead = [p for p in procs if p.exitcode is not None]
    if not dead:
        return
    # the executor terminates (SIGTERM) the others once it sees one die: name the first
    p = sorted(dead, key=lambda p: p.exitcode == -signal.SIGTERM)[0]
    code = p.exitcode
    how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
    raise WorkerDied(f"worker process {p.pid} {how} while running a job (killed for memory?)")


def imap(fn: Callable[[J], R], jobs: Sequence[J], workers: int, *, ordered: bool = False,
         window: int | None = None, on_done: Callable[[int], None] | None = None,
         grace_s: float = GRACE_S) -> Iterator[tuple[int, R]]:
    """Yield ``(index, fn(jobs[index]))`` for every job, computed by ``workers`` processes.

    Args:
        fn: a picklable (module-level) function of one job.
        jobs: the jobs, picklable.
        workers: processes; ``<= 1`` runs the jobs one by one in this process.
        ordered: yield in job order (results that finish early wait in memory); else as
            they finish.
        window: at most this many jobs submitted but not yet yielded (bounds the memory
            of finished results); ``None``: all at once.
        on_done: called with the number of finished jobs after each one finishes.
        grace_s: see :data:`GRACE_S`.

    Raises:
        Whatever a job raised (re-raised here, in the caller's process): the remaining
        jobs are cancelled and the running ones interrupted first.
    """
    total = len(jobs)
    if workers <= 1:
        for i, job in enumerate(jobs):
            res = fn(job)
            if on_done is not None:
                on_done(i + 1)
            yield i, res
        return
    if window is not None and window < 1:
        raise ValueError(f"window={window}; need >= 1 (or None)")
    limit = total if window is None else window
    ctx = multiprocessing.get_context("spawn")
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(os.getpid(),))
    _live.add(ex)
    pending: dict[Future[R], int] = {}
    ready: dict[int, R] = {}
    submitted = yielded = finished = 0
    try:
        while yielded < total:
            while submitted < total and submitted - yielded < limit:
                pending[ex.submit(_run_job, fn, jobs[submitted])] = submitted
                submitted += 1
            nxt = yielded if ordered else next(iter(ready), None)
            if nxt is None or nxt not in ready:
                done, _ = wait(pending, timeout=DEAD_WORKER_POLL_S, return_when=FIRST_COMPLETED)
                if not done:
                    _check_workers(ex)
                for fut in done:
                    k = pending.pop(fut)
                    try:
                        ready[k] = fut.result()  # re-raises a worker's error here
                    except BrokenProcessPool:
                        _check_workers(ex, wait_s=1.0)  # names the worker that died
                        raise
                    finished += 1
                    if on_done is not None:
                        on_done(finished)
                continue
            res = ready.pop(nxt)
            yielded += 1
            yield nxt, res
    except BaseException:  # an error, Ctrl-C or the caller closing the generator
        try:
            _stop_workers(ex, grace_s)
        except KeyboardInterrupt:  # a second one while stopping (timeout(1) signals the
            _stop_workers(ex, 0.0)  # process, then its group): the workers still go now
        raise
    _live.discard(ex)
    ex.shutdown(wait=True)


RAY_REACH_S = 5.0
"""[s] How long :func:`ray_init` tries to reach a cluster's address before it says so."""


def ray_init(ray: Any, address: str | None, **kw: Any) -> None:
    """``ray.init`` the way every charsim command wants it.

    - ``address=None`` starts a new local instance (``address="local"``), even when a
      local cluster already runs (Ray would join that one and refuse ``num_cpus``).
    - A ``host:port`` (or ``ray://host:port``) address is first reached over TCP: nothing
      listening there is one error, not Ray's endless reconnecting.
    - The SIGINT/SIGTERM handlers in place before (charsim's: Ctrl-C and SIGTERM end the
      command with its one line) are put back; ``ray.init`` replaces them.

    Raises:
        ConfigError: the cluster cannot be reached or Ray refuses to start.
    """
    import socket

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
    host, sep, port = (address or "").removeprefix("ray://").rpartition(":")
    if sep and host and port.isdigit():
        try:
            socket.create_connection((host.strip("[]"), int(port)), timeout=RAY_REACH_S).close()
        except OSError as exc:
            raise ConfigError(f"cannot connect to {where}: nothing answers at {host}:{port} "
                              f"({exc.strerror or exc}); is the Ray head running there?") from None
    main = threading.current_thread() is threading.main_thread()
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)} if main else {}
    _no_auto_init(ray)
    try:
        with _held_through_local_init(ray, address is None):
            ray.init(address=address or "local", **kw)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        text = " ".join(str(exc).split())
        raise ConfigError(f"cannot connect to {where}: {text or type(exc).__name__}") from None
    except BaseException:  # an interrupt held through the start: the instance goes too
        with contextlib.suppress(Exception):
            if ray.is_initialized():
                ray.shutdown()
        raise
    finally:
        for sig, handler in saved.items():
            if handler is not None:
                signal.signal(sig, handler)


@contextlib.contextmanager
def _held_through_local_init(ray: Any, local: bool) -> Iterator[None]:
    """Start a local Ray instance with SIGINT and SIGTERM held until it stands.

    Ray's start is not interruptible: a SIGTERM in it ended the command with exit 15 and no
    message (``ray.init`` puts in a SIGTERM handler that calls ``sys.exit(15)``), left the
    instance's processes running for a minute, or aborted the driver (a C++ stack dump,
    exit -6). Held, the interrupt arrives once the instance stands (a few seconds), as
    charsim's one line, and the caller shuts the instance down. The SIGTERM handlers Ray
    would put in meanwhile are not put in (:func:`ray_init` puts charsim's back after the
    start anyway). Connecting to a cluster is not held: it may take as long as the cluster
    does, and Ctrl-C must reach it."""
    if not local:
        yield
        return
    from charsim.io import interrupts_held

    try:
        utils: Any = importlib.import_module("ray._private.utils")
    except ImportError:  # pragma: no cover - another Ray layout: its handler goes in
        utils = None
    put_in = getattr(utils, "set_sigterm_handler", None)
    if put_in is not None:
        utils.set_sigterm_handler = lambda handler: None
    try:
        with interrupts_held():
            yield
    finally:
        if put_in is not None:
            utils.set_sigterm_handler = put_in


def _no_auto_init(ray: Any) -> None:
    """Turn off Ray's implicit ``ray.init()`` for this process: charsim connects explicitly
    (:func:`ray_init`), and a Ray call that comes after ``ray.shutdown()`` (a reader thread
    polling its actor while the service shuts down) started a new local instance whose
    agents outlived charsim. Now such a call raises, and its caller stops."""
    os.environ["RAY_ENABLE_AUTO_CONNECT"] = "0"  # read at import, by processes started later
    try:
        hook = importlib.import_module("ray._private.auto_init_hook")
        hook.enable_auto_connect = False  # read at every call
    except (ImportError, AttributeError):  # pragma: no cover - another Ray layout
        log.debug("ray: cannot turn off auto-init in ray %s", getattr(ray, "__version__", "?"))


@contextlib.contextmanager
def ray_session(workers: int, address: str | None = None) -> Iterator[Any]:
    """Connect to the Ray cluster at ``address``, or start a local instance with ``workers``
    CPUs; yields the ``ray`` module.

    A local instance listens on loopback only and is shut down at the end; an instance that
    was already running (or a cluster) is left as it was.

    Raises:
        ConfigError: ray is not installed, or the cluster cannot be reached.
    """
    try:
        import ray
    except ImportError:
        raise ConfigError("backend 'ray' needs the ray package: "
                          "pip install 'charsim[ray]'") from None
    started = False
    if not ray.is_initialized():
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                              "logging_level": logging.WARNING}
        if address is None:
            kw.update(num_cpus=workers, _node_ip_address="127.0.0.1",
                      object_store_memory=128 * 1024**2)
        ray_init(ray, address, **kw)
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def ray_imap(ray: Any, fn: Callable[[J], R], jobs: Sequence[J], *, ordered: bool = False,
             window: int | None = None) -> Iterator[R]:
    """Yield ``fn(job)`` for every job as its Ray task finishes (one CPU each, no retries).

    Args:
        ray: the ``ray`` module (from :func:`ray_session`).
        fn: a picklable (module-level) function of one job.
        jobs: the jobs, picklable.
        ordered: yield in job order (results that finish early wait in memory); else as
            they finish.
        window: at most this many tasks submitted but not yet yielded (bounds the memory
            of finished results); ``None``: all at once.

    A job's own exception is re-raised as itself (not Ray's wrapper); on any exit before
    the end the remaining tasks are cancelled.
    """
    if window is not None and window < 1:
        raise ValueError(f"window={window}; need >= 1 (or None)")
    total = len(jobs)
    limit = total if window is None else window
    task = ray.remote(num_cpus=1, max_retries=0)(fn)
    pending: dict[Any, int] = {}  # ref -> job index
    ready: dict[int, R] = {}
    submitted = yielded = 0
    try:
        while yielded < total:
            while submitted < total and submitted - yielded < limit:
                pending[task.remote(jobs[submitted])] = submitted
                submitted += 1
            nxt = yielded if ordered else next(iter(ready), None)
            if nxt is None or nxt not in ready:
                done, _ = ray.wait(list(pending), num_returns=1)
                k = pending.pop(done[0])
                try:
                    ready[k] = ray.get(done[0])
                except ray.exceptions.RayTaskError as exc:
                    cause = getattr(exc, "cause", None)
                    if isinstance(cause, Exception):  # the job's own error, not Ray's wrapper
                        raise cause from None
                    raise
                continue
            res = ready.pop(nxt)
            yielded += 1
            yield res
    finally:
        # the tasks left are not cancelled: ``ray.cancel`` racing a task that was finishing
        # made Ray 2.61's task manager abort the driver (a C++ check failing, exit 1 with a
        # stack dump, its agents left running), forced or not, on a SIGTERM of ``data
        # generate`` (CI, 3 of 11 runs, 2026-12-25). They end with the job: ray.shutdown()
        # stops a local instance's workers, a cluster kills the workers of a driver that has
        # left, and SUMO ends with its worker (libsumo is in it; a TraCI SUMO ends with its
        # connection).
        pending.clear()
