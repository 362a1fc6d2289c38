"""`ers simulate`: realistic driving logs for the paper's lane-change experiment.

Subjects drive sessions of scenarios on a straight two-lane road (IDM car-following, MOBIL
lane changes, blinkers, aborted changes, distracted drifts, logging noise); each session is
written as CSV and/or MCAP in exactly the formats `ers ingest` reads, with a `manifest.json` of
ground truth. Everything is drawn from the seed: the same seed gives byte-identical files. See
docs/simulator.md.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipelines import __version__
from pipelines.contracts import write_bytes_atomic
from pipelines.errors import UsageError
from pipelines.simulate.drivers import Subject, draw_subject
from pipelines.simulate.scenario import LANE_CENTRES, LANE_WIDTH, VEHICLE_LENGTH
from pipelines.simulate.session import Session, build_session
from pipelines.simulate.writers import EPOCH_S, session_csv, session_mcap

__all__ = ["EPOCH_S", "FORMATS", "Session", "Subject", "simulate"]

FORMATS = ("csv", "mcap")
MANIFEST = "manifest.json"
log = logging.getLogger("ers")


def simulate(out_dir: str | Path, *, subjects: int, lane_changes: int,
             formats: tuple[str, ...] | list[str] = FORMATS, rate_hz: float = 10.0,
             seed: int = 0, sessions: int = 1, interleave: bool = False,
             progress: Callable[[int, int], None] | None = None) -> dict:
    """Simulate `subjects` x `sessions` logs holding `lane_changes` completed ego lane changes.

    The lane changes are shared out evenly over the logs; each log runs scenarios until it has
    its share. With one format the files go straight into `out_dir`; with both, every log is
    written twice, into `out_dir/csv/` and `out_dir/mcap/`, unless `interleave` is set, in
    which case logs alternate between the formats and each is written once into `out_dir`
    (so that ingesting the folder never counts a session twice). Returns a summary dict.
    """
    formats = _check(subjects, lane_changes, formats, rate_hz, sessions)
    started = time.perf_counter()
    out = Path(out_dir)
    key = int(seed) % 2**64  # negative seeds are valid too
    logs = [(s, m) for s in range(1, subjects + 1) for m in range(1, sessions + 1)]
    base, extra = divmod(lane_changes, len(logs))
    drivers = {s: draw_subject(np.random.default_rng([key, s, 0]), f"subj{s:02d}")
               for s in range(1, subjects + 1)}
    entries, written = [], []
    for i, (s, m) in enumerate(logs):
        log_id = f"subj{s:02d}_sess{m}"
        rng = np.random.default_rng([key, s, m])
        session = build_session(drivers[s], log_id, base + (i < extra), rate_hz, rng)
        if interleave and len(formats) > 1:
            targets = [(formats[i % len(formats)], out)]
        elif len(formats) > 1:
            targets = [(fmt, out / fmt) for fmt in formats]
        else:
            targets = [(formats[0], out)]
        files = []
        for fmt, folder in targets:
            data = session_csv(session) if fmt == "csv" else session_mcap(session, int(seed))
            path = folder / f"{log_id}.{fmt}"
            write_bytes_atomic(data, path)
            files.append(path.relative_to(out).as_posix())
        written.extend(files)
        entries.append(_log_entry(session, files))
        log.info("%s: %d scenarios, %d lane changes (%d aborted), %.0f s -> %s", log_id,
                 len(session.scenarios), session.completed, session.aborted,
                 session.duration, ", ".join(files))
        if progress is not None:
            progress(i + 1, len(logs))
    _remove_stale(out, set(written))
    totals = {
        "logs": len(entries),
        "scenarios": sum(e["scenarios"] for e in entries),
        "lane_changes": sum(e["lane_changes"]["completed"] for e in entries),
        "aborted": sum(e["lane_changes"]["aborted"] for e in entries),
        "frames": sum(e["frames"] for e in entries),
        "duration_s": round(sum(e["duration_s"] for e in entries), 1),
    }
    manifest = {
        "simulator": "ers", "version": __version__, "seed": int(seed), "rate_hz": rate_hz,
        "subjects": subjects, "sessions_per_subject": sessions,
        "lane_changes_target": lane_changes, "formats": list(formats),
        "interleave": bool(interleave), "stamp_epoch_s": EPOCH_S,
        "road": {"lanes": 2, "lane_width": LANE_WIDTH, "lane_centres_y": LANE_CENTRES.tolist(),
                 "vehicle_length": VEHICLE_LENGTH},
        "totals": totals,
        "drivers": {d.driver_id: d.as_dict() for d in drivers.values()},
        "logs": entries,
    }
    write_bytes_atomic((json.dumps(manifest, indent=1) + "\n").encode(), out / MANIFEST)
    return {"output": str(out), **totals, "lane_changes_target": lane_changes,
            "files": written + [MANIFEST],
            "seconds": round(time.perf_counter() - started, 2)}


def _check(subjects, lane_changes, formats, rate_hz, sessions) -> tuple[str, ...]:
    if isinstance(formats, str):
        formats = [f.strip() for f in formats.split(",") if f.strip()]
    formats = tuple(dict.fromkeys(f.lower() for f in formats))
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise UsageError(f"formats must be a non-empty subset of {', '.join(FORMATS)}; "
                         f"got {', '.join(formats) or 'nothing'}")
    if subjects < 1 or sessions < 1:
        raise UsageError("subjects and sessions must be at least 1")
    if lane_changes < 1:
        raise UsageError("lane_changes must be at least 1")
    if not 1.0 <= rate_hz <= 100.0:
        raise UsageError(f"rate_hz must be between 1 and 100, got {rate_hz}")
    return formats


def _log_entry(session: Session, files: list[str]) -> dict:
    events = session.events
    done = [e for e in events if e["status"] == "completed"]
    return {
        "log_id": session.log_id, "driver_id": session.driver_id, "files": files,
        "frames": session.frames.height, "duration_s": round(session.duration, 3),
        "scenarios": len(session.scenarios),
        "lane_changes": {
            "completed": session.completed, "aborted": session.aborted,
            "left": sum(e["direction"] == "left" for e in done),
            "right": sum(e["direction"] == "right" for e in done),
            "without_blinker": sum(e["t_blinker"] is None for e in done),
        },
        "scenario_list": session.scenarios,
        "events": events,
    }


def _remove_stale(out: Path, keep: set[str]) -> None:
    """Delete logs that an earlier run listed in its manifest and this run did not rewrite, so
    a smaller rerun into the same folder does not leave old sessions for ingest to find."""
    old = out / MANIFEST
    if not old.is_file():
        return
    try:
        listed = [f for e in json.loads(old.read_text()).get("logs", []) for f in e["files"]]
    except (ValueError, KeyError, TypeError, AttributeError):
        return
    for rel in listed:
        path = out / rel
        if rel not in keep and path.suffix in (".csv", ".mcap") and path.is_file():
            path.unlink()
            log.info("removed stale %s from an earlier run", rel)
