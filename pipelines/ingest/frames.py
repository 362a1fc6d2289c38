"""From a reader's `Raw` table to the frames contract: units, conventions, order, validation.

Everything that can point at a bad line (non-finite numbers, unknown blinker values, time
running backwards, non-integer lanes) is checked in the source's own row order, before the
sort, so the error names the line or byte offset a user can open. What needs the agent's
motion (derived heading and speed, blinkers derived from lane changes) runs after it.
"""

from __future__ import annotations

import math
import re

import numpy as np
import polars as pl

from pipelines import __version__, contracts
from pipelines.errors import InputError
from pipelines.ingest._motion import MotionCheck
from pipelines.ingest._show import show
from pipelines.ingest._source import Raw
from pipelines.ingest.mapping import (
    ANGLE_UNITS,
    LENGTH_UNITS,
    SPEED_UNITS,
    TIME_UNITS,
    MAX_LANES,
    Mapping,
)

_FLOATS = ("t", "x", "y", "heading", "speed", "vx", "vy", "qx", "qy", "qz", "qw", "lane")
_REQUIRED = ("agent_id", "t", "x", "y")
_SAFE_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-=+]*$")
MAX_ID = 256  # characters of an agent or driver id; more is damage, never a name
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")
MAX_POSITION_M = 1e7  # |x|, |y| at or beyond this (10,000 km) is no position on Earth's roads
MAX_SPEED = 150.0  # m/s (540 km/h): no road vehicle
MARKER_KEY = "ers_stage"
MARKER = "ingest"


class Facts:
    """What the whole log says before any row is transformed: the first error of each kind
    (by position in the source), the time origin, the highest lane, the agents and their row
    counts. One pass over the log (whole, or chunk by chunk) fills it; the chunked path then
    transforms agent buckets with exactly the parameters the whole-log path would use."""

    def __init__(self):
        self.first: dict[str, tuple[int, InputError]] = {}
        self.t_min = None
        self.lane_max = None
        self.agents: dict[str, int] = {}
        self.columns: list[str] = []

    def note(self, key: str, order: int, exc: InputError) -> None:
        """Keep `exc` if it is the earliest error of its kind seen so far."""
        if key not in self.first or order < self.first[key][0]:
            self.first[key] = (order, exc)

    def raise_first(self, keys: list[str]) -> None:
        """Raise the error the whole-log path raises first: kinds in `keys` order, then the
        check of values in the table's column order, then blinkers, then lanes."""
        checks = [f"{kind}:{c}" for c in self.columns
                  for kind in ("null", "nonfinite", "absurd", "control")]
        for key in [*keys, *checks, "blinker", "lane_int", "lane_low"]:
            if key in self.first:
                raise self.first[key][1]


def scan(raw: Raw, mapping: Mapping, facts: Facts) -> None:
    """Add one table (a whole log, or one chunk of it in source order) to `facts`."""
    df = raw.frame
    if raw.signal is not None:
        sig = raw.signal
        _check_blinker(raw, sig, mapping, facts, _orders(sig))
    if df is None:
        return
    order = _orders(df)
    for c in df.columns:
        if c not in facts.columns:
            facts.columns.append(c)
    _check_values(raw, df, mapping, facts, order)
    if raw.signal is None and "blinker" in df.columns:
        _check_blinker(raw, df, mapping, facts, order)
    if "lane" in df.columns:
        _check_lanes(raw, df, mapping, facts, order)
        top = df.get_column("lane").max()
        if top is not None and (facts.lane_max is None or top > facts.lane_max):
            facts.lane_max = top
    low = df.get_column("t").min() if df.height else None
    if low is not None and (facts.t_min is None or low < facts.t_min):
        facts.t_min = low
    counts = df.get_column("agent_id").value_counts()
    for agent, n in counts.iter_rows():
        facts.agents[agent] = facts.agents.get(agent, 0) + n
    if df.schema["agent_id"] == pl.String:
        _check_ids(raw, df, facts, order, "agent_id", counts.get_column("agent_id"))
    if "driver_id" in df.columns:
        _check_ids(raw, df, facts, order, "driver_id", df.get_column("driver_id").unique())


def _orders(df: pl.DataFrame):
    """Row index -> position in the whole log (`_ord` when the table is a chunk)."""
    if "_ord" not in df.columns:
        return int
    ords = df.get_column("_ord")
    return lambda i: int(ords[int(i)])


def normalise(raw: Raw, mapping: Mapping, *, backwards_tolerance: float,
              accept_motion: bool = False) -> tuple[pl.DataFrame, dict]:
    """The frames table of one log and its counts (rows, agents, dropped, sorted ...).

    Unless `accept_motion` (or the mapping's), the mapped heading and speed must agree with
    the motion of the positions (`_motion`)."""
    facts = Facts()
    scan(raw, mapping, facts)
    facts.raise_first([])
    df = prepare(raw.frame, raw.signal, raw, mapping, facts)
    behind, bad = time_order(df, backwards_tolerance)
    if behind and bad is not None:
        raise backwards_error(bad, raw.label, backwards_tolerance, raw.where(bad[3]))
    check_log(raw, mapping, facts, df.columns)
    check = motion_check(df.columns, mapping, accept_motion)
    box = [df]  # finish takes the only reference, so the unsorted table can go once sorted
    del df
    df, duplicates = finish(box.pop(), behind, raw, mapping)
    if check is not None:
        check.add(df)
        exc = check.verdict(raw.label, mapping)
        if exc is not None:
            raise exc
    stats = stats_of(raw, mapping, [part_stats(df, duplicates, behind)], facts)
    return df, stats


def motion_check(columns, mapping: Mapping, accept: bool) -> MotionCheck | None:
    """The check of the mapped heading and speed against the motion, or None when it is
    accepted as is (`accept` or the mapping's `accept_motion`)."""
    if accept or mapping.accept_motion:
        return None
    cols = set(columns)
    return MotionCheck(_given_heading(cols, mapping) is not None,
                       _given_speed(cols) is not None)


def prepare(df: pl.DataFrame, signal: pl.DataFrame | None, raw: Raw, mapping: Mapping,
            facts: Facts) -> pl.DataFrame:
    """Blinkers decoded (or joined from the signal topic), lanes renumbered, time in seconds
    from the log's first timestamp; rows stay in their given order."""
    if signal is not None:
        df = _join_signal(raw, mapping, df, signal)
    elif "blinker" in df.columns:
        df = df.with_columns(_decode_blinker(df, mapping))
    if "lane" in df.columns:
        df = df.with_columns(_renumber_lanes(mapping, facts.lane_max))
    t = pl.col("t")
    if df.schema["t"].is_integer():
        scale = 1e-9 if raw.t_unit in ("ns", "ros") else TIME_UNITS[raw.t_unit]
        return df.with_columns(((t - facts.t_min).cast(pl.Float64) * scale).alias("t"))
    scale = 1.0 / mapping.rate_hz if raw.t_unit == "frame" else TIME_UNITS[raw.t_unit]
    return df.with_columns(((t - facts.t_min) * scale).alias("t"))


def time_order(df: pl.DataFrame, tolerance: float, latest: float | None = None
               ) -> tuple[int, tuple | None]:
    """(rows behind their agent's latest time, the first row behind by more than `tolerance`
    as (order, agent, t, row index)); an agent's rows are taken in their given order. For a
    piece of one agent, `latest` is its latest time in the pieces before."""
    if _in_time_order(df) and (latest is None or df.get_column("t").min() >= latest):
        return 0, None
    t = pl.col("t")
    run = (t.cum_max().over("agent_id") if latest is None
           else pl.max_horizontal(t.cum_max(), pl.lit(latest, pl.Float64)))
    lag = df.select((run - t).alias("behind"))["behind"]
    behind = int((lag > 0).sum())
    if not behind:
        return 0, None
    over = lag > tolerance
    if not over.any():
        return behind, None
    rows = over.arg_true()
    if "_ord" in df.columns:
        i = int(rows[int(df.get_column("_ord").gather(rows).arg_min())])
        order = int(df.get_column("_ord")[i])
    else:
        i = order = int(rows[0])
    return behind, (order, df["agent_id"][i], df["t"][i], i)


def _in_time_order(df: pl.DataFrame) -> bool:
    """Whether no row is behind its agent's latest time, found without grouping when the
    log is in time order (simulators, most loggers) or each agent's rows are one run (logs
    grouped by agent, and the chunked path's buckets): then time must only not fall within a
    run."""
    if df.get_column("t").is_sorted():
        return True
    runs = df.select(pl.col("agent_id").rle_id()).to_series()
    if runs[-1] + 1 != df.get_column("agent_id").n_unique():
        return False  # an agent comes back after another: the grouped check decides
    steps = df.select((pl.col("t").diff() >= 0) | (runs.diff() != 0)).to_series()
    return bool(steps.fill_null(True).all())


def backwards_error(bad: tuple, label: str, tolerance: float, where: dict) -> InputError:
    """The error for `time_order`'s first row behind by too much, located by `where`."""
    _, agent, t, _ = bad
    return InputError(f"time goes backwards for agent {show(agent)} by more than the "
                      f"{tolerance:g} s tolerance (t = {t:.6g} s after a later timestamp)",
                      file=label, **where, column="t")


def check_log(raw: Raw, mapping: Mapping, facts: Facts, columns) -> None:
    """What needs the whole log: a lane column for derived blinkers, the ego id, the log id."""
    if mapping.blinker.derive and "lane" not in columns:
        raise InputError("[blinker] derive = true needs a lane column to find lane "
                         "changes; the mapping maps none", file=raw.label)
    if mapping.ego.select == "id":
        ids = list(mapping.ego.ids)
        if not any(a in facts.agents for a in ids):
            agents = sorted(facts.agents)[:10]
            raise InputError(f"no agent with ego id {', '.join(ids)}; agents include: "
                             f"{', '.join(agents)}", file=raw.label)
    log_id = raw.log_id
    if not log_id or not _SAFE_ID.match(log_id) or len(log_id) > MAX_ID:
        row = raw.row_base if mapping.log_id.kind == "column" else None  # the first row's
        raise InputError(f"log id {show(log_id)} is not usable as a file name (letters, digits, "
                         f"_ . - = +)", file=raw.label, row=row)


def finish(df: pl.DataFrame, behind: int, raw: Raw, mapping: Mapping
           ) -> tuple[pl.DataFrame, int]:
    """Sorted by (agent, t), duplicates dropped, SI units, heading, speed, blinkers, ego flag:
    the frames contract. Works on whole agents, so buckets of agents give the same rows."""
    df, duplicates = _sort(df.select([c for c in df.columns if not c.startswith("_")]), behind)

    df = _convert_units(df, mapping)
    df = df.with_columns(_heading(df, mapping)).with_columns(_speed(df))
    if mapping.blinker.derive:
        df = df.with_columns(_derive_blinker(mapping.blinker.lead_time))
    df = df.with_columns(_is_ego(mapping))
    df = df.with_columns(
        pl.lit(raw.log_id, pl.String).alias("log_id"),
        _driver(df, raw, mapping),
        *(pl.lit(None, pl.String).alias("blinker") for _ in [0] if "blinker" not in df.columns),
        *(pl.lit(None, pl.Int32).alias("lane") for _ in [0] if "lane" not in df.columns),
    ).select(list(contracts.FRAMES.columns))
    return df, duplicates


def part_stats(df: pl.DataFrame, duplicates: int, behind: int) -> dict:
    return {"rows": df.height, "agents": df["agent_id"].n_unique(),
            "duration_s": float(df["t"].max()) if df.height else 0.0,
            "dropped_duplicates": duplicates, "sorted_out_of_order": behind}


def stats_of(raw: Raw, mapping: Mapping, parts: list[dict], facts: Facts | None = None
             ) -> dict:
    """One log's counts from those of its parts (disjoint sets of agents), and its time
    origin when `facts` (the whole log's) are given."""
    return {
        "log_id": raw.log_id,
        "source": raw.label,
        "mapping": mapping.name,
        "rows": sum(p["rows"] for p in parts),
        "agents": sum(p["agents"] for p in parts),
        "duration_s": max((p["duration_s"] for p in parts), default=0.0),
        "dropped_duplicates": sum(p["dropped_duplicates"] for p in parts),
        "sorted_out_of_order": sum(p["sorted_out_of_order"] for p in parts),
        "blinker_derived": bool(mapping.blinker.derive),
        **time_origin(raw, mapping, facts),
    }


def time_origin(raw: Raw, mapping: Mapping, facts: Facts | None) -> dict[str, str]:
    """The source timestamp of t = 0: `t_origin` as the source wrote it (in `t_origin_unit`:
    s, ms, us, ns or frame; MCAP times are ns), and `t_origin_s` the same in seconds, so a
    window's `t0` maps back to `t_origin_s + t0` (docs/mappings.md)."""
    if facts is None or facts.t_min is None:
        return {}
    low = facts.t_min
    unit = "ns" if raw.t_unit == "ros" else raw.t_unit
    if unit == "frame":
        seconds = low / mapping.rate_hz
    else:
        seconds = low * TIME_UNITS[unit]
    text = str(int(low)) if float(low).is_integer() and abs(low) < 2**63 else repr(float(low))
    return {"t_origin": text, "t_origin_unit": unit, "t_origin_s": repr(float(seconds))}


def metadata(stats: dict) -> dict[str, str]:
    """Parquet key-value metadata: provenance, the derived-blinker flag, the time origin
    (`time_origin`), and our marker."""
    return {
        MARKER_KEY: MARKER,
        "source": stats["source"],
        "mapping": stats["mapping"],
        "blinker_derived": "true" if stats["blinker_derived"] else "false",
        "ers_version": __version__,
        **{k: stats[k] for k in ("t_origin", "t_origin_unit", "t_origin_s") if k in stats},
    }


def write_frames(df: pl.DataFrame, path, stats: dict) -> None:
    """Write one log's frames atomically, validated against the contract.

    `normalise` already sorted the rows by (agent_id, t) within the one log, which is the
    contract's order; `contracts.write_table` would sort again, which costs as much as the
    Parquet write itself for large logs, so this validates and writes atomically directly.
    """
    df = contracts.validate(df, contracts.FRAMES, "<output>")
    contracts.write_parquet_atomic(df, path, metadata=metadata(stats))


# ---------------------------------------------------------------------------------------------
# checks in source order


def _limits(mapping: Mapping) -> dict[str, tuple[float, str]]:
    """Per source column, the magnitude (in source units) at which a value is absurd, and
    the limit as said in the message: positions of 1e7 m or more, speeds of 150 m/s or more."""
    length, speed = LENGTH_UNITS[mapping.length_unit], SPEED_UNITS[mapping.speed_unit]
    out = {c: (MAX_POSITION_M / length, f"|{c}| >= {MAX_POSITION_M:g} m") for c in ("x", "y")}
    out.update({c: (MAX_SPEED / speed, f"|{c}| >= {MAX_SPEED:g} m/s")
                for c in ("speed", "vx", "vy")})
    return out


def _check_values(raw: Raw, df: pl.DataFrame, mapping: Mapping, facts: Facts, order) -> None:
    checks = []
    limits = _limits(mapping)
    for name in df.columns:
        if name in _REQUIRED:
            checks.append(pl.col(name).is_null().alias(f"null:{name}"))
        if name in _FLOATS and df.schema[name].is_float():
            checks.append((pl.col(name).is_nan() | pl.col(name).is_infinite())
                          .fill_null(False).alias(f"nonfinite:{name}"))
            if name in limits:
                checks.append((pl.col(name).abs() >= limits[name][0]).fill_null(False)
                              .alias(f"absurd:{name}"))
    if not checks:
        return
    found = df.select(c.arg_true().first() for c in checks)
    for key in found.columns:
        i = found[key][0]
        if i is None:
            continue
        kind, name = key.split(":")
        value = df[name][int(i)]
        if kind == "null":
            exc = InputError("missing value", file=raw.label, **raw.where(i), column=name)
        elif kind == "nonfinite":
            exc = InputError(f"value {value} is not a finite number",
                             file=raw.label, **raw.where(i), column=name)
        else:
            exc = InputError(f"value {value:g} is not plausible ({limits[name][1]}, after the "
                             f"mapping's units)", file=raw.label, **raw.where(i), column=name)
        facts.note(key, order(i), exc)


def _check_ids(raw: Raw, df: pl.DataFrame, facts: Facts, order, name: str, values) -> None:
    """Ids with control characters (NUL, line breaks) or longer than `MAX_ID`: judged on the
    distinct `values` (an id repeats on every row of its agent), located in the rows only when
    one is found."""
    bad = [v for v in values if v is not None and (_CONTROL.search(v) or len(v) > MAX_ID)]
    if not bad:
        return
    col = df.get_column(name)
    i = int(col.is_in(bad).arg_true()[0])
    what = (f"is longer than {MAX_ID} characters: not an id (a damaged file?)"
            if len(col[i]) > MAX_ID else "holds a control character (NUL, line break, ...)")
    facts.note(f"control:{name}", order(i), InputError(
        f"{name} {show(col[i])} {what}", file=raw.label, **raw.where(i), column=name))


def _blinker_states(col: pl.Series, spec) -> tuple[dict, list]:
    """Each distinct raw value's state, and the values the encoding does not know.

    Logs hold a handful of distinct values in millions of rows, so each distinct value is
    decoded once in Python and the column is mapped in one pass.
    """
    lookup = {v: state for state, values in spec.values.items() for v in values}
    decoded: dict = {}
    unknown = []
    for value in col.unique().to_list():
        state, ok = _blinker_state(value, spec, lookup)
        decoded[value] = state
        if not ok:
            unknown.append(value)
    return decoded, unknown


def _check_blinker(raw: Raw, table: pl.DataFrame, mapping: Mapping, facts: Facts,
                   order) -> None:
    spec = mapping.blinker
    if spec.unknown != "error":
        return
    col = table.get_column("blinker")
    _, unknown = _blinker_states(col, spec)
    if not unknown:
        return
    bad = int(col.is_in(unknown).arg_true()[0])
    expected = ("integers" if spec.encoding == "bitmask" else
                ", ".join(repr(v) for v in sorted({v for vs in spec.values.values()
                                                   for v in vs})))
    facts.note("blinker", order(bad), InputError(
        f"unknown blinker value {show(col[bad])} for encoding '{spec.encoding}'; expected "
        f"{expected}", file=raw.label, **raw.where(bad, table), column="blinker"))


def _decode_blinker(table: pl.DataFrame, mapping: Mapping) -> pl.Expr:
    """`blinker` as none/left/right/null (values the encoding does not know: null)."""
    decoded, _ = _blinker_states(table.get_column("blinker"), mapping.blinker)
    keys = [k for k in decoded if k is not None]
    return (pl.col("blinker").replace_strict(keys, [decoded[k] for k in keys], default=None,
                                             return_dtype=pl.String).alias("blinker"))


def _blinker_state(value, spec, lookup) -> tuple[str | None, bool]:
    """(decoded state, known?) of one raw blinker value."""
    if value is None:
        return None, True
    text = str(value).strip().lower()
    if text == "":
        return None, True
    if spec.encoding == "string":
        return lookup.get(text), text in lookup
    try:
        num = float(text)
    except ValueError:
        return None, False
    if num != math.floor(num):
        return None, False
    num = int(num)
    if spec.encoding == "bitmask":
        if num < 0:
            return None, False
        left, right = (num >> spec.left_bit) & 1, (num >> spec.right_bit) & 1
        return ("left" if left and not right else "right" if right and not left
                else "none"), True
    key = str(num)
    return lookup.get(key), key in lookup


def _join_signal(raw: Raw, mapping: Mapping, df: pl.DataFrame, sig: pl.DataFrame
                 ) -> pl.DataFrame:
    """Give every ego-topic row the latest turn signal at or before its timestamp."""
    sig = sig.with_columns(_decode_blinker(sig, mapping)).select("t", "blinker")
    if not sig.get_column("t").is_sorted():  # logs are mostly in time order: no copies then
        sig = sig.sort("t", maintain_order=True)
    ego_mask = df.get_column("_ego_topic")
    ego = df.filter(ego_mask) if not ego_mask.all() else df
    if "blinker" in ego.columns:
        ego = ego.drop("blinker")
    if ego.get_column("t").is_sorted():
        ego = ego.set_sorted("t").join_asof(sig.set_sorted("t"), on="t", strategy="backward")
    else:
        ego = (ego.with_row_index("_order").sort("t", maintain_order=True)
               .join_asof(sig.set_sorted("t"), on="t", strategy="backward")
               .sort("_order").drop("_order"))
    if ego_mask.all():
        return ego
    rest = df.filter(~ego_mask)
    if "blinker" in rest.columns:
        rest = rest.with_columns(pl.lit(None, pl.String).alias("blinker"))
    return pl.concat([ego, rest], how="diagonal_relaxed")


def _check_lanes(raw: Raw, df: pl.DataFrame, mapping: Mapping, facts: Facts, order) -> None:
    lane = pl.col("lane")
    # NaN compares equal to itself in polars: not finite is named on its own
    wrong = (~lane.is_finite() | (lane != lane.round())
             | ((lane - mapping.lane.first).abs() > MAX_LANES))
    bad = df.select(wrong.fill_null(False).arg_true().first())[0, 0]
    if bad is not None:
        value = df["lane"][int(bad)]
        what = ("is not a finite number" if not math.isfinite(value) else
                "is not an integer" if value != round(value) else
                f"is not a lane number (more than {MAX_LANES} lanes from the first)")
        facts.note("lane_int", order(bad), InputError(
            f"lane {value:g} {what}", file=raw.label, **raw.where(bad), column="lane"))
    spec = mapping.lane
    # numbered from the left with a counted width: too high a lane is outside; counted from
    # the data (count = 0) every lane fits, and from the right too low a lane is outside
    if spec.numbering == "left_to_right":
        outside = lane > spec.first + spec.count - 1 if spec.count else None
    else:
        outside = lane < spec.first
    if outside is None:
        return
    low = df.select(outside.fill_null(False).arg_true().first())[0, 0]
    if low is not None:
        facts.note("lane_low", order(low), InputError(
            f"lane {df['lane'][int(low)]} is outside the mapping's numbering "
            f"(first = {spec.first}, count = {spec.count or 'auto'})",
            file=raw.label, **raw.where(low), column="lane"))


def _renumber_lanes(mapping: Mapping, lane_max) -> pl.Expr:
    lane = pl.col("lane")
    spec = mapping.lane
    index = lane - spec.first
    if spec.numbering == "left_to_right":
        count = spec.count or (lane_max - spec.first + 1 if lane_max is not None else 0)
        index = (count - 1) - index
    return index.cast(pl.Int32).alias("lane")


# ---------------------------------------------------------------------------------------------
# units, conventions, motion


def _sort(df: pl.DataFrame, by_time: bool) -> tuple[pl.DataFrame, int]:
    """Stable sort by (agent_id, t), keeping file order among equal keys, without the rows
    that repeat the (agent_id, t) before them (so the first of a set of duplicates survives);
    and how many those were. Agent ids are few: sorting their integer ranks is several times
    faster than sorting the strings, and dropping duplicates from the permutation gathers the
    table once instead of twice."""
    agent = df.get_column("agent_id")
    if not by_time and agent.is_sorted():  # in order already (the chunked path's buckets)
        a, t = pl.col("agent_id"), pl.col("t")
        dup = df.select(((a == a.shift(1)) & (t == t.shift(1))).fill_null(False)).to_series()
        duplicates = int(dup.sum())
        return (df.filter(~dup) if duplicates else df), duplicates
    key = agent.cast(pl.Enum(agent.unique().sort())).to_physical().to_numpy()
    t = df.get_column("t").to_numpy()
    if by_time:
        order = np.lexsort((t, key))
    else:
        order = np.argsort(key, kind="stable")
    k, ts = key[order], t[order]
    dup = np.zeros(len(order), dtype=bool)
    dup[1:] = (k[1:] == k[:-1]) & (ts[1:] == ts[:-1])
    del k, ts
    duplicates = int(dup.sum())
    if duplicates:
        order = order[~dup]
    elif np.all(order[1:] > order[:-1]):
        return df, 0
    return _gather(df, order), duplicates


def _gather(df: pl.DataFrame, order: np.ndarray) -> pl.DataFrame:
    """`df[order]` from contiguous columns: the CSV reader hands over each column in dozens
    of pieces (one per parsing thread's block), and a gather across pieces looks up the piece
    of every row, which costs three times the copy into one piece first."""
    return df.rechunk()[order]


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


def _given_heading(cols: set, mapping: Mapping) -> pl.Expr | None:
    """The heading the source gives (quaternion, angle, or the velocity's direction), or None."""
    h = None
    if {"qx", "qy", "qz", "qw"} <= cols:
        x, y, z, w = (pl.col(c) for c in ("qx", "qy", "qz", "qw"))
        h = pl.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) * mapping.y_sign
    elif "heading" in cols:
        h = pl.col("heading") * ANGLE_UNITS[mapping.angle_unit]
        if mapping.heading_convention == "cw_from_north":
            h = math.pi / 2 - h
        h = h * mapping.y_sign
    elif {"vx", "vy"} <= cols:
        # velocity may be in the body frame (ROS Odometry): only used when no heading exists
        moving = pl.col("vx").pow(2) + pl.col("vy").pow(2) > 1e-6
        h = pl.when(moving).then(pl.arctan2(pl.col("vy"), pl.col("vx")))
    return h


def _given_speed(cols: set) -> pl.Expr | None:
    s = pl.col("speed") if "speed" in cols else None
    if {"vx", "vy"} <= cols:
        v = (pl.col("vx").pow(2) + pl.col("vy").pow(2)).sqrt()
        s = v if s is None else pl.coalesce(s, v)
    return s


def row_by_row(columns, mapping: Mapping) -> list[pl.Expr] | None:
    """Counts that are all zero on a table when `finish` derives nothing from neighbouring
    rows of an agent there (heading and speed given on every row, no derived blinkers), so
    that an agent may be finished in pieces; None when it always does."""
    cols = set(columns)
    h, s = _given_heading(cols, mapping), _given_speed(cols)
    if h is None or s is None or mapping.blinker.derive:
        return None
    return [h.null_count().alias("heading"), s.null_count().alias("speed")]


def _heading(df: pl.DataFrame, mapping: Mapping) -> pl.Expr:
    h = _given_heading(set(df.columns), mapping)
    if h is None or df.select(h.null_count()).item():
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
    s = _given_speed(set(df.columns))
    if s is not None and not df.select(s.null_count()).item():
        return s.alias("speed")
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


def _driver(df: pl.DataFrame, raw: Raw, mapping: Mapping) -> pl.Expr:
    """`driver_id` per row: read from a column (each value a driver), one per agent (`agent`:
    `<log_id>:<agent_id>`, unique across logs, as NGSIM and highD reuse vehicle ids in every
    recording), or one value for the whole log."""
    if "driver_id" in df.columns:
        return pl.col("driver_id").cast(pl.String)
    if mapping.driver_id.kind == "agent":
        return pl.concat_str(pl.lit(f"{raw.log_id}:"), pl.col("agent_id")).alias("driver_id")
    return pl.lit(raw.driver_id, pl.String).alias("driver_id")


def _is_ego(mapping: Mapping) -> pl.Expr:
    select = mapping.ego.select
    if select == "all":
        return pl.lit(True).alias("is_ego")
    if select == "id":
        return pl.col("agent_id").is_in(list(mapping.ego.ids)).alias("is_ego")
    return pl.col("is_ego").fill_null(False)
