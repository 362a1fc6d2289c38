"""Lower bounds on the optimal tube size that cost next to nothing.

The separable bound lets every coordinate choose its own K trajectories: the best window of K
consecutive sorted values. It is exact for one coordinate and strong when coordinates move
together, as the steps of smooth trajectories do. The bounds that couple coordinates at small
alpha are in `_boxes.py` (a search, not a formula).
"""

from __future__ import annotations

import time

import numpy as np

from pipelines.ers._coords import Coords


def separable_bound(C: Coords, K: int, allowed: np.ndarray | None = None) -> float:
    """Sum over coordinates of the narrowest window of K sorted values (of `allowed` only)."""
    if C.d == 0 or K <= 1:
        return 0.0
    if allowed is None:
        S = C.S
    else:
        if allowed.sum() < K:
            return np.inf
        S = np.sort(C.V[allowed], axis=0).T
    n = S.shape[1]
    widths = S[:, K - 1:] - S[:, : n - K + 1]
    return float(widths.min(axis=1) @ C.c)


def lagrangian_bound(C: Coords, K: int, deadline: float | None = None) -> float:
    """The rank formulation's LP bound, by parametric min cut (strong for K >= N/2).

    With a `deadline` (a `time.perf_counter()` value) no min cut starts that would end past
    it; the best multiplier tried so far still gives a valid bound (the separable one if none).
    """
    from pipelines.ers._lagrange import CutEngine, DeadlineReached, dual, engine_fits

    if K >= C.n or C.d == 0:
        return 0.0
    if not engine_fits(C, K, deadline):
        return separable_bound(C, K)
    none = np.zeros(C.n, bool)
    try:
        return float(dual(CutEngine(C, K), none, none, deadline=deadline)[0])
    except DeadlineReached as stop:
        return max(float(stop.bound), separable_bound(C, K))


# Blocks of steps per component for `block_lagrangian`, tried in turn while time remains;
# more blocks bound tighter and cost more (graph n + 12 k blocks elements). On
# `lane_keeping(1000, 50)` the dual on 5 blocks per component was within 0.3-0.8% of the
# dual on the 100 coordinates, on 10 within 0.05-0.2%.
BLOCK_DUAL_LEVELS = (1, 2, 3, 5, 10)
# the first level is the finest whose graph has at most this many elements (coarser ones
# only where none has): at N=20,000 and alpha 0.5 the 2-block dual cost 2-3 s of a 12 s solve
# and was then superseded; at N=100,000 only the 1-block graph is small
BLOCK_DUAL_START_ELEMENTS = 400_000
# No graph above this is built for it (min cuts cannot be interrupted): at N=20,000 and
# alpha 0.5 the dual on 3 blocks per component (380k elements) took 2.8 s, on 5 (620k) 5.3 s
BLOCK_DUAL_MAX_ELEMENTS = 1_000_000
FRESH_CUT_MARGIN = 3.0  # times the foreseen first cut of a level that must fit before it
REUSE_WITHIN = 0.01  # search trees are reused once the dual's bracket is this narrow
DUAL_CUTS = 12  # cuts a dual is foreseen to take (8-15 measured) when choosing the first level
START_SHARE = 0.4  # of the time left, at most, for the first level's foreseen dual
LEVEL_GROWTH = 2.0  # a level's dual is foreseen at this times the last one's, per 1.5 power


def block_lagrangian(C: Coords, K: int, deadline: float, *, incumbent: float | None = None,
                     levels=BLOCK_DUAL_LEVELS, max_elements: int = BLOCK_DUAL_MAX_ELEMENTS,
                     hints: dict | None = None, level_units: float | None = None):
    """(bound, sets, lam): the Lagrangian (LP) bound of the rank formulation on block sums of
    steps, for many trajectories, where the graph on every coordinate is far too large, and
    the multiplier of the finest level that finished (None if none did).

    A block sum's range never exceeds the sum of its coordinates' ranges, so every set is no
    larger on block sums and a bound there bounds the original (`_boxes._block_coords`). The
    levels of `levels` are tried coarse to fine, each started at the last one's multiplier,
    while FRESH_CUT_MARGIN times the foreseen build and first cut end before `deadline` (a
    `_budget.now()` value), the first one at the multiplier an `incumbent` size suggests;
    a dual stopped by the deadline still gives a valid bound. Cuts are on a fresh graph until
    the dual's bracket is narrow (REUSE_WITHIN): their time is then foreseeable from the first
    one's (reused search trees made one cut 174 s where fresh ones took 1 s). `sets` are the
    cut sets either side of the last finished dual's multiplier (kept masks of about K
    trajectories, good starts for peeling). `hints` maps a level to a multiplier found at a
    neighbouring K (the last alpha of a grid): the first level starts there, by small steps,
    and every level records its own. `level_units`: a level's units are foreseen at this
    times the last one's per graph element, instead of as its seconds. At N=20,000 (lane
    keeping, alpha 0.5-0.9) its bound left gaps of 0.9-2.5% where the box search had left
    0.6-15%.
    """
    from pipelines.ers import _budget
    from pipelines.ers._boxes import _block_coords
    from pipelines.ers._coords import SORT_COST, SORT_SECONDS
    from pipelines.ers._lagrange import (BUILD_RATE, CLOSE_STEP, FAR_STEP, CutEngine,
                                         DeadlineReached, dual, engine_fits,
                                         first_cut_seconds, graph_elements)

    best, sets, lam, found = -np.inf, [], None, None
    if K >= C.n or C.d == 0 or K <= 1:
        return best, sets, found
    if incumbent is not None and np.isfinite(incumbent):
        # what each rejection saves on average: the dual's natural scale (as at the branch
        # and bound's root); from lam = 0 the first level spent 4 cuts climbing
        lam = max((C.size(np.ones(C.n, bool)) - incumbent) / (C.n - K), 1e-9)
    budget = _budget.current()
    none = np.zeros(C.n, bool)
    last = None  # (seconds, work units, graph elements) of the last level's dual
    # the first level: the finest whose graph is small and whose whole dual, foreseen at
    # DUAL_CUTS first cuts, takes at most START_SHARE of the time left (the cut rates seen
    # lately, hence the load, decide: at load 13-15 the 260k-element level of
    # heavy_tailed(20000, 50) at alpha 0.9 did not finish in 12 s, and left the box search
    # no time), else the coarsest
    left = deadline - budget.now()

    def quick(p):
        el = graph_elements(C.n, K, min(2 * p, C.d))
        return el <= BLOCK_DUAL_START_ELEMENTS and (
            _budget.cut_units(DUAL_CUTS * el) <= START_SHARE * left if budget.by_work else
            DUAL_CUTS * first_cut_seconds(el) <= START_SHARE * left)

    small = [p for p in levels if quick(p)]
    levels = [p for p in levels if p >= (small[-1] if small else levels[0])]
    for per_comp in levels:
        if per_comp != levels[0] and 2 * per_comp >= C.d:
            break  # (the last level was the coordinates themselves)
        cols = 2 * per_comp
        if not budget.fits(deadline, SORT_SECONDS * C.n * (cols + C.d),
                           SORT_COST * C.n * cols / _budget.ELEMENTS_PER_UNIT):
            break
        _budget.charge_elements(2 * C.n * C.d)
        B = _block_coords(C, per_comp)
        if B.d == 0 or not engine_fits(B, K, deadline, limit=max_elements):
            break
        elements = graph_elements(B.n, K, B.d)
        # a fresh graph's first cut varied up to twice its foresight (620k elements: 2.96 s
        # foreseen 1.5 s), and ran a solve 1.75 s past its limit
        if not budget.fits(deadline, FRESH_CUT_MARGIN * elements * BUILD_RATE
                           + FRESH_CUT_MARGIN * first_cut_seconds(elements),
                           FRESH_CUT_MARGIN * _budget.cut_units(2 * elements)):
            break
        if last is not None:
            # the whole dual, foreseen from the last level's: cut times grew faster than the
            # graphs (N=100,000, alpha 0.9: 340k, 460k, 700k, 1.3M elements, 2.0, 1.5, 3.9 s,
            # then 10 s for one cut), and under load a level ran a solve 23 s past its limit
            spent, spent_units, was = last
            grow = LEVEL_GROWTH * (elements / was) ** 1.5
            units = grow * spent_units if level_units is None else \
                level_units * (elements / was) * spent_units
            if not budget.fits(deadline, grow * spent, units):
                break
        t_level, u_level = time.perf_counter(), budget.work
        close = last is not None
        if hints is not None and hints.get(per_comp) and last is None:
            # (after the first level, the last level's multiplier at this K is the closer:
            # default dataset alpha 0.8, 0.00202 against the next level's 0.00205, where the
            # previous alpha's at that level was 0.0059)
            lam, close = hints[per_comp], True
        try:
            b, lam, s_lo, s_hi = dual(CutEngine(B, K, reuse=False), none, none, lam_hint=lam,
                                      deadline=deadline,
                                      hint_step=CLOSE_STEP if close else FAR_STEP,
                                      reuse_within=REUSE_WITHIN)
        except DeadlineReached as stop:
            best = max(best, float(stop.bound))
            break
        last = (time.perf_counter() - t_level, budget.work - u_level, elements)
        if hints is not None and np.isfinite(b) and lam > 0:
            hints[per_comp] = float(lam)
        if np.isfinite(b):
            best = max(best, float(b))
            sets = [s_hi, s_lo]
            found = float(lam) if lam > 0 else None
        budget.report(bound=best)
    return best, sets, found
