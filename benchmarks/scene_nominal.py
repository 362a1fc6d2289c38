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
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import polars as pl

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("datasets", nargs="+", help="NAME=WINDOWS (a windows folder or file)")
    args = ap.parse_args()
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


if __name__ == "__main__":
    main()
