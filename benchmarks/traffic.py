"""The traffic test bed against the targets of issue 14, through the real CLI.

One command: `ers simulate --scenario traffic` (or a folder it wrote), then `ers ingest`,
`ers segment`, `ers train --frames` and, with `--fit`, `ers fit --alpha 1`, each as its own
process (peak RSS from os.wait4, wall time), and the figures against the ground truth in
`truth/*.parquet`:

- recall: share of ground-truth *signalled* lane changes with a lane_change window of that
  vehicle that contains the crossing (t0 <= t_cross <= t0 + horizon) and whose lateral
  displacement in its own frame reaches half a lane width in the change's direction
  (max over steps of s * y[k] >= lane_width / 2, s = +1 left, -1 right; y[0] = 0);
- precision: share of lane_change windows (those flagged `aborted` left out when the column
  exists) that contain a ground-truth crossing of that vehicle;
- lane_keep windows that contain a crossing, or whose lateral displacement max |y[k]| exceeds
  1.2 m;
- the alpha = 1 lane_keep tube's width upper_y - lower_y at its last step, against the lane
  width (with --fit);
- the intent classifier's test figures as `ers train` reports them (metrics.json): the window
  classifier's accuracy, balanced accuracy and per-class recall at t0, the online detector's
  per-window accuracy, balanced accuracy and per-class recall (docs/intent.md, "Detection
  accuracy"), its median lead and false alarms, converted to per 10 minutes of lane keeping;
- peak RSS and wall time of every stage. Figures taken on a shared machine are loaded.

    /work/venv/bin/python benchmarks/traffic.py [--bed DIR | --logs 2 --duration 240]
        [--source sim-csv|ngsim|highd] [--mapping FILE] [--fit] [--work DIR] [--json]

With `--source sim-csv` and a code base whose ingest refuses a driver_id that varies within a
file, the run falls back to a mapping with `driver_id = "none"` and says so (`fallback`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import polars as pl

ROOT = Path(__file__).resolve().parents[1]
KEEP_LIMIT_M = 1.2


def run_stage(name: str, args: list[str], log: list[dict], cwd: Path = ROOT) -> dict:
    """Run `python -m ers_cli ARGS`; record exit code, wall time and the child's peak RSS."""
    cmd = [sys.executable, "-m", "ers_cli", *map(str, args)]
    started = time.perf_counter()
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=out, stderr=err,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        seconds = time.perf_counter() - started
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read().decode(errors="replace"), err.read().decode(errors="replace")
    entry = {"stage": name, "command": "ers " + " ".join(map(str, args)),
             "exit": proc.returncode, "seconds": round(seconds, 2),
             "peak_rss_mb": round(usage.ru_maxrss / 1024.0, 1)}
    if proc.returncode != 0:
        entry["error"] = stderr.strip().splitlines()[-1] if stderr.strip() else ""
    log.append(entry)
    entry["stdout"] = stdout
    return entry


def _json(entry: dict) -> dict:
    try:
        return json.loads(entry["stdout"])
    except (ValueError, KeyError):
        return {}


def source_inputs(bed: Path, source: str) -> str:
    return {"sim-csv": str(bed / "sim-csv"), "ngsim": str(bed / "ngsim"),
            "highd": str(bed / "highd" / "*_tracks.csv")}[source]


def truth(bed: Path, source: str) -> tuple[pl.DataFrame, pl.DataFrame, dict]:
    """Ground truth with log_id / agent_id as ingest names them for `source`."""
    man = json.loads((bed / "manifest.json").read_text())
    ids = {e["log_id"]: e["source_log_ids"].get(source) for e in man["logs"]}
    lc = pl.read_parquet(bed / "truth" / "lane_changes.parquet")
    ab = pl.read_parquet(bed / "truth" / "aborted.parquet")

    def rename(df: pl.DataFrame) -> pl.DataFrame:
        agent = (pl.col("agent_id") if source == "sim-csv"
                 else pl.col("vehicle").cast(pl.String))
        return df.with_columns(pl.col("log_id").replace_strict(ids, return_dtype=pl.String),
                               agent.alias("agent_id"))

    return rename(lc), rename(ab), man


def read_windows(path: Path) -> tuple[pl.DataFrame, dict]:
    """All windows of a file or folder (one or more Parquet files), and the frame-related
    metadata keys the segmenter recorded, if any (e.g. the window frame)."""
    import pyarrow.parquet as pq

    files = sorted(path.rglob("*.parquet")) if path.is_dir() else [path]
    wins = pl.concat([pl.read_parquet(f) for f in files], how="diagonal_relaxed")
    meta = {}
    for f in files[:1]:
        raw = pq.read_schema(f).metadata or {}
        for k, v in raw.items():
            key = k.decode(errors="replace")
            if any(s in key.lower() for s in ("frame", "aborted", "lane")):
                meta[key] = v.decode(errors="replace")[:200]
    return wins, meta


def window_figures(windows: pl.DataFrame, lc: pl.DataFrame, lane_width: float) -> dict:
    """Recall, precision and lane-keeping figures of the windows against the crossings."""
    horizon = float((windows["x"].list.len().max() - 1) * windows["dt"][0]) if windows.height \
        else 0.0
    w = windows.with_columns(
        pl.col("mode").str.starts_with("lane_change").alias("is_lc"),
        pl.col("y").list.max().alias("y_max"), pl.col("y").list.min().alias("y_min"),
        (pl.col("t0") + horizon).alias("t1"))
    has_aborted = "aborted" in w.columns
    crossings = lc.select("log_id", "agent_id", pl.col("t").alias("t_cross"), "direction",
                          "blinker_onset")
    pairs = w.select("window_id", "log_id", "agent_id", "t0", "t1", "is_lc", "y_max", "y_min",
                     *(["aborted"] if has_aborted else [])).join(
        crossings, on=["log_id", "agent_id"], how="inner").filter(
        (pl.col("t_cross") >= pl.col("t0")) & (pl.col("t_cross") <= pl.col("t1")))
    half = lane_width / 2.0
    reach = pl.when(pl.col("direction") == "left").then(pl.col("y_max")) \
        .otherwise(-pl.col("y_min"))
    lc_pairs = pairs.filter(pl.col("is_lc")).with_columns((reach >= half).alias("crosses"))
    signalled = lc.filter(pl.col("blinker_onset").is_not_null())
    key = ["log_id", "agent_id", "t_cross"]
    found = lc_pairs.group_by(key).agg(pl.col("crosses").any())
    sig = signalled.select("log_id", "agent_id", pl.col("t").alias("t_cross")).join(
        found, on=key, how="left")
    lc_windows = w.filter(pl.col("is_lc"))
    if has_aborted:
        lc_windows = lc_windows.filter(~pl.col("aborted").fill_null(False))
    holding = pairs.filter(pl.col("is_lc")).select("window_id").unique()
    keep = w.filter(~pl.col("is_lc"))
    keep_cross = pairs.filter(~pl.col("is_lc")).select("window_id").unique()
    keep_lat = keep.with_columns(pl.max_horizontal(pl.col("y_max"), -pl.col("y_min"))
                                 .alias("lat"))
    n_sig = sig.height
    n_lcw = lc_windows.height
    return {
        "horizon_s": horizon,
        "windows": w.height, "lane_change_windows": int(w["is_lc"].sum()),
        "lane_change_windows_not_aborted": n_lcw,
        "aborted_column": has_aborted,
        "aborted_windows": int(w.filter(pl.col("is_lc"))["aborted"].fill_null(False).sum())
        if has_aborted else None,
        "lane_keep_windows": keep.height,
        "truth_lane_changes": lc.height, "truth_signalled": n_sig,
        "signalled_with_window": int(sig["crosses"].is_not_null().sum()),
        "signalled_with_crossing_window": int(sig["crosses"].fill_null(False).sum()),
        "recall": _share(int(sig["crosses"].fill_null(False).sum()), n_sig),
        "precision": _share(lc_windows.join(holding, on="window_id").height, n_lcw),
        "lane_keep_with_crossing": keep_cross.height,
        "lane_keep_over_1_2m": int((keep_lat["lat"] > KEEP_LIMIT_M).sum()),
        "lane_keep_max_lateral_m": round(float(keep_lat["lat"].max() or 0.0), 3),
        "lane_keep_lateral_p99_m": round(float(keep_lat["lat"].quantile(0.99) or 0.0), 3),
    }


def _share(k: int, n: int) -> float | None:
    return round(k / n, 4) if n else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bed", help="a folder `ers simulate --scenario traffic` wrote (else one "
                                  "is simulated into the work folder)")
    ap.add_argument("--logs", type=int, default=2)
    ap.add_argument("--duration", type=float, default=240.0)
    ap.add_argument("--vehicles", type=int, default=180)
    ap.add_argument("--road-length", type=float, default=3000.0,
                    help="m; 9000 gives 260-280k rows per 240 s log")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--source", choices=["sim-csv", "ngsim", "highd"], default="sim-csv")
    ap.add_argument("--mapping", help="mapping for ingest (default: the preset of --source)")
    ap.add_argument("--fit", action="store_true", help="also `ers fit --alpha 1`")
    ap.add_argument("--fit-time-limit", type=float, default=30.0)
    ap.add_argument("--work", help="folder for the stage outputs (default: a temporary one)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)
    work = Path(args.work or tempfile.mkdtemp(prefix="ers-traffic-"))
    work.mkdir(parents=True, exist_ok=True)
    stages: list[dict] = []
    started = time.perf_counter()
    bed = Path(args.bed) if args.bed else work / "bed"
    if not args.bed:
        fmts = "sim-csv" if args.source == "sim-csv" else f"sim-csv,{args.source}"
        run_stage("simulate", ["simulate", "-o", bed, "--scenario", "traffic", "--logs",
                               args.logs, "--duration", args.duration, "--vehicles",
                               args.vehicles, "--road-length", args.road_length, "--formats",
                               fmts, "--seed", args.seed, "--json", "-q"], stages)
        if stages[-1]["exit"]:
            return _finish(args, stages, {}, started)
    lc, ab, man = truth(bed, args.source)
    lane_width = float(man["road"]["lane_width"])
    frames, windows, intent = work / "frames", work / "windows", work / "intent"
    mapping = args.mapping or args.source
    ingest = run_stage("ingest", ["ingest", source_inputs(bed, args.source), "-o", frames,
                                  "--mapping", mapping, "--json", "-q"], stages)
    fallback = None
    if ingest["exit"] == 2 and args.source == "sim-csv" and args.mapping is None \
            and "driver_id changes" in ingest.get("error", ""):
        fallback = work / "sim-csv-one-driver.toml"
        fallback.write_text('name = "sim-csv-one-driver"\nextends = "sim-csv"\n\n'
                            '[log]\ndriver_id = "none"\n')
        stages[-1]["superseded"] = True
        ingest = run_stage("ingest", ["ingest", source_inputs(bed, args.source), "-o", frames,
                                      "--mapping", fallback, "--json", "-q"], stages)
    figures: dict = {"source": args.source, "bed": str(bed),
                     "fallback_mapping": 'driver_id = "none"' if fallback else None,
                     "logs": man["totals"]["logs"], "vehicles": man["totals"]["vehicles"],
                     "rows": man["totals"]["rows"], "lane_width": lane_width,
                     "truth_aborted_episodes": ab.height}
    if ingest["exit"]:
        return _finish(args, stages, figures, started)
    seg = run_stage("segment", ["segment", frames, "-o", windows, "--json", "-q"], stages)
    if seg["exit"]:
        return _finish(args, stages, figures, started)
    wins, meta = read_windows(windows)
    figures["windows_metadata"] = meta
    figures.update(window_figures(wins, lc, lane_width))
    figures["test_drivers"] = wins.filter(pl.col("split") == "test")["driver_id"].n_unique()
    figures["test_logs"] = wins.filter(pl.col("split") == "test")["log_id"].n_unique()
    tr = run_stage("train", ["train", windows, "-o", intent, "--frames", frames, "--json", "-q"],
                   stages)
    if tr["exit"] == 0:
        figures["intent"] = intent_figures(intent)
    if args.fit:
        sets = work / "sets"
        fit = run_stage("fit", ["fit", windows, "-o", sets, "--alpha", "1", "--time-limit",
                                args.fit_time_limit, "--json", "-q"], stages)
        if fit["exit"] == 0:
            figures["tubes"] = tube_figures(sets, lane_width)
    return _finish(args, stages, figures, started)


def intent_figures(folder: Path) -> dict:
    """What `ers train` reports for the pooled model on the test split; false alarms are per
    minute of lane keeping summed over vehicles, so x10 is per 10 minutes per vehicle."""
    path = folder / "metrics.json"
    if not path.is_file():
        return {}
    m = json.loads(path.read_text())
    pooled = m.get("metrics", {}).get("pooled", {})
    keys = ("classifier", "n_train", "n_test", "accuracy", "balanced_accuracy", "roc_auc",
            "recall_lane_keep", "recall_lane_change", "detection_accuracy",
            "detection_balanced_accuracy", "detection_recall_lane_keep",
            "detection_recall_lane_change", "lane_changes", "detected", "lead_time_median",
            "lead_time_p10", "lead_time_p90", "false_alarms", "lane_keep_minutes",
            "false_alarms_per_minute", "lane_keep_alarm_fraction")
    out = {k: pooled[k] for k in keys if k in pooled}
    if isinstance(out.get("false_alarms_per_minute"), (int, float)):
        out["false_alarms_per_10_minutes"] = round(10.0 * out["false_alarms_per_minute"], 3)
    return out


def tube_figures(folder: Path, lane_width: float) -> dict:
    sets = pl.read_parquet(folder / "sets.parquet")
    out = {}
    for row in sets.filter(pl.col("alpha") == 1.0).iter_rows(named=True):
        width = float(row["upper_y"][-1] - row["lower_y"][-1])
        out[row["mode"]] = {"last_step_width_m": round(width, 3),
                            "lane_widths": round(width / lane_width, 3),
                            "n_train": row["n_train"], "status": row["status"]}
    return out


def _finish(args, stages: list[dict], figures: dict, started: float) -> int:
    for s in stages:
        s.pop("stdout", None)
    figures["stages"] = stages
    figures["seconds_total"] = round(time.perf_counter() - started, 1)
    peak = {s["stage"]: s["peak_rss_mb"] for s in stages if not s.get("superseded")}
    figures["peak_rss_mb"] = peak
    failed = [s for s in stages if s["exit"] and not s.get("superseded")]
    if args.json:
        print(json.dumps(figures, indent=1, default=float))
    else:
        for s in stages:
            flag = " (superseded by the fallback)" if s.get("superseded") else ""
            print(f"{s['stage']:>9}: exit {s['exit']}, {s['seconds']:7.1f} s, peak RSS "
                  f"{s['peak_rss_mb']:7.1f} MB{flag}" + (f"  {s.get('error', '')}"
                                                         if s["exit"] else ""))
        for k, v in figures.items():
            if k not in ("stages", "peak_rss_mb"):
                print(f"{k}: {v}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["window_figures"]
