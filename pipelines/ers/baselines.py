"""The paper's two ways of fitting a tube, kept as references to measure the exact solver against.

`paper_milp` is the big-M formulation of the paper's "Modeling Methodology" section, with its typo
fixed (alpha is the kept fraction, so `sum b_i >= ceil(alpha N)`); `leave_k_out` is the brute force
of its "Comparing Efficiency" section. Both are exact when they finish, which also makes them the
oracles the exact solver's tests and `ers bench` compare with.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import time

import highspy
import numpy as np

from pipelines.errors import SolverError, UsageError
from pipelines.ers._highs import new_highs
from pipelines.ers.problem import (
    Tube,
    check_trajectories,
    n_keep,
    relative_gap,
    tube_of,
    tube_size,
)

log = logging.getLogger("ers")

_INF = highspy.kHighsInf
_CHUNK_ENTRIES = 4_000_000  # gathered booleans per numpy chunk in leave_k_out (~4 MB)


def _keep_all(X: np.ndarray, dt: float, weights, *, bound: float, status: str, seconds: float,
              nodes: int, method: str) -> Tube:
    kept = np.ones(X.shape[0], dtype=bool)
    lower, upper = tube_of(X, kept)
    size = tube_size(lower, upper, dt, weights)
    bound = min(bound, size)
    return Tube(lower, upper, kept, size, bound, relative_gap(size, bound), status, seconds,
                nodes, method)


def _from_kept(X, kept, dt, weights, *, bound, status, seconds, nodes, method) -> Tube:
    lower, upper = tube_of(X, kept)
    size = tube_size(lower, upper, dt, weights)
    bound = min(bound, size)
    return Tube(lower, upper, kept, size, bound, relative_gap(size, bound), status, seconds,
                nodes, method)


def _coordinate_costs(X: np.ndarray, dt: float, weights) -> np.ndarray:
    """Cost of one metre of width per flattened (t, c) coordinate."""
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (2,) or not np.isfinite(w).all() or (w < 0).any():
        raise UsageError(f"weights must be two non-negative numbers, got {weights!r}")
    if not (dt > 0 and math.isfinite(dt)):
        raise UsageError(f"dt must be a positive number of seconds, got {dt!r}")
    return np.broadcast_to(dt * w, X.shape[1:]).reshape(-1)


# ---------------------------------------------------------------------------------------------
# the paper's big-M MILP


def paper_milp(X: np.ndarray, alpha: float, *, dt: float = 0.1,
               weights: tuple[float, float] = (1.0, 1.0), time_limit: float = 60.0,
               mip_gap: float = 1e-6) -> Tube:
    """Fit the tube with the paper's big-M formulation, as HiGHS solves it without help.

    Per coordinate d = (t, c) an upper bound u_d and lower bound l_d, per trajectory a binary b_i:
    `u_d - x_id >= (1 - b_i)(xmin_d - x_id)`, `l_d - x_id <= (1 - b_i)(xmax_d - x_id)`,
    `sum b_i >= ceil(alpha N)`, minimising the weighted Riemann sum of `u - l`. Coordinates where
    every trajectory agrees (the origin at t = 0) cannot change the size and are left out, as are
    rows whose binary coefficient is zero (they repeat a column bound); nothing else is added, so
    the timings are the formulation's own. The tube returned is recomputed from the kept set.
    """
    X = check_trajectories(X)
    costs = _coordinate_costs(X, dt, weights)
    n = X.shape[0]
    keep = n_keep(alpha, n)
    start = time.perf_counter()
    if keep == n:
        size = tube_size(*tube_of(X, np.ones(n, dtype=bool)), dt, weights)
        return _keep_all(X, dt, weights, bound=size, status="optimal",
                         seconds=time.perf_counter() - start, nodes=0, method="paper-milp")

    flat = X.reshape(n, -1)
    xmin, xmax = flat.min(axis=0), flat.max(axis=0)
    live = np.flatnonzero((xmax > xmin) & (costs > 0))
    d = live.size
    vals, lo, hi, cost = flat[:, live], xmin[live], xmax[live], costs[live]

    # columns: u (d), l (d), b (n)
    n_col = 2 * d + n
    col_cost = np.concatenate([cost, -cost, np.zeros(n)])
    col_lo = np.concatenate([lo, lo, np.zeros(n)])
    col_up = np.concatenate([hi, hi, np.ones(n)])
    integrality = np.concatenate([np.zeros(2 * d, dtype=np.int32), np.ones(n, dtype=np.int32)])

    # rows: u_d + (xmin_d - x_id) b_i >= xmin_d ; l_d + (xmax_d - x_id) b_i <= xmax_d
    up_coef = lo[None, :] - vals  # (n, d), <= 0
    low_coef = hi[None, :] - vals  # (n, d), >= 0
    ui, ud = np.nonzero(up_coef)
    li, ld = np.nonzero(low_coef)
    n_up, n_low = ui.size, li.size
    n_row = n_up + n_low + 1
    row_lo = np.concatenate([lo[ud], np.full(n_low, -_INF), [float(keep)]])
    row_up = np.concatenate([np.full(n_up, _INF), hi[ld], [_INF]])
    # row-wise: every big-M row holds its bound variable, then its binary
    index = np.empty(2 * (n_up + n_low) + n, dtype=np.int32)
    value = np.empty_like(index, dtype=np.float64)
    index[0:2 * n_up:2] = ud
    index[1:2 * n_up:2] = 2 * d + ui
    value[0:2 * n_up:2] = 1.0
    value[1:2 * n_up:2] = up_coef[ui, ud]
    off = 2 * n_up
    index[off:off + 2 * n_low:2] = d + ld
    index[off + 1:off + 2 * n_low:2] = 2 * d + li
    value[off:off + 2 * n_low:2] = 1.0
    value[off + 1:off + 2 * n_low:2] = low_coef[li, ld]
    off += 2 * n_low
    index[off:] = 2 * d + np.arange(n, dtype=np.int32)
    value[off:] = 1.0
    row_start = np.concatenate([np.arange(0, 2 * (n_up + n_low), 2), [off]]).astype(np.int32)

    remaining = time_limit - (time.perf_counter() - start)
    h = new_highs(time_limit=remaining, mip_rel_gap=mip_gap)
    status = h.passModel(n_col, n_row, index.size, int(highspy.MatrixFormat.kRowwise),
                         int(highspy.ObjSense.kMinimize), 0.0, col_cost, col_lo, col_up,
                         row_lo, row_up, row_start, index, value, integrality)
    if status == highspy.HighsStatus.kError:
        raise SolverError("HiGHS refused the paper's MILP model")
    h.run()
    model_status = h.getModelStatus()
    info = h.getInfo()
    seconds = time.perf_counter() - start
    nodes = int(info.mip_node_count)
    bound = float(info.mip_dual_bound) if math.isfinite(info.mip_dual_bound) else 0.0
    if model_status == highspy.HighsModelStatus.kOptimal:
        tag = "optimal"
    elif model_status in (highspy.HighsModelStatus.kTimeLimit,
                          highspy.HighsModelStatus.kInterrupt):
        tag = "time_limit"
    else:
        raise SolverError(f"HiGHS ended the paper's MILP with status "
                          f"{h.modelStatusToString(model_status)}")
    has_incumbent = info.primal_solution_status == 2  # kSolutionStatusFeasible
    if not has_incumbent:
        log.info("paper-milp: no incumbent after %.1f s; keeping every trajectory", seconds)
        return _keep_all(X, dt, weights, bound=max(bound, 0.0), status="time_limit",
                         seconds=seconds, nodes=nodes, method="paper-milp")
    b = np.asarray(h.getSolution().col_value[2 * d:], dtype=np.float64)
    kept = b > 0.5
    if kept.sum() < keep:  # integrality tolerance left a binary just under 1/2: top up by value
        kept = np.zeros(n, dtype=bool)
        kept[np.argsort(-b, kind="stable")[:keep]] = True
    tube = _from_kept(X, kept, dt, weights, bound=max(bound, 0.0), status=tag, seconds=seconds,
                      nodes=nodes, method="paper-milp")
    if tag == "optimal" and tube.gap > mip_gap:
        # HiGHS is optimal up to its feasibility tolerance (1e-7): a big-M row may hold a kept
        # trajectory that far outside its bound, so the set recomputed here can exceed the bound
        log.info("paper-milp: HiGHS reports optimal, but the kept set's gap is %.3g",
                 tube.gap)
        tube = dataclasses.replace(tube, status="heuristic")
    return tube


# ---------------------------------------------------------------------------------------------
# the paper's leave-k-out brute force


def combinations_count(n: int, alpha: float) -> int:
    """How many subsets `leave_k_out` enumerates for n trajectories at this alpha."""
    return math.comb(n, n - n_keep(alpha, n))


def leave_k_out(X: np.ndarray, alpha: float, *, dt: float = 0.1,
                weights: tuple[float, float] = (1.0, 1.0),
                max_combinations: int = 5_000_000) -> Tube:
    """Try every way of rejecting k = N - ceil(alpha N) trajectories and keep the smallest tube.

    Exhaustive like the paper's baseline, but each subset is scored without touching all N
    trajectories: with k rejected, a coordinate's kept maximum is the first of its k+1 largest
    values whose owner is not rejected (likewise the minimum). Subsets are scored in numpy chunks
    in the order of `itertools.combinations`, so ties go to the first subset in that order.
    Refuses (UsageError) when there are more than `max_combinations` subsets.
    """
    X = check_trajectories(X)
    costs = _coordinate_costs(X, dt, weights)
    n = X.shape[0]
    k = n - n_keep(alpha, n)
    total = math.comb(n, k)
    if total > max_combinations:
        raise UsageError(f"leave-k-out would enumerate C({n}, {k}) = {total:,} subsets, more than "
                         f"max_combinations = {max_combinations:,}; use the exact method")
    start = time.perf_counter()
    if k == 0:
        size = tube_size(*tube_of(X, np.ones(n, dtype=bool)), dt, weights)
        return _keep_all(X, dt, weights, bound=size, status="optimal",
                         seconds=time.perf_counter() - start, nodes=0, method="leave-k-out")

    flat = X.reshape(n, -1)
    live = np.flatnonzero((flat.max(axis=0) > flat.min(axis=0)) & (costs > 0))
    vals, cost = flat[:, live], costs[live]
    order = np.argsort(vals, axis=0, kind="stable")  # (n, d) ascending
    top_idx = order[::-1][: k + 1].T  # (d, k+1): owners of the k+1 largest, descending
    bot_idx = order[: k + 1].T  # (d, k+1): owners of the k+1 smallest, ascending
    cols = np.arange(live.size)
    top_val = vals[top_idx, cols[:, None]]
    bot_val = vals[bot_idx, cols[:, None]]

    chunk = max(1, _CHUNK_ENTRIES // max(1, live.size * (k + 1)))
    combos = itertools.combinations(range(n), k)
    best_size, best_reject = math.inf, None
    rows = np.arange(chunk)
    while True:
        flat_ids = np.fromiter(itertools.chain.from_iterable(itertools.islice(combos, chunk)),
                               dtype=np.int32)
        if flat_ids.size == 0:
            break
        reject_sets = flat_ids.reshape(-1, k)
        m = reject_sets.shape[0]
        rejected = np.zeros((m, n), dtype=bool)
        rejected[rows[:m, None], reject_sets] = True
        # first non-rejected position in each coordinate's top/bottom list
        j_top = np.argmin(rejected[:, top_idx], axis=2)  # (m, d)
        j_bot = np.argmin(rejected[:, bot_idx], axis=2)
        width = (np.take_along_axis(top_val[None], j_top[..., None], axis=2)[..., 0]
                 - np.take_along_axis(bot_val[None], j_bot[..., None], axis=2)[..., 0])
        sizes = width @ cost
        i = int(np.argmin(sizes))
        if sizes[i] < best_size:
            best_size, best_reject = float(sizes[i]), reject_sets[i].copy()
    kept = np.ones(n, dtype=bool)
    kept[best_reject] = False
    seconds = time.perf_counter() - start
    log.debug("leave-k-out: %d subsets in %.2f s", total, seconds)
    lower, upper = tube_of(X, kept)
    size = tube_size(lower, upper, dt, weights)
    return Tube(lower, upper, kept, size, size, 0.0, "optimal", seconds, 0, "leave-k-out")
