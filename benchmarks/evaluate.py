"""Time `pipelines.evaluate.evaluate` at the issue's scale: 100k test windows x 10 alphas x 50 steps.

Synthetic lane-keeping / lane-changing windows (constant acceleration plus a smooth lateral move)
and sets from pointwise min/max over nested subsets of the training windows: the evaluation cost
does not depend on how the sets were fitted. Figures go to docs/benchmarks-evaluate.md.

    /work/venv/bin/python benchmarks/evaluate.py [--n-test 100000] [--n-train 2000] [--draws N]
        [--baseline-windows N] [--repeat R]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import polars as pl

from pipelines import config
from pipelines.evaluate import evaluate


def synthetic_windows(n_train: int, n_test: int, steps: int, dt: float, seed: int) -> pl.DataFrame:
    rng = np.random.default_rng(seed)
    n = 2 * n_train + n_test
    t = np.arange(steps + 1) * dt
    mode = np.where(np.arange(n) % 2 == 0, "lane_keep", "lane_change")
    split = np.where(np.arange(n) < 2 * n_train, "train", "test")
    v0 = rng.uniform(12.0, 22.0, n)
    acc = rng.normal(0.0, 0.6, n)
    lat = np.where(mode == "lane_change", rng.choice([-3.5, 3.5], n), 0.0) + rng.normal(0, 0.3, n)
    u = t / t[-1]
    x = v0[:, None] * t + 0.5 * acc[:, None] * t ** 2
    y = lat[:, None] * u ** 2 * (3 - 2 * u)
    return pl.DataFrame({
        "window_id": [f"w{i:07d}" for i in range(n)], "log_id": "bench", "agent_id": "ego",
        "driver_id": "d", "t0": 0.0, "mode": mode, "split": split, "dt": dt,
        "x": pl.Series(x).cast(pl.List(pl.Float64)),
        "y": pl.Series(y).cast(pl.List(pl.Float64)), "v0": v0, "f_gap": rng.random(n),
    })


def nested_sets(windows: pl.DataFrame, alphas: list[float], dt: float) -> pl.DataFrame:
    rows = []
    for mode in ("lane_keep", "lane_change"):
        tr = windows.filter((pl.col("split") == "train") & (pl.col("mode") == mode))
        X = np.stack([np.array(tr["x"].to_list()), np.array(tr["y"].to_list())], axis=2)
        score = np.abs(X - np.median(X, axis=0)).sum(axis=(1, 2))
        order = np.argsort(score)
        for a in alphas:
            k = max(1, int(np.ceil(a * len(X) - 1e-9)))
            lo, hi = X[order[:k]].min(axis=0), X[order[:k]].max(axis=0)
            rows.append({"mode": mode, "alpha": a, "method": "bench", "n_train": len(X),
                         "n_kept": k, "dt": dt, "lower_x": lo[:, 0].tolist(),
                         "upper_x": hi[:, 0].tolist(), "lower_y": lo[:, 1].tolist(),
                         "upper_y": hi[:, 1].tolist(), "objective": dt * float((hi - lo).sum()),
                         "bound": 0.0, "gap": 0.0, "status": "heuristic", "seconds": 0.0})
    return pl.DataFrame(rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n-test", type=int, default=100_000)
    p.add_argument("--n-train", type=int, default=2000, help="training windows per mode")
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--alphas", type=int, default=10)
    p.add_argument("--draws", type=int, default=config.defaults()["evaluate"]["baseline_draws"])
    p.add_argument("--baseline-windows", type=int,
                   default=config.defaults()["evaluate"]["baseline_windows"],
                   help="test windows per mode in the baseline (0 = all)")
    p.add_argument("--repeat", type=int, default=1)
    args = p.parse_args()
    dt = 0.1
    alphas = [round(1.0 - i / args.alphas, 6) for i in range(args.alphas)]
    t = time.perf_counter()
    windows = synthetic_windows(args.n_train, args.n_test, args.steps, dt, seed=0)
    sets = nested_sets(windows, alphas, dt)
    print(f"data: {windows.height} windows ({args.n_test} test), {sets.height} sets, "
          f"{args.steps} steps, built in {time.perf_counter() - t:.1f} s")
    for draws in sorted({0, args.draws}):
        best = best_cpu = float("inf")
        for _ in range(args.repeat):
            t, c = time.perf_counter(), time.process_time()
            metrics, window_metrics, _ = evaluate(windows, sets, baseline_draws=draws, seed=0,
                                                  baseline_windows=args.baseline_windows)
            best = min(best, time.perf_counter() - t)
            best_cpu = min(best_cpu, time.process_time() - c)
        # CPU time shows the cost on a shared machine; wall time is what a user waits.
        print(f"baseline_draws={draws:4d}, baseline_windows={args.baseline_windows}: "
              f"evaluate {best:.2f} s wall, {best_cpu:.2f} s CPU "
              f"({metrics.height} metric rows, {window_metrics.height} window rows)")


if __name__ == "__main__":
    main()
