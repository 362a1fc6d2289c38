"""Two max flows, one answer: Boykov-Kolmogorov (trees reused) and push-relabel report the same
cut of the same integer capacities, so a solve whose slow cuts are made by push-relabel takes
the same steps and gives the same sets."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipelines.ers import _budget, _cutchild, _lagrange, fit_grid
from pipelines.ers._coords import make_coords
from pipelines.ers._cutgraph import Graph, PushRelabel
from pipelines.ers._lagrange import CutEngine, dual
from pipelines.ers.instances import heavy_tailed, lane_keeping

needs_fork = pytest.mark.skipif(not _cutchild.available(), reason="the cut server needs fork")


def _graphs(C, K):
    engine = CutEngine(C, K)
    a, b = engine._edges
    args = (C.n, a, b, engine.cost)
    return engine, Graph(*args), PushRelabel(*args)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(12, 120), st.floats(0.3, 0.95), st.integers(0, 2**31 - 1),
       st.sampled_from(["lane_keeping", "heavy_tailed"]))
def test_both_max_flows_give_the_same_cut(n, alpha, seed, kind):
    """Random multipliers and fixings, trees reused or not, and the dual's own multipliers
    (breakpoints, where two cut sets tie in exact arithmetic): the same set and cost."""
    make = lane_keeping if kind == "lane_keeping" else heavy_tailed
    C = make_coords(make(n, 8, seed=seed % 1000), 0.1, (1.0, 1.0))
    K = min(max(1, int(alpha * n)), n - 1)
    engine, bk, pr = _graphs(C, K)
    rng = np.random.default_rng(seed)
    none = np.zeros(n, bool)
    lams = list(rng.uniform(0.0, 3.0, 6))
    with _budget.active(_budget.Budget(60.0)):
        for _ in range(3):  # the multipliers a dual visits, breakpoints among them
            lam = dual(engine, none, none)[1]
            lams += [lam, lam * (1 + 1e-12)]
            engine = CutEngine(C, K)
    for step, lam in enumerate(lams):
        forced, forbidden = none.copy(), none.copy()
        if step % 3 == 1:
            forced[rng.choice(n, max(1, n // 10), replace=False)] = True
        if step % 3 == 2:
            forbidden[rng.choice(n, max(1, n // 10), replace=False)] = True
        want = np.full(n, float(lam))
        want[forced | engine.always] = engine.big
        want[forbidden] = 0.0
        c1, k1, _ = bk.cut(want, forbidden, step % 4 != 3)
        c2, k2, _ = pr.cut(want, forbidden, True)
        assert np.array_equal(k1, k2) and c1 == c2


def test_the_slack_keeps_bounds_below_the_optimum(monkeypatch):
    """With capacities rounded to a coarse grid (4096 units of room, where the shipped room is
    2^62), the dual's bound still stays at or below the exact optimum, found by brute force
    over all K-subsets, because it is lowered by the rounding slack; without the slack it
    would pass the optimum in most cases. At the shipped room the slack is negligible."""
    from itertools import combinations

    from pipelines.ers import _cutgraph

    def check() -> int:
        over = 0
        for seed in range(4):
            C = make_coords(lane_keeping(11, 6, seed=seed), 0.1, (1.0, 1.0))
            none = np.zeros(C.n, bool)
            for K in (4, 6, 8, 9):
                best = min(C.size(np.isin(np.arange(C.n), s))
                           for s in combinations(range(C.n), K))
                engine = CutEngine(C, K)
                bound = dual(engine, none, none)[0]
                assert bound <= best + 1e-12
                over += bound + engine.slack > best + 1e-12
                if _cutgraph.ROOM == 2.0 ** 62:
                    assert 0 < engine.slack < 1e-9 * best
        return over

    assert check() == 0
    monkeypatch.setattr(_cutgraph, "ROOM", 4096.0)
    assert check() > 0


@needs_fork
def test_a_slow_cut_is_made_by_push_relabel_with_the_same_answer(monkeypatch):
    """A server that does not answer within the switch time (stopped with SIGSTOP, as a
    Boykov-Kolmogorov cut that runs for a minute would be) is killed; the cut is made by
    push-relabel on a new server, with the answer of a cut in this process, and the graph
    keeps push-relabel. Other graphs of the killed server are sent to the new one."""
    C = make_coords(lane_keeping(160, 20, seed=5), 0.1, (1.0, 1.0))
    here = CutEngine(C, 100)
    monkeypatch.setattr(_lagrange, "ISOLATE_FROM", 0)
    monkeypatch.setattr(_cutchild, "SWITCH_MIN_SECONDS", 0.1)
    _cutchild._local.server = None
    there, other = CutEngine(C, 100), CutEngine(C, 110)
    none = np.zeros(C.n, bool)
    pid = there._remote.server.pid
    assert other._remote.server.pid == pid
    with _budget.active(_budget.Budget(60.0)):
        assert there.cut(0.4, none, none)[0] == here.cut(0.4, none, none)[0]
        os.kill(pid, signal.SIGSTOP)
        started = time.perf_counter()
        v, s = there.cut(0.9, none, none)
        took = time.perf_counter() - started
        v0, s0 = here.cut(0.9, none, none)
        assert v == v0 and np.array_equal(s, s0)
        assert 0.1 <= took < 2.0
        assert there._remote.push_relabel and there._remote.server.pid != pid
        deadline = time.monotonic() + 5.0
        while os.path.exists(f"/proc/{pid}") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not os.path.exists(f"/proc/{pid}")
        for lam in (0.2, 1.7):  # push-relabel from now on, the same cuts
            assert there.cut(lam, none, none)[0] == here.cut(lam, none, none)[0]
        # the other graph was on the killed server: it is sent again when next cut
        alone = CutEngine(C, 110)
        assert other.cut(0.9, none, none)[0] == alone.cut(0.9, none, none)[0]
        assert not other._remote.push_relabel
        assert other._remote.server.pid == there._remote.server.pid


@needs_fork
def test_switching_max_flows_midway_does_not_change_the_sets(monkeypatch):
    """With every Boykov-Kolmogorov cut not answered within a millisecond given up for
    push-relabel (so which cuts switch is up to the machine), a work-limited grid gives the
    sets, bounds and statuses of the grid that never switches."""
    X = heavy_tailed(400, 30, seed=2)
    monkeypatch.setattr(_lagrange, "ISOLATE_FROM", 0)
    _cutchild._local.server = None
    steady = fit_grid(X, [0.8, 0.5], work_limit=120, time_limit=120)
    switched = []
    real = _cutchild.RemoteGraph._build

    def build(self):
        switched.append(self.push_relabel)
        real(self)

    monkeypatch.setattr(_cutchild.RemoteGraph, "_build", build)
    monkeypatch.setattr(_cutchild, "SWITCH_MIN_SECONDS", 0.0)
    monkeypatch.setattr(_cutchild, "SWITCH_SECONDS_PER_ELEMENT", 0.0)
    monkeypatch.setattr(_cutchild, "WAIT_SLICE", 0.001)
    _cutchild._local.server = None
    hasty = fit_grid(X, [0.8, 0.5], work_limit=120, time_limit=120)
    assert any(switched)  # some graphs were cut by push-relabel
    for a, b in zip(steady, hasty):
        assert np.array_equal(a.kept, b.kept)
        assert a.bound == b.bound and a.status == b.status and a.objective == b.objective
