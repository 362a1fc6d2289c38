"""Conformal sets on a finished run: per-cell accuracy and precision, and how much is luck.

Reads a run folder written with `[fit] calibrate = "both"` (windows/, sets/; any `condition`
and `directions`, per fitted mode) and prints, as Markdown for docs/calibration.md:

1. per (mode, alpha): held-out accuracy and precision of the plain set and of the conformal
   set as fitted, its inflation q, n_cal and promise; then the same fitting tube calibrated with
   the driver as the exchangeable unit (no refit: the fitting tube is the hull of its kept
   fitting windows, which `membership.parquet` lists);
2. a rotation study: the fitting tube never saw the calibration or the test drivers, so every
   way of dealing those drivers into a calibration group of the same size and a test group is
   an equally valid experiment. Over all of them (a seeded sample of 200 when there are more):
   mean, spread and worst held-out accuracy, and the share of assignments where accuracy <
   alpha - 0.03;
3. the spread between drivers of their own coverage at one inflation (the alpha-quantile of
   all unseen windows): the part of the variation no calibration can remove;
4. with --scales, other per-step score units (chosen from the fitting windows only, so each is
   as valid as the default) through the same rotations: mean accuracy and mean tube size.

    /work/venv/bin/python benchmarks/calibration.py RUN_DIR [--tolerance 1e-6] [--scales]

Every seed a whole experiment (drivers dealt afresh, sets refitted): calibration_seeds.py.
"""

from __future__ import annotations

import argparse
import itertools
import math

import numpy as np
import polars as pl

from pipelines import calibration as cal
from pipelines import config, contracts
from pipelines.conditioning import of_sets
from pipelines.ers.sets import mode_trajectories
from pipelines.evaluate import containment, reachable_size


def _tube(row: dict) -> tuple[np.ndarray, np.ndarray]:
    return (np.stack([row["lower_x"], row["lower_y"]], axis=1),
            np.stack([row["upper_x"], row["upper_y"]], axis=1))


def _precision(lo, hi, dt, rs) -> float:
    size = dt * float((hi - lo).sum())
    valid = rs > 0
    return float(np.mean(1.0 - size / rs[valid]))


def _scales(Xf: np.ndarray, gf: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> dict:
    """Candidate (lower, upper) score units per step and coordinate, from fitting data only."""
    f = cal.SCALE_FLOOR
    half = 0.5 * (hi - lo)
    per = sorted(set(gf))
    mins = np.stack([Xf[gf == d].min(axis=0) for d in per])
    maxs = np.stack([Xf[gf == d].max(axis=0) for d in per])
    med = np.median(Xf, axis=0)
    spread = Xf.std(axis=0)
    return {
        "half-width (default)": (half + f, half + f),
        "std of fitting windows": (spread + f, spread + f),
        "one-sided 1%/99% spread": (med - np.quantile(Xf, 0.01, axis=0) + f,
                                    np.quantile(Xf, 0.99, axis=0) - med + f),
        "driver spread of extremes + 0.1 half-width": (mins.std(axis=0) + 0.1 * half + f,
                                                       maxs.std(axis=0) + 0.1 * half + f),
    }


def fitting_tube(train: pl.DataFrame, membership: pl.DataFrame, mode: str
                 ) -> tuple[pl.DataFrame, pl.DataFrame, np.ndarray, np.ndarray]:
    """(fitting windows, calibration windows, lower, upper) of one conformal set, rebuilt.

    `train` holds the training windows in tube coordinates (`of_sets(sets).fitting`) and
    `membership` the set's rows of membership.parquet: its fitting windows, `kept` marking
    those its tube is the hull of. The other training windows of the mode calibrated it.
    """
    t_mode = train.filter(pl.col("mode") == mode)
    ids = membership["window_id"].implode()
    fitting = t_mode.filter(pl.col("window_id").is_in(ids))
    held = t_mode.filter(~pl.col("window_id").is_in(ids))
    kept = fitting.filter(pl.col("window_id").is_in(
        membership.filter(pl.col("kept"))["window_id"].implode()))
    Xk = mode_trajectories(kept, mode)[0]
    return fitting, held, Xk.min(axis=0), Xk.max(axis=0)


def both_units(Xc: np.ndarray, g_cal: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               alpha: float, stored: dict) -> tuple[cal.Calibration, cal.Calibration]:
    """The tube calibrated with the window and with the driver as the unit; the one of the
    stored conformal set's `calibration_unit` must reproduce its bounds, or the rebuilt
    fitting tube is not the one `ers fit` calibrated."""
    by_window = cal.calibrate(Xc, lo, hi, alpha, cap=True)
    by_driver = cal.calibrate(Xc, lo, hi, alpha, cap=True, groups=g_cal)
    check = by_driver if stored.get("calibration_unit") == "driver" else by_window
    lo_s, hi_s = _tube(stored)
    if not (np.allclose(check.lower, lo_s) and np.allclose(check.upper, hi_s)):
        raise SystemExit(f"{stored['mode']} alpha {alpha}: the fitting tube rebuilt from "
                         f"membership does not reproduce the stored conformal set")
    return by_window, by_driver


MAX_ASSIGNMENTS = 200  # beyond this many ways of dealing the drivers, a seeded sample of them


def _assignments(unseen: list, k: int) -> list[tuple]:
    """Every way of choosing k of the unseen drivers to calibrate, or a seeded sample of them."""
    if math.comb(len(unseen), k) <= MAX_ASSIGNMENTS:
        return list(itertools.combinations(unseen, k))
    rng = np.random.default_rng(0)
    return [tuple(rng.choice(unseen, size=k, replace=False)) for _ in range(MAX_ASSIGNMENTS)]


def _rotate(s_all, g_all, unseen, k, alpha, floor_q):
    """(held-out accuracy, q) for every choice of k unseen drivers as the calibration group
    (or a sample, see `_assignments`); q is clamped at `floor_q`, where a box would invert."""
    for group in _assignments(unseen, k):
        is_cal = np.isin(g_all, group)
        q = max(cal.conformal_threshold(s_all[is_cal], alpha, cap=True)[0], floor_q)
        yield float(np.mean(s_all[~is_cal] <= q + 1e-12)), q


def study(run: str, tolerance: float, scales: bool = False) -> None:
    a_lat = float(config.defaults()["evaluate"]["lateral_acceleration"])
    windows = pl.read_parquet(f"{run}/windows/windows.parquet")
    sets = pl.read_parquet(f"{run}/sets/sets.parquet")
    # every window as its set holds it (x - v0 t, a mirrored right change reflected): scoring a
    # window so in the fitted tube is scoring it in its own tube (pipelines/conditioning.py)
    windows = of_sets(sets).fitting(contracts.modelled(windows))
    mem = pl.read_parquet(f"{run}/sets/membership.parquet")
    train = windows.filter(pl.col("split") == "train")
    test = windows.filter(pl.col("split") == "test")
    cells, rotations, spreads, shapes = [], [], [], []
    for mode in sorted(sets["mode"].unique().to_list()):
        t_mode = test.filter(pl.col("mode") == mode)
        if t_mode.height == 0:
            continue
        Xt, dt, _ = mode_trajectories(t_mode, mode)
        rs = reachable_size(t_mode["v0"].to_numpy(), Xt.shape[1], dt, a_lat)
        g_test = contracts.driver_units(t_mode)
        for alpha in sorted(sets.filter(pl.col("mode") == mode)["alpha"].unique().to_list()):
            sel = (pl.col("mode") == mode) & (pl.col("alpha") == alpha)
            plain = sets.filter(sel & (pl.col("calibration") == "none")).row(0, named=True)
            conf = sets.filter(sel & (pl.col("calibration") == "conformal")).row(0, named=True)
            m = mem.filter(sel & (pl.col("calibration") == "conformal"))
            fitting, held, lo, hi = fitting_tube(train, m, mode)
            Xc = mode_trajectories(held, mode)[0]
            g_cal = contracts.driver_units(held)
            by_window, by_driver = both_units(Xc, g_cal, lo, hi, alpha, conf)
            stored = (by_window.lower, by_window.upper)  # window unit, whichever was fitted

            def acc(lo_, hi_, X=Xt):
                return float(containment(X, lo_, hi_, tolerance)[0].mean())

            p_lo, p_hi = _tube(plain)
            cells.append({
                "mode": mode, "alpha": alpha, "n_test": len(Xt), "n_cal": conf["n_cal"],
                "cal_drivers": len(set(g_cal)),
                "plain_acc": acc(p_lo, p_hi), "plain_prec": _precision(p_lo, p_hi, dt, rs),
                "conf_acc": acc(*stored), "conf_prec": _precision(*stored, dt, rs),
                "q": by_window.quantile, "promise": by_window.coverage,
                "drv_acc": acc(by_driver.lower, by_driver.upper),
                "drv_prec": _precision(by_driver.lower, by_driver.upper, dt, rs),
                "drv_promise": by_driver.coverage})
            # rotation over the drivers the fitting tube never saw
            X_all = np.concatenate([Xc, Xt])
            g_all = np.concatenate([g_cal, g_test])
            scale = cal.score_scale(lo, hi)
            s_all = cal.conformity_scores(X_all, lo, hi, scale)
            unseen = sorted(set(g_all))
            k = len(set(g_cal))
            floor_q = -float((0.5 * (hi - lo) / scale).min())
            accs = np.array([a for a, _ in _rotate(s_all, g_all, unseen, k, alpha, floor_q)])
            rotations.append({"mode": mode, "alpha": alpha, "assignments": len(accs),
                              "mean": accs.mean(), "std": accs.std(), "min": accs.min(),
                              "fail": float(np.mean(accs < alpha - 0.03))})
            q_pool, _ = cal.conformal_threshold(s_all, alpha, cap=True)
            per = np.array([np.mean(s_all[g_all == d] <= q_pool) for d in unseen])
            n_test = len(unseen) - k
            spreads.append({"mode": mode, "alpha": alpha, "drivers": len(unseen),
                            "n_test": n_test, "std": float(per.std(ddof=1)),
                            "std3": float(per.std(ddof=1) / math.sqrt(n_test))})
            if scales and alpha >= 0.5:
                Xf = mode_trajectories(fitting, mode)[0]
                for name, (sl, su) in _scales(Xf, contracts.driver_units(fitting), lo, hi).items():
                    sc = np.maximum((lo[None] - X_all) / sl[None], (X_all - hi[None]) / su[None])
                    sc = sc.reshape(len(X_all), -1).max(axis=1)
                    lim = -float(((hi - lo) / (sl + su)).min())
                    got = list(_rotate(sc, g_all, unseen, k, alpha, lim))
                    size = [dt * float(((hi + q * su) - (lo - q * sl)).sum()) for _, q in got]
                    shapes.append({"mode": mode, "alpha": alpha, "scale": name,
                                   "acc": np.mean([a for a, _ in got]), "size": np.mean(size)})
    _print_cells(cells)
    _print_rotations(rotations, spreads)
    if shapes:
        _print_shapes(shapes)


def _print_cells(cells: list[dict]) -> None:
    print("| mode | alpha | n_test | n_cal (drivers) | plain acc | plain prec | conformal acc "
          "| conformal prec | q | promise | by-driver acc | by-driver prec | by-driver promise |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for c in cells:
        miss = "" if c["conf_acc"] >= c["alpha"] - 0.03 else " ✗"
        cost = c["plain_prec"] - c["conf_prec"]
        over = " ✗" if c["alpha"] >= 0.8 and cost > 0.1 else ""
        print(f"| {c['mode']} | {c['alpha']:.1f} | {c['n_test']} | {c['n_cal']} "
              f"({c['cal_drivers']}) | {c['plain_acc']:.3f} | {c['plain_prec']:.3f} | "
              f"{c['conf_acc']:.3f}{miss} | {c['conf_prec']:.3f} ({-cost:+.3f}{over}) | "
              f"{c['q']:.3f} | {c['promise']:.3f} | {c['drv_acc']:.3f} | {c['drv_prec']:.3f} | "
              f"{c['drv_promise']:.3f} |")
    n_acc = sum(c["conf_acc"] >= c["alpha"] - 0.03 for c in cells)
    hi = [c for c in cells if c["alpha"] >= 0.8]
    n_prec = sum(c["plain_prec"] - c["conf_prec"] <= 0.1 for c in hi)
    print(f"\naccuracy >= alpha - 0.03: {n_acc}/{len(cells)} cells; precision within 0.1 of "
          f"plain at alpha >= 0.8: {n_prec}/{len(hi)} cells\n")


def _print_rotations(rotations: list[dict], spreads: list[dict]) -> None:
    print("| mode | alpha | assignments | mean acc | std | worst | share < alpha - 0.03 "
          "| per-driver coverage std | std of a test-group mean |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r, s in zip(rotations, spreads):
        print(f"| {r['mode']} | {r['alpha']:.1f} | {r['assignments']} | {r['mean']:.3f} | "
              f"{r['std']:.3f} | {r['min']:.3f} | {r['fail']:.2f} | {s['std']:.3f} | "
              f"{s['std3']:.3f} |")


def _print_shapes(shapes: list[dict]) -> None:
    names = list(dict.fromkeys(r["scale"] for r in shapes))
    print("\n| mode | alpha | " + " | ".join(names) + " |")
    print("|---|---|" + "---|" * len(names))
    keys = list(dict.fromkeys((r["mode"], r["alpha"]) for r in shapes))
    for mode, alpha in keys:
        row = {r["scale"]: r for r in shapes if r["mode"] == mode and r["alpha"] == alpha}
        print(f"| {mode} | {alpha:.1f} | " + " | ".join(
            f"{row[n]['acc']:.3f} / {row[n]['size']:.0f}" for n in names) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="run folder with windows/ and sets/ (calibrate = both)")
    ap.add_argument("--tolerance", type=float,
                    default=float(config.defaults()["evaluate"]["tolerance"]))
    ap.add_argument("--scales", action="store_true", help="compare score units (section 4)")
    args = ap.parse_args()
    study(args.run, args.tolerance, args.scales)


if __name__ == "__main__":
    main()
