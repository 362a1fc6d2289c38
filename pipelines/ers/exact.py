"""Exact solves: the rank MILP in HiGHS, warm-started by the heuristics, certified by its bound."""

from __future__ import annotations

import logging
import time

import highspy
import numpy as np

from pipelines.errors import SolverError
from pipelines.ers._coords import Coords
from pipelines.ers._highs import new_highs
from pipelines.ers._rank_milp import build, pass_to

log = logging.getLogger("ers")


def solve_rank_milp(C: Coords, K: int, incumbent: np.ndarray, *, time_limit: float,
                    mip_gap: float, seed: int = 0, forbidden: np.ndarray | None = None,
                    window_rows: bool = False) -> tuple[np.ndarray, float, int, bool]:
    """(kept, proven bound, nodes, finished) for min size with >= K kept.

    `incumbent` must be feasible (and inside the allowed region); it is the warm start and the
    answer whenever HiGHS finds nothing better before the time limit.
    """
    t0 = time.perf_counter()
    model = build(C, K, window_rows=window_rows, forbidden=forbidden)
    h = new_highs(time_limit=max(time_limit - (time.perf_counter() - t0), 1e-3),
                  mip_rel_gap=mip_gap, seed=seed)
    pass_to(h, model)
    sol = highspy.HighsSolution()
    sol.col_value = model.columns_for(C, incumbent)
    sol.value_valid = True
    h.setSolution(sol)
    status = h.run()
    if status == highspy.HighsStatus.kError:
        raise SolverError("HiGHS failed on the rank MILP")
    ms = h.getModelStatus()
    info = h.getInfo()
    nodes = int(info.mip_node_count)
    bound = float(info.mip_dual_bound)
    if not np.isfinite(bound):
        bound = -np.inf
    kept = incumbent
    x = np.asarray(h.getSolution().col_value)
    if x.size >= C.n:
        cand = x[: C.n] > 0.5
        if cand.sum() >= K and (forbidden is None or not (cand & forbidden).any()) \
                and C.size(cand) < C.size(incumbent):
            kept = cand
    finished = ms == highspy.HighsModelStatus.kOptimal
    log.debug("rank MILP K=%d: %s, %d nodes, %.2fs", K, ms, nodes, time.perf_counter() - t0)
    return kept, bound, nodes, finished
