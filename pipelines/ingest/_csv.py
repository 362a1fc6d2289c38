"""CSV reader: one log per file, columns picked and typed by the mapping, parsed by polars.

The fast path is a single typed `polars.read_csv` of only the mapped columns. When polars
refuses a value, the offending column is re-read as text to find the exact line, so a bad
file costs a second pass but a good one never pays for diagnostics. Rows are reported as
line numbers in the file (the header is line 1).
"""

from __future__ import annotations

import csv
import gzip
import io

import polars as pl

from pipelines.errors import InputError
from pipelines.ingest._source import Raw, Source
from pipelines.ingest.mapping import Mapping

_NUMERIC = ("t", "x", "y", "heading", "speed", "vx", "vy", "qx", "qy", "qz", "qw", "lane")


def header(source: Source) -> list[str]:
    """The column names on the first line; an empty file is an `InputError`."""
    if source.data is not None:
        first = source.data.split(b"\n", 1)[0]
        if source.data[:2] == b"\x1f\x8b":
            first = gzip.decompress(source.data).split(b"\n", 1)[0]
    else:
        opener = gzip.open if source.path.endswith(".gz") else open
        try:
            with opener(source.path, "rb") as fh:
                first = fh.readline()
        except (OSError, EOFError) as exc:
            raise InputError(f"cannot read CSV ({exc})", file=source.label) from None
    text = first.decode("utf-8-sig", errors="replace").strip("\r\n")
    if not text.strip():
        raise InputError("empty file: no header line", file=source.label)
    return [c.strip() for c in next(csv.reader([text]))]


def read_csv(source: Source, mapping: Mapping) -> Raw:
    """Read the mapped columns of one CSV log into a `Raw` table in source units."""
    columns = header(source)
    present = set(columns)
    fields = {}
    for name, col in mapping.fields.items():
        if col in present:
            fields[name] = col
        elif name not in mapping.optional:
            raise InputError(f"missing column '{col}' (mapped to {name}); the file has: "
                             f"{', '.join(columns)}", file=source.label, column=col)
    extra = [c for c in mapping.csv_columns() if c not in mapping.fields.values()]
    for col in extra:
        if col not in present:
            raise InputError(f"missing column '{col}'; the file has: {', '.join(columns)}",
                             file=source.label, column=col)
    wanted = list(dict.fromkeys([*fields.values(), *extra]))
    types = {col: pl.String() for col in wanted}
    for name, col in fields.items():
        if name in _NUMERIC:
            types[col] = pl.Float64()
    src = io.BytesIO(source.data) if source.data is not None else source.path
    try:
        df = pl.read_csv(src, columns=wanted, schema_overrides=types)
    except pl.exceptions.NoDataError:
        raise InputError("empty file", file=source.label) from None
    except (pl.exceptions.ComputeError, pl.exceptions.InvalidOperationError) as exc:
        raise _diagnose(source, types, exc) from None
    if df.height == 0:
        raise InputError("no data rows below the header", file=source.label)

    out = {name: df.get_column(col) for name, col in fields.items()}
    if "agent_id" not in out:
        out["agent_id"] = pl.Series("agent_id", ["0"] * df.height)
    if mapping.ego.select == "column":
        out["is_ego"] = _parse_bool(df.get_column(mapping.ego.column), source)
    frame = pl.DataFrame([s.alias(name) for name, s in out.items()])
    log_id = _per_log(df, mapping.log_id, source, "log_id")
    driver_id = _per_log(df, mapping.driver_id, source, "driver_id")
    return Raw(frame=frame, label=source.label, log_id=log_id, driver_id=driver_id,
               fields=frozenset(out), row_base=2,
               t_unit=mapping.time_unit)


def _parse_bool(col: pl.Series, source: Source) -> pl.Series:
    text = col.str.strip_chars().str.to_lowercase()
    truthy = text.is_in(["true", "1", "yes", "t", "y"])
    falsy = text.is_in(["false", "0", "no", "f", "n"])
    bad = ~(truthy | falsy) | text.is_null()
    if bad.any():
        row = int(bad.arg_true()[0])
        raise InputError(f"is_ego value {col[row]!r} is not true/false", file=source.label,
                         row=row + 2, column=col.name)
    return truthy


def _per_log(df: pl.DataFrame, ref, source: Source, what: str) -> str | None:
    if ref.kind == "column":
        values = df.get_column(ref.arg).drop_nulls().unique(maintain_order=True)
        if values.len() == 0:
            if what == "driver_id":
                return None
            raise InputError(f"{what} column is empty", file=source.label, column=ref.arg)
        if values.len() > 1:
            row = int((df.get_column(ref.arg) != values[0]).arg_true()[0])
            raise InputError(f"one file must hold one log, but {what} changes from "
                             f"{values[0]!r} to {values[1]!r}", file=source.label,
                             row=row + 2, column=ref.arg)
        return values[0]
    return source.resolve_ref(ref)


def _diagnose(source: Source, types: dict, exc: Exception) -> InputError:
    """Find the first line whose value polars could not parse, re-reading columns as text."""
    src = io.BytesIO(source.data) if source.data is not None else source.path
    numeric = [c for c, t in types.items() if t == pl.Float64()]
    try:
        text = pl.read_csv(src, columns=numeric, infer_schema=False)
    except Exception:  # the file is malformed beyond one value (ragged lines, bad quoting)  # noqa: BLE001
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return InputError(f"unreadable CSV: {first}", file=source.label)
    for col in numeric:
        s = text.get_column(col).str.strip_chars()
        parsed = s.cast(pl.Float64, strict=False)
        bad = parsed.is_null() & s.is_not_null() & (s != "")
        if bad.any():
            row = int(bad.arg_true()[0])
            return InputError(f"non-numeric value {s[row]!r}", file=source.label, row=row + 2,
                              column=col)
    first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return InputError(f"unreadable CSV: {first}", file=source.label)
