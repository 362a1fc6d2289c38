"""The paper's chained sweep against independent exact solves, on the same alpha grid.

The paper speeds up a sweep by searching each alpha's set inside the previous alpha's set, which
forces the sets to be nested but may miss the optimum. Here both sides use the same solver: the
chained sweep solves each alpha exactly within the previous kept set; the independent side
solves each alpha on all trajectories. The table gives their times and the size gap of the
chained set to the independent optimum; the exact solver's own grid entry point is timed too.
"""

from __future__ import annotations

import itertools
import logging
import time

import numpy as np
import polars as pl

from pipelines.bench._output import Section
from pipelines.bench._settings import BenchSettings
from pipelines.bench._solvers import fit_alpha_grid, single_fit
from pipelines.bench.timing import DT, instance_seed
from pipelines.ers.instances import lane_keeping
from pipelines.ers.problem import n_keep

log = logging.getLogger("ers")


def chained_sweep(fit, X: np.ndarray, alphas, **kw) -> list:
    """Each alpha (descending) fitted exactly inside the previous alpha's kept set."""
    n = X.shape[0]
    inside = np.arange(n)
    out = []
    for alpha in sorted(alphas, reverse=True):
        keep = n_keep(alpha, n)
        tube = fit(X[inside], keep / inside.size, **kw)
        kept = np.zeros(n, dtype=bool)
        kept[inside[tube.kept]] = True
        out.append((alpha, tube, kept))
        inside = np.flatnonzero(kept)
    return out


def run(section: Section, s: BenchSettings, seed: int, progress=None) -> pl.DataFrame:
    fit = single_fit()
    alphas = sorted(set(s.nested_alphas), reverse=True)
    X = lane_keeping(s.nested_n, s.timing_steps, dt=DT, seed=instance_seed(seed, s.nested_n))
    kw = {"dt": DT, "weights": (1.0, 1.0), "time_limit": s.time_limit, "mip_gap": s.mip_gap}
    start = time.perf_counter()
    product = fit_alpha_grid(X, alphas, dt=DT, time_limit=s.time_limit, mip_gap=s.mip_gap,
                             method="nested")
    if product is not None:  # the product's own chained sweep (`ers fit --method nested`)
        chained = [(a, t, t.kept) for a, t in zip(alphas, product)]
        chained_impl = "fit_grid(method='nested')"
    else:
        chained = chained_sweep(fit, X, alphas, **kw)
        chained_impl = "chained_sweep over the paper's MILP"
    chained_total = time.perf_counter() - start
    log.info("nested: chained sweep %.3g s", chained_total)
    if progress:
        progress(1, 3)
    start = time.perf_counter()
    independent = [fit(X, a, **kw) for a in alphas]
    independent_total = time.perf_counter() - start
    log.info("nested: independent solves %.3g s", independent_total)
    if progress:
        progress(2, 3)
    start = time.perf_counter()
    grid = fit_alpha_grid(X, alphas, dt=DT, time_limit=s.time_limit, mip_gap=s.mip_gap)
    grid_total = time.perf_counter() - start
    if progress:
        progress(3, 3)
    rows = []
    for (alpha, c, _), e, g in zip(chained, independent, grid):
        rows.append({
            "n": s.nested_n, "steps": s.timing_steps, "alpha": alpha, "method": e.method,
            "chained_impl": chained_impl,
            "chained_size": c.objective, "chained_seconds": c.seconds, "chained_status": c.status,
            "independent_size": e.objective, "independent_bound": e.bound,
            "independent_seconds": e.seconds, "independent_status": e.status,
            "grid_size": g.objective, "grid_seconds": g.seconds, "grid_status": g.status,
            "size_gap": (c.objective - e.objective) / e.objective if e.objective > 0 else 0.0,
            "gap_to_bound": (c.objective - e.bound) / c.objective if c.objective > 0 else 0.0,
        })
    df = pl.DataFrame(rows)
    nested_ok = all(not (b & ~a).any() for (_, _, a), (_, _, b) in itertools.pairwise(chained))
    totals = {"chained": chained_total, "independent": independent_total, "grid": grid_total}
    _report(section, df, s, seed, totals, nested_ok, chained_impl)
    return df


def _report(section, df, s, seed, totals, nested_ok, chained_impl) -> None:
    tc, ti = totals["chained"], totals["independent"]
    proven = df.filter(pl.col("independent_status") == "optimal")
    worst = f"{proven['size_gap'].max():.2%}" if proven.height else "n/a"
    section.text(
        f"Lane-keeping-like trajectories, N = {s.nested_n}, {s.timing_steps} steps, seed {seed}, "
        f"limit {s.time_limit:g} s per solve. Chained sweep: {chained_impl}; independent: "
        f"`{df['method'][0]}` alpha by alpha. Wall time of the whole grid: chained {tc:.3g} s, "
        f"independent {ti:.3g} s (ratio independent / chained {ti / max(tc, 1e-9):.2f}), the "
        f"exact grid entry point `fit_grid` {totals['grid']:.3g} s. "
        f"Chained sets nested: {'yes' if nested_ok else 'NO'}; largest size gap of the chained "
        f"sweep to the optimum where the exact solve proved it: {worst}; "
        f"{df.height - proven.height} exact solves not proven optimal (a negative gap there "
        f"means the chained sweep found the smaller set)."
    )
    table = [[f"{r['alpha']:g}", f"{r['chained_seconds']:.3g}", f"{r['independent_seconds']:.3g}",
              f"{r['independent_seconds'] / max(r['chained_seconds'], 1e-9):.2f}",
              f"{r['chained_size']:.4g}", f"{r['independent_size']:.4g}", f"{r['size_gap']:+.2%}",
              f"{r['gap_to_bound']:.2%}", r["independent_status"]]
             for r in df.iter_rows(named=True)]
    section.table(["alpha", "chained s", "exact s", "time ratio", "chained size",
                   "exact size", "size gap", "chained gap to bound", "exact status"], table,
                  "Chained (nested) sweep vs independent exact solves per alpha; size gap = "
                  "(chained - exact) / exact; gap to bound uses the exact solve's certified "
                  "lower bound.")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(df["alpha"], 100 * df["size_gap"], marker="o", label="vs exact solve")
    ax.plot(df["alpha"], 100 * df["gap_to_bound"], marker="x", ls="--",
            label="vs certified lower bound")
    ax.axhline(0, color="grey", lw=0.8)
    ax.set_xlabel("alpha")
    ax.set_ylabel("chained size above (%)")
    ax.legend()
    ax.invert_xaxis()
    ax.grid(alpha=0.3)
    section.figure(fig, "nested_gap", "Size of the paper's chained sweep above the exact "
                   "solve and above its certified lower bound.")
