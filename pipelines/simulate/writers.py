"""CSV and MCAP renderings of a session, and the JSON Schemas of the MCAP messages.

Both formats are built in memory and written atomically. Numbers are rendered with fixed
decimals (3, heading 4) by integer arithmetic in polars, so outputs are byte-identical across
runs and platforms and stay small.
"""

from __future__ import annotations

import io
import json

import polars as pl

from pipelines import __version__
from pipelines.simulate.session import Session

#: MCAP stamps are this Unix time (s) plus the log's t; CSV t stays relative to log start.
EPOCH_S = 1_700_000_000
CSV_COLUMNS = ["log_id", "driver_id", "agent_id", "is_ego", "t", "x", "y", "heading", "speed",
               "blinker", "lane"]
TOPICS = {"/ego/state": "ers.EgoState", "/ego/turn_signal": "ers.TurnSignal",
          "/traffic/objects": "ers.TrackedObjects"}

_STAMP = {
    "type": "object",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nanosec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "required": ["sec", "nanosec"],
    "additionalProperties": False,
}
_POSE = {
    "x": {"type": "number", "description": "m, world frame, +x along the road"},
    "y": {"type": "number", "description": "m, world frame, +y to the left"},
    "heading": {"type": "number", "description": "rad, counter-clockwise from +x"},
    "speed": {"type": "number", "minimum": 0, "description": "m/s"},
    "lane": {"type": "integer", "minimum": 0, "description": "0 = rightmost lane"},
}


def _schema(title: str, description: str, properties: dict, required: list[str]) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "description": description, "type": "object", "properties": properties,
            "required": required, "additionalProperties": False}


SCHEMAS = {
    "ers.EgoState": _schema(
        "ers.EgoState", "Pose and speed of the subject's (ego) vehicle.",
        {"stamp": _STAMP, **_POSE}, ["stamp", *_POSE]),
    "ers.TurnSignal": _schema(
        "ers.TurnSignal", "The ego's turn signal, published at every ego state.",
        {"stamp": _STAMP, "state": {"type": "string", "enum": ["none", "left", "right"]}},
        ["stamp", "state"]),
    "ers.TrackedObjects": _schema(
        "ers.TrackedObjects", "Every traffic vehicle at one instant.",
        {"stamp": _STAMP, "objects": {"type": "array", "items": {
            "type": "object", "properties": {"id": {"type": "string"}, **_POSE},
            "required": ["id", *_POSE], "additionalProperties": False}}},
        ["stamp", "objects"]),
}


def _fixed(name: str, decimals: int) -> pl.Expr:
    """`name` as text with exactly `decimals` decimals, never "-0.000"."""
    scale = 10**decimals
    n = (pl.col(name) * scale).round(0).cast(pl.Int64)
    sign = pl.when(n < 0).then(pl.lit("-")).otherwise(pl.lit(""))
    mag = n.abs()
    return pl.concat_str([sign, (mag // scale).cast(pl.String), pl.lit("."),
                          (mag % scale).cast(pl.String).str.zfill(decimals)])


def _texts(frames: pl.DataFrame) -> pl.DataFrame:
    return frames.with_columns(
        _fixed("t", 3).alias("t_s"), _fixed("x", 3).alias("x_s"), _fixed("y", 3).alias("y_s"),
        _fixed("heading", 4).alias("heading_s"), _fixed("speed", 3).alias("speed_s"),
    )


def session_csv(session: Session) -> bytes:
    """The session as CSV with exactly the frames columns, sorted by t then agent_id."""
    df = _texts(session.frames).select(
        pl.lit(session.log_id).alias("log_id"), pl.lit(session.driver_id).alias("driver_id"),
        "agent_id", "is_ego", pl.col("t_s").alias("t"), pl.col("x_s").alias("x"),
        pl.col("y_s").alias("y"), pl.col("heading_s").alias("heading"),
        pl.col("speed_s").alias("speed"), "blinker", "lane",
    )
    buf = io.BytesIO()
    df.write_csv(buf, include_header=True, null_value="", quote_style="necessary")
    return buf.getvalue()


def session_mcap(session: Session, seed: int) -> bytes:
    """The session as an MCAP file: JSON messages, JSON Schemas, zstd chunks, a session record."""
    from mcap.writer import CompressionType, Writer

    df = _texts(session.frames).with_columns(
        (pl.lit(EPOCH_S * 10**9, pl.Int64)
         + (pl.col("step").cast(pl.Float64) * (1e9 / session.rate_hz)).round(0).cast(pl.Int64)
         ).alias("ns"))
    df = df.with_columns(
        pl.concat_str([pl.lit('{"sec":'), (pl.col("ns") // 10**9).cast(pl.String),
                       pl.lit(',"nanosec":'), (pl.col("ns") % 10**9).cast(pl.String),
                       pl.lit("}")]).alias("stamp"),
        pl.concat_str([pl.lit('"x":'), "x_s", pl.lit(',"y":'), "y_s", pl.lit(',"heading":'),
                       "heading_s", pl.lit(',"speed":'), "speed_s", pl.lit(',"lane":'),
                       pl.col("lane").cast(pl.String)]).alias("pose"),
    )
    ego = df.filter(pl.col("is_ego")).select(
        "ns", "stamp",
        pl.concat_str([pl.lit('{"stamp":'), "stamp", pl.lit(","), "pose", pl.lit("}")])
        .alias("state"),
        pl.concat_str([pl.lit('{"stamp":'), "stamp", pl.lit(',"state":"'), "blinker",
                       pl.lit('"}')]).alias("signal"),
    )
    traffic = (
        df.filter(~pl.col("is_ego"))
        .select("ns", pl.concat_str([pl.lit('{"id":"'), "agent_id", pl.lit('",'), "pose",
                                     pl.lit("}")]).alias("obj"))
        .group_by("ns", maintain_order=True).agg(pl.col("obj").str.join(","))
    )
    steps = ego.join(traffic, on="ns", how="left").sort("ns").with_columns(
        pl.concat_str([pl.lit('{"stamp":'), "stamp", pl.lit(',"objects":['),
                       pl.col("obj").fill_null(""), pl.lit("]}")]).alias("objects"))

    buf = io.BytesIO()
    writer = Writer(buf, compression=CompressionType.ZSTD)
    writer.start(profile="", library=f"ers {__version__}")
    channels = {}
    for topic, name in TOPICS.items():
        schema_id = writer.register_schema(
            name=name, encoding="jsonschema",
            data=json.dumps(SCHEMAS[name], separators=(",", ":")).encode())
        channels[topic] = writer.register_channel(topic=topic, message_encoding="json",
                                                  schema_id=schema_id)
    writer.add_metadata("session", {"log_id": session.log_id, "driver_id": session.driver_id,
                                    "simulator": "ers", "seed": str(seed)})
    state_ch, signal_ch, objects_ch = (channels[t] for t in TOPICS)
    add = writer.add_message
    for seq, (ns, state, signal, objects) in enumerate(
            steps.select("ns", "state", "signal", "objects").iter_rows()):
        add(state_ch, ns, state.encode(), ns, seq)
        add(signal_ch, ns, signal.encode(), ns, seq)
        add(objects_ch, ns, objects.encode(), ns, seq)
    writer.finish()
    return buf.getvalue()
