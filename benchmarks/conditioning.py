"""Which tube is most informative: every condition x directions option on held-out drivers.

For each windows table given (a segmented dataset; its train/test split by driver), fits the
sets of every option of `pipelines.conditioning` with the same solver budget, scores them with
`evaluate` (oracle and, with --model, predicted mode rows and, for a model with mode sets,
predicted_set rows) and prints, as Markdown for
docs/benchmarks-conditioning.md:

1. per option and mode, held-out accuracy / precision at alpha = 1.0, 0.9, ..., 0.5 beside the
   paper's table (issue 16's targets: both at least the paper's at every one of those alphas);
2. per option, whether the trade-off curve beats the uniform baseline at every alpha < 1
   (accuracy above the baseline's at equal precision) and the largest gap between predicted
   (and predicted_set) and oracle accuracy, with the predicted_set cells;
3. with --variants, conditionings ers does not ship, measured the same way to see whether
   they would win: `bands3` (`speed` tubes per tercile of the training start speeds; each
   test window scored in its band's tube; `--bands` for other numbers of quantile bands)
   and `scale` (x - v0 t divided by v0 / v_ref, the median training v0: deviations that
   grow with speed; its precision is taken in each window's own frame, where the tube is
   v0 / v_ref times wider along x).

    /work/venv/bin/python benchmarks/conditioning.py NAME=WINDOWS [NAME=WINDOWS ...]
        [--model NAME=INTENT ...] [--work-limit 800] [--time-limit 30] [--draws 50]
        [--options speed/mirror,...] [--variants [--bands 3,5,8]] [--json F]
        [--against OTHER.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np
import polars as pl

from pipelines import contracts, window_frame
from pipelines.conditioning import CONDITIONS, DIRECTIONS, of_sets
from pipelines.ers import fit_sets
from pipelines.evaluate import beats_baseline, evaluate, reachable_size
from pipelines.intent import load_model

ALPHAS = [1.0, 0.9, 0.8, 0.7, 0.6, 0.5]
#: the paper's Table (held-out accuracy, precision) per mode at ALPHAS
PAPER = {"lane_keep": [(.98, .64), (.72, .72), (.63, .79), (.53, .84), (.43, .88), (.31, .91)],
         "lane_change": [(.84, .11), (.68, .43), (.66, .51), (.66, .62), (.59, .66),
                         (.48, .75)]}


#: `--calibrate conformal`: sets inflated on held-out training drivers (docs/calibration.md)
CALIBRATION = {"calibrate": "none"}


def run_option(windows: pl.DataFrame, model, condition: str, directions: str,
               work_limit: float, time_limit: float, draws: int) -> dict:
    started = time.perf_counter()
    sets, _ = fit_sets(windows, alphas=ALPHAS, condition=condition, directions=directions,
                       work_limit=work_limit, time_limit=time_limit, seed=0, **CALIBRATION)
    fit_s = time.perf_counter() - started
    metrics, _, _ = evaluate(windows, sets, model=model, baseline_draws=draws, seed=0)
    out = _summary(condition, directions, [metrics], [sets], fit_s)
    out["beats_baseline"] = beats_baseline(metrics)
    return out


def _cells(metrics: pl.DataFrame) -> dict:
    cells: dict = {}
    for row in metrics.iter_rows(named=True):
        cells.setdefault(row["mode_source"], {}).setdefault(row["mode"], {})[row["alpha"]] = (
            row["accuracy"], row["precision"])
    return cells


def _summary(condition, directions, metrics_parts, sets_parts, seconds) -> dict:
    """Pool per-part metrics (each part's rows weighted by its test windows; one part: its
    own figures) into the cells and verdicts the tables print."""
    m = pl.concat(metrics_parts, how="diagonal_relaxed")
    w = pl.col("n_test").cast(pl.Float64)
    pooled = m.group_by("mode", "mode_source", "alpha").agg(
        ((pl.col("accuracy") * w).sum() / w.sum()).alias("accuracy"),
        ((pl.col("precision") * w).sum() / w.sum()).alias("precision"))
    cells = _cells(pooled)
    dominated = {mode: all(a in cells["oracle"].get(mode, {})
                           and cells["oracle"][mode][a][0] >= pa
                           and cells["oracle"][mode][a][1] >= pp
                           for a, (pa, pp) in zip(ALPHAS, paper))
                 for mode, paper in PAPER.items()}
    gaps = {src: max(abs(cells[src][k][a][0] - cells["oracle"][k][a][0])
                     for k in cells["oracle"] for a in cells["oracle"][k])
            for src in ("predicted", "predicted_set") if src in cells}
    return {"condition": condition, "directions": directions, "cells": cells,
            "dominates_paper": dominated, "beats_baseline": {},
            "predicted_gap": gaps.get("predicted"),
            "predicted_set_gap": gaps.get("predicted_set"),
            "max_gap": float(max(s["gap"].max() for s in sets_parts)),
            "fit_seconds": round(seconds, 1)}


def run_bands(windows, model, directions, work_limit, time_limit, draws, k: int = 3) -> dict:
    """`speed` tubes per band of start speed: k quantile bands of the training windows' v0."""
    train_v0 = windows.filter(pl.col("split") == "train")["v0"].to_numpy()
    edges = np.quantile(train_v0, np.linspace(0, 1, k + 1)[1:-1])
    band = np.digitize(windows["v0"].to_numpy(), edges)
    started = time.perf_counter()
    metrics, sets_parts = [], []
    for b in range(k):
        part = windows.filter(pl.Series(band == b))
        sets, _ = fit_sets(part, alphas=ALPHAS, condition="speed", directions=directions,
                           work_limit=work_limit, time_limit=time_limit, seed=0)
        metrics.append(evaluate(part, sets, model=model, baseline_draws=0, seed=0)[0])
        sets_parts.append(sets)
    return _summary(f"bands{k}", directions, metrics, sets_parts,
                    time.perf_counter() - started)


def run_scale(windows, model, directions, work_limit, time_limit, draws) -> dict:
    """Tubes of (x - v0 t) v_ref / v0: fitted and scored in those units, precision per window
    in its own frame (where the tube's x-width is v0 / v_ref times the fitted one)."""
    v_ref = float(np.median(windows.filter(pl.col("split") == "train")["v0"]))
    t = pl.int_ranges(0, pl.col("x").list.len()).cast(pl.List(pl.Float64)) * pl.col("dt")
    scaled = windows.with_columns(
        ((pl.col("x") - pl.col("v0") * t) * (v_ref / pl.col("v0"))).alias("x"))
    started = time.perf_counter()
    sets, _ = fit_sets(scaled, alphas=ALPHAS, directions=directions, work_limit=work_limit,
                       time_limit=time_limit, seed=0)
    seconds = time.perf_counter() - started
    metrics, per_window, _ = evaluate(scaled, sets, model=model, baseline_draws=0, seed=0)
    cond = of_sets(sets)
    tubes = cond.scoring_sets(sets)
    test = contracts.modelled(windows).filter(pl.col("split") == "test").sort("window_id")
    steps = len(tubes["lower_x"][0])
    dt = float(tubes["dt"][0])
    r = reachable_size(test["v0"].to_numpy(), steps, dt, 4.0,
                       heading0=window_frame.start_headings(test))
    info = pl.DataFrame({"window_id": test["window_id"], "_v0": test["v0"], "_r": r})
    widths = tubes.select(
        pl.col("mode").alias("used_mode"), "alpha",
        (pl.col("upper_x") - pl.col("lower_x")).list.sum().alias("_wx"),
        (pl.col("upper_y") - pl.col("lower_y")).list.sum().alias("_wy"))
    pw = per_window.join(info, on="window_id").join(widths, on=["used_mode", "alpha"])
    pw = pw.with_columns((1.0 - dt * (pl.col("_wx") * pl.col("_v0") / v_ref + pl.col("_wy"))
                          / pl.col("_r")).alias("precision"))
    prec = pw.group_by("mode", "mode_source", "alpha").agg(pl.col("precision").mean())
    metrics = metrics.drop("precision").join(prec, on=["mode", "mode_source", "alpha"])
    return _summary("scale", directions, [metrics], [sets], seconds)


def markdown(name: str, n: dict, results: list[dict]) -> str:
    head = " | ".join(f"{a:g}" for a in ALPHAS)
    lines = [f"### {name}: {n['lane_keep']} / {n['lane_change']} test windows "
             f"(lane keeping / changing), {n['train']} training", "",
             f"Held-out accuracy / precision (oracle mode) at alpha = {head}.", "",
             f"| option | mode | {head} | beats paper | beats baseline | max gap |",
             "|---|---|" + "---|" * len(ALPHAS) + "---|---|---|"]
    for mode, paper in PAPER.items():
        cells = " | ".join(f"{a:.2f} / {p:.2f}" for a, p in paper)
        lines.append(f"| paper | {mode} | {cells} | | | |")
    for r in results:
        for mode in PAPER:
            ours = r["cells"]["oracle"].get(mode, {})
            cells = " | ".join(f"{ours[a][0]:.2f} / {ours[a][1]:.2f}" if a in ours else "—"
                               for a in ALPHAS)
            calibrated = CALIBRATION["calibrate"]
            source = "oracle" if calibrated == "none" else f"oracle, {calibrated}"
            beat = r["beats_baseline"].get(mode, {}).get(source, {}).get("tradeoff")
            lines.append(f"| {r['condition']} / {r['directions']} | {mode} | {cells} | "
                         f"{'yes' if r['dominates_paper'][mode] else 'no'} | "
                         f"{'yes' if beat else 'no' if beat is not None else '—'} | "
                         f"{r['max_gap']:.1%} |")
    if any(r["predicted_gap"] is not None for r in results):
        lines += ["", "Largest |predicted - oracle| accuracy over modes and alphas: " + ", ".join(
            f"{r['condition']}/{r['directions']} {r['predicted_gap']:.3f}" for r in results)]
    if any(r.get("predicted_set_gap") is not None for r in results):
        lines += ["", "Largest |predicted_set - oracle| accuracy (mode sets): " + ", ".join(
            f"{r['condition']}/{r['directions']} {r['predicted_set_gap']:.3f}"
            for r in results if r.get("predicted_set_gap") is not None)]
        lines += ["", "predicted_set accuracy / precision per alpha:", "",
                  f"| option | mode | {head} |", "|---|---|" + "---|" * len(ALPHAS)]
        for r in results:
            for mode in PAPER:
                ours = r["cells"].get("predicted_set", {}).get(mode, {})
                cells = " | ".join(f"{ours[a][0]:.2f} / {ours[a][1]:.2f}" if a in ours
                                   else "—" for a in ALPHAS)
                lines.append(f"| {r['condition']} / {r['directions']} | {mode} | {cells} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("datasets", nargs="+", help="NAME=WINDOWS (a windows folder or file)")
    ap.add_argument("--model", action="append", default=[], help="NAME=INTENT model folder")
    ap.add_argument("--work-limit", type=float, default=800.0)
    ap.add_argument("--time-limit", type=float, default=30.0)
    ap.add_argument("--draws", type=int, default=50, help="uniform-baseline draws")
    ap.add_argument("--options", default=None,
                    help="comma-separated condition/directions (default: all six)")
    ap.add_argument("--variants", action="store_true",
                    help="also the conditionings ers does not ship (bands3, scale)")
    ap.add_argument("--bands", default="3",
                    help="with --variants: comma-separated numbers of speed bands")
    ap.add_argument("--variant-directions", default="mirror",
                    help="directions of the variants")
    ap.add_argument("--calibrate", choices=("none", "conformal"), default="none",
                    help="conformal: every option's sets calibrated on held-out training "
                         "drivers")
    ap.add_argument("--calibration-unit", choices=("window", "driver"), default="driver")
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument("--against", default=None,
                    help="a --json of another run (other code, same options): print, per "
                         "dataset, option and mode, this run's oracle accuracy less that "
                         "run's at equal precision (its curve interpolated at this run's "
                         "precisions, where they overlap)")
    args = ap.parse_args()
    models = dict(m.split("=", 1) for m in args.model)
    if args.calibrate == "conformal":
        CALIBRATION.update(calibrate="conformal", calibration_unit=args.calibration_unit)
    options = (list(itertools.product(CONDITIONS, DIRECTIONS)) if args.options is None else
               [tuple(o.split("/")) for o in args.options.split(",")])
    out = {}
    for spec in args.datasets:
        name, path = spec.split("=", 1)
        windows = contracts.read_table(path, contracts.WINDOWS)
        model = load_model(models[name]) if name in models else None
        modelled = contracts.modelled(windows)
        test = modelled.filter(pl.col("split") == "test")
        n = {m: int((test["mode"] == m).sum()) for m in contracts.MODES}
        n["train"] = int((modelled["split"] == "train").sum())
        budget = (args.work_limit, args.time_limit, args.draws)
        results = [run_option(windows, model, c, d, *budget) for c, d in options]
        if args.variants:
            results += [run_bands(windows, model, args.variant_directions, *budget, k=int(k))
                        for k in args.bands.split(",")]
            results.append(run_scale(windows, model, args.variant_directions, *budget))
        print(markdown(name, n, results), "\n", flush=True)
        out[name] = {"n": n, "results": results}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1, default=str)
    if args.against:
        with open(args.against) as fh:
            print(against(json.load(fh), out))


def against(before: dict, now: dict) -> str:
    """Per dataset, option and mode: accuracy now less before's at equal precision, per alpha."""
    lines = ["| dataset | option | mode | accuracy gained at equal precision, alpha 1 .. 0.5 "
             "(where the precisions overlap) | mean |", "|---|---|---|---|---|"]
    for name, run in now.items():
        old = {(r["condition"], r["directions"]): r for r in before.get(name, {}).get(
            "results", [])}
        for r in run["results"]:
            if (r["condition"], r["directions"]) not in old:
                continue
            for mode in PAPER:
                was = old[(r["condition"], r["directions"])]["cells"]["oracle"].get(mode, {})
                cells = r["cells"]["oracle"].get(mode, {})
                if not was or not cells:
                    continue
                prec = np.array([was[a][1] for a in was])
                acc = np.array([was[a][0] for a in was])
                order = np.argsort(prec)
                gains = [(a, cells[a][0] - np.interp(cells[a][1], prec[order], acc[order]))
                         for a in sorted(cells, key=float, reverse=True)
                         if prec.min() <= cells[a][1] <= prec.max()]
                text = ", ".join(f"{g:+.3f}" for _, g in gains) or "—"
                mean = f"{np.mean([g for _, g in gains]):+.3f}" if gains else "—"
                lines.append(f"| {name} | {r['condition']} / {r['directions']} | {mode} | "
                             f"{text} | {mean} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
