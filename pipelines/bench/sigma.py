"""The paper's sanity check on a normal law, as a study over sample sizes and many draws.

The sets at alpha = 0.68 and 0.95 are compared with the true +/-1 and +/-2 sigma intervals, each
bound's error in units of its interval: `(lower + k) / k` and `(upper - k) / k`. The target is
"the 1-sigma set's bounds within 10% at N = 1000". A handful of draws cannot settle it, because
the exact set is the shortest interval (the "shorth"), and that estimator's *position* is loose:
near the mode, sliding the interval barely changes its length, so the position converges only
like N^(-1/3) while the width converges like N^(-1/2). The study therefore reports, per N, the
spread of the errors over draws (median, 90th/95th percentile, max) and the fraction of draws
inside the tolerance, states which reading of the target holds, and measures both rates against
the population limit (the shortest alpha-interval of N(0, 1), +/-z_{(1+alpha)/2}), which is not
+/-k sigma: 0.68 is not quite the 68.27% inside 1 sigma, and 0.95 not the 95.45% inside 2.
Every set is checked against the scalar optimum, so sampling error is never mistaken for solver
error.
"""

from __future__ import annotations

import math
from collections import Counter
from statistics import NormalDist

import numpy as np
import polars as pl

from pipelines.bench._convergence import rates, summarise
from pipelines.bench._data import as_trajectories, shortest_window
from pipelines.bench._machine import with_provenance
from pipelines.bench._output import Section
from pipelines.bench._settings import BenchSettings
from pipelines.bench._solvers import fit_alpha_grid

LEVELS = ((0.68, 1.0), (0.95, 2.0))  # (alpha, k sigma)
TOLERANCE = 0.10
TARGET_N = 1000
#: share of draws that must be within the tolerance for the per-draw reading to hold
PER_DRAW_SHARE = 0.95
SHOWN_DRAWS = 40  # sets drawn one by one in the figure


def draws_per_size(s: BenchSettings) -> list[tuple[int, int]]:
    """`(N, draws)` in increasing N; one `sigma_draws` entry stands for every size."""
    draws = s.sigma_draws * len(s.sigma_sizes) if len(s.sigma_draws) == 1 else s.sigma_draws
    return sorted(zip(s.sigma_sizes, draws))


def run(section: Section, s: BenchSettings, seed: int, progress=None) -> pl.DataFrame:
    plan = draws_per_size(s)
    alphas = [a for a, _ in LEVELS]
    limits = {a: NormalDist().inv_cdf((1 + a) / 2) for a in alphas}
    rows = []
    total, done = sum(d for _, d in plan), 0
    for n, draws in plan:
        for r in range(draws):
            # seeded by (N, draw): a draw does not change when other sizes or counts do
            values = np.random.default_rng([seed, 2, n, r]).standard_normal(n)
            tubes = fit_alpha_grid(as_trajectories(values), alphas, dt=1.0,
                                   time_limit=s.time_limit, mip_gap=s.mip_gap)
            for (alpha, k), tube in zip(LEVELS, tubes):
                rows.append(_row(values, tube, r, alpha, k, limits[alpha]))
            done += 1
            if progress:
                progress(done, total)
    df = pl.DataFrame(rows).with_columns(
        pl.max_horizontal(pl.col("error_lower").abs(), pl.col("error_upper").abs())
        .alias("error_max"),
        pl.col("error_width").abs().alias("width_error_abs"),
        pl.max_horizontal(pl.col("deviation_lower").abs(), pl.col("deviation_upper").abs())
        .alias("deviation_max"),
        pl.col("centre").abs().alias("centre_deviation"),
        pl.col("deviation_width").abs().alias("width_deviation"),
    ).with_columns((pl.col("error_max") <= TOLERANCE).alias("within"))
    summary = summarise(df, TOLERANCE)
    section.parquet(with_provenance(summary, seed), "sigma_summary")
    _report(section, df, summary, plan, seed)
    return df


def _row(values: np.ndarray, tube, r: int, alpha: float, k: float, z: float) -> dict:
    lower, upper = float(tube.lower[1, 1]), float(tube.upper[1, 1])
    return {
        "repeat": r, "n": values.size, "alpha": alpha, "k_sigma": k,
        "lower": lower, "upper": upper, "width": upper - lower, "centre": (lower + upper) / 2,
        "sigma_lower": -k, "sigma_upper": k, "limit_lower": -z, "limit_upper": z,
        "error_lower": (lower + k) / k, "error_upper": (upper - k) / k,
        "error_width": (upper - lower - 2 * k) / (2 * k),
        "deviation_lower": lower + z, "deviation_upper": upper - z,
        "deviation_width": upper - lower - 2 * z,
        "optimum_width": shortest_window(values, tube.n_kept),
        "empirical_coverage": float(((values >= lower) & (values <= upper)).mean()),
        "status": tube.status, "gap": tube.gap, "seconds": tube.seconds, "method": tube.method,
    }


def _pct(x: float) -> str:
    return f"{x:.1%}"


def _report(section: Section, df: pl.DataFrame, summary: pl.DataFrame,
            plan: list[tuple[int, int]], seed: int) -> None:
    solver = float(((df["width"] - df["optimum_width"]).abs()
                    / df["optimum_width"].clip(lower_bound=1e-12)).max())
    statuses = ", ".join(f"{k} {v}" for k, v in sorted(Counter(df["status"]).items()))
    sizes = ", ".join(f"{n:,} ({d})" for n, d in plan)
    section.text(
        f"Standard normal; N (draws): {sizes}; seed {seed}, method `{df['method'][0]}`. "
        f"Every set against the scalar optimum (the shortest interval holding ceil(alpha N) "
        f"samples): largest relative difference of its width {solver:.1e}; statuses: "
        f"{statuses}. So what follows is the estimator's sampling error, not the solver's.")
    section.text(_verdict(summary))
    z68, z95 = (NormalDist().inv_cdf((1 + a) / 2) for a, _ in LEVELS)
    section.text(
        f"Reference and limit differ: +/-1 sigma holds 68.27% of the law, so the 0.68 set "
        f"converges to +/-{z68:.4f} ({z68 - 1:+.2%} of 1 sigma), and the 0.95 set to "
        f"+/-{z95:.3f} ({z95 / 2 - 1:+.1%} of 2 sigma). Errors against +/-k sigma level off "
        f"there instead of at zero; the rates below are measured against these limits.")
    table = []
    for g in summary.iter_rows(named=True):
        table.append([
            f"{g['alpha']:.2f}", f"{g['n']:,}", f"{g['draws']}",
            f"[{g['mean_lower']:+.3f}, {g['mean_upper']:+.3f}]",
            f"{g['mean_error_lower']:+.1%} / {g['mean_error_upper']:+.1%}",
            " / ".join(_pct(g[f"bound_error_{q}"]) for q in ("median", "p90", "p95", "max")),
            _pct(g["within_fraction"]),
            f"{_pct(g['width_error_median'])} / {_pct(g['width_error_p95'])}",
            _pct(g["width_within_fraction"]),
        ])
    section.table(
        ["alpha", "N", "draws", "mean set", "mean-set error lower / upper",
         "worst bound of a draw: median / p90 / p95 / max",
         f"draws with both bounds within {TOLERANCE:.0%}", "width error: median / p95",
         f"width within {TOLERANCE:.0%}"], table,
        "The sets at alpha = 0.68 and 0.95 against +/-1 and +/-2 sigma, per N; errors in units "
        "of k sigma, quantiles over draws.")
    fitted = rates(summary)
    if summary["n"].n_unique() >= 2:
        def rate(r: dict, key: str) -> str:
            se = r[key.replace("rate", "se")]
            return f"{r[key]:.3f}" + ("" if math.isnan(se) else f" +/- {se:.3f}")

        large = fitted[0]
        section.table(
            ["alpha", "quantity", "measured rate, all sizes",
             f"measured rate, N >= {large['large_from']:,}", "theory"],
            [[f"{r['alpha']:.2f}", r["quantity"], rate(r, "rate"), rate(r, "rate_large"),
              f"{r['theory']:.3f}"] for r in fitted],
            f"Rate b in median |deviation from the limit| ~ N^-b, least squares over all "
            f"{summary['n'].n_unique()} sizes and over the larger {large['large_sizes']} "
            f"(+/- one standard error); theory: 1/3 for the shorth's position (Kim and Pollard "
            f"1990), 1/2 for its length (Grubel 1988). A bound moves with both, so its rate "
            f"lies between and tends to 1/3.")
    _sets_figure(section, df)
    _convergence_figure(section, df, fitted)


def _verdict(summary: pl.DataFrame) -> str:
    one = summary.filter(pl.col("alpha") == LEVELS[0][0])
    at = one.filter(pl.col("n") == TARGET_N)
    head = (f"**Target** (the 1-sigma set's bounds within {TOLERANCE:.0%} of +/-1 sigma at "
            f"N = {TARGET_N:,})")
    if at.is_empty():
        return head + f": not read, N = {TARGET_N:,} is not among the sizes run."
    g = at.row(0, named=True)
    mean_err = max(abs(g["mean_error_lower"]), abs(g["mean_error_upper"]))
    mean_ok = mean_err <= TOLERANCE
    draw_ok = g["within_fraction"] >= PER_DRAW_SHARE
    reached = one.filter(pl.col("within_fraction") >= PER_DRAW_SHARE).sort("n")
    if draw_ok:
        later = ""
    elif reached.is_empty():
        later = f"; no size run reaches {PER_DRAW_SHARE:.0%} of draws"
    else:
        r = reached.row(0, named=True)
        later = (f"; the smallest size run where it holds is N = {r['n']:,} "
                 f"({_pct(r['within_fraction'])} of draws)")
    return head + (
        f", over {g['draws']} draws. *Read as the mean over draws* (the expected set): the "
        f"average set is [{g['mean_lower']:+.3f}, {g['mean_upper']:+.3f}], "
        f"{_pct(mean_err)} off at worst: **{'holds' if mean_ok else 'does not hold'}**. "
        f"*Read per draw* (one dataset's set, what a user gets): both bounds are within "
        f"{TOLERANCE:.0%} in {_pct(g['within_fraction'])} of draws; the worse bound of a draw "
        f"is off by {_pct(g['bound_error_median'])} at the median, "
        f"{_pct(g['bound_error_p90'])} at the 90th percentile, {_pct(g['bound_error_p95'])} at "
        f"the 95th, {_pct(g['bound_error_max'])} at most: "
        f"**{'holds' if draw_ok else 'does not hold'}** at N = {TARGET_N:,} (taken to hold "
        f"when at least {PER_DRAW_SHARE:.0%} of draws are within){later}. The width alone is "
        f"within {TOLERANCE:.0%} in {_pct(g['width_within_fraction'])} of draws (median error "
        f"{_pct(g['width_error_median'])}, 95th percentile {_pct(g['width_error_p95'])}): a "
        f"draw's set has about the right length but slides along the axis, because the "
        f"shortest interval's position converges like N^-1/3, its length like N^-1/2.")


def _sets_figure(section: Section, df: pl.DataFrame) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted(set(df["n"]))
    n = min(sizes, key=lambda m: abs(math.log(m / TARGET_N)))
    at = df.filter(pl.col("n") == n)
    shown = at.filter(pl.col("repeat") < SHOWN_DRAWS)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6), sharey=True)
    for ax, (alpha, k) in zip(axes, LEVELS):
        for side in (-k, k):
            ax.axvspan(side * (1 - TOLERANCE), side * (1 + TOLERANCE), color="grey",
                       alpha=0.18, lw=0)
            ax.axvline(side, color="black", ls="--", lw=1)
        g = shown.filter(pl.col("alpha") == alpha)
        share = float(at.filter(pl.col("alpha") == alpha)["within"].mean())
        for ok, colour, what in ((True, "tab:blue", "both bounds within"),
                                 (False, "tab:red", "a bound outside")):
            h = g.filter(pl.col("within") == ok)
            ax.hlines(h["repeat"], h["lower"], h["upper"], color=colour, lw=2,
                      label=f"{what} {TOLERANCE:.0%}")
        ax.plot(g["centre"], g["repeat"], "k|", ms=5, label="centre")
        ax.set_title(f"alpha = {alpha} vs +/-{k:.0f} sigma: {share:.0%} of "
                     f"{at['repeat'].n_unique()} draws within", fontsize=10)
        ax.set_xlabel("value (sigma)")
        ax.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, -0.32), ncol=3)
    axes[0].set_ylabel("draw")
    fig.suptitle(f"N = {n:,}: the sets of the first {shown['repeat'].n_unique()} draws",
                 fontsize=10)
    fig.tight_layout()
    section.figure(fig, "sigma_sets", f"Sets of the first draws at N = {n:,} (red: a bound "
                   f"more than {TOLERANCE:.0%} off) against +/-1 and +/-2 sigma (dashed, "
                   f"tolerance shaded): the lengths agree, the positions wander.")


def _convergence_figure(section: Section, df: pl.DataFrame, fitted: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def band(ax, g: pl.DataFrame, col: str, colour: str, label: str, ls: str = "-",
             spread: tuple[float, float] | None = (0.05, 0.95)) -> None:
        ps = (0.5, *spread) if spread else (0.5,)
        q = (g.group_by("n").agg(*(pl.col(col).quantile(p, "linear").alias(f"q{p}")
                                   for p in ps)).sort("n"))
        x = q["n"].to_numpy()
        ax.plot(x, q["q0.5"], color=colour, ls=ls, marker="o", ms=3, label=label)
        if spread:
            ax.fill_between(x, q[f"q{spread[0]}"], q[f"q{spread[1]}"], color=colour,
                            alpha=0.15, lw=0)

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    one = df.filter(pl.col("alpha") == LEVELS[0][0])
    band(left, one, "error_max", "tab:red", "worse bound of a draw")
    band(left, one, "width_error_abs", "tab:blue", "width")
    left.axhline(TOLERANCE, color="black", ls="--", lw=1, label=f"target {TOLERANCE:.0%}")
    left.axvline(TARGET_N, color="grey", ls=":", lw=1)
    left.set_title("1-sigma set vs +/-1 sigma (relative error)", fontsize=10)
    rate = {(r["alpha"], r["column"]): r["rate"] for r in fitted}
    for (alpha, _), ls in zip(LEVELS, ("-", "--")):
        g = df.filter(pl.col("alpha") == alpha)
        for col, colour, name in (("centre_deviation", "tab:purple", "centre"),
                                  ("width_deviation", "tab:green", "width")):
            r = rate.get((alpha, col), math.nan)
            # the quartiles for the 1-sigma set only: four overlapping bands read as none
            band(right, g, col, colour, f"{name}, alpha {alpha} (rate {r:.2f})", ls,
                 (0.25, 0.75) if alpha == LEVELS[0][0] else None)
    x = np.array(sorted(set(df["n"])), float)
    y0 = float(df.filter((pl.col("alpha") == LEVELS[0][0]) & (pl.col("n") == x[0]))
               ["centre_deviation"].median())
    for b, ls in ((1 / 3, (0, (1, 1))), (1 / 2, (0, (4, 2)))):
        # a reference slope through the smallest size's pooled median
        right.plot(x, y0 * (x / x[0]) ** -b, color="black", lw=0.8, ls=ls,
                   label=f"N^-1/{round(1 / b)}")
    right.set_title("deviation from the population limit (sigma units)", fontsize=10)
    for ax in (left, right):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("N")
        ax.legend(fontsize=7)
    fig.tight_layout()
    section.figure(fig, "sigma_convergence", "Errors vs N (log-log), medians over draws. Left: "
                   "the 1-sigma set against the target, 5-95% of draws shaded (the per-draw "
                   "reading needs the upper edge under the line). Right: position (|centre|) "
                   "and width against the population limit, quartiles of the 1-sigma set "
                   "shaded, 0.95 dashed, with N^-1/3 and N^-1/2 for scale.")
