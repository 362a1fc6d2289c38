"""Environment features on hand-built scenes: gaps, TTC, headway, presence, lanes, no NaN."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from _scenes import CENTRES, Car, Change, Scene, frames
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.features import feature_names
from pipelines.segment import segment_options, timeline

OPTS = segment_options()
RADIUS, CAP = OPTS["neighbour_radius"], OPTS["ttc_cap"]


def at(df: pl.DataFrame, t: float) -> dict:
    rows = timeline(df, **OPTS).rows
    return rows.filter((pl.col("t") - t).abs() < 1e-6).row(0, named=True)


def scene() -> Scene:
    # ego in lane 0 at 20 m/s; lead 40 m ahead at 15 m/s; left-rear 20 m behind at 25 m/s;
    # a left car 80 m ahead is outside the 50 m radius
    return Scene(duration=12, speed=20.0, cars=[
        Car("lead", 40.0, 0, 15.0), Car("left_rear", -20.0, 1, 25.0),
        Car("far", 80.0, 1, 20.0)])


def test_hand_built_scene_gaps_ttc_headway():
    r = at(frames(scene()), 0.0)
    assert r["f_speed"] == pytest.approx(20.0)
    assert r["f_lead_present"] == 1.0
    assert r["f_lead_gap"] == pytest.approx(40.0, abs=1e-6)
    assert r["f_lead_rel_speed"] == pytest.approx(-5.0)
    assert r["f_lead_ttc"] == pytest.approx(8.0)
    assert r["f_lead_headway"] == pytest.approx(2.0)
    assert r["f_left_rear_present"] == 1.0
    assert r["f_left_rear_gap"] == pytest.approx(20.0, abs=1e-6)
    assert r["f_left_rear_rel_speed"] == pytest.approx(5.0)
    assert r["f_left_rear_ttc"] == pytest.approx(4.0)
    assert r["f_left_rear_headway"] == pytest.approx(20.0 / 25.0)
    # absent neighbours: flag 0 and the documented sentinels
    assert r["f_left_lead_present"] == 0.0
    assert r["f_left_lead_gap"] == RADIUS
    assert r["f_left_lead_ttc"] == CAP
    assert r["f_left_lead_rel_speed"] == 0.0
    assert r["f_right_lead_present"] == 0.0 and r["f_right_rear_present"] == 0.0
    assert r["f_left_lane"] == 1.0 and r["f_right_lane"] == 0.0
    assert abs(r["f_lane_offset"]) < 1e-6 and abs(r["f_heading_rel"]) < 1e-9


def test_ttc_is_capped_and_closing_matters():
    df = frames(Scene(duration=6, speed=20.0, cars=[Car("lead", 30.0, 0, 25.0)]))
    r = at(df, 0.0)
    assert r["f_lead_ttc"] == CAP                  # opening gap: not closing
    df = frames(Scene(duration=6, speed=20.0, cars=[Car("lead", 45.0, 0, 19.0)]))
    assert at(df, 0.0)["f_lead_ttc"] == CAP        # 45 s > cap


def test_lateral_offset_from_estimated_lane_centres():
    s = Scene(duration=12, cars=[Car(f"c{i}", 30.0 * i - 60, i % 2, 18.0) for i in range(6)])
    df = frames(s).with_columns(
        y=pl.when(pl.col("is_ego")).then(pl.col("y") + 0.4).otherwise(pl.col("y")))
    r = at(df, 2.0)
    assert r["f_lane_offset"] == pytest.approx(0.4, abs=0.05)


def test_missing_lanes_are_filled_from_the_nearest_centre():
    s = Scene(duration=8, cars=[Car("a", 20.0, 1, 18.0), Car("b", -30.0, 0, 18.0),
                                Car("c", -45.0, 1, 18.0)])
    df = frames(s).with_columns(
        lane=pl.when(pl.col("agent_id") == "a").then(None).otherwise(pl.col("lane")))
    r = at(df, 1.0)
    assert r["f_left_lead_present"] == 1.0      # "a" (no lane index) sits on lane 1's centre


def test_blinker_is_not_a_feature():
    assert not any("blink" in name for name in feature_names())
    df = frames(Scene(duration=20, changes=[Change(5, 1)], cars=[Car("a", 30, 0, 15.0)]))
    quiet = df.with_columns(blinker=pl.lit("none"))
    a = timeline(df, **OPTS).rows.select(feature_names())
    b = timeline(quiet, **OPTS).rows.select(feature_names())
    assert a.equals(b)


@settings(max_examples=12, deadline=None)
@given(speed=st.floats(0.0, 35.0), cars=st.lists(
    st.tuples(st.floats(-80, 80), st.integers(0, 1), st.floats(0.0, 35.0)), max_size=4),
    null_lanes=st.booleans(), null_blinker=st.booleans())
def test_features_are_never_nan(speed, cars, null_lanes, null_blinker):
    s = Scene(duration=3, speed=speed,
              cars=[Car(f"c{i}", x, lane, v) for i, (x, lane, v) in enumerate(cars)])
    df = frames(s)
    if null_lanes:
        df = df.with_columns(lane=pl.lit(None, pl.Int32))
    if null_blinker:
        df = df.with_columns(blinker=pl.lit(None, pl.String))
    rows = timeline(df, **OPTS).rows
    values = rows.select(feature_names()).to_numpy()
    assert values.shape[0] == 30
    assert np.isfinite(values).all()
    assert set(rows.select(pl.col("^f_.*_present$")).to_numpy().ravel()) <= {0.0, 1.0}


def test_lane_centres_are_where_the_traffic_drives():
    s = Scene(duration=10, cars=[Car(f"c{i}", 15.0 * i - 40, i % 2, 18.0) for i in range(6)])
    rows = timeline(frames(s), **OPTS).rows
    assert rows["f_lane_offset"].abs().max() < 1e-6
    assert CENTRES[0] == pytest.approx(1.85)


@settings(max_examples=15, deadline=None)
@given(cars=st.lists(st.tuples(st.floats(-80, 80), st.integers(0, 1), st.floats(5, 35)),
                     min_size=0, max_size=7), start_lane=st.integers(0, 1))
def test_neighbour_slots_match_a_brute_force_search(cars, start_lane):
    """Every slot's gap and speed against the nearest agent found by checking every pair."""
    from pipelines.features import SLOTS, environment_features, road_frame
    from pipelines.segment import resample

    s = Scene(duration=3, speed=20.0, start_lane=start_lane,
              cars=[Car(f"c{i}", x0, lane, v) for i, (x0, lane, v) in enumerate(cars)])
    lat = road_frame(resample(frames(s), dt=OPTS["dt"], max_gap=OPTS["max_gap"]))
    ego = lat.filter(pl.col("is_ego")).sort("seg", "k")
    got = environment_features(ego, lat, dt=OPTS["dt"], neighbour_radius=RADIUS,
                               ttc_cap=CAP, headway_cap=OPTS["headway_cap"])
    others = lat.filter(~pl.col("is_ego"))
    for row in got.iter_rows(named=True):
        at_k = others.filter(pl.col("k") == row["k"])
        for slot, rel, ahead in SLOTS:
            best, alongside = None, False
            for o in at_k.iter_rows(named=True):
                ds = o["s"] - row["s"]
                # exactly alongside, ahead and behind differ by rounding: either slot is right
                alongside |= o["lane"] - row["lane"] == rel and abs(ds) < 1e-6
                side = (ds > 0 if rel == 0 else ds >= 0) if ahead else ds < 0
                if o["lane"] - row["lane"] != rel or not side:
                    continue
                cand = (abs(ds), o["agent_id"], o)
                if best is None or cand[:2] < best[:2]:
                    best = cand
            if alongside:
                continue
            near = best is not None and (best[2]["x"] - row["x"]) ** 2 + \
                (best[2]["y"] - row["y"]) ** 2 <= RADIUS ** 2
            assert row[f"f_{slot}_present"] == (1.0 if near else 0.0), (slot, row["k"])
            if near:
                assert row[f"f_{slot}_gap"] == pytest.approx(best[0], abs=1e-6)


def test_history_features_against_brute_force():
    """Least-squares lateral velocity, 1 s shifts, speed deficit and lane speeds, recomputed
    row by row from the timeline's own positions and speeds."""
    s = Scene(duration=20, speed=18.0, changes=[Change(6, 1)],
              cars=[Car("slow", 30.0, 0, 12.0), Car("a", -10.0, 1, 24.0),
                    Car("b", 60.0, 1, 20.0)])
    df = frames(s).with_columns(speed=pl.col("speed") + 2.0 * (pl.col("t") / 7.0).sin())
    rows = timeline(df, **OPTS).rows.sort("seg", "k")
    dt = OPTS["dt"]
    n = round(1.0 / dt)
    w = round(10.0 / dt)
    d, v = rows["d"].to_numpy(), rows["speed"].to_numpy()
    fit, shift = rows["f_lateral_velocity_fit"].to_numpy(), rows["f_lateral_shift_1s"].to_numpy()
    deficit = rows["f_speed_deficit"].to_numpy()
    for i in range(len(rows)):
        if i >= n:
            t = np.arange(n + 1) * dt
            assert fit[i] == pytest.approx(np.polyfit(t, d[i - n:i + 1], 1)[0], abs=1e-9)
        assert shift[i] == pytest.approx(d[i] - d[max(0, i - n)], abs=1e-12)
        assert deficit[i] == pytest.approx(v[max(0, i - w + 1):i + 1].max() - v[i], abs=1e-12)
    # the lane speeds, before the change: lane 0 holds the ego and "slow" (12 m/s), lane 1
    # "a" (24) and "b" (20), every speed column shifted by the same wave; no lane to the right
    r = rows.filter(pl.col("k") == 20).row(0, named=True)
    wave = r["f_speed"] - 18.0
    own = (r["f_speed"] + 12.0 + wave) / 2
    assert r["f_lane_speed_rel"] == pytest.approx(own - r["f_speed"], abs=0.05)
    assert r["f_left_lane_gain"] == pytest.approx(22.0 + wave - own, abs=0.05)
    assert r["f_right_lane_gain"] == 0.0
    assert r["f_offset_toward_edge"] == pytest.approx(abs(r["f_lane_offset"]))


def test_lateral_motion_now_and_toward_a_lane_against_brute_force():
    """The quadratic fit's end-point velocity and acceleration (np.polyfit over the last 1.5 s)
    and the components toward an existing lane, row by row; two lanes, so the ego sees one
    lane beside it, on the left before its change and on the right after it."""
    from pipelines.features import QUAD_SPAN

    s = Scene(duration=20, speed=18.0, changes=[Change(6, 1)])
    rows = timeline(frames(s), **OPTS).rows.sort("seg", "k")
    dt = OPTS["dt"]
    q = round(QUAD_SPAN / dt)
    d = rows["d"].to_numpy()
    left, right = rows["f_left_lane"].to_numpy(), rows["f_right_lane"].to_numpy()
    assert set(zip(left, right)) == {(1.0, 0.0), (0.0, 1.0)}
    side = np.where(left > 0.5, 1.0, -1.0)
    vel, acc = rows["f_lateral_velocity_now"].to_numpy(), rows["f_lateral_accel_now"].to_numpy()
    checks = 0
    for i in range(q, len(rows)):
        t = -np.arange(q + 1)[::-1] * dt
        c2, c1, _ = np.polyfit(t, d[i - q:i + 1], 2)
        assert vel[i] == pytest.approx(side[i] * c1, abs=1e-6)
        assert acc[i] == pytest.approx(side[i] * 2 * c2, abs=1e-5)
        checks += 1
    assert checks > 100
    for name, base in (("f_lateral_velocity_toward_lane", "f_lateral_velocity_fit"),
                       ("f_lateral_shift_toward_lane", "f_lateral_shift_1s"),
                       ("f_offset_toward_lane", "f_lane_offset")):
        assert rows[name].to_numpy() == pytest.approx(side * rows[base].to_numpy(), abs=1e-12)
    # the end-point velocity sees the move sooner than the straight-line slope does
    tt = rows["t"].to_numpy()
    first = {c: tt[np.argmax(rows[c].to_numpy() > 0.2)]
             for c in ("f_lateral_velocity_now", "f_lateral_velocity_toward_lane")}
    assert 7.5 < first["f_lateral_velocity_now"] < first["f_lateral_velocity_toward_lane"]
