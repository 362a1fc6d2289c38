"""Columnar decoding of a batch of JSON MCAP messages through polars' NDJSON reader.

Per-message `json.loads` plus a Python getter per field costs about twice the MCAP record
parsing itself. A batch of one topic's payloads joined by newlines is NDJSON, which polars
parses natively; the mapped field paths then become struct-field expressions. Anything this
path cannot reproduce exactly (a payload with a raw newline, a missing or null field, a value
of an unexpected type) raises `Fallback`, and the caller decodes that batch message by message,
which also gives the precise error and byte offset.
"""

from __future__ import annotations

import io

import polars as pl

from pipelines.ingest.mapping import TIME_UNITS, Mapping, Topic

_STR_FIELDS = ("agent_id", "blinker")
_SEC = ("sec", "seconds")
_NSEC = ("nanosec", "nsec", "nanos")


class Fallback(Exception):
    """This batch needs the per-message path."""


def frame(payloads: list[bytes], log_times: list[int], publish_times: list[int],
          offsets: list[int], topic: Topic, mapping: Mapping, names: list[str]) -> pl.DataFrame:
    """The rows the per-message handler would build: `t` (ns), `names`..., `_loc`."""
    if any(b"\n" in p for p in payloads):
        raise Fallback
    try:
        df = pl.read_ndjson(io.BytesIO(b"\n".join(payloads)), infer_schema_length=None)
    except pl.exceptions.PolarsError as exc:
        raise Fallback from exc
    if df.height != len(payloads):
        raise Fallback
    base = df.with_columns(pl.Series("_lt", log_times, dtype=pl.Int64),
                           pl.Series("_pt", publish_times, dtype=pl.Int64),
                           pl.Series("_loc", offsets, dtype=pl.Int64))
    t = _time(base, topic.fields["t"], mapping)
    base = base.with_columns(t.alias("_t"))
    if topic.role == "objects":
        if topic.list:
            items = _column(base.schema, topic.list)
            base = base.select("_t", "_loc", items.alias("_obj"))
            if not isinstance(base.schema["_obj"], pl.List):
                raise Fallback
            base = base.explode("_obj").drop_nulls("_obj")
            item_schema = {"_obj": base.schema["_obj"]}
            exprs = {n: _column(item_schema, topic.fields[n], root="_obj") for n in names}
        else:
            raise Fallback
    else:
        exprs = {n: _column(base.schema, topic.fields[n]) for n in names}
    try:
        out = base.select(pl.col("_t").alias("t"), *[e.alias(n) for n, e in exprs.items()],
                          pl.col("_loc"))
    except pl.exceptions.PolarsError as exc:
        raise Fallback from exc
    return _typed(out, names)


def _column(schema, path: str, root: str | None = None) -> pl.Expr:
    """`a.b.c` as a struct-field expression, checked against the inferred schema."""
    keys = path.split(".")
    if root is not None:
        keys = [root, *keys]
    dtype = schema.get(keys[0]) if hasattr(schema, "get") else None
    if dtype is None:
        raise Fallback
    expr = pl.col(keys[0])
    for k in keys[1:]:
        if not isinstance(dtype, pl.Struct):
            raise Fallback
        fields = {f.name: f.dtype for f in dtype.fields}
        if k not in fields:
            raise Fallback
        expr, dtype = expr.struct.field(k), fields[k]
    return expr


def _time(df: pl.DataFrame, path: str, mapping: Mapping) -> pl.Expr:
    if path == "@log_time":
        return pl.col("_lt")
    if path == "@publish_time":
        return pl.col("_pt")
    expr = _column(df.schema, path)
    dtype = df.select(expr).to_series().dtype
    if mapping.time_unit == "ros":
        if not isinstance(dtype, pl.Struct):
            raise Fallback
        names = {f.name: f.dtype for f in dtype.fields}
        sec = next((k for k in _SEC if k in names), None)
        nsec = next((k for k in _NSEC if k in names), None)
        if sec is None or not names[sec].is_integer() or \
                (nsec is not None and not names[nsec].is_integer()):
            raise Fallback
        total = expr.struct.field(sec).cast(pl.Int64) * 1_000_000_000
        return total + (expr.struct.field(nsec).cast(pl.Int64) if nsec else 0)
    if not dtype.is_numeric():
        raise Fallback
    scale = (1.0 / mapping.rate_hz if mapping.time_unit == "frame"
             else TIME_UNITS[mapping.time_unit]) * 1e9
    return (expr.cast(pl.Float64) * scale).round().cast(pl.Int64)


def _typed(out: pl.DataFrame, names: list[str]) -> pl.DataFrame:
    """Cast like the per-message path, refusing what it would treat differently."""
    if out.null_count().row(0) != (0,) * out.width:
        raise Fallback  # a missing field, or an explicit null: let the exact path decide
    casts = []
    for n in names:
        dtype = out.schema[n]
        if n in _STR_FIELDS:
            if not (dtype == pl.String or dtype.is_integer()):
                raise Fallback
            casts.append(pl.col(n).cast(pl.String))
        else:
            if not (dtype.is_integer() or dtype.is_float()):
                raise Fallback
            casts.append(pl.col(n).cast(pl.Float64))
    return out.with_columns(casts) if casts else out
