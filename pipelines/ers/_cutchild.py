"""Min-cut graphs kept in a forked cut server, so that a cut can be abandoned.

Boykov-Kolmogorov max flow cannot be interrupted, and its time on these graphs cannot be
foreseen (docs/solver.md, "Budgets"): a cut is fast for hundreds of calls and then takes a
hundred times longer. Each solving thread forks one server when it first needs one; the
server builds the graphs it is sent and keeps them, with their search trees, for every
later cut. The solve sends the trajectory capacities and waits for the answer while watching
its wall-clock cap and stop requests, and kills the server when either comes (every graph
on it is then spent: the solve is ending), or when the cut runs far longer than push-relabel
would take (`RemoteGraph`: the cut is then made by push-relabel on a new server, with the same
answer). One server per thread rather than a child per graph, so that the fork, whose
page-table copy grows with the solving process (1 GB at 100k windows), is seldom paid. Linux
only (fork, and a parent-death signal so that a killed solve leaves no server behind);
elsewhere every cut runs in the solve's process.
"""

from __future__ import annotations

import ctypes
import os
import select
import signal
import struct
import sys
import threading
import time
import warnings
import weakref

import numpy as np

from pipelines.ers import _budget
from pipelines.ers._cutgraph import Graph, PushRelabel

WAIT_SLICE = 0.02  # seconds between looks at the cap and the stop flag while a cut runs
# when a Boykov-Kolmogorov cut is given up for push-relabel. On the default dataset's box-cell
# graphs (200k-250k elements) push-relabel took 0.6-2.8 us per element, where those
# Boykov-Kolmogorov cuts took 0.05-0.8 us when they went well and 20-200 us when they did not;
# on its 520k-element block-dual graph push-relabel took 5-11 us and Boykov-Kolmogorov 0.5-4:
# so a wait a little longer than push-relabel's worst, not its typical time
SWITCH_SECONDS_PER_ELEMENT = 8e-6
SWITCH_MIN_SECONDS = 0.5
_PR_SET_PDEATHSIG = 1
_HEAD = struct.Struct("<cI")  # operation, graph id
_BUILD = struct.Struct("<III")  # trajectories, columns, arcs
_ANSWER = struct.Struct("<Bd")  # max flows run, cost of the source side
_local = threading.local()


class CutStopped(Exception):
    """The cut was abandoned: the solve's cap passed or a stop was requested."""


def available() -> bool:
    return sys.platform.startswith("linux") and hasattr(os, "fork")


class _SlowCut(Exception):
    """Boykov-Kolmogorov ran past its switch time; the server was killed."""


class RemoteGraph:
    """A `Graph` held by this thread's cut server.

    A cut that Boykov-Kolmogorov has not answered after `SWITCH_SECONDS_PER_ELEMENT` per
    graph element (about what push-relabel takes, pessimistically) is given up: the server is
    killed, and a new one cuts the same capacities by push-relabel (`_cutgraph.PushRelabel`),
    which this graph then keeps. Both report the maximal source side of the exact max flow, so
    the answer is the same either way; the other graphs of the killed server are sent again to
    the new one when next cut, with fresh search trees (which changes their times, not their
    cuts)."""

    def __init__(self, n: int, a: np.ndarray, b: np.ndarray, cost: np.ndarray):
        self.n = n
        self._arrays = (a, b, cost)
        self.elements = len(cost) + len(a)
        self.push_relabel = False
        self._build()

    def _build(self) -> None:
        a, b, cost = self._arrays
        self.server = _server()
        self.id = self.server.new_id()
        kind = b"P" if self.push_relabel else b"B"
        msg = (_HEAD.pack(kind, self.id) + _BUILD.pack(self.n, len(cost), len(a))
               + a.astype("<i4").tobytes() + b.astype("<i4").tobytes()
               + cost.astype("<f8").tobytes())
        self.server.ask(msg, 1)
        weakref.finalize(self, self.server.drop, self.id)

    def cut(self, want: np.ndarray, forbidden: np.ndarray, reuse: bool
            ) -> tuple[float, np.ndarray, int]:
        if not self.server.alive:  # killed for another graph's slow cut: sent again
            if _budget.current().out_of_time():
                raise CutStopped
            self._build()
        body = (bytes([1 if reuse else 0]) + want.astype("<f8").tobytes()
                + forbidden.astype(np.bool_).tobytes())
        size = _ANSWER.size + self.n
        switch = None if self.push_relabel else max(
            SWITCH_MIN_SECONDS, SWITCH_SECONDS_PER_ELEMENT * self.elements)
        try:
            answer = self.server.ask(_HEAD.pack(b"C", self.id) + body, size, switch)
        except _SlowCut:
            self.push_relabel = True
            self._build()
            answer = self.server.ask(_HEAD.pack(b"C", self.id) + body, size)
        attempts, cost = _ANSWER.unpack_from(answer)
        kept = np.frombuffer(answer, dtype=np.bool_, offset=_ANSWER.size).copy()
        return cost, kept, attempts


def _server() -> "_Server":
    server = getattr(_local, "server", None)
    if server is None or not server.alive or server.owner != os.getpid():
        server = _local.server = _Server()
    return server


class _Server:
    """A forked process serving one thread's graphs, strictly one request at a time."""

    def __init__(self):
        down_r, down_w = os.pipe()  # requests to the server
        up_r, up_w = os.pipe()  # answers from it
        parent = os.getpid()
        with warnings.catch_warnings():  # only max flow and NumPy run in the server
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
        if pid == 0:  # pragma: no cover - the server's coverage is not collected
            code = 0
            try:
                os.close(down_w)
                os.close(up_r)
                _child_setup(parent)
                _serve(down_r, up_w)
            except BaseException:
                code = 1
            finally:
                os._exit(code)
        os.close(down_r)
        os.close(up_w)
        self.pid, self.tx, self.rx, self.owner = pid, down_w, up_r, parent
        self.alive = True
        self._ids = 0
        self._drops: list[int] = []
        self._end = weakref.finalize(self, _end, pid, down_w, up_r, parent)

    def new_id(self) -> int:
        self._ids += 1
        return self._ids

    def drop(self, gid: int) -> None:
        # a finalizer may run in the middle of a request: the drop goes with the next one
        self._drops.append(gid)

    def ask(self, msg: bytes, size: int, switch: float | None = None) -> bytes:
        """The server's answer of `size` bytes to `msg`; CutStopped at the cap or a stop, and
        `_SlowCut` (the server killed) when no answer came within `switch` seconds."""
        if not self.alive:
            raise CutStopped
        drops, self._drops = self._drops, []
        msg = b"".join(_HEAD.pack(b"D", gid) for gid in drops) + msg
        try:
            _write_all(self.tx, msg)
        except OSError as exc:
            self.close()
            raise ChildProcessError(f"the min-cut server {self.pid} is gone ({exc})") from None
        try:
            return self._answer(size, switch)
        except BaseException:
            # stopped (the cap, a stop), dead, or interrupted by a signal handler's exception
            # (Ctrl-C): an answer may still be on its way, so this server serves no more
            self.close()
            raise

    def _answer(self, size: int, switch: float | None) -> bytes:
        buf = bytearray()
        budget = _budget.current()
        give_up = np.inf if switch is None else time.perf_counter() + switch
        while len(buf) < size:
            ready, _, _ = select.select([self.rx], [], [], WAIT_SLICE)
            if ready:
                chunk = os.read(self.rx, size - len(buf))
                if not chunk:
                    status = self.close()
                    if budget.out_of_time():
                        raise CutStopped
                    raise ChildProcessError(f"the min-cut server {self.pid} ended "
                                            f"(status {status})")
                buf += chunk
            elif budget.out_of_time():
                raise CutStopped
            elif not buf and time.perf_counter() > give_up:
                raise _SlowCut
        return bytes(buf)

    def close(self):
        """Kill and reap the server; its wait status."""
        self.alive = False
        return self._end()


def _end(pid: int, tx: int, rx: int, owner: int):
    if os.getpid() != owner:  # a fork of the solving process: the server is not its own
        return None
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


def _child_setup(parent: int) -> None:  # pragma: no cover - runs in the server
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the solve decides, and kills
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    except ValueError:
        pass
    try:  # die with the solving thread, even by kill -9
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # the parent died before the signal was asked for
        os._exit(0)


def _serve(rx: int, tx: int) -> None:  # pragma: no cover - runs in the server
    graphs: dict[int, Graph] = {}
    while True:
        head = _read_exact(rx, _HEAD.size)
        if head is None:
            return
        op, gid = _HEAD.unpack(head)
        if op == b"D":
            graphs.pop(gid, None)
        elif op in (b"B", b"P"):
            n, cols, arcs = _BUILD.unpack(_read_exact(rx, _BUILD.size))
            a = np.frombuffer(_read_exact(rx, 4 * arcs), dtype="<i4")
            b = np.frombuffer(_read_exact(rx, 4 * arcs), dtype="<i4")
            cost = np.frombuffer(_read_exact(rx, 8 * cols), dtype="<f8")
            graphs[gid] = (Graph if op == b"B" else PushRelabel)(n, a, b, cost)
            _write_all(tx, b"k")
        elif op == b"C":
            g = graphs[gid]
            reuse = _read_exact(rx, 1)[0]
            want = np.frombuffer(_read_exact(rx, 8 * g.n), dtype="<f8").copy()
            forbidden = np.frombuffer(_read_exact(rx, g.n), dtype=np.bool_)
            cost, kept, attempts = g.cut(want, forbidden, bool(reuse))
            _write_all(tx, _ANSWER.pack(attempts, cost) + kept.tobytes())
        else:
            return


def _read_exact(fd: int, size: int) -> bytes | None:  # pragma: no cover - runs in the server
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
