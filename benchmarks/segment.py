"""Segmentation throughput and intent-classifier figures, against the targets of issue 5.

1. Throughput (always): `segment` on generated frames (target: 1 million frames < 10 s). The
   frames are a fleet of logs on a straight two-lane road at 10 Hz, one ego and three traffic
   cars per log, ego lane changes every ~40 s (blinker 1.5 s before a 4 s move) and a 4 s gap
   between scenarios.
2. Full traffic (with `--traffic DIR`, a frames folder of `ers simulate --scenario traffic` +
   `ers ingest`): every vehicle an ego with its neighbours; the logs are repeated under new
   log ids until `--traffic-frames` frames (target: 1 million frames < 10 s), segmented log by
   log as `ers segment` does, with the peak RSS of this process.
3. Memory (with `--traffic DIR --memory OUT`): the traffic logs repeated under new log ids up
   to `--traffic-frames` frames, written to OUT/frames one checksummed file per log (as
   `ers ingest` writes them); then `ers segment` and `ers train --frames` run as separate
   processes, each with its peak RSS, wall and CPU time (`os.wait4`). Target (issue 14): each
   <= 2 GB at 10 M rows.
4. Intent (with `--frames DIR`, e.g. `ers simulate` + `ers ingest` output): `segment`, then
   `train_intent` with the frames, on held-out drivers (targets: test accuracy >= 0.9, median
   lead time >= 1.0 s, < 1 false alarm per 10 minutes of lane keeping).

    /work/venv/bin/python benchmarks/segment.py [--frames-count 1000000] [--repeat 3]
        [--frames DIR] [--classifier auto] [--traffic DIR --traffic-frames 1000000]
        [--memory OUT [--stages segment,train]]

Figures go to docs/benchmarks-intent.md with the command that produced them.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import polars as pl

from pipelines import contracts
from pipelines.segment import segment, segment_options

ARGS = ("horizon", "dt", "stride", "test_fraction", "split_by", "max_gap", "neighbour_radius")


def fleet(n_frames: int, seed: int = 0) -> pl.DataFrame:
    """At least `n_frames` frames: logs of 4 agents x 4680 steps, scenarios of 56 s + a gap."""
    rng = np.random.default_rng(seed)
    agents, steps, rate = 4, 5000, 10.0
    t = np.arange(steps) / rate
    scenario = (t // 60).astype(int)
    keep = (t % 60) < 56                         # a 4 s hole between scenarios
    t = t[keep]
    scenario = scenario[keep]
    local = t - scenario * 60
    n_logs = max(1, math.ceil(n_frames / (agents * len(t))))
    parts = []
    for log in range(n_logs):
        speed = rng.uniform(15, 20)
        # one ego lane change per scenario, direction alternating lane 0 -> 1 -> 0
        onset = rng.uniform(10, 40, scenario.max() + 1)
        frac = np.clip((local - (onset[scenario] + 1.5)) / 4.0, 0, 1)
        shape = 0.5 - 0.5 * np.cos(math.pi * frac)
        up = scenario % 2 == 0
        clean = np.where(up, 1.85 + 3.7 * shape, 5.55 - 3.7 * shape)
        heading = np.gradient(clean, t) / speed
        y = clean + rng.normal(0, 0.01, len(t))
        blink_on = (local >= onset[scenario]) & (frac < 1)
        blinker = np.where(blink_on, np.where(up, "left", "right"), "none")
        x = speed * local
        log_id = f"log{log:04d}"
        cols = {
            "log_id": [log_id] * len(t), "agent_id": ["ego"] * len(t),
            "driver_id": [f"driver{log % 10}"] * len(t), "is_ego": np.ones(len(t), bool),
            "t": t, "x": x, "y": y, "heading": heading, "speed": np.full(len(t), speed),
            "blinker": blinker, "lane": (y >= 3.7).astype(np.int32),
        }
        parts.append(pl.DataFrame(cols))
        for a in range(agents - 1):
            lane = a % 2
            v = rng.uniform(12, 22)
            parts.append(pl.DataFrame({
                "log_id": [log_id] * len(t), "agent_id": [f"car{a}"] * len(t),
                "driver_id": [None] * len(t), "is_ego": np.zeros(len(t), bool), "t": t,
                "x": rng.uniform(-40, 60) + v * local, "y": np.full(len(t), 1.85 + 3.7 * lane),
                "heading": np.zeros(len(t)), "speed": np.full(len(t), v),
                "blinker": [None] * len(t), "lane": np.full(len(t), lane, np.int32),
            }, schema_overrides={"driver_id": pl.String, "blinker": pl.String}))
    return contracts.validate(pl.concat(parts), contracts.FRAMES)


def throughput(n_frames: int, repeat: int) -> dict:
    df = fleet(n_frames)
    opts = segment_options()
    args = {k: opts[k] for k in ARGS}
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        windows = segment(df, **args, seed=0)
        times.append(time.perf_counter() - start)
    counts = dict(windows.group_by("mode").len().iter_rows())
    return {"frames": df.height, "windows": windows.height, "modes": counts,
            "seconds": [round(s, 3) for s in times], "best_s": round(min(times), 3),
            "frames_per_s": round(df.height / min(times))}


def traffic(frames_dir: str, n_frames: int, repeat: int) -> dict:
    """Segment full-traffic frames (each log repeated under new ids up to `n_frames`)."""
    import resource
    import tempfile

    base = contracts.read_table(frames_dir, contracts.FRAMES)
    copies = max(1, math.ceil(n_frames / base.height))
    opts = segment_options()
    args = {k: opts[k] for k in ARGS}
    with tempfile.TemporaryDirectory() as tmp:
        for c in range(copies):
            part = base.with_columns(log_id=pl.col("log_id") + f"-copy{c}")
            for lg, df in part.partition_by("log_id", as_dict=True).items():
                df.write_parquet(Path(tmp) / f"{lg[0]}.parquet")
        times = []
        for _ in range(repeat):
            start = time.perf_counter()
            windows = segment(tmp, **args, seed=0)
            times.append(time.perf_counter() - start)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"frames": base.height * copies, "logs": base["log_id"].n_unique() * copies,
            "agents_per_log": round(base.group_by("log_id").agg(pl.col("agent_id").n_unique())
                                    ["agent_id"].mean(), 1),
            "windows": windows.height, "seconds": [round(t, 3) for t in times],
            "best_s": round(min(times), 3), "frames_per_s": round(base.height * copies
                                                                    / min(times)),
            "peak_rss_mb": round(peak, 1)}


def repeated_logs(frames_dir: str, n_frames: int, out: Path) -> dict:
    """The logs of `frames_dir` repeated under new log ids (`<log>-copy<c>`) until at least
    `n_frames` rows, one contract file per log in `out` (page checksums, as ingest writes)."""
    base = contracts.read_table(frames_dir, contracts.FRAMES)
    copies = max(1, math.ceil(n_frames / base.height))
    out.mkdir(parents=True, exist_ok=True)
    logs = base.partition_by("log_id", as_dict=True)
    for c in range(copies):
        for (lg,), df in logs.items():
            contracts.write_table(df.with_columns(log_id=pl.lit(f"{lg}-copy{c}")),
                                  out / f"{lg}-copy{c}.parquet", contracts.FRAMES)
    return {"frames": base.height * copies, "logs": len(logs) * copies,
            "vehicles_per_log": round(base.group_by("log_id").agg(pl.col("agent_id")
                                                                  .n_unique())["agent_id"]
                                      .mean(), 1)}


def stage_process(*args: str) -> dict:
    """Run `python -m ers_cli ARGS` from the checkout: exit code, wall, CPU and peak RSS."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    env = dict(os.environ, PYTHONPATH=str(root))
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "ers_cli", *map(str, args)], cwd=root,
                            env=env, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return {"exit": proc.returncode, "wall_s": round(time.perf_counter() - start, 1),
            "cpu_s": round(usage.ru_utime + usage.ru_stime, 1),
            "peak_rss_mb": round(usage.ru_maxrss / 1024, 1)}


def memory(frames_dir: str, n_frames: int, out: str, stages: list[str]) -> dict:
    """`ers segment` and `ers train --frames` on many repeated traffic logs, as processes."""
    out_dir = Path(out)
    frames = out_dir / "frames"
    if any(frames.glob("*.parquet")):  # built by an earlier run: reused (said in the output)
        import pyarrow.parquet as pq

        files = sorted(frames.glob("*.parquet"))
        built = {"frames": sum(pq.ParquetFile(f).metadata.num_rows for f in files),
                 "logs": len(files), "reused_frames": True}
    else:
        built = repeated_logs(frames_dir, n_frames, frames)
    runs = {}
    if "segment" in stages:
        runs["segment"] = stage_process("segment", frames, "-o", out_dir / "windows", "-q",
                                        "--force")
    if "train" in stages:
        runs["train"] = stage_process("train", out_dir / "windows", "--frames", frames, "-o",
                                      out_dir / "intent", "-q", "--force")
    windows = out_dir / "windows" / "windows.parquet"
    if windows.is_file():
        import pyarrow.parquet as pq

        meta = pq.ParquetFile(windows).metadata
        built.update(windows=meta.num_rows, windows_row_groups=meta.num_row_groups,
                     windows_file_mb=round(windows.stat().st_size / 2**20, 1))
    return {**built, **runs}


def intent(frames_dir: str, classifier: str) -> dict:
    from pipelines.intent import train_intent

    frames = contracts.read_table(frames_dir, contracts.FRAMES)
    opts = segment_options()
    start = time.perf_counter()
    windows = segment(frames, **{k: opts[k] for k in ARGS}, seed=0)
    seg_s = time.perf_counter() - start
    start = time.perf_counter()
    _, metrics, summary = train_intent(windows, frames=frames, classifier=classifier, seed=0)
    train_s = time.perf_counter() - start
    row = metrics.row(0, named=True)
    return {"frames": frames.height, "windows": windows.height,
            "modes": {f"{m}/{s}": n for m, s, n in
                      windows.group_by("mode", "split").len().sort("mode", "split").iter_rows()},
            "segment_s": round(seg_s, 2), "train_s": round(train_s, 2),
            "classifier": summary["classifier"], "params": summary["params"],
            "detector_tuning": summary["detector_tuning"],
            "metrics": {k: v for k, v in row.items() if k != "predictor"}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames-count", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--frames", default=None, help="frames folder for the intent figures")
    ap.add_argument("--classifier", default="auto")
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--traffic", default=None, help="frames folder of full traffic")
    ap.add_argument("--traffic-frames", type=int, default=1_000_000)
    ap.add_argument("--memory", default=None,
                    help="folder for the memory run (with --traffic): frames, windows, intent")
    ap.add_argument("--stages", default="segment,train")
    a = ap.parse_args()
    out = {}
    if not a.skip_throughput:
        out["throughput"] = throughput(a.frames_count, a.repeat)
    if a.traffic and a.memory:
        out["memory"] = memory(a.traffic, a.traffic_frames, a.memory, a.stages.split(","))
    elif a.traffic:
        out["traffic"] = traffic(a.traffic, a.traffic_frames, a.repeat)
    if a.frames:
        out["intent"] = intent(a.frames, a.classifier)
    print(json.dumps(out, indent=2, default=str))


if __name__ == "__main__":
    main()
