"""Conformal sets over seeded driver assignments: does the promise hold on average over experiments?

`benchmarks/calibration.py` keeps one run's fitting tube and only re-deals the drivers it never
saw. Here every seed is a whole experiment, as a user with a different seed would run it:

1. deal the drivers afresh into train and test with the segment stage's own split
   (`pipelines.segment.assign_split`, `[segment] test_fraction` and `split_by`);
2. fit the conformal sets with the library `ers fit --calibrate conformal` calls
   (`pipelines.ers.fit_sets`, the configured condition and directions, a work limit so that the
   sets are repeatable), which deals the training drivers into fitting and calibration drivers
   with the same seed (`[fit] calibration_fraction`);
3. score on the test drivers with `pipelines.evaluate` (oracle mode) three sets per (mode,
   alpha): the plain fitting tube (the hull of its kept fitting windows, rebuilt from the
   membership table), and that tube calibrated with the window and with the driver as the
   exchangeable unit (`pipelines.calibration`; the configured unit must reproduce the fitted
   set, which is checked).

Per (unit, mode, alpha) it prints, as Markdown for docs/calibration.md: the mean, standard
deviation and minimum over seeds of held-out accuracy, the share of seeds below alpha - 0.03,
the mean precision, the mean calibration drivers and windows and the mean promise. Seeds run as
tasks of the executor (`--jobs`).

    /work/venv/bin/python benchmarks/calibration_seeds.py WINDOWS --seeds 20 --work-limit 800 \
        [--alpha 1,0.9,0.8,0.7,0.6,0.5,0.3,0.1] [--jobs 2] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import polars as pl

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from calibration import both_units, fitting_tube  # noqa: E402  (benchmarks/)

from pipelines import config, contracts  # noqa: E402
from pipelines.conditioning import base_mode, of_sets  # noqa: E402
from pipelines.ers import fit_sets  # noqa: E402
from pipelines.ers.sets import mode_trajectories  # noqa: E402
from pipelines.evaluate import evaluate  # noqa: E402
from pipelines.executor import Executor, tasks  # noqa: E402
from pipelines.segment import assign_split  # noqa: E402

ALPHAS = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.3, 0.1)
UNITS = ("plain", "window", "driver")  # the fitting tube as fitted, calibrated per unit
MISS = 0.03  # a seed misses a cell when its held-out accuracy < alpha - MISS
TARGET = 0.02  # the mean over seeds should be within this of alpha (alpha < 1)


def one_seed(windows: pl.DataFrame, seed: int, opts: dict) -> dict:
    """One experiment: deal, fit, calibrate, score. Returns the drivers of each part and one
    row per (unit, mode, alpha)."""
    dealt = assign_split(windows, test_fraction=opts["test_fraction"],
                         split_by=opts["split_by"], seed=seed)
    sets, mem = fit_sets(
        dealt, alphas=opts["alphas"], method="exact", time_limit=opts["time_limit"],
        work_limit=opts["work_limit"], seed=seed, calibrate="conformal",
        calibration_fraction=opts["calibration_fraction"], calibration_unit=opts["unit"],
        condition=opts["condition"], directions=opts["directions"])
    modelled = contracts.modelled(dealt)
    train = of_sets(sets).fitting(modelled.filter(pl.col("split") == "train"))
    fit_ids = mem["window_id"].unique().implode()
    parts = {"fitting": train.filter(pl.col("window_id").is_in(fit_ids)),
             "calibration": train.filter(~pl.col("window_id").is_in(fit_ids)),
             "test": modelled.filter(pl.col("split") == "test")}
    drivers = {k: sorted(set(contracts.driver_units(v))) for k, v in parts.items()}
    variants: dict[str, list[dict]] = {u: [] for u in UNITS}
    info = {}
    for row in sets.iter_rows(named=True):
        mode, alpha = row["mode"], row["alpha"]
        m = mem.filter((pl.col("mode") == mode) & (pl.col("alpha") == alpha))
        _, held, lo, hi = fitting_tube(train, m, mode)
        g_cal = contracts.driver_units(held)
        by_window, by_driver = both_units(mode_trajectories(held, mode)[0], g_cal, lo, hi,
                                          alpha, row)
        got = info.setdefault((base_mode(mode), alpha), {"n_cal": 0, "cal_drivers": set()})
        got["n_cal"] += held.height
        got["cal_drivers"] |= set(g_cal)
        for unit, (lo_u, hi_u, promise) in {
                "plain": (lo, hi, None),
                "window": (by_window.lower, by_window.upper, by_window.coverage),
                "driver": (by_driver.lower, by_driver.upper, by_driver.coverage)}.items():
            variants[unit].append({**row, "lower_x": lo_u[:, 0].tolist(),
                                   "upper_x": hi_u[:, 0].tolist(),
                                   "lower_y": lo_u[:, 1].tolist(),
                                   "upper_y": hi_u[:, 1].tolist(),
                                   "coverage_guarantee": promise})
    cells = []
    driver_of = parts["test"].select("window_id", pl.coalesce("driver_id", "log_id")
                                     .cast(pl.String).alias("driver"))
    for unit, rows in variants.items():
        metrics, per_window, _ = evaluate(dealt, pl.DataFrame(rows, schema=sets.schema),
                                          baseline_draws=0, tolerance=opts["tolerance"])
        # each test driver's own coverage: the driver-to-driver spread behind a cell
        per_driver = (per_window.filter(pl.col("mode_source") == "oracle")
                      .join(driver_of, on="window_id")
                      .group_by("mode", "alpha", "driver").agg(pl.col("inside").mean()))
        own = {(r["mode"], r["alpha"], r["driver"]): r["inside"]
               for r in per_driver.iter_rows(named=True)}
        for r in metrics.filter(pl.col("mode_source") == "oracle").iter_rows(named=True):
            cells.append({"unit": unit, "mode": r["mode"], "alpha": r["alpha"],
                          "accuracy": r["accuracy"], "precision": r["precision"],
                          "n_test": r["n_test"], "promise": r.get("promise"),
                          "n_cal": info[(r["mode"], r["alpha"])]["n_cal"],
                          "cal_drivers": len(info[(r["mode"], r["alpha"])]["cal_drivers"]),
                          "by_driver": {d: own[(r["mode"], r["alpha"], d)]
                                        for d in drivers["test"]
                                        if (r["mode"], r["alpha"], d) in own}})
    status = sets["status"].value_counts().sort("status").rows()
    return {"seed": seed, "drivers": drivers, "cells": cells, "status": dict(status)}


def study(windows: pl.DataFrame, seeds: list[int], opts: dict, jobs: int = 1) -> dict:
    """Every seed's experiment (as tasks of a local executor) and the summary per cell."""
    runs: list[dict | None] = [None] * len(seeds)
    for out in tasks(one_seed, [(windows, s, opts) for s in seeds], Executor.of("local", jobs)):
        runs[out.index] = out.unwrap(f"seed {seeds[out.index]}")
    return {"runs": runs, "summary": summarise(runs)}


def summarise(runs: list[dict]) -> list[dict]:
    """Per (unit, mode, alpha): mean, std, min of accuracy over seeds, share below
    alpha - MISS, mean precision, mean calibration drivers and windows, mean promise."""
    df = pl.DataFrame([c for r in runs for c in r["cells"]])
    out = df.group_by("unit", "mode", "alpha").agg(
        pl.len().alias("seeds"), pl.col("accuracy").mean().alias("mean"),
        pl.col("accuracy").std(ddof=1).alias("std"), pl.col("accuracy").min().alias("min"),
        (pl.col("accuracy") < pl.col("alpha") - MISS).mean().alias("below"),
        pl.col("precision").mean().alias("precision"),
        pl.col("cal_drivers").mean().alias("cal_drivers"),
        pl.col("n_cal").mean().alias("n_cal"), pl.col("n_test").mean().alias("n_test"),
        pl.col("promise").mean().alias("promise"))
    order = {u: i for i, u in enumerate(UNITS)}
    rows = out.to_dicts()
    rows.sort(key=lambda r: (order[r["unit"]], r["mode"], -r["alpha"]))
    return rows


def _f(v: float | None) -> str:
    return "—" if v is None else f"{v:.3f}"


def markdown(summary: list[dict]) -> str:
    """The summary as a Markdown table; ✗ marks a mean more than TARGET from alpha < 1."""
    lines = ["| unit | mode | alpha | seeds | mean acc | std | min | share < alpha - 0.03 "
             "| mean prec | cal drivers | cal windows | test windows | mean promise |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in summary:
        miss = " ✗" if r["unit"] != "plain" and r["alpha"] < 1 and abs(
            r["mean"] - r["alpha"]) > TARGET else ""
        lines.append(
            f"| {r['unit']} | {r['mode']} | {r['alpha']:.1f} | {r['seeds']} | "
            f"{r['mean']:.3f}{miss} | {_f(r['std'])} | {r['min']:.3f} | {r['below']:.2f} | "
            f"{_f(r['precision'])} | {r['cal_drivers']:.1f} | {r['n_cal']:.0f} | "
            f"{r['n_test']:.0f} | {_f(r['promise'])} |")
    for unit in UNITS[1:]:
        cells = [r for r in summary if r["unit"] == unit and r["alpha"] < 1]
        met = sum(abs(r["mean"] - r["alpha"]) <= TARGET for r in cells)
        lines.append(f"\n{unit} unit: mean within {TARGET} of alpha in {met}/{len(cells)} "
                     f"cells with alpha < 1")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("windows", help="a windows file or folder (`ers segment`'s output)")
    ap.add_argument("--seeds", type=int, default=20, help="experiments, seeds 0..N-1")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--alpha", default=",".join(f"{a:g}" for a in ALPHAS))
    ap.add_argument("--work-limit", type=float, default=800.0,
                    help="work units per solve: the same sets on any machine and load")
    ap.add_argument("--time-limit", type=float, default=120.0, help="wall-clock cap per solve")
    ap.add_argument("--jobs", type=int, default=1, help="seeds run at once (local processes)")
    ap.add_argument("--json", help="also write every seed's rows and the summary here")
    args = ap.parse_args()
    d = config.defaults()
    opts = {"alphas": [float(a) for a in args.alpha.split(",")],
            "work_limit": args.work_limit, "time_limit": args.time_limit,
            "test_fraction": float(d["segment"]["test_fraction"]),
            "split_by": d["segment"]["split_by"],
            "calibration_fraction": float(d["fit"]["calibration_fraction"]),
            "unit": d["fit"]["calibration_unit"], "condition": d["fit"]["condition"],
            "directions": d["fit"]["directions"],
            "tolerance": float(d["evaluate"]["tolerance"])}
    windows = contracts.read_table(args.windows, contracts.WINDOWS)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    started = time.perf_counter()
    result = study(windows, seeds, opts, jobs=args.jobs)
    seconds = time.perf_counter() - started
    print(markdown(result["summary"]))
    status: dict[str, int] = {}
    for r in result["runs"]:
        for k, v in r["status"].items():
            status[k] = status.get(k, 0) + v
    print(f"\n{len(seeds)} seeds in {seconds:.0f} s wall ({args.jobs} job(s)); solves: "
          + ", ".join(f"{k} {v}" for k, v in sorted(status.items())))
    if args.json:
        Path(args.json).write_text(json.dumps({"options": opts, "seconds": seconds, **result},
                                              indent=1))


if __name__ == "__main__":
    main()
