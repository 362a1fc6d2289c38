"""The paper's timing table, rerun: exact vs the paper's big-M MILP vs leave-k-out.

Lane-keeping-like trajectories (the solver's own generator), N = 100 and 500, k = 1, 2, 3, 4, 5, 10
rejected. Every method gets the same time limit; a cell that reaches it (or that leave-k-out
refuses, or would need far longer than the limit at the rate it reached on a smaller k) is
a timeout, shown as "—". Each cell is timed up to `repeats` times (median reported) while its
total stays under the limit, so slow cells run once. Extended cells (larger N, alpha down to
0.5) run the exact solver only.
"""

from __future__ import annotations

import logging
import math
import statistics

import numpy as np
import polars as pl

from pipelines.bench._output import Section
from pipelines.bench._settings import BenchSettings
from pipelines.bench._solvers import exact_fit, fit_one
from pipelines.errors import UsageError
from pipelines.ers.instances import lane_keeping
from pipelines.ers.problem import n_keep

log = logging.getLogger("ers")

METHODS = ("exact", "paper-milp", "leave-k-out")
DT = 0.1
SPEEDUP_TARGET = 50.0
#: the paper's Table "Comparing Computation Time" (seconds; None = "---"), for reference
PUBLISHED = {
    100: {"ERS (paper)": [0.005, 0.030, 0.025, 0.041, 0.048, 0.44],
          "naive (paper)": [0.019, 0.261, 10.572, 310.917, None, None]},
    500: {"ERS (paper)": [0.019, 0.098, 0.095, 0.161, 0.181, 0.257],
          "naive (paper)": [0.303, 152.352, None, None, None, None]},
}
PUBLISHED_K = (1, 2, 3, 4, 5, 10)
_PROJECTION_MARGIN = 2.0  # skip leave-k-out only when projected beyond twice the limit


def instance_seed(seed: int, n: int) -> int:
    return int(np.random.SeedSequence([seed, 3, n]).generate_state(1)[0])


def run(section: Section, s: BenchSettings, seed: int, progress=None) -> pl.DataFrame:
    have_exact = exact_fit() is not None
    methods = [m for m in METHODS if have_exact or m != "exact"]
    plan = [(n, k, "paper") for n in s.timing_n for k in s.timing_k if 0 < k < n]
    plan += [(n, n - n_keep(a, n), "extended") for n in s.extended_n
             for a in s.extended_alphas] if have_exact else []
    rows: list[dict] = []
    rates: dict[int, float] = {}  # leave-k-out subset-entries per second, per N
    cache: dict[int, np.ndarray] = {}
    for i, (n, k, cell) in enumerate(plan):
        X = cache.setdefault(n, lane_keeping(n, s.timing_steps, dt=DT,
                                             seed=instance_seed(seed, n)))
        alpha = (n - k) / n
        for method in (methods if cell == "paper" else ["exact"]):
            rows.append(_time_cell(method, X, alpha, k, cell, s, rates))
        if progress:
            progress(i + 1, len(plan))
    df = pl.DataFrame(rows, infer_schema_length=None)
    _report(section, df, s, seed, have_exact)
    return df


def _time_cell(method, X, alpha, k, cell, s: BenchSettings, rates) -> dict:
    n = X.shape[0]
    row = {"n": n, "steps": X.shape[1] - 1, "k": k, "alpha": alpha, "method": method,
           "cell": cell, "runs": 0, "seconds": None, "seconds_min": None, "status": None,
           "finished": False, "objective": None, "bound": None, "gap": None, "nodes": None,
           "combinations": None, "note": ""}
    if method == "leave-k-out":
        combos = math.comb(n, k)
        row["combinations"] = combos
        if combos > s.max_combinations:
            row.update(status="refused", note=f"C({n}, {k}) = {combos:,} subsets > "
                       f"{s.max_combinations:,}")
            return row
        if n in rates:
            projected = combos * (k + 1) / rates[n]
            if projected > _PROJECTION_MARGIN * s.time_limit:
                row.update(status="skipped", note=f"projected {projected:,.0f} s at the rate "
                           f"measured on a smaller k")
                return row
    times, tube = [], None
    while row["runs"] < s.repeats and sum(times) < s.time_limit:
        try:
            tube = fit_one(method, X, alpha, dt=DT, time_limit=s.time_limit, mip_gap=s.mip_gap,
                           max_combinations=s.max_combinations)
        except UsageError as exc:  # leave-k-out's refusal
            row.update(status="refused", note=str(exc))
            return row
        times.append(tube.seconds)
        row["runs"] += 1
        if tube.status != "optimal":
            break
    if method == "leave-k-out" and row["combinations"] >= 10_000:
        rates[n] = row["combinations"] * (k + 1) / max(min(times), 1e-9)
    finished = tube.status == "optimal" and min(times) <= s.time_limit
    row.update(seconds=statistics.median(times), seconds_min=min(times), status=tube.status,
               finished=finished, objective=tube.objective, bound=tube.bound, gap=tube.gap,
               nodes=tube.nodes)
    if not finished and tube.status == "optimal":
        row["note"] = "finished after the time limit"
    log.info("timing N=%d k=%d %s: %.3g s (%s, %d runs)", n, k, method, row["seconds"],
             row["status"], row["runs"])
    return row


def _fmt(row: dict | None) -> str:
    if row is None:
        return ""
    if not row["finished"]:
        return "—"
    return f"{row['seconds']:.3g}"


def _report(section: Section, df: pl.DataFrame, s: BenchSettings, seed: int,
            have_exact: bool) -> None:
    paper = df.filter(pl.col("cell") == "paper")
    ks = sorted(set(paper["k"])) if paper.height else []
    section.text(
        f"Lane-keeping-like trajectories (`pipelines.ers.instances.lane_keeping`, "
        f"{s.timing_steps} steps of {DT} s, x and y), seed {seed}. Time limit {s.time_limit:g} s "
        f"per solve for every method; \"—\" = reached the limit, refused (leave-k-out beyond "
        f"{s.max_combinations:,} subsets) or projected beyond twice the limit. Seconds are the "
        f"median of up to {s.repeats} runs per cell (fewer when a cell's runs add up past the "
        f"limit)." + ("" if have_exact else " The exact solver is not installed: its rows are "
                      "missing.")
    )
    speedups, misses, disagree = [], [], []
    for n in sorted(set(paper["n"])):
        headers = [f"N = {n}, k rejected"] + [str(k) for k in ks]
        table = []
        cells = {(r["method"], r["k"]): r for r in paper.filter(pl.col("n") == n)
                 .iter_rows(named=True)}
        for method in METHODS:
            if any(m == method for m, _ in cells):
                table.append([method] + [_fmt(cells.get((method, k))) for k in ks])
        ratio_cells = []
        for k in ks:
            e, p = cells.get(("exact", k)), cells.get(("paper-milp", k))
            if e and p and e["finished"] and p["finished"]:
                ratio = p["seconds"] / e["seconds"]
                speedups.append((ratio, n, k))
                ratio_cells.append(f"{ratio:.0f}x")
                if abs(e["objective"] - p["objective"]) > 1e-5 * max(1.0, p["objective"]):
                    disagree.append((n, k, e["objective"], p["objective"]))
            else:
                ratio_cells.append("")
            if e and not e["finished"]:
                misses.append((n, k))
        if have_exact:
            table.append(["speed-up paper-milp / exact"] + ratio_cells)
        if n in PUBLISHED and set(ks) <= set(PUBLISHED_K):
            for label, values in PUBLISHED[n].items():
                table.append([label] + [("—" if values[PUBLISHED_K.index(k)] is None
                                         else f"{values[PUBLISHED_K.index(k)]:g}") for k in ks])
        section.table(headers, table, f"Seconds to the optimum, N = {n}; \"(paper)\" rows are "
                      "the published figures (other data and machine), for reference.")
    if speedups:
        lo = min(speedups)
        section.text(
            f"Smallest speed-up of exact over paper-milp where both finish: {lo[0]:.0f}x "
            f"(N = {lo[1]}, k = {lo[2]}); target >= {SPEEDUP_TARGET:.0f}x: "
            f"{'met' if lo[0] >= SPEEDUP_TARGET else 'missed'} "
            f"({sum(r >= SPEEDUP_TARGET for r, _, _ in speedups)}/{len(speedups)} cells). "
            + ("Exact finished every cell. " if not misses else
               f"Exact did not finish at (N, k) = {misses}. ")
            + ("Where both finish their sizes agree (relative difference <= 1e-5)."
               if not disagree else f"Sizes DISAGREE at {disagree}.")
        )
    ext = df.filter(pl.col("cell") == "extended")
    if ext.height:
        alphas = sorted(set(ext["alpha"].round(6)), reverse=True)
        table = []
        for n in sorted(set(ext["n"])):
            sub = {round(r["alpha"], 6): r for r in ext.filter(pl.col("n") == n)
                   .iter_rows(named=True)}
            table.append([str(n)] + [
                (f"{sub[a]['seconds']:.3g} s" if sub[a]["finished"] else
                 f"— (gap {sub[a]['gap']:.2%})") if a in sub else "" for a in alphas])
        section.table(["N \\ alpha"] + [f"{a:g}" for a in alphas], table,
                      f"Exact solver beyond the paper's table ({s.timing_steps} steps, limit "
                      f"{s.time_limit:g} s; a timeout shows its certified gap).")
    _figure(section, paper, s)


def _figure(section: Section, paper: pl.DataFrame, s: BenchSettings) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = sorted(set(paper["n"]))
    if not ns:
        return
    fig, axes = plt.subplots(1, len(ns), figsize=(5 * len(ns), 3.6), squeeze=False)
    for ax, n in zip(axes[0], ns):
        sub = paper.filter(pl.col("n") == n)
        for method in METHODS:
            m = sub.filter(pl.col("method") == method).sort("k")
            if not m.height:
                continue
            done = m.filter(pl.col("finished"))
            line, = ax.plot(done["k"], done["seconds"], marker="o", label=method)
            out = m.filter(~pl.col("finished"))
            if out.height:
                ax.scatter(out["k"], [s.time_limit] * out.height, marker="x", s=60,
                           color=line.get_color())
        ax.axhline(s.time_limit, color="grey", ls=":", lw=1)
        ax.set_yscale("log")
        ax.set_xlabel("k rejected")
        ax.set_ylabel("seconds")
        ax.set_title(f"N = {n}")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].legend()
    section.figure(fig, "timing", f"Time to the optimum vs k (log scale); x = timeout at the "
                   f"{s.time_limit:g} s limit (dotted).")
