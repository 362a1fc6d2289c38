"""The problem as the solvers see it: N points in D weighted coordinates, sorted once.

Step 0 is zero for every trajectory and coordinates of zero weight or zero spread never change
the size, so they are dropped. What remains is min sum_d c_d (max_S v_d - min_S v_d).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipelines.ers import _budget


SORT_COST = 20  # array elements touched per element sorted (a column sort and its ranks)
# wall seconds per element of `subset` (sorts, ranks), pessimistic: 93,000 x 20 block sums
# took 1.5 s on the loaded machine (load 6.7 on 2 cores)
SORT_SECONDS = 1e-6
STABLE_UP_TO = 20_000


@dataclass
class Coords:
    V: np.ndarray  # (N, D) values
    c: np.ndarray  # (D,) cost of one unit of width
    order: np.ndarray  # (D, N) trajectory index by ascending value
    S: np.ndarray  # (D, N) sorted values
    rank: np.ndarray  # (N, D) position of trajectory i in coordinate d's order (0-based)
    comp: np.ndarray | None = None  # (D,) 0 for x, 1 for y
    step: np.ndarray | None = None  # (D,) time step of the coordinate

    @property
    def n(self) -> int:
        return self.V.shape[0]

    @property
    def d(self) -> int:
        return self.V.shape[1]

    def size(self, kept: np.ndarray) -> float:
        """Tube size of a kept mask (the objective, without the coordinates dropped as inert)."""
        sub = self.V[kept]
        return float(((sub.max(axis=0) - sub.min(axis=0)) * self.c).sum())


def make_coords(X: np.ndarray, dt: float, weights: tuple[float, float]) -> Coords:
    n = X.shape[0]
    w = np.asarray(weights, dtype=np.float64)
    V = X[:, 1:, :].reshape(n, -1)
    c = np.tile(w * dt, X.shape[1] - 1)
    comp = np.tile(np.array([0, 1]), X.shape[1] - 1)
    step = np.repeat(np.arange(1, X.shape[1]), 2)
    live = (c > 0) & (V.max(axis=0) > V.min(axis=0))
    V = np.ascontiguousarray(V[:, live])
    c = c[live]
    order, S, rank = _sort_columns(V)
    return Coords(V, c, order, S, rank, comp[live], step[live])


def _sort_columns(V: np.ndarray):
    """(order, S, rank) of each column of V, computed on rows of the transpose: a column sort
    of a C-ordered (N, D) array strides through memory (N=100k: 10.6 s loaded in place)."""
    n, d = V.shape
    VT = np.ascontiguousarray(V.T)
    # ties are ranked in input order up to STABLE_UP_TO rows; above, by introsort (3x faster
    # at 100k, and as repeatable: the same input gives the same order)
    order = np.argsort(VT, axis=1, kind="stable" if n <= STABLE_UP_TO else "quicksort")
    S = np.take_along_axis(VT, order, axis=1)
    rankT = np.empty((d, n), dtype=np.int64)
    np.put_along_axis(rankT, order, np.arange(n, dtype=np.int64)[None, :], axis=1)
    return order, S, np.ascontiguousarray(rankT.T)


def subset(C: Coords, idx: np.ndarray) -> Coords:
    """The problem restricted to trajectories `idx` (in that order), re-sorted; coordinates
    constant over them are dropped (they add nothing to any tube of theirs)."""
    V = C.V[idx]
    _budget.charge_elements(SORT_COST * V.size)
    live = V.max(axis=0) > V.min(axis=0) if len(idx) else np.zeros(C.d, bool)
    V = np.ascontiguousarray(V[:, live])
    order, S, rank = _sort_columns(V)
    comp = None if C.comp is None else C.comp[live]
    step = None if C.step is None else C.step[live]
    return Coords(V, C.c[live], order, S, rank, comp, step)
