"""The paper's distribution analysis: sets on known distributions and their "typical set" curve.

For each distribution and repeat, N samples are fitted over the alpha grid. Each set is checked
against the scalar optimum (the shortest interval holding ceil(alpha N) samples), which the exact
solver must reach; the area reduction `(size(1) - size(alpha)) / size(1)` against the rejection
ratio `1 - alpha` shows where rejecting more stops paying (the paper's Figure "Change in Area").
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import polars as pl

from pipelines.bench._data import (DISTRIBUTIONS, as_trajectories, draw, frozen,
                                   shortest_window)
from pipelines.bench._output import Section
from pipelines.bench._settings import BenchSettings
from pipelines.bench._solvers import fit_alpha_grid
from pipelines.ers.problem import n_keep


def run(section: Section, s: BenchSettings, seed: int, progress=None) -> pl.DataFrame:
    alphas = sorted(set(s.distribution_alphas) | {1.0}, reverse=True)
    rows = []
    total, done = len(DISTRIBUTIONS) * s.repeats, 0
    for d_index, name in enumerate(DISTRIBUTIONS):
        for r in range(s.repeats):
            rng = np.random.default_rng([seed, 1, d_index, r])
            values = draw(name, s.distribution_n, rng)
            tubes = fit_alpha_grid(as_trajectories(values), alphas, dt=1.0,
                                   time_limit=s.time_limit, mip_gap=s.mip_gap)
            full = tubes[0].objective
            for alpha, tube in zip(alphas, tubes):
                keep = n_keep(alpha, values.size)
                rows.append({
                    "distribution": name, "repeat": r, "alpha": alpha,
                    "rejection_ratio": 1.0 - alpha, "n": values.size, "n_kept": tube.n_kept,
                    "lower": float(tube.lower[1, 1]), "upper": float(tube.upper[1, 1]),
                    "size": tube.objective, "optimum": shortest_window(values, keep),
                    "bound": tube.bound, "gap": tube.gap, "status": tube.status,
                    "seconds": tube.seconds, "method": tube.method,
                    "area_reduction": (full - tube.objective) / full if full > 0 else 0.0,
                })
            done += 1
            if progress:
                progress(done, total)
    df = pl.DataFrame(rows)
    _report(section, df, s, seed)
    return df


def _report(section: Section, df: pl.DataFrame, s: BenchSettings, seed: int) -> None:
    err = ((df["size"] - df["optimum"]).abs() / df["optimum"].clip(lower_bound=1e-12)).max()
    off = df.filter(pl.col("status") != "optimal")
    unproven = (f" ({off.height} sets not proven optimal, largest certified gap "
                f"{off['gap'].max():.1%}, at alpha {off.sort('gap')['alpha'][-1]:g})"
                if off.height else "")
    section.text(
        f"N = {s.distribution_n} samples per draw, {s.repeats} draws per distribution, seed "
        f"{seed}; {df.height} sets fitted with `{df['method'][0]}`. Each sample is a one-step "
        f"trajectory (origin, then (0, value)) with dt = 1, so a set's size is its interval "
        f"length. Largest relative difference to the scalar optimum (shortest interval holding "
        f"ceil(alpha N) samples): {err:.2e}; statuses: "
        f"{', '.join(f'{k} {v}' for k, v in sorted(Counter(df['status']).items()))}"
        f"{unproven}."
    )
    summary = (df.group_by("distribution", "alpha")
               .agg(pl.col("area_reduction").mean().alias("mean"),
                    pl.col("area_reduction").min().alias("min"),
                    pl.col("area_reduction").max().alias("max"),
                    pl.col("seconds").sum().alias("seconds"))
               .sort("distribution", "alpha", descending=[False, True]))
    show = [a for a in sorted(set(df["alpha"]), reverse=True)
            if round(a * 10, 6) == round(a * 10) and a < 1.0]
    headers = ["distribution"] + [f"{1 - a:.1f}" for a in show]
    table = []
    for name in DISTRIBUTIONS:
        sub = summary.filter(pl.col("distribution") == name)
        cells = []
        for a in show:
            row = sub.filter((pl.col("alpha") - a).abs() < 1e-9)
            cells.append(f"{row['mean'][0]:.3f} [{row['min'][0]:.3f}, {row['max'][0]:.3f}]"
                         if row.height else "")
        table.append([name] + cells)
    section.table(headers, table, "Area reduction (mean [min, max] over draws) by rejection "
                  "ratio 1 - alpha.")
    _figures(section, df)


def _figures(section: Section, df: pl.DataFrame) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(DISTRIBUTIONS), figsize=(4 * len(DISTRIBUTIONS), 3.4))
    cmap = plt.get_cmap("viridis")
    first = df.filter(pl.col("repeat") == 0)
    for ax, name in zip(axes, DISTRIBUTIONS):
        dist = frozen(name)
        sub = first.filter(pl.col("distribution") == name).sort("alpha", descending=True)
        lo, hi = dist.ppf(0.001), dist.ppf(0.995)
        lo, hi = min(lo, sub["lower"].min()), max(hi, min(sub["upper"].max(), dist.ppf(0.9999)))
        grid = np.linspace(lo, hi, 400)
        pdf = dist.pdf(grid)
        ax.plot(grid, pdf, color="black", lw=1.2)
        top = pdf.max()
        for row in sub.iter_rows(named=True):
            level = row["alpha"] * top
            ax.hlines(level, row["lower"], row["upper"], color=cmap(row["alpha"]), lw=2)
        ax.set_title(name)
        ax.set_xlabel("value")
        ax.set_xlim(lo, hi)
    axes[0].set_ylabel("density; sets drawn at height alpha x max density")
    section.figure(fig, "distributions_sets", "ERS sets over the alpha grid (first draw), each "
                   "drawn at height alpha times the peak density, over the density.")

    fig, ax = plt.subplots(figsize=(6, 4))
    for name in DISTRIBUTIONS:
        g = (df.filter(pl.col("distribution") == name).group_by("rejection_ratio")
             .agg(pl.col("area_reduction").mean().alias("mean"),
                  pl.col("area_reduction").min().alias("min"),
                  pl.col("area_reduction").max().alias("max")).sort("rejection_ratio"))
        x = g["rejection_ratio"].to_numpy()
        line, = ax.plot(x, g["mean"].to_numpy(), label=name)
        ax.fill_between(x, g["min"].to_numpy(), g["max"].to_numpy(), color=line.get_color(),
                        alpha=0.2)
    ax.set_xlabel("rejection ratio 1 - alpha")
    ax.set_ylabel("area reduction (fraction of the full set)")
    ax.legend()
    ax.grid(alpha=0.3)
    section.figure(fig, "distributions_area", "Area reduction vs rejection ratio: mean over "
                   "draws, min/max band shaded.")
