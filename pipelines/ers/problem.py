"""The ERS problem: trajectories in, a tube and its certificate out.

Given N trajectories of one mode (array N x (T+1) x 2, ego frame, all starting at the origin),
weights (w_x, w_y) and alpha, keep a set S with |S| >= ceil(alpha N) minimising the tube size
`sum_t dt * sum_c w_c * (max_{i in S} X[i,t,c] - min_{i in S} X[i,t,c])`. Every method returns a
`Tube` carrying the size it reached, a proven lower bound on the optimum and their relative gap,
so a caller can always tell how far from optimal a set may be.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipelines.errors import InputError, UsageError

ORIGIN_TOLERANCE = 1e-6  # metres; trajectories must start at the ego-frame origin


@dataclass(frozen=True)
class Tube:
    """A fitted set: per-step boxes plus what the solver can prove about them."""

    lower: np.ndarray  # (T+1, 2): lower_x, lower_y per step
    upper: np.ndarray  # (T+1, 2)
    kept: np.ndarray  # (N,) bool, the trajectories inside the tube
    objective: float  # size of the tube
    bound: float  # proven lower bound on the optimal size at this alpha
    gap: float  # (objective - bound) / objective, 0 when objective is 0
    status: str  # one of contracts.STATUSES: optimal | time_limit | work_limit | heuristic
    seconds: float
    nodes: int
    method: str

    @property
    def n_kept(self) -> int:
        return int(self.kept.sum())


def n_keep(alpha: float, n: int) -> int:
    """Trajectories the set must contain: ceil(alpha * n), robust to float noise (0.7*10)."""
    if not 0.0 < alpha <= 1.0:
        raise UsageError(f"alpha must be in (0, 1], got {alpha}")
    return max(1, min(n, math.ceil(alpha * n - 1e-9)))


#: a gap this small in absolute terms (tube-size units, m*s) is no gap: a set of identical
#: trajectories up to rounding has size ~1e-27 against a bound of 0, which is 100% relative
ABSOLUTE_GAP_TOLERANCE = 1e-12


def relative_gap(objective: float, bound: float) -> float:
    if objective - bound <= ABSOLUTE_GAP_TOLERANCE or objective <= 0.0:
        return 0.0
    return max(0.0, (objective - bound) / objective)


def check_trajectories(X: np.ndarray, source: str = "<trajectories>") -> np.ndarray:
    """Return X as float64 (N, T+1, 2) or refuse it with the first offending trajectory named."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 3 or X.shape[2] != 2:
        raise InputError(f"trajectories must have shape (N, T+1, 2), got {X.shape}", file=source)
    if X.shape[0] == 0:
        raise InputError("no trajectories", file=source)
    if X.shape[1] < 2:
        raise InputError("trajectories need at least 2 steps", file=source)
    bad = ~np.isfinite(X).all(axis=(1, 2))
    if bad.any():
        raise InputError(f"trajectory {int(np.argmax(bad))} holds NaN or infinite values",
                         file=source)
    off = np.abs(X[:, 0, :]).max(axis=1) > ORIGIN_TOLERANCE
    if off.any():
        i = int(np.argmax(off))
        raise InputError(f"trajectory {i} does not start at the origin "
                         f"(starts at {X[i, 0, 0]:.3g}, {X[i, 0, 1]:.3g})", file=source)
    return X


def tube_of(X: np.ndarray, kept: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pointwise min and max over the kept trajectories: the tube a kept set defines."""
    sub = X[kept]
    return sub.min(axis=0), sub.max(axis=0)


def tube_size(lower: np.ndarray, upper: np.ndarray, dt: float,
              weights: tuple[float, float] = (1.0, 1.0)) -> float:
    """The paper's lambda: Riemann sum over steps of the weighted box widths (docs/solver.md)."""
    w = np.asarray(weights, dtype=np.float64)
    return float(dt * ((upper - lower) * w).sum())
