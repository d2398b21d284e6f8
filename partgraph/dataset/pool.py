"""Worker processes for the shapes of a build, with a time limit per shape.

Each worker runs one :class:`~partgraph.dataset.config.ShapeTask` at a time and
sends back its build record over a pipe. A shape that runs past ``timeout``
seconds gets its worker killed and replaced, and is recorded as failed ("timeout
after N s"); a worker that dies (a crash in a native library, the OOM killer) is
replaced the same way. Either way the run goes on, and a rerun retries the shape
(failed shapes have no hierarchy file, so they are not skipped).

Workers start from a forkserver preloaded with the pipeline modules and Open3D
(cheap to fork, no threads inherited from the parent) and never import torch; the
parent imports neither the pipeline nor Open3D, and starts the forkserver before
it scans the shapes (:func:`start_server`), so the preload runs beside the scan. Tasks are
handed out largest first (by the size of their mesh files), so a heavy shape
does not start last and keep one core busy while the others idle.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from partgraph.dataset.config import ShapeTask
from partgraph.dataset.records import record_failure

PRELOAD = [
    "partgraph.dataset.build",
    "partgraph.geometry.obb",
    "partgraph.geometry.sampling",
    "partgraph.relations.detect",
    # Open3D without its drawing package (1 s to import, not 1.5): once in the
    # server, not in every worker.
    "partgraph.dataset.headless",
]


_BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")
_LONGEST_WAIT_S = 3600.0  # poll() takes no larger timeout than ~24 days; an hour is plenty


def mesh_bytes(folder: str | Path) -> int:
    """Total size of a shape folder's obj files: a cheap estimate of its build cost."""
    total = 0
    for sub in ("objs", "textured_objs"):
        try:
            with os.scandir(Path(folder) / sub) as entries:
                total += sum(e.stat().st_size for e in entries if e.name.endswith(".obj"))
        except OSError:
            continue
    return total


def largest_first(tasks: list[ShapeTask]) -> list[ShapeTask]:
    """``tasks`` by decreasing mesh size (ties keep their order)."""
    sizes = [mesh_bytes(t.folder) for t in tasks]
    order = sorted(range(len(tasks)), key=lambda i: -sizes[i])
    return [tasks[i] for i in order]


def _serve(conn: Connection) -> None:
    """Worker loop: receive a task, send its record; stop on None."""
    # Ctrl-C reaches the whole process group; only the parent decides what to do.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from partgraph.dataset.build import process_shape  # preloaded: the parent never imports it

    while True:
        task = conn.recv()
        if task is None:
            return
        conn.send(process_shape(task))


@dataclass
class _Worker:
    process: multiprocessing.process.BaseProcess
    conn: Connection
    task: ShapeTask | None = None
    started: float = 0.0


@contextmanager
def _one_blas_thread() -> Iterator[None]:
    """While workers start: one BLAS thread a worker, read by the forkserver (started
    with the first worker, then kept for the process) when it imports numpy. A
    worker is one core: two workers with two BLAS threads each fought over two
    cores in the box stage's matrix products. A value the user set wins."""
    saved = {name: os.environ.get(name) for name in _BLAS_THREAD_VARIABLES}
    for name in _BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def available_cores() -> int:
    """The cores this process may use (the default worker count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _context() -> multiprocessing.context.BaseContext:
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context()
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(PRELOAD)
    return context


def start_server() -> None:
    """Start the forkserver the workers fork from, if it is not running yet, and return
    at once: its preload (numpy, scipy, Open3D and the pipeline, a second or more) then
    runs beside whatever the caller does before its first worker (scanning the shape
    folders, checking settings), not after it."""
    if _context().get_start_method() != "forkserver":
        return
    from multiprocessing import forkserver

    with _one_blas_thread():
        forkserver.ensure_running()


class ShapePool:
    """``workers`` processes running shape tasks (see the module docstring)."""

    def __init__(self, workers: int, timeout: float | None) -> None:
        self.size = workers
        self.timeout = timeout
        self._context = _context()
        self._workers: list[_Worker] = []

    def _start(self) -> _Worker:
        parent, child = self._context.Pipe(duplex=True)
        process = self._context.Process(target=_serve, args=(child,), daemon=True)
        process.start()
        child.close()
        return _Worker(process, parent)

    def _give(self, worker: _Worker, pending: deque[ShapeTask]) -> None:
        worker.task = pending.popleft()
        worker.started = time.monotonic()
        worker.conn.send(worker.task)

    def _replace(self, worker: _Worker) -> None:
        worker.process.kill()
        worker.process.join()
        worker.conn.close()
        self._workers[self._workers.index(worker)] = self._start()

    def _wait_s(self, busy: list[_Worker]) -> float | None:
        if self.timeout is None:
            return None
        soonest = min(w.started for w in busy) + self.timeout
        return min(max(soonest - time.monotonic(), 0.0), _LONGEST_WAIT_S)

    def _collect(self, worker: _Worker) -> dict[str, Any]:
        """The record of a worker whose pipe or process became ready."""
        task = worker.task
        worker.task = None
        try:
            return worker.conn.recv()
        except (EOFError, OSError):
            code = worker.process.exitcode
            self._replace(worker)
            return record_failure(task, "WorkerDied", f"worker process died (exit code {code})")

    def _expire(self, busy: list[_Worker]) -> Iterator[dict[str, Any]]:
        now = time.monotonic()
        for worker in busy:
            if self.timeout is not None and now - worker.started >= self.timeout:
                task, worker.task = worker.task, None
                self._replace(worker)
                yield record_failure(task, "Timeout", f"timeout after {self.timeout:g} s")

    def run(self, tasks: list[ShapeTask]) -> Iterator[dict[str, Any]]:
        """Build records of ``tasks`` as they finish (any order). Closing the iterator
        (or Ctrl-C) kills the workers at once; every file they write is atomic."""
        pending = deque(tasks)
        with _one_blas_thread():
            self._workers = [self._start() for _ in range(min(self.size, len(tasks)))]
        try:
            while True:
                for worker in self._workers:
                    if worker.task is None and pending:
                        self._give(worker, pending)
                busy = [w for w in self._workers if w.task is not None]
                if not busy:
                    return
                ready = wait(
                    [w.conn for w in busy] + [w.process.sentinel for w in busy],
                    self._wait_s(busy),
                )
                for worker in busy:
                    if worker.conn in ready or worker.process.sentinel in ready:
                        yield self._collect(worker)
                yield from self._expire([w for w in self._workers if w.task is not None])
        finally:
            self._stop()

    def _stop(self) -> None:
        for worker in self._workers:
            if worker.task is None and worker.process.is_alive():
                try:
                    worker.conn.send(None)
                except OSError:
                    pass
            else:
                worker.process.kill()
        for worker in self._workers:
            worker.process.join(timeout=5)
            if worker.process.is_alive():
                worker.process.kill()
                worker.process.join()
            worker.conn.close()
        self._workers = []
