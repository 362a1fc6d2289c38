"""Where the small-alpha gaps come from: three screens on one mode's windows against a sets
table fitted on them (issue 15, session 15; docs/benchmarks-solver.md, "Small alpha, screened").

    python benchmarks/small_alpha.py --windows W --sets S --alphas 0.4,0.2,0.1 --blocks 1,2,3
    python benchmarks/small_alpha.py --windows W --sets S --anchors 300
    python benchmarks/small_alpha.py --windows W --sets S --balls

- `--blocks B,...`: the block-sum projection with B blocks per component (the box search's
  levels) solved as a problem of its own (`fit_tube` on the sums, `--work-limit` units). Its
  optimum lies between the bound and the set printed, and no bound from that projection can
  pass it; the set's real size, after swaps, says whether it is a better incumbent.
- `--anchors A`: for A seeded anchors, the K windows nearest in weighted L1 and their tube,
  then swap search from the five best: does another start beat the solver's set?
- `--balls`: how many windows lie within the set's size of an anchor (weighted L1): a kept
  pair is never farther apart than the tube's size, so a ball under 1.5 K would make every
  anchor's problem one with few rejections, where the Lagrangian is strong.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import polars as pl

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]

from cut_times import _windows  # noqa: E402

from pipelines.ers import fit_tube  # noqa: E402
from pipelines.ers._boxes import _block_coords  # noqa: E402
from pipelines.ers._coords import make_coords  # noqa: E402
from pipelines.ers.heuristics import swap_search  # noqa: E402
from pipelines.ers.problem import n_keep  # noqa: E402


def projection(C, per_comp: int) -> np.ndarray:
    """The block sums as trajectories (N, B + 1, 2), dt = 1 and unit weights: their tube size
    is the projection's objective."""
    B = _block_coords(C, per_comp)
    xs, ys = B.V[:, B.comp == 0], B.V[:, B.comp == 1]
    Y = np.zeros((C.n, max(xs.shape[1], ys.shape[1]) + 1, 2))
    Y[:, 1:xs.shape[1] + 1, 0] = xs
    Y[:, 1:ys.shape[1] + 1, 1] = ys
    return Y


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--windows", required=True, help="an ers segment windows table")
    p.add_argument("--sets", required=True, help="an ers fit sets folder of those windows")
    p.add_argument("--mode", default="lane_keep")
    p.add_argument("--condition", default="auto")
    p.add_argument("--alphas", default="0.4,0.2,0.1")
    p.add_argument("--blocks", default=None, help="blocks per component, e.g. 1,2,3")
    p.add_argument("--work-limit", type=float, default=8000)
    p.add_argument("--anchors", type=int, default=0)
    p.add_argument("--balls", action="store_true")
    a = p.parse_args(argv)
    X, dt = _windows(a.windows, a.mode, a.condition)
    sets = pl.read_parquet(Path(a.sets) / "sets.parquet").filter(pl.col("mode") == a.mode)
    w = sets.row(0, named=True)
    C = make_coords(X, dt, (w["weights_x"], w["weights_y"]))
    alphas = [float(x) for x in a.alphas.split(",")]
    rows = {r["alpha"]: r for r in sets.iter_rows(named=True)}
    for alpha in alphas:
        r = rows[alpha]
        K = n_keep(alpha, C.n)
        print(f"alpha {alpha} (K {K}): set {r['objective']:.4f}, bound {r['bound']:.4f}, "
              f"gap {r['gap']:.1%}", flush=True)
        for per in ([int(b) for b in a.blocks.split(",")] if a.blocks else []):
            t = time.perf_counter()
            tube = fit_tube(projection(C, per), alpha, dt=1.0, work_limit=a.work_limit,
                            time_limit=600.0)
            kept = np.asarray(tube.kept, dtype=bool)
            print(f"  {per} block(s) per component: projection optimum in [{tube.bound:.4f}, "
                  f"{tube.objective:.4f}] ({tube.status}, {time.perf_counter() - t:.1f} s); "
                  f"its set measures {C.size(kept):.4f}, "
                  f"{C.size(swap_search(C, kept)):.4f} after swaps", flush=True)
        rng = np.random.default_rng(0)
        anchors = rng.choice(C.n, size=min(C.n, max(a.anchors, 300 if a.balls else 0)),
                             replace=False)
        if a.anchors:
            t = time.perf_counter()
            tried = []
            for i in anchors[:a.anchors]:
                d = np.abs(C.V - C.V[i]) @ C.c
                m = np.zeros(C.n, dtype=bool)
                m[np.argpartition(d, K - 1)[:K]] = True
                tried.append((C.size(m), m))
            tried.sort(key=lambda x: x[0])
            swapped = min(C.size(swap_search(C, m)) for _, m in tried[:5])
            print(f"  {a.anchors} anchors: best nearest-K tube {tried[0][0]:.4f}, "
                  f"{swapped:.4f} after swaps ({time.perf_counter() - t:.1f} s)", flush=True)
        if a.balls:
            sizes = np.array([int(((np.abs(C.V - C.V[i]) @ C.c) <= r["objective"]).sum())
                              for i in anchors])
            q = np.quantile(sizes / K, [0.1, 0.5, 0.9])
            print(f"  windows within the set's size of an anchor, in K: 10% {q[0]:.2f}, "
                  f"median {q[1]:.2f}, 90% {q[2]:.2f}", flush=True)


if __name__ == "__main__":
    main()
