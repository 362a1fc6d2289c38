"""The rank formulation of the ERS problem as arrays for HiGHS' flat `passModel`.

Per coordinate, sorted values s_0 <= ... <= s_{N-1} and gaps g_p = s_{p+1} - s_p. With k = N - K
rejected the kept maximum is at least s_{K-1}, so only u_p = [max >= s_{p+1}] for p >= K-1 and
l_p = [min <= s_p] for p <= k-1 carry variables; the width is s_{K-1} - s_k + sum g u + sum g l.
Kept i of rank r forces u_{r-1} (r >= K) and l_r (r < k); chains make u, l monotone. The
window rows u_p + l_{p+1-K} >= 1 say that the kept set cannot fit between two ranks fewer than
K apart: they make the LP relaxation at least as strong as the separable bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipelines.ers._coords import Coords


@dataclass
class RankModel:
    n_col: int
    cost: np.ndarray
    col_lo: np.ndarray
    col_up: np.ndarray
    integrality: np.ndarray
    row_lo: np.ndarray
    row_up: np.ndarray
    start: np.ndarray
    index: np.ndarray
    value: np.ndarray
    offset: float
    n_traj: int
    u0: np.ndarray  # (D,) column of u_{K-1} per coordinate
    l0: np.ndarray  # (D,) column of l_0 per coordinate

    @property
    def n_row(self) -> int:
        return len(self.row_lo)

    def columns_for(self, C: Coords, kept: np.ndarray) -> np.ndarray:
        """Column values (b, u, l) that represent the kept mask exactly: a warm start."""
        x = np.zeros(self.n_col)
        x[: self.n_traj] = kept
        k = C.n - int(self.K)
        idx = np.flatnonzero(kept)
        if k > 0:
            top = C.rank[idx].max(axis=0)  # (D,) rank of the kept max
            bot = C.rank[idx].min(axis=0)
            p = np.arange(k)
            # u_p for p = K-1 + q is 1 iff top >= p + 1
            x[self.u0[:, None] + p[None, :]] = (top[:, None] >= (self.K + p)[None, :])
            x[self.l0[:, None] + p[None, :]] = (bot[:, None] <= p[None, :])
        return x

    K: int = 0


def build(C: Coords, K: int, *, window_rows: bool = True,
          forbidden: np.ndarray | None = None, forced: np.ndarray | None = None) -> RankModel:
    n, d = C.n, C.d
    k = n - K
    S, c, order = C.S, C.c, C.order
    offset = float(((S[:, K - 1] - S[:, k]) * c).sum()) if d else 0.0
    # column layout: b (n), then per coordinate u_{K-1..n-2} (k cols), l_{0..k-1} (k cols)
    base = n + np.arange(d) * 2 * k
    u0 = base
    l0 = base + k
    n_col = n + 2 * k * d
    cost = np.zeros(n_col)
    if k > 0 and d:
        gaps = np.diff(S, axis=1)  # (d, n-1)
        cost_u = gaps[:, K - 1:] * c[:, None]
        cost_l = gaps[:, :k] * c[:, None]
        for arr, start in ((cost_u, u0), (cost_l, l0)):
            cost[(start[:, None] + np.arange(k)[None, :]).ravel()] = arr.ravel()
    col_lo = np.zeros(n_col)
    col_up = np.ones(n_col)
    integrality = np.zeros(n_col, dtype=np.int32)
    integrality[:n] = 1
    # Trajectories in no coordinate's top k or bottom k never widen the tube: keep them.
    if k > 0 and d:
        edge = np.zeros(n, dtype=bool)
        edge[order[:, K:].ravel()] = True
        edge[order[:, :k].ravel()] = True
        col_lo[:n][~edge] = 1.0
    else:
        col_lo[:n] = 1.0
    if forced is not None:
        col_lo[:n][forced] = 1.0
    if forbidden is not None:
        col_up[:n][forbidden] = 0.0
        col_lo[:n][forbidden] = 0.0

    r1, v1, r2, v2, lo, up = [], [], [], [], [], []

    def rows(a, b, va, vb, rlo, rup):
        r1.append(a.ravel())
        r2.append(b.ravel())
        m = a.size
        v1.append(np.full(m, va))
        v2.append(np.full(m, vb))
        lo.append(np.full(m, rlo))
        up.append(np.full(m, rup))

    if k > 0 and d:
        # implications: b_i <= u_{r-1} for r >= K; b_i <= l_r for r <= k-1
        ranks_top = np.arange(K, n)
        rows(order[:, K:], u0[:, None] + (ranks_top - 1 - (K - 1))[None, :], 1.0, -1.0,
             -np.inf, 0.0)
        rows(order[:, :k], l0[:, None] + np.arange(k)[None, :], 1.0, -1.0, -np.inf, 0.0)
        if k > 1:
            q = np.arange(k - 1)
            # u_{p+1} <= u_p ; l_p <= l_{p+1}
            rows(u0[:, None] + q[None, :] + 1, u0[:, None] + q[None, :], 1.0, -1.0, -np.inf, 0.0)
            rows(l0[:, None] + q[None, :], l0[:, None] + q[None, :] + 1, 1.0, -1.0, -np.inf, 0.0)
        if window_rows:
            # u_p + l_{p+1-K} >= 1 for p = K-1 .. n-2  ->  q = p-(K-1), l index q
            q = np.arange(k)
            rows(u0[:, None] + q[None, :], l0[:, None] + q[None, :], 1.0, 1.0, 1.0, np.inf)
    if r1:
        a1 = np.concatenate(r1)
        a2 = np.concatenate(r2)
        m = len(a1)
        index = np.empty(2 * m, dtype=np.int32)
        index[0::2] = a1
        index[1::2] = a2
        value = np.empty(2 * m)
        value[0::2] = np.concatenate(v1)
        value[1::2] = np.concatenate(v2)
        row_lo = np.concatenate(lo)
        row_up = np.concatenate(up)
    else:
        m = 0
        index = np.empty(0, dtype=np.int32)
        value = np.empty(0)
        row_lo = np.empty(0)
        row_up = np.empty(0)
    # cardinality row
    index = np.concatenate([index, np.arange(n, dtype=np.int32)])
    value = np.concatenate([value, np.ones(n)])
    row_lo = np.append(row_lo, float(K))
    row_up = np.append(row_up, np.inf)
    start = np.append(np.arange(0, 2 * m, 2), 2 * m).astype(np.int32)
    model = RankModel(n_col, cost, col_lo, col_up, integrality, row_lo, row_up, start, index,
                      value, offset, n, u0, l0)
    model.K = K
    return model


def pass_to(h, model: RankModel) -> None:
    import highspy

    h.passModel(model.n_col, model.n_row, len(model.index), int(highspy.MatrixFormat.kRowwise),
                int(highspy.ObjSense.kMinimize), model.offset, model.cost, model.col_lo, model.col_up,
                model.row_lo, model.row_up, model.start, model.index, model.value,
                model.integrality)
