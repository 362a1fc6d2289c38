"""From a reader's `Raw` table to the frames contract: units, conventions, order, validation.

Everything that can point at a bad line (non-finite numbers, unknown blinker values, time
running backwards, non-integer lanes) is checked in the source's own row order, before the
sort, so the error names the line or byte offset a user can open. What needs the agent's
motion (derived heading and speed, blinkers derived from lane changes) runs after it.
"""

from __future__ import annotations

import math
import re

import polars as pl

from pipelines import __version__, contracts
from pipelines.errors import InputError
from pipelines.ingest._source import Raw
from pipelines.ingest.mapping import (
    ANGLE_UNITS,
    LENGTH_UNITS,
    SPEED_UNITS,
    TIME_UNITS,
    Mapping,
)

_FLOATS = ("t", "x", "y", "heading", "speed", "vx", "vy", "qx", "qy", "qz", "qw", "lane")
_REQUIRED = ("agent_id", "t", "x", "y")
_SAFE_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-=+]*$")
MARKER_KEY = "ers_stage"
MARKER = "ingest"


def normalise(raw: Raw, mapping: Mapping, *, backwards_tolerance: float
              ) -> tuple[pl.DataFrame, dict]:
    """The frames table of one log and its counts (rows, agents, dropped, sorted ...)."""
    label = raw.label
    df = raw.frame
    _check_values(raw, df)
    if raw.signal is not None:
        df = _join_signal(raw, mapping, df)
    elif "blinker" in df.columns:
        df = df.with_columns(_decode_blinker(raw, df, mapping))
    if "lane" in df.columns:
        df = df.with_columns(_renumber_lanes(raw, df, mapping))

    t = pl.col("t")
    if df.schema["t"].is_integer():
        scale = 1e-9 if raw.t_unit in ("ns", "ros") else TIME_UNITS[raw.t_unit]
        df = df.with_columns(((t - t.min()).cast(pl.Float64) * scale).alias("t"))
    else:
        scale = 1.0 / mapping.rate_hz if raw.t_unit == "frame" else TIME_UNITS[raw.t_unit]
        df = df.with_columns(((t - t.min()) * scale).alias("t"))

    late = t < t.cum_max().over("agent_id")
    too_late = t < t.cum_max().over("agent_id") - backwards_tolerance
    flags = df.select(late.sum().alias("late"), too_late.arg_true().first().alias("bad"))
    out_of_order = int(flags["late"][0])
    if flags["bad"][0] is not None:
        i = int(flags["bad"][0])
        agent = df["agent_id"][i]
        raise InputError(f"time goes backwards for agent {agent!r} by more than the "
                         f"{backwards_tolerance:g} s tolerance (t = {df['t'][i]:.6g} s after a "
                         f"later timestamp)", file=label, **raw.where(i), column="t")

    keep = [c for c in df.columns if not c.startswith("_")]
    df = df.select(keep)
    if out_of_order:
        df = df.sort(["agent_id", "t"], maintain_order=True)
    else:
        df = df.sort("agent_id", maintain_order=True)
    same = (pl.col("agent_id") == pl.col("agent_id").shift(1)) & (t == t.shift(1))
    dup = df.select(same.fill_null(False).alias("dup"))["dup"]
    duplicates = int(dup.sum())
    if duplicates:
        df = df.filter(~dup)

    df = _convert_units(df, mapping)
    df = df.with_columns(_heading(df, mapping)).with_columns(_speed(df))
    derived = False
    if mapping.blinker.derive:
        if "lane" not in df.columns:
            raise InputError("[blinker] derive = true needs a lane column to find lane "
                             "changes; the mapping maps none", file=label)
        df = df.with_columns(_derive_blinker(mapping.blinker.lead_time))
        derived = True
    df = df.with_columns(_is_ego(raw, df, mapping))

    log_id = raw.log_id
    if not log_id or not _SAFE_ID.match(log_id):
        raise InputError(f"log id {log_id!r} is not usable as a file name (letters, digits, "
                         f"_ . - = +)", file=label)
    df = df.with_columns(
        pl.lit(log_id, pl.String).alias("log_id"),
        pl.lit(raw.driver_id, pl.String).alias("driver_id"),
        *(pl.lit(None, pl.String).alias("blinker") for _ in [0] if "blinker" not in df.columns),
        *(pl.lit(None, pl.Int32).alias("lane") for _ in [0] if "lane" not in df.columns),
    ).select(list(contracts.FRAMES.columns))
    stats = {
        "log_id": log_id,
        "source": label,
        "mapping": mapping.name,
        "rows": df.height,
        "agents": df["agent_id"].n_unique(),
        "duration_s": float(df["t"].max()) if df.height else 0.0,
        "dropped_duplicates": duplicates,
        "sorted_out_of_order": out_of_order,
        "blinker_derived": derived,
    }
    return df, stats


def metadata(stats: dict) -> dict[str, str]:
    """Parquet key-value metadata: provenance, the derived-blinker flag, and our marker."""
    return {
        MARKER_KEY: MARKER,
        "source": stats["source"],
        "mapping": stats["mapping"],
        "blinker_derived": "true" if stats["blinker_derived"] else "false",
        "ers_version": __version__,
    }


def write_frames(df: pl.DataFrame, path, stats: dict):
    """Write one log's frames atomically, validated against the contract."""
    return contracts.write_table(df, path, contracts.FRAMES, metadata=metadata(stats))


# ---------------------------------------------------------------------------------------------
# checks in source order


def _check_values(raw: Raw, df: pl.DataFrame) -> None:
    checks = []
    for name in df.columns:
        if name in _REQUIRED:
            checks.append(pl.col(name).is_null().alias(f"null:{name}"))
        if name in _FLOATS and df.schema[name].is_float():
            checks.append((pl.col(name).is_nan() | pl.col(name).is_infinite())
                          .fill_null(False).alias(f"nonfinite:{name}"))
    if not checks:
        return
    found = df.select(c.arg_true().first() for c in checks)
    for key in found.columns:
        i = found[key][0]
        if i is None:
            continue
        kind, name = key.split(":")
        if kind == "null":
            raise InputError("missing value", file=raw.label, **raw.where(i), column=name)
        raise InputError(f"value {df[name][int(i)]} is not a finite number", file=raw.label,
                         **raw.where(i), column=name)


def _decode_blinker(raw: Raw, table: pl.DataFrame, mapping: Mapping,
                    ) -> pl.Expr:
    """`blinker` as none/left/right/null, refusing values the encoding does not know."""
    spec = mapping.blinker
    text = pl.col("blinker").cast(pl.String).str.strip_chars().str.to_lowercase()
    text = pl.when(text == "").then(None).otherwise(text)
    if spec.encoding in ("integer", "autoware", "bitmask"):
        num = text.cast(pl.Float64, strict=False)
        is_int = num.is_not_null() & (num == num.floor())
        as_int = pl.when(is_int).then(num.cast(pl.Int64)).otherwise(None)
    if spec.encoding == "bitmask":
        left = as_int.floordiv(2 ** spec.left_bit) % 2 == 1
        right = as_int.floordiv(2 ** spec.right_bit) % 2 == 1
        decoded = (pl.when(as_int.is_null()).then(None)
                   .when(left & ~right).then(pl.lit("left"))
                   .when(right & ~left).then(pl.lit("right"))
                   .otherwise(pl.lit("none")))
        known = text.is_null() | as_int.is_not_null()
    else:
        key = as_int.cast(pl.String) if spec.encoding in ("integer", "autoware") else text
        lookup = {v: state for state, values in spec.values.items() for v in values}
        decoded = key.replace_strict(lookup, default=None, return_dtype=pl.String)
        known = text.is_null() | key.is_in(list(lookup))
    bad = table.select((~known).fill_null(True).arg_true().first())[0, 0]
    if bad is not None and spec.unknown == "error":
        value = table["blinker"][int(bad)]
        expected = ("integers" if spec.encoding == "bitmask" else
                    ", ".join(repr(v) for v in sorted({v for vs in spec.values.values()
                                                       for v in vs})))
        raise InputError(f"unknown blinker value {value!r} for encoding '{spec.encoding}'; "
                         f"expected {expected}", file=raw.label, **raw.where(bad, table),
                         column="blinker")
    return decoded.alias("blinker")


def _join_signal(raw: Raw, mapping: Mapping, df: pl.DataFrame) -> pl.DataFrame:
    """Give every ego-topic row the latest turn signal at or before its timestamp."""
    sig = raw.signal
    sig = sig.with_columns(_decode_blinker(raw, sig, mapping)).select("t", "blinker")
    sig = sig.sort("t", maintain_order=True)
    ego_mask = pl.col("_ego_topic")
    ego = df.filter(ego_mask).with_row_index("_order").sort("t", maintain_order=True)
    if "blinker" in ego.columns:
        ego = ego.drop("blinker")
    ego = ego.join_asof(sig, on="t", strategy="backward").sort("_order").drop("_order")
    rest = df.filter(~ego_mask)
    if "blinker" in rest.columns:
        rest = rest.with_columns(pl.lit(None, pl.String).alias("blinker"))
    return pl.concat([ego, rest], how="diagonal_relaxed")


def _renumber_lanes(raw: Raw, df: pl.DataFrame, mapping: Mapping) -> pl.Expr:
    lane = pl.col("lane")
    bad = df.select((lane != lane.round()).fill_null(False).arg_true().first())[0, 0]
    if bad is not None:
        raise InputError(f"lane {df['lane'][int(bad)]} is not an integer", file=raw.label,
                         **raw.where(bad), column="lane")
    spec = mapping.lane
    index = lane - spec.first
    if spec.numbering == "left_to_right":
        count = spec.count or (df["lane"].max() - spec.first + 1
                               if df["lane"].drop_nulls().len() else 0)
        index = (count - 1) - index
    low = df.select(index.lt(0).fill_null(False).arg_true().first())[0, 0]
    if low is not None:
        raise InputError(f"lane {df['lane'][int(low)]} is outside the mapping's numbering "
                         f"(first = {spec.first}, count = {spec.count or 'auto'})",
                         file=raw.label, **raw.where(low), column="lane")
    return index.cast(pl.Int32).alias("lane")


# ---------------------------------------------------------------------------------------------
# units, conventions, motion


def _convert_units(df: pl.DataFrame, mapping: Mapping) -> pl.DataFrame:
    length = LENGTH_UNITS[mapping.length_unit]
    speed = SPEED_UNITS[mapping.speed_unit]
    exprs = []
    for name, factor, sign in (("x", length, 1.0), ("y", length, mapping.y_sign),
                               ("speed", speed, 1.0), ("vx", speed, 1.0),
                               ("vy", speed, mapping.y_sign)):
        if name in df.columns and (factor != 1.0 or sign != 1.0):
            exprs.append((pl.col(name) * (factor * sign)).alias(name))
    return df.with_columns(exprs) if exprs else df


def _wrap(angle: pl.Expr) -> pl.Expr:
    """Angle into (-pi, pi]."""
    return math.pi - (math.pi - angle) % (2 * math.pi)


def _heading(df: pl.DataFrame, mapping: Mapping) -> pl.Expr:
    cols = set(df.columns)
    if {"qx", "qy", "qz", "qw"} <= cols:
        x, y, z, w = (pl.col(c) for c in ("qx", "qy", "qz", "qw"))
        h = pl.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) * mapping.y_sign
    elif "heading" in cols:
        h = pl.col("heading") * ANGLE_UNITS[mapping.angle_unit]
        if mapping.heading_convention == "cw_from_north":
            h = math.pi / 2 - h
        h = h * mapping.y_sign
    else:
        h = None
    if {"vx", "vy"} <= cols:
        moving = pl.col("vx").pow(2) + pl.col("vy").pow(2) > 1e-6
        from_velocity = pl.when(moving).then(pl.arctan2(pl.col("vy"), pl.col("vx")))
        # velocity may be in the body frame (ROS Odometry): only use it when no heading exists
        if h is None:
            h = from_velocity
    motion = _motion_heading()
    h = motion if h is None else pl.coalesce(h, motion)
    return _wrap(h.fill_null(0.0)).alias("heading")


def _motion_heading() -> pl.Expr:
    """Direction of travel from consecutive positions of one agent (stationary: carried)."""
    dx = pl.col("x").shift(-1) - pl.col("x")
    dy = pl.col("y").shift(-1) - pl.col("y")
    dx = pl.coalesce(dx, pl.col("x") - pl.col("x").shift(1))
    dy = pl.coalesce(dy, pl.col("y") - pl.col("y").shift(1))
    raw = pl.when(dx * dx + dy * dy > 1e-12).then(pl.arctan2(dy, dx))
    return raw.forward_fill().backward_fill().over("agent_id")


def _speed(df: pl.DataFrame) -> pl.Expr:
    cols = set(df.columns)
    s = pl.col("speed") if "speed" in cols else None
    if {"vx", "vy"} <= cols:
        v = (pl.col("vx").pow(2) + pl.col("vy").pow(2)).sqrt()
        s = v if s is None else pl.coalesce(s, v)
    dist = ((pl.col("x").shift(-1) - pl.col("x")).pow(2)
            + (pl.col("y").shift(-1) - pl.col("y")).pow(2)).sqrt()
    dt = pl.col("t").shift(-1) - pl.col("t")
    motion = pl.when(dt > 0).then(dist / dt).forward_fill().backward_fill().over("agent_id")
    s = motion if s is None else pl.coalesce(s, motion)
    return s.fill_null(0.0).alias("speed")


def _derive_blinker(lead_time: float) -> pl.Expr:
    """left/right during `lead_time` seconds before each lane change, else none.

    A change is the first row of an agent in a new lane; lanes count up to the left, so an
    increase is a change to the left.
    """
    lane = pl.col("lane")
    prev = lane.shift(1).over("agent_id")
    change = lane.is_not_null() & prev.is_not_null() & (lane != prev)
    side = pl.when(change).then(pl.when(lane > prev).then(pl.lit("left"))
                                .otherwise(pl.lit("right")))
    next_t = pl.when(change).then(pl.col("t")).backward_fill().over("agent_id")
    next_side = side.backward_fill().over("agent_id")
    ahead = next_t - pl.col("t")
    return (pl.when((ahead > 0) & (ahead <= lead_time)).then(next_side)
            .otherwise(pl.lit("none")).alias("blinker"))


def _is_ego(raw: Raw, df: pl.DataFrame, mapping: Mapping) -> pl.Expr:
    select = mapping.ego.select
    if select == "all":
        return pl.lit(True).alias("is_ego")
    if select == "id":
        ids = list(mapping.ego.ids)
        if not df["agent_id"].is_in(ids).any():
            agents = df["agent_id"].unique().sort().head(10).to_list()
            raise InputError(f"no agent with ego id {', '.join(ids)}; agents include: "
                             f"{', '.join(agents)}", file=raw.label)
        return pl.col("agent_id").is_in(ids).alias("is_ego")
    return pl.col("is_ego").fill_null(False)
