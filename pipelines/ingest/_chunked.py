"""Ingest of a log too large to hold whole: an external sort by agent, in bounded memory.

Pass 1 reads the log in chunks in source order. Each chunk is checked exactly as the whole
log would be (`frames.scan` notes the first error of each kind with its position), and spilled
grouped by agent (stably, so an agent's rows keep their source order) together with each
row's position in the whole log (`_ord`): kept in memory up to `hold_mb`, beyond that written
to Parquet. The errors are then raised in the order the whole-log path raises them.

Pass 2 cuts the sorted agent ids into contiguous ranges of at most `bucket_rows` rows; a
range's rows are one contiguous slice of every spilled chunk, read agent by agent so that the
bucket is already in output order. Each bucket is transformed by the same `frames` functions
with the whole log's parameters (time origin, lane count) and appended to the output in agent
order, so the file equals the whole-log one. An agent larger than a bucket is finished a
bucket at a time when nothing in `finish` looks at its neighbouring rows (`_in_pieces`), and
held whole otherwise. Memory is bounded by a chunk, `hold_mb`, a bucket, such an agent, and
on MCAP the signal topic (joined to the ego), which is held whole.
"""

from __future__ import annotations

import bisect
import contextlib
import os
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import polars as pl

from pipelines import contracts
from pipelines.errors import InputError
from pipelines.ingest import frames
from pipelines.ingest._source import Raw
from pipelines.ingest.mapping import Mapping

SPILL_ROW_GROUP = 65536
MAX_PIECES = 2048  # a bucket read agent by agent from at most this many slices of chunks
WRITE_ROWS = 262144  # rows converted to Arrow and written at a time (one row group)
_READER_KEYS = ["is_ego", "log_id", "driver_id"]


class _Spill:
    """Pass 1's spilled chunks: for each, its file and its agents with their row offsets.

    A chunk's rows are spilled grouped by agent, without the agent id itself (the offsets say
    whose rows are where, and a string column is the dearest to reorder, write and read back),
    as uncompressed Parquet: the files live for one ingest, and compressing them costs more
    time than the disk they save.
    """

    def __init__(self, folder: Path, hold_bytes: int = 0):
        self.folder = folder
        self.hold_bytes = hold_bytes  # chunks are kept in memory while they fit in this
        self.held = 0
        self.chunks: list[tuple[Path | pl.DataFrame, list[str], list[int]]] = []
        self.pending = None  # the write of the chunk before, on its own thread
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ers-spill")
        self.signals: list[Path] = []
        self.schema: dict[str, pl.DataType] = {}  # every chunk's columns, as the whole has

    def add(self, raw: Raw) -> None:
        k = len(self.chunks) + len(self.signals)
        if raw.frame is not None and raw.frame.height:
            for name, dtype in raw.frame.schema.items():
                self.schema.setdefault(name, dtype)
            agent = raw.frame.get_column("agent_id")
            names = agent.unique().sort()
            key = agent.cast(pl.Enum(names)).to_physical().to_numpy()
            df = raw.frame.drop("agent_id")
            if not np.all(key[1:] >= key[:-1]):  # stable: source order within an agent
                df = df.rechunk()[np.argsort(key, kind="stable")]
            agents = names.to_list()
            ends = np.cumsum(np.bincount(key, minlength=len(agents))).tolist()
            size = df.estimated_size()
            if self.held + size <= self.hold_bytes:
                self.held += size
                self.chunks.append((df, agents, [0, *ends]))
            else:  # written while the next chunk is read and checked
                path = self.folder / f"f{k}.parquet"
                self.done()
                self.pending = self.pool.submit(
                    df.write_parquet, path, compression="uncompressed",
                    row_group_size=SPILL_ROW_GROUP, statistics=False)
                self.chunks.append((path, agents, [0, *ends]))
        if raw.signal is not None and raw.signal.height:
            path = self.folder / f"s{k}.parquet"
            raw.signal.write_parquet(path, compression="uncompressed", statistics=False)
            self.signals.append(path)

    def done(self) -> None:
        """Wait for the last chunk's write (its errors are raised here)."""
        if self.pending is not None:
            pending, self.pending = self.pending, None
            pending.result()

    def close(self) -> None:
        with contextlib.suppress(Exception):  # after a failure: that failure is raised
            self.done()
        self.pool.shutdown()
        shutil.rmtree(self.folder, ignore_errors=True)

    def rows(self, lo: str, hi: str) -> pl.DataFrame:
        """Every spilled row of the agents from `lo` to `hi`, grouped by agent in id order,
        each agent's rows in source order (chunk after chunk).

        Read agent by agent, the bucket is already in the order `frames.finish` sorts it
        into, which then has nothing to reorder; a log of many agents spread over many chunks
        would need too many small reads, and is read chunk by chunk (and sorted there).
        """
        spans = []  # (chunk, first agent index, last + 1) of each chunk holding the range
        for c, (_, agents, _) in enumerate(self.chunks):
            a, b = bisect.bisect_left(agents, lo), bisect.bisect_right(agents, hi)
            if b > a:
                spans.append((c, a, b))
        pieces = sum(b - a for _, a, b in spans)
        parts = []
        if pieces <= MAX_PIECES:
            by_agent: dict[str, list] = {}
            for c, a, b in spans:
                path, agents, offsets = self.chunks[c]
                for i in range(a, b):
                    by_agent.setdefault(agents[i], []).append(
                        (path, offsets[i], offsets[i + 1] - offsets[i]))
            for agent in sorted(by_agent):
                for path, start, n in by_agent[agent]:
                    parts.append(_lazy(path).slice(start, n)
                                 .with_columns(pl.lit(agent, pl.String).alias("agent_id")))
        else:
            for c, a, b in spans:
                path, agents, offsets = self.chunks[c]
                counts = np.diff(offsets[a:b + 1])
                ids = pl.Series("agent_id", agents[a:b], pl.String).gather(
                    np.repeat(np.arange(b - a), counts))
                parts.append(_lazy(path).slice(offsets[a], offsets[b] - offsets[a])
                             .with_columns(pl.lit(ids)))
        df = pl.concat(parts, how="diagonal").collect()
        return df.select(pl.col(c) if c in df.columns else pl.lit(None, t).alias(c)
                         for c, t in self.schema.items())

    def pieces(self, agent: str, rows: int, columns: list[str] | None = None):
        """One agent's rows in source order, as tables of at most `rows` rows (of `columns`;
        default all, with the agent id)."""
        slices = []  # (chunk, start, length) of the agent in each chunk holding it
        for chunk, agents, offsets in self.chunks:
            i = bisect.bisect_left(agents, agent)
            if i < len(agents) and agents[i] == agent:
                slices.append((chunk, offsets[i], offsets[i + 1] - offsets[i]))
        want = [c for c in (columns or self.schema) if c != "agent_id"]
        parts, held = [], 0
        for chunk, start, n in slices:
            while n:
                take = min(n, rows - held)
                parts.append(_lazy(chunk).slice(start, take))
                start, n, held = start + take, n - take, held + take
                if held == rows:
                    yield self._piece(parts, agent, want, columns)
                    parts, held = [], 0
        if parts:
            yield self._piece(parts, agent, want, columns)

    def _piece(self, parts, agent, want, columns) -> pl.DataFrame:
        df = pl.concat(parts, how="diagonal").collect()
        df = df.select(pl.col(c) if c in df.columns else pl.lit(None, self.schema[c]).alias(c)
                       for c in want)
        if columns is None or "agent_id" in columns:
            df = df.with_columns(pl.lit(agent, pl.String).alias("agent_id"))
        return df

    def signal(self, whole: bool) -> pl.DataFrame:
        """The signal topic's rows in source order (or none of them, with their columns)."""
        if not whole:
            return pl.scan_parquet(self.signals[0]).head(0).collect()
        return pl.concat([pl.scan_parquet(p) for p in self.signals]).collect()


def _lazy(chunk: Path | pl.DataFrame) -> pl.LazyFrame:
    return chunk.lazy() if isinstance(chunk, pl.DataFrame) else pl.scan_parquet(chunk)


def buckets(agents: dict[str, int], bucket_rows: int) -> list[tuple[str, str]]:
    """Contiguous ranges of the sorted agent ids holding at most `bucket_rows` rows each
    (an agent with more rows is a bucket of its own)."""
    out, lo, hi, n = [], None, None, 0
    for agent in sorted(agents):
        rows = agents[agent]
        if lo is not None and n + rows > bucket_rows:
            out.append((lo, hi))
            lo, n = None, 0
        if lo is None:
            lo = agent
        hi, n = agent, n + rows
    if lo is not None:
        out.append((lo, hi))
    return out


def normalise_chunked(chunks, mapping: Mapping, *, backwards_tolerance: float, facts,
                      tail, dest: Path, work: Path, bucket_rows: int,
                      hold_mb: float = 0, accept_motion: bool = False) -> dict:
    """Write the frames of the log behind `chunks` (an iterable of `Raw` tables in source
    order, each with `_ord`) to `dest`; return its stats like `frames.normalise`.

    `facts` is filled by pass 1 (the CSV reader notes its own errors there too); `tail()`
    gives, after the chunks are read, a `Raw` (no frame) with the log's label, ids and units.
    Sorted chunks are kept in memory while they fit in `hold_mb`, the rest go to disk.
    """
    spill = _Spill(Path(tempfile.mkdtemp(prefix=".spill-", dir=work)), int(hold_mb * 1e6))
    try:
        for raw in chunks:
            frames.scan(raw, mapping, facts)
            spill.add(raw)
        spill.done()
        log = tail()
        facts.raise_first(_READER_KEYS)
        try:
            frames.check_log(log, mapping, facts, facts.columns)
            later = None
        except InputError as exc:  # raised after the time check, as the whole-log path does
            later = exc
        check = frames.motion_check(spill.schema, mapping, accept_motion)
        return _pass2(spill, log, mapping, facts, backwards_tolerance, dest, bucket_rows, later,
                      check)
    finally:
        spill.close()


def _pass2(spill: _Spill, log: Raw, mapping: Mapping, facts, tolerance: float, dest: Path,
           bucket_rows: int, later: InputError | None, check=None) -> dict:
    ego = mapping.ego.agent_id if spill.signals else None
    behind_total, first_bad, parts = 0, None, []
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    os.close(fd)
    out = _Frames(tmp, frames.metadata(frames.stats_of(log, mapping, [], facts)))
    try:
        for lo, hi in buckets(facts.agents, bucket_rows):
            if lo == hi and facts.agents[lo] > bucket_rows and _in_pieces(spill, lo, mapping,
                                                                          bucket_rows):
                sig = None if ego is None else spill.signal(whole=lo == ego)
                write = first_bad is None and later is None
                stats, bad = _agent_in_pieces(spill, lo, sig, log, mapping, facts, bucket_rows,
                                              tolerance, out if write else None, check)
                behind_total += stats["sorted_out_of_order"]
                if bad is not None and (first_bad is None or bad[0][0] < first_bad[0][0]):
                    first_bad = bad
                if write and first_bad is None:
                    parts.append(stats)
                continue
            sig = None
            if ego is not None:  # the signal joins the ego's rows; others get no blinker
                sig = spill.signal(whole=lo <= ego <= hi)
            # each step takes the only reference to its input (`box.pop()`), so a bucket is
            # held once, not once per step
            box = [spill.rows(lo, hi)]
            df = frames.prepare(box.pop(), sig, log, mapping, facts)
            del sig
            behind, bad = frames.time_order(df, tolerance)
            behind_total += behind
            if bad is not None and (first_bad is None or bad[0] < first_bad[0][0]):
                first_bad = (bad, _where(df, bad, log))
            if first_bad is not None or later is not None:
                continue
            box = [df]
            del df
            done, duplicates = frames.finish(box.pop(), behind, log, mapping)
            done = contracts.validate(done, contracts.FRAMES, "<output>")
            parts.append(frames.part_stats(done, duplicates, behind))
            if check is not None:
                check.add(done)
            out.append(done, wait=done.height > bucket_rows)  # a large agent: not two held
            del done
        if behind_total and first_bad is not None:
            raise frames.backwards_error(first_bad[0], log.label, tolerance, first_bad[1])
        if later is not None:
            raise later
        motion = check.verdict(log.label, mapping) if check is not None else None
        if motion is not None:
            raise motion
        if not out.close():
            raise InputError("no data rows", file=log.label)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, dest)
    finally:
        out.abandon()
        Path(tmp).unlink(missing_ok=True)
    return frames.stats_of(log, mapping, parts, facts)


def _where(df: pl.DataFrame, bad: tuple, log: Raw) -> dict:
    """Where `time_order`'s first bad row of `df` is in the source (byte offset or line)."""
    if "_loc" in df.columns:
        return {"offset": int(df.get_column("_loc")[bad[3]])}
    return {"row": bad[0] + (log.row_base or 2)}


def _in_pieces(spill: _Spill, agent: str, mapping: Mapping, rows: int) -> bool:
    """Whether an agent larger than a bucket may be finished `rows` at a time, giving what it
    gives whole: its rows all come from one topic, and `finish` derives nothing from
    neighbouring rows (heading and speed are given on every row, blinkers are not derived).
    Only the columns that decide it are read."""
    checks = frames.row_by_row(spill.schema, mapping)
    if checks is None:
        return False
    need = [c for c in spill.schema if c in _PIECE_COLUMNS]
    for df in spill.pieces(agent, rows, need):
        if "_ego_topic" in df.columns and df.get_column("_ego_topic").n_unique() > 1:
            return False
        if any(df.select(checks).row(0)):
            return False
    return True


_PIECE_COLUMNS = {"_ego_topic", "heading", "speed", "qx", "qy", "qz", "qw", "vx", "vy"}


def _agent_in_pieces(spill: _Spill, agent: str, sig, log: Raw, mapping: Mapping, facts,
                     rows: int, tolerance: float, out: _Frames | None, check=None
                     ) -> tuple[dict, tuple | None]:
    """Check one agent `rows` at a time and (into `out`, unless None) finish and append it:
    memory holds a piece, not the agent. Returns its stats as one part and its first row
    behind by more than `tolerance` (with where it is), as `time_order` would find them.

    The sort is a merge over pieces: unless a row is behind by more than `tolerance` (an
    error, and then nothing is written), no later row is earlier than the latest time so far
    minus `tolerance`, so the rows before that are final and are finished; the others are
    carried into the next piece and sorted with it (stably: equal times keep source order).
    """
    stats = {"rows": 0, "agents": 1, "duration_s": 0.0, "dropped_duplicates": 0,
             "sorted_out_of_order": 0}
    latest = last = carry = first_bad = None

    def emit(df: pl.DataFrame) -> None:
        nonlocal last
        if last is not None:  # a run of equal times across pieces keeps only its first row
            repeat = int((df.get_column("t") == last).sum())  # sorted: a leading run
            stats["dropped_duplicates"] += repeat
            df = df.slice(repeat)
        if not df.height:
            return
        last = df.get_column("t")[-1]
        done, duplicates = frames.finish(df, 0, log, mapping)
        del df
        done = contracts.validate(done, contracts.FRAMES, "<output>")
        part = frames.part_stats(done, duplicates, 0)
        stats["rows"] += part["rows"]
        stats["dropped_duplicates"] += part["dropped_duplicates"]
        stats["duration_s"] = max(stats["duration_s"], part["duration_s"])
        if check is not None:
            check.add(done)
        out.append(done)

    for raw in spill.pieces(agent, rows):
        df = frames.prepare(raw, sig, log, mapping, facts)
        del raw
        behind, bad = frames.time_order(df, tolerance, latest)
        stats["sorted_out_of_order"] += behind
        if bad is not None and first_bad is None:  # pieces come in source order
            first_bad = (bad, _where(df, bad, log))
        top = df.get_column("t").max()
        latest = top if latest is None else max(latest, top)
        if out is None or first_bad is not None:
            continue  # checked only: the run fails, or writes nothing
        if carry is not None:
            df = pl.concat([carry, df], how="diagonal_relaxed")
        if not df.get_column("t").is_sorted():
            df = df.sort("t", maintain_order=True)
        final = int(df.get_column("t").search_sorted(latest - tolerance, side="left"))
        carry = df.slice(final)
        emit(df.slice(0, final))
        del df
    if out is not None and first_bad is None and carry is not None:
        emit(carry)
    return stats, first_bad


class _Frames:
    """The output file, appended bucket by bucket on a thread of its own.

    Compressing and writing a bucket takes about as long as reading and transforming the
    next one, and both release the GIL, so on two cores they overlap. One bucket at most is
    in flight: `append` waits for the one before, and with `wait` for its own write (a bucket
    of one agent larger than `bucket_rows` is not held twice).
    """

    def __init__(self, path: str, metadata: dict[str, str]):
        self.path, self.metadata = path, metadata
        self.writer = None
        self.pending = None
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ers-frames")

    def append(self, df: pl.DataFrame, wait: bool = False) -> None:
        self._wait()
        self.pending = self.pool.submit(self._write, df)
        if wait:
            self._wait()

    def _write(self, df: pl.DataFrame) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        for start in range(0, df.height, WRITE_ROWS):  # Arrow copies strings: a slice
            table = df.slice(start, WRITE_ROWS).to_arrow()
            if self.writer is None:
                schema = table.schema.with_metadata(self.metadata)
                strings = [f.name for f in schema if f.type in (pa.string(), pa.large_string())]
                self.writer = pq.ParquetWriter(self.path, schema, compression="zstd",
                                               use_dictionary=strings,
                                               write_page_checksum=True)
            self.writer.write_table(table)  # schema metadata aside, the same schema

    def _wait(self) -> None:
        if self.pending is not None:
            pending, self.pending = self.pending, None
            pending.result()

    def close(self) -> bool:
        """Finish the file; False if nothing was written."""
        self._wait()
        if self.writer is None:
            return False
        self.writer.close()
        self.writer = None
        return True

    def abandon(self) -> None:
        # after a failure: the error that stopped the run is the one to raise, not the write's
        with contextlib.suppress(Exception):
            self._wait()
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        self.pool.shutdown()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
