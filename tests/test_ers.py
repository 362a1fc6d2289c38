"""The solver against brute force on small instances, and its guarantees on the Tube."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from pipelines.errors import InputError, UsageError
from pipelines.ers import EmpiricalReachableSet, fit_grid, fit_tube, n_keep, tube_of, tube_size
from pipelines.ers.instances import heavy_tailed, lane_keeping

TOL = 1e-7


def brute_force(X, K, dt, weights):
    best = math.inf
    for comb in itertools.combinations(range(X.shape[0]), K):
        lo, hi = tube_of(X, np.isin(np.arange(X.shape[0]), comb))
        best = min(best, tube_size(lo, hi, dt, weights))
    return best


@st.composite
def instances(draw):
    n = draw(st.integers(2, 9))
    steps = draw(st.integers(1, 4))
    kind = draw(st.sampled_from(["random", "ties", "duplicates", "collinear", "constant_y"]))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    X = np.zeros((n, steps + 1, 2))
    X[:, 1:, :] = rng.normal(size=(n, steps, 2)) * rng.uniform(0.1, 3.0)
    if kind == "ties":
        X = np.round(X)
    elif kind == "duplicates":
        X[rng.integers(0, n, n // 2)] = X[0]
    elif kind == "collinear":
        X[:, :, 1] = 0.5 * X[:, :, 0]
    elif kind == "constant_y":
        X[:, :, 1] = 0.0
    X[:, 0, :] = 0.0
    weights = draw(st.sampled_from([(1.0, 1.0), (1.0, 0.0), (0.3, 2.0)]))
    return X, weights


def _check_tube(X, tube, K, dt, weights):
    assert tube.n_kept >= K
    lo, hi = tube_of(X, tube.kept)
    np.testing.assert_allclose(tube.lower, lo)
    np.testing.assert_allclose(tube.upper, hi)
    assert abs(tube.objective - tube_size(lo, hi, dt, weights)) <= TOL
    assert tube.bound <= tube.objective + TOL
    assert tube.status in ("optimal", "time_limit", "work_limit", "heuristic")


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(instances())
def test_every_method_against_brute_force(inst):
    X, weights = inst
    n = X.shape[0]
    alphas = [K / n for K in range(1, n + 1)]
    Ks = [n_keep(a, n) for a in alphas]
    assert Ks == list(range(1, n + 1))
    opt = [brute_force(X, K, 0.1, weights) for K in Ks]
    for method in ("exact", "greedy", "nested"):
        tubes = fit_grid(X, alphas, dt=0.1, weights=weights, method=method)
        for K, best, tube in zip(Ks, opt, tubes):
            _check_tube(X, tube, K, 0.1, weights)
            assert tube.bound <= best + TOL * max(1.0, best)
            assert tube.objective >= best - TOL * max(1.0, best)
            if method == "exact":
                assert tube.objective == pytest.approx(best, rel=1e-6, abs=TOL)
                assert tube.status == "optimal"
        if method == "nested":
            for bigger, smaller in zip(tubes[::-1], tubes[::-1][1:]):
                assert not (smaller.kept & ~bigger.kept).any()


@pytest.mark.parametrize("make", [lane_keeping, heavy_tailed])
def test_exact_beats_or_matches_greedy_and_certifies(make):
    X = make(40, 10, seed=5)
    for a in (0.9, 0.7):
        ex = fit_tube(X, a, method="exact")
        gr = fit_tube(X, a, method="greedy")
        assert ex.status == "optimal" and ex.gap <= 1e-6
        assert ex.objective <= gr.objective + TOL
        assert gr.bound <= ex.objective + TOL
        assert ex.n_kept == math.ceil(a * 40)


def test_alpha_one_keeps_everything():
    X = lane_keeping(15, 5, seed=1)
    t = fit_tube(X, 1.0)
    assert t.kept.all() and t.gap == 0.0 and t.status == "optimal"


def test_time_limit_reports_certified_gap():
    X = lane_keeping(300, 30, seed=2)
    t = fit_tube(X, 0.7, time_limit=0.05)
    _check_tube(X, t, n_keep(0.7, 300), 0.1, (1.0, 1.0))
    assert t.status in ("time_limit", "optimal")
    assert 0.0 <= t.gap <= 1.0
    assert t.seconds < 5.0


def test_small_alpha_on_many_trajectories_reports_its_gap():
    X = lane_keeping(120, 30, seed=2)
    t = fit_tube(X, 0.3, time_limit=2.0)
    _check_tube(X, t, n_keep(0.3, 120), 0.1, (1.0, 1.0))
    greedy = fit_tube(X, 0.3, method="greedy")
    assert t.objective <= greedy.objective + TOL
    assert t.status in ("heuristic", "time_limit", "optimal")
    assert t.gap == pytest.approx((t.objective - t.bound) / t.objective)


@pytest.mark.parametrize("bad, msg", [
    ("nan", "NaN"), ("origin", "origin"), ("shape", "shape")])
def test_bad_trajectories_are_refused(bad, msg):
    X = lane_keeping(6, 4, seed=0)
    if bad == "nan":
        X[2, 3, 1] = np.nan
    elif bad == "origin":
        X[4, 0, 0] = 1.0
    else:
        X = X[:, :, 0]
    with pytest.raises(InputError, match=msg):
        fit_tube(X, 0.5)


def test_bad_options_are_refused():
    X = lane_keeping(6, 4, seed=0)
    with pytest.raises(UsageError):
        fit_tube(X, 0.0)
    with pytest.raises(UsageError):
        fit_tube(X, 0.5, method="magic")
    with pytest.raises(UsageError):
        fit_tube(X, 0.5, weights=(1.0, -1.0))


def test_estimator_contains_its_kept_trajectories():
    X = lane_keeping(30, 8, seed=3)
    est = EmpiricalReachableSet(alpha=0.8).fit(X)
    assert est.contains(X[est.kept_]).all()
    assert est.kept_.sum() == 24
    assert est.tube_.status == "optimal"
    far = X[:1].copy()
    far[0, 1:, 1] += 100.0
    assert not est.contains(far)[0]


def _optimum_per_k(C):
    """Brute force on prepared coordinates: the optimal size for every K (index K - 1)."""
    n = C.n
    out = []
    for K in range(1, n + 1):
        idx = np.array(list(itertools.combinations(range(n), K)))
        sub = C.V[idx]  # (subsets, K, D)
        out.append(float(((sub.max(axis=1) - sub.min(axis=1)) @ C.c).min()) if C.d else 0.0)
    return out


@st.composite
def larger_instances(draw):
    """Up to 14 trajectories: the box bound needs room for its cells to differ from the root."""
    n = draw(st.integers(3, 14))
    steps = draw(st.integers(1, 5))
    kind = draw(st.sampled_from(["random", "ties", "duplicates", "collinear", "constant_y",
                                 "smooth"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    X = np.zeros((n, steps + 1, 2))
    X[:, 1:, :] = rng.normal(size=(n, steps, 2))
    if kind == "ties":
        X = np.round(X)
    elif kind == "duplicates":
        X[rng.integers(0, n, n // 2)] = X[n - 1]
    elif kind == "collinear":
        X[:, :, 1] = -0.5 * X[:, :, 0]
    elif kind == "constant_y":
        X[:, :, 1] = 0.0
    elif kind == "smooth":
        X[:, 1:, :] = np.cumsum(X[:, 1:, :], axis=1)
    X[:, 0, :] = 0.0
    weights = draw(st.sampled_from([(1.0, 1.0), (0.0, 1.0), (0.3, 2.0)]))
    return X, weights


def _cell_part(S_j, col, K, a0, a1, b0, b1):
    """A cell's bound on one block, the plain way: every position of the kept minimum in
    [a0, a1], its maximum the K-th from it or at least b0, and at most b1 (ranks)."""
    v = S_j[col]
    best = np.inf
    for st_ in range(len(col)):
        if not a0 <= col[st_] <= a1:
            continue
        for e in range(st_ + K - 1, len(col)):
            if b0 <= col[e] <= b1:
                best = min(best, v[e] - v[st_])
                break
    return best


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 12), st.integers(0, 2**31 - 1), st.booleans())
def test_cell_bound_per_block_is_the_plain_minimum(K, seed, ties):
    """`_Level.evaluate` finds each block's narrowest window of K trajectories whose ends
    lie in the cell's rank intervals by slices; a double loop over the positions agrees."""
    from pipelines.ers._boxes import _Level
    from pipelines.ers._coords import make_coords

    rng = np.random.default_rng(seed)
    n = int(rng.integers(K, 30))
    X = np.zeros((n, 3, 2))
    X[:, 1:, :] = rng.normal(size=(n, 2, 2))
    if ties:
        X = np.round(X)
    C = make_coords(X, 0.1, (1.0, 1.0))
    if C.d == 0:
        return
    level = _Level(C, K, 1, 1)
    idx = np.sort(rng.choice(n, int(rng.integers(K, n + 1)), replace=False))
    ends = np.sort(rng.integers(0, n, (level.m, 4)), axis=1)
    a0, a1, b0, b1 = (ends[:, i].copy() for i in range(4))
    bound, cell = level.evaluate(idx, a0.copy(), a1.copy(), b0.copy(), b1.copy(), None, -np.inf)
    r = level.rank[idx]
    ok = ((r >= a0) & (r <= b1)).all(axis=1)
    fr = np.sort(r[ok], axis=0)
    parts = [_cell_part(level.S[j], fr[:, j], K, a0[j], a1[j], b0[j], b1[j]) if len(fr) >= K
             else np.inf for j in range(level.m)]
    if not np.isfinite(sum(parts)):
        assert bound == np.inf
        return
    assert bound == sum(parts) or bound == pytest.approx(sum(parts), rel=1e-12, abs=1e-12)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(larger_instances(), st.sampled_from([((1, 1),), ((2, 3),), ((1, 2), (3, 10), (9, 9))]))
def test_box_bound_never_exceeds_the_optimum(inst, levels):
    """Every K, whether the box search ends, stops at once, or resumes with a smaller ub."""
    import time

    from pipelines.ers._boxes import BoxSearch
    from pipelines.ers._coords import make_coords

    X, weights = inst
    C = make_coords(X, 0.1, weights)
    for K, best in enumerate(_optimum_per_k(C), start=1):
        slack = 1e-9 * max(1.0, best)
        search = BoxSearch(C, K, levels=levels)
        early, _ = search.run(np.inf, deadline=time.perf_counter() - 1.0)  # root only
        assert early <= best + slack
        bound, _ = search.run(best * 1.5 + 1.0, deadline=time.perf_counter() + 0.02)
        assert early - slack <= bound <= best + slack
        bound, _ = search.run(best, deadline=time.perf_counter() + 0.02)
        assert bound <= best + slack
        if levels[-1] == (9, 9) and C.n <= 8:
            # a block per step at the last level: the search converges to the optimum
            search = BoxSearch(C, K, levels=levels)
            exact, closed = search.run(best * 1.01 + 1e-6, time.perf_counter() + 10.0)
            assert closed and exact == pytest.approx(best, rel=1e-9, abs=1e-12)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(larger_instances(), st.sampled_from([1.0, 1.5, 3.0]), st.sampled_from([0.0, 0.01, 1.0]))
def test_cell_solves_keep_the_bound_valid_and_find_real_sets(inst, ratio, within):
    """Cells solved on their trajectories (min cuts on block sums, then branch and bound):
    the bound never passes the optimum, and the sets they report are real and K strong."""
    import time

    from pipelines.ers import _boxes
    from pipelines.ers._coords import make_coords

    X, weights = inst
    C = make_coords(X, 0.1, weights)
    saved = _boxes.CUT_RATIO, _boxes.SOLVE_WITHIN
    _boxes.CUT_RATIO, _boxes.SOLVE_WITHIN = ratio, within
    try:
        for K, best in enumerate(_optimum_per_k(C), start=1):
            slack = 1e-9 * max(1.0, best)
            search = _boxes.BoxSearch(C, K)
            bound, _ = search.run(best * 1.2 + 1.0, time.perf_counter() + 2.0)
            assert bound <= best + slack
            if search.kept is not None:
                assert search.kept.sum() >= K
                assert C.size(search.kept) == pytest.approx(search.kept_size)
                assert search.kept_size >= best - slack
    finally:
        _boxes.CUT_RATIO, _boxes.SOLVE_WITHIN = saved


@settings(max_examples=30, deadline=None)
@given(larger_instances(), st.integers(1, 4), st.integers(0, 2**31 - 1))
def test_block_sums_never_exceed_the_tube(inst, per_comp, seed):
    """The projection the cells' min cuts run on: every set is no larger there."""
    from pipelines.ers._boxes import _block_coords
    from pipelines.ers._coords import make_coords

    X, weights = inst
    C = make_coords(X, 0.1, weights)
    B = _block_coords(C, per_comp)
    rng = np.random.default_rng(seed)
    for _ in range(5):
        kept = rng.random(C.n) < 0.5
        kept[rng.integers(C.n)] = True
        assert B.size(kept) <= C.size(kept) + 1e-9 * max(1.0, C.size(kept))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(larger_instances(), st.sampled_from([(1,), (1, 2), (2, 3, 5)]))
def test_block_dual_never_exceeds_the_optimum_and_gives_real_sets(inst, levels):
    """The dual on block sums (large instances' bound for K >= 0.45 N), every K, finished
    or stopped by its deadline at once: below the optimum, cut sets are masks of C."""
    import time

    from pipelines.ers import _budget
    from pipelines.ers._coords import make_coords
    from pipelines.ers.bounds import block_lagrangian

    X, weights = inst
    C = make_coords(X, 0.1, weights)
    hints: dict = {}  # multipliers carried from K to K - 1, as along a grid
    with _budget.active(_budget.Budget(30.0)):
        for K, best in reversed(list(enumerate(_optimum_per_k(C), start=1))):
            slack = 1e-9 * max(1.0, best)
            for deadline, incumbent, carried in ((time.perf_counter() + 5.0, None, None),
                                                 (time.perf_counter() + 5.0, best * 1.3, hints),
                                                 (time.perf_counter() - 1.0, best, hints)):
                bound, sets, lam = block_lagrangian(C, K, deadline, incumbent=incumbent,
                                                    levels=levels, hints=carried)
                assert lam is None or lam > 0
                assert bound <= best + slack
                for s in sets:
                    assert s.shape == (C.n,) and s.dtype == bool


@settings(max_examples=25, deadline=None)
@given(larger_instances(), st.lists(st.floats(0.0, 5.0), min_size=1, max_size=6))
def test_fresh_and_reused_cuts_agree(inst, lams):
    """The block dual cuts on fresh graphs, the branch and bound on reused search trees:
    both are exact min cuts, so every multiplier gives the same value whichever way it was
    cut (at a breakpoint the two may return different minimisers: hypothesis found lam = 0
    with two equal trajectories)."""
    from pipelines.ers import _budget
    from pipelines.ers._coords import make_coords
    from pipelines.ers._lagrange import CutEngine

    X, weights = inst
    C = make_coords(X, 0.1, weights)
    if C.d == 0:
        return
    none = np.zeros(C.n, bool)
    with _budget.active(_budget.Budget(30.0)):
        for K in range(1, C.n):
            fresh, reused = CutEngine(C, K, reuse=False), CutEngine(C, K)
            for lam in lams:
                (v1, s1), (v2, s2) = fresh.cut(lam, none, none), reused.cut(lam, none, none)
                assert v1 == pytest.approx(v2, rel=1e-9, abs=1e-9)
                assert s1.shape == s2.shape == (C.n,)


def test_large_instances_get_the_block_dual(monkeypatch):
    """Where the graph on every coordinate is too large for min cuts (here 2,500 windows at
    alpha 0.7: 900k elements; the solver does this from BLOCK_DUAL_MIN_N windows, lowered
    here to keep the test small), the dual on block sums bounds far above the separable
    bound. A work limit, not seconds: the same steps on any load."""
    from pipelines.ers import solve
    from pipelines.ers._coords import make_coords
    from pipelines.ers.bounds import separable_bound

    monkeypatch.setattr(solve, "BLOCK_DUAL_MIN_N", 0)
    X = lane_keeping(2500, 50, seed=4)
    K = n_keep(0.7, 2500)
    sep = separable_bound(make_coords(X, 0.1, (1.0, 1.0)), K)
    t = fit_tube(X, 0.7, work_limit=300.0, time_limit=120.0)
    _check_tube(X, t, K, 0.1, (1.0, 1.0))
    assert t.status == "work_limit"
    assert t.bound >= sep * 1.1


@settings(max_examples=25, deadline=None)
@given(larger_instances(), st.floats(0.0, 1.5))
def test_branch_and_bound_cutoff_caps_a_valid_bound(inst, share):
    """With a cutoff (a size known elsewhere) the bound is at most min(optimum, cutoff)."""
    from pipelines.ers._bnb import branch_and_bound
    from pipelines.ers._coords import make_coords
    from pipelines.ers.heuristics import peel

    X, weights = inst
    C = make_coords(X, 0.1, weights)
    for K, best in enumerate(_optimum_per_k(C), start=1):
        if K >= C.n or C.d == 0:
            continue
        cutoff = share * best
        _, bound, _, outcome = branch_and_bound(
            C, K, peel(C, K), time_limit=2.0, mip_gap=1e-9, give_up_weak=False, cutoff=cutoff)
        slack = 1e-9 * max(1.0, best)
        assert bound <= min(best, cutoff) + slack
        if outcome == "optimal" and cutoff > best + slack:
            assert bound == pytest.approx(best, rel=1e-6, abs=1e-9)


def test_branch_and_bound_builds_no_graph_above_its_cap():
    """The solve hands the branch and bound of a large kept fraction a larger cap
    (BNB_MAX_ELEMENTS) than the box search's cells: below its graph's size it builds nothing and
    returns the incumbent and floor at once; at that size it solves."""
    from pipelines.ers._bnb import branch_and_bound
    from pipelines.ers._coords import make_coords
    from pipelines.ers._lagrange import BNB_MAX_ELEMENTS, MAX_ELEMENTS, graph_elements
    from pipelines.ers.heuristics import peel

    assert BNB_MAX_ELEMENTS > MAX_ELEMENTS
    C = make_coords(lane_keeping(120, 10, seed=2), 0.1, (1.0, 1.0))
    K = n_keep(0.9, C.n)
    start = peel(C, K)
    elements = graph_elements(C.n, K, C.d)
    kept, bound, nodes, outcome = branch_and_bound(
        C, K, start, time_limit=10.0, mip_gap=1e-9, floor=1.0, max_elements=elements - 1)
    assert (nodes, outcome, bound) == (0, "time_limit", 1.0)
    assert np.array_equal(kept, start)
    kept, bound, nodes, outcome = branch_and_bound(
        C, K, start, time_limit=10.0, mip_gap=1e-9, floor=1.0, max_elements=elements)
    assert outcome == "optimal" and nodes >= 1
    assert bound == pytest.approx(C.size(kept), rel=1e-6) and C.size(kept) <= C.size(start)


def test_progress_never_reports_a_set_smaller_than_one_found(monkeypatch):
    """Where the branch and bound runs on block sums (its graph on the coordinates over the
    cap), its sets' sizes on those sums undercount: progress reports its bound, never them."""
    from pipelines.ers import solve

    monkeypatch.setattr(solve, "BNB_MAX_ELEMENTS", 20_000)  # 400 x 50 steps at 0.9: 24,400
    X = lane_keeping(400, 50, seed=4)
    said = []
    tube = fit_grid(X, [0.9], work_limit=300.0, time_limit=60.0, on_bound=said.append,
                    progress_seconds=0.0)[0]
    assert said and np.isfinite(said[-1]["bound"])
    assert min(info["incumbent"] for info in said) >= tube.objective - 1e-9
    assert max(info["bound"] for info in said) <= tube.objective + 1e-9


@settings(max_examples=25, deadline=None)
@given(larger_instances())
def test_neighbourhood_search_keeps_k_and_never_gets_worse(inst):
    import time

    from pipelines.ers._bnb import neighbourhood_search
    from pipelines.ers._coords import make_coords
    from pipelines.ers.heuristics import peel

    X, weights = inst
    C = make_coords(X, 0.1, weights)
    for K, best in enumerate(_optimum_per_k(C), start=1):
        start = peel(C, K)
        found = neighbourhood_search(C, K, start, deadline=time.perf_counter() + 2.0)
        assert found.sum() == K
        assert best - 1e-9 * max(1.0, best) <= C.size(found) <= C.size(start) + 1e-12


@settings(max_examples=40, deadline=None)
@given(larger_instances(), st.integers(0, 2**31 - 1), st.booleans())
def test_swap_search_ends_where_no_exchange_pays(inst, seed, restricted):
    """Also where `allowed` bars some trajectories from entering (the nested sweep): none
    of them enters, though one kept at the start may stay."""
    from pipelines.ers._coords import make_coords
    from pipelines.ers.heuristics import swap_search

    X, weights = inst
    C = make_coords(X, 0.1, weights)
    rng = np.random.default_rng(seed)
    for K in range(1, C.n):
        start = np.zeros(C.n, dtype=bool)
        start[rng.choice(C.n, K, replace=False)] = True
        allowed = rng.random(C.n) < 0.6 if restricted else np.ones(C.n, bool)
        found = swap_search(C, start, allowed=allowed if restricted else None)
        assert found.sum() == K and not (found & ~allowed & ~start).any()
        size = C.size(found)
        assert size <= C.size(start) + 1e-12
        for i, j in itertools.product(np.flatnonzero(found), np.flatnonzero(~found & allowed)):
            swapped = found.copy()
            swapped[[i, j]] = [False, True]
            assert C.size(swapped) >= size - 1e-9 * max(1.0, size)


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(inst=larger_instances(), by_owners=st.booleans())
def test_peel_drops_a_trajectory_of_largest_gain_at_every_step(inst, by_owners, monkeypatch):
    """Its pointers and edge gains are kept up to date step by step; recomputed from the tube
    itself, every drop must shrink it as much as any other would. Both ways of summing the
    gains (over all N, and over the edge owners only) are checked."""
    from pipelines.ers import heuristics
    from pipelines.ers._coords import make_coords

    monkeypatch.setattr(heuristics, "UNIQUE_FROM", 0 if by_owners else 10**9)
    X, weights = inst
    C = make_coords(X, 0.1, weights)
    assume(C.d > 0)  # (no live coordinate: every set has size 0, and the peel drops at once)
    record = {m: None for m in range(1, C.n + 1)}
    heuristics.peel(C, 1, record=record)
    for m in range(C.n, 1, -1):
        before, after = record[m], record[m - 1]
        assert after.sum() == m - 1 and not (after & ~before).any()
        size = C.size(before)
        gains = [size - C.size(before & (np.arange(C.n) != j)) for j in np.flatnonzero(before)]
        assert size - C.size(after) >= max(gains) - 1e-9 * max(1.0, size)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 30), st.integers(1, 8), st.integers(0, 2**31 - 1), st.booleans())
def test_widening_is_the_two_sided_excess_bit_for_bit(n, d, seed, ties):
    from pipelines.ers.heuristics import widening

    rng = np.random.default_rng(seed)
    V = rng.normal(size=(n, d))
    V = np.round(V) if ties else V
    lo = rng.normal(size=d)
    hi = lo + np.abs(rng.normal(size=d)) * rng.integers(0, 2, d)  # some boxes of width 0
    want = np.maximum(V - hi, 0.0) + np.maximum(lo - V, 0.0)
    assert np.array_equal(widening(V, hi, lo), want)
    out, spare = np.empty_like(V), np.empty_like(V)
    assert np.array_equal(widening(V, hi, lo, out, spare), want)


def test_box_bound_closes_a_small_alpha_the_lagrangian_cannot():
    """HiGHS needed minutes to prove this one (docs/solver.md); the box proves it at once."""
    X = lane_keeping(120, 20, seed=1)
    t = fit_tube(X, 0.2, time_limit=20.0)
    assert t.status == "optimal"
    assert t.objective == pytest.approx(2.204858, rel=1e-5)


@pytest.mark.parametrize("alpha", [0.9, 0.5, 0.2])
def test_time_limit_holds_on_thousands_of_trajectories(alpha):
    """No step of a solve may run on past the limit: min cuts that would overrun never start."""
    import time

    X = lane_keeping(2500, 50, seed=4)
    limit = 1.0
    t0 = time.perf_counter()
    t = fit_tube(X, alpha, time_limit=limit)
    elapsed = time.perf_counter() - t0
    _check_tube(X, t, n_keep(alpha, 2500), 0.1, (1.0, 1.0))
    assert elapsed <= limit + 0.5
    assert t.status in ("optimal", "time_limit", "heuristic")


@st.composite
def grid_instances(draw):
    n = draw(st.integers(5, 11))
    steps = draw(st.integers(2, 6))
    seed = draw(st.integers(0, 2**31 - 1))
    kind = draw(st.sampled_from(["lane", "heavy", "random"]))
    if kind == "lane":
        X = lane_keeping(n, steps, seed=seed, outliers=0.2)
    elif kind == "heavy":
        X = heavy_tailed(n, steps, seed=seed)
    else:
        rng = np.random.default_rng(seed)
        X = np.zeros((n, steps + 1, 2))
        X[:, 1:, :] = rng.normal(size=(n, steps, 2))
    work = draw(st.sampled_from([1e-6, 1e-3, 0.05, None]))
    return X, work


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(grid_instances(), st.sampled_from(["exact", "nested", "greedy"]))
def test_grid_sizes_are_monotone_and_bounds_valid_under_any_budget(inst, method):
    """A smaller alpha never gets a larger set, whatever stops the search, and every bound
    (carried up from smaller alphas) stays below the brute-force optimum."""
    X, work = inst
    n = X.shape[0]
    alphas = [1.0, 0.9, 0.7, 0.5, 0.35, 0.2]
    tubes = fit_grid(X, alphas, method=method, work_limit=work, time_limit=5.0)
    for a, t in zip(alphas, tubes):
        K = n_keep(a, n)
        _check_tube(X, t, K, 0.1, (1.0, 1.0))
        best = brute_force(X, K, 0.1, (1.0, 1.0))
        assert t.bound <= best + TOL * max(1.0, best)
        assert t.objective >= best - TOL * max(1.0, best)
    for bigger, smaller in zip(tubes, tubes[1:]):
        assert smaller.objective <= bigger.objective + 1e-12 * max(1.0, bigger.objective)
        assert smaller.bound <= bigger.bound + 1e-12 * max(1.0, bigger.bound)
        if method == "nested":
            assert not (smaller.kept & ~bigger.kept).any()


def test_a_work_limit_repeats_the_same_sets():
    """The work budget counts steps, not seconds: the same limit takes the same steps under
    any load, so two runs agree to the last bit, and say that the work limit stopped them."""
    X = lane_keeping(400, 30, seed=5)
    alphas = [0.9, 0.5, 0.2]
    runs = [fit_grid(X, alphas, work_limit=150.0, time_limit=60.0) for _ in range(2)]
    statuses = {t.status for t in runs[0]}
    assert "work_limit" in statuses
    for a, b in zip(*runs):
        assert np.array_equal(a.kept, b.kept)
        assert (a.objective, a.bound, a.status, a.nodes) == (b.objective, b.bound, b.status,
                                                             b.nodes)


def test_under_a_work_limit_the_units_not_the_clock_name_the_status():
    """Far from the wall-clock cap every status is optimal or work_limit: here the alpha 0.9
    solve spent 29.7 of its 30 units, its next step did not fit, and its gap was 2.7e-12,
    so it is optimal (it said time_limit, the status of a load-shaped set, until session 13)."""
    X = heavy_tailed(500, 10, seed=5)
    tubes = fit_grid(X, [1.0, 0.9, 0.8, 0.6, 0.4, 0.2], work_limit=30.0, time_limit=60.0)
    assert {t.status for t in tubes} <= {"optimal", "work_limit"}
    assert all(t.status == "optimal" for t in tubes if t.gap <= 1e-6)
    assert any(t.status == "work_limit" for t in tubes)


def test_the_time_limit_caps_a_work_limit():
    X = lane_keeping(2500, 50, seed=4)
    t = fit_tube(X, 0.3, work_limit=1e9, time_limit=1.0)
    assert t.status == "time_limit"
    assert t.seconds <= 1.5


def test_a_step_the_cap_refuses_is_skipped_and_the_work_budget_goes_on():
    """Under a work limit, a step foreseen to end past the wall-clock cap is refused, but the
    solve keeps its work clock (and its other steps) and is marked as shaped by the load."""
    from pipelines.ers._budget import Budget

    b = Budget(60.0, work_limit=100.0)
    assert b.fits(50.0, seconds=1.0, work=10.0) and not b.capped
    assert not b.fits(50.0, seconds=120.0, work=10.0)  # would pass the 60 s cap
    assert b.capped and b.stopped_by is None
    b.charge(20.0)
    assert b.now() == 20.0  # still the work clock: later steps run
    assert b.fits(50.0, seconds=1.0, work=10.0)


def test_a_stop_request_ends_a_solve_at_its_next_check():
    import threading

    from pipelines.ers._budget import clear_stop, request_stop

    X = lane_keeping(2500, 50, seed=4)
    timer = threading.Timer(0.5, request_stop)
    timer.start()
    try:
        t = fit_tube(X, 0.3, time_limit=30.0)
    finally:
        timer.cancel()
        clear_stop()
    assert t.seconds <= 2.5
    assert t.status == "time_limit"
    _check_tube(X, t, n_keep(0.3, 2500), 0.1, (1.0, 1.0))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(larger_instances(), st.sampled_from([(1,), (2, 1), (3, 2, 1)]),
       st.sampled_from([1e-3, 0.05, None]))
def test_branch_and_bound_on_block_sums_keeps_bounds_valid_and_sets_real(inst, blocks, work):
    """Where the coordinates' graph is too large (forced here for every K >= 0.6 N) the
    branch and bound runs on block sums: its bound still never passes the optimum, and the
    sets reported are measured on the coordinates."""
    from pipelines.ers import solve

    X, weights = inst
    saved = solve.MAX_ELEMENTS, solve.BNB_BLOCKS
    solve.MAX_ELEMENTS, solve.BNB_BLOCKS = 0, blocks
    try:
        n = X.shape[0]
        alphas = [a for a in (1.0, 0.9, 0.8, 0.7, 0.6) if n_keep(a, n) >= 0.6 * n]
        tubes = fit_grid(X, alphas, weights=weights, work_limit=work, time_limit=5.0)
    finally:
        solve.MAX_ELEMENTS, solve.BNB_BLOCKS = saved
    for a, t in zip(alphas, tubes):
        K = n_keep(a, n)
        _check_tube(X, t, K, 0.1, weights)
        best = brute_force(X, K, 0.1, weights)
        assert t.bound <= best + TOL * max(1.0, best)
        assert t.objective >= best - TOL * max(1.0, best)


def test_the_root_started_near_its_multiplier_spends_fewer_units_for_the_same_bound():
    """The branch and bound's root dual starts at `root_lam` (the block dual's multiplier in a
    solve) by small steps: it reaches the bound the dual reaches from the average saving, in
    fewer cuts (a work unit is charged per cut)."""
    from pipelines.ers import _budget
    from pipelines.ers._bnb import branch_and_bound
    from pipelines.ers._coords import make_coords
    from pipelines.ers._lagrange import CutEngine, dual
    from pipelines.ers.heuristics import peel

    C = make_coords(lane_keeping(600, 20, seed=3), 0.1, (1.0, 1.0))
    K = n_keep(0.7, C.n)
    none = np.zeros(C.n, bool)
    exact, lam, _, _ = dual(CutEngine(C, K), none, none)
    start = peel(C, K)
    spent, bounds = [], []
    for hint in (None, lam):
        with _budget.active(_budget.Budget(60.0)):
            _, bound, nodes, _ = branch_and_bound(C, K, start, time_limit=60.0, mip_gap=1e-9,
                                                  max_nodes=1, root_lam=hint)
            spent.append(_budget.current().work)
        assert nodes == 1
        bounds.append(bound)
    assert min(bounds) >= exact - 1e-9 * exact
    assert spent[1] < spent[0]


def test_block_dual_levels_foreseen_per_element_reach_finer_projections_in_the_same_units():
    """`level_units` foresees a level's units from the last one's per graph element (cut units
    are linear in the graph), not as its seconds (power 1.5, twice over): under the same work
    budget the dual goes on to finer levels, and its bound is never lower."""
    from pipelines.ers import _budget
    from pipelines.ers._coords import make_coords
    from pipelines.ers.bounds import block_lagrangian

    C = make_coords(lane_keeping(800, 20, seed=5), 0.1, (1.0, 1.0))
    K = n_keep(0.5, C.n)
    higher = 0
    for units in (40, 80, 160, 320):
        found = []
        for level_units in (None, 1.0):
            with _budget.active(_budget.Budget(60.0, work_limit=units)):
                bound, _, _ = block_lagrangian(C, K, float(units), levels=(1, 2, 3, 5),
                                               level_units=level_units)
            found.append(bound)
        assert found[1] >= found[0]
        higher += found[1] > found[0]
    assert higher >= 1


def test_block_dual_levels_after_the_first_start_at_the_last_levels_multiplier():
    """A grid's hints start the first level only: later levels start where the last one
    ended, at this K, whatever multiplier the grid carried for them (a far one costs cuts)."""
    from pipelines.ers import _budget
    from pipelines.ers._coords import make_coords
    from pipelines.ers.bounds import block_lagrangian

    C = make_coords(lane_keeping(800, 20, seed=6), 0.1, (1.0, 1.0))
    K = n_keep(0.6, C.n)
    # 100 units: 12 cuts of the 3-block graph exceed the first level's share (0.4 of the
    # units), so the search starts on one block per component and then goes to three
    found = []
    for carried in ({}, {3: 1e-6}, {3: 1e3}):
        with _budget.active(_budget.Budget(60.0, work_limit=100.0)):
            bound, _, lam = block_lagrangian(C, K, 100.0, levels=(1, 3), hints=carried,
                                             level_units=1.0)
            found.append((bound, lam, _budget.current().work))
    assert set(carried) == {1, 3}  # both levels ran and recorded their multipliers
    assert found[0] == found[1] == found[2]
