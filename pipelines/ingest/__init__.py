"""`ingest`: driving logs (CSV, MCAP) in, one frames Parquet file per log out.

Every log is first written to a staging folder beside the output folder; only when the run
succeeds (every log, or with `on_error="skip"` every log that could be read) does a complete
new folder replace the old one in one atomic exchange (`pipelines.outputs`), so a reader (or
another job) sees the old logs or the new ones, never a mix. Files of the previous ingest
(listed in its manifest) are not carried over; anything else in the folder is, and a folder
of other files is refused unless `force`. A failing run with `on_error="fail"` leaves the
folder exactly as it was.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import itertools
import logging
import os
import shutil
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import polars as pl

from pipelines import config, contracts, outputs
from pipelines.errors import InputError, UsageError
from pipelines.executor import Executor, Outcome, tasks
from pipelines.ingest import frames
from pipelines.ingest._inflate import Inflated, is_gzip
from pipelines.ingest._show import one_line, show_list
from pipelines.ingest._source import (MCAP_MAGIC, Prefixed, Source, describe_ignored,
                                      resolve_inputs)
from pipelines.ingest.mapping import Mapping, load_mapping, preset_names

__all__ = ["choose_mapping", "ingest", "load_mapping", "preset_names"]

log = logging.getLogger("ers")

AUTO_PRESETS = {"csv": "sim-csv", "mcap": "sim-mcap"}
GZ_WHOLE_BYTES = 64_000_000  # a gzip CSV inflating to more is read in chunks, whatever stream_mb


def ingest(inputs: list[str], out_dir, *, mapping: str = "auto", fmt: str = "auto",
           on_error: str = "fail", jobs: int = 1, executor: str = "local",
           scheduler: str | None = None,
           progress: Callable[[int, int], None] | None = None,
           backwards_tolerance: float | None = None, prefer: str | None = None,
           stream_mb: float | None = None, chunk_mb: float | None = None,
           chunk_rows: int | None = None, bucket_rows: int | None = None,
           hold_mb: float | None = None, accept_motion: bool | None = None,
           max_decompressed_mb: float | None = None, force: bool = False) -> dict:
    """Ingest every log behind `inputs` into `out_dir/<log_id>.parquet`; return a summary.

    `inputs` are files, folders (recursive), globs or `-` (stdin). `mapping` is a preset name,
    a mapping file, or `auto` (the preset whose columns or topics fit each file).
    `on_error="skip"` writes the logs that can be read and lists the others under `skipped`.
    Logs are read by `jobs` local workers or on Dask (`executor`, `scheduler`;
    pipelines/executor.py), each straight into the staging folder beside `out_dir`.
    A CSV larger than `stream_mb` (read in chunks of `chunk_mb`) or an MCAP log of more than
    `chunk_rows` rows is sorted externally in buckets of `bucket_rows` rows, in bounded
    memory, with the same result (`_chunked`); up to `hold_mb` of its sorted chunks stay
    in memory instead of on disk. Unless `accept_motion`, a mapped heading or speed that
    disagrees with the motion of the positions is an error (`_motion`); a compressed input
    that inflates beyond `max_decompressed_mb` is refused.
    """
    if on_error not in ("fail", "skip"):
        raise UsageError(f"on_error {on_error!r}: expected fail or skip")
    conf = config.defaults()["ingest"]
    tolerance = conf["backwards_tolerance"] if backwards_tolerance is None else backwards_tolerance
    prefer = conf["prefer"] if prefer is None else prefer
    out = Path(out_dir)
    if str(out_dir) == contracts.STDIO:
        raise UsageError("ingest writes a folder of Parquet files; '-' (stdout) is not possible")
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: exists and is not a folder")
    chunking = _chunking(stream_mb=stream_mb, chunk_mb=chunk_mb, chunk_rows=chunk_rows,
                         bucket_rows=bucket_rows, hold_mb=hold_mb,
                         max_decompressed_mb=max_decompressed_mb)
    chunking["accept_motion"] = bool(conf["accept_motion"] if accept_motion is None
                                     else accept_motion)
    sizes = {k: v for k, v in chunking.items() if k != "accept_motion"}
    if min(sizes.values()) < 0 or min(sizes["chunk_mb"], sizes["chunk_rows"],
                                      sizes["bucket_rows"], sizes["max_decompressed_mb"]) <= 0:
        raise UsageError(f"stream_mb, chunk_mb, chunk_rows, bucket_rows and "
                         f"max_decompressed_mb must be positive (hold_mb not negative): "
                         f"{sizes}")
    ex = Executor.of(executor, jobs, scheduler)
    fixed = None if mapping == "auto" else load_mapping(mapping)
    if fixed is not None and fmt != "auto" and fixed.format != fmt:
        raise UsageError(f"mapping {fixed.name!r} is for {fixed.format}, but --format is {fmt}")
    sources, ignored = resolve_inputs(list(inputs), fmt if fixed is None else fixed.format,
                                      prefer)
    if ignored:
        log.info(describe_ignored(ignored, prefer))

    with outputs.claim(out, "ingest", force=force) as target:
        staging = Path(tempfile.mkdtemp(prefix=f".{target.dest.name}.ingest-",
                                        dir=target.dest.parent))
        try:
            results = _run_all(sources, fixed, staging, tolerance, on_error, ex, progress,
                               chunking)
            return _publish(results, out, target, on_error, ignored)
        finally:
            shutil.rmtree(staging, ignore_errors=True)


def choose_mapping(source: Source) -> Mapping:
    """The preset that fits `source` (`--mapping auto`), or an `InputError` listing them.

    A CSV fits a preset whose required columns are all in its header; an MCAP one whose
    required topics are all in its summary. Of several, the most specific wins (the most
    columns, or topics, matched): a simulator CSV also fits `generic-csv`, but `sim-csv`
    needs more of its columns. An MCAP without a summary (or stdin) is taken for the
    simulator's, and the reader then names a missing topic.
    """
    if source.fmt == "csv":
        from pipelines.ingest._csv import header

        have = set(header(source))
        fits = [(len(need), name) for name, need in _preset_needs("csv") if need <= have]
        if fits:
            return load_mapping(max(fits, key=lambda f: (f[0], f[1]))[1])
        raise _no_preset(f"CSV (header: {show_list(header(source))})", source)
    topics = None if source.path is None else _topics(source.path)
    if topics is None:
        return load_mapping(AUTO_PRESETS["mcap"])
    fits = [(len(need & topics) + len(want & topics), name)
            for name, (need, want) in _preset_needs("mcap") if need <= topics]
    if fits:
        return load_mapping(max(fits, key=lambda f: (f[0], f[1]))[1])
    raise _no_preset(f"MCAP (topics: {show_list(sorted(topics)) or 'none'})", source)


def _no_preset(what: str, source: Source) -> InputError:
    return InputError(f"no preset recognised for this {what}; choose one with --mapping: "
                      f"{', '.join(preset_names())}, or a mapping file (docs/mappings.md)",
                      file=source.label, row=1 if source.fmt == "csv" else None,
                      offset=None if source.fmt == "csv" else 0)


@functools.lru_cache(maxsize=4)
def _preset_needs(fmt: str) -> tuple:
    """(name, what it needs) of every preset of `fmt`: for CSV the set of columns it must
    find, for MCAP (required topics, optional topics)."""
    out = []
    for name in preset_names():
        try:
            m = load_mapping(name)
        except UsageError:
            continue
        if m.format != fmt:
            continue
        if fmt == "csv":
            need = {c for f, c in m.fields.items() if f not in m.optional}
            need |= {c for c in m.csv_columns() if c not in m.fields.values()}
            out.append((name, frozenset(need)))
        else:
            topics = m.topics.values()
            out.append((name, (frozenset(t.topic for t in topics if t.required),
                               frozenset(t.topic for t in topics if not t.required))))
    return tuple(out)


def _topics(path: str) -> set[str] | None:
    """The topics an MCAP file's summary lists; None for a file without a summary (the
    reader then reports a missing topic precisely)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise InputError("not an MCAP file (bad magic bytes)", file=path, offset=0)
            fh.seek(0)
            summary = make_reader(fh).get_summary()
    except InputError:
        raise
    except Exception:  # noqa: BLE001
        return None
    if summary is None:
        return None
    return {c.topic for c in summary.channels.values()}


def _one(index: int, source: Source, mapping: Mapping | None, staging: str,
         tolerance: float, chunking: dict | None = None) -> dict:
    """Read, normalise and stage one log; bad input comes back as an error entry.

    A CSV above `stream_mb`, or an MCAP log of more than `chunk_rows` rows (`chunking`), goes
    through the external sort of `_chunked`, in bounded memory, with the same result.
    """
    chunking = chunking or _chunking()
    try:
        spec = mapping or choose_mapping(source)
        if spec.format != source.fmt:
            raise InputError(f"mapping {spec.name!r} reads {spec.format}, but this is "
                             f"{source.fmt}", file=source.label)
        path = Path(staging) / f"{index}.parquet"
        if spec.format == "csv":
            stats = _one_csv(source, spec, path, tolerance, chunking)
        else:
            stats = _one_mcap(source, spec, path, tolerance, chunking)
        return {"index": index, "stats": stats, "staged": str(path)}
    except (InputError, UsageError) as exc:
        return {"index": index, "source": source.label, "error": one_line(str(exc)),
                "usage": isinstance(exc, UsageError)}
    except pl.exceptions.PanicException as exc:  # a BaseException: caught by name
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "no message"
        return {"index": index, "source": source.label, "usage": False,
                "error": one_line(f"{source.label}: the reader failed on this file "
                                  f"(native panic: {first})")}


def _chunking(**given) -> dict:
    conf = config.defaults()["ingest"]
    return {k: conf[k] if given.get(k) is None else given[k]
            for k in ("stream_mb", "chunk_mb", "chunk_rows", "bucket_rows", "hold_mb",
                      "max_decompressed_mb", "accept_motion")}


def _one_csv(source: Source, spec: Mapping, path: Path, tolerance: float, chunking: dict
             ) -> dict:
    from pipelines.ingest._csv import CsvChunks, read_csv

    chunk_bytes = int(chunking["chunk_mb"] * 1e6)
    limit = int(chunking["stream_mb"] * 1e6)
    stream = None
    if is_gzip(source.path if source.data is None else None, source.data):
        source, stream = _inflate(source, chunking["max_decompressed_mb"],
                                  min(limit, GZ_WHOLE_BYTES))
    elif source.path is None and source.data is None:  # stdin: whole if it ends by the limit
        start = source.open().read(limit + 1)
        if len(start) <= limit:
            source = dataclasses.replace(source, data=start)
        else:
            stream = Prefixed(start, sys.stdin.buffer)
    if source.data is not None or (stream is None and os.path.getsize(source.path) <= limit):
        df, stats = frames.normalise(read_csv(source, spec), spec, backwards_tolerance=tolerance,
                                     accept_motion=chunking["accept_motion"])
        frames.write_frames(df, path, stats)
        return stats
    from pipelines.ingest._chunked import normalise_chunked
    from pipelines.ingest._csv import CsvBatches, Refused
    from pipelines.ingest._source import Raw

    def chunked(kind):
        facts = frames.Facts()
        reader = kind(source, spec, chunk_bytes, facts, stream=stream)

        def tail():
            return Raw(frame=None, label=source.label, log_id=reader.log_id,
                       driver_id=reader.driver_id, fields=frozenset(), row_base=2,
                       t_unit=spec.time_unit)

        return normalise_chunked(reader, spec, backwards_tolerance=tolerance, facts=facts,
                                 tail=tail, dest=path, work=path.parent,
                                 bucket_rows=chunking["bucket_rows"],
                                 hold_mb=chunking["hold_mb"],
                                 accept_motion=chunking["accept_motion"])

    if stream is None:
        try:
            return chunked(CsvBatches)
        except Refused as exc:
            log.debug("%s: reading in byte chunks (%s)", source.label, exc)
    return chunked(CsvChunks)


def _inflate(source: Source, budget_mb: float, whole: int) -> tuple[Source, Prefixed | None]:
    """A gzip CSV as a source holding its text when that inflates to at most `whole` bytes,
    else (the source, a stream of the text) for the chunked reader; never inflated whole.
    The header line is checked first, so a bomb without line ends stops at once."""
    from pipelines.ingest._csv import MAX_HEADER, header

    header(source)
    raw = io.BytesIO(source.data) if source.data is not None else open(source.path, "rb")
    text = Inflated(raw, source.label, budget_mb)
    start = text.read(whole + 1)
    if len(start) <= whole:
        text.close()
        return dataclasses.replace(source, data=start), None
    head = start[: MAX_HEADER + 1]  # stdin's header line, for the reader's plan
    return dataclasses.replace(source, data=None, head=head), Prefixed(start, text)


def _one_mcap(source: Source, spec: Mapping, path: Path, tolerance: float, chunking: dict
              ) -> dict:
    """A file is read by the fast record splitter first; a file it cannot vouch for (damaged,
    or laid out unusually) is read again by the mcap library, which reports the problem."""
    from pipelines.ingest._mcap_records import Unsupported

    if source.path is not None:
        try:
            return _mcap_pass(source, spec, path, tolerance, chunking, fast=True)
        except Unsupported:
            log.debug("%s: reading with the mcap library", source.label)
    return _mcap_pass(source, spec, path, tolerance, chunking, fast=False)


def _mcap_pass(source, spec, path, tolerance, chunking, fast: bool) -> dict:
    from pipelines.ingest._mcap import McapPieces

    reader = McapPieces(source, spec, chunk_rows=chunking["chunk_rows"], fast=fast)
    pieces = iter(reader)
    first = next(pieces, None)
    second = next(pieces, None) if first is not None else None
    if second is None:  # one chunk: the whole-log path
        df, stats = frames.normalise(reader.raw(first or {}), spec,
                                     backwards_tolerance=tolerance,
                                     accept_motion=chunking["accept_motion"])
        frames.write_frames(df, path, stats)
        return stats
    from pipelines.ingest._chunked import normalise_chunked

    chunks = (reader.raw(p, numbered=True)
              for p in itertools.chain([first, second], pieces))
    return normalise_chunked(chunks, spec, backwards_tolerance=tolerance, facts=frames.Facts(),
                             tail=lambda: reader.raw({}), dest=path, work=path.parent,
                             bucket_rows=chunking["bucket_rows"], hold_mb=chunking["hold_mb"],
                             accept_motion=chunking["accept_motion"])


def _run_all(sources, mapping, staging, tolerance, on_error, ex, progress,
             chunking=None) -> list[dict]:
    """Every log's result entry in input order, stopping at the first failure under `fail`.

    Stdin is read here (a pipe cannot be handed to a worker); files go to the executor.
    A worker that dies or raises an internal error is reported with its log and, under
    `skip`, skipped like unreadable input.
    """
    total = len(sources)
    results: list[dict] = []
    if progress is not None:
        progress(0, total)
    local = [i for i, s in enumerate(sources) if s.path is None]
    pooled = [i for i, s in enumerate(sources) if s.path is not None]
    outcomes = itertools.chain(
        (Outcome(i, _one(i, sources[i], mapping, str(staging), tolerance, chunking))
         for i in local),
        (Outcome(pooled[o.index], o.value, o.error, o.trace) for o in tasks(
            _one, [(i, _absolute(sources[i]), mapping, str(Path(staging).absolute()), tolerance,
                    chunking) for i in pooled], ex)))
    for outcome in outcomes:
        if outcome.ok:
            result = outcome.value
        else:
            label = sources[outcome.index].label
            log.debug("worker traceback for %s:\n%s", label, outcome.trace)
            if on_error == "fail":
                outcome.unwrap(label)
            result = {"index": outcome.index, "source": label, "usage": False,
                      "error": f"{label}: worker failed: {type(outcome.error).__name__}: "
                               f"{outcome.error}"}
        results.append(result)
        if "error" in result and on_error == "skip" and not result["usage"]:
            log.warning("skipped: %s", result["error"])
        if progress is not None:
            progress(len(results), total)
        if "error" in result and (on_error == "fail" or result["usage"]):
            return results
    return sorted(results, key=lambda r: r["index"])


def _absolute(source: Source) -> Source:
    """`source` with an absolute path: a Dask worker may run in another folder (or machine,
    sharing the file system); messages keep the path as the user gave it."""
    return dataclasses.replace(source, path=os.path.abspath(source.path))


def _publish(results: list[dict], out: Path, target: outputs.Output, on_error: str,
             ignored: list[dict]) -> dict:
    """Swap in a folder of the staged logs (plus any files in `out` that are not ours), or raise
    the first error. A reader of `out` sees the previous run's logs or this run's, never a mix."""
    failures = [r for r in results if "error" in r]
    usage = [r for r in failures if r["usage"]]
    if usage:
        raise UsageError(usage[0]["error"])
    if failures and on_error == "fail":
        raise InputError(failures[0]["error"])
    good = [r for r in results if "error" not in r]
    owner: dict[str, str] = {}
    logs, skipped = [], [{"source": r["source"], "error": r["error"]} for r in failures]
    for r in good:
        log_id = r["stats"]["log_id"]
        if log_id in owner:
            msg = (f"{r['stats']['source']}: log id {log_id!r} is also produced by "
                   f"{owner[log_id]}; give each log its own id (or ingest one of them)")
            if on_error == "fail":
                raise InputError(msg)
            skipped.append({"source": r["stats"]["source"], "error": msg})
            continue
        owner[log_id] = r["stats"]["source"]
        logs.append(r)
    if not logs:
        raise InputError(f"no log could be ingested ({len(skipped)} skipped): "
                         f"{skipped[0]['error'] if skipped else 'no input'}")
    previous = set(target.previous["files"]) if target.previous else set()
    with target.update() as fresh:
        for r in logs:
            os.replace(r["staged"], fresh / f"{r['stats']['log_id']}.parquet")
        removed = sorted(previous - {p.name for p in fresh.iterdir()})
    stats = [r["stats"] for r in logs]
    if removed:
        log.info("removed %d stale file(s) from %s", len(removed), out)
    return {
        "output": str(out),
        "logs": stats,
        "written": len(stats),
        "rows": sum(s["rows"] for s in stats),
        "skipped": skipped,
        "ignored": ignored,
        "removed": removed,
    }
