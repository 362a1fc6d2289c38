"""Which scene features the `scene` condition's nominal should read: the alpha = 1 tube, fast.

For each windows table and candidate nominal, the x residuals of the training windows (x - v0 t
less the nominal, fitted with `pipelines.conditioning.fit_nominal` on the train split), their
pointwise min/max (the alpha = 1 tube along x, which is what a MILP at alpha = 1 returns), its
x-extent (the Riemann sum dt * sum_t (upper - lower), m s) and the share of held-out windows
of the mode whose residuals stay inside it along x. No solver: at alpha = 1 the tube is the
hull, so this screens candidates in seconds; docs/benchmarks-conditioning.md ("The scene
condition") has the figures, and `benchmarks/conditioning.py` then scores the chosen nominal
at every alpha.

    /work/venv/bin/python benchmarks/scene_nominal.py NAME=WINDOWS [NAME=WINDOWS ...]

`pooled` fits one nominal on every mode's training windows (what ers ships); `per-mode` one per
mode, to see what the pooled nominal gives up. Under the table, what `condition = "auto"`
chooses on each table's training windows, and why (`pipelines.conditioning.resolve_condition`).

`--lateral` adds the screen behind the nominal's lateral part (session 15): per mode, the
slope of the final y on the start's lane offset over the training windows (right changes
mirrored) and the 5-95% spread of that y before and after; then, for lane changes, the spread
of y at 1.5 / 2.5 / 3.5 / 5 s on the test drivers less a fit on the training drivers, for
richer feature sets (`LATERAL_CANDIDATES`): whether the scene predicts a change's timing.

`--floor` adds what no linear nominal on a candidate's features can beat: per mode and step,
the coefficients that make the training windows' hull along x narrowest (a Chebyshev fit, one
LP per step by HiGHS), its x-extent on those windows, and held out, the x-extent of the test
windows' residuals and their share inside the training hull.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import polars as pl
from scipy.optimize import linprog

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines import contracts  # noqa: E402
from pipelines.conditioning import SCENE_FEATURES as LEAD  # noqa: E402
from pipelines.conditioning import AUTO, Conditioning, fit_nominal, resolve_condition  # noqa: E402

CANDIDATES = {
    "speed (no nominal)": (),
    "acceleration only": ("f_accel",),
    "SCENE_FEATURES (shipped: acceleration, lead)": LEAD,
    "+ time to collision": LEAD + ("f_lead_ttc",),
    "+ ego speed, time to collision (session 8's)": ("f_speed",) + LEAD + ("f_lead_ttc",),
    "+ headway": LEAD + ("f_lead_headway",),
    "+ desired speed, lane speed": LEAD + ("f_speed_deficit", "f_lane_speed_rel"),
    "+ desired speed, lane speed, speed change over 1 s":
        LEAD + ("f_speed_deficit", "f_lane_speed_rel", "f_speed_change_1s"),
}


#: `--lateral`: the signed lateral state (mirrored with a right change), then the scene, then
#: the target lane's neighbours (left ones for a left change)
LATERAL_STATE = ("f_lane_offset", "f_lateral_velocity_now", "f_lateral_accel_now",
                 "f_lateral_velocity_fit")
LATERAL_SCENE = ("f_speed", "f_accel", "f_lead_present", "f_lead_gap", "f_lead_rel_speed",
                 "f_speed_deficit")
LATERAL_CANDIDATES = {
    "offset": ("f_lane_offset",),
    "lateral state": LATERAL_STATE,
    "+ scene": LATERAL_STATE + LATERAL_SCENE,
    "+ target lane": LATERAL_STATE + LATERAL_SCENE + ("target_lead_gap", "target_rear_gap",
                                                      "target_lead_rel_speed"),
}


def _windows(path: str) -> pl.DataFrame:
    p = Path(path)
    w = pl.read_parquet(p / "windows.parquet" if p.is_dir() else p)
    return contracts.modelled(w)


def _x(df: pl.DataFrame) -> np.ndarray:
    """x - v0 t of every window, as the `speed` condition holds it."""
    x = np.array(df["x"].to_list())
    return x - Conditioning("speed").offset(df["v0"].to_numpy(), x.shape[1], float(df["dt"][0]))


def rows(name: str, w: pl.DataFrame) -> list[str]:
    train, test = w.filter(pl.col("split") == "train"), w.filter(pl.col("split") == "test")
    dt = float(w["dt"][0])
    out = []
    for label, features in CANDIDATES.items():
        if any(f not in w.columns for f in features):
            continue
        cells = []
        for pooled in (True, False):
            for mode in contracts.MODES:
                tr_m = train.filter(pl.col("mode") == mode)
                te_m = test.filter(pl.col("mode") == mode)
                if tr_m.height == 0 or te_m.height == 0:
                    cells.append("—")
                    continue
                rt, re = _x(tr_m), _x(te_m)
                if features:
                    nominal = fit_nominal(train if pooled else tr_m, features=features)
                    rt = rt - nominal.predict(tr_m, rt.shape[1])
                    re = re - nominal.predict(te_m, re.shape[1])
                lo, hi = rt.min(axis=0), rt.max(axis=0)
                inside = ((re >= lo - 1e-9) & (re <= hi + 1e-9)).all(axis=1).mean()
                cells.append(f"{dt * (hi - lo).sum():.1f} / {inside:.3f}")
        out.append(f"| {name} | {label} | " + " | ".join(cells) + " |")
    return out


def narrowest(r: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(steps, 1 + features): per step, the linear nominal whose residuals span the least,
    min u - l subject to l <= r_i - F_i b <= u, centred (the intercept is (l + u) / 2)."""
    n, k = F.shape
    A = np.block([[-F, np.zeros((n, 1)), -np.ones((n, 1))],
                  [F, np.ones((n, 1)), np.zeros((n, 1))]])
    cost = np.r_[np.zeros(k), -1.0, 1.0]
    coef = np.zeros((r.shape[1], k + 1))
    for t in range(1, r.shape[1]):  # (every window starts at 0)
        fit = linprog(cost, A_ub=A, b_ub=np.r_[-r[:, t], r[:, t]],
                      bounds=[(None, None)] * (k + 2), method="highs")
        coef[t] = np.r_[(fit.x[k] + fit.x[k + 1]) / 2.0, fit.x[:k]]
    return coef


def floor_rows(name: str, w: pl.DataFrame) -> list[str]:
    train, test = w.filter(pl.col("split") == "train"), w.filter(pl.col("split") == "test")
    dt = float(w["dt"][0])
    out = []
    for label, features in CANDIDATES.items():
        if not features or any(f not in w.columns for f in features):
            continue
        for mode in contracts.MODES:
            tr_m = train.filter(pl.col("mode") == mode)
            te_m = test.filter(pl.col("mode") == mode)
            if tr_m.height == 0 or te_m.height == 0:
                continue
            Ft, Fe = (d.select(features).to_numpy().astype(np.float64) for d in (tr_m, te_m))
            coef = narrowest(_x(tr_m), Ft)
            rt = _x(tr_m) - coef[:, 0] - Ft @ coef[:, 1:].T
            re = _x(te_m) - coef[:, 0] - Fe @ coef[:, 1:].T
            lo, hi = rt.min(axis=0), rt.max(axis=0)
            inside = ((re >= lo - 1e-9) & (re <= hi + 1e-9)).all(axis=1).mean()
            out.append(f"| {name} | {label} | {mode} | {dt * (hi - lo).sum():.1f} | "
                       f"{dt * (re.max(axis=0) - re.min(axis=0)).sum():.1f} | {inside:.3f} |")
    return out


def _spread(v: np.ndarray) -> float:
    return float(np.ptp(np.quantile(v, [0.05, 0.95])))


def _signed(df: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """(y with right changes mirrored, the mirror's sign per window)."""
    side = df["direction"].to_numpy() if "direction" in df.columns else np.full(df.height, None)
    sign = np.where(side == "right", -1.0, 1.0)
    return np.array(df["y"].to_list()) * sign[:, None], sign


def lateral_rows(name: str, w: pl.DataFrame) -> list[str]:
    """Per mode, the final y's slope on the lane offset and its spread before and after."""
    out = []
    for mode in ("lane_keep", "lane_change"):
        train = w.filter((pl.col("split") == "train") & (pl.col("mode") == mode))
        Y, sign = _signed(train)
        off = train["f_lane_offset"].to_numpy() * sign
        A = np.c_[np.ones(len(off)), off]
        coef = np.linalg.lstsq(A, Y[:, -1], rcond=None)[0]
        out.append(f"| {name} | {mode} | {coef[1]:.3f} | {_spread(Y[:, -1]):.3f} -> "
                   f"{_spread(Y[:, -1] - A @ coef):.3f} m |")
    return out


def timing_rows(name: str, w: pl.DataFrame) -> list[str]:
    """Lane changes: the test drivers' spread of y at four times, less a fit on the training
    drivers of each candidate feature set."""
    lc = w.filter(pl.col("mode") == "lane_change")
    Y, sign = _signed(lc)
    left = sign > 0
    cols = {f: lc[f].to_numpy() * (sign if f in LATERAL_STATE else 1.0)
            for f in LATERAL_CANDIDATES["+ scene"]}
    for slot, what in (("lead_gap", "gap"), ("rear_gap", "gap"),
                       ("lead_rel_speed", "rel_speed")):
        kind = slot.split("_")[0]
        cols[f"target_{slot}"] = np.where(left, lc[f"f_left_{kind}_{what}"].to_numpy(),
                                          lc[f"f_right_{kind}_{what}"].to_numpy())
    train = (lc["split"] == "train").to_numpy()
    steps = [int(round(t / float(lc["dt"][0]))) for t in (1.5, 2.5, 3.5, 5.0)]
    out = []
    for label, features in LATERAL_CANDIDATES.items():
        A = np.c_[np.ones(lc.height), np.stack([cols[f] for f in features], axis=1)]
        cells = []
        for k in steps:
            coef = np.linalg.lstsq(A[train], Y[train, k], rcond=None)[0]
            cells.append(f"{_spread(Y[~train, k] - Y[train, k].mean()):.2f} -> "
                         f"{_spread(Y[~train, k] - A[~train] @ coef):.2f}")
        out.append(f"| {name} | {label} | " + " | ".join(cells) + " |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("datasets", nargs="+", help="NAME=WINDOWS (a windows folder or file)")
    ap.add_argument("--floor", action="store_true",
                    help="also the narrowest hull a linear nominal on each candidate can give")
    ap.add_argument("--lateral", action="store_true",
                    help="only the lateral screens: the final y on the lane offset, and the "
                         "lane changes' timing on held-out drivers")
    args = ap.parse_args()
    if args.lateral:
        tables = {n: _windows(p) for n, _, p in (s.partition("=") for s in args.datasets)}
        print("| dataset | mode | slope of the final y on the lane offset | 5-95% spread of "
              "the final y: raw -> less the offset's part |\n|---|---|---|---|")
        for name, w in tables.items():
            print("\n".join(lateral_rows(name, w)))
        print("\n| dataset | lane changes' y fitted on | 5-95% spread on test drivers at 1.5 s "
              "| 2.5 s | 3.5 s | 5 s |\n|---|---|---|---|---|---|")
        for name, w in tables.items():
            print("\n".join(timing_rows(name, w)))
        return
    print("| dataset | nominal | pooled: lane keeping x-extent (m s) / held-out x-accuracy | "
          "pooled: lane changing | per-mode: lane keeping | per-mode: lane changing |")
    print("|---|---|---|---|---|---|")
    tables = {}
    for spec in args.datasets:
        name, _, path = spec.partition("=")
        tables[name] = _windows(path)
        for line in rows(name, tables[name]):
            print(line)
    print("\n| dataset | training windows | `auto` | why |\n|---|---|---|---|")
    for name, w in tables.items():
        train = w.filter(pl.col("split") == "train")
        choice = resolve_condition(AUTO, train)
        print(f"| {name} | {train.height} | {choice.condition} | {choice.why} |")
    if args.floor:
        print("\n| dataset | nominal | mode | narrowest training hull along x (m s) | "
              "test windows' hull | held-out x-accuracy |\n|---|---|---|---|---|---|")
        for name, w in tables.items():
            for line in floor_rows(name, w):
                print(line)


if __name__ == "__main__":
    main()
