"""Lower bounds on the optimal tube size that cost next to nothing.

The separable bound lets every coordinate choose its own K trajectories: the best window of K
consecutive sorted values. It is exact for one coordinate and strong when coordinates move
together, as the steps of smooth trajectories do.
"""

from __future__ import annotations

from pipelines.ers._coords import Coords


def separable_bound(C: Coords, K: int) -> float:
    if C.d == 0 or K <= 1:
        return 0.0
    S = C.S
    widths = S[:, K - 1:] - S[:, : C.n - K + 1]
    return float(widths.min(axis=1) @ C.c)
