"""Min cuts in a cut server: the same cuts as in the solve's process, abandoned at the
wall-clock cap or on a stop request, and never outliving the solve."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pipelines.ers import _budget, _cutchild, _lagrange
from pipelines.ers._coords import make_coords
from pipelines.ers._lagrange import CutEngine, DeadlineReached, dual
from pipelines.ers.instances import heavy_tailed, lane_keeping

pytestmark = pytest.mark.skipif(not _cutchild.available(), reason="the cut server needs fork")

ROOT = Path(__file__).resolve().parents[1]


def _engines(monkeypatch, n=160, K=100, seed=5):
    """An engine cutting in this process and one cutting in a server of its own that never
    gives a cut up for push-relabel (tests/test_cutgraph.py tests that), so that a stopped
    server stands for a long cut."""
    C = make_coords(lane_keeping(n, 20, seed=seed), 0.1, (1.0, 1.0))
    here = CutEngine(C, K)
    monkeypatch.setattr(_lagrange, "ISOLATE_FROM", 0)
    monkeypatch.setattr(_cutchild, "SWITCH_MIN_SECONDS", 1e9)
    _cutchild._local.server = None  # a server of its own: the tests below kill it
    there = CutEngine(C, K)
    assert here._remote is None and there._remote is not None
    return C, here, there


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return True
    return state in ("Z", "X")


def test_cuts_in_a_child_are_the_cuts_of_this_process(monkeypatch):
    """Same graph, same multipliers and fixings, trees reused or not: the same cut sets and
    values, bit for bit, and the same max flows run."""
    C, here, there = _engines(monkeypatch)
    rng = np.random.default_rng(0)
    none = np.zeros(C.n, bool)
    with _budget.active(_budget.Budget(60.0)):
        for step in range(12):
            lam = float(rng.uniform(0.01, 3.0))
            forced, forbidden = none.copy(), none.copy()
            if step % 3 == 1:
                forced[rng.choice(C.n, 5, replace=False)] = True
            if step % 3 == 2:
                forbidden[rng.choice(C.n, 5, replace=False)] = True
                forbidden &= ~forced
            reuse = step % 4 != 3
            here.reuse = there.reuse = reuse
            v1, s1 = here.cut(lam, forced, forbidden)
            v2, s2 = there.cut(lam, forced, forbidden)
            assert v1 == v2
            assert np.array_equal(s1, s2)
        assert here.cuts == there.cuts
        b1 = dual(here, none, none)[0]
        b2 = dual(there, none, none)[0]
    assert b1 == b2


def test_a_cut_that_runs_past_the_cap_is_abandoned(monkeypatch):
    """A server that never answers (stopped here with SIGSTOP, as a cut that runs for minutes
    would be): the cut ends at the solve's wall-clock cap, the dual's bound stays valid
    (DeadlineReached), the server is killed and reaped, and the engine cuts no more; the
    next engine gets a new server."""
    C, here, there = _engines(monkeypatch)
    none = np.zeros(C.n, bool)
    pid = there._remote.server.pid
    with _budget.active(_budget.Budget(0.3)):
        lam = 0.5
        v, _ = there.cut(lam, none, none)
        os.kill(pid, signal.SIGSTOP)
        started = time.perf_counter()
        with pytest.raises(DeadlineReached) as stop:
            dual(there, none, none, lam_hint=2.0)
        took = time.perf_counter() - started
    assert took < 0.3 + 0.5
    assert stop.value.bound == -np.inf or stop.value.bound <= dual(here, none, none)[0] + 1e-9
    assert _gone(pid)
    assert there.spent
    with _budget.active(_budget.Budget(60.0)):
        with pytest.raises(_cutchild.CutStopped):
            there.cut(lam, none, none)
        again = CutEngine(C, there.K)
        assert again._remote.server.pid != pid
        assert again.cut(lam, none, none)[0] == here.cut(lam, none, none)[0] == v


def test_a_stop_request_abandons_a_running_cut(monkeypatch):
    """Ctrl-C / SIGTERM (request_stop) acts within a wait slice, not when max flow ends."""
    C, _, there = _engines(monkeypatch)
    none = np.zeros(C.n, bool)
    pid = there._remote.server.pid
    os.kill(pid, signal.SIGSTOP)
    timer = threading.Timer(0.2, _budget.request_stop)
    try:
        with _budget.active(_budget.Budget(60.0)):
            timer.start()
            started = time.perf_counter()
            with pytest.raises(_cutchild.CutStopped):
                there.cut(1.0, none, none)
            took = time.perf_counter() - started
    finally:
        timer.cancel()
        _budget.clear_stop()
    assert 0.15 < took < 1.0
    assert _gone(pid)


def test_an_exception_from_a_signal_handler_ends_the_server(monkeypatch):
    """Ctrl-C in a library user's process raises KeyboardInterrupt inside the wait: the
    server, whose answer may still come, is killed, so a later cut cannot read a stale one
    (it is made on a new server)."""
    C, here, there = _engines(monkeypatch)
    none = np.zeros(C.n, bool)
    pid = there._remote.server.pid
    os.kill(pid, signal.SIGSTOP)

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGALRM, interrupt)
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.2)
        with _budget.active(_budget.Budget(60.0)), pytest.raises(KeyboardInterrupt):
            there.cut(1.0, none, none)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert _gone(pid)
    with _budget.active(_budget.Budget(60.0)):
        # the graph is sent to a new server, which answers this cut, not the stale one
        assert there.cut(1.0, none, none)[0] == here.cut(1.0, none, none)[0]
        assert there._remote.server.pid != pid
        assert CutEngine(C, there.K).cut(1.0, none, none)[0] == here.cut(1.0, none, none)[0]


def test_a_child_that_dies_leaves_the_cut_to_this_process(monkeypatch):
    """Server killed from outside (the OOM killer, a user): the engine cuts in this process
    from then on, with the same results."""
    C, here, there = _engines(monkeypatch)
    none = np.zeros(C.n, bool)
    os.kill(there._remote.server.pid, signal.SIGKILL)
    with _budget.active(_budget.Budget(60.0)):
        for lam in (0.3, 1.1, 2.5):
            v1, s1 = here.cut(lam, none, none)
            v2, s2 = there.cut(lam, none, none)
            assert v1 == pytest.approx(v2, rel=1e-12, abs=1e-12)
            assert np.array_equal(s1, s2)
    assert there._remote is None and not there.spent


def test_a_child_does_not_outlive_a_killed_solve(tmp_path):
    """kill -9 of the solving process: its cut server goes with it (parent-death signal),
    also while it is busy (here in an endless loop that stands for a long max flow)."""
    script = textwrap.dedent(f"""
        import sys
        import numpy as np
        sys.path.insert(0, {str(ROOT)!r})
        from pipelines.ers import _cutgraph, _lagrange
        from pipelines.ers._coords import make_coords
        from pipelines.ers.instances import lane_keeping

        def busy(self, *args):
            while True:
                pass

        _lagrange.ISOLATE_FROM = 0
        _cutgraph.Graph.cut = busy
        engine = _lagrange.CutEngine(make_coords(lane_keeping(60, 10), 0.1, (1.0, 1.0)), 40)
        print(engine._remote.server.pid, flush=True)
        engine.cut(1.0, np.zeros(60, bool), np.zeros(60, bool))  # never answered
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        child = int(proc.stdout.readline())
        assert not _gone(child)
        proc.kill()
        proc.wait(10)
        deadline = time.monotonic() + 5.0
        while not _gone(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(child)
    finally:
        proc.kill()
        proc.wait(10)


def test_large_graphs_are_cut_in_a_child_and_solve_the_same():
    """The default threshold, on a grid whose branch and bound graphs pass it (800
    trajectories at alpha 0.8: 97k elements): the server cuts them, and the sets are those
    of cutting in this process (a work limit: the same steps)."""
    from pipelines.ers import fit_grid

    X = heavy_tailed(800, 50, seed=2)
    remote = []
    real = _cutchild.RemoteGraph.__init__

    def counting(self, *args):
        real(self, *args)
        remote.append(self.server.pid)

    mp = pytest.MonkeyPatch()
    try:
        mp.setattr(_cutchild.RemoteGraph, "__init__", counting)
        there = fit_grid(X, [0.8, 0.5], work_limit=150, time_limit=120)
        mp.setattr(_lagrange, "ISOLATE_FROM", 10**12)
        here = fit_grid(X, [0.8, 0.5], work_limit=150, time_limit=120)
    finally:
        mp.undo()
    assert remote and len(set(remote)) == 1  # one server for every graph of the grid
    for a, b in zip(there, here):
        assert np.array_equal(a.kept, b.kept) and a.bound == b.bound and a.status == b.status
