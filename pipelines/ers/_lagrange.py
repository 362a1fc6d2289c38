"""The Lagrangian of the cardinality row: a parametric min cut with nested solutions.

Dropping `sum b >= K` into the objective with multiplier lam leaves min f(S) - lam |S| over
closed sets of the rank formulation (kept trajectory => its rank links), a max-weight closure,
i.e. one s-t min cut. The dual function L(lam) = offset + lam K + min(...) is concave and
piecewise linear; its maximum equals the LP relaxation's bound, and the minimal minimisers
S(lam) grow with lam, each an exact optimum for its own size |S(lam)|.

One graph serves every multiplier and every branch-and-bound node: lam and the fixings only
change the terminal capacities of the trajectory nodes, and Boykov-Kolmogorov max flow reuses
its search trees across such changes (Kohli and Torr's dynamic cuts), several times faster
than a fresh cut.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from pipelines.ers import _budget, _cutchild
from pipelines.ers._coords import Coords
from pipelines.ers._cutchild import CutStopped
from pipelines.ers._cutgraph import Graph, rounding_slack
from pipelines.ers._rank_milp import RankModel, build

log = logging.getLogger("ers.solver")

# Seconds per graph element (node or arc) of a first, fresh min cut at the root multiplier,
# measured (on a loaded machine) on generated and bundled-sample lane-keeping windows:
# 0.2-0.7 us up to 360k elements (N=1000), 0.4-0.8 us at 440-660k and 3.5-4.8 us at 0.9-1.3 M
# (N=3672, where the graph no longer fits in cache). Only used to decide whether a cut starts.
FIRST_CUT_RATE = ((2e5, 5e-7), (8e5, 1.5e-6), (np.inf, 6e-6))
BUILD_RATE = 3e-7  # seconds per graph element to build the rank model and its graph
# No graph larger than this is built: cut times grow faster than the graph and vary wildly
# (cells of ~15,000 of lane_keeping(20000, 50) at alpha 0.5, ~600k elements: 1.5 s, 10.6 s
# where 0.5 s was foreseen, and one solve ran 143 s past a 10 s limit), and a min cut can be
# neither interrupted nor foreseen well. 250k elements keep every graph the solver built on
# N <= 1000 and on the bundled sample's windows at alpha 0.9 (224k), with cuts of <= 1.3 s
MAX_ELEMENTS = 250_000
# ... except in the branch and bound at K >= BNB_FROM N, where the bound rises with the
# fineness of the block sums that fit and every cut runs in the cut server (killed at the
# wall-clock cap; push-relabel takes over a slow one). On the default dataset's 16,864
# lane-keeping windows under 4000 units it took alpha 0.9 / 0.8 / 0.6 from 0.47 / 0.82 / 6.4%
# to 0.03 / 0.29 / 1.9%. The box search's cells keep MAX_ELEMENTS: with 600k there, more cells
# are cut, each dearer, and alpha 0.3-0.1 widened (docs/benchmarks-solver.md, session 13)
BNB_MAX_ELEMENTS = 1_000_000
# First step of a dual from a multiplier hint: by a factor of FAR_STEP from one that may be far
# (a parent node's), of CLOSE_STEP from one known to be close (the last block-dual level's,
# or the block dual's for the branch and bound's root)
FAR_STEP = 2.0
CLOSE_STEP = 1.1
CUT_OVERHEAD = 0.02  # work units a cut is charged besides its graph (updates, checks)
# Graphs of at least this many elements are cut in a server process that is killed when the
# solve's wall-clock cap passes or a stop is requested. A cut's time cannot be foreseen: on a
# cell of 5,797 of 20,000 trajectories (221k elements) one took 13.6 s on a fresh graph (5.4 s
# with reused trees) where its engine's cuts had taken 0.1 s, and the solve ended 7.9 s past
# its 12 s limit. The server costs one fork per solving thread, the graph's arrays sent once
# (a build) and 0.2-0.4 ms per cut (median 0.39 ms over 96 cuts of lane keeping).
ISOLATE_FROM = 50_000


_RECENT: list[float] = []  # seconds per element of the last cuts of this process
_BUILDS: list[float] = []  # ... and of the last builds of a model and its graph
RECENT_CUTS = 8


def first_cut_seconds(elements: int) -> float:
    """A pessimistic guess of the first min cut's duration on a graph of that size: the
    measured rate of FIRST_CUT_RATE, or the slowest rate of the last RECENT_CUTS cuts when
    that is slower (on a loaded machine, load 15 on 2 cores, cells' first cuts of 250k elements
    took seconds where 0.4 s was foreseen, and solves ran 2-5 s past their limit)."""
    rate = next(r for limit, r in FIRST_CUT_RATE if elements < limit)
    if _RECENT:
        rate = max(rate, max(_RECENT))
    return elements * rate


def _observed(seconds: float, elements: int) -> None:
    if elements >= 10_000:  # small graphs' rates are overheads
        _RECENT.append(seconds / elements)
        del _RECENT[:-RECENT_CUTS]


def graph_elements(n: int, K: int, d: int) -> int:
    """Nodes and arcs of the rank model's graph: columns n + 2kd, implication and chain arcs
    about 4kd (k = n - K rejections)."""
    return n + 6 * (n - K) * d


def engine_fits(C: Coords, K: int, deadline: float | None,
                limit: int = MAX_ELEMENTS) -> bool:
    """Whether building a cut engine and its first cut can end before `deadline` (in
    `_budget.now()` units), on a graph of at most `limit` elements."""
    elements = graph_elements(C.n, K, C.d)
    if elements > limit:
        return False
    if deadline is None:
        return True
    build = elements * max([BUILD_RATE, *_BUILDS])
    return _budget.current().fits(deadline, build + first_cut_seconds(elements),
                                  _budget.cut_units(2 * elements))


class CutEngine:
    """Min cuts of one rank model under changing multiplier and fixings."""

    def __init__(self, C: Coords, K: int, model: RankModel | None = None,
                 reuse: bool = True):
        """`reuse=False`: every cut on a fresh graph. Reusing the search trees is several
        times faster while the multiplier moves little, but after large moves one cut on
        `heavy_tailed(20000, 50)` block sums (260k elements, fresh cuts 1 s) took 174 s."""
        started = time.perf_counter()
        self.reuse = reuse
        m = model if model is not None else build(C, K, window_rows=False)
        self.C, self.K, self.model = C, K, m
        self.n = n = C.n
        rows = len(m.row_lo) - 1  # two-entry rows are implications x - y <= 0: edge x -> y
        a = m.index[: 2 * rows : 2].astype(np.int32)
        b = m.index[1 : 2 * rows : 2].astype(np.int32)
        self.cost = m.cost
        self.big = float(m.cost.sum()) * 4.0 + 1.0
        self.always = m.col_lo[:n] > 0.5  # kept in every optimum (no rank link to pay for)
        self._edges = (a, b)
        self.cuts = 0
        self.rebuilds = 0
        # what the next cut may cost: the slowest so far or twice the last, whichever is more
        # (cut times vary several-fold with the multiplier and grow as it rises: 0.06, 0.4,
        # 0.8, 1.3 s on 3672 trajectories); before any cut, a pessimistic guess from the size
        self.elements = m.n_col + len(a)
        # what integer capacities may cost a bound; every bound of `dual` is lowered by it, so
        # it stays valid
        self.slack = rounding_slack(n, self.cost)
        _budget.current().charge(_budget.cut_units(self.elements))  # the build
        self.last_seconds = first_cut_seconds(self.elements)
        self.last_units = _budget.cut_units(self.elements)
        self._slowest = 0.0
        self.spent = False
        self._graph = self._remote = None
        if self.elements >= ISOLATE_FROM and _cutchild.available():
            try:
                self._remote = _cutchild.RemoteGraph(n, a, b, self.cost)
            except CutStopped:
                self.spent = True
            except ChildProcessError as died:
                log.warning("%s; cutting in this process", died)
        if self._remote is None and not self.spent:
            self._graph = Graph(n, a, b, self.cost)
        if model is None and self.elements >= 10_000:
            # the build is foreseen from the slowest recent one too (at load 23 the bundled
            # sample's alpha 0.9 solve ran 1.3 s past 5 s on a table rate)
            _BUILDS.append((time.perf_counter() - started) / self.elements)
            del _BUILDS[:-RECENT_CUTS]

    def cut(self, lam: float, forced: np.ndarray, forbidden: np.ndarray
            ) -> tuple[float, np.ndarray]:
        """(min over closed sets of offset + cost - lam |S|, the minimal minimiser's kept mask).

        Raises `CutStopped` when the solve's wall-clock cap passes or a stop is requested
        while the cut runs in the cut server (then and after, the engine is spent)."""
        if self.spent:
            raise CutStopped
        started = time.perf_counter()
        n = self.n
        want = np.full(n, float(lam))
        want[forced | self.always] = self.big
        want[forbidden] = 0.0
        if self._remote is not None:
            try:
                cost, kept, attempts = self._remote.cut(want, forbidden, self.reuse)
            except CutStopped:
                self._remote, self.spent = None, True
                raise
            except ChildProcessError as died:  # a cut in this process is still a cut
                log.warning("%s; cutting in this process", died)
                self._remote = None
                a, b = self._edges
                self._graph = Graph(n, a, b, self.cost)
                cost, kept, attempts = self._graph.cut(want, forbidden, False)
        else:
            cost, kept, attempts = self._graph.cut(want, forbidden, self.reuse)
        # one price per cut, whichever max flow answered and however often: its answer is the
        # same, so the units and every later step are too
        _budget.current().charge(_budget.cut_units(self.elements) + CUT_OVERHEAD)
        self.cuts += attempts
        self.rebuilds += attempts - 1
        value = self.model.offset + cost - lam * float(kept.sum())
        took = time.perf_counter() - started
        _observed(took, self.elements)
        self._slowest = max(self._slowest, took)
        self.last_seconds = max(self._slowest, 2.0 * took)
        return value, kept


def _toward(K: int, p, q, low: float, high: float) -> float:
    """The next multiplier while bracketing K: through the cut sizes of the last two cuts p
    and q, a little past K, within [low, high] (else the middle of that range).

    Steps of a fixed factor made cut sets jump by thousands of trajectories on the bundled
    sample (3672), and such a cut took 8.8 s after one of 1.2 s: a cut's cost follows how far
    its set moves from the last one, so small, aimed steps keep every cut predictable.
    """
    if p is None or p[2] == q[2] or p[0] == q[0]:
        return 0.5 * (low + high) if high < 2 * low else (low * high) ** 0.5
    slope = (p[2] - q[2]) / (p[0] - q[0])  # trajectories per unit of lambda
    aim = K + (K - q[2]) * 0.1 + (1 if q[2] < K else -1)  # overshoot K by a tenth of the way
    lam = q[0] + (aim - q[2]) / slope
    return float(min(max(lam, low), high))


class DeadlineReached(Exception):
    """The dual search ran out of time; `bound` is the best L(lam) seen (still a valid bound)."""

    def __init__(self, bound: float):
        super().__init__(bound)
        self.bound = bound


def dual(engine: CutEngine, forced: np.ndarray, forbidden: np.ndarray, *,
         lam_hint: float | None = None, enough: float = np.inf, max_iter: int = 60,
         deadline: float | None = None, hint_step: float = FAR_STEP,
         reuse_within: float | None = None):
    """Maximise L over lam under the fixings.

    Returns (bound, lam, S_below, S_above): the nested cut sets either side of the optimal
    multiplier (|S_below| <= K <= |S_above|); bound is +inf when the fixings are infeasible.
    The search stops as soon as a bound reaches `enough` (the node can be pruned). No cut
    starts that, at the pace of the last one, would end past `deadline` (a
    `_budget.now()` value): `DeadlineReached` then carries the best L(lam) found, which
    weak duality makes a valid lower bound. From `lam_hint` the first step is by the factor
    `hint_step` (down or up): a hint known to be close wants a small one, since a cut's
    time follows how far its set moves (on 100k trajectories, a halved multiplier moved the
    set from 90,184 to 80,467 members and the cut took 16 s after one of 3 s).
    `reuse_within`: the engine reuses its search trees only while the bracket's cut sets
    differ by at most this share of the trajectories (the last steps, where cuts of reused
    trees took 0.05-0.3 s on 100k trajectories against 1-3 s fresh), and cuts on a fresh
    graph before (where the set jumps by thousands, a reused cut took up to 174 s);
    None leaves the engine as it is.

    Every bound it gives, returned or carried, is lowered by the engine's `slack`, what the
    integer capacities of its max flows may cost (`_cutgraph.rounding_slack`).
    """
    try:
        bound, lam, s_lo, s_hi = _dual(engine, forced, forbidden, lam_hint=lam_hint,
                                       enough=enough + engine.slack, max_iter=max_iter,
                                       deadline=deadline, hint_step=hint_step,
                                       reuse_within=reuse_within)
    except DeadlineReached as stop:
        raise DeadlineReached(stop.bound - engine.slack) from None
    return bound - engine.slack, lam, s_lo, s_hi


def _dual(engine: CutEngine, forced: np.ndarray, forbidden: np.ndarray, *,
          lam_hint: float | None, enough: float, max_iter: int, deadline: float | None,
          hint_step: float, reuse_within: float | None):
    K = engine.K
    seen = [-np.inf]
    n_allowed = int((~forbidden).sum())
    if n_allowed < K:
        empty = np.zeros(engine.n, bool)
        return np.inf, 0.0, empty, empty

    def at(lam, narrow=False):
        if reuse_within is not None:
            engine.reuse = narrow
        # do not start a cut that the slowest one says would overrun: only cuts on large
        # graphs run where they can be stopped (ISOLATE_FROM)
        if deadline is not None and not _budget.current().fits(
                deadline, engine.last_seconds, engine.last_units):
            raise DeadlineReached(seen[0])
        try:
            v, s = engine.cut(lam, forced, forbidden)
        except CutStopped:
            raise DeadlineReached(seen[0]) from None
        ns = int(s.sum())
        seen[0] = max(seen[0], v + lam * K)
        return v, s, ns, v + lam * ns  # value, set, size, f(S) (model value of S)

    lo = hi = None
    if lam_hint is not None and lam_hint > 0:
        v, s, ns, fs = at(lam_hint)
        if ns == K or v + lam_hint * K >= enough:
            return v + lam_hint * K, lam_hint, s, s
        if ns > K:
            hi = (lam_hint, s, ns, fs)
        else:
            lo = (lam_hint, s, ns, fs)
    if lo is None:
        lam = 0.0 if hi is None else hi[0] / hint_step
        prev = None
        while True:
            v, s, ns, fs = at(lam)
            if ns <= K or lam == 0.0:
                break
            prev, hi = hi, (lam, s, ns, fs)
            lam = 0.0 if lam < 1e-9 else _toward(K, prev, hi, 0.25 * lam, 0.95 * lam)
        if ns >= K:  # even lam = 0 keeps K: the minimal closure is optimal
            return fs, lam, s, s
        lo = (lam, s, ns, fs)
    if hi is None:
        lam = max(lo[0] * (2.0 if lam_hint is None or lo[0] != lam_hint else hint_step), 1e-3)
        prev = None
        while True:
            v, s, ns, fs = at(lam)
            if ns >= K or lam >= engine.big:
                break
            prev, lo = lo, (lam, s, ns, fs)
            lam = min(_toward(K, prev, lo, 1.05 * lam, 4.0 * lam), engine.big)
        if ns < K:
            empty = np.zeros(engine.n, bool)
            return np.inf, lam, empty, empty
        if ns == K:
            return fs, lam, s, s
        hi = (lam, s, ns, fs)
    best = (-np.inf, lo[0])
    for _ in range(max_iter):
        (_, _, n_lo, f_lo), (_, _, n_hi, f_hi) = lo, hi
        lam = (f_hi - f_lo) / (n_hi - n_lo)
        line = f_lo + lam * (K - n_lo)
        v, s, ns, fs = at(lam, reuse_within is not None
                          and n_hi - n_lo <= reuse_within * engine.n)
        L = v + lam * K
        if L > best[0]:
            best = (L, lam)
        if ns == K or L >= enough:
            return L, lam, s, s
        if L >= line - 1e-12 * max(1.0, abs(line)):
            break
        if ns > K:
            hi = (lam, s, ns, fs)
        else:
            lo = (lam, s, ns, fs)
    return best[0], best[1], lo[1], hi[1]
