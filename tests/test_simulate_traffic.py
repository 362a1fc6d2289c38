"""`ers simulate --scenario traffic`: determinism, one driver per vehicle, no overlaps, trucks
on the right, ground truth that matches the written positions and blinkers, and NGSIM/highD
files with the datasets' column names and units, measured from the files themselves."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest

from pipelines.simulate import traffic_writers as tw
from pipelines.simulate.drivers import idm
from pipelines.simulate.traffic import TrafficSpec, simulate_traffic
from pipelines.simulate.traffic_logs import simulate_traffic_logs

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("traffic_bed")

SMALL = {"logs": 2, "duration_s": 30.0, "vehicles": 40, "length_m": 800.0, "seed": 5}
WIDTH = 3.7
FT = 0.3048


@pytest.fixture(scope="module")
def bed(tmp_path_factory):
    out = tmp_path_factory.mktemp("traffic")
    summary = simulate_traffic_logs(out, **SMALL)
    sim = pl.concat([pl.read_csv(p, schema_overrides={"lane": pl.Int32})
                     for p in sorted((out / "sim-csv").glob("*.csv"))])
    lc = pl.read_parquet(out / "truth" / "lane_changes.parquet")
    ab = pl.read_parquet(out / "truth" / "aborted.parquet")
    veh = pl.read_parquet(out / "truth" / "vehicles.parquet")
    return out, summary, sim, lc, ab, veh


@pytest.fixture(scope="module")
def scene():
    """One log's true (noise-free) states, straight from the simulation."""
    spec = TrafficSpec(duration_s=30.0, vehicles=40, length_m=800.0, warmup_s=20.0)
    return simulate_traffic("t", spec, np.random.default_rng(11))


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    kw = {**SMALL, "logs": 1, "duration_s": 10.0, "vehicles": 12, "length_m": 400.0}
    a, b, c = (tmp_path / n for n in "abc")
    simulate_traffic_logs(a, **kw)
    simulate_traffic_logs(b, **kw)
    simulate_traffic_logs(c, **{**kw, "seed": 6})
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert {f.parts[0] for f in files} == {"sim-csv", "ngsim", "highd", "truth", "manifest.json"}
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "sim-csv/traffic01.csv").read_bytes() != (c / "sim-csv/traffic01.csv").read_bytes()


def test_every_vehicle_is_its_own_driver(bed):
    _, summary, sim, _, _, veh = bed
    per_agent = sim.group_by("log_id", "agent_id").agg(pl.col("driver_id").n_unique().alias("n"),
                                                      pl.col("driver_id").first())
    assert per_agent["n"].max() == 1
    assert per_agent["driver_id"].n_unique() == per_agent.height  # across logs too
    assert per_agent.height == veh.height == summary["vehicles"]
    assert sim["is_ego"].all()


def test_vehicles_never_overlap_in_a_lane(scene):
    steps, _ = scene.x.shape
    length = scene.vehicles["length"]
    worst = np.inf
    for r in range(steps):
        here = np.flatnonzero(scene.present[r])
        for k in range(scene.spec.lanes):
            ids = here[scene.lane[r, here] == k]
            if ids.size < 2:
                continue
            ids = ids[np.argsort(scene.x[r, ids])]
            gap = (scene.x[r, ids[1:]] - 0.5 * length[ids[1:]]
                   - scene.x[r, ids[:-1]] - 0.5 * length[ids[:-1]])
            worst = min(worst, gap.min())
    assert worst > 0.0
    assert scene.interventions == 0


def test_a_slow_zone_is_met_by_comfortable_braking_on_a_free_road():
    """When the slow zone comes into force, drivers already near it with no vehicle ahead
    slow at most at their comfortable deceleration (the plain IDM asked for -9 m/s^2)."""
    spec = TrafficSpec(duration_s=30.0, vehicles=30, length_m=800.0, warmup_s=20.0)
    log = simulate_traffic("t", spec, np.random.default_rng(1))
    onset = int(round(0.2 * spec.duration_s * spec.rate_hz))
    after = slice(onset, onset + 30)
    free = []
    for i in np.flatnonzero(log.present[onset]):
        if not 400.0 <= log.x[onset, i] <= 0.78 * spec.length_m:
            continue
        ahead = (log.lane[after] == log.lane[onset, i]) & (log.x[after] > log.x[after, i][:, None])
        if np.where(ahead, log.x[after] - log.x[after, i][:, None], np.inf).min() > 200.0:
            free.append(i)
    assert free
    for i in free:
        assert np.nanmin(log.ax[after, i]) >= -log.vehicles["b"][i] - 0.01


def test_idm_above_the_desired_speed():
    v0, a, b = 10.0, 1.5, 2.0
    plain = idm(20.0, v0, np.inf, 20.0, 1.2, a, b, 2.0)
    gentle = idm(20.0, v0, np.inf, 20.0, 1.2, a, b, 2.0, comfortable_above=True)
    assert plain < -20.0 and -b < gentle < 0.0
    below = idm(8.0, v0, 50.0, 7.0, 1.2, a, b, 2.0)
    assert idm(8.0, v0, 50.0, 7.0, 1.2, a, b, 2.0, comfortable_above=True) == below
    eps = 1e-4                      # the same slope on both sides of v0
    slopes = [(idm(v0 + eps, v0, np.inf, v0, 1.2, a, b, 2.0, comfortable_above=True)
               - idm(v0, v0, np.inf, v0, 1.2, a, b, 2.0)) / eps,
              (idm(v0, v0, np.inf, v0, 1.2, a, b, 2.0)
               - idm(v0 - eps, v0, np.inf, v0, 1.2, a, b, 2.0)) / eps]
    assert slopes[0] == pytest.approx(slopes[1], rel=1e-3)


def test_trucks_keep_right_and_are_slow_and_long(bed):
    _, _, sim, _, _, veh = bed
    trucks = veh.filter(pl.col("class") == "truck")
    cars = veh.filter(pl.col("class") == "car")
    assert trucks.height > 0 and cars.height > 0
    rows = sim.join(veh.select("log_id", "agent_id", "class"), on=["log_id", "agent_id"])
    assert rows.filter(pl.col("class") == "truck")["lane"].max() <= 1  # 3 lanes: the right two
    assert trucks["desired_speed"].max() < cars["desired_speed"].median()
    assert trucks["length"].min() > cars["length"].max()


def test_ground_truth_lists_every_crossing_and_only_those(bed):
    _, _, sim, lc, _, _ = bed
    steps = (sim.sort("log_id", "agent_id", "t")
             .with_columns(pl.col("lane").shift(1).over("log_id", "agent_id").alias("prev"))
             .filter(pl.col("prev").is_not_null() & (pl.col("lane") != pl.col("prev"))))
    assert lc.height > 0
    assert steps.height == lc.height
    joined = steps.join(lc, on=["log_id", "agent_id"], how="left").filter(
        (pl.col("t_right") >= pl.col("t") - 0.1 - 1e-6) & (pl.col("t_right") <= pl.col("t") + 1e-6))
    assert joined.height == lc.height  # each change step has its listed crossing just before it
    assert (joined["prev"] == joined["from_lane"]).all()
    assert (joined["lane"] == joined["to_lane"]).all()
    assert set(lc["direction"]) <= {"left", "right"}
    left = lc["direction"] == "left"
    assert (lc.filter(left)["to_lane"] == lc.filter(left)["from_lane"] + 1).all()
    assert (lc.filter(~left)["to_lane"] == lc.filter(~left)["from_lane"] - 1).all()


def test_listed_crossings_cross_the_lane_line_in_the_positions(bed):
    """0.3 s before the listed time the (noisy) centre is on the old side of the line, 0.3 s
    after on the new side."""
    _, _, sim, lc, _, _ = bed
    for row in lc.iter_rows(named=True):
        track = sim.filter((pl.col("log_id") == row["log_id"])
                           & (pl.col("agent_id") == row["agent_id"]))
        line = max(row["from_lane"], row["to_lane"]) * WIDTH
        sign = 1.0 if row["direction"] == "left" else -1.0
        before = track.filter((pl.col("t") - (row["t"] - 0.3)).abs() < 0.051)["y"]
        after = track.filter((pl.col("t") - (row["t"] + 0.3)).abs() < 0.051)["y"]
        if before.len():
            assert sign * (before[0] - line) < 0, row
        if after.len():
            assert sign * (after[0] - line) > 0, row


def test_blinker_leads_the_crossing_and_forgotten_ones_are_dark(bed):
    _, _, sim, lc, _, _ = bed
    signalled = lc.filter(pl.col("blinker_onset").is_not_null())
    assert signalled.height > 0
    assert (signalled["blinker_lead"] > 0.3).all()
    at = sim.join(lc, on=["log_id", "agent_id"]).filter(
        (pl.col("t") - pl.col("t_right")).abs() < 0.051)
    on = at.filter(pl.col("blinker_onset").is_not_null())
    assert (on["blinker"] == on["direction"]).all()
    off = at.filter(pl.col("blinker_onset").is_null())
    assert (off["blinker"] == "none").all()
    assert (lc["move_duration"].is_between(2.0, 6.0)).all()


def test_aborted_episodes_signal_and_end_without_a_crossing(bed):
    _, _, sim, lc, ab, _ = bed
    assert ab.height > 0
    for row in ab.iter_rows(named=True):
        track = sim.filter((pl.col("log_id") == row["log_id"])
                           & (pl.col("agent_id") == row["agent_id"]))
        during = track.filter(pl.col("t").is_between(row["onset"] + 0.05, row["end"] - 0.05))
        assert (during["blinker"] == row["direction"]).all(), row
        assert during["lane"].n_unique() <= 1
        crossings = lc.filter((pl.col("log_id") == row["log_id"])
                              & (pl.col("agent_id") == row["agent_id"])
                              & pl.col("t").is_between(row["onset"], row["end"] + 1.0))
        assert crossings.height == 0, row


def test_ngsim_file_has_the_dataset_columns_and_units(bed):
    out, _, sim, _, _, _ = bed
    ng = pl.read_csv(out / "ngsim" / "traffic01.csv")
    assert ng.columns == tw.NGSIM_COLUMNS
    one = sim.filter(pl.col("log_id") == "traffic01")
    assert ng.height == one.height
    stamps = ng["Global_Time"].unique().sort()
    assert (stamps.diff().drop_nulls() == 100).all()  # ms at 10 Hz
    assert ng["Frame_ID"].min() == 1
    # speeds in ft/s, lanes numbered from the left from 1, lateral position in ft
    ng = ng.with_columns(((pl.col("Global_Time") - stamps[0]) / 1000).round(1).alias("t"),
                         pl.col("Vehicle_ID").map_elements(lambda v: f"v{v:04d}",
                                                           return_dtype=pl.String)
                         .alias("agent_id"))
    j = ng.join(one.with_columns(pl.col("t").round(1)), on=["agent_id", "t"])
    assert j.height == ng.height
    assert np.allclose(j["v_Vel"] * FT, j["speed"], atol=0.01)
    assert (j["Lane_ID"] == 3 - j["lane"]).all()
    assert np.allclose(3 * WIDTH - j["Local_X"] * FT, j["y"], atol=0.01)
    assert set(ng["v_Class"].unique()) <= {2, 3}


def test_highd_files_have_the_dataset_columns_and_units(bed):
    out, _, sim, _, _, veh = bed
    tracks = pl.read_csv(out / "highd" / "01_tracks.csv")
    meta = pl.read_csv(out / "highd" / "01_tracksMeta.csv")
    rec = pl.read_csv(out / "highd" / "01_recordingMeta.csv")
    assert tracks.columns == tw.HIGHD_COLUMNS
    assert meta.columns == tw.HIGHD_TRACKS_META
    assert rec.columns == tw.HIGHD_RECORDING_META
    assert rec["frameRate"][0] == 25
    assert tracks["frame"].min() == 1
    assert (tracks["frame"].unique().sort().diff().drop_nulls() == 1).all()
    assert set(tracks["laneId"].unique()) <= {6, 7, 8}  # 3 lanes below 2-4 and a gap id
    assert (tracks["xVelocity"] > 0).all()  # the lower carriageway drives towards +x
    # the frame at 25 Hz that falls on a 10 Hz step holds the same vehicle at the same place
    one = sim.filter(pl.col("log_id") == "traffic01")
    t = tracks.with_columns(((pl.col("frame") - 1) / 25).round(2).alias("t"),
                            pl.col("id").map_elements(lambda v: f"v{v:04d}",
                                                      return_dtype=pl.String).alias("agent_id"))
    j = t.join(one.with_columns(pl.col("t").round(2)), on=["agent_id", "t"])
    assert j.height > 0.35 * one.height
    centre_x = j["x"] + 0.5 * j["width"]
    assert np.abs(centre_x - j["x_right"]).median() < 0.3  # both carry ~0.1 m of noise
    assert (8 - j["laneId"] == j["lane"]).mean() > 0.99
    classes = meta.join(veh.filter(pl.col("log_id") == "traffic01")
                        .select(pl.col("vehicle").alias("id"), "class"), on="id")
    assert (classes["class"].str.to_lowercase() == classes["class_right"]).all()


def test_manifest_maps_each_rendering_to_its_log_id(bed):
    out, summary, _, lc, _, _ = bed
    man = json.loads((out / "manifest.json").read_text())
    assert man["scenario"] == "traffic"
    assert man["totals"]["lane_changes"] == lc.height == summary["lane_changes"]
    ids = man["logs"][0]["source_log_ids"]
    assert ids == {"sim-csv": "traffic01", "ngsim": "traffic01", "highd": "01_tracks"}
    assert (lc["t_highd_frame"] == (lc["t"] * 25).round(0).cast(pl.Int64) + 1).all()


def test_cli_writes_the_traffic_bed(tmp_path, ers):
    out = tmp_path / "bed"
    proc = ers("simulate", "-o", out, "--scenario", "traffic", "--logs", "1", "--duration",
               "12", "--vehicles", "15", "--road-length", "500", "--lanes", "2", "--formats",
               "ngsim,highd", "--json")
    summary = json.loads(proc.stdout)
    assert summary["scenario"] == "traffic" and summary["logs"] == 1
    assert (out / "ngsim" / "traffic01.csv").is_file()
    assert (out / "highd" / "01_tracks.csv").is_file()
    assert not (out / "sim-csv").exists()
    tracks = pl.read_csv(out / "highd" / "01_tracks.csv")
    assert set(tracks["laneId"].unique()) <= {5, 6}
    bad = ers("simulate", "-o", tmp_path / "x", "--scenario", "traffic", "--formats", "mcap",
              expect=2)
    assert b"sim-csv" in bad.stderr


def _benchmark():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "traffic.py"
    spec = importlib.util.spec_from_file_location("bench_traffic", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_benchmark_scores_windows_against_the_crossings():
    """The traffic benchmark's window figures on hand-made windows: a lane_change window that
    holds a left crossing and reaches half a lane counts for recall; one that holds it but
    stays within 1 m does not; an aborted one is left out of precision; a lane_keep window
    that holds a crossing or drifts 1.5 m is counted."""
    flat = [0.0] * 6
    up = [0.0, 0.3, 1.0, 1.9, 2.6, 3.0]
    half_up = [0.0, 0.2, 0.5, 0.8, 0.9, 1.0]
    drift = [0.0, 0.3, 0.6, 0.9, 1.2, 1.5]
    windows = pl.DataFrame({
        "window_id": ["a", "b", "c", "d", "e", "f"], "log_id": ["L"] * 6,
        "agent_id": ["v1", "v2", "v3", "v1", "v4", "v5"],
        "t0": [10.0, 20.0, 30.0, 11.0, 40.0, 50.0],
        "mode": ["lane_change", "lane_change", "lane_change", "lane_keep", "lane_keep",
                 "lane_change"],
        "dt": [1.0] * 6, "x": [flat] * 6,
        "y": [up, half_up, flat, flat, drift, flat],
        "aborted": [False, False, False, None, None, True],
    })
    truth = pl.DataFrame({
        "log_id": ["L", "L", "L"], "agent_id": ["v1", "v2", "v9"], "t": [13.0, 22.0, 5.0],
        "direction": ["left", "left", "right"], "blinker_onset": [11.0, 19.0, None],
    })
    fig = _benchmark().window_figures(windows, truth, 3.7)
    assert fig["horizon_s"] == 5.0
    assert fig["truth_signalled"] == 2 and fig["signalled_with_window"] == 2
    assert fig["recall"] == 0.5                      # b holds v2's crossing but never crosses
    assert fig["lane_change_windows_not_aborted"] == 3 and fig["aborted_windows"] == 1
    assert fig["precision"] == round(2 / 3, 4)       # c holds no crossing; f is aborted
    assert fig["lane_keep_with_crossing"] == 1       # d holds v1's crossing at 13 s
    assert fig["lane_keep_over_1_2m"] == 1 and fig["lane_keep_max_lateral_m"] == 1.5
    no_col = _benchmark().window_figures(windows.drop("aborted"), truth, 3.7)
    assert no_col["aborted_column"] is False and no_col["precision"] == 0.5
