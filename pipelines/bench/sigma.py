"""The paper's sanity check on a normal law: sets at alpha = 0.68 and 0.95 against 1 and 2 sigma.

The true interval is known (mu = 0, sigma = 1), so each set bound's error is reported in units of
its sigma interval: `(lower - (-k)) / k` and `(upper - k) / k`. The target is the 1-sigma set within
10% at N = 1000; the 2-sigma set is expected to sit inside its interval (the paper notes the same),
because the tails hold few samples to pin its ends. The set's width is well determined, its
position less so: near the mode, sliding the interval barely changes its length, so one draw's
shortest interval may sit off-centre. The report therefore gives the width error, the error of
the mean bounds and the worst single bound apart, and checks each set against the scalar optimum
so that sampling error is never mistaken for solver error.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from pipelines.bench._data import as_trajectories, shortest_window
from pipelines.bench._output import Section
from pipelines.bench._settings import BenchSettings
from pipelines.bench._solvers import fit_alpha_grid

LEVELS = ((0.68, 1.0), (0.95, 2.0))  # (alpha, k sigma)
TOLERANCE = 0.10


def run(section: Section, s: BenchSettings, seed: int, progress=None) -> pl.DataFrame:
    rows = []
    for r in range(s.repeats):
        rng = np.random.default_rng([seed, 2, r])
        values = rng.standard_normal(s.sigma_n)
        tubes = fit_alpha_grid(as_trajectories(values), [a for a, _ in LEVELS], dt=1.0,
                               time_limit=s.time_limit, mip_gap=s.mip_gap)
        for (alpha, k), tube in zip(LEVELS, tubes):
            lower, upper = float(tube.lower[1, 1]), float(tube.upper[1, 1])
            rows.append({
                "repeat": r, "n": values.size, "alpha": alpha, "k_sigma": k,
                "lower": lower, "upper": upper, "sigma_lower": -k, "sigma_upper": k,
                "error_lower": (lower + k) / k, "error_upper": (upper - k) / k,
                "error_width": (upper - lower - 2 * k) / (2 * k),
                "optimum_width": shortest_window(values, tube.n_kept), "width": upper - lower,
                "empirical_coverage": float(((values >= lower) & (values <= upper)).mean()),
                "status": tube.status, "gap": tube.gap, "seconds": tube.seconds,
                "method": tube.method,
            })
        if progress:
            progress(r + 1, s.repeats)
    df = pl.DataFrame(rows).with_columns(
        pl.max_horizontal(pl.col("error_lower").abs(), pl.col("error_upper").abs())
        .alias("error_max"))
    _report(section, df, s, seed)
    return df


def _report(section: Section, df: pl.DataFrame, s: BenchSettings, seed: int) -> None:
    one = df.filter(pl.col("k_sigma") == 1.0)
    worst = float(one["error_max"].max())
    mean_bounds = max(abs(float(one["error_lower"].mean())), abs(float(one["error_upper"].mean())))
    width = float(one["error_width"].abs().max())
    solver = float(((df["width"] - df["optimum_width"]).abs()
                    / df["optimum_width"].clip(lower_bound=1e-12)).max())

    def verdict(x: float) -> str:
        return "within" if x <= TOLERANCE else "outside"

    section.text(
        f"Standard normal, N = {s.sigma_n}, {s.repeats} draws, seed {seed}, method "
        f"`{df['method'][0]}`; largest relative difference of a set's width to the scalar "
        f"optimum {solver:.1e}. 1-sigma set against +/-1 sigma (target {TOLERANCE:.0%} at "
        f"N = 1000): mean bounds {mean_bounds:.1%} ({verdict(mean_bounds)}), width at most "
        f"{width:.1%} off in every draw ({verdict(width)}), worst single bound of a single draw "
        f"{worst:.1%} ({verdict(worst)}: the interval's position varies from draw to draw "
        f"more than its width)."
    )
    table = []
    for alpha, k in LEVELS:
        g = df.filter(pl.col("alpha") == alpha)
        table.append([
            f"{alpha:.2f}", f"+/-{k:.0f} sigma",
            f"{g['lower'].mean():+.3f}", f"{g['upper'].mean():+.3f}",
            f"{g['error_lower'].mean():+.1%}", f"{g['error_upper'].mean():+.1%}",
            f"{g['error_max'].max():.1%}", f"{g['error_width'].mean():+.1%}",
        ])
    section.table(["alpha", "reference", "mean lower", "mean upper", "mean error lower",
                   "mean error upper", "worst |error|", "mean width error"], table,
                  "Set bounds against the true sigma intervals (errors in units of k sigma).")
    _figure(section, df)


def _figure(section: Section, df: pl.DataFrame) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy import stats

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    grid = np.linspace(-3.5, 3.5, 400)
    ax.plot(grid, stats.norm.pdf(grid), color="black", lw=1.2, label="N(0, 1) density")
    colours = {1.0: "tab:blue", 2.0: "tab:orange"}
    for alpha, k in LEVELS:
        g = df.filter(pl.col("alpha") == alpha)
        level = 0.45 if k == 1.0 else 0.3
        for row in g.iter_rows(named=True):
            ax.hlines(level + 0.01 * row["repeat"], row["lower"], row["upper"],
                      color=colours[k], lw=1.5, alpha=0.8)
        ax.axvline(-k, color=colours[k], ls="--", lw=1)
        ax.axvline(k, color=colours[k], ls="--", lw=1,
                   label=f"+/-{k:.0f} sigma; bars: alpha = {alpha} sets")
    ax.set_xlabel("value")
    ax.set_ylabel("density")
    ax.legend(fontsize=8, loc="upper right")
    section.figure(fig, "sigma_sets", "Sets at alpha = 0.68 and 0.95 (one bar per draw) against "
                   "the +/-1 and +/-2 sigma intervals (dashed).")
