"""A lower bound for small alpha: branch and bound over the tube's box in a few projections.

At small alpha the LP (hence the Lagrangian) is capped by scaling: a fractional solution keeps
K/M of a larger set of M trajectories, and tube sizes grow far slower than M. Exact bounds on
a low-dimensional projection do not suffer from that. Group the coordinates into a few blocks
of consecutive steps per component (x, y); the range of a block's weighted sum never exceeds
the sum of its coordinates' ranges, so the tube size is at least the sum over blocks of the
block sums' ranges. That projected problem is solved (or bounded, when time runs out) by a
best-first search over the box: a cell restricts, per block, the rank of the kept minimum and
of the kept maximum to an interval. Only trajectories inside every block's outer interval can
be kept; the cell's bound is, per block, the larger of

- the narrowest K-window of the feasible trajectories whose ends lie in the cell's intervals,
- the sum, over finer blocks of steps inside that block, of the narrowest K-window of the
  feasible trajectories (the separable bound of the cell, on finer projections),

summed over blocks. Cells are split at the middle value of their widest edge interval. The
smallest bound of a cell left open (or of a fully determined one) is a valid lower bound on
the original problem at any moment, so the search stops at a deadline with a certificate.

Deep cells hold few trajectories beyond K, where the Lagrangian is strong. Such a cell, when it
reaches the top, is relaxed to its trajectories alone and cut (the rank formulation's min cut
on their block sums), and if it stays open and close below the best set, solved (the min-cut
branch and bound, `_bnb.py`); the sets found are incumbents. See docs/solver.md.
"""

from __future__ import annotations

import heapq
import itertools

import numpy as np

from pipelines.ers import _budget
from pipelines.ers._coords import SORT_COST, SORT_SECONDS, Coords, _sort_columns, subset

COARSE = 2  # blocks of steps per component the search branches on
FINE = 10  # finer blocks of steps per component for the separable part of a cell's bound
PROBE_EVERY = 500  # pops between probes for kept sets, after the 1st, 2nd, 4th, ... pop
CUT_RATIO = 1.5  # cells with at most this many times K trajectories left are cut on them
# ... and this many on many trajectories at small alpha, where the search otherwise stalls
# on a plateau of uncut cells just above 1.5 K (4,227 lane-keeping windows of the default
# dataset, 4000 work units, alpha 0.3 / 0.2 / 0.1: 1.48 / 13.2 / 31.7% against 3.38 / 23.1 /
# 33.6%; lane_keeping(4000, 50): 5.3 / 13.8 / 25.5% against 7.6 / 16.6 / 27.6%). At alpha
# 0.5 it did worse on both (0.99 / 1.54% against 0.80 / 0.75%), and on lane_keeping(1000,
# 50) at every alpha (0.3 / 0.2: 5.0 / 10.1% against 0.50 / 3.5%), and on lane_keeping(20000,
# 50) at alpha 0.1 (38.1% against 35.9%; 0.3 / 0.2 alike), hence the bounds below; inside
# them it lost on the bundled sample's 3,623 windows (alpha 0.3 / 0.2: 4.27 / 2.09% against
# 3.49 / 2.01%): which cells pay for an early cut depends on the data, not on N alone.
WIDE_CUT_RATIO = 2.0
WIDE_CUT_MIN_N = 3500  # trajectories, at least
WIDE_CUT_MAX_N = 10_000  # trajectories, at most
WIDE_CUT_UP_TO = 0.35  # kept fraction K / N, at most
CUT_BLOCKS = 10  # blocks of steps per component for the cells' min cuts
SOLVE_WITHIN = 0.01  # a cut cell this close below the best set is solved on its trajectories
SOLVE_BLOCKS = 25  # blocks of steps per component for those solves (then coordinates)
SHRINK_UP_TO = 10  # projections of at most this many blocks split where cells shrink most
CELL_MARGIN = 0.15  # seconds before the deadline after which no cell is cut or solved
SOLVE_SECONDS = 0.5  # at most, per cell, for such a solve (the search goes on in its children)
CELL_OVERHEAD = 30_000  # array elements a cell's evaluation is charged besides its own (Python)


def _blocks(C: Coords, per_comp: int) -> np.ndarray:
    """Block id per coordinate: `per_comp` runs of consecutive steps for x, then for y."""
    comp = C.comp if C.comp is not None else np.zeros(C.d, dtype=np.int64)
    step = C.step if C.step is not None else np.arange(C.d)
    out = np.empty(C.d, dtype=np.int64)
    next_id = 0
    for c in np.unique(comp):
        mine = np.flatnonzero(comp == c)
        steps = np.unique(step[mine])
        parts = np.array_split(steps, min(per_comp, len(steps)))
        for part in parts:
            out[mine[np.isin(step[mine], part)]] = next_id
            next_id += 1
    return out


def _block_coords(C: Coords, per_comp: int) -> Coords:
    """The weighted sums of `per_comp` step blocks per component, as a problem of its own.

    A block sum's range is at most the sum of its coordinates' ranges, so any lower bound on
    this problem bounds the original. The Lagrangian on 20 block sums instead of 100
    coordinates cost a ninth and lost at most 0.1 of 13-16 on `lane_keeping(1000, 50)` cells.
    """
    if C.d == 0:
        return C
    ids = _blocks(C, per_comp)
    m = int(ids.max()) + 1
    W = C.V * C.c
    V = np.stack([W[:, ids == j].sum(axis=1) for j in range(m)], axis=1)
    comp = C.comp if C.comp is not None else np.zeros(C.d, dtype=np.int64)
    bc = np.array([comp[ids == j][0] for j in range(m)])
    full = Coords(V, np.ones(m), np.empty((m, 0), np.int64), np.empty((m, 0)),
                  np.empty((0, m), np.int64), bc, np.arange(m))
    return subset(full, np.arange(C.n))


def _sooner(sub: Coords, K: int, deadline: float) -> float:
    """The deadline less twice the foreseen first min cut on `sub`: later cuts are foreseen
    from the earlier ones only, and on the bundled sample's 3672 windows (cells of ~3000
    trajectories) one ran 0.2 s longer than that, past the solve's deadline."""
    from pipelines.ers._lagrange import first_cut_seconds, graph_elements

    elements = graph_elements(sub.n, K, sub.d)
    if _budget.current().by_work:
        return deadline - 2.0 * _budget.cut_units(elements)
    return deadline - 2.0 * first_cut_seconds(elements)


def _sorted(P: np.ndarray):
    return _sort_columns(P)


# (coarse, fine) blocks per component. A cell whose box is fixed at one level is handed to the
# next, finer one: same trajectories, every interval open again, its bound kept as a floor
# (the cells of a level partition the kept sets, so each set keeps a valid bound through its
# own cell's line). The last level has a block per step: its fixed boxes are tubes.
# Tried first levels (2, 2-5), (3, 5), (1, 10), (2, 25) against (2, 10): (2, 5) gained up to half a
# point of gap on `lane_keeping(1000, 50)` in 6 s but took 9.6 s instead of 7.9 s to prove the
# lane-change windows at alpha 0.4 optimal; the rest did worse
LEVELS = ((COARSE, FINE), (3, 25), (5, 50), (10, 100), (10**6, 10**6))


def level_elements(C: Coords, fine: int) -> int:
    """Array elements a projection with `fine` blocks per component costs to build."""
    return (2 + 2 * SORT_COST) * C.n * min(2 * fine, C.d) + C.n * C.d


LEVEL_SECONDS_PER_ELEMENT = 1e-8  # wall time per such element, pessimistic (a guess to skip by)


class _Level:
    """One projection: its blocks sorted once, and the bound of a cell on it."""

    def __init__(self, C: Coords, K: int, coarse: int, fine: int):
        self.K, self.n = K, C.n
        _budget.charge_elements(level_elements(C, fine))
        W = C.V * C.c
        fine_id = _blocks(C, fine)
        n_fine = int(fine_id.max()) + 1
        Pf = np.stack([W[:, fine_id == f].sum(axis=1) for f in range(n_fine)], axis=1)
        # coarse block of each fine block: each component's fine blocks in `coarse` runs
        comp = C.comp if C.comp is not None else np.zeros(C.d, dtype=np.int64)
        fine_comp = np.array([comp[fine_id == f][0] for f in range(n_fine)])
        group = np.empty(n_fine, dtype=np.int64)
        m = 0
        for c in np.unique(fine_comp):
            mine = np.flatnonzero(fine_comp == c)
            for part in np.array_split(mine, min(coarse, len(mine))):
                group[part] = m
                m += 1
        self.m, self.group, self.n_fine = m, group, n_fine
        P = np.stack([Pf[:, group == j].sum(axis=1) for j in range(m)], axis=1)
        self.f_order, self.f_S, _ = _sorted(Pf)
        _, self.S, self.rank = _sorted(P)
        self.ar = np.arange(m)

    def root(self, idx: np.ndarray, floor: float, best: float):
        """(bound, cell) of every box over the trajectories idx."""
        a0 = np.zeros(self.m, dtype=np.int64)
        a1 = np.full(self.m, self.n - 1, dtype=np.int64)
        bound, cell = self.evaluate(idx, a0, a1.copy(), a0.copy(), a1, None, best)
        return max(bound, floor), cell

    def _fine_parts(self, idx: np.ndarray) -> np.ndarray:
        K, n_fine = self.K, self.n_fine
        inside = np.zeros(self.n, dtype=bool)
        inside[idx] = True
        _budget.charge_elements(4 * self.n * n_fine)
        vals = self.f_S[inside[self.f_order]].reshape(n_fine, len(idx))
        w = (vals[:, K - 1:] - vals[:, : len(idx) - K + 1]).min(axis=1)
        return np.bincount(self.group, weights=w, minlength=self.m)

    def evaluate(self, idx, a0, a1, b0, b1, sep, best):
        K, S = self.K, self.S
        _budget.charge_elements(CELL_OVERHEAD + 12 * len(idx) * self.m)
        r = self.rank[idx]
        ok = ((r >= a0) & (r <= b1)).all(axis=1)
        if not ok.all():
            idx, r, sep = idx[ok], r[ok], None  # fewer trajectories: recompute the fine part
        nf = len(idx)
        if nf < K:
            return np.inf, None
        fr = np.sort(r, axis=0)  # (nf, m) ranks of the feasible trajectories, per block
        # the kept minimum is a feasible trajectory with K - 1 feasible ones above it, etc.
        a0 = np.maximum(a0, fr[0])
        a1 = np.minimum(a1, fr[nf - K])
        b0 = np.maximum(b0, fr[K - 1])
        b1 = np.minimum(b1, fr[-1])
        if (a0 > a1).any() or (b0 > b1).any():
            return np.inf, None
        parts = np.empty(self.m)
        for j in range(self.m):
            # the kept minimum at sorted position st in [s_lo, s_hi), the maximum at
            # e = max(st + K - 1, e_lo) < e_hi: e grows with st, so st < e_hi - K + 1
            col = fr[:, j]
            s_lo, s_hi = col.searchsorted((a0[j], a1[j] + 1))
            e_lo, e_hi = col.searchsorted((b0[j], b1[j] + 1))
            s_end = min(s_hi, e_hi - K + 1)
            if s_lo >= s_end or e_lo >= e_hi:
                return np.inf, None
            v = S[j, col[s_lo : s_end + K - 1]]  # positions s_lo .. s_end + K - 2
            # below s_mid the maximum is pinned at e_lo (v rises with position: the largest
            # such st is best); from s_mid on it is st + K - 1, a sliding window
            s_mid = min(max(e_lo - K + 1, s_lo), s_end)
            best_j = np.inf
            if s_mid > s_lo:
                best_j = float(S[j, col[e_lo]] - v[s_mid - 1 - s_lo])
            if s_end > s_mid:
                w = v[s_mid - s_lo + K - 1 : s_end - s_lo + K - 1] - v[s_mid - s_lo : s_end - s_lo]
                best_j = min(best_j, float(w.min()))
            parts[j] = best_j
        total = float(parts.sum())
        if total < best:
            if sep is None:
                sep = self._fine_parts(idx)
            total = float(np.maximum(parts, sep).sum())
        return total, (idx, a0, a1, b0, b1, sep)

    def _middle(self, j: int, lo: int, hi: int) -> int:
        """The last rank of block j at or below the middle value of ranks lo..hi (lo < hi)."""
        S = self.S
        mid = int(S[j].searchsorted(0.5 * (S[j, lo] + S[j, hi]), side="right")) - 1
        return min(max(mid, lo), hi - 1)  # a wide interval spans two ranks

    def split(self, cell):
        """The two halves of an edge interval, or None when the box is fixed.

        Cut at the interval's middle value (the median rank did 0.3-1 point of gap worse on
        `lane_keeping(1000, 50)` in 6 s, and the widest interval by ranks worse still). The
        interval is the widest one on projections of more than SHRINK_UP_TO blocks; on the
        others the one of largest width * (1 + trajectories its outer half drops) ** 0.5: the
        cells' min cuts need cells of few trajectories (at alpha 0.1, 9 s: bound 15.48
        against 15.38 for the widest; power 1: 15.46, power 2: 15.29).
        """
        _, a0, a1, b0, b1, _ = cell
        S, ar = self.S, self.ar
        wl = S[ar, a1] - S[ar, a0]
        wu = S[ar, b1] - S[ar, b0]
        if max(wl.max(), wu.max()) <= 0.0:
            return None
        if self.m <= SHRINK_UP_TO:
            _budget.charge_elements(4 * len(cell[0]) * self.m)
            r = self.rank[cell[0]]
            score, pick = -1.0, None
            for lower, w, lo_end, hi_end in ((True, wl, a0, a1), (False, wu, b0, b1)):
                for j in np.flatnonzero(w > 0):
                    lo, hi = int(lo_end[j]), int(hi_end[j])
                    mid = self._middle(j, lo, hi)
                    col = r[:, j]
                    # the kept minimum above mid drops the trajectories below it, and so on
                    gone = (((col >= lo) & (col <= mid)) if lower
                            else ((col > mid) & (col <= hi))).sum()
                    value = w[j] * (1.0 + gone) ** 0.5
                    if value > score:
                        score, pick = value, (lower, int(j), lo, hi, mid)
            lower, j, lo, hi, mid = pick
        else:
            lower = wl.max() >= wu.max()
            j = int(np.argmax(wl if lower else wu))
            lo, hi = (a0[j], a1[j]) if lower else (b0[j], b1[j])
            mid = self._middle(j, lo, hi)
        kids = []
        for first, last in ((lo, mid), (mid + 1, hi)):
            if lower:
                na0, na1 = a0.copy(), a1.copy()
                na0[j], na1[j] = first, last
                kids.append((na0, na1, b0, b1))
            else:
                nb0, nb1 = b0.copy(), b1.copy()
                nb0[j], nb1[j] = first, last
                kids.append((a0, a1, nb0, nb1))
        return kids


class BoxSearch:
    """The search, resumable: `run` may be called again with a later deadline or a better ub."""

    def __init__(self, C: Coords, K: int, *, allowed: np.ndarray | None = None,
                 levels=LEVELS):
        self.C, self.K = C, K
        self.cells = 0
        self.pops = 0
        self.best = np.inf  # smallest bound of a finest fixed box, or of any ub given
        self.levels: list[_Level] = []
        self.specs = levels
        self.kept, self.kept_size = None, np.inf  # the best set the cell solves found
        pool = np.arange(C.n) if allowed is None else np.flatnonzero(allowed)
        self.trivial = None
        if C.d == 0 or K <= 1:
            self.trivial = 0.0
        elif len(pool) < K:
            self.trivial = np.inf
        if self.trivial is not None:
            return
        self.cut_coords = None  # block sums the cells' min cuts run on, built when first needed
        self.solve_coords = None  # and those the cells' branch and bound runs on
        self.lam = None  # the multiplier of the last cell cut: the next one starts there
        self.stage1 = 0  # pops of cut cells left open
        self.solve_below = np.inf  # cells this large are split, not solved
        self.counter = itertools.count()
        bound, cell = self._level(0).root(pool, -np.inf, np.inf)
        # heap entries: (bound, tie, level, cell, stage); stage 0: the cell's trajectories
        # were not solved on, 1: a min cut on their block sums did not settle it, 2: nor did
        # the branch and bound on them (the cell is split like a stage 0 one), 3: that solved
        # their block sums below the best set, their coordinates are next
        self.heap = [] if cell is None else [(bound, next(self.counter), 0, cell, 0)]
        self.cells = 1

    def _graph_fits(self, n: int, blocks: int) -> bool:
        """Whether a min-cut graph on `n` trajectories' block sums is one the engine builds."""
        from pipelines.ers._lagrange import MAX_ELEMENTS, graph_elements

        return graph_elements(n, self.K, min(2 * blocks, self.C.d)) <= MAX_ELEMENTS

    @staticmethod
    def _subset_fits(n: int, d: int, deadline: float) -> bool:
        """Whether re-sorting `n` trajectories' `d` coordinates (uninterruptible) ends in time."""
        return _budget.current().fits(deadline, SORT_SECONDS * n * d,
                                      SORT_COST * n * d / _budget.ELEMENTS_PER_UNIT)

    def _level_fits(self, i: int, deadline: float) -> bool:
        elements = level_elements(self.C, self.specs[i][1])
        return _budget.current().fits(deadline, LEVEL_SECONDS_PER_ELEMENT * elements,
                                      elements / _budget.ELEMENTS_PER_UNIT)

    def _level(self, i: int) -> _Level:
        while len(self.levels) <= i:  # built when first needed: most searches stay coarse
            coarse, fine = self.specs[len(self.levels)]
            self.levels.append(_Level(self.C, self.K, coarse, fine))
        return self.levels[i]

    def run(self, ub: float, deadline: float, tol: float = 1e-9, probe=None
            ) -> tuple[float, bool]:
        """(bound, closed): a lower bound on min size over K-subsets, never above `ub`.

        `closed` says the search is over (the bound is then the optimum or `ub`); otherwise
        it stopped at `deadline` and may be resumed. `probe(idx, final)`, when given, is shown
        the trajectories of promising cells (the 1st, 2nd, 4th, ... and every PROBE_EVERY-th
        popped, and every fixed box; `final` for a fixed tube, whose trajectories hold a set as
        small as its bound) and returns the size of the best kept set known, an upper bound:
        the cells of the best bounds are where good sets are, which central seeds can miss
        (two lanes to change into, two clusters). Sets found by the cells' own solves are in
        `self.kept` (size `self.kept_size`).
        """
        if self.trivial is not None:
            return min(self.trivial, ub), True
        heap = self.heap
        # cells dropped by an earlier, smaller ub stay dropped: keep that ub as a cap
        self.best = best = min(float(ub), self.best, self.kept_size)
        # min cuts cannot be interrupted, and a cut's time is only foreseen from the last ones:
        # on the bundled sample's 3672 windows a cell's cut ran 0.28 s past the deadline
        cells_until = deadline - _budget.span(CELL_MARGIN)
        budget = _budget.current()
        wide = WIDE_CUT_MIN_N <= self.C.n <= WIDE_CUT_MAX_N \
            and self.K <= WIDE_CUT_UP_TO * self.C.n
        ratio = WIDE_CUT_RATIO if wide else CUT_RATIO
        while heap:
            bound = heap[0][0]
            if bound >= best - tol * abs(best):
                return min(bound, best), True
            now = budget.now()
            if now > deadline:
                return bound, False
            budget.report(bound=bound, incumbent=best)
            _, _, lv, cell, stage = heapq.heappop(heap)
            self.pops += 1
            late = now > cells_until
            if stage == 0 and len(cell[0]) <= ratio * self.K and not late \
                    and self._graph_fits(len(cell[0]), CUT_BLOCKS):
                # cut only cells that reach the top: those left below the bound never need it
                value, closed = self._cut_cell(cell[0], bound, best, cells_until)
                self.best = best = min(best, self.kept_size)
                if closed:
                    self.best = best = min(best, value)
                elif value < best:
                    heapq.heappush(heap, (value, next(self.counter), lv, cell, 1))
                continue
            if stage == 1:
                self.stage1 += 1
                # solve the least open cut cell when it is close below `best`, and the 1st,
                # 2nd, 4th, ... one whatever its bound, for its sets (good sets are in the
                # cells at the top: at alpha 0.1 that found 15.744 where warm-up had 15.868);
                # split it when it is as large as a cell whose solve ran out of time
                far = bound < (1.0 - SOLVE_WITHIN) * best and self.stage1 & (self.stage1 - 1)
                if far or late or len(cell[0]) >= self.solve_below \
                        or not self._graph_fits(len(cell[0]), SOLVE_BLOCKS):
                    stage = 2
            if stage == 3 and (late or not self._graph_fits(len(cell[0]), self.C.d)):
                stage = 2
            if stage in (1, 3):
                value, closed = self._solve_cell(cell[0], bound, best, cells_until,
                                                 full=stage == 3)
                self.best = best = min(best, self.kept_size)
                # on lane_keeping(1000, 50) at alpha 0.4, 20 solves of cells of 540-590
                # trajectories took 8 of 10 s; cells of 330-350 closed in 0.01-0.15 s: a
                # solve that runs out of time sets the size of the cells solved next, one
                # that closes lets that grow again
                if not closed:
                    self.solve_below = min(self.solve_below, len(cell[0]))
                elif np.isfinite(self.solve_below):
                    self.solve_below = max(self.solve_below, int(1.1 * len(cell[0])) + 1)
                if closed and (value >= best or stage == 3):
                    self.best = best = min(best, value)
                elif value < best:
                    # solved on block sums below `best`: its sets may be larger, and only its
                    # coordinates tell (the search then converges to the optimum)
                    nxt = 3 if closed else 2
                    heapq.heappush(heap, (value, next(self.counter), lv, cell, nxt))
                continue
            level = self.levels[lv]
            kids = level.split(cell)
            if probe is not None and (kids is None or self.pops & (self.pops - 1) == 0
                                      or self.pops % PROBE_EVERY == 0):
                # a fixed tube (finest level) holds an optimal set when its bound is the least
                final = kids is None and lv + 1 == len(self.specs)
                self.best = best = min(best, float(probe(cell[0], final)))
            if kids is None:
                if lv + 1 < len(self.specs):
                    # the box is fixed at this level: refine its trajectories on the next
                    # (the first such cell builds that projection: not when it would overrun)
                    if len(self.levels) <= lv + 1 and not self._level_fits(lv + 1, deadline):
                        heapq.heappush(heap, (bound, next(self.counter), lv, cell, stage))
                        return bound, False
                    value, child = self._level(lv + 1).root(cell[0], bound, best)
                    self.cells += 1
                    if child is not None and value < best:
                        heapq.heappush(heap, (value, next(self.counter), lv + 1, child,
                                              stage))
                else:
                    self.best = best = min(best, bound)  # a fixed tube: its bound is final
                continue
            for kid in kids:
                value, child = level.evaluate(cell[0], *kid, cell[5], best)
                self.cells += 1
                if value >= best:
                    continue
                value = max(value, bound)
                nf = len(child[0])
                kid_stage = min(stage, 2) if nf == len(cell[0]) else 0  # same trajectories
                if value < best:
                    heapq.heappush(heap, (value, next(self.counter), lv, child, kid_stage))
        return best, True

    def _cut_cell(self, idx: np.ndarray, floor: float, best: float, deadline: float
                  ) -> tuple[float, bool]:
        """(bound, closed) on min size over K-subsets of `idx` (a relaxation of the cell), by
        the Lagrangian min cut on their block sums.

        Deep cells hold few trajectories more than K, where the Lagrangian is strong: on
        `lane_keeping(1000, 50)` at alpha 0.1, frontier cells of box bound 13.9 held 115-170
        trajectories, and the Lagrangian on them gave 15.6-17.6 (the best set then known was
        15.88). `closed` says the cut settled them (its bound reached `best`).
        """
        from pipelines.ers._lagrange import CutEngine, DeadlineReached, dual, engine_fits

        K = self.K
        if self.cut_coords is None:
            if not self._subset_fits(self.C.n, 2 * CUT_BLOCKS, deadline):
                return floor, False
            self.cut_coords = _block_coords(self.C, CUT_BLOCKS)
        if len(idx) == K:  # one set left: its size
            return max(self._offer(idx), floor), True
        if not self._subset_fits(len(idx), self.cut_coords.d, deadline):
            return floor, False
        sub = subset(self.cut_coords, idx)
        deadline = _sooner(sub, K, deadline)
        if sub.d == 0 or not engine_fits(sub, K, deadline):
            return floor, False
        none = np.zeros(sub.n, bool)
        try:
            bound, lam, _, s_hi = dual(CutEngine(sub, K), none, none, enough=best,
                                       lam_hint=self.lam, deadline=deadline)
        except DeadlineReached as stop:
            return max(float(stop.bound), floor), False
        if np.isfinite(bound):
            self.lam = lam
        if int(s_hi.sum()) == K:
            # optimal for the block sums, so the cell's bound is its size there: the cell
            # stays open (its sets' real sizes may be larger), its set may be the best
            self._offer(idx[s_hi])
        return max(float(bound), floor), bool(bound >= best)

    def _solve_cell(self, idx: np.ndarray, floor: float, best: float, deadline: float,
                    full: bool = False) -> tuple[float, bool]:
        """(bound, closed) on min size over K-subsets of `idx`, by the min-cut branch and bound
        on their block sums (SOLVE_BLOCKS) or, `full`, their coordinates, within SOLVE_SECONDS;
        its best set goes to `self.kept`.

        Cuts on 10 block sums lose a little: at alpha 0.3 on `lane_keeping(1000, 50)` the
        search stalled at 31.76 on cells whose cuts stayed below the best set, 31.857; this
        search closed each of them in 0.01-0.5 s (at 10 s: 31.84 on 25 block sums per
        component, 31.74 on the coordinates, which cost twice as much).
        """
        from pipelines.ers._bnb import branch_and_bound
        from pipelines.ers.heuristics import peel

        K = self.K
        if not full and self.solve_coords is None:
            if not self._subset_fits(self.C.n, 2 * SOLVE_BLOCKS, deadline):
                return floor, False
            self.solve_coords = _block_coords(self.C, SOLVE_BLOCKS)
        base = self.C if full else self.solve_coords
        if not self._subset_fits(len(idx), base.d, deadline):
            return floor, False
        sub = subset(base, idx)
        deadline = _sooner(sub, K, deadline)
        left = min(_budget.span(SOLVE_SECONDS), deadline - _budget.now())
        if left <= 0:
            return floor, False
        if sub.d == 0:
            if full:
                self._offer(idx[:K])
            return max(floor, 0.0), True
        kept, bound, _, outcome = branch_and_bound(
            sub, K, peel(sub, K, deadline=deadline), time_limit=left, mip_gap=1e-9,
            give_up_weak=False, floor=floor, cutoff=best)
        self._offer(idx[kept])
        return max(bound, floor), outcome == "optimal"

    def _offer(self, members: np.ndarray) -> float:
        """The size of the set `members`, kept in `self.kept` if it is the best one seen."""
        mask = np.zeros(self.C.n, bool)
        mask[members] = True
        size = self.C.size(mask)
        if size < self.kept_size:
            self.kept, self.kept_size = mask, size
        return size

