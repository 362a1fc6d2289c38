"""Logs of whole traffic (NGSIM, highD, many drivers in one file) through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pytest
from test_ingest_files import read_frames, sim_rows, write_csv, write_sim_mcap

NGSIM_HEADER = ["Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y",
                "Global_X", "Global_Y", "v_length", "v_Width", "v_Class", "v_Vel", "v_Acc",
                "Lane_ID", "Preceding", "Following", "Space_Headway", "Time_Headway"]
HIGHD_HEADER = ["frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity",
                "xAcceleration", "yAcceleration", "frontSightDistance", "backSightDistance",
                "dhw", "thw", "ttc", "precedingXVelocity", "precedingId", "followingId",
                "leftPrecedingId", "leftAlongsideId", "leftFollowingId", "rightPrecedingId",
                "rightAlongsideId", "rightFollowingId", "laneId"]


def ngsim_rows(vehicles: int = 4, steps: int = 30, ft_per_step: float = 5.0) -> list[dict]:
    """NGSIM-layout rows (10 Hz, feet, ms): vehicle v in lane 1 + v % 3 at 40 + 5v ft/s."""
    rows = []
    for k in range(steps):
        for v in range(1, vehicles + 1):
            step = ft_per_step + 0.5 * v
            rows.append({"Vehicle_ID": v, "Frame_ID": k + 1, "Total_Frames": steps,
                         "Global_Time": 1118846980200 + 100 * k, "Local_X": 6.0 + 12 * (v % 3),
                         "Local_Y": 20.0 * v + step * k, "Global_X": 0, "Global_Y": 0,
                         "v_length": 15, "v_Width": 6, "v_Class": 2, "v_Vel": step * 10,
                         "v_Acc": 0, "Lane_ID": 1 + v % 3, "Preceding": 0, "Following": 0,
                         "Space_Headway": 0, "Time_Headway": 0})
    return rows


def highd_rows(vehicles: int = 3, frames: int = 50) -> list[dict]:
    """highD-layout rows (25 Hz, metres, image axes): vehicle v at 20 + 4v m/s."""
    rows = []
    for f in range(1, frames + 1):
        for v in range(1, vehicles + 1):
            vx = 20.0 + 4 * v
            row = dict.fromkeys(HIGHD_HEADER, 0)
            row.update({"frame": f, "id": v, "x": 10.0 * v + vx * f / 25, "y": 20.0 + 3.7 * v,
                        "xVelocity": vx, "yVelocity": 0.0, "laneId": 2 + v % 2})
            rows.append(row)
    return rows


def _ingest(ers, src, out, *args, expect=0):
    proc = ers("ingest", src, "-o", out, "--json", *args, expect=expect)
    return json.loads(proc.stdout) if expect == 0 else proc


# ---------------------------------------------------------------------------------------------
# drivers per row


def test_ngsim_and_highd_presets_give_every_vehicle_its_own_driver(tmp_path, ers):
    write_csv(tmp_path / "ngsim" / "us101.csv", ngsim_rows(), NGSIM_HEADER)
    write_csv(tmp_path / "highd" / "01_tracks.csv", highd_rows(), HIGHD_HEADER)
    # a highD folder also holds each recording's metadata tables: not logs, left out
    (tmp_path / "highd" / "01_tracksMeta.csv").write_text("id,width,height,class\n1,4.5,1.8,Car\n")
    (tmp_path / "highd" / "01_recordingMeta.csv").write_text("id,frameRate\n1,25\n")
    _ingest(ers, tmp_path / "ngsim", tmp_path / "f1", "--mapping", "ngsim")
    summary = _ingest(ers, tmp_path / "highd", tmp_path / "f2", "--mapping", "highd")
    assert [log["log_id"] for log in summary["logs"]] == ["01_tracks"]
    assert sorted((Path(i["source"]).name, i["reason"]) for i in summary["ignored"]) == [
        ("01_recordingMeta.csv", "highD recording metadata, not a log"),
        ("01_tracksMeta.csv", "highD per-vehicle metadata, not a log")]
    for out, log in ((tmp_path / "f1", "us101"), (tmp_path / "f2", "01_tracks")):
        df = read_frames(out)
        pairs = df.select("agent_id", "driver_id").unique().sort("agent_id")
        assert pairs["driver_id"].to_list() == [f"{log}:{a}" for a in pairs["agent_id"]]
        assert pairs.height == df["agent_id"].n_unique() >= 3


def _varying_driver_csv(folder, log_id="fleet"):
    """A sim-layout file whose driver_id changes between agents (one log, three drivers)."""
    rows = sim_rows(log_id, seconds=4.0, traffic=2)
    for r in rows:
        r["driver_id"] = {"ego": "anna", "car0": "ben", "car1": "calm"}[r["agent_id"]]
    return write_csv(folder / f"{log_id}.csv", rows)


@pytest.mark.parametrize("chunked", [False, True])
def test_a_driver_column_may_vary_within_one_file(tmp_path, ers, chunked):
    src = _varying_driver_csv(tmp_path / "logs")
    args = ["--mapping", "sim-csv"]
    if chunked:
        conf = tmp_path / "c.toml"
        conf.write_text("[ingest]\nstream_mb = 0\nchunk_mb = 0.002\nbucket_rows = 30\n")
        args += ["--config", conf]
    summary = _ingest(ers, src, tmp_path / "out", *args)
    assert summary["written"] == 1
    df = read_frames(tmp_path / "out")
    drivers = dict(df.select("agent_id", "driver_id").unique().iter_rows())
    assert drivers == {"ego": "anna", "car0": "ben", "car1": "calm"}
    assert df["log_id"].unique().to_list() == ["fleet"]


def test_a_log_id_column_still_holds_one_log(tmp_path, ers):
    rows = sim_rows("a", seconds=2.0)
    rows[-1]["log_id"] = "b"
    src = write_csv(tmp_path / "logs" / "a.csv", rows)
    proc = _ingest(ers, src, tmp_path / "out", expect=2)
    assert "log_id changes from 'a' to 'b'" in proc.stderr.decode()


def test_agent_drivers_in_an_mcap_log(tmp_path, ers):
    write_sim_mcap(tmp_path / "logs", "s1")
    (tmp_path / "m.toml").write_text('extends = "sim-mcap"\n[log]\ndriver_id = "agent"\n')
    _ingest(ers, tmp_path / "logs", tmp_path / "out", "--mapping", tmp_path / "m.toml")
    df = read_frames(tmp_path / "out")
    drivers = dict(df.select("agent_id", "driver_id").unique().iter_rows())
    assert drivers == {"ego": "s1:ego", "car0": "s1:car0", "car1": "s1:car1"}


def test_agent_is_a_driver_id_only(tmp_path, ers):
    (tmp_path / "m.toml").write_text('extends = "sim-csv"\n[log]\nlog_id = "agent"\n')
    src = _varying_driver_csv(tmp_path / "logs")
    proc = _ingest(ers, src, tmp_path / "out", "--mapping", tmp_path / "m.toml", expect=2)
    assert "log_id" in proc.stderr.decode() and not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------------------------
# the mapped heading and speed against the motion of the positions


def _compass_log(folder, agents=3, steps=40):
    """Cars driving east (+x) at 10 + 2a m/s, heading written as a compass angle in degrees
    (90 = east) and speed in km/h."""
    rows = []
    for k in range(steps):
        for a in range(agents):
            v = 10.0 + 2 * a
            rows.append({"time": round(0.1 * k, 3), "car": f"c{a}", "px": 5.0 * a + v * 0.1 * k,
                         "py": 3.7 * a, "compass": 90.0, "kmh": v * 3.6})
    return write_csv(folder / "compass.csv", rows)


def _compass_mapping(path, convention=None, speed="km/h", extra=""):
    units = f'heading = "{convention}"\n' if convention else ""
    path.write_text(f"""{extra}format = "csv"
[fields]
t = "time"
agent_id = "car"
x = "px"
y = "py"
heading = "compass"
speed = "kmh"
[units]
angle = "deg"
speed = "{speed}"
{units}[ego]
select = "all"
""")
    return path


@pytest.mark.parametrize("chunked", [False, True])
def test_a_compass_heading_read_with_the_default_convention_is_refused(tmp_path, ers, chunked):
    src = _compass_log(tmp_path / "logs")
    args = ["--mapping", _compass_mapping(tmp_path / "m.toml")]
    if chunked:
        (tmp_path / "c.toml").write_text("[ingest]\nstream_mb = 0\nchunk_mb = 0.001\n"
                                         "bucket_rows = 1\n")  # agents in 1-row pieces
        args += ["--config", tmp_path / "c.toml"]
    proc = _ingest(ers, src, tmp_path / "out", *args, expect=2)
    err = proc.stderr.decode().strip()
    assert len(err.splitlines()) == 1 and not (tmp_path / "out").exists()
    assert str(src) in err and "median 90 deg" in err and "agent 'c" in err
    assert "cw_from_north" in err and "--accept-motion" in err and "column 'heading'" in err


def test_the_right_convention_passes_and_accepting_keeps_the_wrong_one(tmp_path, ers):
    src = _compass_log(tmp_path / "logs")
    _ingest(ers, src, tmp_path / "ok", "--mapping",
            _compass_mapping(tmp_path / "ok.toml", "cw_from_north"))
    assert read_frames(tmp_path / "ok")["heading"].abs().max() == pytest.approx(0.0, abs=1e-9)
    _ingest(ers, src, tmp_path / "kept", "--mapping", _compass_mapping(tmp_path / "m.toml"),
            "--accept-motion")
    assert read_frames(tmp_path / "kept")["heading"].to_list()[0] == pytest.approx(1.5708, 1e-4)
    _ingest(ers, src, tmp_path / "kept2", "--mapping",
            _compass_mapping(tmp_path / "m2.toml", extra="accept_motion = true\n"))
    (tmp_path / "c.toml").write_text("[ingest]\naccept_motion = true\n")
    _ingest(ers, src, tmp_path / "kept3", "--mapping", tmp_path / "m.toml",
            "--config", tmp_path / "c.toml")


def test_a_speed_unit_read_wrongly_is_refused_with_a_hint(tmp_path, ers):
    src = _compass_log(tmp_path / "logs")
    proc = _ingest(ers, src, tmp_path / "out", "--mapping",
                   _compass_mapping(tmp_path / "m.toml", "cw_from_north", speed="m/s"),
                   expect=2)
    err = proc.stderr.decode().strip()
    assert "median 3.6 x the speed implied" in err and "km/h read as m/s" in err
    assert "[units] speed (now 'm/s')" in err and not (tmp_path / "out").exists()


def test_ngsim_positions_in_metres_read_as_feet_are_refused(tmp_path, ers):
    rows = ngsim_rows()
    for r in rows:  # a file converted to metres, still read with the preset's feet
        r["Local_Y"] *= 0.3048
    write_csv(tmp_path / "logs" / "us101.csv", rows, NGSIM_HEADER)
    proc = _ingest(ers, tmp_path / "logs", tmp_path / "out", "--mapping", "ngsim", expect=2)
    err = proc.stderr.decode()
    assert "3.28 x" in err and "speed in ft/s read as m/s, or positions in metres" in err


# ---------------------------------------------------------------------------------------------
# --mapping auto and paths inside mappings


def _foxglove_json(path):
    from mcap.writer import Writer

    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("foxglove.PoseInFrame", "jsonschema", b"{}")
        cid = w.register_channel("/ego/pose", "json", sid)
        for k in range(20):
            msg = {"timestamp": {"sec": 1_700_000_000, "nsec": k * 50_000_000},
                   "frame_id": "map", "pose": {"position": {"x": 1.0 * k, "y": 0.0, "z": 0.0},
                                               "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}
            w.add_message(cid, k, json.dumps(msg).encode(), k)
        w.finish()
    return path


def _preset_file(kind, folder):
    from test_ingest_files import SIM_HEADER, write_sim_csv
    from test_ingest_mappings import write_ros2

    folder.mkdir(parents=True, exist_ok=True)
    if kind == "ngsim":
        return write_csv(folder / "us101.csv", ngsim_rows(), NGSIM_HEADER)
    if kind == "highd":
        return write_csv(folder / "01_tracks.csv", highd_rows(), HIGHD_HEADER)
    if kind == "generic-csv":
        rows = [{k: r[k] for k in ("t", "agent_id", "x", "y")} for r in sim_rows()]
        return write_csv(folder / "plain.csv", rows)
    if kind == "sim-csv":
        assert SIM_HEADER
        return write_sim_csv(folder)
    if kind == "sim-mcap":
        return write_sim_mcap(folder)
    if kind == "ros2-autoware":
        return write_ros2(folder / "drive.mcap")
    return _foxglove_json(folder / "fox.mcap")


@pytest.mark.parametrize("preset", ["ngsim", "highd", "generic-csv", "sim-csv", "sim-mcap",
                                    "ros2-autoware", "foxglove"])
def test_mapping_auto_recognises_every_preset(tmp_path, ers, preset):
    src = _preset_file(preset, tmp_path / "logs")
    summary = _ingest(ers, src, tmp_path / "out")  # --mapping auto is the default
    assert [log["mapping"] for log in summary["logs"]] == [preset]
    assert summary["rows"] > 0


def test_a_file_no_preset_fits_lists_the_presets_escaped(tmp_path, ers):
    src = tmp_path / "odd.csv"
    src.write_bytes(b"when,where\n1,2\n")
    err = _ingest(ers, src, tmp_path / "out", expect=2).stderr.decode()
    assert "no preset recognised" in err and "'when', 'where'" in err
    assert "ngsim" in err and len(err.strip().splitlines()) == 1
    src.write_bytes(b"when,\xffwhere\n1,2\n")  # not UTF-8: refused before any preset fits
    err = _ingest(ers, src, tmp_path / "out", expect=2).stderr.decode()
    assert "row 1: the header line is not UTF-8 text ('\\xffwhe' at byte offset 5)" in err
    src.write_bytes(b"when,\x01where\n1,2\n")
    err = _ingest(ers, src, tmp_path / "out", expect=2).stderr.decode()
    assert "row 1: the header line holds binary bytes ('when,\\x01where\\n')" in err


def test_relative_extends_resolves_against_the_mapping_folder(tmp_path, ers):
    (tmp_path / "maps" / "base").mkdir(parents=True)
    (tmp_path / "maps" / "base" / "cars.toml").write_text(
        'extends = "sim-csv"\n[log]\ndriver_id = "value:someone"\n')
    (tmp_path / "maps" / "mine.toml").write_text('extends = "base/cars.toml"\n')
    src = _preset_file("sim-csv", tmp_path / "logs")
    # the CLI runs in the project folder, where base/cars.toml is not: only the mapping's
    # own folder has it
    _ingest(ers, src, tmp_path / "out", "--mapping", tmp_path / "maps" / "mine.toml")
    assert read_frames(tmp_path / "out")["driver_id"].unique().to_list() == ["someone"]
    (tmp_path / "maps" / "broken.toml").write_text('extends = "base/none.toml"\n')
    err = _ingest(ers, src, tmp_path / "out2", "--mapping", tmp_path / "maps" / "broken.toml",
                  expect=2).stderr.decode()
    assert f"{tmp_path / 'maps' / 'broken.toml'}: extends = 'base/none.toml'" in err
    assert str(tmp_path / "maps" / "base" / "none.toml") in err


# ---------------------------------------------------------------------------------------------
# the time origin


@pytest.mark.parametrize("chunked", [False, True])
def test_frames_keep_the_source_time_origin(tmp_path, ers, chunked):
    src = _preset_file("ngsim", tmp_path / "logs")
    args = ["--mapping", "ngsim"]
    if chunked:
        (tmp_path / "c.toml").write_text("[ingest]\nstream_mb = 0\nchunk_mb = 0.002\n")
        args += ["--config", tmp_path / "c.toml"]
    _ingest(ers, src, tmp_path / "out", *args)
    path = tmp_path / "out" / "us101.parquet"
    meta = pl.read_parquet_metadata(path)  # as docs/mappings.md shows
    first = min(r["Global_Time"] for r in ngsim_rows())
    assert meta["t_origin"] == str(first) and meta["t_origin_unit"] == "ms"
    assert float(meta["t_origin_s"]) == first / 1000
    # the documented join back to the source: source time = t_origin_s + t (or t0)
    df = pl.read_parquet(path).with_columns(
        (pl.col("t") * 1000 + int(meta["t_origin"])).round().cast(pl.Int64).alias("Global_Time"))
    src_df = pl.read_csv(src).select(pl.col("Vehicle_ID").cast(pl.String).alias("agent_id"),
                                     "Global_Time", "v_Vel")
    joined = df.join(src_df, on=["agent_id", "Global_Time"], how="left")
    assert joined["v_Vel"].null_count() == 0
    assert joined["speed"].to_list() == pytest.approx((joined["v_Vel"] * 0.3048).to_list())


def test_mcap_time_origin_is_in_nanoseconds(tmp_path, ers):
    import pyarrow.parquet as pq

    write_sim_mcap(tmp_path / "logs", "s1")
    _ingest(ers, tmp_path / "logs", tmp_path / "out")
    meta = pq.read_metadata(tmp_path / "out" / "s1.parquet").metadata
    assert meta[b"t_origin"] == str(1_700_000_000 * 10**9).encode()
    assert meta[b"t_origin_unit"] == b"ns" and float(meta[b"t_origin_s"]) == 1.7e9


def test_noisy_positions_of_a_slow_vehicle_pass_the_motion_check(tmp_path, ers):
    """A GPS-like ego at 4 m/s with 1 m of position noise at 10 Hz: the heading and speed
    are right, and the check (positions about 1 s apart) must not call them wrong."""
    import numpy as np

    rng = np.random.default_rng(3)
    rows = [{"t": round(0.1 * k, 3), "agent_id": "ego", "x": 4.0 * 0.1 * k + rng.normal(0, 1),
             "y": rng.normal(0, 1), "heading": 0.0, "speed": 4.0} for k in range(600)]
    src = write_csv(tmp_path / "gps.csv", rows)
    _ingest(ers, src, tmp_path / "out", "--mapping", "generic-csv")
    for r in rows:
        r["heading"] = 1.2  # 69 degrees off the travel
    write_csv(src, rows)
    err = _ingest(ers, src, tmp_path / "out2", "--mapping", "generic-csv",
                  expect=2).stderr.decode()
    assert "differs from the direction of travel by a median 69 deg" in err


@pytest.mark.parametrize("bucket_rows", [1, 7, 10**6])
def test_per_row_drivers_are_the_same_whole_and_chunked(tmp_path, bucket_rows):
    from test_ingest_chunked import WHOLE, _same

    src = _varying_driver_csv(tmp_path / "logs")
    tiny = {"stream_mb": 0, "chunk_mb": 0.001, "chunk_rows": 40, "bucket_rows": bucket_rows,
            "hold_mb": 0}
    stats, df = _same(tmp_path, src, tiny=tiny, mapping="sim-csv")
    assert WHOLE["stream_mb"] > 0 and stats["t_origin"] == "0"
    assert df["driver_id"].dtype == pl.String
    assert df.group_by("agent_id").agg(pl.col("driver_id").n_unique())["driver_id"].max() == 1
