"""Rank positions merged in groups: what a coarser rank model would buy the block dual
(session 14, tried and not kept; docs/benchmarks-solver.md).

The rank model pays, per coordinate and side, the gap between consecutive sorted values up to
the kept extreme. Here g consecutive gaps share one column, and a kept trajectory forces only
the groups wholly inside its rank: a relaxation (a true solution pays at least what its fully
forced groups cost), so its Lagrangian is still a lower bound, with a graph of about
2k + 4k/g elements per coordinate instead of 6k (k = N - K).

    python benchmarks/grouped_ranks.py --windows W --mode lane_keep --k 21509 --specs 5/1,12/8
    python benchmarks/grouped_ranks.py --check      # the bound against brute force, small N

`--specs B/g,...`: B blocks per component, groups of g ranks (g = 1 is the shipped model).
Each prints the dual's bound, its graph's elements, its cuts and their seconds.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]

from pipelines.ers._boxes import _block_coords  # noqa: E402
from pipelines.ers._coords import make_coords  # noqa: E402
from pipelines.ers._lagrange import CutEngine, dual  # noqa: E402
from pipelines.ers.instances import lane_keeping  # noqa: E402


def grouped_model(C, K: int, g: int) -> SimpleNamespace:
    """The rank model's graph (what `CutEngine` reads of a model) with ranks in groups of g."""
    n, d = C.n, C.d
    k = n - K
    S, c, order = C.S, C.c, C.order
    m = -(-k // g)  # groups per side
    base = n + np.arange(d) * 2 * m
    top0, bot0 = base, base + m
    cost = np.zeros(n + 2 * m * d)
    gaps = np.diff(S, axis=1) * c[:, None]
    pad = np.zeros((d, m * g - k))
    for arr, start in ((gaps[:, K - 1:], top0), (gaps[:, :k][:, ::-1], bot0)):  # inner first
        cost[(start[:, None] + np.arange(m)[None, :]).ravel()] = \
            np.concatenate([arr, pad], axis=1).reshape(d, m, g).sum(axis=2).ravel()
    src, dst = [], []
    for ranks, start, j in ((np.arange(K, n), top0, (np.arange(K, n) - K + 1) // g - 1),
                            (np.arange(k), bot0, (k - np.arange(k)) // g - 1)):
        ok = j >= 0  # a trajectory forces its outermost group wholly inside its rank
        src.append(order[:, ranks][:, ok].ravel())
        dst.append((start[:, None] + j[ok][None, :]).ravel())
    col_lo = np.zeros(len(cost))
    edge = np.zeros(n, bool)
    edge[np.concatenate(src)] = True
    col_lo[:n][~edge] = 1.0  # no arc: never widens the tube, kept
    q = np.arange(m - 1)
    for start in (top0, bot0):  # an outer group implies the inner one
        src.append((start[:, None] + q[None, :] + 1).ravel())
        dst.append((start[:, None] + q[None, :]).ravel())
    a, b = np.concatenate(src), np.concatenate(dst)
    index = np.empty(2 * len(a), dtype=np.int32)
    index[0::2], index[1::2] = a, b
    return SimpleNamespace(n_col=len(cost), cost=cost, col_lo=col_lo,
                           index=np.concatenate([index, np.arange(n, dtype=np.int32)]),
                           row_lo=np.zeros(len(a) + 1),
                           offset=float(((S[:, K - 1] - S[:, k]) * c).sum()))


def root_dual(C, K: int, g: int) -> tuple[float, CutEngine]:
    engine = CutEngine(C, K, model=grouped_model(C, K, g))
    none = np.zeros(C.n, bool)
    return dual(engine, none, none)[0], engine


def check(trials: int = 60) -> None:
    """Every bound at most the brute-force optimum; g = 1 equal to the shipped model's dual."""
    bad = 0
    for trial in range(trials):
        rng = np.random.default_rng(trial)
        n, T = int(rng.integers(5, 10)), int(rng.integers(2, 4))
        C = make_coords(lane_keeping(n, T, seed=trial), 0.1, (1.0, 1.0))
        none = np.zeros(n, bool)
        for K in range(2, n):
            best = min(C.size(np.isin(np.arange(n), s))
                       for s in itertools.combinations(range(n), K))
            shipped = dual(CutEngine(C, K), none, none)[0]
            for g in (1, 2, 3, 5):
                b = root_dual(C, K, g)[0]
                bad += b > best + 1e-9 or (g == 1 and abs(b - shipped) > 1e-6)
    print(f"{trials} instances, every K: {bad} bounds above the optimum or off the shipped dual")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--windows", help="an ers segment windows table")
    p.add_argument("--mode", default="lane_keep")
    p.add_argument("--k", type=int, help="trajectories kept (K), as in the sets' n_kept")
    p.add_argument("--specs", default="5/1,5/8,10/8", help="B/g,...")
    p.add_argument("--check", action="store_true")
    a = p.parse_args()
    if a.check:
        check()
        return
    from cut_times import _windows  # (benchmarks/: the windows as `ers fit` places them)

    X, dt = _windows(a.windows, a.mode, "auto")
    C = make_coords(X, dt, (1.0, 1.0))
    for spec in a.specs.split(","):
        blocks, g = (int(v) for v in spec.split("/"))
        on = _block_coords(C, blocks) if 2 * blocks < C.d else C
        t = time.perf_counter()
        bound, engine = root_dual(on, a.k, g)
        print(f"{blocks} blocks per component, groups of {g}: bound {bound:.4f}, "
              f"{engine.elements} elements, {engine.cuts} cuts, "
              f"{time.perf_counter() - t:.1f} s", flush=True)


if __name__ == "__main__":
    main()
