"""Where per-log and per-mode work runs: in this process, a local process pool, or Dask.

Every stage cuts its work into independent tasks (a log for ingest and segment, a mode's alpha
grid for fit, a chunk of windows for evaluate) whose results do not depend on where they ran,
and hands them to `tasks()`. The stage decides what a failure means (`on_error`); the executor
only runs the tasks and reports each one's result or exception, labelled, as it finishes.

A local pool spawns its workers (forking a process that runs polars' thread pool can deadlock)
and divides the cores between them, so `--jobs 2` never runs 2 x 2 polars threads on 2 cores.
Dask (`pip install 'ers[dask]'`) runs the same tasks on a `LocalCluster` of `jobs` workers on
127.0.0.1, or on the cluster whose scheduler address is given (docs/scaling.md).
"""

from __future__ import annotations

import contextlib
import logging
import logging.handlers
import multiprocessing
import os
import time
import traceback
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any

from pipelines.errors import ErsError, UsageError

EXECUTORS = ("local", "dask")
_SESSIONS: dict[Executor, Any] = {}  # workers kept by Executor.session(), by executor


@dataclass(frozen=True)
class Executor:
    """How to run a stage's tasks: `kind` local or dask, `jobs` workers, a Dask `scheduler`."""

    kind: str = "local"
    jobs: int = 1
    scheduler: str | None = None

    def __post_init__(self):
        if self.kind not in EXECUTORS:
            raise UsageError(f"unknown executor {self.kind!r}; expected one of "
                             f"{', '.join(EXECUTORS)}")
        if self.jobs < 1:
            raise UsageError(f"jobs must be at least 1, got {self.jobs}")
        if self.scheduler and self.kind != "dask":
            raise UsageError("a scheduler address needs the dask executor (--executor dask)")

    @property
    def parallel(self) -> bool:
        return self.kind == "dask" or self.jobs > 1

    @contextlib.contextmanager
    def session(self):
        """Keep one set of workers (a process pool, or a Dask client and its LocalCluster) for
        every stage run inside the block, instead of starting them stage by stage."""
        if not self.parallel or self in _SESSIONS:
            yield self
            return
        with _client(self) if self.kind == "dask" else _process_pool(self.jobs) as workers:
            _SESSIONS[self] = workers
            try:
                yield self
            finally:
                del _SESSIONS[self]

    @classmethod
    def of(cls, kind: str | None = "local", jobs: int | None = 1,
           scheduler: str | None = None) -> Executor:
        """From config-style settings, where None or '' means the default."""
        return cls(kind or "local", int(jobs or 1), scheduler or None)


@dataclass(frozen=True)
class Outcome:
    """One finished task: its position in the task list and its value or its error."""

    index: int
    value: Any = None
    error: BaseException | None = None
    trace: str = ""

    @property
    def ok(self) -> bool:
        return self.error is None

    def unwrap(self, label: str = "") -> Any:
        """The value; an internal error in a worker becomes an `ErsError` naming the task."""
        if self.error is None:
            return self.value
        if isinstance(self.error, ErsError):
            raise self.error
        where = f"{label}: " if label else ""
        raise ErsError(f"{where}worker failed: {type(self.error).__name__}: {self.error}"
                       ) from self.error


def tasks(fn: Callable[..., Any], args: Sequence[tuple], ex: Executor) -> Iterator[Outcome]:
    """Run `fn(*a)` for every `a` in `args` and yield each `Outcome` as it finishes.

    Serial runs yield in order; pools yield in completion order. Stopping the iteration
    early (a failure under `on_error="fail"`) cancels the tasks not yet started. `fn` must be
    a module-level function so that workers can import it.
    """
    if not args:
        return
    if ex.kind == "dask":
        yield from _dask(fn, args, ex)
    elif not in_local_workers(ex, len(args)):
        for i, a in enumerate(args):
            yield _call(i, fn, a)
    else:
        yield from _pool(fn, args, ex)


def in_local_workers(ex: Executor, n_tasks: int) -> bool:
    """Whether `tasks` runs these tasks in this machine's worker processes."""
    return ex.kind == "local" and ex.jobs > 1 and n_tasks > 1


@contextlib.contextmanager
def relayed_logs(on: bool):
    """A queue (None when not `on`) that local workers put log records on, re-emitted here
    through the logger each names, as if logged in this process: a spawned worker has no
    handler of its own, so without it a fit's progress lines were lost with `--jobs 2`."""
    if not on:
        yield None
        return
    from multiprocessing.managers import SyncManager

    manager = SyncManager(ctx=multiprocessing.get_context("spawn"))
    manager.start(die_with_parent, (os.getpid(),))  # no orphan, even after kill -9
    with manager:
        lines = manager.Queue()
        listener = logging.handlers.QueueListener(lines, _Relay())
        listener.start()
        try:
            yield lines
        finally:
            listener.stop()


class _Relay(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        log = logging.getLogger(record.name)
        if log.isEnabledFor(record.levelno):  # the levels here decide, as for our own lines
            log.handle(record)


@contextlib.contextmanager
def logging_to(lines, name: str, level: int = logging.INFO):
    """In a worker: the `name` logger's records at `level` and above go on `lines` (a queue
    of `relayed_logs`) and nowhere else, for the block."""
    if lines is None:
        yield
        return
    log = logging.getLogger(name)
    handler = logging.handlers.QueueHandler(lines)
    saved = log.level, log.propagate
    log.addHandler(handler)
    log.setLevel(level)
    log.propagate = False
    try:
        yield
    finally:
        log.removeHandler(handler)
        log.setLevel(saved[0])
        log.propagate = saved[1]


def _call(index: int, fn: Callable[..., Any], a: tuple) -> Outcome:
    try:
        return Outcome(index, fn(*a))
    except Exception as exc:  # noqa: BLE001 - reported to the caller, labelled
        return Outcome(index, error=exc, trace=traceback.format_exc())


@contextlib.contextmanager
def _process_pool(workers: int):
    """A spawned pool that, when left by an exception (a failure under `fail`, Ctrl-C, or
    SIGTERM from a batch scheduler), stops its workers at once.

    A plain `with ProcessPoolExecutor` would wait for the running tasks, and a fit task can
    run for minutes: the process would neither exit nor give the cores back.
    """
    threads = _threads(workers)
    others = set(multiprocessing.active_children())  # e.g. a Dask LocalCluster's: not ours
    with _env(POLARS_MAX_THREADS=threads, OMP_NUM_THREADS=threads):
        pool = ProcessPoolExecutor(max_workers=workers,
                                   mp_context=multiprocessing.get_context("spawn"),
                                   initializer=die_with_parent, initargs=(os.getpid(),))
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        _stop_workers(others)
        raise
    pool.shutdown(wait=True)


def _stop_workers(others: set) -> None:
    """Terminate (then kill) every child process not in `others`, until a pass finds none
    (a few at most: the pool's manager thread may still be starting one), and wait for each
    one's exit code, which comes a moment late when that thread reaped the worker first."""
    for attempt in range(10):
        workers = [w for w in multiprocessing.active_children() if w not in others]
        if not workers:
            if attempt:
                return
            time.sleep(0.05)  # a worker being spawned right now shows up in a moment
            continue
        for worker in workers:
            worker.terminate()
        for worker in workers:
            worker.join(5.0)
            if worker.is_alive():
                worker.kill()
                worker.join(1.0)
        # the pool's manager thread may reap a worker first: until it stores the exit code,
        # `is_alive()` here says True for a process that is gone (seen in 1 of ~10 runs)
        until = time.monotonic() + 1.0
        while any(w.exitcode is None for w in workers) and time.monotonic() < until:
            time.sleep(0.01)


def _pool(fn, args, ex: Executor) -> Iterator[Outcome]:
    with contextlib.ExitStack() as stack:
        pool = _SESSIONS.get(ex) or stack.enter_context(
            _process_pool(min(ex.jobs, len(args))))
        futures = {pool.submit(_call, i, fn, a): i for i, a in enumerate(args)}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=futures.get):
                    yield _settled(futures[fut], fut)
        finally:
            for fut in pending:
                fut.cancel()


def _settled(index: int, fut) -> Outcome:
    """A pool future's outcome; a worker that died (killed, out of memory) is an error too."""
    try:
        return fut.result()
    except Exception as exc:  # noqa: BLE001
        return Outcome(index, error=exc, trace="".join(traceback.format_exception(exc)))


@contextlib.contextmanager
def _client(ex: Executor):
    """A client of the scheduler at `ex.scheduler`, or of a new LocalCluster of `ex.jobs`."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise UsageError("the dask executor needs dask.distributed: "
                         "pip install 'ers[dask]'") from None
    if ex.scheduler:
        try:
            client = Client(ex.scheduler)  # waits distributed.comm.timeouts.connect
        except OSError as exc:
            raise UsageError(f"cannot reach the Dask scheduler at {ex.scheduler}: "
                             f"{exc}") from None
        with client:
            yield client
        return
    threads = _threads(ex.jobs)
    with LocalCluster(n_workers=ex.jobs, threads_per_worker=1, processes=True,
                      host="127.0.0.1", dashboard_address=":0",
                      env={"POLARS_MAX_THREADS": threads, "OMP_NUM_THREADS": threads}
                      ) as cluster, Client(cluster) as client:
        yield client


def _dask(fn, args, ex: Executor) -> Iterator[Outcome]:
    from distributed import as_completed

    with contextlib.ExitStack() as stack:
        client = _SESSIONS.get(ex) or stack.enter_context(_client(ex))
        run = uuid.uuid4().hex[:8]  # keys stay distinct when runs share a scheduler
        futures = [client.submit(_call, i, fn, a, pure=False, key=f"ers-{fn.__name__}-{run}-{i}")
                   for i, a in enumerate(args)]
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in as_completed(futures):
                if fut.status == "error":
                    exc = fut.exception()
                    yield Outcome(index[fut.key], error=exc, trace=str(fut.traceback()))
                else:
                    yield fut.result()
        finally:
            client.cancel([f for f in futures if not f.done()])


def die_with_parent(parent: int) -> None:
    """Worker initializer: end this worker when the process that started it dies, even by
    kill -9 (which runs no cleanup of ours): the kernel's parent-death signal on Linux, a
    watchdog thread polling the parent elsewhere. Orphans would hold memory and cores."""
    import signal
    import sys
    import threading
    import time

    if sys.platform == "linux":
        import ctypes

        pr_set_pdeathsig = 1
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0) == 0:
            if os.getppid() != parent:  # the parent died before the signal was armed
                os._exit(1)
            return

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="ers-parent-watchdog", daemon=True).start()


def _threads(workers: int) -> str:
    """Threads per worker (polars, BLAS) so that the workers together fill the cores."""
    return str(max(1, (os.cpu_count() or 1) // workers))


@contextlib.contextmanager
def _env(**values: str):
    """Environment for spawned workers; they read it at start-up (polars' pool size)."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
