"""CSV reader: one log per file, columns picked and typed by the mapping, parsed by polars.

The fast path is a single typed `polars.read_csv` of only the mapped columns. When polars
refuses a value, the offending column is re-read as text to find the exact line, so a bad
file costs a second pass but a good one never pays for diagnostics. Rows are reported as
line numbers in the file (the header is line 1).
"""

from __future__ import annotations

import codecs
import csv
import io
import re

import polars as pl

from pipelines import config
from pipelines.errors import InputError
from pipelines.ingest._inflate import Inflated, is_gzip
from pipelines.ingest._show import show, show_list
from pipelines.ingest._source import MCAP_MAGIC, Raw, Source
from pipelines.ingest.mapping import Mapping

_NUMERIC = ("t", "x", "y", "heading", "speed", "vx", "vy", "qx", "qy", "qz", "qw", "lane")


MAX_HEADER = 1 << 20  # bytes of a header line
MAX_RECORD = 64 << 20  # bytes of one record in the chunked reader
_BINARY = re.compile(r"[\x00-\x08\x0e-\x1f]")


def budget_mb() -> float:
    return float(config.defaults()["ingest"]["max_decompressed_mb"])


def open_csv(source: Source, budget: float | None = None):
    """A binary stream of the CSV text of a file source, inflated under the budget if gzip."""
    fh = open(source.path, "rb")
    if is_gzip(source.path):
        return Inflated(fh, source.label, budget_mb() if budget is None else budget)
    return fh


def header(source: Source) -> list[str]:
    """The column names on the first line; an empty file, a header of binary bytes or one
    longer than `MAX_HEADER` is an `InputError`."""
    try:
        if source.data is not None:
            if is_gzip(None, source.data):
                with Inflated(io.BytesIO(source.data), source.label, budget_mb()) as fh:
                    first = fh.readline(MAX_HEADER + 1)
            else:
                end = source.data.find(b"\n", 0, MAX_HEADER + 1)
                first = source.data[: end if end >= 0 else MAX_HEADER + 1]
        elif source.path is None:  # stdin, streamed: its header line was read ahead
            first = source.head.split(b"\n", 1)[0][: MAX_HEADER + 1]
        else:
            with open_csv(source) as fh:
                first = fh.readline(MAX_HEADER + 1)
    except OSError as exc:
        raise InputError(f"cannot read CSV ({exc.strerror or exc})", file=source.label) from None
    if len(first) > MAX_HEADER:
        raise InputError(f"the header line is longer than {MAX_HEADER >> 20} MiB: not a CSV "
                         f"of driving data", file=source.label, row=1)
    if first.startswith(MCAP_MAGIC[:5]):
        raise InputError("this is an MCAP file, not a CSV: give it an MCAP mapping (or "
                         "--mapping auto)", file=source.label, offset=0)
    text = first.decode("utf-8-sig", errors="backslashreplace").strip("\r\n")
    if not text.strip():
        raise InputError("empty file: no header line", file=source.label, row=1)
    if _BINARY.search(text):
        raise InputError(f"the header line holds binary bytes ({show(first, 40, ascii=True)}): "
                         f"not a text "
                         f"CSV (another format, or a damaged file?)", file=source.label, row=1)
    try:
        first.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"the header line is not UTF-8 text "
                         f"({show(first[exc.start:exc.start + 4], ascii=True)} at byte offset "
                         f"{exc.start}); save the file as UTF-8", file=source.label,
                         row=1) from None
    try:
        names = next(csv.reader([text]))
    except csv.Error as exc:
        raise InputError(f"unreadable header line ({exc})", file=source.label, row=1) from None
    return [c.strip() for c in names]


def check_last_line(tail: bytes, columns: int, line: int, label: str) -> None:
    """A file that ends inside a line (no final line break) and whose last line has fewer
    fields than the header was cut short; polars would keep the row with nulls."""
    if not tail or tail.endswith(b"\n"):
        return
    last = tail.rsplit(b"\n", 1)[-1].decode("utf-8", errors="replace").rstrip("\r")
    try:
        fields = next(csv.reader([last]), [])
    except csv.Error:
        return
    if 0 < len(fields) < columns:
        raise InputError(f"the last line is cut short: {len(fields)} of {columns} fields "
                         f"and no line end (a truncated file?)", file=label, row=line)
    # `...,none,` with no line end where the line before ends in a value: the cut fell just
    # after the last comma, and polars would keep the row with its last field null
    before = tail.rsplit(b"\n", 2)
    if len(fields) == columns and fields[-1] == "" and len(before) == 3:
        try:
            prev = next(csv.reader([before[1].decode("utf-8", errors="replace").rstrip("\r")]),
                        [])
        except csv.Error:
            return
        if len(prev) == columns and prev[-1] != "":
            raise InputError("the last line ends in an empty field and no line end, where the "
                             "line before holds a value (a truncated file?)", file=label,
                             row=line)


class _Plan:
    """Which columns to read and how to type them, from the header and the mapping."""

    def __init__(self, source: Source, mapping: Mapping):
        columns = header(source)
        self.columns = len(columns)
        present = set(columns)
        fields = {}
        for name, col in mapping.fields.items():
            if col in present:
                fields[name] = col
            elif name not in mapping.optional:
                raise InputError(f"missing column {show(col)} (mapped to {name}); the file "
                                 f"has: {show_list(columns)}", file=source.label, row=1,
                                 column=col)
        extra = [c for c in mapping.csv_columns() if c not in mapping.fields.values()]
        for col in extra:
            if col not in present:
                raise InputError(f"missing column {show(col)}; the file has: "
                                 f"{show_list(columns)}", file=source.label, row=1, column=col)
        for col in [*fields.values(), *extra]:
            at = [i + 1 for i, c in enumerate(columns) if c == col]
            if len(at) > 1:
                raise InputError(f"column {show(col)} appears {len(at)} times in the header "
                                 f"(fields {', '.join(map(str, at))}); which one is meant is "
                                 f"unclear: rename or remove the others", file=source.label,
                                 row=1, column=col)
        self.fields = fields
        self.driver = mapping.driver_id.arg if mapping.driver_id.kind == "column" else None
        self.wanted = list(dict.fromkeys([*fields.values(), *extra]))
        self.types = {col: pl.String() for col in self.wanted}
        for name, col in fields.items():
            if name in _NUMERIC:
                self.types[col] = pl.Float64()
        if self.driver is not None and self.driver not in fields.values():
            # a driver id repeats on every row of its agent: as categories it is read,
            # sorted and spilled as integers, not strings (frames.finish makes it a string)
            self.types[self.driver] = pl.Categorical()

    def parse(self, src, source: Source, row_base: int = 2, byte_base: int = 0
              ) -> pl.DataFrame:
        """`src` parsed with the plan's types; its line 2 is the file's line `row_base`, its
        byte b the file's byte `b + byte_base` (a chunk of a large file is parsed with the
        header put before it)."""
        try:
            return pl.read_csv(src, columns=self.wanted, schema_overrides=self.types)
        except pl.exceptions.NoDataError:
            raise InputError("empty file", file=source.label) from None
        except (pl.exceptions.ComputeError, pl.exceptions.InvalidOperationError) as exc:
            if isinstance(src, io.BytesIO):
                src.seek(0)
            raise _diagnose(src, source, self.types, exc, row_base, byte_base) from None

    def frame(self, df: pl.DataFrame, ego: pl.Series | None) -> pl.DataFrame:
        """The mapped fields under their frame names; `ego` is the parsed is_ego column (when
        the mapping takes the ego from a column); a `column:` driver id is read row by row."""
        out = {name: df.get_column(col) for name, col in self.fields.items()}
        if "agent_id" not in out:
            out["agent_id"] = pl.Series("agent_id", ["0"] * df.height)
        if ego is not None:
            out["is_ego"] = ego
        if self.driver is not None:
            out["driver_id"] = df.get_column(self.driver)
        return pl.DataFrame([s.alias(name) for name, s in out.items()])


def read_csv(source: Source, mapping: Mapping) -> Raw:
    """Read the mapped columns of one CSV log into a `Raw` table in source units."""
    plan = _Plan(source, mapping)
    src = io.BytesIO(source.data) if source.data is not None else source.path
    df = plan.parse(src, source)
    if df.height == 0:
        raise InputError("no data rows below the header", file=source.label, row=2)
    check_last_line(_tail(source), plan.columns, df.height + 1, source.label)
    check_field_counts(lambda: _stream(source), plan.columns, source.label)
    ego = None
    if mapping.ego.select == "column":
        col = df.get_column(mapping.ego.column)
        ego, bad = _flags(col)
        if bad is not None:
            raise _bool_error(col, bad, source, 2)
    frame = plan.frame(df, ego)
    log_id = _per_log(df, mapping.log_id, source, "log_id")
    driver_id = None if plan.driver is not None else source.resolve_ref(mapping.driver_id)
    return Raw(frame=frame, label=source.label, log_id=log_id, driver_id=driver_id,
               fields=frozenset(frame.columns), row_base=2,
               t_unit=mapping.time_unit)


def _stream(source: Source):
    return io.BytesIO(source.data) if source.data is not None else open_csv(source)


def check_field_counts(stream, columns: int, label: str) -> None:
    """Refuse a line with more or fewer fields than the header (polars fills a short line
    with nulls). Commas and line ends are counted first, in C; only when the counts do not
    add up (a ragged line, a quoted comma, a blank line) are the lines parsed one by one.
    `stream()` opens the text anew (its first line is the header, row 1)."""
    commas = breaks = 0
    last = b"\n"
    with stream() as fh:
        while block := fh.read(1 << 24):
            commas += block.count(b",")
            breaks += block.count(b"\n")
            last = block[-1:]
    lines = breaks + (last != b"\n")
    if commas == (columns - 1) * lines:
        return
    found = first_ragged(stream, columns)
    if found is not None:
        line, fields = found
        raise InputError(_ragged_words(fields, columns), file=label, row=line)


def first_ragged(stream, columns: int) -> tuple[int, int] | None:
    """(line, fields) of the first record whose field count is not `columns`, fields -1 for
    a quote that is never closed and -2 for a field beyond the csv module's limit; None when
    every record fits."""
    with stream() as fh:
        text = io.StringIO(fh.read().decode("utf-8-sig", errors="replace"), newline="")
    reader = csv.reader(text, strict=True)
    start = 1
    try:
        for fields in reader:
            if fields and len(fields) != columns:
                return start, len(fields)
            start = reader.line_num + 1
    except csv.Error as exc:
        return start, -2 if "field larger" in str(exc) else -1
    return None


def _ragged_words(fields: int, columns: int) -> str:
    if fields == -2:
        return f"a field longer than {csv.field_size_limit()} characters: not driving data"
    if fields == -1:
        return "a quoted field is never closed"
    return f"{fields} fields where the header has {columns}"


def _tail(source: Source, size: int = 1 << 16) -> bytes:
    """The last bytes of a (plain) CSV source."""
    if source.data is not None:
        return source.data[-size:]
    with open(source.path, "rb") as fh:
        fh.seek(0, 2)
        fh.seek(max(0, fh.tell() - size))
        return fh.read()


class CsvChunks:
    """A large CSV log as `Raw` tables of about `chunk_bytes` each, in file order.

    The file is cut at line ends outside quotes and each piece is parsed with the header by
    the same typed `read_csv` as a whole file, so values, rows and errors are the same. Errors
    that the whole-file path finds after parsing (is_ego values, a log id that changes) are
    noted in `facts` with their position, to be raised in the whole-file order; a value polars
    cannot parse stops the read at once, as it does for a whole file. After iteration,
    `log_id` and `driver_id` hold the per-log values.
    """

    def __init__(self, source: Source, mapping: Mapping, chunk_bytes: int, facts,
                 stream=None):
        self.source, self.mapping, self.facts = source, mapping, facts
        self.stream = stream  # instead of opening the file (stdin)
        self.plan = _Plan(source, mapping)
        self.chunk_bytes = max(1, int(chunk_bytes))
        self.log_id = self.driver_id = None
        self.rows = 0

    def __iter__(self):
        source, mapping = self.source, self.mapping
        per_log = _trackers(source, mapping, self.facts)
        try:
            fh = self.stream if self.stream is not None else open_csv(source)
            head = fh.readline(MAX_HEADER + 1)
        except OSError as exc:
            raise InputError(f"cannot read CSV ({exc.strerror or exc})",
                             file=source.label) from None
        tail = b""
        consumed = len(head)  # bytes of the file before the next piece
        with fh:
            carry = b""
            while True:
                try:
                    more = fh.read(self.chunk_bytes)
                except OSError as exc:
                    raise InputError(f"cannot read CSV ({exc.strerror or exc})",
                                     file=source.label) from None
                buf = carry + more
                if not more:
                    cut = len(buf)
                else:
                    cut = _record_end(buf)
                    if cut == 0:  # one record longer than a chunk: read on
                        if len(buf) > MAX_RECORD:
                            raise InputError(f"a line longer than {MAX_RECORD >> 20} MiB: not "
                                             f"a CSV of driving data", file=source.label,
                                             row=self.rows + 2)
                        carry = buf
                        continue
                piece, carry = buf[:cut], buf[cut:]
                if piece and not piece.isspace():
                    tail = piece[-(1 << 16):]
                    yield self._chunk(head, piece, per_log, consumed)
                consumed += len(piece)
                if not more:
                    break
        if self.rows == 0:
            raise InputError("no data rows below the header", file=source.label, row=2)
        check_last_line(tail, self.plan.columns, self.rows + 1, source.label)
        if self.stream is None:  # stdin cannot be read twice
            check_field_counts(lambda: open_csv(source), self.plan.columns, source.label)
        self.log_id = per_log["log_id"].value()
        self.driver_id = per_log["driver_id"].value()

    def _chunk(self, head: bytes, piece: bytes, per_log: dict, at: int) -> Raw:
        df = self.plan.parse(io.BytesIO(head + piece), self.source, row_base=2 + self.rows,
                             byte_base=at - len(head))
        return self._raw(df, per_log)

    def _raw(self, df: pl.DataFrame, per_log: dict) -> Raw:
        """One parsed piece (rows from line `self.rows + 2` on) checked and made a `Raw`."""
        source, mapping = self.source, self.mapping
        start = self.rows
        self.rows += df.height
        ego = None
        if mapping.ego.select == "column":
            col = df.get_column(mapping.ego.column)
            ego, bad = _flags(col)
            if bad is not None:
                self.facts.note("is_ego", start + bad, _bool_error(col, bad, source, 2 + start))
        for tracker in per_log.values():
            tracker.add(df, start)
        frame = self.plan.frame(df, ego).with_columns(
            pl.int_range(start, start + df.height, dtype=pl.Int64).alias("_ord"))
        return Raw(frame=frame, label=source.label, log_id=None, driver_id=None,
                   fields=frozenset(frame.columns) - {"_ord"}, row_base=2 + start,
                   t_unit=mapping.time_unit)


class Refused(Exception):
    """The streaming reader met something polars would not parse; the byte-chunk reader
    (`CsvChunks`) reads the file again and reports it exactly."""


class CsvBatches(CsvChunks):
    """`CsvChunks` with polars' streaming CSV reader doing the cutting and parsing.

    Cutting the file in Python costs several copies of every byte (read, join, slice, prefix
    the header); the streaming reader parses the same typed columns from the file directly, on
    its own threads, while the batch before is checked. It gives the same rows and values as
    the byte chunks (the same parser and options); a file it refuses is handed to
    `CsvChunks` (`Refused`), so errors are found and reported only there. Batches hold
    about `chunk_bytes` of CSV, estimated from the line length at the top of the file.
    """

    def __iter__(self):
        source, plan = self.source, self.plan
        per_log = _trackers(source, self.mapping, self.facts)
        try:
            lines = pl.scan_csv(source.path, schema_overrides=plan.types).select(plan.wanted)
            for df in lines.collect_batches(chunk_size=self._batch_rows()):
                if df.height:  # a batch comes in morsels; every step is cheaper on one piece
                    yield self._raw(df.rechunk(), per_log)
        except pl.exceptions.PolarsError as exc:
            raise Refused(str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                          ) from None
        if self.rows == 0:
            raise InputError("no data rows below the header", file=source.label, row=2)
        check_last_line(_tail(source), plan.columns, self.rows + 1, source.label)
        check_field_counts(lambda: open_csv(source), plan.columns, source.label)
        self.log_id = per_log["log_id"].value()
        self.driver_id = per_log["driver_id"].value()

    def _batch_rows(self) -> int:
        with open(self.source.path, "rb") as fh:
            top = fh.read(1 << 20)
        line = len(top) / max(1, top.count(b"\n"))
        return max(1, int(self.chunk_bytes / line))


def _record_end(buf: bytes) -> int:
    """Index just past the last line end in `buf` that is not inside a quoted field
    (`buf` starts at a record boundary; quotes inside fields are doubled, so a line end is
    outside every field when an even number of quotes precede it); 0 if there is none."""
    pos = buf.rfind(b"\n")
    if pos < 0 or b'"' not in buf:
        return pos + 1
    quotes = buf.count(b'"', 0, pos)
    while quotes % 2:
        prev = buf.rfind(b"\n", 0, pos)
        if prev < 0:
            return 0
        quotes -= buf.count(b'"', prev, pos)
        pos = prev
    return pos + 1


def _trackers(source: Source, mapping: Mapping, facts) -> dict:
    """The per-log values to track chunk by chunk; a `column:` driver id is read per row."""
    refs = {"log_id": mapping.log_id, "driver_id": mapping.driver_id}
    if mapping.driver_id.kind == "column":
        refs["driver_id"] = None
    return {what: _PerLog(ref, source, what, facts) for what, ref in refs.items()}


class _PerLog:
    """A per-log value (log id, driver id) read from a column chunk by chunk, refusing a
    column that changes, as `_per_log` does for a whole file."""

    def __init__(self, ref, source: Source, what: str, facts):
        self.ref, self.source, self.what, self.facts = ref, source, what, facts
        self.first = None

    def add(self, df: pl.DataFrame, start: int) -> None:
        if self.ref is None or self.ref.kind != "column":
            return
        col = df.get_column(self.ref.arg)
        if self.first is None:
            values = col.drop_nulls()
            if values.len() == 0:
                return
            self.first = values[0]
        differs = (col != self.first).arg_true()
        if differs.len():
            row = int(differs[0])
            self.facts.note(self.what, start + row, InputError(
                f"one file must hold one log, but {self.what} changes from {show(self.first)} to "
                f"{show(col[row])}", file=self.source.label, row=start + row + 2,
                column=self.ref.arg))

    def value(self) -> str | None:
        if self.ref is None:
            return None
        if self.ref.kind != "column":
            return self.source.resolve_ref(self.ref)
        if self.first is None and self.what != "driver_id":
            self.facts.note(self.what, -1, InputError(
                f"{self.what} column is empty", file=self.source.label, column=self.ref.arg))
        return self.first


_TRUE = ["true", "1", "yes", "t", "y"]
_FALSE = ["false", "0", "no", "f", "n"]


def _flags(col: pl.Series) -> tuple[pl.Series, int | None]:
    """(the is_ego column as booleans, the first value that is not true/false, or None)."""
    exact = col == "true"
    if (exact | (col == "false")).all():  # the usual spelling: no need to normalise text
        return exact, None
    text = col.str.strip_chars().str.to_lowercase()
    bad = ~text.is_in(_TRUE + _FALSE) | text.is_null()
    return text.is_in(_TRUE), (int(bad.arg_true()[0]) if bad.any() else None)


def _bool_error(col: pl.Series, i: int, source: Source, row_base: int) -> InputError:
    return InputError(f"is_ego value {show(col[i])} is not true/false", file=source.label,
                      row=i + row_base, column=col.name)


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
                             f"{show(values[0])} to {show(values[1])}", file=source.label,
                             row=row + 2, column=ref.arg)
        return values[0]
    return source.resolve_ref(ref)


def _diagnose(src, source: Source, types: dict, exc: Exception, row_base: int = 2,
              byte_base: int = 0) -> InputError:
    """Find the first line whose value polars could not parse, re-reading columns as text."""
    if "utf-8" in str(exc).lower():
        found = _bad_utf8(src)
        if found is not None:
            line, offset, bad = found
            return InputError(f"not UTF-8 text ({show(bad, ascii=True)} at byte offset "
                              f"{offset + byte_base}); save the file as UTF-8",
                              file=source.label,
                              row=line + row_base - 2)
    numeric = [c for c, t in types.items() if t == pl.Float64()]
    try:
        text = pl.read_csv(src, columns=numeric, infer_schema=False)
    except Exception:  # the file is malformed beyond one value (ragged lines, bad quoting)  # noqa: BLE001
        return _ragged_error(src, source, exc, row_base)
    for col in numeric:
        s = text.get_column(col).str.strip_chars()
        parsed = s.cast(pl.Float64, strict=False)
        bad = parsed.is_null() & s.is_not_null() & (s != "")
        if bad.any():
            row = int(bad.arg_true()[0])
            return InputError(f"non-numeric value {show(s[row])}", file=source.label,
                              row=row + row_base, column=col)
    return _ragged_error(src, source, exc, row_base)


def _ragged_error(src, source: Source, exc: Exception, row_base: int) -> InputError:
    """The line of a malformed file (too many fields, an open quote), with polars' words."""
    if isinstance(src, io.BytesIO):
        data = src.getvalue()
        stream = lambda: io.BytesIO(data)  # noqa: E731
    else:
        stream = lambda: open(src, "rb")  # noqa: E731
    columns = len(header(source))
    found = first_ragged(stream, columns)
    if found is None:
        return InputError(f"unreadable CSV: {_first(exc)}", file=source.label)
    line, fields = found
    return InputError(_ragged_words(fields, columns), file=source.label,
                      row=line + row_base - 2)


def _bad_utf8(src) -> tuple[int, int, bytes] | None:
    """(line, byte offset, the bytes) of the first invalid UTF-8 in a CSV path or buffer."""
    fh = open(src, "rb") if isinstance(src, str) else src
    decoder = codecs.getincrementaldecoder("utf-8")()
    offset = lines = 0
    try:
        fh.seek(0)
        while block := fh.read(1 << 20):
            try:
                decoder.decode(block)
            except UnicodeDecodeError as exc:
                at = exc.start - len(decoder.getstate()[0])  # bytes held from the block before
                lines += block.count(b"\n", 0, max(at, 0))
                return lines + 1, offset + at, block[max(at, 0):max(at, 0) + 4]
            lines += block.count(b"\n")
            offset += len(block)
    finally:
        if isinstance(src, str):
            fh.close()
    return None


def _first(exc: Exception) -> str:
    """The first line of a reader's error, shortened (it may quote the file)."""
    first = str(exc).splitlines()[0] if str(exc).strip() else type(exc).__name__
    return first if len(first) <= 160 else first[:160] + "..."
