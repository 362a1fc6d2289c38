"""Input logs: what a user names on the command line, resolved to one `Source` per log, and
the `Raw` table every reader hands to `frames.normalise`.

A folder is searched recursively for `*.csv`, `*.csv.gz` and `*.mcap` (hidden files and
folders are skipped). When one input folder holds the same log in two formats, anywhere below
it (the simulator writes `logs/csv/subj01_sess1.csv` and `logs/mcap/subj01_sess1.mcap`), only
the preferred format (`[ingest] prefer`, `--prefer`) is read, so a session is never ingested
twice; the other file is listed as ignored. Two files of one format with the same name stay two
logs (and then clash on their log id).
"""

from __future__ import annotations

import glob as _glob
import sys
from dataclasses import dataclass, field
from pathlib import Path

import polars as pl

from pipelines.errors import InputError, UsageError

MCAP_MAGIC = b"\x89MCAP0\r\n"
STDIN = "-"
SUFFIXES = {".csv": "csv", ".csv.gz": "csv", ".mcap": "mcap"}


@dataclass(frozen=True)
class Source:
    """One input log: a file, or stdin (`head` holds the bytes read to sniff it, for CSV its
    header line; `data` a CSV read whole)."""

    path: str | None
    fmt: str
    label: str
    data: bytes | None = None
    head: bytes = b""

    @property
    def stem(self) -> str:
        if self.path is None:
            return "stdin"
        name = Path(self.path).name
        for suffix in sorted(SUFFIXES, key=len, reverse=True):
            if name.endswith(suffix):
                return name[: -len(suffix)]
        return Path(name).stem

    def resolve_ref(self, ref, metadata: dict[str, dict[str, str]] | None = None) -> str | None:
        """The value of a per-log `Ref` that does not need the table itself."""
        if ref.kind == "file":
            return self.stem
        if ref.kind == "value":
            return ref.arg
        if ref.kind == "metadata":
            record, _, key = ref.arg.partition(".")
            value = (metadata or {}).get(record, {}).get(key)
            if value is None:
                from pipelines.ingest._show import show_list

                have = show_list(f"{r}.{k}" for r, kv in (metadata or {}).items() for k in kv)
                raise InputError(f"no metadata '{ref.arg}' in the MCAP; it has: "
                                 f"{have or 'none'}", file=self.label)
            return value
        return None

    def open(self):
        """A binary stream of the log's bytes (stdin keeps the bytes already sniffed)."""
        if self.path is None:
            return Prefixed(self.head, sys.stdin.buffer)
        return open(self.path, "rb")


class Prefixed:
    """A read-only stream: `head` then the rest of `stream`, with full reads like a file."""

    def __init__(self, head: bytes, stream):
        self._head = head
        self._pos = 0  # into `head`: slicing a large head on every read would copy it each time
        self._stream = stream

    def _take(self, n: int) -> bytes:
        out = self._head[self._pos:self._pos + n]
        self._pos += len(out)
        if self._pos >= len(self._head):
            self._head, self._pos = b"", 0
        return out

    def read(self, n: int = -1) -> bytes:
        if n is None or n < 0:
            return self._take(len(self._head)) + self._stream.read()
        parts = [self._take(n)]
        got = len(parts[0])
        while got < n:  # a pipe may give less than asked before its end
            more = self._stream.read(n - got)
            if not more:
                break
            parts.append(more)
            got += len(more)
        return parts[0] if len(parts) == 1 else b"".join(parts)

    def readline(self, limit: int = -1) -> bytes:
        """One line, or its first `limit` bytes (a line without end cannot fill memory)."""
        end = self._head.find(b"\n", self._pos)
        if end >= 0 and (limit < 0 or end + 1 - self._pos <= limit):
            return self._take(end + 1 - self._pos)
        if 0 <= limit <= len(self._head) - self._pos:
            return self._take(limit)
        got = self._take(len(self._head))
        return got + (self._stream.readline() if limit < 0
                      else self._stream.readline(limit - len(got)))

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class Raw:
    """A log as read, in source units, before normalisation.

    `frame` holds `agent_id`, `t` and whatever state fields the source maps; `signal` (MCAP) a
    separate `t, blinker` table joined onto the ego rows by time. Row `i` of either table came
    from line `i + row_base` (CSV) or from the record at byte offset `_loc[i]` (MCAP).
    """

    frame: pl.DataFrame
    label: str
    log_id: str | None
    driver_id: str | None
    fields: frozenset[str]
    row_base: int | None = None
    signal: pl.DataFrame | None = None
    t_unit: str = "s"
    stats: dict = field(default_factory=dict)

    def where(self, i: int, table: pl.DataFrame | None = None) -> dict:
        """`InputError` keywords locating row `i` of `table` (default: the frame)."""
        table = self.frame if table is None else table
        if self.row_base is not None:
            return {"row": int(i) + self.row_base}
        return {"offset": int(table.get_column("_loc")[int(i)])}


def _format_of(path: Path, fmt: str) -> str | None:
    if fmt != "auto":
        return fmt
    name = path.name.lower()
    for suffix, kind in SUFFIXES.items():
        if name.endswith(suffix):
            return kind
    try:
        with path.open("rb") as fh:
            return "mcap" if fh.read(len(MCAP_MAGIC)) == MCAP_MAGIC else "csv"
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror})", file=path) from None


#: files a folder of a public dataset holds beside its logs: (name suffix, what it is)
COMPANIONS = (("_tracksMeta.csv", "highD per-vehicle metadata"),
              ("_recordingMeta.csv", "highD recording metadata"))


def _scan_folder(folder: Path, fmt: str, companions: list[dict] | None = None) -> list[Path]:
    """The log files under `folder`; dataset metadata tables (`COMPANIONS`) go to
    `companions` as ignored entries instead of being read as logs."""
    found = []
    for p in folder.rglob("*"):
        rel = p.relative_to(folder).parts
        if any(part.startswith(".") for part in rel) or not p.is_file():
            continue
        what = next((w for suffix, w in COMPANIONS if p.name.endswith(suffix)), None)
        if what is not None:
            if companions is not None:
                companions.append({"source": str(p), "reason": f"{what}, not a log"})
            continue
        kind = next((k for s, k in SUFFIXES.items() if p.name.lower().endswith(s)), None)
        if kind is not None and fmt in ("auto", kind):
            found.append(p)
    return sorted(found)


def resolve_inputs(inputs: list[str], fmt: str = "auto", prefer: str = "csv"
                   ) -> tuple[list[Source], list[dict]]:
    """Sources behind the user's INPUT arguments, and the files left out as duplicates.

    A log is "the same" in two formats when a CSV and an MCAP of one name (stem) come from the
    same input: the same folder argument (at any depth), the same glob, or one parent folder.
    """
    if fmt not in ("auto", "csv", "mcap"):
        raise UsageError(f"format {fmt!r}: expected auto, csv or mcap")
    if prefer not in ("csv", "mcap"):
        raise UsageError(f"prefer {prefer!r}: expected csv or mcap")
    if not inputs:
        raise UsageError("no input given")
    found: list[tuple[Path, str]] = []  # (file, the input it came from)
    companions: list[dict] = []
    sources: list[Source] = []
    for item in inputs:
        item = str(item)
        if item == STDIN:
            if any(s.path is None for s in sources):
                raise UsageError("'-' (stdin) may be given only once")
            sources.append(_stdin_source(fmt))
            continue
        p = Path(item)
        if p.is_dir():
            got = _scan_folder(p, fmt, companions)
            if not got:
                raise InputError("folder holds no .csv, .csv.gz or .mcap files", file=p)
            found.extend((f, str(p.resolve())) for f in got)
        elif p.is_file():
            found.append((p, str(p.resolve().parent)))
        else:
            matches = sorted(Path(m) for m in _glob.glob(item, recursive=True))
            files = [m for m in matches if m.is_file()]
            for m in matches:
                if m.is_dir():
                    files.extend(_scan_folder(m, fmt, companions))
            if not files:
                raise InputError("no such file or folder, and no glob match", file=item)
            found.extend((f, "glob:" + item) for f in files)
    seen: set[Path] = set()
    groups: dict[tuple[str, str], list[Source]] = {}
    for p, origin in found:
        if p.resolve() in seen:
            continue
        seen.add(p.resolve())
        src = Source(str(p), _format_of(p, fmt), str(p))
        groups.setdefault((origin, src.stem), []).append(src)
    ignored = []
    for group in groups.values():
        if len({s.fmt for s in group}) > 1:
            keep = [s for s in group if s.fmt == prefer]
            ignored.extend({"source": s.label, "reason": f"same log as {keep[0].label}"}
                           for s in group if s.fmt != prefer)
            group = keep
        sources.extend(group)
    return sources, ignored + companions


def describe_ignored(ignored: list[dict], prefer: str) -> str | None:
    """One log line for what a folder held beside its logs: logs found in both formats, and
    dataset metadata tables (each file is listed in the summary)."""
    twins = [i for i in ignored if i["reason"].startswith("same log as")]
    said = []
    if twins:
        other = "mcap" if prefer == "csv" else "csv"
        said.append(f"{len(twins)} log(s) are here as both CSV and MCAP: reading the "
                    f"{prefer.upper()} copies ([ingest] prefer; --prefer {other} reads the "
                    f"others)")
    if len(ignored) > len(twins):
        said.append(f"{len(ignored) - len(twins)} dataset metadata table(s) left out, not logs")
    return "; ".join(said) or None


def _stdin_source(fmt: str) -> Source:
    stream = sys.stdin.buffer
    head = stream.read(len(MCAP_MAGIC))
    if not head:
        raise InputError("empty file: nothing on stdin", file="<stdin>")
    kind = fmt if fmt != "auto" else ("mcap" if head == MCAP_MAGIC else "csv")
    if kind == "csv" and head[:2] == b"\x1f\x8b":  # gzip: decompressed whole
        return Source(None, "csv", "<stdin>", data=head + stream.read())
    if kind == "csv" and b"\n" not in head:  # the header line, for the mapping to be chosen
        head += stream.readline()
    return Source(None, kind, "<stdin>", head=head)
