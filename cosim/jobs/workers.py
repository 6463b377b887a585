"""Local worker processes for sweep cells: a worker that dies fails only the cell it held.

``concurrent.futures.ProcessPoolExecutor`` breaks as a whole when one worker dies: every pending
future gets ``BrokenProcessPool`` and the healthy workers are stopped, so neither the cell at
fault nor the other cells' work can be told apart. Here every worker has a pipe of its own and
runs one cell at a time: the driver sends it a payload, the worker answers ``("episode",
cell_id)`` after each finished episode and ``("result", result)`` at the end. The driver waits
on the pipes and on the processes' sentinels; a worker that ends while it holds a cell fails
that cell (saying how the worker ended) and a new worker takes the next one.

A worker never outlives its driver: on Linux the kernel sends it SIGTERM when the driver dies
(``PR_SET_PDEATHSIG``), and everywhere a watchdog thread sees its parent change. It ignores
SIGINT (a Ctrl-C in a terminal reaches the whole process group; the driver decides, then stops
its workers) and takes SIGTERM as a KeyboardInterrupt, so that the cell's temporary folder is
removed on the way out. Its temporary files all go to a scratch folder of the driver's, which
the driver removes at the end: what a killed worker could not remove goes with it.
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from multiprocessing import get_context
from multiprocessing.connection import wait
from typing import Any

from cosim.jobs.exits import Terminated

__all__ = ["LocalWorkers"]

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
WATCH_S = 0.5  # how often a worker looks for its driver
GRACE_S = 10.0  # a stopped worker's time to clean up before it is killed


# ---------------------------------------------------------------------------- worker side
def _on_sigterm(signum: int, frame: Any) -> None:
    # one clean stop: a second SIGTERM (kernel and watchdog both send one) must not cut the
    # cleanup of the first short
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Terminated(signum)


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(WATCH_S)
    os.kill(os.getpid(), signal.SIGTERM)  # the clean way out first
    time.sleep(GRACE_S)
    os._exit(1)  # the main thread is stuck: leave anyway


def _follow_parent(parent_pid: int) -> None:
    """Stop this worker when the driver ``parent_pid`` goes away, however it went."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM))
    # also the portable way, and the case of a driver that died before prctl took effect
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True,
                     name="cosim-parent-watchdog").start()


class _PipeProgress:
    """What a cell puts its finished episodes on (the ``progress`` queue of run_cell_payload)."""

    def __init__(self, conn):
        self.conn = conn

    def put(self, cell_id: str) -> None:
        self.conn.send(("episode", cell_id))


def _serve(conn, parent_pid: int, run_cell: Callable[..., dict[str, Any]], scratch: str) -> None:
    """A worker's life: run the payloads the driver sends, one at a time, until None, the
    end of the pipe or SIGTERM."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)
    _follow_parent(parent_pid)
    tempfile.tempdir = scratch  # every temporary folder of this process
    progress = _PipeProgress(conn)
    try:
        with contextlib.suppress(KeyboardInterrupt, EOFError, BrokenPipeError):
            while (payload := conn.recv()) is not None:
                conn.send(("result", run_cell(payload, progress)))
    finally:
        if os.getppid() != parent_pid:  # the driver died: nobody else removes its scratch
            shutil.rmtree(scratch, ignore_errors=True)


# ---------------------------------------------------------------------------- driver side
class _Worker:
    def __init__(self, ctx, run_cell, scratch: str):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_serve, args=(child, os.getpid(), run_cell, scratch),
                                   name="cosim-sweep-worker")
        self.process.start()
        child.close()
        self.handle: int | None = None  # the submitted payload it runs; None: idle
        self.payload: dict[str, Any] | None = None
        self.started = 0.0

    def take(self, handle: int, payload: dict[str, Any]) -> None:
        self.handle, self.payload, self.started = handle, payload, time.time()
        self.conn.send(payload)

    def died_result(self) -> dict[str, Any]:
        """The failed result of the cell this worker held when it ended."""
        code = self.process.exitcode
        how = f"exit code {code}"
        if code is not None and code < 0:
            with contextlib.suppress(ValueError):
                how = f"killed by {signal.Signals(-code).name}"
        return {"cell_id": self.payload["cell_id"], "ok": False,
                "error": f"its worker process died ({how})",
                "traceback": f"The worker process (pid {self.process.pid}) running this cell "
                             f"ended without a result: {how}. Whatever it printed went to the "
                             "sweep's standard error.\n",
                "wall_s": time.time() - self.started}


class LocalWorkers:
    """Up to ``jobs`` worker processes, each running ``run_cell(payload, progress)`` for one
    payload at a time: the sweep's local backend (submit, wait_any, poll_progress, close)."""

    def __init__(self, jobs: int, run_cell: Callable[..., dict[str, Any]]):
        self.ctx = get_context("spawn")  # torch and zenoh threads do not survive fork
        self.jobs = max(1, int(jobs))
        self.run_cell = run_cell
        self.queue: deque[tuple[int, dict[str, Any]]] = deque()
        self.workers: list[_Worker] = []
        self.episodes: list[str] = []  # cell ids, one per finished episode not yet polled
        self._ids = itertools.count()
        self.scratch = tempfile.mkdtemp(prefix="cosim-sweep-")

    def submit(self, payload: dict[str, Any]) -> int:
        handle = next(self._ids)
        self.queue.append((handle, payload))
        self._dispatch()
        return handle

    def _dispatch(self) -> None:
        """Give queued payloads to idle workers, starting workers up to ``jobs``."""
        while self.queue:
            for gone in [w for w in self.workers if w.handle is None and not _alive(w)]:
                _drop(gone)  # an idle worker that died held no cell: it just goes
                self.workers.remove(gone)
            idle = next((w for w in self.workers if w.handle is None), None)
            if idle is None:
                if len(self.workers) >= self.jobs:
                    return
                idle = _Worker(self.ctx, self.run_cell, self.scratch)
                self.workers.append(idle)
            handle, payload = self.queue.popleft()
            try:
                idle.take(handle, payload)
            except OSError:  # it died just now: the payload waits for the next worker
                idle.handle = idle.payload = None
                self.queue.appendleft((handle, payload))
                _drop(idle)
                self.workers.remove(idle)

    def wait_any(self, pending, timeout_s: float) -> list[tuple[int, dict[str, Any]]]:
        """The (handle, result) of the cells that ended within ``timeout_s``, a dead worker's
        cell as a failed result; a new worker replaces a dead one when cells are queued."""
        busy = [w for w in self.workers if w.handle is not None]
        ready = set(wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout_s))
        done: list[tuple[int, dict[str, Any]]] = []
        for w in busy:
            if w.conn in ready or w.process.sentinel in ready:
                self._collect(w, done)
        self._dispatch()
        return done

    def _collect(self, w: _Worker, done: list) -> None:
        ended = False
        try:
            while w.conn.poll():
                kind, value = w.conn.recv()
                if kind == "episode":
                    self.episodes.append(value)
                else:
                    done.append((w.handle, value))
                    w.handle = w.payload = None
        except (EOFError, OSError):  # the worker's end of the pipe is gone: so is the worker
            ended = True
        if not ended and _alive(w):
            return
        _drop(w)  # a worker that closed its pipe is no use any more, even if it hangs on
        if w.handle is not None:
            done.append((w.handle, w.died_result()))
        self.workers.remove(w)

    def poll_progress(self) -> list[str]:
        """The cell ids of the episodes finished since the last call."""
        out, self.episodes = self.episodes, []
        return out

    def close(self, cancel: bool = False) -> None:
        """Stop every worker: idle ones are told to leave, busy ones (all, with ``cancel``) get
        SIGTERM; a worker still there after GRACE_S is killed."""
        for w in self.workers:
            if cancel or w.handle is not None:
                w.process.terminate()
            else:
                with contextlib.suppress(OSError):
                    w.conn.send(None)
        deadline = time.monotonic() + GRACE_S
        for w in self.workers:
            _drop(w, max(0.0, deadline - time.monotonic()))
        self.workers, self.queue = [], deque()
        shutil.rmtree(self.scratch, ignore_errors=True)


def _alive(w: _Worker) -> bool:
    return not wait([w.process.sentinel], 0)


def _drop(w: _Worker, grace_s: float = GRACE_S) -> None:
    """Wait up to ``grace_s`` for ``w`` to end, kill it if it has not, close its pipe."""
    w.process.join(grace_s)
    if w.process.is_alive():
        w.process.kill()
        w.process.join()
    w.conn.close()
