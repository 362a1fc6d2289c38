"""Mappings and presets on real files: public-dataset CSVs, ROS 2 and Foxglove MCAP, stdin."""

from __future__ import annotations

import json
import math
from pathlib import Path

import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.writer import Writer as McapWriter
from test_ingest_files import read_frames, sim_rows, write_csv, write_sim_csv, write_sim_mcap

from pipelines import contracts
from pipelines.config import PROJECT_ROOT
from pipelines.errors import InputError, UsageError
from pipelines.ingest import ingest, load_mapping, preset_names
from pipelines.ingest.mapping import CSV_FIELDS, parse_mapping

T0_NS = 1_700_000_000 * 1_000_000_000


def _ego(df: pl.DataFrame, agent="ego") -> pl.DataFrame:
    return df.filter(pl.col("agent_id") == agent).sort("t")


# ---------------------------------------------------------------------------------------------
# CSV datasets


def _ngsim_rows(n=50):
    rows = []
    for k in range(n):  # 10 Hz, one car changing from Lane_ID 3 to 2 (towards the left) at 3 s
        lane = 3 if k < 30 else 2
        rows.append({"Vehicle_ID": 7, "Frame_ID": k, "Global_Time": 1118846980200 + 100 * k,
                     "Local_X": 30.0 - 0.4 * max(0, k - 20), "Local_Y": 100.0 + 5.0 * k,
                     "v_Vel": 50.0, "Lane_ID": lane})
        rows.append({"Vehicle_ID": 9, "Frame_ID": k, "Global_Time": 1118846980200 + 100 * k,
                     "Local_X": 18.0, "Local_Y": 60.0 + 4.0 * k, "v_Vel": 40.0, "Lane_ID": 2})
    return rows


def test_ngsim_feet_milliseconds_lanes_and_derived_blinker(tmp_path):
    write_csv(tmp_path / "logs" / "us101.csv", _ngsim_rows())
    (tmp_path / "m.toml").write_text('extends = "ngsim"\n[blinker]\nderive = true\n'
                                     "lead_time = 1.0\n")
    summary = ingest([str(tmp_path / "logs")], tmp_path / "out", mapping=str(tmp_path / "m.toml"))
    assert summary["logs"][0]["blinker_derived"] is True
    meta = contracts.read_parquet_metadata(tmp_path / "out" / "us101.parquet")
    assert meta["blinker_derived"] == "true" and meta["ers_stage"] == "ingest"
    df = read_frames(tmp_path / "out")
    car = _ego(df, "7")
    assert car["t"][0] == 0.0 and car["t"][1] == pytest.approx(0.1)
    assert car["x"][1] - car["x"][0] == pytest.approx(5 * 0.3048)
    assert car["y"][0] == pytest.approx(-30 * 0.3048)
    assert car["speed"][0] == pytest.approx(50 * 0.3048)
    assert car["heading"][0] == pytest.approx(0.0, abs=1e-9)  # straight along the road
    assert car["heading"][25] > 0  # drifting left (Local_X decreasing)
    # lanes 1..3 seen, 1 = leftmost -> 0 = rightmost: Lane_ID 3 -> 0, 2 -> 1
    assert car["lane"][0] == 0 and car["lane"][-1] == 1
    blink = dict(zip(car["t"].round(3), car["blinker"]))
    assert blink[1.9] == "none" and blink[2.0] == "left" and blink[2.9] == "left"
    assert blink[3.0] == "none" and df["is_ego"].all()


def test_derived_blinker_is_opt_in_and_refused_when_a_blinker_is_mapped(tmp_path):
    write_csv(tmp_path / "logs" / "us101.csv", _ngsim_rows(10))
    ingest([str(tmp_path / "logs")], tmp_path / "out", mapping="ngsim")
    assert read_frames(tmp_path / "out")["blinker"].null_count() == 20
    with pytest.raises(UsageError, match="derive = true is for logs without a blinker"):
        parse_mapping({"format": "csv", "fields": {"t": "t", "x": "x", "y": "y", "blinker": "b"},
                       "blinker": {"derive": True}}, "m.toml")


def test_highd_frames_velocity_heading_and_image_axes(tmp_path):
    rows = [{"frame": f, "id": 3, "x": 10.0 + 1.2 * f, "y": 20.0, "xVelocity": 30.0,
             "yVelocity": -1.0, "laneId": 2} for f in range(1, 26)]
    write_csv(tmp_path / "logs" / "01_tracks.csv", rows)
    ingest([str(tmp_path / "logs")], tmp_path / "out", mapping="highd")
    car = read_frames(tmp_path / "out")
    assert car["t"][1] == pytest.approx(0.04) and car["log_id"][0] == "01_tracks"
    assert car["speed"][0] == pytest.approx(math.hypot(30, 1))
    assert car["heading"][0] == pytest.approx(math.atan2(1.0, 30.0))  # y down -> left is +
    assert car["y"][0] == -20.0


@pytest.mark.parametrize("encoding,values,expect", [
    ("integer", {"blink": [0, 1, 2, 0]}, ["none", "left", "right", "none"]),
    ("bitmask", {"blink": [0, 2, 1, 3]}, ["none", "left", "right", "none"]),
    ("autoware", {"blink": [1, 2, 3, 0]}, ["none", "left", "right", None]),
])
def test_blinker_encodings(tmp_path, encoding, values, expect):
    rows = [{"time_ms": 100 * k, "px": float(k), "py": 0.0, "hdg": 90.0, "kmh": 36.0,
             "blink": values["blink"][k], "car": "a"} for k in range(4)]
    write_csv(tmp_path / "logs" / "log.csv", rows)
    values_toml = ('[blinker.values]\nnone = [0]\nleft = [1]\nright = [2]\n'
                   if encoding == "integer" else "")
    (tmp_path / "m.toml").write_text(f"""
format = "csv"
[fields]
t = "time_ms"
agent_id = "car"
x = "px"
y = "py"
heading = "hdg"
speed = "kmh"
blinker = "blink"
[time]
unit = "ms"
[units]
speed = "km/h"
angle = "deg"
heading = "cw_from_north"
[blinker]
encoding = "{encoding}"
{values_toml}
[ego]
select = "id"
ids = ["a"]
[log]
driver_id = "value:alice"
""")
    ingest([str(tmp_path / "logs")], tmp_path / "out", mapping=str(tmp_path / "m.toml"))
    df = read_frames(tmp_path / "out")
    assert df["blinker"].to_list() == expect
    assert df["heading"][0] == pytest.approx(0.0, abs=1e-12)  # compass east = +x
    assert df["speed"][0] == pytest.approx(10.0) and df["driver_id"][0] == "alice"
    assert df["is_ego"].all() and df["t"].to_list() == pytest.approx([0, 0.1, 0.2, 0.3])


def test_generic_csv_derives_heading_and_speed(tmp_path):
    rows = [{"t": 0.5 * k, "agent_id": "v", "x": 3.0 * k, "y": 4.0 * k} for k in range(5)]
    write_csv(tmp_path / "logs" / "g.csv", rows)
    ingest([str(tmp_path / "logs")], tmp_path / "out", mapping="generic-csv")
    df = read_frames(tmp_path / "out")
    assert df["speed"].to_list() == pytest.approx([10.0] * 5)
    assert df["heading"].to_list() == pytest.approx([math.atan2(4, 3)] * 5)
    assert df["lane"].null_count() == 5 and df["blinker"].null_count() == 5


# ---------------------------------------------------------------------------------------------
# MCAP encodings

_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_SEP = "=" * 80 + "\n"
ODOMETRY = ("std_msgs/Header header\nstring child_frame_id\n"
            "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n"
            + _SEP + "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
            + _SEP + _TIME
            + _SEP + "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\n"
            "float64[36] covariance\n"
            + _SEP + "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\n"
            "geometry_msgs/Quaternion orientation\n"
            + _SEP + "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
            + _SEP + "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\n"
            "float64 w\n"
            + _SEP + "MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\n"
            "float64[36] covariance\n"
            + _SEP + "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\n"
            "geometry_msgs/Vector3 angular\n"
            + _SEP + "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n")
TURN = ("uint8 DISABLE = 1\nuint8 ENABLE_LEFT = 2\nuint8 ENABLE_RIGHT = 3\n"
        "builtin_interfaces/Time stamp\nuint8 report\n" + _SEP + _TIME)


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def write_ros2(path: Path, n: int = 30) -> Path:
    from mcap_ros2.writer import Writer

    with path.open("wb") as fh:
        w = Writer(fh)
        odom = w.register_msgdef("nav_msgs/msg/Odometry", ODOMETRY)
        turn = w.register_msgdef("autoware_vehicle_msgs/msg/TurnIndicatorsReport", TURN)
        yaw = math.pi / 3
        for k in range(n):
            ns = T0_NS + k * 100_000_000
            msg = {"header": {"stamp": _stamp(ns), "frame_id": "map"}, "child_frame_id": "base",
                   "pose": {"pose": {"position": {"x": k * math.cos(yaw), "y": k * math.sin(yaw),
                                                  "z": 0.0},
                                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2),
                                                     "w": math.cos(yaw / 2)}},
                            "covariance": [0.0] * 36},
                   "twist": {"twist": {"linear": {"x": 10.0, "y": 0.0, "z": 0.0},
                                       "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                             "covariance": [0.0] * 36}}
            w.write_message("/localization/kinematic_state", odom, msg, log_time=ns)
            if k % 10 == 5:  # the report arrives less often, a little after the state
                report = {5: 2, 15: 1, 25: 3}[k]
                w.write_message("/vehicle/status/turn_indicators_status", turn,
                                {"stamp": _stamp(ns + 1000), "report": report}, log_time=ns)
        w.finish()
    return path


def test_ros2_odometry_and_turn_indicators(tmp_path):
    path = write_ros2(tmp_path / "drive.mcap")
    summary = ingest([str(path)], tmp_path / "out", mapping="ros2-autoware")
    assert summary["logs"][0]["rows"] == 30
    df = read_frames(tmp_path / "out")
    assert df["heading"].to_list() == pytest.approx([math.pi / 3] * 30)
    assert df["speed"].to_list() == pytest.approx([10.0] * 30)
    blink = df["blinker"].to_list()
    # nearest previous report: none before the first one (k=5 at +1 us, so k=5 itself has none)
    assert blink[:6] == [None] * 6 and blink[6:16] == ["left"] * 10
    assert blink[16:26] == ["none"] * 10 and blink[26:] == ["right"] * 4
    assert df["log_id"][0] == "drive" and df["is_ego"].all()


def _foxglove_pose_class():
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

    D = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(name="foxglove/PoseInFrame.proto",
                                             package="foxglove", syntax="proto3",
                                             dependency=["google/protobuf/timestamp.proto"])

    def message(name, fields):
        m = fdp.message_type.add(name=name)
        for i, (fname, ftype, tname) in enumerate(fields, 1):
            m.field.add(name=fname, number=i, label=D.LABEL_OPTIONAL, type=ftype,
                        type_name=tname)

    dbl = D.TYPE_DOUBLE
    message("Vector3", [("x", dbl, None), ("y", dbl, None), ("z", dbl, None)])
    message("Quaternion", [(c, dbl, None) for c in "xyzw"])
    message("Pose", [("position", D.TYPE_MESSAGE, ".foxglove.Vector3"),
                     ("orientation", D.TYPE_MESSAGE, ".foxglove.Quaternion")])
    message("PoseInFrame", [("timestamp", D.TYPE_MESSAGE, ".google.protobuf.Timestamp"),
                            ("frame_id", D.TYPE_STRING, None),
                            ("pose", D.TYPE_MESSAGE, ".foxglove.Pose")])
    pool = descriptor_pool.DescriptorPool()
    pool.AddSerializedFile(timestamp_pb2.DESCRIPTOR.serialized_pb)
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.PoseInFrame"))


def _pose(k):
    return {"timestamp": {"sec": 1_700_000_000, "nsec": k * 50_000_000}, "frame_id": "map",
            "pose": {"position": {"x": -2.0 * k, "y": 0.0, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 1.0, "w": 0.0}}}


@pytest.mark.parametrize("encoding", ["json", "protobuf"])
def test_foxglove_pose_json_and_protobuf(tmp_path, encoding):
    path = tmp_path / "fox.mcap"
    with path.open("wb") as fh:
        if encoding == "json":
            w = McapWriter(fh)
            w.start()
            sid = w.register_schema("foxglove.PoseInFrame", "jsonschema", b"{}")
            cid = w.register_channel("/ego/pose", "json", sid)
            for k in range(20):
                w.add_message(cid, T0_NS + k, json.dumps(_pose(k)).encode(), T0_NS + k)
        else:
            from mcap_protobuf.writer import Writer

            w = Writer(fh)
            cls = _foxglove_pose_class()
            for k in range(20):
                p = _pose(k)
                msg = cls(frame_id="map")
                msg.timestamp.seconds, msg.timestamp.nanos = 1_700_000_000, k * 50_000_000
                msg.pose.position.x = p["pose"]["position"]["x"]
                msg.pose.orientation.z = 1.0
                w.write_message("/ego/pose", msg, log_time=T0_NS + k, publish_time=T0_NS + k)
        w.finish()
    ingest([str(path)], tmp_path / "out", mapping="foxglove")
    df = read_frames(tmp_path / "out")
    assert df.height == 20 and df["t"][-1] == pytest.approx(0.95)
    assert df["heading"].to_list() == pytest.approx([math.pi] * 20)  # yaw 180 deg, in (-pi, pi]
    assert df["speed"].to_list() == pytest.approx([40.0] * 20)


def test_mcap_rows_are_built_in_chunks_without_loss(tmp_path, monkeypatch):
    from pipelines.ingest import _mcap

    write_sim_mcap(tmp_path / "logs", traffic=3)
    ingest([str(tmp_path / "logs")], tmp_path / "whole")
    monkeypatch.setattr(_mcap, "CHUNK_ROWS", 7)
    summary = ingest([str(tmp_path / "logs")], tmp_path / "chunked")
    assert summary["rows"] == 60 * 4
    assert read_frames(tmp_path / "chunked").equals(read_frames(tmp_path / "whole"))


def test_json_batches_and_single_messages_give_the_same_frames(tmp_path, monkeypatch):
    """Compact JSON goes through polars in batches; pretty-printed JSON (raw newlines) cannot,
    and falls back to one message at a time: the frames must not tell the two apart."""
    from pipelines.ingest import _mcap

    write_sim_mcap(tmp_path / "compact", traffic=3)
    write_sim_mcap(tmp_path / "pretty", traffic=3, indent=2)
    monkeypatch.setattr(_mcap, "JSON_BATCH", 7)  # several batches and a partial last one
    ingest([str(tmp_path / "compact")], tmp_path / "a")
    ingest([str(tmp_path / "pretty")], tmp_path / "b")
    assert read_frames(tmp_path / "a").height == 60 * 4
    assert read_frames(tmp_path / "a").equals(read_frames(tmp_path / "b"))


def test_lz4_and_unchunked_mcap(tmp_path):
    from mcap.writer import CompressionType

    write_sim_mcap(tmp_path / "a", compression=CompressionType.LZ4, chunk_size=500)
    write_sim_mcap(tmp_path / "b", compression=CompressionType.NONE)
    ingest([str(tmp_path / "a"), ], tmp_path / "oa")
    ingest([str(tmp_path / "b")], tmp_path / "ob")
    assert read_frames(tmp_path / "oa").equals(read_frames(tmp_path / "ob"))


# ---------------------------------------------------------------------------------------------
# stdin, globs, presets, docs


@pytest.mark.parametrize("kind", ["csv", "mcap"])
def test_stdin_through_a_pipe(tmp_path, ers, kind):
    path = (write_sim_csv if kind == "csv" else write_sim_mcap)(tmp_path / "logs")
    proc = ers("ingest", "-", "-o", tmp_path / "out", "--json", stdin=path.read_bytes())
    summary = json.loads(proc.stdout)
    assert summary["logs"][0]["source"] == "<stdin>" and summary["logs"][0]["rows"] == 180
    assert (tmp_path / "out" / "subj01_sess1.parquet").is_file()


def test_globs_and_jobs(tmp_path, ers):
    for i in range(3):
        write_sim_csv(tmp_path / "logs", f"subj0{i}_sess1")
    proc = ers("ingest", str(tmp_path / "logs" / "subj0[12]*.csv"), "-o", tmp_path / "out",
               "--jobs", "2", "--json")
    assert [s["log_id"] for s in json.loads(proc.stdout)["logs"]] == \
        ["subj01_sess1", "subj02_sess1"]


def test_every_preset_loads_and_every_key_is_documented():
    doc = (PROJECT_ROOT / "docs" / "mappings.md").read_text()
    for name in preset_names():
        assert load_mapping(name).name == name
        assert f"`{name}`" in doc
        raw = (PROJECT_ROOT / "configs" / "sources" / f"{name}.toml").read_text()
        for line in raw.splitlines():
            key = line.split("=")[0].strip()
            if "=" in line and not line.startswith("#"):
                assert f"`{key}`" in doc, key


@given(st.sampled_from(["units", "time", "lane", "ego", "log", "blinker", "fields", ""]),
       st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12))
@settings(max_examples=60, deadline=None)
def test_unknown_keys_are_refused_anywhere(table, key):
    raw = {"format": "csv", "fields": {"t": "t", "x": "x", "y": "y"}}
    known = {"units": {"length", "speed", "angle", "heading", "y_sign"},
             "time": {"unit", "rate_hz"}, "lane": {"numbering", "first", "count"},
             "ego": {"select", "column", "ids", "agent_id"}, "log": {"log_id", "driver_id"},
             "blinker": {"encoding", "values", "left_bit", "right_bit", "unknown", "derive",
                         "lead_time"},
             "fields": set(CSV_FIELDS),
             "": {"name", "format", "description", "fields", "optional", "topics", "time",
                  "units", "blinker", "lane", "ego", "log", "extends"}}[table]
    if key in known:
        return
    target = raw if not table else raw.setdefault(table, {})
    target[key] = "x"
    with pytest.raises(UsageError, match=f"unknown mapping key '{key}'"):
        parse_mapping(raw, "m.toml")


@given(st.lists(st.tuples(st.sampled_from(["a", "b", "c"]), st.integers(0, 40),
                          st.floats(-1e3, 1e3), st.floats(-7, 7)), min_size=1, max_size=60))
@settings(max_examples=40, deadline=None)
def test_output_is_sorted_unique_and_headings_wrapped(tmp_path_factory, rows):
    tmp = tmp_path_factory.mktemp("h")
    data = [{"t": k / 10, "agent_id": a, "x": x, "y": 0.0, "heading": h, "speed": 1.0}
            for a, k, x, h in rows]
    write_csv(tmp / "logs" / "h.csv", data)
    try:
        summary = ingest([str(tmp / "logs")], tmp / "out", mapping="generic-csv",
                         backwards_tolerance=10.0, accept_motion=True)  # random headings
    except InputError:
        return
    df = read_frames(tmp / "out")
    keys = {(a, k) for a, k, _, _ in rows}
    assert df.height == len(keys) == summary["rows"]
    assert summary["logs"][0]["dropped_duplicates"] == len(rows) - len(keys)
    assert df.select(pl.struct("agent_id", "t").is_unique().all()).item()
    assert df.sort(["agent_id", "t"]).equals(df)
    assert ((df["heading"] > -math.pi) & (df["heading"] <= math.pi)).all()


def test_library_refuses_bad_options(tmp_path):
    write_sim_csv(tmp_path / "logs")
    with pytest.raises(UsageError, match="on_error"):
        ingest([str(tmp_path / "logs")], tmp_path / "out", on_error="ignore")
    with pytest.raises(UsageError, match="mapping 'nope'"):
        ingest([str(tmp_path / "logs")], tmp_path / "out", mapping="nope")
    with pytest.raises(InputError, match="no such file"):
        ingest([str(tmp_path / "missing")], tmp_path / "out")
    rows = sim_rows()
    write_csv(tmp_path / "two" / "subj01_sess1.csv", rows)
    write_csv(tmp_path / "two" / "copy.csv", rows)
    with pytest.raises(InputError, match="also produced by"):
        ingest([str(tmp_path / "two")], tmp_path / "out2")
