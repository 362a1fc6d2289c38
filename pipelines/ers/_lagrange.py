"""The Lagrangian of the cardinality row: a parametric min cut with nested solutions.

Dropping `sum b >= K` into the objective with multiplier lam leaves min f(S) - lam |S| over
closed sets of the rank formulation (kept trajectory => its rank links), a max-weight closure,
i.e. one s-t min cut. The dual function L(lam) = offset + lam K + min(...) is concave and
piecewise linear; its maximum equals the LP relaxation's bound, and the minimal minimisers
S(lam) grow with lam, each an exact optimum for its own size |S(lam)|.
"""

from __future__ import annotations

import maxflow
import numpy as np

from pipelines.ers._coords import Coords
from pipelines.ers._rank_milp import RankModel, build


class Lagrangian:
    """Min cuts of one rank model; forbidden / forced trajectories fixed by column bounds."""

    def __init__(self, C: Coords, K: int, *, forbidden: np.ndarray | None = None,
                 forced: np.ndarray | None = None, model: RankModel | None = None):
        self.C = C
        self.K = K
        m = model if model is not None else build(C, K, window_rows=False)
        self.model = m
        n = C.n
        self.n = n
        lo = m.col_lo[:n].copy()
        up = m.col_up[:n].copy()
        if forbidden is not None:
            up[forbidden] = 0.0
            lo[forbidden] = 0.0
        if forced is not None:
            lo[forced & (up > 0)] = 1.0
        self.fixed_in = lo > 0.5
        self.fixed_out = up < 0.5
        self.free = ~self.fixed_in & ~self.fixed_out
        # two-entry rows of the model are implications x - y <= 0: edge x -> y, infinite
        rows = len(m.row_lo) - 1  # last row is the cardinality row
        a = m.index[: 2 * rows : 2]
        b = m.index[1 : 2 * rows : 2]
        self.big = float(m.cost.sum() + 1.0) * 4.0 + 1.0
        self.edges = (a.astype(np.int32), b.astype(np.int32))
        self.cost = m.cost
        self.n_col = m.n_col

    def _graph(self):
        g = maxflow.Graph[float](self.n_col, len(self.edges[0]))
        g.add_nodes(self.n_col)
        a, b = self.edges
        g.add_edges(a, b, np.full(len(a), self.big), np.zeros(len(a)))
        return g

    def cut(self, lam: float) -> tuple[float, np.ndarray, np.ndarray]:
        """(value of min f(S) - lam|S| incl. offset, kept mask, column selection)."""
        g = self._graph()
        n = self.n
        src = np.zeros(self.n_col)
        snk = self.cost.copy()
        src[:n][self.free] = lam
        src[:n][self.fixed_in] = self.big
        snk[:n][self.fixed_out] = self.big
        nodes = np.arange(self.n_col, dtype=np.int32)
        g.add_grid_tedges(nodes, src, snk)
        g.maxflow()
        sel = ~g.get_grid_segments(nodes)
        kept = sel[:n].copy()
        value = self.model.offset + float(self.cost[sel].sum()) - lam * float(kept.sum())
        return value, kept, sel

    def dual(self, *, lam_hint: float | None = None, max_iter: int = 60):
        """Maximise L over lam. Returns (bound, lam, S_below, S_above): the nested cut sets
        either side of the optimal multiplier (|S_below| <= K <= |S_above|)."""
        K = self.K
        v0, s_lo, _ = self.cut(0.0)
        f_lo, n_lo = v0, int(s_lo.sum())
        if n_lo >= K:
            return v0, 0.0, s_lo, s_lo
        lam_hi = self.big / 8.0
        vh, s_hi, _ = self.cut(lam_hi)
        n_hi = int(s_hi.sum())
        f_hi = vh + lam_hi * n_hi
        if n_hi < K:  # infeasible under the fixings
            return np.inf, lam_hi, s_hi, s_hi
        f_lo = v0  # at lam = 0 the value is f(S_lo)
        best = (-np.inf, 0.0)
        for _ in range(max_iter):
            if n_hi == n_lo:
                break
            lam = (f_hi - f_lo) / (n_hi - n_lo)
            v, s, _ = self.cut(lam)
            ns = int(s.sum())
            fs = v + lam * ns
            L = v + lam * K
            if L > best[0]:
                best = (L, lam)
            line = f_lo - lam * n_lo + lam * K  # both lines meet here
            if v >= f_lo - lam * n_lo - 1e-12 * max(1.0, abs(line)):
                break
            if ns >= K:
                s_hi, f_hi, n_hi = s, fs, ns
                if ns == K:
                    break
            else:
                s_lo, f_lo, n_lo = s, fs, ns
        return best[0], best[1], s_lo, s_hi
