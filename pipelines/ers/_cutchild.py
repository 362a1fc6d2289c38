"""A min-cut graph kept in a forked child process, so that a cut can be abandoned.

Boykov-Kolmogorov max flow cannot be interrupted, and its time on these graphs cannot be
foreseen (docs/solver.md, "Budgets"): a cut is fast for hundreds of calls and then takes a
hundred times longer. The child inherits the engine's graph at the fork and keeps it, with
its search trees, for every later cut; the parent sends the trajectory capacities, waits
for the source side while watching the solve's wall-clock cap and stop requests, and kills
the child when either comes. Linux only (fork, and a parent-death signal so that a killed
solve leaves no child behind); elsewhere every cut runs in the solve's own process.
"""

from __future__ import annotations

import ctypes
import os
import select
import signal
import sys
import warnings
import weakref

import numpy as np

from pipelines.ers import _budget

WAIT_SLICE = 0.02  # seconds between looks at the cap and the stop flag while a cut runs
_PR_SET_PDEATHSIG = 1


class CutStopped(Exception):
    """The cut was abandoned: the solve's cap passed or a stop was requested."""


def available() -> bool:
    return sys.platform.startswith("linux") and hasattr(os, "fork")


class CutChild:
    """The child process holding `engine`'s graph; `segments` runs one cut there."""

    def __init__(self, engine):
        self.n, self.n_col = engine.n, len(engine._nodes)
        down_r, down_w = os.pipe()  # requests to the child
        up_r, up_w = os.pipe()  # answers from it
        parent = os.getpid()
        with warnings.catch_warnings():  # only max flow and NumPy run in the child
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
        if pid == 0:  # pragma: no cover - the child's coverage is not collected
            code = 0
            try:
                os.close(down_w)
                os.close(up_r)
                _child_setup(parent)
                _serve(engine, down_r, up_w)
            except BaseException:
                code = 1
            finally:
                os._exit(code)
        os.close(down_r)
        os.close(up_w)
        self.pid, self.tx, self.rx = pid, down_w, up_r
        self._end = weakref.finalize(self, _end, pid, down_w, up_r)

    def segments(self, want: np.ndarray, forbidden: np.ndarray, reuse: bool
                 ) -> tuple[np.ndarray, int]:
        """(source side of the cut, max flows run) for the capacities `want`."""
        msg = bytes([1 if reuse else 0]) + want.astype(np.float64).tobytes() \
            + forbidden.astype(np.bool_).tobytes()
        try:
            _write_all(self.tx, msg)
        except OSError as exc:
            self.close()
            raise ChildProcessError(f"the min-cut child process {self.pid} is gone "
                                    f"({exc})") from None
        need = 1 + self.n_col
        buf = bytearray()
        budget = _budget.current()
        while len(buf) < need:
            ready, _, _ = select.select([self.rx], [], [], WAIT_SLICE)
            if ready:
                chunk = os.read(self.rx, need - len(buf))
                if not chunk:
                    status = self.close()
                    if budget.out_of_time():
                        raise CutStopped
                    raise ChildProcessError(f"the min-cut child process {self.pid} ended "
                                            f"(status {status})")
                buf += chunk
            elif budget.out_of_time():
                self.close()
                raise CutStopped
        sel = np.frombuffer(bytes(buf[1:]), dtype=np.bool_).copy()
        return sel, int(buf[0])

    def close(self):
        """Kill and reap the child; its wait status."""
        return self._end()


def _end(pid: int, tx: int, rx: int):
    for fd in (tx, rx):
        try:
            os.close(fd)
        except OSError:
            pass
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    try:
        return os.waitpid(pid, 0)[1]
    except ChildProcessError:
        return None


def _child_setup(parent: int) -> None:  # pragma: no cover - runs in the child
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides, and kills
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    except ValueError:
        pass
    try:  # die with the parent, even by kill -9
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # the parent died before the signal was asked for
        os._exit(0)


def _serve(engine, rx: int, tx: int) -> None:  # pragma: no cover - runs in the child
    n = engine.n
    size = 1 + 8 * n + n
    while True:
        msg = _read_exact(rx, size)
        if msg is None:
            return
        want = np.frombuffer(msg[1 : 1 + 8 * n], dtype=np.float64).copy()
        forbidden = np.frombuffer(msg[1 + 8 * n :], dtype=np.bool_)
        sel, attempts = engine._segments(want, forbidden, bool(msg[0]))
        _write_all(tx, bytes([attempts]) + sel.astype(np.bool_).tobytes())


def _read_exact(fd: int, size: int) -> bytes | None:  # pragma: no cover - runs in the child
    buf = bytearray()
    while len(buf) < size:
        chunk = os.read(fd, size - len(buf))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]
