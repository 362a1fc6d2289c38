"""Lower bounds on the optimal tube size that cost next to nothing.

The separable bound lets every coordinate choose its own K trajectories: the best window of K
consecutive sorted values. It is exact for one coordinate and strong when coordinates move
together, as the steps of smooth trajectories do.
"""

from __future__ import annotations

import numpy as np

from pipelines.ers._coords import Coords


def separable_bound(C: Coords, K: int) -> float:
    if C.d == 0 or K <= 1:
        return 0.0
    S = C.S
    widths = S[:, K - 1:] - S[:, : C.n - K + 1]
    return float(widths.min(axis=1) @ C.c)


def lagrangian_bound(C: Coords, K: int) -> float:
    """The rank formulation's LP bound, by parametric min cut (strong for K >= N/2)."""
    from pipelines.ers._lagrange import CutEngine, dual

    if K >= C.n or C.d == 0:
        return 0.0
    none = np.zeros(C.n, bool)
    return float(dual(CutEngine(C, K), none, none)[0])
