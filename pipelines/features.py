"""Environment features e_k of an ego agent at any lattice time: the classifier's view of a scene.

The frames carry no map, so the lane geometry is estimated from the traffic itself (see
docs/segmentation.md, "Lane geometry"): per log a road axis (principal direction of the
positions within each stretch an agent drives in one lane, oriented along the mean heading), and
per lane index a centre line and a direction (the median lateral position and the median
direction of travel, from the positions, of the agents driving in that lane, in 25 m bins along
the axis, with a per-lane fallback for bins seen by fewer than 5 passages). Logs without lane
indices get lanes derived from the lateral position. Every feature is float64 and never NaN: a
missing neighbour is a presence flag of 0 with documented sentinel values, so the
same columns mean the same thing at every time step and in every log.

The blinker is deliberately not a feature: the paper's theta(e_k, E) infers the mode from the
environment and the vehicle's motion relative to its lane, which is what makes it predictive.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import polars as pl

log = logging.getLogger("ers")

#: length of a road-axis bin for the lane centre lines (m); a bin counts only with this many
#: samples from this many distinct passages (agent and segment), else the lane-wide estimate is
#: used, so that no vehicle ever defines the centre of its own lane
BIN_LENGTH = 25.0
MIN_BIN_SAMPLES = 10
MIN_BIN_PASSAGES = 5
#: span (s) of the backward difference that estimates acceleration (causal: past samples only)
ACCEL_SPAN = 0.5
#: floor of the speed a time headway divides by (m/s), so standing traffic stays finite
MIN_SPEED = 0.1
#: the direction of a lane is the median direction of travel in it, measured from the
#: positions this many lattice steps either side, where they are MIN_MOTION (m) apart or more
MOTION_SPAN = 5
MIN_MOTION = 0.5
#: a derived lane index changes only this far (m) past the lane boundary (position noise)
DERIVED_LANE_HYSTERESIS = 0.3

#: neighbour slots: (name, lane relative to ego: +1 left / -1 right, ahead?)
SLOTS = (
    ("lead", 0, True),
    ("left_lead", 1, True),
    ("left_rear", 1, False),
    ("right_lead", -1, True),
    ("right_rear", -1, False),
)
SLOT_FIELDS = ("present", "gap", "rel_speed", "headway", "ttc")
#: span (s) of the recent-history features (lateral displacement, speed change)
HISTORY_SPAN = 1.0
#: span (s) of the running maximum of the ego's speed, a causal proxy of its desired speed
DESIRED_SPAN = 10.0
EGO_FEATURES = ("f_speed", "f_accel", "f_lane_offset", "f_heading_rel", "f_lateral_speed",
                "f_left_lane", "f_right_lane")
#: added later (contracts grow by columns): history, desired speed and the speeds of the lanes
HISTORY_FEATURES = ("f_lateral_shift_1s", "f_offset_toward_edge", "f_speed_change_1s",
                    "f_speed_deficit", "f_lane_speed_rel", "f_left_lane_gain",
                    "f_right_lane_gain", "f_lateral_velocity_fit")
#: added later: the lateral motion toward a lane that exists (a change can only go there)
TOWARD_FEATURES = ("f_lateral_velocity_toward_lane", "f_lateral_shift_toward_lane",
                   "f_offset_toward_lane", "f_lateral_velocity_now", "f_lateral_accel_now")
#: span (s) of the quadratic fit of the lateral position whose end point gives the lateral
#: velocity and acceleration *now* (a straight-line fit lags by half its span)
QUAD_SPAN = 1.5


def feature_names() -> list[str]:
    """Every `f_*` column `environment_features` adds, in a fixed order."""
    return list(EGO_FEATURES) + [f"f_{slot}_{field}" for slot, _, _ in SLOTS
                                 for field in SLOT_FIELDS] + list(HISTORY_FEATURES) \
        + list(TOWARD_FEATURES)


def _wrap(angle: pl.Expr) -> pl.Expr:
    """Angles into (-pi, pi]."""
    return pl.arctan2(angle.sin(), angle.cos())


def _mean(e: pl.Expr) -> pl.Expr:
    """A group mean summed in one piece. Polars' fast-path mean merges per-thread partial sums
    in whatever order the threads finish, so its last bit changed from run to run (and between
    a worker with one thread and a process with two); the road frame must be reproducible."""
    return e.implode().list.mean()


def _direction(angle: pl.Expr) -> pl.Expr:
    """The circular mean of an angle column (rad)."""
    return pl.arctan2(_mean(angle.sin()), _mean(angle.cos()))


def road_frame(lattice: pl.DataFrame, *, lane_width: float = 0.0) -> pl.DataFrame:
    """Add the road frame and lane geometry to resampled frames.

    Adds `s` (m along the road axis), `d` (m to the left of it), `lane` filled where it was null
    (nearest estimated lane centre), `lane_offset` (m left of the lane centre), `heading_rel`
    (rad, heading minus the lane direction), `lane_dir` (rad, world frame: the direction of
    the lane at the row's position, from the direction of travel), `left_lane` /
    `right_lane` (1.0 when the lane index next to it is driven by anyone in the log) and
    `lane_source`: `column` (the log carries lane indices), `derived` (it carries none, and
    they were derived from `d` with `lane_width`; see `derive_lanes`) or `none` (none, and
    `lane_width` is 0: one lane).
    """
    lat = lattice.with_columns(pl.int_range(pl.len(), dtype=pl.Int64).alias("_row"))
    no_lane = lat.group_by("log_id").agg(pl.col("lane").is_not_null().any().alias("_has"))
    missing = sorted(no_lane.filter(~pl.col("_has"))["log_id"].to_list())
    source = pl.lit("column")
    if missing:
        lat = lat.with_columns(
            pl.when(pl.col("log_id").is_in(missing)).then(pl.lit(0, pl.Int32))
            .otherwise(pl.col("lane")).alias("lane"))
        if lane_width > 0:
            # twice: the first axis is tilted a little by the lane changes the second ignores
            for _ in range(2):
                lat = derive_lanes(_project(lat, _axes(lat)), missing, lane_width).drop(
                    "s", "d", "_th", "_hrel", "_mx", "_my")
            source = pl.when(pl.col("log_id").is_in(missing)).then(pl.lit("derived")) \
                .otherwise(source)
        else:
            log.warning("log(s) %s carry no lane index; treating each as a single lane, so "
                        "lane changes there cannot be detected (set [segment] lane_width to "
                        "derive lanes from positions)", ", ".join(missing[:5]))
            source = pl.when(pl.col("log_id").is_in(missing)).then(pl.lit("none")) \
                .otherwise(source)
    lat = _project(lat.with_columns(source.alias("lane_source")), _axes(lat))
    # the direction of travel from the positions (not the heading column, which may be
    # biased or noisy): over MOTION_SPAN steps either side, where the vehicle moved at all
    dx = (pl.col("x").shift(-MOTION_SPAN) - pl.col("x").shift(MOTION_SPAN)).over("seg")
    dy = (pl.col("y").shift(-MOTION_SPAN) - pl.col("y").shift(MOTION_SPAN)).over("seg")
    lat = lat.with_columns(
        _bin=(pl.col("s") / BIN_LENGTH).floor().cast(pl.Int64),
        _mrel=pl.when(dx.pow(2) + dy.pow(2) > MIN_MOTION ** 2)
        .then(_wrap(pl.arctan2(dy, dx) - pl.col("_th"))),
    )

    known = lat.filter(pl.col("lane").is_not_null())
    lanes = known.group_by("log_id", "lane").agg(
        _cd=pl.col("d").median(),
        _cdir=pl.coalesce(pl.col("_mrel").median(), _wrap(pl.col("_hrel")).median()),
    )
    if lat["lane"].null_count():
        lat = _fill_lanes(lat, lanes)
    bins = known.group_by("log_id", "lane", "_bin").agg(
        _bd=pl.col("d").median(),
        _bdir=pl.col("_mrel").median(),
        _bn=pl.len(),
        _bp=pl.struct("agent_id", "seg").n_unique(),
    ).filter((pl.col("_bn") >= MIN_BIN_SAMPLES) & (pl.col("_bp") >= MIN_BIN_PASSAGES)
             ).drop("_bn", "_bp")

    present = lanes.select("log_id", "lane", pl.lit(1.0).alias("_e"))
    lat = (
        lat.join(lanes, on=["log_id", "lane"], how="left")
        .join(bins, on=["log_id", "lane", "_bin"], how="left")
        .join(present.with_columns(pl.col("lane") - 1).rename({"_e": "left_lane"}),
              on=["log_id", "lane"], how="left")
        .join(present.with_columns(pl.col("lane") + 1).rename({"_e": "right_lane"}),
              on=["log_id", "lane"], how="left")
        .with_columns(
            lane_offset=pl.col("d") - pl.coalesce("_bd", "_cd", pl.col("d")),
            heading_rel=_wrap(pl.col("_hrel") - pl.coalesce("_bdir", "_cdir", pl.lit(0.0))),
            lane_dir=_wrap(pl.col("_th") + pl.coalesce("_bdir", "_cdir", pl.lit(0.0))),
            left_lane=pl.col("left_lane").fill_null(0.0),
            right_lane=pl.col("right_lane").fill_null(0.0),
        )
        .sort("_row")
    )
    return lat.drop("_row", "_mx", "_my", "_th", "_hrel", "_mrel", "_bin", "_cd", "_cdir", "_bd",
                    "_bdir")


def _axes(lat: pl.DataFrame) -> pl.DataFrame:
    """Per log the road axis: its origin `_mx, _my` and direction `_th` (rad).

    The axis is the principal direction of positions *within* each stretch an agent drives in
    one lane, so lane offsets and lane changes do not tilt it; it is oriented along the mean
    heading (a log that barely moves takes the mean heading itself).
    """
    stretch = ["log_id", "agent_id", "seg", "lane"]
    dev = lat.select(
        "log_id", "heading",
        _dx=pl.col("x") - _mean(pl.col("x")).over(stretch),
        _dy=pl.col("y") - _mean(pl.col("y")).over(stretch),
    )
    return dev.group_by("log_id").agg(
        _cxx=_mean(pl.col("_dx").pow(2)), _cyy=_mean(pl.col("_dy").pow(2)),
        _cxy=_mean(pl.col("_dx") * pl.col("_dy")), _hd=_direction(pl.col("heading")),
    ).join(lat.group_by("log_id").agg(_mx=_mean(pl.col("x")), _my=_mean(pl.col("y"))),
           on="log_id").with_columns(
        _pca=0.5 * pl.arctan2(2 * pl.col("_cxy"), pl.col("_cxx") - pl.col("_cyy")),
        _spread=pl.col("_cxx") + pl.col("_cyy"),
    ).with_columns(
        _th=pl.when(pl.col("_spread") < 1e-9).then(pl.col("_hd"))
        .when((pl.col("_pca") - pl.col("_hd")).cos() < 0).then(pl.col("_pca") + math.pi)
        .otherwise(pl.col("_pca"))
    ).select("log_id", "_mx", "_my", "_th")


def _project(lat: pl.DataFrame, axes: pl.DataFrame) -> pl.DataFrame:
    """`s`, `d` and the heading relative to the axis (`_hrel`) of every row."""
    return lat.join(axes, on="log_id", how="left", maintain_order="left").with_columns(
        s=(pl.col("x") - pl.col("_mx")) * pl.col("_th").cos()
        + (pl.col("y") - pl.col("_my")) * pl.col("_th").sin(),
        d=-(pl.col("x") - pl.col("_mx")) * pl.col("_th").sin()
        + (pl.col("y") - pl.col("_my")) * pl.col("_th").cos(),
        _hrel=pl.col("heading") - pl.col("_th"),
    )


def derive_lanes(lat: pl.DataFrame, logs: list[str], lane_width: float) -> pl.DataFrame:
    """Lane indices of `logs` from the lateral offset `d` (rows sorted by `seg`, `k`).

    Lane centres are `lane_width` apart, at the phase where the traffic concentrates (the
    circular mean of `d` modulo the lane width), so a vehicle that keeps its lane reads one
    index whichever lane it is in. A vehicle takes a new index only once it is
    `DERIVED_LANE_HYSTERESIS` metres past the boundary, so position noise near a boundary
    does not make crossings. Index 0 is the rightmost lane seen in the log.
    """
    phase = 2 * math.pi / lane_width
    sub = lat.filter(pl.col("log_id").is_in(logs))
    centre = sub.group_by("log_id").agg(
        _c=pl.arctan2(_mean((pl.col("d") * phase).sin()), _mean((pl.col("d") * phase).cos()))
        / phase)
    raw = ((pl.col("d") - pl.col("_c")) / lane_width).round()
    core = (pl.col("d") - pl.col("_c") - raw * lane_width).abs() \
        <= lane_width / 2 - DERIVED_LANE_HYSTERESIS
    derived = (
        sub.select("_row", "log_id", "seg", "d").join(centre, on="log_id", how="left",
                                                      maintain_order="left")
        .with_columns(_raw=raw, _core=core)
        .with_columns(_ln=pl.when("_core").then("_raw").forward_fill().over("seg"))
        .with_columns(_ln=pl.coalesce(pl.col("_ln").backward_fill().over("seg"), "_raw"))
        .with_columns(_ln=(pl.col("_ln") - pl.col("_ln").min().over("log_id")).cast(pl.Int32))
        .select("_row", "_ln")
    )
    return (lat.join(derived, on="_row", how="left", maintain_order="left")
            .with_columns(lane=pl.coalesce("_ln", "lane")).drop("_ln"))


def _fill_lanes(lat: pl.DataFrame, lanes: pl.DataFrame) -> pl.DataFrame:
    """Null lane indices become the index of the nearest estimated lane centre of the log."""
    nulls = lat.filter(pl.col("lane").is_null()).select("_row", "log_id", "d")
    nearest = (
        nulls.join(lanes.select("log_id", pl.col("lane").alias("_near"), "_cd"), on="log_id")
        .sort("_row", (pl.col("d") - pl.col("_cd")).abs(), "_near")
        .group_by("_row", maintain_order=True).first()
        .select("_row", "_near")
    )
    return (lat.join(nearest, on="_row", how="left")
            .with_columns(lane=pl.coalesce("lane", "_near").cast(pl.Int32)).drop("_near"))


def _lateral_speed(span: int, dt: float) -> pl.Expr:
    """Speed across the lane (m/s, + left): the backward displacement over `span` steps (one
    step early in a segment) projected on the lane's left normal. From positions, so a biased
    or noisy heading column does not move it; `speed * sin(heading_rel)` at a segment start."""
    out = pl.col("speed") * pl.col("heading_rel").sin()
    for n in (1, span):
        dx = pl.col("x") - pl.col("x").shift(n).over("seg")
        dy = pl.col("y") - pl.col("y").shift(n).over("seg")
        lat = (-dx * pl.col("lane_dir").sin() + dy * pl.col("lane_dir").cos()) / (n * dt)
        out = pl.when(dx.is_not_null()).then(lat).otherwise(out)
    return out


def environment_features(ego: pl.DataFrame, scene: pl.DataFrame, *, dt: float,
                         neighbour_radius: float, ttc_cap: float, headway_cap: float
                         ) -> pl.DataFrame:
    """Add every `f_*` column (see `feature_names`) to the `ego` rows of a road-framed lattice.

    `ego` are rows of one or more ego agents (sorted by segment and lattice step `k`), `scene`
    every agent's rows of the same logs (from `road_frame`); neighbours are the other agents at
    the same lattice step within `neighbour_radius` metres. Longitudinal quantities are taken
    along the road axis between vehicle reference points (no vehicle lengths are known).
    """
    span = max(1, round(ACCEL_SPAN / dt))
    lon_speed = pl.col("speed") * pl.col("heading_rel").cos()
    ego = ego.with_columns(pl.int_range(pl.len(), dtype=pl.Int64).alias("_eid"))
    back = [pl.col("speed").shift(n).over("seg") for n in (span, 1)]
    lag = [span * dt, dt]
    ego = ego.with_columns(
        f_speed=pl.col("speed"),
        f_accel=pl.when(back[0].is_not_null()).then((pl.col("speed") - back[0]) / lag[0])
        .when(back[1].is_not_null()).then((pl.col("speed") - back[1]) / lag[1])
        .otherwise(0.0),
        f_lane_offset=pl.col("lane_offset"),
        f_heading_rel=pl.col("heading_rel"),
        f_lateral_speed=_lateral_speed(span, dt),
        f_left_lane=pl.col("left_lane"),
        f_right_lane=pl.col("right_lane"),
        _v=lon_speed,
    )
    ego = _history(ego, dt)
    near, lane_speed = _neighbours(ego, scene, lon_speed, neighbour_radius)
    own, left, right = (lane_speed[r] for r in (0, 1, -1))
    ego = ego.with_columns(_own=pl.Series(own), _left=pl.Series(left),
                           _right=pl.Series(right)).with_columns(
        [pl.col(c).fill_nan(None) for c in ("_own", "_left", "_right")]).with_columns(
        f_lane_speed_rel=pl.coalesce(pl.col("_own") - pl.col("_v"), pl.lit(0.0)),
        f_left_lane_gain=pl.coalesce(pl.col("_left") - pl.col("_own"), pl.lit(0.0)),
        f_right_lane_gain=pl.coalesce(pl.col("_right") - pl.col("_own"), pl.lit(0.0)),
    ).drop("_own", "_left", "_right")
    for slot, _, ahead in SLOTS:
        gap, nv = near[slot]
        ego = ego.with_columns(_gap=pl.Series(gap), _nv=pl.Series(nv)).with_columns(
            _gap=pl.col("_gap").fill_nan(None), _nv=pl.col("_nv").fill_nan(None))
        follower = pl.col("_v") if ahead else pl.col("_nv")
        closing = pl.col("_v") - pl.col("_nv") if ahead else pl.col("_nv") - pl.col("_v")
        have = pl.col("_gap").is_not_null()
        ego = ego.with_columns(
            pl.when(have).then(1.0).otherwise(0.0).alias(f"f_{slot}_present"),
            pl.when(have).then(pl.col("_gap")).otherwise(float(neighbour_radius))
            .alias(f"f_{slot}_gap"),
            pl.when(have).then(pl.col("_nv") - pl.col("_v")).otherwise(0.0)
            .alias(f"f_{slot}_rel_speed"),
            pl.when(have).then(
                pl.min_horizontal(pl.col("_gap") / pl.max_horizontal(follower, MIN_SPEED),
                                  headway_cap)).otherwise(float(headway_cap))
            .alias(f"f_{slot}_headway"),
            pl.when(have & (closing > 1e-9)).then(
                pl.min_horizontal(pl.col("_gap") / closing, ttc_cap))
            .otherwise(float(ttc_cap)).alias(f"f_{slot}_ttc"),
        ).drop("_gap", "_nv")
    names = feature_names()
    ego = ego.sort("_eid").drop("_eid", "_v").with_columns(
        [pl.col(n).cast(pl.Float64).fill_nan(0.0).fill_null(0.0) for n in names])
    return ego



def _history(ego: pl.DataFrame, dt: float) -> pl.DataFrame:
    """The recent past and the speeds of the lanes (`HISTORY_FEATURES`), all causal.

    `f_lateral_shift_1s`: change of the lateral road position `d` over the last
    `HISTORY_SPAN` (m, + left; since the segment start when it is younger; `d` does not jump
    when the lane index does); `f_offset_toward_edge`: |lane offset| (m) — how far the
    vehicle has drifted off its lane centre; `f_speed_change_1s` (m/s); `f_speed_deficit`:
    the running maximum of the ego's speed over the last `DESIRED_SPAN` minus its speed (m/s);
    (the lane speeds `f_lane_speed_rel`, `f_left_lane_gain`, `f_right_lane_gain` come from
    `_neighbours`' groups);
    `f_lateral_velocity_fit`: the least-squares slope of `d` over the last `HISTORY_SPAN`
    (m/s, + left; `f_lateral_speed` until the segment has that many steps) — position noise
    moves it far less than a two-point difference. `TOWARD_FEATURES`: that slope, the 1 s
    shift and the lane offset as components toward an adjacent lane that exists (`_toward`),
    and the velocity and acceleration at the last step of a quadratic least-squares fit of
    `d` over the last `QUAD_SPAN` (the start of a lane change, which accelerates sideways,
    shows there half a second before the straight-line slope sees it).
    """
    n = max(1, round(HISTORY_SPAN / dt))
    w = max(1, round(DESIRED_SPAN / dt))
    # numpy on the rows in (seg, k) order, consecutive steps within a segment: one pass each
    # instead of a window expression per segment
    seg = ego["seg"].to_numpy()
    rows = np.arange(len(seg))
    start = np.maximum.accumulate(np.where(np.r_[True, seg[1:] != seg[:-1]], rows, 0)) \
        if len(seg) else rows
    age = rows - start
    back = np.maximum(rows - n, start)
    d = ego["d"].to_numpy().astype(float)
    v = ego["speed"].to_numpy().astype(float)
    m = n + 1
    c = (m - 1) / 2.0
    num = np.zeros(len(seg))
    for lag in range(m):
        num += (c - lag) * d[np.maximum(rows - lag, 0)]
    slope = num / (m * (m * m - 1) / 12.0) / dt
    full = age >= m - 1
    # least squares d(tau) = a + b tau + c tau^2 over the last QUAD_SPAN (tau <= 0; the
    # earliest position repeated while the segment is younger): b and 2c at tau = 0
    q = max(3, round(QUAD_SPAN / dt) + 1)
    tau = -np.arange(q) * dt
    pinv = np.linalg.pinv(np.stack([np.ones(q), tau, tau * tau], axis=1))
    vel, acc = np.zeros(len(seg)), np.zeros(len(seg))
    for lag in range(q):
        past = d[np.maximum(rows - lag, start)]
        vel += pinv[1, lag] * past
        acc += 2.0 * pinv[2, lag] * past
    # running maximum over the last w steps: the plain rolling maximum where the window lies
    # inside the segment, the maximum since the segment start where it does not
    roll = pl.Series(v).rolling_max(w, min_samples=1).to_numpy() if len(v) else v
    lift = np.abs(v).max() * 2 + 1.0 if len(v) else 0.0     # each segment above the last
    offset = np.cumsum(np.r_[False, seg[1:] != seg[:-1]]) * lift
    since = np.maximum.accumulate(v + offset) - offset if len(v) else v
    vmax = np.where(age >= w - 1, roll, since)
    return ego.with_columns(
        f_lateral_shift_1s=pl.Series(d - d[back]),
        f_offset_toward_edge=pl.col("lane_offset").abs(),
        f_speed_change_1s=pl.Series(v - v[back]),
        f_speed_deficit=pl.Series(vmax - v),
        _fit=pl.Series(slope), _full=pl.Series(full), _qv=pl.Series(vel),
        _qa=pl.Series(acc),
    ).with_columns(
        f_lateral_velocity_fit=pl.when("_full").then("_fit").otherwise("f_lateral_speed"),
    ).drop("_fit", "_full").with_columns(
        f_lateral_velocity_toward_lane=_toward("f_lateral_velocity_fit"),
        f_lateral_shift_toward_lane=_toward("f_lateral_shift_1s"),
        f_offset_toward_lane=_toward("f_lane_offset"),
        f_lateral_velocity_now=_toward("_qv"),
        f_lateral_accel_now=_toward("_qa", side="_qv"),
    ).drop("_qv", "_qa")


def _toward(column: str, side: str | None = None) -> pl.Expr:
    """A lateral quantity (+ left) as a component toward an adjacent lane that exists: its
    size when both do, signed toward the only one (negative: away from it), and minus its
    size when there is none. Wander toward the road edge then never looks like the start of a
    lane change, which the signed value alone cannot tell a shallow classifier. With `side`
    (another lateral column), where both lanes exist the sign is that column's direction
    instead of the size: an acceleration along the current lateral motion reads positive."""
    v = pl.col(column)
    left, right = pl.col("f_left_lane") > 0.5, pl.col("f_right_lane") > 0.5
    both = v.abs() if side is None else v * pl.col(side).sign()
    return (pl.when(left & right).then(both).when(left).then(v).when(right).then(-v)
            .otherwise(-v.abs()))


def _neighbours(ego: pl.DataFrame, scene: pl.DataFrame, lon_speed: pl.Expr, radius: float
                ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per slot, the gap along the road axis to the nearest neighbour and its longitudinal
    speed (NaN where there is none), for every `ego` row; and per lane beside (0 own, +1 left,
    -1 right) the mean longitudinal speed of every agent in that lane at that step (NaN where
    the lane is empty).

    Sorted search instead of a join: the scene is sorted by (log, step, lane, s), and each ego
    row looks up its place in its own lane and the lanes beside it with one `searchsorted`
    each, so memory and time grow with the rows, not with the square of the vehicles per step.
    The nearest agent along the axis in the slot's lane counts when it lies within `radius`
    (Euclidean); ties in `s` go to the smallest agent id.
    """
    if ego.height == 0:
        return ({slot: (np.zeros(0), np.zeros(0)) for slot, _, _ in SLOTS},
                {rel: np.zeros(0) for rel in (0, 1, -1)})
    cols = ["log_id", "k", "lane", "s", "x", "y", "agent_id"]
    logs = sorted(scene["log_id"].unique().to_list())
    code = {lg: i for i, lg in enumerate(logs)}
    sc = scene.select(*cols, _v=lon_speed).sort("log_id", "k", "lane", "s", "agent_id")
    lane_lo = int(sc["lane"].min()) - 1
    lane_n = int(sc["lane"].max()) - lane_lo + 2
    k_lo = int(sc["k"].min())
    k_n = int(sc["k"].max()) - k_lo + 1

    def group(df: pl.DataFrame, rel: int) -> np.ndarray:
        lg = df["log_id"].replace_strict(code, return_dtype=pl.Int64).to_numpy()
        return ((lg * k_n + (df["k"].to_numpy() - k_lo)) * lane_n
                + (df["lane"].to_numpy().astype(np.int64) + rel - lane_lo))

    g_sc = group(sc, 0)
    uniq, rank = np.unique(g_sc, return_inverse=True)
    s_sc = sc["s"].to_numpy()
    s_lo = float(s_sc.min()) if len(s_sc) else 0.0
    span = 2.0 * (float(s_sc.max()) - s_lo) + 1.0 if len(s_sc) else 1.0
    key = rank * span + (s_sc - s_lo)
    x_sc, y_sc, v_sc = sc["x"].to_numpy(), sc["y"].to_numpy(), sc["_v"].to_numpy()
    s_e, x_e, y_e = ego["s"].to_numpy(), ego["x"].to_numpy(), ego["y"].to_numpy()
    n = ego.height
    # mean longitudinal speed of each (log, step, lane) group: the lane speeds
    lane_mean = np.bincount(rank, weights=v_sc, minlength=len(uniq)) \
        / np.maximum(np.bincount(rank, minlength=len(uniq)), 1)
    lookups, lane_speed = {}, {}
    for rel in (0, 1, -1):
        g = group(ego, rel)
        pos = np.clip(np.searchsorted(uniq, g), 0, max(len(uniq) - 1, 0))
        ok = (uniq[pos] == g) if len(uniq) else np.zeros(n, dtype=bool)
        lookups[rel] = (pos, ok)
        lane_speed[rel] = np.where(ok, lane_mean[pos] if len(uniq) else 0.0, np.nan)
    out = {}
    for slot, rel, ahead in SLOTS:
        pos, ok = lookups[rel]
        ok = ok.copy()
        q = pos * span + (s_e - s_lo)
        if ahead:
            # a car level with the ego is a lead in an adjacent lane, never in its own
            i = np.searchsorted(key, q, side="right" if rel == 0 else "left")
        else:
            i = np.searchsorted(key, q, side="left") - 1
            ok &= i >= 0
            i = np.maximum(i, 0)
            i = np.searchsorted(key, key[i], side="left")  # first of equal s: smallest id
        ok &= i < len(key)
        i = np.minimum(i, len(key) - 1)
        ok &= rank[i] == pos
        ok &= (x_sc[i] - x_e) ** 2 + (y_sc[i] - y_e) ** 2 <= radius ** 2
        gap = np.where(ok, np.abs(s_sc[i] - s_e), np.nan)
        out[slot] = (gap, np.where(ok, v_sc[i], np.nan))
    return out, lane_speed
