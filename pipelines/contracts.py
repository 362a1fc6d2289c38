"""The Parquet contracts between stages: schemas, validation on read, atomic writes.

This module is the one place where the column names and types of `frames`, `windows`, `sets`,
`membership`, `metrics`, `window_metrics`, `predictions` and `check` (of predictions) are
written down (docs/architecture.md). Stages may add columns; they never rename or reinterpret
these. Every stage reads through `read_table`, which checks the folder's manifest
(`pipelines.outputs`), validates against the schema and names the file and column on failure,
and writes through `write_table` (or `write_parts_atomic` for a table written in parts), which
never leaves a half-written file behind. Which files of a folder are ours, and how a stage folder is replaced
as one, is `pipelines.outputs`.
"""

from __future__ import annotations

import contextlib
import glob as _glob
import io
import math
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable, Iterator
from typing import BinaryIO

import numpy as np
import polars as pl

from pipelines import outputs
from pipelines.errors import InputError

STDIO = "-"

MODES = ("lane_keep", "lane_change")
SPLITS = ("train", "test")
BLINKERS = ("none", "left", "right")
# work_limit: added with the solver's work budget (docs/solver.md)
STATUSES = ("optimal", "time_limit", "work_limit", "heuristic")
#: predicted_set: added with the conformal mode sets (issue 16, docs/metrics.md)
MODE_SOURCES = ("oracle", "predicted", "predicted_set")
FEATURE_PREFIX = "f_"


@dataclass(frozen=True)
class Contract:
    """A table's required columns, their types, which may hold nulls, and allowed values."""

    name: str
    columns: dict[str, pl.DataType]
    nullable: frozenset[str] = frozenset()
    allowed: dict[str, tuple[str, ...]] = field(default_factory=dict)
    prefixed: dict[str, pl.DataType] = field(default_factory=dict)
    sort_by: tuple[str, ...] = ()
    #: column -> largest plausible |value| (values, or list elements, must also be finite)
    bounds: dict[str, float] = field(default_factory=dict)
    unique: tuple[str, ...] = ()
    #: string columns that are identifiers: no control characters, at most `MAX_ID_CHARS`
    ids: tuple[str, ...] = ()
    #: column -> (low, high): non-null, non-NaN values must lie in the closed interval
    ranges: dict[str, tuple[float, float]] = field(default_factory=dict)
    #: groups of list columns of one length in every row (the tube's or window's T + 1)
    same_length: tuple[tuple[str, ...], ...] = ()

    @property
    def file_name(self) -> str:
        return f"{self.name}.parquet"


#: Plausible magnitudes: a position beyond 1e7 m (any map projection's range) or a speed above
#: 150 m/s (540 km/h) is damage or a unit error, never driving.
MAX_COORDINATE_M = 1e7
MAX_SPEED_MS = 150.0
_TIME_S = 1e12  # finite and below ~30,000 years of seconds (epoch times are ~1.8e9)
MAX_ID_CHARS = 256  # an id (log, agent, driver, window) longer than this is damage
_DT_S = (1e-6, 1e3)  # a step length: positive, at most 1000 s
_FRACTION = (0.0, 1.0)

_F64 = pl.Float64()
_STR = pl.String()
_LIST_F64 = pl.List(pl.Float64())

FRAMES = Contract(
    "frames",
    {
        "log_id": _STR,
        "agent_id": _STR,
        "driver_id": _STR,
        "is_ego": pl.Boolean(),
        "t": _F64,
        "x": _F64,
        "y": _F64,
        "heading": _F64,
        "speed": _F64,
        "blinker": _STR,
        "lane": pl.Int32(),
    },
    nullable=frozenset({"driver_id", "blinker", "lane"}),
    allowed={"blinker": BLINKERS},
    sort_by=("log_id", "agent_id", "t"),
    bounds={"t": _TIME_S, "x": MAX_COORDINATE_M, "y": MAX_COORDINATE_M, "heading": 1e3,
            "speed": MAX_SPEED_MS},
    ids=("log_id", "agent_id", "driver_id"),
    ranges={"lane": (-1e4, 1e4)},
)
# frames files also carry key-value metadata (pipelines/ingest/frames.py `metadata`): ers_stage,
# source, mapping, blinker_derived, ers_version and, added for issue 14, the time origin
# t_origin / t_origin_unit / t_origin_s (the source timestamp of t = 0). driver_id may vary
# within one log (a driver per vehicle).

WINDOWS = Contract(
    "windows",
    {
        "window_id": _STR,
        "log_id": _STR,
        "agent_id": _STR,
        "driver_id": _STR,
        "t0": _F64,
        "mode": _STR,
        "split": _STR,
        "dt": _F64,
        "x": _LIST_F64,
        "y": _LIST_F64,
        "v0": _F64,
    },
    nullable=frozenset({"driver_id"}),
    allowed={"mode": MODES, "split": SPLITS},
    prefixed={FEATURE_PREFIX: _F64},
    sort_by=("window_id",),
    bounds={"t0": _TIME_S, "dt": 1e3, "x": MAX_COORDINATE_M, "y": MAX_COORDINATE_M,
            "v0": MAX_SPEED_MS},
    unique=("window_id",),
    ids=("window_id", "log_id", "agent_id", "driver_id"),
    ranges={"dt": _DT_S},
    same_length=(("x", "y"),),
)

#: Windows beyond the contract (all optional, written by `ers segment`; docs/architecture.md):
#: `aborted` (bool, a blinker episode that ended without a crossing), `excluded` (bool, cut
#: and labelled but kept out of sets, classifier and evaluation: `[segment] aborted =
#: "exclude"`), `direction` (`left` / `right` on lane_change windows, else null), `frame`
#: (`road` / `heading`: the frame x, y are in), `heading0` (rad, the vehicle's heading at t0
#: in that frame), `lane_source` (`column` / `derived` / `none`: where the log's lane indices
#: came from). Parquet metadata `ers.segment` (settings), `ers.frame`, `ers.derived_lanes`.
EXCLUDED_COLUMN = "excluded"


def modelled(windows: pl.DataFrame) -> pl.DataFrame:
    """The windows that sets, the classifier and evaluation use: all but those `excluded`
    (tables without the column, written before it existed, are used whole)."""
    if EXCLUDED_COLUMN not in windows.columns:
        return windows
    return windows.filter(~pl.col(EXCLUDED_COLUMN).fill_null(False))


#: the exchangeable unit of a window: its driver, or its log where the driver is unknown.
#: Calibration splits and held-out checks deal whole units, so that what is scored comes
#: from drivers the fit never saw.
DRIVER_UNIT = pl.coalesce(pl.col("driver_id"), pl.col("log_id"))


def driver_units(windows: pl.DataFrame) -> np.ndarray:
    """Each window's `DRIVER_UNIT`, as text (an object array, one per row)."""
    return np.asarray(windows.select(DRIVER_UNIT.cast(pl.String)).to_series().to_list(),
                      dtype=object)


#: sets.parquet also carries the key-value metadata `ers_train_fingerprint` (which training
#: windows it was fitted on; pipelines/fingerprint.py), checked by `ers evaluate`.
SETS = Contract(
    "sets",
    {
        "mode": _STR,
        "alpha": _F64,
        "method": _STR,
        "n_train": pl.Int64(),
        "n_kept": pl.Int64(),
        "dt": _F64,
        "lower_x": _LIST_F64,
        "upper_x": _LIST_F64,
        "lower_y": _LIST_F64,
        "upper_y": _LIST_F64,
        "objective": _F64,
        "bound": _F64,
        "gap": _F64,
        "status": _STR,
        "seconds": _F64,
    },
    allowed={"status": STATUSES},
    sort_by=("mode", "alpha"),
    ranges={"alpha": _FRACTION, "dt": _DT_S},
    same_length=(("lower_x", "upper_x", "lower_y", "upper_y"),),
)

MEMBERSHIP = Contract(
    "membership",
    {"mode": _STR, "alpha": _F64, "window_id": _STR, "kept": pl.Boolean()},
    sort_by=("mode", "alpha", "window_id"),
    ids=("window_id",),
    ranges={"alpha": _FRACTION},
)

#: Sets and metrics may carry plain and conformally calibrated rows side by side
#: (`ers fit --calibrate both`); this column tells them apart, `none` for plain sets.
CALIBRATION_COLUMN = "calibration"
CALIBRATIONS = ("none", "conformal")
#: what a conformal promise treats as exchangeable (sets column `calibration_unit`)
CALIBRATION_UNITS = ("window", "driver")

METRICS = Contract(
    "metrics",
    {
        "mode": _STR,
        "alpha": _F64,
        "mode_source": _STR,
        "n_test": pl.Int64(),
        "accuracy": _F64,
        "precision": _F64,
        "cumulative_error": _F64,
        "baseline_accuracy": _F64,
        "baseline_precision": _F64,
    },
    nullable=frozenset({"accuracy", "precision", "cumulative_error",
                        "baseline_accuracy", "baseline_precision"}),
    allowed={"mode_source": MODE_SOURCES},
    sort_by=("mode", "mode_source", "alpha"),
    ranges={"alpha": _FRACTION, "accuracy": _FRACTION, "baseline_accuracy": _FRACTION,
            "precision": (-math.inf, 1.0), "baseline_precision": (-math.inf, 1.0),
            "cumulative_error": (0.0, math.inf), "n_test": (0, math.inf)},
)

WINDOW_METRICS = Contract(
    "windows",
    {
        "window_id": _STR,
        "mode": _STR,
        "alpha": _F64,
        "mode_source": _STR,
        "inside": pl.Boolean(),
        "first_exit_step": pl.Int64(),
        "cumulative_error": _F64,
    },
    nullable=frozenset({"first_exit_step"}),
    allowed={"mode_source": MODE_SOURCES},
    sort_by=("mode_source", "mode", "alpha", "window_id"),
)


#: `ers predict`: one row per (agent, moment `t`, alpha): the predicted mode's tube placed in
#: the world frame from the agent's pose at `t` (docs/predict.md). Element i of the lists is
#: future step i + 1 (time t + (i + 1) dt): `x, y` the box centre (m, world), `half_length`
#: along `yaw` (rad, world: the window frame's +x, the lane or the heading at `t`) and
#: `half_width` across it. Corners: centre +- half_length (cos yaw, sin yaw) +- half_width
#: (-sin yaw, cos yaw) (`pipelines.predict.corners`); one row per step: `pipelines.predict
#: .by_step`. Rows come in (agent_id, t, alpha) order within a log's file. With `--check`,
#: `step_inside` (list: the agent's lattice position at that step lies in the box; null where
#: the log does not hold it) and `inside` (every step inside; null unless the whole horizon is
#: held) are added. Parquet metadata `ers.predict` (JSON: sets, frame, dt, conditioning).
PREDICTIONS = Contract(
    "predictions",
    {
        "log_id": _STR,
        "agent_id": _STR,
        "t": _F64,
        "mode": _STR,
        "mode_score": _F64,
        "alpha": _F64,
        "yaw": _F64,
        "x": _LIST_F64,
        "y": _LIST_F64,
        "half_length": _LIST_F64,
        "half_width": _LIST_F64,
    },
    bounds={"t": _TIME_S, "x": MAX_COORDINATE_M, "y": MAX_COORDINATE_M, "yaw": 10.0,
            "half_length": MAX_COORDINATE_M, "half_width": MAX_COORDINATE_M},
)

#: `ers predict --check`: per (mode, alpha) over every prediction whose horizon the log holds.
PREDICTION_CHECKS = Contract(
    "check",
    {
        "mode": _STR,
        "alpha": _F64,
        "n_predictions": pl.Int64(),
        "n_checked": pl.Int64(),
        "accuracy": _F64,
    },
    nullable=frozenset({"accuracy"}),
    sort_by=("mode", "alpha"),
)

#: What each table is when a user hands one stage another stage's output.
_MADE_BY = ((FRAMES, "frames table (written by `ers ingest`)"),
            (WINDOWS, "windows table (written by `ers segment`)"),
            (SETS, "sets table (written by `ers fit`)"),
            (MEMBERSHIP, "membership table (written by `ers fit`)"),
            (METRICS, "metrics table (written by `ers evaluate`)"),
            (WINDOW_METRICS, "per-window metrics table (written by `ers evaluate`)"),
            (PREDICTIONS, "predictions table (written by `ers predict`)"))

# ---------------------------------------------------------------------------------------------
# validation


def validate(df: pl.DataFrame, contract: Contract, source: str | Path = "<memory>", *,
             ids: bool = True, values: bool = True) -> pl.DataFrame:
    """Check and normalise `df` against `contract`; return it with the contract's exact dtypes.

    Integer columns may arrive as any integer type and float columns as any numeric type (other
    tools write them so); they are cast losslessly. Anything else is an `InputError` naming
    `source` and the column. `ids=False` skips the id-column check (a hash of every id): for
    tables a stage writes from checked inputs, and files their manifest's SHA-256 vouches for.
    `values=False` leaves out the value checks (`_check_values`) for a caller that runs them.
    """
    missing = [c for c in contract.columns if c not in df.columns]
    if missing:
        other = next((what for c, what in _MADE_BY
                      if c is not contract and all(col in df.columns for col in c.columns)), None)
        has = f"it is a {other}" if other else f"it has: {', '.join(df.columns) or 'none'}"
        raise InputError(
            f"{contract.name} table lacks column(s) {', '.join(missing)}; {has}",
            file=source,
            column=missing[0],
        )
    casts = []
    for name, dtype in contract.columns.items():
        casts.append(_cast_column(df, name, dtype, contract, source))
    for prefix, dtype in contract.prefixed.items():
        for name in df.columns:
            if name.startswith(prefix) and name not in contract.columns:
                casts.append(_cast_column(df, name, dtype, contract, source))
    out = df.with_columns(casts) if casts else df
    for name in contract.columns:
        if name in contract.nullable:
            continue
        nulls = out.get_column(name).null_count()
        if nulls:
            row = out.get_column(name).is_null().arg_true()[0]
            raise InputError(f"{nulls} null value(s) where none are allowed", file=source,
                             row=int(row), column=name)
    for name, values in contract.allowed.items():
        col = out.get_column(name)
        bad = col.is_not_null() & ~col.is_in(list(values))
        if bad.any():
            row = int(bad.arg_true()[0])
            raise InputError(
                f"unknown value {col[row]!r}; expected one of {', '.join(values)}",
                file=source, row=row, column=name,
            )
    if values:
        _check_values(out, contract, source, ids)
    return out


def _check_values(df: pl.DataFrame, contract: Contract, source, ids: bool = True) -> None:
    """Finite values in plausible ranges, unique ids: damage (flipped bits, a unit error)
    stops here with the row named instead of reaching the solver as 4.8e296.

    A screen passes over every checked column (`_screen`: a min and a max, list lengths'
    extremes, the values that start a run of equal neighbours); only a column it does not
    clear is searched row by row, for the message. A screen clears a column only when the
    search would find nothing there."""
    if not df.height:
        return
    have = set(df.columns)
    bounds = {n: v for n, v in contract.bounds.items() if n in have}
    ranges = {n: v for n, v in contract.ranges.items() if n in have}
    groups = [g for g in ([c for c in group if c in have] for group in contract.same_length) if g]
    id_columns = [n for n in contract.ids if n in have] if ids else []
    clear = _screen(df, bounds, ranges, groups, id_columns)
    for name, limit in bounds.items():
        if not clear[f"bound {name}"]:
            _check_bound(df.get_column(name), limit, name in contract.nullable, source)
    for name, (low, high) in ranges.items():
        if clear[f"range {name}"]:
            continue
        col = df.get_column(name).cast(pl.Float64)
        outside = (col < low) | (col > high)
        if outside.fill_null(False).any():
            row = int(outside.fill_null(False).arg_true()[0])
            raise InputError(f"value {col[row]!r} outside [{low:g}, {high:g}]", file=source,
                             row=row, column=name)
    for present in groups:
        extremes = {clear[f"{end} {c}"] for c in present for end in ("shortest", "longest")}
        if len(extremes) == 1 and None not in extremes:
            continue
        lengths = df.select(pl.col(c).list.len() for c in present)
        want = lengths.row(0)[0]
        for c in present:
            off = lengths.get_column(c) != want
            if off.fill_null(False).any():
                row = int(off.fill_null(False).arg_true()[0])
                named = next((f"{u} {str(df.get_column(u)[row])[:80]!r}: " for u in
                              contract.unique if u in df.columns), "")
                raise InputError(f"{named}{lengths.get_column(c)[row]} points where row 0's "
                                 f"{present[0]} has {want}: every {', '.join(present)} list of "
                                 f"a table is one length", file=source, row=row, column=c)
    for name in id_columns:
        if not clear[f"id {name}"]:
            _check_ids(df.get_column(name), source)
    for name in contract.unique:
        if name in have:
            _check_unique(df.get_column(name), source)


_CONTROL = r"[\x00-\x1f\x7f]"


def _screen(df: pl.DataFrame, bounds, ranges, groups, id_columns) -> dict[str, object]:
    """The cheap passes of `_check_values`: True where a column is clear, and the list
    lengths' extremes for `groups`; all but the bounds in one polars query."""
    clear: dict[str, object] = {f"bound {n}": _within(df.get_column(n), limit)
                                for n, limit in bounds.items()}
    exprs = []
    for name, (low, high) in ranges.items():  # (the search, too, passes NaN and null)
        exprs.append(((pl.col(name).min() >= low) & (pl.col(name).max() <= high))
                     .alias(f"range {name}"))
    for c in {c for group in groups for c in group}:
        exprs += [pl.col(c).list.len().min().alias(f"shortest {c}"),
                  pl.col(c).list.len().max().alias(f"longest {c}")]
    for name in id_columns:
        # every distinct value starts a run of equal neighbours: in a sorted table (frames by
        # log and agent) a few hundred values to look at instead of millions, and no hashing
        col = pl.col(name)
        exprs.append(col.filter(col.ne_missing(col.shift(1))).implode().alias(f"id {name}"))
    if not exprs:
        return clear
    got = df.select(exprs)
    for key in got.columns:
        if key.startswith("id "):
            starts = got.get_column(key).explode()
            bad = starts.str.contains(_CONTROL) | (starts.str.len_bytes() > MAX_ID_CHARS)
            clear[key] = not bad.any()
        else:
            value = got.get_column(key)[0]
            clear[key] = value if key.startswith(("shortest", "longest")) else value is True
    return clear


def _within(col: pl.Series, limit: float) -> bool:
    """Every value (list element) of `col` finite and of magnitude below `limit`: a min and a
    max per chunk, with numpy (NaN, and a null as NaN, make them NaN: not cleared)."""
    for chunk in col.get_chunks():
        if isinstance(chunk.dtype, pl.List):
            import pyarrow.compute as pc

            values = pc.list_flatten(chunk.to_arrow()).to_numpy(zero_copy_only=False)
        else:
            values = chunk.to_numpy()
        if values.size and not (-limit < values.min() and values.max() < limit):
            return False
    return True


def _check_bound(col: pl.Series, limit: float, nullable: bool, source) -> None:
    """Every value (every list element) finite and below `limit` in magnitude; NaN and null
    pass in a nullable column."""
    import numpy as np
    import pyarrow.compute as pc

    arr = col.to_arrow() if isinstance(col.dtype, pl.List) else None
    values = (col.to_numpy() if arr is None
              else pc.list_flatten(arr).to_numpy(zero_copy_only=False))
    with np.errstate(invalid="ignore"):
        bad = ~(np.abs(values) < limit)  # NaN and inf fail too
    if nullable:
        bad &= ~np.isnan(values)
    if bad.any():
        at = int(np.argmax(bad))
        row = at if arr is None else int(pc.list_parent_indices(arr)[at].as_py())
        raise InputError(f"implausible value {float(values[at])!r} (expected finite, with "
                         f"|value| < {limit:g})", file=source, row=row, column=col.name)


def _check_ids(col: pl.Series, source) -> None:
    """No control characters and at most `MAX_ID_CHARS` characters in an id column."""
    distinct = col.drop_nulls().unique()
    bad = distinct.filter(distinct.str.contains(_CONTROL)
                          | (distinct.str.len_chars() > MAX_ID_CHARS))
    if not bad.len():
        return  # (the screen's byte length was longer than the characters)
    row = int(col.is_in(bad.implode()).arg_true()[0])
    value = col[row]
    shown = repr(value[:60]).encode("ascii", "backslashreplace").decode("ascii")
    what = (f"is {len(value)} characters, more than {MAX_ID_CHARS}"
            if len(value) > MAX_ID_CHARS else "holds a control character")
    raise InputError(f"{col.name} {shown} {what}: not an id (a damaged file?)",
                     file=source, row=row, column=col.name)


def _check_unique(col: pl.Series, source) -> None:
    """No value twice; a sorted column (windows by window_id) by comparing neighbours."""
    if not col.null_count() and col.is_sorted():
        if not (col.slice(1) == col.slice(0, col.len() - 1)).any():
            return
    again = ~col.is_first_distinct()
    if again.any():
        row = int(again.arg_true()[0])  # the first row repeating an earlier id
        raise InputError(f"duplicate {col.name} {str(col[row])[:80]!r}",
                         file=source, row=row, column=col.name)


def _cast_column(df, name, dtype, contract, source) -> pl.Expr:
    have = df.schema[name]
    if have == dtype:
        return pl.col(name)
    ok = (
        (dtype.is_numeric() and (have.is_numeric() or have == pl.Null))
        or (isinstance(dtype, pl.List) and isinstance(have, (pl.List, pl.Array))
            and (have.inner.is_numeric()))
        or (dtype == pl.String() and have in (pl.Categorical(), pl.Null, pl.String()))
        or (dtype == pl.Boolean() and have == pl.Null)
        or (dtype.is_integer() and have.is_integer())
    )
    if dtype.is_integer() and have.is_float():
        ok = False
    if not ok:
        raise InputError(
            f"{contract.name} column has type {have}, expected {dtype}", file=source, column=name
        )
    if dtype.is_integer() and have.is_integer():
        # a narrowing cast (Int64 -> Int32) that would overflow: the row, not a polars error
        lost = df.get_column(name).cast(dtype, strict=False).is_null() \
            & df.get_column(name).is_not_null()
        if lost.any():
            row = int(lost.arg_true()[0])
            raise InputError(f"value {df.get_column(name)[row]} does not fit {dtype}",
                             file=source, row=row, column=name)
    return pl.col(name).cast(dtype)


def feature_columns(df: pl.DataFrame | pl.LazyFrame) -> list[str]:
    """The environment-feature columns (`f_*`) of a windows table, in table order."""
    names = df.collect_schema().names() if isinstance(df, pl.LazyFrame) else df.columns
    return [c for c in names if c.startswith(FEATURE_PREFIX)]


# ---------------------------------------------------------------------------------------------
# reading


def resolve_parquet(source: str | Path, contract: Contract | None = None) -> list[Path]:
    """Files behind `source`: a Parquet file, a folder (searched recursively) or a glob.

    For a folder that holds `<contract>.parquet` at its top, that file alone is the table, so a
    stage folder with side tables (`sets/membership.parquet`) reads as its main table.
    """
    path = Path(source)
    if path.is_file():
        outputs.verify_path(path)
        return [path]
    if path.is_dir():
        outputs.verify_path(path)
        if contract is not None and (path / contract.file_name).is_file():
            return [path / contract.file_name]
        files = sorted(p for p in path.rglob("*.parquet") if not p.name.startswith("."))
        if not files:
            raise InputError("folder holds no .parquet files", file=path)
        return files
    matches = sorted(Path(p) for p in _glob.glob(str(source), recursive=True))
    files = [p for p in matches if p.is_file()]
    if files:
        return files
    raise InputError("no such file or folder", file=source)


def read_table(source: str | Path, contract: Contract, *, columns: list[str] | None = None
               ) -> pl.DataFrame:
    """Read and validate one contract table from a file, folder, glob or `-` (stdin)."""
    if str(source) == STDIO:
        data = sys.stdin.buffer.read()
        if not data:
            raise InputError("no Parquet data on stdin", file="<stdin>")
        return _read_one(io.BytesIO(data), "<stdin>", contract, columns)
    files = resolve_parquet(source, contract)
    frames = [_read_one(f, str(f), contract, columns) for f in files]
    return pl.concat(frames, how="diagonal_relaxed") if len(frames) > 1 else frames[0]


def _read_one(src, label: str, contract: Contract, columns: list[str] | None) -> pl.DataFrame:
    """Read one Parquet file, verifying its page checksums (where the writer stored them).

    The checksums are checked by walking the pages (`parquet_pages`, one CRC32 pass), then
    polars reads the file: together faster than pyarrow's checksumming reader. A file whose
    bytes were just checked against its folder's manifest (SHA-256) is not walked again."""
    import pyarrow as pa

    from pipelines import parquet_pages

    verified = False
    try:
        # a file whose bytes its folder's manifest vouches for: no page walk, no id re-check
        verified = isinstance(src, Path) and outputs.verified(src)
        if not verified:
            parquet_pages.verify(src.getvalue() if isinstance(src, io.BytesIO) else src)
        try:
            df = pl.read_parquet(src, columns=columns)
        except pl.exceptions.ColumnNotFoundError as exc:
            missing = str(exc).splitlines()[0] if str(exc) else "?"
            raise InputError(f"missing column: {missing}", file=label) from None
    except (pa.ArrowException, pl.exceptions.PolarsError, OSError, ValueError) as exc:
        # damaged (a page checksum, the footer) or not Parquet at all
        text = str(exc).splitlines()[0][:200] if str(exc) else ""
        text = text.encode("ascii", "backslashreplace").decode("ascii")
        raise InputError(f"not a readable Parquet file ({type(exc).__name__}: {text})",
                         file=label, offset=_damage_offset(src)) from None
    return _validated(df, label, contract, columns, ids=not verified)


def _damage_offset(src) -> int:
    """Where a Parquet file that would not read is damaged: byte 0 (no leading magic), its
    footer (a cut file, damaged metadata), or the first column chunk whose pages fail."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        if isinstance(src, (str, Path)):
            with open(src, "rb") as fh:
                head = fh.read(4)
                fh.seek(0, 2)
                size = fh.tell()
                fh.seek(max(0, size - 8))
                tail = fh.read(8)
        else:
            data = src.getvalue()
            head, size, tail = data[:4], len(data), data[-8:]
            src = io.BytesIO(data)
    except OSError:
        return 0
    if head != b"PAR1" or size < 12:
        return 0
    if tail[4:] != b"PAR1":
        return size - 4
    footer = size - 8 - int.from_bytes(tail[:4], "little")
    try:
        pf = pq.ParquetFile(src, page_checksum_verification=True)
    except (pa.ArrowException, OSError, ValueError):
        return max(4, min(footer, size - 8))
    meta = pf.metadata
    for g in range(meta.num_row_groups):
        for c in range(meta.num_columns):
            chunk = meta.row_group(g).column(c)
            try:
                pf.read_row_group(g, columns=[chunk.path_in_schema.split(".")[0]])
            except (pa.ArrowException, OSError, ValueError):
                return chunk.dictionary_page_offset or chunk.data_page_offset
    return max(4, footer)


def _validated(df: pl.DataFrame, label: str, contract: Contract, columns: list[str] | None,
               ids: bool = True) -> pl.DataFrame:
    if columns is not None:
        sub = Contract(contract.name, {c: t for c, t in contract.columns.items() if c in columns},
                       contract.nullable, {c: v for c, v in contract.allowed.items()
                                           if c in columns},
                       bounds={c: v for c, v in contract.bounds.items() if c in columns},
                       unique=tuple(c for c in contract.unique if c in columns),
                       ids=tuple(c for c in contract.ids if c in columns),
                       ranges={c: v for c, v in contract.ranges.items() if c in columns},
                       same_length=tuple(tuple(c for c in g if c in columns)
                                         for g in contract.same_length))
        return validate(df, sub, label, ids=ids)
    return validate(df, contract, label, ids=ids)


def read_table_and_metadata(source: str | Path, contract: Contract
                            ) -> tuple[pl.DataFrame, dict[str, str]]:
    """`read_table`, with the key-value metadata of its (first) file; stdin too."""
    if str(source) != STDIO:
        return read_table(source, contract), read_parquet_metadata(
            resolve_parquet(source, contract)[0])
    data = sys.stdin.buffer.read()
    if not data:
        raise InputError("no Parquet data on stdin", file="<stdin>")
    df = _read_one(io.BytesIO(data), "<stdin>", contract, None)
    return df, read_parquet_metadata(io.BytesIO(data))


def read_parquet_metadata(path: str | Path | BinaryIO) -> dict[str, str]:
    """The key-value metadata a stage wrote into a Parquet file (provenance, derived flags)."""
    import pyarrow.parquet as pq

    meta = pq.read_metadata(path).metadata or {}  # file key-value metadata (polars writes here)
    return {k.decode(): v.decode() for k, v in meta.items() if not k.startswith(b"ARROW")}


# ---------------------------------------------------------------------------------------------
# writing


def write_table(df: pl.DataFrame, dest: str | Path | BinaryIO, contract: Contract,
                metadata: dict[str, str] | None = None) -> Path | None:
    """Write a contract table to `dest`: a binary stream, a `.parquet` file, or a folder.

    A folder gets `<contract>.parquet` inside it. The write is atomic: readers see the old file
    or the new one, never a half-written one. Returns the file written (None for a stream).
    """
    typed = validate(df, contract, "<output>", ids=False, values=False)
    df = typed
    if contract.sort_by:
        keys = list(contract.sort_by)
        if CALIBRATION_COLUMN in df.columns:
            keys.insert(0, CALIBRATION_COLUMN)
        df = df.sort(keys, maintain_order=True)

    def check() -> None:  # on the table as given, so that a message names its row
        _check_values(typed, contract, "<output>", ids=False)

    if hasattr(dest, "write"):
        check()
        buf = io.BytesIO()
        write_parquet(df, buf, metadata)
        dest.write(buf.getvalue())
        dest.flush()
        return None
    if str(dest) == STDIO:
        raise ValueError("pass a binary stream, not '-', to write to stdout")
    path = output_file(dest, contract)
    write_parquet_atomic(df, path, metadata=metadata, check=check)
    return path


def output_file(dest: str | Path, contract: Contract) -> Path:
    """Where `write_table` puts `contract` for `dest` (a `.parquet` file or a folder)."""
    dest = Path(dest)
    return dest if dest.suffix == ".parquet" else dest / contract.file_name


def write_parquet(df: pl.DataFrame, sink, metadata: dict[str, str] | None = None) -> None:
    """Parquet with a CRC32 checksum on every page (`_read_one` verifies them), zstd, and
    `metadata` in the file's key-value metadata, to `sink` (a path or a binary stream).
    Written by pyarrow: polars cannot store page checksums (the cost is in
    docs/benchmarks-safety.md)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    # string views, as polars holds them: no copy into Arrow's offset strings (in a frames
    # table a tenth of the write); the file's strings are the same
    table = df.to_arrow(compat_level=pl.CompatLevel.newest())
    if metadata:
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), **metadata})
    # statistics for the flat columns (what a filter skips row groups by), none for the list
    # columns (the x, y of every window: nobody filters by them; ~8% of a windows write)
    flat = [f.name for f in table.schema if not pa.types.is_nested(f.type)]
    pq.write_table(table, sink, compression="zstd", write_page_checksum=True,
                   use_dictionary=_text_columns(table.schema) or False,
                   write_statistics=flat or False)


def _text_columns(schema) -> list[str]:
    """Dictionary pages for text columns only (as polars does): a dictionary over float
    columns costs time and, for our tables, no space."""
    import pyarrow as pa

    return [f.name for f in schema if pa.types.is_string(f.type)
            or pa.types.is_large_string(f.type) or pa.types.is_string_view(f.type)
            or pa.types.is_dictionary(f.type)]


def _file_mode() -> int:
    """The mode a plain `open()` would give a new file (mkstemp's 0600 honours no umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_FILE_MODE = _file_mode()


@contextlib.contextmanager
def _atomic(path: str | Path) -> Iterator[Path]:
    """A temporary path beside `path` for the caller to write; the file then appears at `path`
    whole or not at all (fsync, rename). A file inside a stage folder gets its SHA-256 for the
    manifest on the way (`outputs.seal`), without a second read."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        try:
            os.fchmod(fd, _FILE_MODE)
            yield Path(tmp)  # written by path: pyarrow's own file, not a Python file object
            digest = outputs.seal(fd, outputs.staged(path))
        finally:
            os.close(fd)
        os.replace(tmp, path)
        if digest is not None:
            outputs.remember_digest(path, digest)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_parts_atomic(parts, path: str | Path, contract: Contract,
                       metadata: dict[str, str] | None = None) -> int:
    """Write an iterable of tables, each validated against `contract`, as the row groups of
    one Parquet file at `path` (`_atomic`): a table too large to hold in memory at once,
    never seen half-written. The parts keep their order (the caller's sort). Only string
    columns are dictionary-encoded (float columns rarely repeat; trying costs a third of the
    write). Returns the rows written; no parts is a `ValueError`."""
    import pyarrow.parquet as pq

    rows = 0
    with _atomic(path) as tmp:
        writer = None
        try:
            for part in parts:
                table = validate(part, contract, "<output>").to_arrow()
                if writer is None:
                    schema = table.schema.with_metadata({**(table.schema.metadata or {}),
                                                         **(metadata or {})})
                    writer = pq.ParquetWriter(str(tmp), schema, compression="zstd",
                                              write_page_checksum=True,
                                              use_dictionary=_text_columns(schema) or False)
                writer.write_table(table.cast(schema))
                rows += table.num_rows
        finally:
            if writer is not None:
                writer.close()
        if writer is None:
            raise ValueError("no parts to write")
    return rows


def write_parquet_atomic(df: pl.DataFrame, path: str | Path,
                         metadata: dict[str, str] | None = None,
                         check: Callable[[], None] | None = None) -> None:
    """Write `df` to `path` whole or not at all (`_atomic`). `check` (the value checks) runs
    while pyarrow writes, which frees the GIL: on the other core, so the checks cost no time
    of their own; if it raises, the file is never seen."""
    with _atomic(path) as tmp:
        if check is None:
            write_parquet(df, str(tmp), metadata)
            return
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(1) as pool:  # (leaving it waits for the writer)
            writing = pool.submit(write_parquet, df, str(tmp), metadata)
            check()
            writing.result()


def write_bytes_atomic(data: bytes, path: str | Path) -> None:
    """Atomic write of an arbitrary file (JSON, PNG, HTML) beside Parquet outputs."""
    with _atomic(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
