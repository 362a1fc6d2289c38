"""Branch and bound on trajectories with Lagrangian (min cut) bounds.

Each node fixes some trajectories in or out; its bound is the Lagrangian dual of the rank
formulation under those fixings (equal to the LP bound, found by a handful of min cuts instead
of a simplex solve). The cut sets either side of the optimal multiplier are near-feasible
kept sets; peeling the larger one to K and swap search turn them into incumbents.
"""

from __future__ import annotations

import heapq
import itertools

import numpy as np

from pipelines.ers import _budget
from pipelines.ers._coords import Coords, subset
from pipelines.ers._lagrange import (CLOSE_STEP, FAR_STEP, MAX_ELEMENTS, CutEngine,
                                     DeadlineReached, dual, engine_fits, graph_elements)
from pipelines.ers.heuristics import peel, swap_search, widening

WEAK_MIN_N = 40  # below this many trajectories the search finishes even on weak bounds
WEAK_FRACTION = 0.25  # share of the time limit after which a search still at its floor stops
WEAK_SECONDS = 5.0  # ... but never before this many seconds (or the time limit)
WEAK_ROOT = 1.0  # a root bound below this share of the known bound stops the search at once
# (was 0.5: on the lane-change windows at alpha 0.3 the root was 13.8 against a separable 22.3,
# and the search spent its share for nothing; at 0.4, 35.7 against 30.3, it proves the optimum)


def _grow(C: Coords, kept: np.ndarray, K: int, allowed: np.ndarray,
          deadline: float | None = None) -> np.ndarray:
    """Add the cheapest trajectories one by one until K are kept (all at once past deadline)."""
    kept = kept.copy()
    while kept.sum() < K:
        sub = C.V[kept]
        hi, lo = sub.max(axis=0), sub.min(axis=0)
        cand = np.flatnonzero(allowed & ~kept)
        _budget.charge_elements(6 * len(cand) * C.d)
        add = widening(C.V[cand], hi, lo) @ C.c
        if deadline is not None and _budget.now() > deadline:
            kept[cand[np.argsort(add, kind="stable")[: K - int(kept.sum())]]] = True
            break
        kept[cand[int(np.argmin(add))]] = True
    return kept


def branch_and_bound(C: Coords, K: int, incumbent: np.ndarray, *, time_limit: float,
                     mip_gap: float, forbidden: np.ndarray | None = None, floor: float = -np.inf,
                     give_up_weak: bool = True, max_nodes: int = 1_000_000,
                     cutoff: float = np.inf, reports: bool | None = None,
                     max_elements: int = MAX_ELEMENTS, report_sets: bool = True,
                     root_lam: float | None = None):
    """(kept, bound, nodes, outcome): best-first search; `floor` is a bound known already.

    outcome is `optimal`, `time_limit`, or `weak_bound` when, a quarter of the time limit in
    (at least WEAK_SECONDS),
    the search's bound is still no better than `floor`, or at once when the root bound is
    below WEAK_ROOT * floor (N > WEAK_MIN_N): the Lagrangian is weak at small K and the rest of
    the time limit would be burnt for nothing.

    The bound returned is the smallest bound of any node left open or pruned only by the gap
    tolerance, so it is a proven lower bound on the optimum of the allowed region. Nodes whose
    bound reaches `cutoff` (a size known elsewhere, as when the box search asks about one
    cell's trajectories) are pruned too, so the bound is then capped at `cutoff`. No graph
    above `max_elements` is built. `reports` says the search's bound as it rises, and with
    `report_sets` its best set's size (not when `C` is block sums, whose sizes undercount).
    `root_lam`: a multiplier known to be close to the root's (the block dual's, on coarser
    block sums), where the root's dual starts by small steps.
    """
    t0 = _budget.now()
    deadline = t0 + time_limit
    report = _budget.current().report
    reports = give_up_weak if reports is None else reports
    n = C.n
    allowed0 = np.ones(n, bool) if forbidden is None else ~forbidden
    if not engine_fits(C, K, deadline, limit=max_elements):
        # a min cut cannot be interrupted: do not build a graph whose first cut would overrun
        return incumbent.copy(), floor, 0, "time_limit"
    engine = CutEngine(C, K)  # (builds the rank model, timed)
    best = incumbent.copy()
    ub = C.size(best)
    counter = itertools.count()
    # root multiplier: `root_lam`, else what each rejection saves on average (the dual's
    # natural scale). From the average saving the root spent most of its cuts finding the
    # multiplier (default dataset, 16,864 lane-keeping windows, alpha 0.7: 0.0133, 0.0066,
    # 0.0017, then 0.0004, and its units ran out at 10.441 where the dual on 15 blocks reads
    # 10.655); far cuts are the slow ones too (3.3 and 8.7 s on 927k elements, near ones 0.1 s)
    hinted = root_lam is not None and root_lam > 0
    lam0 = root_lam if hinted else \
        max((C.size(allowed0) - ub) / max(int(allowed0.sum()) - K, 1), 1e-9)
    heap = [(floor, next(counter), np.zeros(n, bool), ~allowed0, lam0)]
    nodes = 0
    finished = True
    pruned_floor = np.inf  # bounds of nodes pruned only because they were within tolerance

    def tol() -> float:
        return mip_gap * max(ub, 1e-12)

    def try_primal(S, allowed):
        nonlocal best, ub
        if S.sum() >= K:
            cand = peel(C, K, S, deadline=deadline)
        elif S.sum() > 0:
            cand = _grow(C, S, K, allowed, deadline)
        else:
            return
        cand = swap_search(C, cand, allowed=allowed, deadline=deadline)
        val = C.size(cand)
        if val < ub - 1e-12:
            best, ub = cand, val

    def prune(bound: float) -> bool:
        nonlocal pruned_floor
        if bound >= ub or bound >= cutoff:
            return True
        if bound >= ub - tol():
            pruned_floor = min(pruned_floor, bound)
            return True
        return False

    while heap:
        parent_bound, _, forced, forb, lam_hint = heapq.heappop(heap)
        if prune(parent_bound):
            continue
        elapsed = _budget.now() - t0
        if give_up_weak and n > WEAK_MIN_N and parent_bound <= floor and elapsed > min(
                max(WEAK_FRACTION * time_limit, _budget.span(WEAK_SECONDS)), time_limit):
            # a share of the time spent and the search bound still no better than the one
            # known before it (small K, where the Lagrangian is weak): stop, keep the floor
            return best, floor, nodes, "weak_bound"
        if elapsed > time_limit or nodes >= max_nodes:
            heapq.heappush(heap, (parent_bound, next(counter), forced, forb, lam_hint))
            finished = False
            break
        nodes += 1
        if reports:  # the top search, not a cell's or a neighbourhood's
            report(bound=max(parent_bound, floor), incumbent=ub if report_sets else None)
        try:
            bound, lam, s_lo, s_hi = dual(engine, forced, forb, lam_hint=lam_hint,
                                          enough=min(ub - tol(), cutoff), deadline=deadline,
                                          hint_step=CLOSE_STEP if nodes == 1 and hinted else FAR_STEP)
        except DeadlineReached as stop:
            heapq.heappush(heap, (max(parent_bound, stop.bound), next(counter), forced, forb,
                                  lam_hint))
            finished = False
            break
        if not np.isfinite(bound) and bound > 0:
            continue  # infeasible under the fixings
        if nodes == 1 and give_up_weak and n > WEAK_MIN_N and bound <= WEAK_ROOT * floor:
            # the root Lagrangian is below the bound known already (small K): the search has
            # not caught up from there on the benchmark instances, the box bound does better
            return best, floor, nodes, "weak_bound"
        bound = max(bound, parent_bound)
        if prune(bound):
            continue
        allowed = ~forb
        try_primal(s_hi, allowed)
        if s_lo is not s_hi:
            try_primal(s_lo, allowed)
        if int(s_hi.sum()) == K and not np.isinf(bound):
            # the cut set is optimal for this node, up to the cuts' integer capacities
            bound = max(bound, C.size(s_hi) - engine.slack)
        if prune(bound):
            continue
        frac = np.flatnonzero(s_hi & ~s_lo & ~forced)
        if len(frac) == 0:
            frac = np.flatnonzero(s_hi & ~forced)
        if len(frac) == 0:
            frac = np.flatnonzero(allowed & ~forced)
        if len(frac) == 0:
            continue
        # branch on the fractional trajectory of median widening cost: extreme ones are
        # settled by their own bounds, median ones split the search most evenly (measured
        # against widest-first and cheapest-first in benchmarks/solver.py instances)
        sub = C.V[s_lo] if s_lo.any() else C.V[s_hi]
        hi, lo = sub.max(axis=0), sub.min(axis=0)
        add = widening(C.V[frac], hi, lo) @ C.c
        i = int(frac[np.argsort(add, kind="stable")[len(add) // 2]])
        f_out = forb.copy()
        f_out[i] = True
        f_in = forced.copy()
        f_in[i] = True
        heapq.heappush(heap, (bound, next(counter), forced, f_out, lam))
        heapq.heappush(heap, (bound, next(counter), f_in, forb, lam))
    bounds = [b for b, *_ in heap] if not finished else []
    bound = min([ub, cutoff, pruned_floor, *bounds])
    bound = max(bound, floor) if bound > -np.inf else floor
    return best, bound, nodes, "optimal" if finished else "time_limit"


LNS_SIZES = (1.4, 1.25)  # neighbourhood sizes, times K, tried in turn


def neighbourhood_search(C: Coords, K: int, kept: np.ndarray, *, deadline: float,
                         rounds: int = 4, seconds: float = 1.0) -> np.ndarray:
    """Solve exactly among the trajectories nearest the kept set's tube, while that pays.

    Peeling and swaps change one or two trajectories at a time; this changes any number. The
    neighbourhood is the kept set plus the trajectories that widen its tube least, LNS_SIZES
    times K in all, and the branch and bound on them (at most `seconds` a round) returns the
    best set among them. On `lane_keeping(1000, 50)` at alpha 0.4 two rounds took the warm-up
    set from 40.63 to 39.063 (the best known) in 1 s.
    """
    best, size = kept.copy(), C.size(kept)
    for r in range(rounds):
        m = max(int(LNS_SIZES[r % len(LNS_SIZES)] * K), K + 1)
        left = min(seconds, deadline - _budget.now())
        if m >= C.n or K < 2 or left <= 0 or graph_elements(m, K, C.d) > MAX_ELEMENTS:
            break  # (no cut engine would be built on a larger neighbourhood)
        _budget.charge_elements(6 * C.n * C.d)
        sub = C.V[best]
        hi, lo = sub.max(axis=0), sub.min(axis=0)
        widen = widening(C.V, hi, lo) @ C.c
        widen[best] = -1.0
        idx = np.sort(np.argsort(widen, kind="stable")[:m])
        local = subset(C, idx)
        if local.d == 0:
            break
        found, _, _, _ = branch_and_bound(local, K, best[idx], time_limit=left, mip_gap=1e-9,
                                          give_up_weak=False)
        cand = np.zeros(C.n, dtype=bool)
        cand[idx[found]] = True
        value = C.size(cand)
        if value >= size - 1e-12 * max(size, 1.0):
            if r > 0:
                break  # neither neighbourhood size helps any more
            continue
        best, size = cand, value
    return best
