"""`ers simulate --scenario traffic`: several traffic logs, each in the requested layouts, and
their ground truth (lane changes, aborted blinker episodes, vehicles) as Parquet.

Folder layout (each layout in its own folder, so that ingesting one folder reads one layout):
`sim-csv/trafficNN.csv`, `ngsim/trafficNN.csv`, `highd/NN_tracks.csv` (+ `NN_tracksMeta.csv`,
`NN_recordingMeta.csv`, as in the dataset), `truth/{lane_changes,aborted,vehicles}.parquet`,
`manifest.json`. Everything is drawn from the seed: the same seed gives the same bytes.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import polars as pl

from pipelines import __version__
from pipelines.contracts import write_bytes_atomic
from pipelines.errors import UsageError
from pipelines.simulate import traffic_writers as tw
from pipelines.simulate.traffic import TrafficSpec, simulate_traffic

TRAFFIC_FORMATS = ("sim-csv", "ngsim", "highd")
FOLDERS = {"sim-csv": "sim-csv", "ngsim": "ngsim", "highd": "highd"}
MANIFEST = "manifest.json"
log = logging.getLogger("ers")


def traffic_formats(formats) -> tuple[str, ...]:
    """The layouts asked for (`csv` is the simulator's own, sim-csv)."""
    if isinstance(formats, str):
        formats = [f.strip() for f in formats.split(",") if f.strip()]
    names = tuple(dict.fromkeys("sim-csv" if f.lower() == "csv" else f.lower() for f in formats))
    unknown = [f for f in names if f not in TRAFFIC_FORMATS]
    if unknown or not names:
        raise UsageError(f"traffic formats must be a non-empty subset of "
                         f"{', '.join(TRAFFIC_FORMATS)}; got {', '.join(names) or 'nothing'}")
    return names


def simulate_traffic_logs(out_dir: str | Path, *, logs: int = 2, duration_s: float = 240.0,
                          vehicles: int = 180, lanes: int = 3, length_m: float = 3000.0,
                          formats=TRAFFIC_FORMATS, rate_hz: float = 10.0, seed: int = 0,
                          progress: Callable[[int, int], None] | None = None) -> dict:
    """Simulate `logs` traffic logs and write them; returns the summary dict `--json` prints."""
    fmts = traffic_formats(formats)
    if logs < 1:
        raise UsageError("traffic logs must be at least 1")
    if abs(rate_hz - 10.0) > 1e-9:
        raise UsageError(f"the traffic scenario logs at 10 Hz (NGSIM's rate; highD's files are "
                         f"resampled to 25 Hz); got rate_hz {rate_hz}")
    spec = TrafficSpec(lanes=lanes, duration_s=duration_s, vehicles=vehicles,
                       length_m=length_m, rate_hz=rate_hz)
    started = time.perf_counter()
    out = Path(out_dir)
    key = int(seed) % 2**64
    entries, written = [], []
    truth = {"lane_changes": [], "aborted": [], "vehicles": []}
    sim_seconds = 0.0
    for i in range(1, logs + 1):
        log_id = f"traffic{i:02d}"
        t0 = time.perf_counter()
        tl = simulate_traffic(log_id, spec, np.random.default_rng([key, 14, i, 0]))
        sim_seconds += time.perf_counter() - t0
        files: dict[str, str] = {}
        blobs: dict[str, bytes] = {}
        if "sim-csv" in fmts or "ngsim" in fmts:
            df = tw.rows(tl, np.random.default_rng([key, 14, i, 1]))
            if "sim-csv" in fmts:
                blobs[f"sim-csv/{log_id}.csv"] = tw.sim_csv(tl, df)
                files["sim-csv"] = f"sim-csv/{log_id}.csv"
            if "ngsim" in fmts:
                blobs[f"ngsim/{log_id}.csv"] = tw.ngsim_csv(tl, df)
                files["ngsim"] = f"ngsim/{log_id}.csv"
            rows = df.height
            del df
        else:
            rows = int(tl.present.sum())
        if "highd" in fmts:
            df25 = tw.rows(tl, np.random.default_rng([key, 14, i, 2]), tw.HIGHD_RATE_HZ)
            for name, data in tw.highd_files(tl, df25, i).items():
                blobs[f"highd/{name}"] = data
            files["highd"] = f"highd/{i:02d}_tracks.csv"
            del df25
        for rel, data in blobs.items():
            write_bytes_atomic(data, out / rel)
        written.extend(blobs)
        lc, ab, veh = tw.truth_tables(tl)
        truth["lane_changes"].append(lc)
        truth["aborted"].append(ab)
        truth["vehicles"].append(veh)
        signalled = lc.filter(pl.col("blinker_onset").is_not_null())
        entries.append({
            "log_id": log_id, "files": files, "source_log_ids": _source_ids(log_id, i, files),
            "rows": rows, "vehicles": veh.height,
            "trucks": int(veh["class"].eq("truck").sum()),
            "duration_s": spec.duration_s, "lane_changes": lc.height,
            "signalled": signalled.height, "without_blinker": lc.height - signalled.height,
            "aborted": ab.height, "overlaps_resolved": tl.interventions,
        })
        log.info("%s: %d vehicles, %d rows, %d lane changes (%d without blinker), %d aborted "
                 "blinker episodes -> %s", log_id, veh.height, rows, lc.height,
                 lc.height - signalled.height, ab.height, ", ".join(files.values()))
        if progress is not None:
            progress(i, logs)
    for name, parts in truth.items():
        rel = f"truth/{name}.parquet"
        buf = _parquet(pl.concat(parts))
        write_bytes_atomic(buf, out / rel)
        written.append(rel)
    _remove_stale(out, set(written))
    totals = {
        "logs": logs, "vehicles": sum(e["vehicles"] for e in entries),
        "rows": sum(e["rows"] for e in entries),
        "lane_changes": sum(e["lane_changes"] for e in entries),
        "without_blinker": sum(e["without_blinker"] for e in entries),
        "aborted": sum(e["aborted"] for e in entries),
        "duration_s": round(logs * spec.duration_s, 1),
    }
    manifest = {
        "simulator": "ers", "version": __version__, "scenario": "traffic", "seed": int(seed),
        "rate_hz": rate_hz, "formats": list(fmts), "highd_rate_hz": tw.HIGHD_RATE_HZ,
        "ngsim_epoch_ms": tw.NGSIM_EPOCH_MS,
        "road": {"lanes": lanes, "lane_width": spec.lane_width, "length_m": spec.length_m,
                 "lane_boundaries_y": [k * spec.lane_width for k in range(lanes + 1)],
                 "truck_lanes": [0] if lanes == 2 else [0, 1]},
        "spec": {k: getattr(spec, k) for k in spec.__dataclass_fields__},
        "totals": totals, "logs": entries,
        "truth": {n: f"truth/{n}.parquet" for n in truth},
    }
    write_bytes_atomic((json.dumps(manifest, indent=1) + "\n").encode(), out / MANIFEST)
    return {"output": str(out), "scenario": "traffic", **totals, "files": written + [MANIFEST],
            "simulation_seconds": round(sim_seconds, 2),
            "seconds": round(time.perf_counter() - started, 2)}


def _source_ids(log_id: str, i: int, files: dict) -> dict:
    """The log_id `ers ingest` gives each rendering (presets take it from the file name)."""
    return {fmt: (log_id if fmt == "sim-csv" else Path(rel).name[: -len(".csv")])
            for fmt, rel in files.items()}


def _parquet(df: pl.DataFrame) -> bytes:
    import io

    buf = io.BytesIO()
    df.write_parquet(buf, compression="zstd", statistics=False)
    return buf.getvalue()


def _remove_stale(out: Path, keep: set[str]) -> None:
    """Delete files an earlier traffic run listed and this one did not rewrite."""
    old = out / MANIFEST
    if not old.is_file():
        return
    try:
        listed = json.loads(old.read_text())
        if listed.get("scenario") != "traffic":
            return
        names = [f for e in listed.get("logs", []) for f in e["files"].values()]
        names += [f.replace("_tracks.csv", s) for f in names if f.endswith("_tracks.csv")
                  for s in ("_tracksMeta.csv", "_recordingMeta.csv")]
    except (ValueError, KeyError, TypeError, AttributeError):
        return
    for rel in names:
        path = out / rel
        if rel not in keep and path.suffix == ".csv" and path.is_file():
            path.unlink()
            log.info("removed stale %s from an earlier run", rel)


__all__ = ["TRAFFIC_FORMATS", "simulate_traffic_logs", "traffic_formats"]
