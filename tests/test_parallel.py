"""The process-pool helper: results, errors, early exit, and no worker outliving its parent."""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from charsim import parallel
from tests.procs import session_pids as _session_pids


@pytest.mark.parametrize("workers", [1, 2])
def test_imap_gives_every_result_ordered_or_not(workers: int) -> None:
    jobs = [4.0, 9.0, 16.0, 25.0, 36.0]
    done: list[int] = []
    ordered = list(parallel.imap(math.sqrt, jobs, workers, ordered=True, window=2,
                                 on_done=done.append))
    assert ordered == [(0, 2.0), (1, 3.0), (2, 4.0), (3, 5.0), (4, 6.0)]
    assert done == [1, 2, 3, 4, 5]
    unordered = list(parallel.imap(math.sqrt, jobs, workers))
    assert sorted(unordered) == ordered
    assert multiprocessing.active_children() == []


def test_imap_error_interrupts_running_jobs_and_leaves_no_worker() -> None:
    t0 = time.monotonic()
    # time.sleep("x") raises TypeError at once; the other two would sleep 60 s
    with pytest.raises(TypeError):
        list(parallel.imap(time.sleep, [60, 60, "x"], 3))
    assert time.monotonic() - t0 < 30
    assert multiprocessing.active_children() == []


def test_closing_the_generator_early_stops_the_workers() -> None:
    t0 = time.monotonic()
    with contextlib.closing(parallel.imap(time.sleep, [0, 60, 60], 2)) as it:
        assert next(it) == (0, None)
    assert time.monotonic() - t0 < 30
    assert multiprocessing.active_children() == []


def test_a_second_interrupt_while_stopping_still_stops_and_forgets_the_pool(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """timeout(1) signals the process and then its group: charsim's main process gets a
    second SIGINT while the first one's clean-up stops the workers."""
    real, calls = parallel._stop_workers, []

    def interrupted_once(ex, grace_s):  # noqa: ANN001, ANN202
        calls.append(grace_s)
        if len(calls) == 1:
            raise KeyboardInterrupt
        return real(ex, grace_s)

    monkeypatch.setattr(parallel, "_stop_workers", interrupted_once)
    with pytest.raises(TypeError):
        list(parallel.imap(time.sleep, [60, "x"], 2))
    assert len(calls) == 2 and calls[1] == 0.0
    assert not parallel._live  # the exit hook has nothing left to warn about
    assert multiprocessing.active_children() == []


def test_imap_rejects_a_bad_window() -> None:
    with pytest.raises(ValueError, match="window=0"):
        list(parallel.imap(math.sqrt, [1.0], 2, window=0))


SCRIPT = """
import sys, time
from charsim import parallel
it = parallel.imap(time.sleep, [0, 120, 120], 2)
next(it)  # the quick job is back: both workers are running
print("ready", flush=True)
next(it)
"""


def test_sigkill_of_the_parent_leaves_no_worker_and_no_resource_tracker() -> None:
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    sid = proc.pid
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        before = _session_pids(sid) - {sid}
        # two workers and multiprocessing's resource tracker
        assert len(before) >= 3, before
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 10.0
        left = _session_pids(sid)
        while left and time.monotonic() < deadline:
            time.sleep(0.1)
            left = _session_pids(sid)
        assert left == set(), f"left running after the parent died: {sorted(left)}"
    finally:
        for pid in _session_pids(sid):  # only on failure: clean up what the test started
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_pool_helper_and_metrics_do_not_import_the_simulator() -> None:
    code = ("import sys, charsim.parallel, charsim.evaluation.metrics; "
            "print(sorted(m for m in ('libsumo', 'traci', 'charsim.sim.world') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.stdout.strip() == "[]", proc.stderr


ROOT = Path(__file__).resolve().parents[1]

# The signal can land while print() is still returning (the test reads "ready" as soon as
# it is written): inside the try either way. Then the generator is suspended, not closed;
# close() stops its pool, as contextlib.closing() does in every caller in charsim.
INTERRUPTED = """
import multiprocessing, signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)  # even if started with SIGINT ignored
from charsim import parallel
it = parallel.imap(time.sleep, [0, 120, 120], 2)
next(it)
try:
    print("ready", flush=True)
    next(it)
except KeyboardInterrupt:
    it.close()
    print("interrupted", len(multiprocessing.active_children()), flush=True)
"""


def test_ctrl_c_in_the_parent_interrupts_the_jobs_and_reaps_the_workers() -> None:
    proc = subprocess.Popen([sys.executable, "-c", INTERRUPTED], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    sid = proc.pid
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        t0 = time.monotonic()
        os.kill(proc.pid, signal.SIGINT)  # the parent alone, as `kill -INT` does
        out, err = proc.communicate(timeout=30)
        assert time.monotonic() - t0 < 15
        assert out.strip() == "interrupted 0"
        # interrupted workers exit quietly; one still starting up (on a loaded machine) may
        # show the KeyboardInterrupt Python raises before its handler is installed (in any
        # module it was importing, cut short when the pool stops it), but never a traceback
        # through a job or through the parent's script (whose lines past the first: the
        # workers' bootstrap is a one-line -c; line 0 is namedtuple's eval, in an import)
        assert "_run_job" not in err, err
        assert not re.search(r'File "<string>", line (?:[2-9]|[1-9]\d+),', err), err
        assert proc.returncode == 0
        _assert_reaped(sid)
    finally:
        _kill_session(sid, proc)


def _assert_reaped(sid: int, within_s: float = 10.0) -> None:
    """Every process of session ``sid`` (workers, resource tracker) is gone within ``within_s``."""
    deadline = time.monotonic() + within_s
    while _session_pids(sid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _session_pids(sid) == set()


def _kill_session(sid: int, proc: subprocess.Popen) -> None:
    """Clean up after a failed test: SIGKILL what is left of session ``sid`` and ``proc``."""
    for pid in _session_pids(sid):
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def kill_own_worker(job: int) -> int:
    """Job 1 SIGKILLs its worker (as the OOM killer would); the others return at once."""
    if job == 1:
        os.kill(os.getpid(), signal.SIGKILL)
    return job


def test_a_killed_worker_fails_the_map_with_one_error_naming_it() -> None:
    from charsim.errors import SimulationError

    with pytest.raises(parallel.WorkerDied, match=r"^worker process \d+ was killed by signal 9 "
                                                  r"while running a job \(killed for memory\?\)$") as exc:
        list(parallel.imap(kill_own_worker, [0, 1, 2], 2))
    assert isinstance(exc.value, SimulationError)  # the CLI prints one error line, exit 2
    assert multiprocessing.active_children() == []


# The map's generator is held by a global and never closed: the program ends with an
# exception raised outside it (a Ctrl-C between two next() calls does the same).
UNCLOSED = """
import time
from charsim import parallel
it = parallel.imap(time.sleep, [0, 120, 120], 2)
next(it)
print("ready", flush=True)
raise SystemExit(3)
"""


def test_a_map_nobody_closed_does_not_hold_up_the_exit() -> None:
    """Without the exit hook, concurrent.futures' own joins the pool's manager thread,
    which waits for both 120 s jobs: the program hangs for two minutes after its end."""
    proc = subprocess.Popen([sys.executable, "-c", UNCLOSED], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    sid = proc.pid
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=60)
        assert time.monotonic() - t0 < 15
        assert proc.returncode == 3, err
        _assert_reaped(sid)
    finally:
        _kill_session(sid, proc)


def die_mid_result(job: int) -> None:
    """Job 0: write the start of a result message onto the pool's result pipe (a header
    promising 1 MiB, then 7 bytes) and die, as a worker killed while sending a large
    result does. Any other job sleeps for two minutes."""
    if job:
        time.sleep(120)
        return
    frame = sys._getframe()
    while "result_queue" not in frame.f_locals:  # concurrent.futures' _process_worker
        assert frame.f_back is not None
        frame = frame.f_back
    os.write(frame.f_locals["result_queue"]._writer.fileno(), struct.pack("!i", 1 << 20) + b"partial")
    os._exit(1)


MID_RESULT = """
import time
from concurrent.futures.process import BrokenProcessPool
from charsim import parallel
from tests.test_parallel import die_mid_result
t0 = time.monotonic()
try:
    list(parallel.imap(die_mid_result, [0, 1], 2))
except BrokenProcessPool as exc:
    print(f"broken after {time.monotonic() - t0:.1f} s: {exc}", flush=True)
"""


def test_a_worker_dying_mid_result_fails_the_map_instead_of_hanging() -> None:
    """The executor's manager thread blocks reading the rest of the half-sent message and
    never reports the dead worker: without imap's own check the map waits for ever, and
    without closing the pipe's write end the exit then hangs joining that thread."""
    proc = subprocess.Popen([sys.executable, "-c", MID_RESULT], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            cwd=ROOT)
    sid = proc.pid
    try:
        out, err = proc.communicate(timeout=90)
        assert proc.returncode == 0, err
        m = re.fullmatch(r"broken after ([\d.]+) s: worker process \d+ exited with code 1 "
                         r"while running a job \(killed for memory\?\)", out.strip())
        assert m, (out, err)
        assert float(m.group(1)) < 30  # spawning two workers on a loaded machine included
        _assert_reaped(sid)
    finally:
        _kill_session(sid, proc)


# ---------------------------------------------------------------------------- ray_init
class _FakeRay:
    """Records ray.init's arguments; like the real one, it installs handlers of its own."""

    def __init__(self) -> None:
        self.calls: list[dict] = []

    def init(self, **kw: object) -> None:
        self.calls.append(kw)
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def test_ray_init_starts_a_new_local_instance_and_keeps_charsims_signal_handlers() -> None:
    """No address: a local instance of its own ("local"; None joined a running local cluster
    and refused num_cpus); the SIGINT/SIGTERM handlers in place before are put back (with
    Ray's, SIGTERM aborted eval densities / data generate with a stack dump, exit 134)."""
    def mine(signum: int, frame: object) -> None:  # pragma: no cover - never delivered
        pass

    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    fake = _FakeRay()
    try:
        signal.signal(signal.SIGINT, mine)
        signal.signal(signal.SIGTERM, mine)
        parallel.ray_init(fake, None, num_cpus=2)
        assert signal.getsignal(signal.SIGINT) is mine
        assert signal.getsignal(signal.SIGTERM) is mine
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    assert fake.calls == [{"address": "local", "num_cpus": 2}]


@pytest.mark.parametrize("form", ["{h}:{p}", "ray://{h}:{p}"])
def test_ray_init_with_nothing_at_the_address_is_one_error_at_once(form: str) -> None:
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    fake = _FakeRay()
    address = form.format(h="127.0.0.1", p=port)
    with pytest.raises(parallel.ConfigError, match=rf"nothing answers at 127.0.0.1:{port}"):
        parallel.ray_init(fake, address)
    assert fake.calls == []  # Ray was never asked (it would retry for minutes)


def test_the_cli_says_an_unreachable_ray_cluster_in_one_line(tmp_path: Path) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "d.parquet"
    res = subprocess.run([sys.executable, "-m", "charsim", "data", "generate", "-n", "1", "--seed", "1",
                          "--episode-s", "5", "--backend", "ray", "--address",
                          f"127.0.0.1:{port}", "-o", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "nothing answers at" in lines[0], res.stderr
    assert not out.exists()


def test_a_ray_session_worker_hands_its_batches_to_the_loop_in_order_and_polls_not_while_paused(
) -> None:
    """The API side of a Ray session: each polled batch reaches the loop in order, then the
    end; a paused worker polls no more until resumed; after the backend's shutdown it does
    not poll at all (Ray would start a new local instance for that call, left orphaned)."""
    import asyncio
    import threading

    pytest.importorskip("ray", reason="needs Ray (the test extras)")
    from charsim.service.ray_backend import RayWorker

    polls: list[int] = []
    script = [([("a",), ("b",)], True), ([], True), ([("c",)], True), ([("d",)], False)]

    class Actor:
        class poll:  # noqa: N801 - a Ray actor method's shape
            @staticmethod
            def remote(*a: object) -> object:
                polls.append(len(polls))
                return script[len(polls) - 1]

    class FakeRay:
        @staticmethod
        def get(ref: object) -> object:  # the poll's answer as it is
            return ref

    async def run(closed: threading.Event) -> tuple[list[tuple], int]:
        loop = asyncio.get_running_loop()
        got: list[tuple] = []
        first, lost = asyncio.Event(), asyncio.Event()
        w = RayWorker(Actor(), closed)
        w._ray = FakeRay()

        def on_messages(msgs: list[tuple]) -> None:
            got.extend(msgs)
            if msgs[0] == ("a",):  # paused as a lockstep fan-out would be, from the loop
                w.pause()
                first.set()

        await w.open(loop, on_messages, lost.set)
        if not closed.is_set():
            await asyncio.wait_for(first.wait(), 10)
            await asyncio.sleep(1.2)  # two of the poller's waits of POLL_S
            n_paused = len(polls)
            w.resume()
        else:
            n_paused = 0
        await asyncio.wait_for(lost.wait(), 10)
        return got, n_paused

    got, n_paused = asyncio.run(run(threading.Event()))
    assert got == [("a",), ("b",), ("c",), ("d",)]
    assert n_paused == 1  # the first poll only: none while paused
    assert polls == [0, 1, 2, 3]  # and none after the actor's loop said it ended
    polls.clear()
    closed = threading.Event()
    closed.set()
    got, _ = asyncio.run(run(closed))
    assert got == [] and polls == []


def test_ray_imap_closed_early_cancels_nothing() -> None:
    """A map closed before its end (an interrupt, the caller's error) calls no ray.cancel:
    a cancel racing a task that was just finishing aborted Ray 2.61's driver, forced or
    not. Its tasks end with the job. What it yielded came in job order, from the window."""
    calls: list[str] = []

    class Ref:
        def __init__(self, k: int) -> None:
            self.k = k

    class FakeRay:
        class exceptions:
            RayTaskError = RuntimeError

        def remote(self, **kw: Any) -> Any:
            assert kw == {"num_cpus": 1, "max_retries": 0}

            def wrap(fn: Any) -> Any:
                class Task:
                    @staticmethod
                    def remote(job: int) -> Ref:
                        calls.append(f"submit {job}")
                        return Ref(job)
                return Task
            return wrap

        def wait(self, refs: list[Ref], num_returns: int) -> tuple[list, list]:
            return [min(refs, key=lambda r: r.k)], []

        def get(self, ref: Ref) -> int:
            return ref.k * 10

        def cancel(self, ref: Ref, force: bool = False) -> None:  # pragma: no cover - a bug
            calls.append(f"cancel {ref.k}")

    gen = parallel.ray_imap(FakeRay(), abs, list(range(10)), ordered=True, window=3)
    assert [next(gen), next(gen)] == [0, 10]
    gen.close()
    # 3 in the window, one more once the first was taken; none cancelled
    assert calls == [f"submit {k}" for k in range(4)]
