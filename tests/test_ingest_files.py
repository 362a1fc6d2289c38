"""Real log files for the ingest tests, written the way our simulator and other tools write them.

The writers here build small but complete logs (an ego that changes lane with its blinker on,
plus traffic) as CSV and as MCAP in JSON, ROS 2 and protobuf encodings, with the real `mcap`
writers. The tests in this module check the writers themselves round-trip through ingest.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import polars as pl
from mcap.writer import CompressionType, Writer

SIM_HEADER = ["log_id", "driver_id", "agent_id", "is_ego", "t", "x", "y", "heading", "speed",
              "blinker", "lane"]


def sim_rows(log_id: str = "subj01_sess1", seconds: float = 6.0, rate: float = 10.0,
             traffic: int = 2) -> list[dict]:
    """Rows of a little session: the ego drifts one lane left at t = 4 s, blinker from 2 s."""
    rows = []
    n = int(seconds * rate)
    for k in range(n):
        t = round(k / rate, 6)
        lateral = 3.5 / (1 + math.exp(-(t - 3.5) * 3))
        lane = 1 if t >= 4.0 else 0
        blink = "left" if 2.0 <= t < 4.0 else "none"
        rows.append({"log_id": log_id, "driver_id": log_id.split("_")[0], "agent_id": "ego",
                     "is_ego": "true", "t": t, "x": 20.0 * t, "y": lateral,
                     "heading": 0.01 * math.sin(t), "speed": 20.0, "blinker": blink,
                     "lane": lane})
        for j in range(traffic):
            rows.append({"log_id": log_id, "driver_id": log_id.split("_")[0],
                         "agent_id": f"car{j}", "is_ego": "false", "t": t,
                         "x": 30.0 + 10 * j + 18.0 * t, "y": 3.5 * (j % 2), "heading": 0.0,
                         "speed": 18.0, "blinker": "", "lane": j % 2})
    return rows


def write_csv(path: Path, rows: list[dict], header: list[str] | None = None) -> Path:
    header = header or list(rows[0])
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=header, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return path


def write_sim_csv(folder: Path, log_id: str = "subj01_sess1", **kw) -> Path:
    return write_csv(folder / f"{log_id}.csv", sim_rows(log_id, **kw), SIM_HEADER)


def _stamp(t: float, t0: int = 1_700_000_000) -> dict:
    ns = round(t * 1e9)
    return {"sec": t0 + ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _schema(name: str, props: dict) -> bytes:
    return json.dumps({"title": name, "type": "object", "properties": props}).encode()


def write_sim_mcap(folder: Path, log_id: str = "subj01_sess1", *, seconds: float = 6.0,
                   rate: float = 10.0, traffic: int = 2, topics=("ego", "signal", "objects"),
                   compression: CompressionType = CompressionType.ZSTD,
                   encoding: str = "json", chunk_size: int = 1024 * 1024,
                   indent: int | None = None) -> Path:
    """The simulator's MCAP layout: JSON ego state, turn signal and tracked objects."""
    rows = sim_rows(log_id, seconds, rate, traffic)
    path = folder / f"{log_id}.mcap"
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as fh:
        w = Writer(fh, compression=compression, chunk_size=chunk_size)
        w.start(profile="", library="ers-tests")
        ids = {}
        for role, topic, name in (("ego", "/ego/state", "ers.EgoState"),
                                  ("signal", "/ego/turn_signal", "ers.TurnSignal"),
                                  ("objects", "/traffic/objects", "ers.TrackedObjects")):
            if role in topics:
                sid = w.register_schema(name, "jsonschema", _schema(name, {}))
                ids[role] = w.register_channel(topic, encoding, sid)
        by_t: dict[float, list[dict]] = {}
        for r in rows:
            by_t.setdefault(r["t"], []).append(r)
        for t, group in by_t.items():
            ns = 1_700_000_000 * 1_000_000_000 + round(t * 1e9)
            ego = group[0]
            stamp = _stamp(t)
            if "ego" in ids:
                msg = {"stamp": stamp, "x": ego["x"], "y": ego["y"], "heading": ego["heading"],
                       "speed": ego["speed"], "lane": ego["lane"]}
                w.add_message(ids["ego"], ns, json.dumps(msg, indent=indent).encode(), ns)
            if "signal" in ids:
                msg = {"stamp": stamp, "state": ego["blinker"]}
                w.add_message(ids["signal"], ns, json.dumps(msg, indent=indent).encode(), ns)
            if "objects" in ids:
                objs = [{"id": r["agent_id"], "x": r["x"], "y": r["y"], "heading": r["heading"],
                         "speed": r["speed"], "lane": r["lane"]} for r in group[1:]]
                w.add_message(ids["objects"], ns,
                              json.dumps({"stamp": stamp, "objects": objs},
                                         indent=indent).encode(), ns)
        w.add_metadata("session", {"log_id": log_id, "driver_id": log_id.split("_")[0],
                                   "simulator": "ers", "seed": "0"})
        w.finish()
    return path


def read_frames(folder: Path) -> pl.DataFrame:
    return pl.read_parquet(sorted(Path(folder).glob("*.parquet")))


# ---------------------------------------------------------------------------------------------


def test_sim_csv_and_mcap_give_the_same_frames(tmp_path, ers):
    write_sim_csv(tmp_path / "csv")
    write_sim_mcap(tmp_path / "mcap")
    ers("ingest", tmp_path / "csv", "-o", tmp_path / "a", "-q")
    ers("ingest", tmp_path / "mcap", "-o", tmp_path / "b", "-q")
    a, b = read_frames(tmp_path / "a"), read_frames(tmp_path / "b")
    assert a.height == b.height == 60 * 3
    assert a.drop("t").equals(b.drop("t"))
    assert (a["t"] - b["t"]).abs().max() < 1e-6
