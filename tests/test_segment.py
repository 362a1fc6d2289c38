"""Segmentation: resampling, the mode rule, the ego-frame transform, gaps, splits, the CLI."""

from __future__ import annotations

import io
import math

import numpy as np
import polars as pl
import pytest
from _scenes import Car, Change, Scene, frames, many
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines import contracts
from pipelines.errors import UsageError
from pipelines.segment import resample, segment, segment_options, timeline

OPTS = segment_options()
ARGS = {k: OPTS[k] for k in ("horizon", "dt", "stride", "test_fraction", "split_by", "max_gap",
                             "neighbour_radius")}


def cut(df: pl.DataFrame, **over) -> pl.DataFrame:
    return segment(df, **{**ARGS, "seed": 0, **over})


def labelled_scene() -> Scene:
    return Scene(duration=60, changes=[Change(10, 1), Change(30, 0, blinker=False),
                                       Change(45, 1, aborted=True)],
                 cars=[Car("c1", 40, 0, 15.0), Car("c2", -20, 1, 20.0)])


def test_windows_match_contract_and_start_at_origin():
    w = cut(frames(labelled_scene()))
    contracts.validate(w, contracts.WINDOWS)
    steps = round(ARGS["horizon"] / ARGS["dt"]) + 1
    assert w["x"].list.len().unique().to_list() == [steps]
    assert w["y"].list.len().unique().to_list() == [steps]
    assert (w["x"].list.first() == 0).all() and (w["y"].list.first() == 0).all()
    assert w["window_id"].n_unique() == w.height
    assert w["window_id"][0] == "log-a/ego/0.00"
    feats = w.select(contracts.feature_columns(w)).to_numpy()
    assert np.isfinite(feats).all()


def test_mode_rule_on_hand_built_changes():
    df = frames(labelled_scene())
    tl = timeline(df, **OPTS)
    kinds = tl.episodes["kind"].to_list()
    assert kinds == ["signalled", "unsignalled", "aborted"]
    sig = tl.episodes.row(0, named=True)
    # the crossing is where y passes 3.7 m; the change settles within 0.5 m of 5.55 m
    assert sig["t_onset"] == pytest.approx(10.0)
    assert 12.5 < sig["t_cross"] < 14.5
    # (the lateral speed is a 0.5 s backward difference of positions: it lags by <= 0.25 s)
    assert sig["t_end"] <= 15.5 + 0.25 + 1e-9

    w = cut(df)
    change = w.filter(pl.col("mode") == "lane_change")
    # one window per signalled change at the blinker onset, and one for the aborted change
    assert change["t0"].to_list() == pytest.approx([10.0, 45.0])
    assert change["y"][0][-1] > 3.0             # the signalled change ends one lane left
    assert abs(change["y"][1][-1]) < 0.1        # the aborted one stays in its lane
    keep = w.filter(pl.col("mode") == "lane_keep")
    assert keep.height > 10
    horizon = ARGS["horizon"]
    unsig = tl.episodes.row(1, named=True)
    for lo, hi in [(sig["t_onset"], sig["t_end"]), (unsig["t_onset"], unsig["t_end"]),
                   (45.0, 46.9)]:
        overlap = keep.filter((pl.col("t0") <= hi) & (pl.col("t0") + horizon >= lo))
        assert overlap.height == 0, (lo, hi, overlap["t0"].to_list())
    # lane keeping windows are strided on the absolute time lattice
    assert all(abs(t / OPTS["stride"] - round(t / OPTS["stride"])) < 1e-9 for t in keep["t0"])
    # every lane keeping window stays in its lane
    assert keep["y"].list.eval(pl.element().abs().max()).explode().max() < 0.5


def test_lane_change_without_blinker_gives_no_window_and_no_lane_keep_overlap():
    df = frames(Scene(duration=40, changes=[Change(15, 1, blinker=False)]))
    w = cut(df)
    assert (w["mode"] == "lane_keep").all()
    assert w["y"].list.eval(pl.element().abs().max()).explode().max() < 0.5


def test_blinker_switched_off_without_change_is_one_lane_change_window():
    w = cut(frames(Scene(duration=40, changes=[Change(15, 1, aborted=True)])))
    change = w.filter(pl.col("mode") == "lane_change")
    assert change["t0"].to_list() == pytest.approx([15.0])


def test_unknown_blinker_labels_only_lane_keeping():
    df = frames(Scene(duration=40, changes=[Change(15, 1)])).with_columns(
        blinker=pl.lit(None, pl.String))
    w = cut(df)
    assert (w["mode"] == "lane_keep").all()
    assert w["y"].list.eval(pl.element().abs().max()).explode().max() < 0.5


def _transform(df: pl.DataFrame, angle: float, tx: float, ty: float) -> pl.DataFrame:
    c, s = math.cos(angle), math.sin(angle)
    return df.with_columns(
        x=c * pl.col("x") - s * pl.col("y") + tx,
        y=s * pl.col("x") + c * pl.col("y") + ty,
        heading=pl.arctan2((pl.col("heading") + angle).sin(), (pl.col("heading") + angle).cos()),
    )


SMALL = frames(Scene(duration=24, changes=[Change(6, 1)],
                     cars=[Car("c1", 30, 0, 14.0), Car("c2", -15, 1, 21.0)]))
SMALL_WINDOWS = cut(SMALL)


@settings(max_examples=15, deadline=None)
@given(angle=st.floats(-math.pi, math.pi), tx=st.floats(-1e4, 1e4), ty=st.floats(-1e4, 1e4))
def test_windows_invariant_under_rotation_and_translation(angle, tx, ty):
    moved = cut(_transform(SMALL, angle, tx, ty))
    ref = SMALL_WINDOWS
    assert moved["window_id"].to_list() == ref["window_id"].to_list()
    assert moved["mode"].to_list() == ref["mode"].to_list()
    for col in ("x", "y"):
        a = np.vstack(moved[col].to_list())
        b = np.vstack(ref[col].to_list())
        np.testing.assert_allclose(a, b, atol=1e-6)
    feats = contracts.feature_columns(ref)
    np.testing.assert_allclose(moved.select(feats).to_numpy(), ref.select(feats).to_numpy(),
                               atol=1e-5)


def test_gaps_end_windows_and_are_never_bridged():
    df = frames(Scene(duration=50))
    # a 4 s hole, after which positions restart near the origin (a new scenario)
    df = df.filter((pl.col("t") < 20) | (pl.col("t") >= 24)).with_columns(
        x=pl.when(pl.col("t") >= 24).then(pl.col("x") - 500).otherwise(pl.col("x")))
    w = cut(df)
    spans = w.filter((pl.col("t0") < 20) & (pl.col("t0") + ARGS["horizon"] > 19.9))
    assert spans.height == 0
    steps = np.diff(np.vstack(w["x"].to_list()), axis=1)
    assert np.abs(steps).max() < 2.5         # 18 m/s * 0.1 s; a bridged reset would jump
    assert w.filter(pl.col("t0") >= 24).height > 0


def test_short_gaps_are_interpolated():
    df = frames(Scene(duration=20))
    holed = df.filter(~((pl.col("t") > 9.95) & (pl.col("t") < 10.25)))   # 0.4 s gap
    a, b = cut(df), cut(holed)
    assert a["window_id"].to_list() == b["window_id"].to_list()
    np.testing.assert_allclose(np.vstack(a["x"].to_list()), np.vstack(b["x"].to_list()),
                               atol=1e-9)


def test_resample_irregular_input_onto_the_lattice():
    df = frames(Scene(duration=10, rate=20.0))
    rng = np.random.default_rng(3)
    jitter = df.with_columns(t=pl.col("t") + pl.Series(rng.uniform(-0.01, 0.01, df.height)))
    lat = resample(jitter, dt=0.1, max_gap=0.5)
    assert np.allclose(np.diff(lat["t"].to_numpy()), 0.1)
    np.testing.assert_allclose(lat["x"].to_numpy(), 18.0 * lat["t"].to_numpy(), atol=0.4)


def _fleet(n_drivers: int = 6) -> pl.DataFrame:
    return many([Scene(log_id=f"log-{d}-{j}", driver_id=f"d{d}", duration=15,
                       changes=[Change(4, 1)] if j == 0 else [])
                 for d in range(n_drivers) for j in range(2)])


def test_split_is_grouped_and_deterministic():
    df = _fleet()
    a = cut(df, seed=1)
    b = cut(df.sample(fraction=1.0, shuffle=True, seed=9), seed=1)
    assert a.sort("window_id")["split"].to_list() == b.sort("window_id")["split"].to_list()
    per = a.group_by("driver_id").agg(pl.col("split").n_unique().alias("n"))
    assert (per["n"] == 1).all()
    n_test = a.filter(pl.col("split") == "test")["driver_id"].n_unique()
    assert n_test == round(ARGS["test_fraction"] * 6)
    splits = {tuple(cut(df, seed=s).group_by("driver_id").agg(pl.col("split").first())
                    .sort("driver_id")["split"]) for s in range(6)}
    assert len(splits) > 1
    by_log = cut(df, split_by="log", seed=1)
    per_log = by_log.group_by("log_id").agg(pl.col("split").n_unique().alias("n"))
    assert (per_log["n"] == 1).all()


def test_reruns_are_identical():
    df = _fleet(3)
    assert cut(df).equals(cut(df))


def test_bad_options_are_usage_errors():
    with pytest.raises(UsageError):
        cut(SMALL, horizon=0)
    with pytest.raises(UsageError):
        cut(SMALL, split_by="weather")
    with pytest.raises(UsageError):
        cut(SMALL, test_fraction=1.0)


# ---------------------------------------------------------------------------------------------
# CLI


@pytest.fixture
def frames_dir(tmp_path):
    out = tmp_path / "frames"
    out.mkdir()
    df = _fleet(4)
    for log_id in df["log_id"].unique().sort():
        df.filter(pl.col("log_id") == log_id).write_parquet(out / f"{log_id}.parquet")
    return out


def test_cli_segment_writes_windows(ers, frames_dir, tmp_path):
    out = tmp_path / "windows"
    proc = ers("segment", frames_dir, "-o", out, "--json", "--stride", "1.0")
    import json

    summary = json.loads(proc.stdout)
    w = contracts.read_table(out, contracts.WINDOWS)
    assert summary["windows"] == w.height > 0
    assert set(w["mode"]) == {"lane_keep", "lane_change"}
    assert (out / "windows.parquet").is_file()
    meta = contracts.read_parquet_metadata(out / "windows.parquet")
    assert json.loads(meta["ers.segment"])["stride"] == 1.0


def test_cli_segment_pipes(ers, frames_dir):
    data = pl.read_parquet(sorted(frames_dir.glob("*.parquet")))
    buf = io.BytesIO()
    data.write_parquet(buf)
    proc = ers("segment", "-", "-o", "-", "-q", stdin=buf.getvalue())
    w = pl.read_parquet(io.BytesIO(proc.stdout))
    contracts.validate(w, contracts.WINDOWS)
    assert w.height > 0


def test_cli_segment_bad_input_exits_2_without_output(ers, tmp_path):
    bad = tmp_path / "bad.parquet"
    frames(Scene(duration=10)).drop("heading").write_parquet(bad)
    out = tmp_path / "w"
    proc = ers("segment", bad, "-o", out, expect=2)
    assert b"heading" in proc.stderr
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# the window frame, long blinker leads, aborted episodes, derived lanes


def _tilt_heading(df: pl.DataFrame, rad: float) -> pl.DataFrame:
    """A heading column biased by `rad` on the ego (a mis-calibrated compass)."""
    return df.with_columns(heading=pl.when(pl.col("is_ego")).then(pl.col("heading") + rad)
                           .otherwise(pl.col("heading")))


def _max_abs_y(w: pl.DataFrame) -> float:
    return float(w["y"].list.eval(pl.element().abs().max()).explode().max())


def test_road_frame_ignores_a_tilted_heading_and_heading_frame_does_not():
    df = _tilt_heading(frames(Scene(duration=40, changes=[Change(15, 1)])), math.radians(2))
    road = cut(df)
    assert set(road["frame"]) == {"road"}
    keep = road.filter(pl.col("mode") == "lane_keep")
    assert _max_abs_y(keep) < 0.05
    change = road.filter(pl.col("mode") == "lane_change")
    assert change["y"][0][-1] > 3.0 and change["direction"].to_list() == ["left"]
    # the start heading in the road frame is the tilt; R(v0) is rotated by it in evaluate
    assert keep["heading0"].to_numpy() == pytest.approx(math.radians(2), abs=1e-3)
    heading = cut(df, frame="heading")
    assert set(heading["frame"]) == {"heading"}
    assert (heading["heading0"] == 0).all()
    # 2 degrees over 90 m of a 5 s window at 18 m/s: about 3 m sideways
    assert _max_abs_y(heading.filter(pl.col("mode") == "lane_keep")) > 2.5


@pytest.mark.parametrize("delay", [6.0, 12.0])
def test_a_long_blinker_lead_still_gives_a_window_holding_the_crossing(delay):
    # blinker on at 10 s, crossing about delay + 2 s later: beyond the 5 s horizon
    df = frames(Scene(duration=50, changes=[Change(10, 1, delay=delay)]))
    tl = timeline(df, **OPTS)
    sig = tl.episodes.filter(pl.col("kind") == "signalled").row(0, named=True)
    assert sig["t_onset"] == pytest.approx(10.0)
    w = cut(df)
    change = w.filter(pl.col("mode") == "lane_change")
    assert change.height == 1 and not change["aborted"][0]
    t0 = change["t0"][0]
    tail = OPTS["lane_change_tail"]
    assert t0 <= sig["t_cross"] <= t0 + ARGS["horizon"] - tail + 1e-9
    assert t0 == pytest.approx(sig["t_cross"] - (ARGS["horizon"] - tail))
    # the displacement in the window's own frame crosses the lane boundary (1.85 m away)
    assert max(change["y"][0]) > 1.85


def test_aborted_blinker_episodes_are_labelled_and_excluded_by_default():
    df = frames(Scene(duration=40, changes=[Change(8, 1), Change(25, 0, aborted=True)]))
    w = cut(df)
    change = w.filter(pl.col("mode") == "lane_change").sort("t0")
    assert change["aborted"].to_list() == [False, True]
    assert change["excluded"].to_list() == [False, True]
    assert change["direction"].to_list() == ["left", "right"]
    assert w.filter(pl.col("mode") == "lane_keep")["direction"].null_count() == \
        w.filter(pl.col("mode") == "lane_keep").height
    assert contracts.modelled(w).height == w.height - 1
    paper = cut(df, aborted="lane_change")
    assert paper["aborted"].sum() == 1 and not paper["excluded"].any()
    assert contracts.modelled(paper).height == paper.height
    # tables written before the columns existed are used whole
    assert contracts.modelled(w.drop("excluded")).height == w.height
    with pytest.raises(UsageError):
        cut(df, aborted="maybe")
    with pytest.raises(UsageError):
        cut(df, frame="compass")


def test_fit_and_evaluate_skip_excluded_windows():
    from pipelines.ers import fit_sets
    from pipelines.evaluate import evaluate

    scenes = [Scene(log_id=f"log-{d}", driver_id=f"d{d}", duration=40,
                    changes=[Change(8, 1), Change(25, 0, aborted=True)]) for d in range(4)]
    w = cut(many(scenes), test_fraction=0.5)
    sets, _ = fit_sets(w, alphas=[1.0], method="exact")
    used = contracts.modelled(w).filter(pl.col("split") == "train")
    for mode in ("lane_keep", "lane_change"):
        n = sets.filter(pl.col("mode") == mode)["n_train"][0]
        assert n == used.filter(pl.col("mode") == mode).height
    assert w.filter((pl.col("split") == "train") & pl.col("aborted")).height > 0
    metrics, per_window, _ = evaluate(w, sets)
    test_ids = set(contracts.modelled(w).filter(pl.col("split") == "test")["window_id"])
    assert set(per_window["window_id"]) == test_ids


def test_lanes_are_derived_from_positions_when_the_log_has_none():
    df = frames(Scene(duration=50, changes=[Change(10, 1), Change(30, 0)])).with_columns(
        lane=pl.lit(None, pl.Int32))
    rotated = _transform(df, 0.5, 300.0, -40.0)
    tl = timeline(rotated, **OPTS)
    kinds = tl.episodes["kind"].to_list()
    assert kinds == ["signalled", "signalled"]
    assert set(tl.rows["lane_source"]) == {"derived"}
    w = cut(rotated)
    change = w.filter(pl.col("mode") == "lane_change").sort("t0")
    assert change["direction"].to_list() == ["left", "right"]
    assert change["y"][0][-1] > 3.0 and change["y"][1][-1] < -3.0
    assert set(w["frame"]) == {"road"}
    from pipelines.segment import windows_metadata

    meta = windows_metadata(w, OPTS)
    assert meta["ers.derived_lanes"] == '["log-a"]' and meta["ers.frame"] == "road"
    # lane_width = 0: one lane, so the blinkers read as aborted, and the heading frame
    single = cut(rotated, lane_width=0.0)
    assert (contracts.modelled(single)["mode"] == "lane_keep").all()
    assert single["aborted"].sum() == 2 and set(single["frame"]) == {"heading"}


def _ego_only_mcap(path, scene: Scene, angle: float) -> None:
    """An MCAP of ego poses and turn signals with no lane index, on a road at `angle`."""
    import json

    from _scenes import ego_track
    from mcap.writer import Writer

    track = ego_track(scene)
    c, s = math.cos(angle), math.sin(angle)
    x = c * track["x"] - s * track["y"] + 500.0
    y = s * track["x"] + c * track["y"] - 200.0
    heading = track["heading"] + angle
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="ers-tests")
        schema = json.dumps({"type": "object"}).encode()
        ids = {}
        for role, topic in (("ego", "/ego/state"), ("signal", "/ego/turn_signal")):
            sid = w.register_schema(f"ers.{role}", "jsonschema", schema)
            ids[role] = w.register_channel(topic, "json", sid)
        for i, t in enumerate(track["t"]):
            ns = 1_700_000_000 * 1_000_000_000 + round(float(t) * 1e9)
            stamp = {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}
            ego = {"stamp": stamp, "x": float(x[i]), "y": float(y[i]),
                   "heading": float(heading[i]), "speed": scene.speed}
            w.add_message(ids["ego"], ns, json.dumps(ego).encode(), ns)
            sig = {"stamp": stamp, "state": str(track["blinker"][i])}
            w.add_message(ids["signal"], ns, json.dumps(sig).encode(), ns)
        w.finish()


EGO_ONLY_MAPPING = """
name = "ego-only"
format = "mcap"
[topics.ego]
topic = "/ego/state"
t = "stamp"
x = "x"
y = "y"
heading = "heading"
speed = "speed"
[topics.signal]
topic = "/ego/turn_signal"
t = "stamp"
blinker = "state"
[time]
unit = "ros"
[ego]
select = "topic"
agent_id = "ego"
[log]
log_id = "file"
driver_id = "none"
[blinker]
encoding = "string"
"""


def test_cli_finds_lane_changes_in_an_ego_only_mcap_without_lanes(ers, tmp_path):
    import json

    logs = tmp_path / "logs"
    logs.mkdir()
    scene = Scene(duration=60, changes=[Change(10, 1), Change(35, 0)])
    _ego_only_mcap(logs / "drive.mcap", scene, angle=-1.1)
    mapping = tmp_path / "ego-only.toml"
    mapping.write_text(EGO_ONLY_MAPPING)
    ers("ingest", logs, "-o", tmp_path / "frames", "--mapping", mapping, "-q")
    got = pl.read_parquet(sorted((tmp_path / "frames").glob("*.parquet")))
    assert got["lane"].null_count() == got.height      # the log carries no lane index
    ers("segment", tmp_path / "frames", "-o", tmp_path / "windows", "-q")
    w = contracts.read_table(tmp_path / "windows", contracts.WINDOWS)
    change = w.filter(pl.col("mode") == "lane_change").sort("t0")
    assert change["direction"].to_list() == ["left", "right"]
    assert change["t0"].to_list() == pytest.approx([10.0, 35.0])
    assert change["y"][0][-1] > 3.0 and change["y"][1][-1] < -3.0
    keep = w.filter(pl.col("mode") == "lane_keep")
    assert keep.height > 20 and _max_abs_y(keep) < 0.3
    meta = contracts.read_parquet_metadata(tmp_path / "windows" / "windows.parquet")
    assert json.loads(meta["ers.derived_lanes"]) == [w["log_id"][0]]
    assert meta["ers.frame"] == "road"
    assert json.loads(meta["ers.segment"])["lane_width"] == OPTS["lane_width"]


def test_one_file_of_traffic_splits_by_vehicle_driver():
    """Every vehicle its own driver in one log: the split holds out vehicles, not the log."""
    cars = [Car(f"v{i}", 25.0 * i, i % 2, 18.0) for i in range(10)]
    df = frames(Scene(duration=30, cars=cars)).with_columns(
        is_ego=pl.lit(True),
        driver_id=pl.when(pl.col("agent_id") == "ego").then(pl.lit("log-a:ego"))
        .otherwise(pl.lit("log-a:") + pl.col("agent_id")))
    w = cut(df)
    assert w["log_id"].n_unique() == 1
    per = w.group_by("driver_id").agg(pl.col("split").n_unique().alias("n"),
                                       pl.col("split").first().alias("split"))
    assert (per["n"] == 1).all() and per.height == 11
    assert (per["split"] == "test").sum() == round(ARGS["test_fraction"] * 11)


# ---------------------------------------------------------------------------------------------
# streaming: segment_to_file writes segment's table log by log


@pytest.mark.parametrize("split_by", ["driver", "log"])
def test_streamed_windows_are_the_in_memory_table(tmp_path, split_by):
    """Log ids that share a prefix (`a`, `a-b`, `a/b`: ids `a/...` and `a/b/...` interleave)
    and one log in two files: the streamed file holds `segment`'s rows, order, split and
    metadata, in more than one row group."""
    import pyarrow.parquet as pq

    from pipelines.segment import segment_to_file, windows_metadata

    scenes = [Scene(log_id=lg, driver_id=f"d{i % 3}", duration=15,
                    changes=[Change(4, 1)] if i % 2 else [], cars=[Car("c1", 40, 0, 15.0)])
              for i, lg in enumerate(["a", "a-b", "a/b", "b", "c"])]
    df = many(scenes)
    src = tmp_path / "frames"
    src.mkdir()
    for lg, part in df.partition_by("log_id", as_dict=True).items():
        name = lg[0].replace("/", "_")
        if lg[0] == "c":  # one log in two files, its agents split between them
            part.filter(pl.col("is_ego")).write_parquet(src / "c1.parquet")
            part.filter(~pl.col("is_ego")).write_parquet(src / "c2.parquet")
        else:
            part.write_parquet(src / f"{name}.parquet")
    args = {**ARGS, "split_by": split_by, "seed": 3}
    want = segment(src, **args)
    path = tmp_path / "w" / "windows.parquet"
    got = segment_to_file(src, path, settings=OPTS, **args)
    table = contracts.read_table(path, contracts.WINDOWS)
    assert table.equals(want) and want.height > 0
    assert set(want["split"]) == {"train", "test"}
    assert got["windows"] == want.height
    assert got["counts"] == {f"{m}/{s}": n for m, s, n in want.group_by("mode", "split").len()
                             .sort("mode", "split").iter_rows()}
    assert contracts.read_parquet_metadata(path) == windows_metadata(want, OPTS)
    assert pq.ParquetFile(path).metadata.num_row_groups > 1
    assert [p.name for p in path.parent.iterdir()] == ["windows.parquet"]  # no spill left


def test_streamed_windows_of_no_window_at_all_are_an_empty_table(tmp_path):
    from pipelines.segment import segment_to_file

    df = frames(Scene(duration=2))  # shorter than the horizon
    path = tmp_path / "windows.parquet"
    assert segment_to_file(df, path, settings=OPTS, **ARGS, seed=0)["windows"] == 0
    # (pl.read_parquet: contracts.read_table's page walk refuses any empty table today)
    assert pl.read_parquet(path).equals(cut(df))


@pytest.fixture(scope="module")
def traffic_frames(tmp_path_factory):
    """A small traffic bed (2 logs x 40 s, 30 vehicles each, every one an ego), ingested."""
    from conftest import run_ers

    tmp = tmp_path_factory.mktemp("traffic")
    run_ers("simulate", "--scenario", "traffic", "--logs", "2", "--duration", "40",
            "--vehicles", "30", "--formats", "sim-csv", "-o", tmp / "sim", "-q")
    run_ers("ingest", tmp / "sim" / "sim-csv", "-o", tmp / "frames", "--mapping", "sim-csv",
            "-q")
    return tmp / "frames"


@pytest.mark.parametrize("bed", ["sample", "traffic"])
def test_cli_streamed_windows_equal_the_piped_table(ers, tmp_path, bed, request):
    """`ers segment -o DIR` (streamed log by log) and `-o -` (the table in memory, then one
    write) give the same table and metadata, on the sample and on a small traffic bed."""
    if bed == "sample":
        f = tmp_path / "frames"
        ers("ingest", "sample_data", "-o", f, "-q")
    else:
        f = request.getfixturevalue("traffic_frames")
    ers("segment", f, "-o", tmp_path / "w", "-q")
    piped = ers("segment", f, "-o", "-", "-q").stdout
    streamed = tmp_path / "w" / "windows.parquet"
    want = pl.read_parquet(io.BytesIO(piped))
    assert want.height > 0 and pl.read_parquet(streamed).equals(want)
    assert (contracts.read_parquet_metadata(streamed)
            == contracts.read_parquet_metadata(io.BytesIO(piped)))


def test_train_reads_windows_without_positions_and_frames_by_log(traffic_frames, tmp_path):
    """`read_windows` (no x, y; their fingerprint from the file) and frames read log by log
    from their folder train the model that the whole tables in memory train."""
    from pipelines.intent import read_windows, train_intent
    from pipelines.segment import segment_to_file

    path = tmp_path / "windows.parquet"
    segment_to_file(traffic_frames, path, settings=OPTS, **ARGS, seed=0)
    win, fitted_on = read_windows(path)
    assert fitted_on is not None and "x" not in win.columns
    kw = {"classifier": "logreg", "cv_folds": 2, "seed": 0}
    m1, metrics1, s1 = train_intent(win, frames=traffic_frames, fitted_on=fitted_on, **kw)
    m2, metrics2, s2 = train_intent(contracts.read_table(path, contracts.WINDOWS),
                                    frames=contracts.read_table(traffic_frames,
                                                                contracts.FRAMES), **kw)
    assert m1.fitted_on == m2.fitted_on
    assert metrics1.equals(metrics2)
    assert metrics1["lane_changes"][0] > 0
    drop = ("seconds", "timings")
    assert {k: v for k, v in s1.items() if k not in drop} \
        == {k: v for k, v in s2.items() if k not in drop}


@pytest.mark.parametrize("max_steps", [None, 3000])
def test_step_tables_built_log_by_log_are_those_of_the_whole_timeline(traffic_frames,
                                                                      max_steps):
    """Train rows spilled per log and drawn back by segment, test rows kept: the step tables
    `_Steps` builds from the whole timeline, also when it samples whole segments."""
    from pipelines.intent import _step_tables, _Steps
    from pipelines.segment import segment_options, timeline_by_log

    w = segment(traffic_frames, **ARGS, seed=0)
    split_of = w.select("log_id", "agent_id", "split").unique(["log_id", "agent_id"])
    opts = segment_options()
    got = _step_tables(traffic_frames, opts, split_of, 1.0, max_steps, 0)
    tl = timeline_by_log(traffic_frames, **opts, egos=w.select("log_id", "agent_id"))
    want = (_Steps(tl, split_of, "train", 1.0, max_steps=max_steps, seed=0),
            _Steps(tl, split_of, "test", 1.0))
    for a, b in zip(got, want):
        assert a.rows.equals(b.rows) and a.rows.height > 0
        assert np.array_equal(a.lo, b.lo) and np.array_equal(a.cross, b.cross)
        assert a.keep_minutes == b.keep_minutes
    if max_steps:
        assert got[0].rows.height <= max_steps < tl.rows.height
