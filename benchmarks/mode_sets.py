"""Predicted mode sets against the oracle and the single predicted mode, from `ers evaluate`.

Reads the metrics folders `ers evaluate --model` wrote (a model with mode sets) and prints, as
Markdown for docs/benchmarks-conditioning.md ("Predicted mode sets"), per labelled mode and
alpha: held-out accuracy / precision of the `oracle`, `predicted` and `predicted_set` rows,
the share of windows whose set holds two modes (a hull), and the largest accuracy gap of each
source to the oracle (issue 16's target: within 0.05).

    /work/venv/bin/python benchmarks/mode_sets.py NAME=METRICS [NAME=METRICS ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import polars as pl

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.contracts import MODE_SOURCES as SOURCES  # noqa: E402
from pipelines.evaluate import HULL_JOIN  # noqa: E402


def table(name: str, folder: str) -> str:
    m = pl.read_parquet(f"{folder}/metrics.parquet")
    if "calibration" in m.columns:
        m = m.filter(pl.col("calibration") == "none")
    w = pl.read_parquet(f"{folder}/windows.parquet", columns=["mode", "alpha", "mode_source",
                                                              "used_mode"])
    hulls = (w.filter(pl.col("mode_source") == "predicted_set")
             .group_by("mode", "alpha")
             .agg(pl.col("used_mode").str.contains(HULL_JOIN, literal=True).mean().alias("both")))
    lines = [f"### {name}", "",
             "| mode | alpha | n test | oracle acc / prec | predicted acc / prec | "
             "predicted_set acc / prec | sets with both modes |", "|---|---|---|---|---|---|---|"]
    gaps = {s: 0.0 for s in SOURCES[1:]}
    for (mode, alpha), part in sorted(m.group_by("mode", "alpha"), key=lambda kv: (
            kv[0][0] != "lane_keep", -kv[0][1])):
        got = {r["mode_source"]: r for r in part.iter_rows(named=True)}
        cells = []
        for s in SOURCES:
            r = got.get(s)
            cells.append("—" if r is None else f"{r['accuracy']:.3f} / {r['precision']:.3f}")
            if r is not None and s != "oracle":
                gaps[s] = max(gaps[s], abs(r["accuracy"] - got["oracle"]["accuracy"]))
        both = hulls.filter((pl.col("mode") == mode) & (pl.col("alpha") == alpha))["both"]
        share = f"{both[0]:.1%}" if both.len() else "—"
        lines.append(f"| {mode} | {alpha:g} | {got['oracle']['n_test']} | "
                     + " | ".join(cells) + f" | {share} |")
    lines += ["", "Largest |source - oracle| accuracy: " + ", ".join(
        f"{s} {g:.3f}" for s, g in gaps.items())]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("metrics", nargs="+", help="NAME=METRICS folder of `ers evaluate --model`")
    for spec in ap.parse_args().metrics:
        name, folder = spec.split("=", 1)
        print(table(name, folder), "\n", flush=True)


if __name__ == "__main__":
    main()
