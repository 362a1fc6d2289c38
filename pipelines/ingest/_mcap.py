"""MCAP reader: streams records once, decodes only the mapped topics, builds columns in chunks.

One sequential pass with `mcap.stream_reader.StreamReader` serves files and pipes alike
(stdin is never seekable), keeps memory to one chunk of decoded rows at a time, and lets a
counting stream name the byte offset of whatever is truncated or corrupt. Decoders plug in
through mcap's `DecoderFactory`: JSON here, ROS 2 CDR and protobuf from their packages.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import polars as pl
from mcap.decoder import DecoderFactory
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from pipelines.errors import InputError
from pipelines.ingest import _json_batch, _json_typed, _mcap_records
from pipelines.ingest._show import show, show_list
from pipelines.ingest._source import Raw, Source
from pipelines.ingest.mapping import TIME_UNITS, Mapping, Topic

CHUNK_ROWS = 65536
JSON_BATCH = 8192  # messages of one JSON channel decoded together (see _json_batch)
_STR_FIELDS = ("agent_id", "blinker")


class JsonDecoderFactory(DecoderFactory):
    """`message_encoding == "json"`: the payload is one UTF-8 JSON document."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def _factories() -> list[DecoderFactory]:
    from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2Factory

    return [JsonDecoderFactory(), Ros2Factory(), ProtobufFactory()]


class _Counting:
    """A stream wrapper that knows how many bytes were consumed (for error offsets)."""

    def __init__(self, stream):
        self._stream = stream
        self.n = 0

    def read(self, size: int = -1) -> bytes:
        data = self._stream.read(size)
        self.n += len(data)
        return data


# ---------------------------------------------------------------------------------------------
# field access


def _getter(path: str) -> Callable[[Any], Any]:
    keys = tuple(path.split("."))

    def get(msg):
        for k in keys:
            msg = msg[k] if type(msg) is dict else getattr(msg, k)
        return msg

    return get


def _stamp_ns(value: Any) -> int:
    """A ROS/Foxglove/protobuf time struct (`sec`+`nanosec`, `sec`+`nsec`, `seconds`+`nanos`)."""
    if type(value) is dict:
        sec = value.get("sec", value.get("seconds"))
        nsec = value.get("nanosec", value.get("nsec", value.get("nanos", 0)))
    else:
        sec = getattr(value, "sec", None)
        if sec is None:
            sec = getattr(value, "seconds", None)
        nsec = getattr(value, "nanosec", None)
        if nsec is None:
            nsec = getattr(value, "nsec", getattr(value, "nanos", 0))
    if sec is None:
        raise TypeError(f"not a time struct (sec/nanosec): {value!r}"[:120])
    return int(sec) * 1_000_000_000 + int(nsec)


def _time_getter(path: str, mapping: Mapping) -> Callable[[Any, Message], int]:
    if path == "@log_time":
        return lambda msg, rec: rec.log_time
    if path == "@publish_time":
        return lambda msg, rec: rec.publish_time
    get = _getter(path)
    if mapping.time_unit == "ros":
        return lambda msg, rec: _stamp_ns(get(msg))
    scale = (1.0 / mapping.rate_hz if mapping.time_unit == "frame"
             else TIME_UNITS[mapping.time_unit]) * 1e9
    return lambda msg, rec: round(float(get(msg)) * scale)


def _agent_id(value: Any) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, (bytes, bytearray)):
        return value.hex()
    if hasattr(value, "uuid"):
        value = value.uuid
    if isinstance(value, (list, tuple)) or hasattr(value, "__len__") and not isinstance(value,
                                                                                        dict):
        try:
            return bytes(int(v) & 0xFF for v in value).hex()
        except (TypeError, ValueError):
            pass
    return str(value)


def _string(value: Any) -> str | None:
    return None if value is None else str(value)


class _Columns:
    """Rows of one topic role, flushed to a polars frame every `CHUNK_ROWS` rows."""

    def __init__(self, names: list[str]):
        self.names = names
        self.rows: list[tuple] = []
        self.parts: list[pl.DataFrame] = []
        self.count = 0
        self.limit = CHUNK_ROWS

    def flush(self, label: str) -> None:
        if not self.rows:
            return
        cols = list(zip(*self.rows))
        series = []
        for name, values in zip(self.names, cols):
            if name == "t" or name == "_loc":
                dtype = pl.Int64()
            elif name in _STR_FIELDS:
                dtype = pl.String()
            else:
                dtype = pl.Float64()
            try:
                series.append(pl.Series(name, values, dtype=dtype, strict=True))
            except (TypeError, ValueError, pl.exceptions.PolarsError):
                bad = next(i for i, v in enumerate(values) if v is not None and
                           not isinstance(v, (int, float)))
                raise InputError(f"non-numeric value {show(values[bad])}", file=label,
                                 offset=cols[-1][bad], column=name) from None
        self.parts.append(pl.DataFrame(series))
        self.count += len(self.rows)
        self.rows.clear()  # in place: the message handler holds this very list

    def frame(self, label: str) -> pl.DataFrame | None:
        self.flush(label)
        if not self.parts:
            return None
        return pl.concat(self.parts) if len(self.parts) > 1 else self.parts[0]


def _handler(topic: Topic, mapping: Mapping, cols: _Columns, label: str):
    """A function(decoded, record, offset) appending the rows one message yields."""
    t_get = _time_getter(topic.fields["t"], mapping)
    names = [n for n in topic.fields if n != "t"]
    getters = []
    for n in names:
        g = _getter(topic.fields[n])
        if n == "agent_id":
            getters.append(lambda m, g=g: _agent_id(g(m)))
        elif n == "blinker":
            getters.append(lambda m, g=g: _string(g(m)))
        else:
            getters.append(g)
    cols.names = ["t", *names, "_loc"]
    rows = cols.rows

    if topic.role == "objects":
        list_get = _getter(topic.list) if topic.list else (lambda m: m)

        def handle(msg, rec, where):
            t = t_get(msg, rec)
            for obj in list_get(msg):
                rows.append((t, *[g(obj) for g in getters], where))
    else:
        def handle(msg, rec, where):
            rows.append((t_get(msg, rec), *[g(msg) for g in getters], where))

    return handle


# ---------------------------------------------------------------------------------------------
# reading


def read_mcap(source: Source, mapping: Mapping) -> Raw:
    """Stream one MCAP log into a `Raw` table (t in integer nanoseconds)."""
    reader = McapPieces(source, mapping)
    pieces = list(reader)
    roles = {role: [p[role] for p in pieces if p.get(role) is not None]
             for role in mapping.topics}
    whole = {role: (pl.concat(parts) if len(parts) > 1 else parts[0]) if parts else None
             for role, parts in roles.items()}
    return reader.raw(whole)


class McapPieces:
    """One MCAP log, read once in record order, as pieces of about `chunk_rows` rows.

    Each piece maps a topic role (ego, objects, signal) to the rows its messages gave since
    the last piece; concatenated, the pieces are exactly what a whole-log read builds. After
    iteration, `raw(piece)` makes a `Raw` of a piece (or of the whole log) with the per-log
    values found on the way (metadata records, topics).
    """

    def __init__(self, source: Source, mapping: Mapping, chunk_rows: int | None = None,
                 fast: bool = False):
        self.source, self.mapping = source, mapping
        self.fast = fast and source.path is not None
        self.chunk_rows = chunk_rows
        self.metadata: dict[str, dict[str, str]] = {}
        self.pieces = 0
        self._seq = dict.fromkeys(mapping.topics, 0)

    def __iter__(self):
        source, mapping = self.source, self.mapping
        label = source.label
        flush_rows = CHUNK_ROWS if self.chunk_rows is None else max(1, min(CHUNK_ROWS,
                                                                           self.chunk_rows))
        json_batch = JSON_BATCH if self.chunk_rows is None else max(1, min(JSON_BATCH,
                                                                           self.chunk_rows))
        by_topic = {t.topic: t for t in mapping.topics.values()}
        builders = {role: _Columns([]) for role in mapping.topics}
        for b in builders.values():
            b.limit = flush_rows
        handlers = {role: _handler(t, mapping, builders[role], label)
                    for role, t in mapping.topics.items()}
        factories = _factories()
        schemas: dict[int, Schema] = {}
        channels: dict[int, tuple] = {}
        all_topics: dict[str, str] = {}
        metadata = self.metadata
        if self.fast:
            fh = open(source.path, "rb")  # noqa: SIM115 - closed below, also on early exit
            reading = _mcap_records.records(fh)
        else:
            fh = source.open()
            reading = _library_records(fh, label)
        try:
            for rec, where in reading:
                kind = type(rec)
                if kind is tuple:
                    entry = channels.get(rec[0])
                    if entry is None:
                        continue
                    if entry[4] is not None:  # JSON: decoded a batch at a time, in columns
                        batch = entry[4]
                        batch.append((rec[3], rec[1], rec[2], where))
                        if len(batch) >= json_batch:
                            _drain(entry, label, mapping)
                            if self._full(builders):
                                yield self._take(builders)
                        continue
                    _one_message(entry, rec[3], _Stamp(rec[1], rec[2]), where, label)
                    if self.chunk_rows is not None and not entry[3].rows and \
                            self._full(builders):  # just flushed
                        yield self._take(builders)
                elif kind is Channel:
                    all_topics[rec.topic] = rec.message_encoding
                    spec = by_topic.get(rec.topic)
                    # a channel is repeated in the summary section: keep its pending batch
                    if spec is not None and rec.id not in channels:
                        channels[rec.id] = (_decoder(rec, schemas, factories, label, where),
                                            handlers[spec.role], rec.topic,
                                            builders[spec.role],
                                            [] if rec.message_encoding == "json" else None,
                                            spec)
                elif kind is Schema:
                    schemas[rec.id] = rec
                elif kind is Metadata:
                    metadata[rec.name] = dict(rec.metadata)
        finally:
            if source.path is not None:
                fh.close()

        for entry in channels.values():
            if entry[4]:
                _drain(entry, label, mapping)
        for role, spec in mapping.topics.items():
            if spec.topic not in all_topics and spec.required:
                have = show_list(sorted(all_topics)) or "none"
                raise InputError(f"topic '{spec.topic}' ({role}) is not in the file; its "
                                 f"topics: {have}", file=label)
        for b in builders.values():
            b.flush(label)
        total = sum(b.count for role, b in builders.items() if role != "signal")
        if not total:
            raise InputError("no messages on the mapped topics ("
                             f"{', '.join(t.topic for t in mapping.topics.values())})",
                             file=label)
        if any(b.parts for b in builders.values()):
            yield self._take(builders)

    def _full(self, builders) -> bool:
        return self.chunk_rows is not None and \
            sum(sum(p.height for p in b.parts) for b in builders.values()) >= self.chunk_rows

    def _take(self, builders) -> dict:
        """The rows flushed since the last piece, per role."""
        piece = {}
        for role, b in builders.items():
            parts, b.parts = b.parts, []
            if parts:
                piece[role] = pl.concat(parts) if len(parts) > 1 else parts[0]
        self.pieces += 1
        return piece

    def raw(self, piece: dict, numbered: bool = False) -> Raw:
        """A `Raw` of `piece`: ego rows, then object rows, as a whole-log read orders them.
        `numbered` adds `_ord`, each row's position in that whole-log order (ego rows first,
        objects after 2**40), so chunks can be compared with the whole."""
        mapping, label = self.mapping, self.source.label
        parts = []
        for role, rank in (("ego", 0), ("objects", 1)):
            part = piece.get(role)
            if part is None:
                continue
            extra = [pl.lit(role == "ego").alias("_ego_topic")]
            if role == "ego":
                extra.insert(0, pl.lit(mapping.ego.agent_id).alias("agent_id"))
            if mapping.ego.select == "topic":
                extra.append(pl.lit(role == "ego").alias("is_ego"))
            part = part.with_columns(extra)
            if numbered:
                start = self._seq[role]
                self._seq[role] = start + part.height
                part = part.with_columns(pl.int_range(start, start + part.height,
                                                      dtype=pl.Int64).add(rank << 40)
                                         .alias("_ord"))
            parts.append(part)
        frame = (pl.concat(parts, how="diagonal") if len(parts) > 1 else parts[0]) if parts \
            else None
        signal = piece.get("signal")
        if numbered and signal is not None:
            start = self._seq["signal"]
            self._seq["signal"] = start + signal.height
            signal = signal.with_columns(pl.int_range(start, start + signal.height,
                                                      dtype=pl.Int64).alias("_ord"))
        fields = set(frame.columns) - {"_loc", "_ord"} if frame is not None else set()
        if signal is not None:
            fields.add("blinker")
        if numbered:  # a chunk: the metadata records may come later in the file
            log_id = driver_id = None
        else:
            log_id = self.source.resolve_ref(mapping.log_id, self.metadata)
            driver_id = self.source.resolve_ref(mapping.driver_id, self.metadata)
        return Raw(frame=frame, label=label, log_id=log_id, driver_id=driver_id,
                   fields=frozenset(fields), signal=signal, t_unit="ns")


def _library_records(fh, label: str):
    """`(record, offset)` from the mcap library's `StreamReader` (files and pipes alike), with
    messages as `(channel_id, log_time, publish_time, data)`; damaged data is an `InputError`
    naming the offset of the record that could not be read (or where a truncated file ends)."""
    stream = _Counting(fh)
    records = StreamReader(stream, validate_crcs=True).records
    where = before = 0
    while True:
        before = stream.n
        try:
            rec = next(records)
        except StopIteration:
            return
        except Exception as exc:  # mcap, zstd, lz4 and struct raise many kinds for damaged data  # noqa: BLE001
            what = "truncated" if type(exc).__name__ == "EndOfFile" else "corrupt"
            raise InputError(f"{what} MCAP ({type(exc).__name__}: "
                             f"{_first(exc) or 'no detail'})", file=label,
                             offset=before if what == "corrupt" else stream.n) from None
        if stream.n != before:
            where = before
        if type(rec) is Message:
            yield (rec.channel_id, rec.log_time, rec.publish_time, rec.data), where
        else:
            yield rec, where


class _Stamp:
    """The record times a handler may read (`@log_time`, `@publish_time`) for a batched message."""

    __slots__ = ("log_time", "publish_time")

    def __init__(self, log_time: int, publish_time: int):
        self.log_time, self.publish_time = log_time, publish_time


def _one_message(entry, data: bytes, rec, where: int, label: str) -> None:
    """Decode one message and append its rows; the exact path, with exact errors."""
    decode, handle, topic, role_rows = entry[:4]
    try:
        msg = decode(data)
    except Exception as exc:  # noqa: BLE001
        raise InputError(f"topic {topic}: cannot decode message "
                         f"({type(exc).__name__}: {_first(exc)})", file=label,
                         offset=where) from None
    try:
        handle(msg, rec, where)
    except (KeyError, AttributeError, IndexError) as exc:
        what = f"lacks field {_first(exc)}" if isinstance(exc, KeyError) else \
            f"does not have the mapped shape ({type(exc).__name__}: {_first(exc)})"
        raise InputError(f"topic {topic}: message {what}; check the mapping's field paths",
                         file=label, offset=where) from None
    except (TypeError, ValueError) as exc:
        raise InputError(f"topic {topic}: bad value ({_first(exc)})", file=label,
                         offset=where) from None
    if len(role_rows.rows) >= role_rows.limit:
        role_rows.flush(label)


def _drain(entry, label: str, mapping: Mapping) -> None:
    """Turn a channel's pending JSON messages into rows: in columns, or one by one."""
    batch, spec, role_rows = entry[4], entry[5], entry[3]
    pending = list(batch)
    batch.clear()
    names = role_rows.names[1:-1]
    try:
        data, log_t, pub_t, where = map(list, zip(*pending))
        if _json_typed.available():
            df = _json_typed.frame(data, log_t, pub_t, where, spec, mapping, names)
        else:
            df = _json_batch.frame(data, log_t, pub_t, where, spec, mapping, names)
    except (_json_batch.Fallback, _json_typed.Refused):
        for data, log_t, pub_t, where in pending:
            _one_message(entry, data, _Stamp(log_t, pub_t), where, label)
        return
    role_rows.flush(label)
    role_rows.parts.append(df.select(role_rows.names))
    role_rows.count += df.height


def _decoder(channel: Channel, schemas, factories, label: str, where: int):
    schema = schemas.get(channel.schema_id)
    for factory in factories:
        try:
            decode = factory.decoder_for(channel.message_encoding, schema)
        except Exception as exc:  # noqa: BLE001
            raise InputError(f"topic {channel.topic}: unusable schema "
                             f"{show(getattr(schema, 'name', '?'))} ({_first(exc)})", file=label,
                             offset=where) from None
        if decode is not None:
            return decode
    enc = getattr(schema, "encoding", "none")
    raise InputError(f"topic {channel.topic}: unknown message encoding "
                     f"{show(channel.message_encoding)} (schema encoding {show(enc)}); ers "
                     f"reads json, cdr (ROS 2 ros2msg) and protobuf", file=label, offset=where)


def _first(exc: BaseException) -> str:
    """The first line of a library's error, shortened (it may quote the data)."""
    text = str(exc)
    first = text.splitlines()[0] if text.strip() else ""
    return first if len(first) <= 160 else first[:160] + "..."
