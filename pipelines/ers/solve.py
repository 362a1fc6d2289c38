"""`fit_tube` and `fit_grid`: one entry point per question, every answer with its certificate.

Every method returns a `Tube` whose bound is a proven lower bound on the unrestricted optimum
at its alpha, so `gap` is honest whichever method produced the set. Grids are solved in order
of decreasing alpha: a peel from the full set yields incumbents for every alpha at once, and
each optimum seeds the next, smaller one.
"""

from __future__ import annotations

import time

import numpy as np

from pipelines.errors import UsageError
from pipelines.ers import _budget, _lagrange
from pipelines.ers._bnb import branch_and_bound, neighbourhood_search
from pipelines.ers._boxes import BoxSearch
from pipelines.ers._coords import SORT_COST, SORT_SECONDS, Coords, make_coords
from pipelines.ers._lagrange import BNB_MAX_ELEMENTS, MAX_ELEMENTS, graph_elements
from pipelines.ers.bounds import block_lagrangian, lagrangian_bound, separable_bound
from pipelines.ers.exact import solve_rank_milp
from pipelines.ers.heuristics import grow, multi_start, peel, swap_search
from pipelines.ers.problem import Tube, check_trajectories, n_keep, relative_gap, tube_of, tube_size

METHODS = ("exact", "greedy", "nested", "paper-milp", "leave-k-out")
WARM_UP_SHARE = 0.25  # of the time limit, at most, for multi-start incumbents before the search
MULTI_START_BELOW = 0.6  # below this kept fraction peeling alone gives poor incumbents
BNB_FROM = 0.6  # kept fractions from which the branch and bound runs (below: the box search)
# Blocks of steps per component, finest first, for the branch and bound where the graph on
# the coordinates is too large (K >= BNB_FROM N on thousands of trajectories): the finest
# whose graph fits. On the default dataset's 4,227 stride-2 lane-keeping windows the box
# search's bound was flat at the block dual's at alpha 0.7 / 0.6 (1.78 / 0.95%) and rose at
# 0.8 only through its cells' solves on 25 block sums
BNB_BLOCKS = (40, 25, 20, 15, 10, 5)
PROBE_SHARE = 0.25
PREV_FIRST_FROM = 4000  # from this many trajectories a grid's warm-up peels the last set first
LNS_BELOW = 0.5  # kept fractions up to this get a neighbourhood search after the warm-up
LNS_SHARE = 0.25  # of the time limit, at most, for it
BLOCK_DUAL_FROM = 0.45  # kept fractions from which large instances get the block-sum dual
# ... from this many trajectories: below, the box search did better in short solves (2,500
# windows, alpha 0.7, 3 s: 8.1% against 7-11%, one cut of 1.2 s on a 92k-element graph);
# above, its cut sets are the better incumbents (under 4000 work units: 3,623 windows at
# alpha 0.5 0.30% against 1.93%, 0.9-0.6 alike; 4,227 at alpha 0.8 / 0.7 / 0.6 0.10 / 1.8 /
# 0.95% against 0.34 / 3.0 / 2.3%; was 8,000, docs/solver.md)
BLOCK_DUAL_MIN_N = 3500
# Below BNB_FROM its bound is the one the box search starts from, so its next level starts
# when the last level's units, per element, fit: cut units are linear in the graph, and the
# foresight for seconds (twice over, to the power 1.5) left the traffic bed's 35,848
# lane-keeping windows at alpha 0.5 on one block per component (gap 24% under 4000 units,
# 14% with this). Above it the branch and bound's units pay more (alpha 0.7: 4.3% against
# 7.2% where every level gets this)
LEVEL_UNITS = 1.0
SETS_SHARE = 0.1  # of the time limit, at most, to turn its cut sets into kept sets
NESTED_BOUND_SHARE = 0.25  # of the time limit, for the unrestricted bound of a nested set


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise UsageError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")


def _baseline(method: str):
    try:
        from pipelines.ers import baselines
        fn = getattr(baselines, "paper_milp" if method == "paper-milp" else "leave_k_out")
    except (ImportError, AttributeError):
        raise UsageError(f"method {method!r} is not available in this build") from None
    return fn


LIMIT_STATUSES = ("time_limit", "work_limit")  # the search stopped at its budget


def _tube(X, dt, weights, kept, bound, status, seconds, nodes, method, mip_gap) -> Tube:
    lower, upper = tube_of(X, kept)
    objective = tube_size(lower, upper, dt, weights)
    bound = float(min(max(bound, 0.0), objective))
    gap = relative_gap(objective, bound)
    if gap <= mip_gap:  # whichever step closed it, and whatever stopped the search after
        status = "optimal"
    return Tube(lower, upper, kept.copy(), objective, bound, gap, status, seconds, nodes, method)


def _check_weights(weights) -> tuple[float, float]:
    w = tuple(float(v) for v in weights)
    if len(w) != 2 or any(not np.isfinite(v) or v < 0 for v in w):
        raise UsageError(f"weights must be two finite non-negative numbers, got {weights}")
    return w


def _solve_one(C: Coords, K: int, starts: list, *, method: str, time_limit: float,
               mip_gap: float, seed: int, allowed: np.ndarray | None = None,
               engine: str = "bnb", budget: _budget.Budget | None = None,
               hints: dict | None = None) -> tuple[np.ndarray, float, str, int]:
    """(kept, bound, status, nodes) on prepared coordinates; `starts` are masks to peel from.

    `budget` (default: `time_limit` seconds from now) is what the solve may spend; every share
    below is one of its limit, in its units (seconds, or work units). `hints` carries the
    block dual's multipliers from one alpha of a grid to the next (`block_lagrangian`).
    """
    if budget is None:
        budget = _budget.Budget(time_limit)
    with _budget.active(budget):
        kept, bound, status, nodes = _solve_budgeted(C, K, starts, method=method,
                                                     mip_gap=mip_gap, seed=seed,
                                                     allowed=allowed, engine=engine,
                                                     hints=hints)
    if status == "time_limit" and budget.by_work and budget.stopped_by in (None, "work_limit"):
        # the units ran out, or a step did not fit those left (the seeded lane changes of
        # the default dataset, alpha 0.9: 795 of 800 units, then the next cut's did not fit):
        # either way the units decided, not the clock
        status = "work_limit"
    if budget.capped and status in ("work_limit", "heuristic"):
        status = "time_limit"  # the cap skipped a step: the load shaped this set
    return kept, bound, status, nodes


def _solve_budgeted(C: Coords, K: int, starts: list, *, method: str, mip_gap: float, seed: int,
                    allowed: np.ndarray | None, engine: str, hints: dict | None = None
                    ) -> tuple[np.ndarray, float, str, int]:
    budget = _budget.current()
    time_limit = budget.limit
    t0 = budget.start()
    now = budget.now
    n = C.n
    forbidden = None if allowed is None else ~allowed
    pool = np.ones(n, bool) if allowed is None else allowed
    if C.d == 0:
        kept = np.zeros(n, dtype=bool)
        kept[np.flatnonzero(pool)[:K]] = True
        return kept, 0.0, "optimal", 0
    if K >= n:
        return np.ones(n, dtype=bool), C.size(np.ones(n, dtype=bool)), "optimal", 0
    if C.d == 1:
        # one live coordinate: the narrowest window of K sorted values is the optimum
        idx = np.flatnonzero(pool)
        vals = C.V[idx, 0]
        o = np.argsort(vals, kind="stable")
        a = int(np.argmin(vals[o][K - 1:] - vals[o][: len(idx) - K + 1]))
        kept = np.zeros(n, dtype=bool)
        kept[idx[o[a:a + K]]] = True
        bound = separable_bound(C, K)
        status = "optimal" if relative_gap(C.size(kept), bound) <= mip_gap else "heuristic"
        return kept, bound, status, 0
    if K == n - 1 and allowed is None:
        # one rejection: the removal gains of the edge trajectories are exact, so the best
        # single removal is the optimum (the first peeling step computes exactly that)
        kept = peel(C, K)
        return kept, C.size(kept), "optimal", 0
    deadline = t0 + time_limit
    warm = t0 + WARM_UP_SHARE * time_limit
    kept, obj = None, np.inf
    ceiling = starts[0] if starts and starts[0] is not None and starts[0].sum() >= K else None
    within = None  # the set peeled from `ceiling`, the previous alpha's set: never larger
    # on many trajectories peeling everything costs seconds: the previous alpha's set first
    order = [*starts, pool] if ceiling is not None and n >= PREV_FIRST_FROM else [pool, *starts]
    # too many trajectories for min cuts on every coordinate (the branch and bound's graph):
    # the same dual on block sums of steps, whose graph is a few times smaller
    block_dual = method != "greedy" and engine == "bnb" and allowed is None \
        and K >= BLOCK_DUAL_FROM * n and n >= BLOCK_DUAL_MIN_N \
        and graph_elements(n, K, C.d) > MAX_ELEMENTS
    for start in order:
        if start is None or start.sum() < K or (start & ~pool).any():
            continue
        if kept is not None and start is not ceiling and (
                now() > warm or (block_dual and start is pool)):
            break  # (where the block dual runs, its cut sets are better than a full peel)
        cand = swap_search(C, peel(C, K, start, deadline=warm), allowed=allowed, deadline=warm)
        val = C.size(cand)
        if start is ceiling:
            within = cand
        if val < obj - 1e-12:
            kept, obj = cand, val
        budget.report(incumbent=obj)
    if method != "greedy" and K <= MULTI_START_BELOW * n and not block_dual:
        # (where the block dual runs, its cut sets are the better starts)
        kept = multi_start(C, K, starts=8, allowed=allowed, incumbent=kept, deadline=warm)
        obj = C.size(kept)
    if method != "greedy" and allowed is None and K <= LNS_BELOW * n:
        # where the box search runs: its cells' bounds close against a good set only
        budget.report(incumbent=C.size(kept))
        stop = now() + LNS_SHARE * time_limit
        kept = neighbourhood_search(C, K, kept, deadline=min(stop, deadline),
                                    seconds=0.1 * time_limit)
        obj = C.size(kept)
    bound = separable_bound(C, K)
    budget.report(bound=bound, incumbent=obj)
    if relative_gap(obj, bound) <= mip_gap:
        return kept, bound, "optimal", 0
    if method == "greedy":
        return kept, bound, "heuristic", 0
    root_lam = None  # the block dual's multiplier, where the branch and bound's root starts
    if block_dual:
        # at N=20,000, alpha 0.5-0.9, its bound beat the box search's 2-6 times over
        b, sets, root_lam = block_lagrangian(
            C, K, deadline, incumbent=obj, hints=hints,
            level_units=None if K >= BNB_FROM * n else LEVEL_UNITS)
        bound = max(bound, b)
        # the cut sets hold about K trajectories: peeled or grown to K and polished, within
        # a share of the limit (on 100k trajectories a swap search takes what it is given)
        stop = min(deadline, now() + SETS_SHARE * time_limit)
        for s in sets:
            if not s.any():
                continue
            cand = peel(C, K, s, deadline=stop) if s.sum() >= K else \
                grow(C, K, s, deadline=stop)
            cand = swap_search(C, cand, deadline=stop)
            val = C.size(cand)
            if val < obj - 1e-12:
                kept, obj = cand, val
        budget.report(bound=bound, incumbent=obj)
        if relative_gap(obj, bound) <= mip_gap:
            return kept, bound, "optimal", 0
    box = None
    nodes = 0
    left = deadline - now()
    kept_m, outcome = kept, "time_limit"
    if left > 0 and engine == "highs":
        left = min(left, budget.wall_end - time.perf_counter())  # HiGHS counts seconds
        kept_m, bound_m, nodes, finished = solve_rank_milp(
            C, K, kept, time_limit=left, mip_gap=mip_gap, seed=seed, forbidden=forbidden)
        outcome = "optimal" if finished else "time_limit"
        if allowed is None:
            bound = max(bound, bound_m)
    elif left > 0 and (allowed is not None or K >= BNB_FROM * n):
        # below BNB_FROM the Lagrangian is weak (docs/solver.md) and the box search, which
        # solves its small cells with this search, gets all the time: at alpha 0.5 on
        # lane_keeping(1000, 50) this search alone ended at 1.7% in 10 s, half and half at
        # 0.67%, the box alone at 0.07%. `nested` has no box search (its sets are restricted)
        on, stop = C, deadline
        limit = MAX_ELEMENTS if allowed is not None else BNB_MAX_ELEMENTS
        if allowed is None and graph_elements(n, K, C.d) > limit:
            on = _bnb_blocks(C, K, deadline, limit)  # too large for the coordinates: block sums
            if on is not C and not budget.by_work:
                # its cuts are foreseen from the last ones, and on graphs this large one ran
                # a 5 s solve 0.96 s past its limit (bundled sample, alpha 0.6, load 5)
                stop -= 2.0 * _lagrange.first_cut_seconds(graph_elements(on.n, K, on.d))
        kept_m, bound_m, nodes, outcome = branch_and_bound(
            on, K, kept, time_limit=stop - now(), mip_gap=mip_gap, forbidden=forbidden,
            floor=bound if allowed is None else separable_bound(C, K, allowed),
            cutoff=obj if on is not C else np.inf, give_up_weak=on is C, reports=True,
            max_elements=limit, report_sets=on is C, root_lam=root_lam)
        if allowed is None:
            bound = max(bound, bound_m)
        if on is not C:
            # solved (or bounded) on block sums: its sets are measured on the coordinates,
            # and one is optimal only when the bound reaches it
            if C.size(kept_m) > obj:
                kept_m = kept
            closed = relative_gap(C.size(kept_m), bound) <= mip_gap
            outcome = "optimal" if closed else "time_limit"
    status = {"optimal": "optimal", "time_limit": "time_limit"}.get(outcome, "heuristic")
    obj = C.size(kept_m)
    if allowed is None and status != "optimal" and relative_gap(obj, bound) > mip_gap \
            and now() < deadline:
        # below BNB_FROM, or the search gave up or could not start a min cut in time:
        # bound the box with what remains (a box search can be interrupted)
        box = BoxSearch(C, K)
        found = [kept_m, obj]

        spent = [0.0, now()]  # clock units in probes, start of the box search

        def probe(idx, final):
            # probes may take PROBE_SHARE of the box search's time: on thousands of
            # trajectories one peel and swap costs seconds, and the bound needs the cells;
            # a fixed tube is always peeled (its set closes the gap)
            at = now()
            little = _budget.span(0.05)
            if not final and spent[0] > PROBE_SHARE * (at - spent[1]) + little:
                return found[1]
            stop = min(deadline, at + max(PROBE_SHARE * (deadline - at), little))
            inside = np.zeros(n, dtype=bool)
            inside[idx] = True
            cand = swap_search(C, peel(C, K, inside, deadline=stop), deadline=stop)
            val = C.size(cand)
            if val < found[1] - 1e-12:
                found[:] = [cand, val]
            spent[0] += now() - at
            return found[1]

        b, closed = box.run(obj, deadline, probe=probe)
        if box.kept is not None and box.kept_size < found[1] - 1e-12:
            found[:] = [box.kept, box.kept_size]  # a set from the cells' own solves
        kept_m, obj = found
        bound = max(bound, b)
        status = "heuristic" if closed else "time_limit"
    if box is not None:
        nodes += box.cells
    if within is not None and C.size(kept_m) > C.size(within):
        kept_m = within  # (every step above only improves its incumbent: a safeguard)
    return kept_m, bound, status, nodes


def _bnb_blocks(C: Coords, K: int, deadline: float, limit: int) -> Coords:
    """The finest block sums (BNB_BLOCKS per component) whose graph the engine builds, for
    the branch and bound where the coordinates' graph is too large; C itself when none fits
    or sorting them would overrun (the search then returns at once). A block sum's range
    never exceeds its coordinates' ranges, so a bound on them holds for C."""
    from pipelines.ers._boxes import _block_coords

    fits = [p for p in BNB_BLOCKS if 2 * p < C.d
            and graph_elements(C.n, K, 2 * p) <= limit]
    if not fits or not _budget.current().fits(
            deadline, SORT_SECONDS * C.n * (C.d + 2 * fits[0]),
            SORT_COST * C.n * 2 * fits[0] / _budget.ELEMENTS_PER_UNIT):
        return C
    _budget.charge_elements(2 * C.n * C.d)
    return _block_coords(C, fits[0])


def _unrestricted_bound(C: Coords, K: int, objective: float, mip_gap: float,
                        deadline: float, seconds: float) -> float:
    """A bound for the unrestricted problem at K, to tell how far a nested set may be from
    the optimum: the best exact has (Lagrangian for K >= N/2, then the box search) within
    `seconds` and the solve's deadline. With the separable and Lagrangian bounds alone the
    gaps of nested sets at small alpha read 64-78% where the sets were within 1-4%."""
    stop = min(deadline, _budget.now() + max(seconds, 0.0))
    bound = separable_bound(C, K)
    if K >= C.n / 2 and relative_gap(objective, bound) > mip_gap:
        bound = max(bound, lagrangian_bound(C, K, deadline=stop))
    if relative_gap(objective, bound) > mip_gap and _budget.now() < stop:
        b, _ = BoxSearch(C, K).run(objective, stop)
        bound = max(bound, b)
    return bound


def fit_tube(X, alpha: float, *, dt: float = 0.1, weights=(1.0, 1.0), method: str = "exact",
             time_limit: float = 60.0, mip_gap: float = 1e-6, warm_start=None,
             seed: int = 0, work_limit: float | None = None) -> Tube:
    """The smallest tube holding at least ceil(alpha N) of the trajectories X (N, T+1, 2)."""
    _check_method(method)
    weights = _check_weights(weights)
    X = check_trajectories(X)
    if method in ("paper-milp", "leave-k-out"):
        fn = _baseline(method)
        if method == "paper-milp":
            return fn(X, alpha, dt=dt, weights=weights, time_limit=time_limit, mip_gap=mip_gap)
        return fn(X, alpha, dt=dt, weights=weights)
    return fit_grid(X, [alpha], dt=dt, weights=weights, method=method, time_limit=time_limit,
                    mip_gap=mip_gap, warm_start=warm_start, seed=seed, work_limit=work_limit)[0]


def _check_limits(time_limit: float, work_limit: float | None) -> None:
    if not time_limit > 0:
        raise UsageError(f"time limit must be positive, got {time_limit}")
    if work_limit is not None and not work_limit > 0:
        raise UsageError(f"work limit must be positive, got {work_limit}")


def fit_grid(X, alphas, *, dt: float = 0.1, weights=(1.0, 1.0), method: str = "exact",
             time_limit: float = 60.0, mip_gap: float = 1e-6, warm_start=None, seed: int = 0,
             progress=None, work_limit: float | None = None, on_bound=None,
             progress_seconds: float = _budget.PROGRESS_SECONDS) -> list[Tube]:
    """One tube per alpha (returned in the order given), solved from the largest alpha down.

    Each solve may spend `time_limit` seconds and, if given, `work_limit` work units
    (`_budget.py`: the same units, hence the same sets, on any machine and load; the time
    limit is then a cap). The first solve's time includes preparing the coordinates.

    Monotone by construction: each alpha's search starts from the larger alpha's set peeled
    down, and only improves on it, so a smaller alpha never gets a larger set; a bound at a
    smaller alpha bounds every larger one (the optimum grows with alpha), so bounds are
    carried upward. `nested` searches each alpha inside the previous one's kept set (the
    paper's sweep), so the sets are nested; its bound is still one for the unrestricted
    problem. `progress(done, total)` is called after each solve; `on_bound(info)` every few
    seconds inside a long one (`progress_seconds`; the same lines go to the `ers.solver`
    logger at INFO).
    """
    _check_method(method)
    weights = _check_weights(weights)
    _check_limits(time_limit, work_limit)
    started = time.perf_counter()
    X = check_trajectories(X)
    alphas = [float(a) for a in alphas]
    if not alphas:
        raise UsageError("no alpha given")
    n = X.shape[0]
    Ks = [n_keep(a, n) for a in alphas]
    if dt <= 0 or not np.isfinite(dt):
        raise UsageError(f"dt must be positive, got {dt}")
    out: list[Tube | None] = [None] * len(alphas)
    order = sorted(range(len(alphas)), key=lambda i: -alphas[i])
    if method in ("paper-milp", "leave-k-out"):
        for done, i in enumerate(order):
            out[i] = fit_tube(X, alphas[i], dt=dt, weights=weights, method=method,
                              time_limit=time_limit, mip_gap=mip_gap, seed=seed)
            if progress:
                progress(done + 1, len(order))
        return out  # type: ignore[return-value]
    first = _budget.Budget(time_limit, work_limit, f"alpha {alphas[order[0]]:g} (N={n})",
                           on_bound, started=started, every=progress_seconds)
    with _budget.active(first):
        C = make_coords(X, dt, weights)  # counted in the first solve's budget
        _budget.charge_elements(SORT_COST * C.n * C.d)
    start_mask = None
    if warm_start is not None:
        start_mask = np.asarray(warm_start, dtype=bool)
        if start_mask.shape != (n,):
            raise UsageError(f"warm_start must be a boolean mask of length {n}")
    prev: np.ndarray | None = None
    bounds: dict[int, float] = {}
    hints: dict = {}  # the block dual's multipliers, per level, from the last alpha
    for done, i in enumerate(order):
        budget = first if done == 0 else _budget.Budget(
            time_limit, work_limit, f"alpha {alphas[i]:g} (N={n})", on_bound,
            every=progress_seconds)
        K = Ks[i]
        nested = method == "nested" and prev is not None
        allowed = prev if nested else None
        starts = [prev] + ([start_mask] if start_mask is not None else [])
        kept, bound, status, nodes = _solve_one(
            C, K, starts, method="greedy" if method == "greedy" else "exact",
            time_limit=time_limit, mip_gap=mip_gap, seed=seed, allowed=allowed, budget=budget,
            hints=hints)
        if nested:
            # the restricted optimum proves nothing about the unrestricted problem
            with _budget.active(budget):
                bound = _unrestricted_bound(C, K, C.size(kept), mip_gap,
                                            budget.start() + budget.limit,
                                            NESTED_BOUND_SHARE * budget.limit)
            status = status if status in LIMIT_STATUSES else "heuristic"
        elif method == "greedy":
            status = "heuristic"
        seconds = time.perf_counter() - budget.t0
        out[i] = _tube(X, dt, weights, kept, bound, status, seconds, nodes, method, mip_gap)
        bounds[i] = bound
        prev = kept
        if progress:
            progress(done + 1, len(order))
    # a bound at a smaller alpha holds at every larger one: carry the largest upward
    carried = -np.inf
    for i in reversed(order):
        carried = max(carried, bounds[i])
        if carried > out[i].bound:
            t = out[i]
            out[i] = _tube(X, dt, weights, t.kept, carried, t.status, t.seconds, t.nodes,
                           method, mip_gap)
    return out  # type: ignore[return-value]
