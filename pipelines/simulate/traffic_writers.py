"""A traffic log as files: the simulator's CSV, NGSIM-style and highD-style CSV, ground truth.

The NGSIM and highD renderings copy the public datasets' column names, units and conventions
(NGSIM: feet, ms epoch timestamps, 10 Hz frame ids, Lane_ID 1 = leftmost, Local_Y the front
bumper; highD: 25 Hz frame numbers from 1, metres in image axes with y down, x/y the bounding
box's upper-left corner, the lower carriageway driving towards +x, laneIds counted from the top
of the image including the other carriageway's), so the bundled presets meet what a user's
real files hold. Numbers are fixed-decimal text, so the same seed gives the same bytes.
"""

from __future__ import annotations

import io

import numpy as np
import polars as pl

from pipelines.simulate.traffic import TrafficLog, frames_arrays

FT = 0.3048
#: NGSIM Global_Time of the log's first frame (ms since the Unix epoch), as in 2005 recordings
NGSIM_EPOCH_MS = 1_113_433_136_100
HIGHD_RATE_HZ = 25.0
#: image y (m) of the lower carriageway's left (median) edge; the other carriageway lies above
HIGHD_Y_LEFT = 21.0
HIGHD_X0 = 0.0

SIM_COLUMNS = ["log_id", "driver_id", "agent_id", "is_ego", "t", "x", "y", "heading", "speed",
               "blinker", "lane"]
NGSIM_COLUMNS = ["Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y",
                 "Global_X", "Global_Y", "v_length", "v_Width", "v_Class", "v_Vel", "v_Acc",
                 "Lane_ID", "O_Zone", "D_Zone", "Int_ID", "Section_ID", "Direction",
                 "Movement", "Preceding", "Following", "Space_Headway", "Time_Headway",
                 "Location"]
HIGHD_COLUMNS = ["frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity",
                 "xAcceleration", "yAcceleration", "frontSightDistance", "backSightDistance",
                 "dhw", "thw", "ttc", "precedingXVelocity", "precedingId", "followingId",
                 "leftPrecedingId", "leftAlongsideId", "leftFollowingId", "rightPrecedingId",
                 "rightAlongsideId", "rightFollowingId", "laneId"]
HIGHD_TRACKS_META = ["id", "width", "height", "initialFrame", "finalFrame", "numFrames", "class",
                     "drivingDirection", "traveledDistance", "minXVelocity", "maxXVelocity",
                     "meanXVelocity", "minDHW", "minTHW", "minTTC", "numLaneChanges"]
HIGHD_RECORDING_META = ["id", "frameRate", "locationId", "speedLimit", "month", "weekDay",
                        "startTime", "duration", "totalDrivenDistance", "totalDrivenTime",
                        "numVehicles", "numCars", "numTrucks", "upperLaneMarkings",
                        "lowerLaneMarkings"]


def _fixed(col: str, decimals: int) -> pl.Expr:
    """`col` as text with exactly `decimals` decimals, never "-0.000"."""
    scale = 10**decimals
    n = (pl.col(col) * scale).round(0).cast(pl.Int64)
    sign = pl.when(n < 0).then(pl.lit("-")).otherwise(pl.lit(""))
    mag = n.abs()
    if decimals == 0:
        return pl.concat_str([sign, mag.cast(pl.String)]).alias(col)
    return pl.concat_str([sign, (mag // scale).cast(pl.String), pl.lit("."),
                          (mag % scale).cast(pl.String).str.zfill(decimals)]).alias(col)


def _csv(df: pl.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.write_csv(buf, include_header=True, null_value="", quote_style="necessary")
    return buf.getvalue()


def rows(tl: TrafficLog, rng: np.random.Generator, rate_hz: float | None = None) -> pl.DataFrame:
    """The logged rows (with noise) and each vehicle's constants, sorted by time then number."""
    arr = frames_arrays(tl, rng, rate_hz)
    veh = tl.vehicles
    c = arr.pop("vehicle")
    return pl.DataFrame({
        **arr,
        "number": veh["number"][c],
        "agent_id": pl.Series(veh["agent_id"][c], dtype=pl.String),
        "driver_id": pl.Series(veh["driver_id"][c], dtype=pl.String),
        "truck": veh["truck"][c], "length": veh["length"][c], "width": veh["width"][c],
    })


def sim_csv(tl: TrafficLog, df: pl.DataFrame) -> bytes:
    """The simulator's own layout (preset sim-csv): every vehicle is modelled (is_ego true) and
    carries its own driver_id."""
    blink = pl.col("blinker")
    return _csv(df.select(
        pl.lit(tl.log_id).alias("log_id"), "driver_id", "agent_id", pl.lit(True).alias("is_ego"),
        _fixed("t", 3), _fixed("x", 3), _fixed("y", 3), _fixed("heading", 4), _fixed("speed", 3),
        pl.when(blink > 0).then(pl.lit("left")).when(blink < 0).then(pl.lit("right"))
        .otherwise(pl.lit("none")).alias("blinker"),
        "lane"))


def _lane_neighbours(df: pl.DataFrame, step: str) -> pl.DataFrame:
    """Per row: the vehicle ahead and behind in the same lane at the same step (0 for none),
    the bumper gap to the one ahead and its speed."""
    df = df.sort([step, "lane", "x_true"])
    grp = [step, "lane"]
    return df.with_columns(
        pl.col("number").shift(-1).over(grp).fill_null(0).alias("_ahead"),
        pl.col("number").shift(1).over(grp).fill_null(0).alias("_behind"),
        (pl.col("x_true").shift(-1).over(grp) - 0.5 * pl.col("length").shift(-1).over(grp)
         - pl.col("x_true") - 0.5 * pl.col("length")).alias("_gap"),
        (pl.col("x_true").shift(-1).over(grp) - pl.col("x_true")).alias("_front_to_front"),
        pl.col("vx").shift(-1).over(grp).alias("_v_ahead"),
    )


def ngsim_csv(tl: TrafficLog, df: pl.DataFrame) -> bytes:
    """The NGSIM trajectory layout (data.transportation.gov CSV, 25 columns), in feet."""
    n_lanes, width = tl.spec.lanes, tl.spec.lane_width
    left_edge = n_lanes * width
    d = _lane_neighbours(df, "step").sort(["step", "number"])
    d = d.with_columns(pl.len().over("number").alias("_frames"))
    bearing = np.deg2rad(-25.0)
    cb, sb = float(np.cos(bearing)), float(np.sin(bearing))
    front = pl.col("x") + 0.5 * pl.col("length")
    lat_ft = (left_edge - pl.col("y")) / FT
    out = d.select(
        pl.col("number").alias("Vehicle_ID"),
        (pl.col("step") + 1).alias("Frame_ID"),
        pl.col("_frames").alias("Total_Frames"),
        (pl.lit(NGSIM_EPOCH_MS, pl.Int64) + pl.col("step") * 100).alias("Global_Time"),
        lat_ft.alias("Local_X"),
        (front / FT).alias("Local_Y"),
        (6_042_000.0 + (front * cb + (left_edge - pl.col("y")) * sb) / FT).alias("Global_X"),
        (2_133_000.0 + (front * sb - (left_edge - pl.col("y")) * cb) / FT).alias("Global_Y"),
        (pl.col("length") / FT).alias("v_length"),
        (pl.col("width") / FT).alias("v_Width"),
        pl.when(pl.col("truck")).then(3).otherwise(2).alias("v_Class"),
        (pl.col("speed") / FT).alias("v_Vel"),
        (pl.col("ax") / FT).alias("v_Acc"),
        (n_lanes - pl.col("lane")).alias("Lane_ID"),
        *(pl.lit(None, pl.String).alias(c) for c in
          ("O_Zone", "D_Zone", "Int_ID", "Section_ID", "Direction", "Movement")),
        pl.col("_ahead").alias("Preceding"),
        pl.col("_behind").alias("Following"),
        (pl.col("_front_to_front").fill_null(0.0) / FT).alias("Space_Headway"),
        pl.when(pl.col("_ahead") == 0).then(0.0)
        .when(pl.col("vx") < 0.01).then(9999.99)
        .otherwise(pl.col("_front_to_front") / pl.col("vx")).alias("Time_Headway"),
        pl.lit("ers-sim").alias("Location"),
    )
    out = out.with_columns(
        _fixed("Local_X", 3), _fixed("Local_Y", 3), _fixed("Global_X", 3), _fixed("Global_Y", 3),
        _fixed("v_length", 1), _fixed("v_Width", 1), _fixed("v_Vel", 2), _fixed("v_Acc", 2),
        _fixed("Space_Headway", 2), _fixed("Time_Headway", 2))
    return _csv(out.select(NGSIM_COLUMNS))


def _side(d: pl.DataFrame, offset: int) -> pl.DataFrame:
    """Preceding, alongside and following vehicle in the lane `offset` away (+1 left)."""
    right = d.select("frame", "lane", "x_true", "number", "length").rename(
        {"number": "_other", "length": "_olen", "x_true": "_ox"})
    right = right.with_columns((pl.col("lane") - offset).alias("lane")).sort("_ox")
    base = d.select("frame", "lane", "x_true", "number", "length").sort("x_true")
    kw = {"left_on": "x_true", "right_on": "_ox", "by": ["frame", "lane"],
          "check_sortedness": False, "allow_exact_matches": False}
    ahead = base.join_asof(right, strategy="forward", **kw)
    behind = base.join_asof(right, strategy="backward", **kw)

    def split(j: pl.DataFrame, tag: str) -> pl.DataFrame:
        overlap = (pl.col("_ox") - pl.col("x_true")).abs() < 0.5 * (pl.col("length")
                                                                  + pl.col("_olen"))
        return j.select("frame", "number",
                        pl.when(overlap).then(0).otherwise(pl.col("_other")).fill_null(0)
                        .alias(f"_{tag}"),
                        pl.when(overlap).then(pl.col("_other")).otherwise(0).fill_null(0)
                        .alias(f"_{tag}_along"))

    a, b = split(ahead, "pre"), split(behind, "fol")
    j = a.join(b, on=["frame", "number"])
    along = pl.when(pl.col("_pre_along") > 0).then(pl.col("_pre_along")) \
        .otherwise(pl.col("_fol_along"))
    return j.select("frame", "number", pl.col("_pre").alias("pre"), along.alias("along"),
                    pl.col("_fol").alias("fol"))


def highd_files(tl: TrafficLog, df: pl.DataFrame, recording: int) -> dict[str, bytes]:
    """`NN_tracks.csv`, `NN_tracksMeta.csv` and `NN_recordingMeta.csv` of one recording;
    `df` holds the rows at 25 Hz."""
    n_lanes, width = tl.spec.lanes, tl.spec.lane_width
    first_lower = n_lanes + 3          # laneIds 2.. above, a gap id, then this carriageway
    d = df.with_columns(pl.col("step").alias("frame0"),
                        (pl.col("step") + 1).alias("frame"))
    d = _lane_neighbours(d, "frame")
    left, right = _side(d, 1), _side(d, -1)
    d = d.join(left.rename({"pre": "lp", "along": "la", "fol": "lf"}), on=["frame", "number"],
               how="left").join(right.rename({"pre": "rp", "along": "ra", "fol": "rf"}),
                                on=["frame", "number"], how="left")
    d = d.sort(["frame", "number"])
    d = d.with_columns(
        pl.col("vy").diff().over("number").fill_null(0.0).mul(HIGHD_RATE_HZ).alias("_ay"))
    y_img_centre = HIGHD_Y_LEFT + n_lanes * width - pl.col("y")
    gap = pl.col("_gap")
    closing = pl.col("vx") - pl.col("_v_ahead")
    tracks = d.select(
        "frame", pl.col("number").alias("id"),
        (HIGHD_X0 + pl.col("x") - 0.5 * pl.col("length")).alias("x"),
        (y_img_centre - 0.5 * pl.col("width")).alias("y"),
        pl.col("length").alias("width"), pl.col("width").alias("height"),
        (pl.col("speed") * pl.col("heading").cos()).alias("xVelocity"),
        (-pl.col("speed") * pl.col("heading").sin()).alias("yVelocity"),
        pl.col("ax").alias("xAcceleration"), (-pl.col("_ay")).alias("yAcceleration"),
        (tl.spec.length_m - pl.col("x")).alias("frontSightDistance"),
        pl.col("x").alias("backSightDistance"),
        gap.fill_null(0.0).alias("dhw"),
        pl.when(gap.is_null() | (pl.col("vx") < 0.01)).then(0.0)
        .otherwise(gap / pl.col("vx")).alias("thw"),
        pl.when(gap.is_null() | (closing <= 0)).then(0.0).otherwise(gap / closing).alias("ttc"),
        pl.col("_v_ahead").fill_null(0.0).alias("precedingXVelocity"),
        pl.col("_ahead").alias("precedingId"), pl.col("_behind").alias("followingId"),
        pl.col("lp").fill_null(0).alias("leftPrecedingId"),
        pl.col("la").fill_null(0).alias("leftAlongsideId"),
        pl.col("lf").fill_null(0).alias("leftFollowingId"),
        pl.col("rp").fill_null(0).alias("rightPrecedingId"),
        pl.col("ra").fill_null(0).alias("rightAlongsideId"),
        pl.col("rf").fill_null(0).alias("rightFollowingId"),
        (first_lower + (n_lanes - 1) - pl.col("lane")).alias("laneId"),
    )
    meta = tracks.group_by("id", maintain_order=True).agg(
        pl.col("width").first(), pl.col("height").first(),
        pl.col("frame").min().alias("initialFrame"), pl.col("frame").max().alias("finalFrame"),
        pl.len().alias("numFrames"),
        (pl.col("x").last() - pl.col("x").first()).alias("traveledDistance"),
        pl.col("xVelocity").min().alias("minXVelocity"),
        pl.col("xVelocity").max().alias("maxXVelocity"),
        pl.col("xVelocity").mean().alias("meanXVelocity"),
        pl.col("dhw").filter(pl.col("dhw") > 0).min().fill_null(-1.0).alias("minDHW"),
        pl.col("thw").filter(pl.col("thw") > 0).min().fill_null(-1.0).alias("minTHW"),
        pl.col("ttc").filter(pl.col("ttc") > 0).min().fill_null(-1.0).alias("minTTC"),
        (pl.col("laneId").diff().fill_null(0) != 0).sum().alias("numLaneChanges"),
    ).sort("id")
    trucks = dict(zip(tl.vehicles["number"].tolist(), tl.vehicles["truck"].tolist()))
    meta = meta.with_columns(
        pl.col("id").replace_strict(trucks, return_dtype=pl.Boolean).alias("_truck"))
    meta = meta.select(
        "id", "width", "height", "initialFrame", "finalFrame", "numFrames",
        pl.when(pl.col("_truck")).then(pl.lit("Truck")).otherwise(pl.lit("Car")).alias("class"),
        pl.lit(2).alias("drivingDirection"), "traveledDistance", "minXVelocity",
        "maxXVelocity", "meanXVelocity", "minDHW", "minTHW", "minTTC", "numLaneChanges")
    floats2 = ["x", "y", "width", "height", "xVelocity", "yVelocity", "xAcceleration",
               "yAcceleration", "frontSightDistance", "backSightDistance", "dhw", "thw", "ttc",
               "precedingXVelocity"]
    tracks = tracks.with_columns(*(_fixed(c, 2) for c in floats2))
    meta = meta.with_columns(*(_fixed(c, 2) for c in (
        "width", "height", "traveledDistance", "minXVelocity", "maxXVelocity", "meanXVelocity",
        "minDHW", "minTHW", "minTTC")))
    upper = ";".join(f"{HIGHD_Y_LEFT - 1.0 - n_lanes * width + k * width:.2f}"
                     for k in range(n_lanes + 1))
    lower = ";".join(f"{HIGHD_Y_LEFT + k * width:.2f}" for k in range(n_lanes + 1))
    n_trucks = int(tl.vehicles["truck"].sum())
    n_veh = len(tl.vehicles["number"])
    duration = (int(tracks["frame"].max()) - 1) / HIGHD_RATE_HZ if tracks.height else 0.0
    rec = pl.DataFrame({
        "id": [recording], "frameRate": [int(HIGHD_RATE_HZ)], "locationId": [1],
        "speedLimit": [-1.0], "month": ["09.2017"], "weekDay": ["Wed"], "startTime": ["08:38"],
        "duration": [round(duration, 2)],
        "totalDrivenDistance": [round(float(tl.vx[tl.present].sum() * tl.dt), 2)],
        "totalDrivenTime": [round(float(tl.present.sum() * tl.dt), 2)],
        "numVehicles": [n_veh], "numCars": [n_veh - n_trucks], "numTrucks": [n_trucks],
        "upperLaneMarkings": [upper], "lowerLaneMarkings": [lower],
    })
    stem = f"{recording:02d}"
    return {f"{stem}_tracks.csv": _csv(tracks.select(HIGHD_COLUMNS)),
            f"{stem}_tracksMeta.csv": _csv(meta.select(HIGHD_TRACKS_META)),
            f"{stem}_recordingMeta.csv": _csv(rec.select(HIGHD_RECORDING_META))}


def truth_tables(tl: TrafficLog) -> tuple[pl.DataFrame, pl.DataFrame, pl.DataFrame]:
    """(lane_changes, aborted, vehicles) of one log; times in the frames' t (s since the log's
    first frame, which every rendering shares) and as the NGSIM and highD source stamps."""
    def stamps(col: str, name: str) -> list[pl.Expr]:
        c = pl.col(col)
        return [(pl.lit(NGSIM_EPOCH_MS, pl.Int64) + (c * 1000).round(0).cast(pl.Int64))
                .alias(f"{name}_ngsim_ms"),
                ((c * HIGHD_RATE_HZ).round(0).cast(pl.Int64) + 1).alias(f"{name}_highd_frame")]

    def direction(col: str) -> pl.Expr:
        return pl.when(pl.col(col) > 0).then(pl.lit("left")).otherwise(pl.lit("right"))

    lc_schema = {"number": pl.Int64, "agent_id": pl.String, "driver_id": pl.String,
                 "direction": pl.Int64, "from_lane": pl.Int64, "to_lane": pl.Int64,
                 "t_decision": pl.Float64, "t_move": pl.Float64, "duration": pl.Float64,
                 "t_onset": pl.Float64, "t_cross": pl.Float64}
    lc = pl.DataFrame(tl.lane_changes or None, schema=lc_schema, orient="row") \
        if tl.lane_changes else pl.DataFrame(schema=lc_schema)
    lc = lc.sort("t_cross").select(
        pl.lit(tl.log_id).alias("log_id"), "agent_id", pl.col("number").alias("vehicle"),
        "driver_id", direction("direction").alias("direction"),
        pl.col("from_lane").cast(pl.Int32), pl.col("to_lane").cast(pl.Int32),
        pl.col("t_cross").alias("t"), *stamps("t_cross", "t"),
        pl.col("t_onset").alias("blinker_onset"),
        (pl.col("t_cross") - pl.col("t_onset")).alias("blinker_lead"),
        "t_decision", pl.col("t_move").alias("t_move_start"),
        (pl.col("t_move") + pl.col("duration")).alias("t_move_end"),
        pl.col("duration").alias("move_duration"))
    ab_schema = {"number": pl.Int64, "agent_id": pl.String, "driver_id": pl.String,
                 "direction": pl.Int64, "t_onset": pl.Float64, "t_end": pl.Float64,
                 "from_lane": pl.Int64}
    ab = pl.DataFrame(tl.aborted, schema=ab_schema, orient="row") \
        if tl.aborted else pl.DataFrame(schema=ab_schema)
    ab = ab.sort("t_onset").select(
        pl.lit(tl.log_id).alias("log_id"), "agent_id", pl.col("number").alias("vehicle"),
        "driver_id", direction("direction").alias("direction"),
        pl.col("from_lane").cast(pl.Int32), pl.col("t_onset").alias("onset"),
        pl.col("t_end").alias("end"), *stamps("t_onset", "onset"), *stamps("t_end", "end"))
    veh = tl.vehicles
    present = tl.present
    first = present.argmax(axis=0)
    last = present.shape[0] - 1 - present[::-1].argmax(axis=0)
    vehicles = pl.DataFrame({
        "log_id": [tl.log_id] * len(veh["number"]), "agent_id": list(veh["agent_id"]),
        "vehicle": veh["number"], "driver_id": list(veh["driver_id"]),
        "class": np.where(veh["truck"], "truck", "car"), "length": veh["length"],
        "width": veh["width"], "desired_speed": veh["v0"], "time_headway": veh["T"],
        "lc_duration": veh["lc_dur"], "signals_late": veh["late"],
        "forget_rate": veh["forget"], "heading_noise_deg": np.rad2deg(veh["heading_sd"]),
        "t_first": first * tl.dt, "t_last": last * tl.dt,
    })
    return lc, ab, vehicles


__all__ = ["HIGHD_COLUMNS", "NGSIM_COLUMNS", "SIM_COLUMNS", "highd_files", "ngsim_csv", "rows",
           "sim_csv", "truth_tables"]
