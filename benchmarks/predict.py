"""`ers predict` against issue 17's targets, on a bed made by the real pipeline.

Targets: 1 M agent-steps (every agent of the traffic bed, every 0.1 s) at one alpha in <= 30 s
and <= 1.5 GB peak RSS; `Predictor.predict` for one agent <= 1 ms median, for 200 agents
<= 5 ms.

The bed is a folder with `frames/`, `windows/`, `intent/`, `sets/` written by `ers ingest`,
`segment`, `train`, `fit` (for the traffic bed: `ers simulate --scenario traffic --logs 2
--duration 720`, ingested with `--mapping sim-csv`; docs/benchmarks-predict.md has the
commands). Measured:

- latency: `Predictor.predict` on states that carry their features (rows of one log's
  lattice), one agent and 200 agents of one lattice step, median of `--repeats` calls; and
  `predict(states, neighbours)` for one agent from 10 s of frames (features computed);
- throughput: `ers predict FRAMES --alpha A -o OUT` in its own process (wall time, peak RSS
  from os.wait4, agent-steps from its --json summary).

    /work/venv/bin/python benchmarks/predict.py --bed DIR [--frames FRAMES] [--alpha 1]
        [--repeats 300] [--skip-throughput] [--json]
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

import numpy as np
import polars as pl

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def latency(bed: Path, alpha: float, repeats: int) -> dict:
    from pipelines.predict import Predictor
    from pipelines.predict.scene import scene_steps
    from pipelines.predict.stream import log_frames

    p = Predictor.load(bed / "sets", bed / "intent", windows=bed / "windows", alphas=[alpha])
    log_id, frames = next(log_frames(bed / "frames"))
    rows = scene_steps(frames, p.settings)
    busiest = rows.group_by("k").len().sort("len", "k", descending=[True, False])["k"][0]
    scene = rows.filter(pl.col("k") == busiest)
    out = {"log": log_id, "agents_at_busiest_step": scene.height}

    def median_ms(fn) -> list[float]:
        """The median of `repeats` calls, in each of 3 rounds (a loaded machine moves them)."""
        fn()
        out = []
        for _ in range(3):
            ts = []
            for _ in range(repeats):
                t = time.perf_counter()
                fn()
                ts.append(time.perf_counter() - t)
            out.append(round(float(np.median(ts)) * 1e3, 3))
        return out

    for n in (1, 200):
        states = scene.head(n) if scene.height >= n else \
            rows.sample(n, seed=0, with_replacement=False)
        out[f"predict_{n}_ms"] = median_ms(lambda s=states: p.predict(s))
    # one agent from its last 10 s and its neighbours' (features computed, as segment does)
    t_end = float(scene["t"][0])
    recent = frames.filter((pl.col("t") > t_end - 10.0) & (pl.col("t") <= t_end + 1e-9))
    agent = scene["agent_id"][0]
    me = recent.filter(pl.col("agent_id") == agent)
    others = recent.filter(pl.col("agent_id") != agent)
    out["predict_from_frames_1_ms"] = median_ms(lambda: p.predict(me, others))
    out["frames_rows_for_that"] = recent.height
    return out


def throughput(bed: Path, alpha: float, frames: Path | None = None) -> dict:
    with tempfile.TemporaryDirectory(dir=bed) as tmp:
        cmd = [sys.executable, "-m", "ers_cli", "predict", str(frames or bed / "frames"),
               "--sets",
               str(bed / "sets"), "--model", str(bed / "intent"), "--windows",
               str(bed / "windows"), "--alpha", str(alpha), "-o", str(Path(tmp) / "pred"),
               "--json", "-q"]
        started = time.perf_counter()
        with tempfile.TemporaryFile() as so, tempfile.TemporaryFile() as se:
            proc = subprocess.Popen(cmd, cwd=ROOT, stdout=so, stderr=se)
            _, status, usage = os.wait4(proc.pid, 0)
            wall = time.perf_counter() - started
            so.seek(0)
            se.seek(0)
            stdout, stderr = so.read().decode(), se.read().decode()
        if os.waitstatus_to_exitcode(status) != 0:
            raise SystemExit(f"ers predict failed:\n{stderr}")
        summary = json.loads(stdout)
        size = sum(f.stat().st_size for f in (Path(tmp) / "pred").glob("*.parquet"))
    return {"command": "ers " + " ".join(cmd[3:]), "seconds": round(wall, 2),
            "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),
            "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 2),
            "agent_steps": summary["agent_steps"], "rows": summary["rows"],
            "logs": summary["logs"], "parquet_mb": round(size / 2**20, 1),
            "agent_steps_per_s": round(summary["agent_steps"] / wall)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bed", type=Path, required=True)
    ap.add_argument("--alpha", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--frames", type=Path, default=None,
                    help="frames to predict for the throughput (default: the bed's)")
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    result = {"utc": started, "load_before": os.getloadavg(),
              "latency": latency(a.bed, a.alpha, a.repeats)}
    if not a.skip_throughput:
        result["throughput"] = throughput(a.bed, a.alpha, a.frames)
    result["load_after"] = os.getloadavg()
    print(json.dumps(result, indent=2) if a.json else result)


if __name__ == "__main__":
    main()
