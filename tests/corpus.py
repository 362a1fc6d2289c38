"""The bad-input corpus of issue 19: corrupted copies of the sample logs and of every stage's
outputs, generated at test time from one small valid run (`Base`).

Each `Case` writes its input into an empty folder and says which command reads it. A refused
case expects exit 2, one line on stderr naming the file and the row, byte offset (or, for JSON
and TOML, the key or line) and nothing written; a case whose name starts with `accepted-` is an
input ers legitimately reads, and checks the result instead. Everything is seeded: the corpus is
the same on every run.
"""

from __future__ import annotations

import gzip
import io
import json
import shutil
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from pipelines import contracts
from pipelines.config import bundled
from test_integrity import _data_pages  # one reader of a Parquet file's page span

SAMPLE_CSV = "subj01_sess1.csv"
SAMPLE_MCAP = "subj02_sess1.mcap"
#: lines of the sample CSV (header included) and messages per MCAP channel in the small logs
CSV_LINES = 400
MCAP_MESSAGES = 120
#: ... and in the logs of the base run (about 6 minutes of driving each)
BASE_CSV_LINES = 8000
BASE_MCAP_MESSAGES = 3600

#: where a message points: a row, a byte offset, a line (TOML), a key or field (JSON)
ROW_OR_OFFSET = r"row \d+|byte offset \d+"
KEY = r"column '|field '|key '|names '"

FIT = ("--alpha", "1.0", "--method", "greedy", "-q")
EVAL = ("--baseline-draws", "5", "-q")
TRAIN = ("--classifier", "logreg", "--cv-folds", "2", "-q")


@dataclass
class Base:
    """Valid inputs and outputs of every stage, written once per test session."""

    root: Path
    csv: bytes  # a small log cut from the sample CSV (whole lines)
    mcap: bytes  # a small MCAP log rewritten from the sample's first messages
    frames_of_csv: pl.DataFrame  # what ingest makes of `csv`

    @property
    def frames(self) -> Path:
        return self.root / "frames"

    @property
    def windows(self) -> Path:
        return self.root / "windows" / "windows.parquet"

    @property
    def sets(self) -> Path:
        return self.root / "sets"

    @property
    def intent(self) -> Path:
        return self.root / "intent"

    def frames_file(self) -> Path:
        return sorted(self.frames.glob("*.parquet"))[0]


@dataclass(frozen=True)
class Case:
    name: str
    #: writes the input into the folder and returns (command args without -o, the file at fault
    #: or the name a message gives stdin, and optionally the bytes to give on stdin)
    make: Callable[[Path, Base], tuple]
    where: str = ROW_OR_OFFSET
    #: for `accepted-` cases: checks the output folder
    check: Callable[[Path, Base], None] | None = None

    @property
    def accepted(self) -> bool:
        return self.name.startswith("accepted-")


# ---------------------------------------------------------------------------------------------
# the base run


def small_csv(lines: int = CSV_LINES) -> bytes:
    with open(bundled("sample_data") / SAMPLE_CSV, "rb") as fh:
        return b"".join(fh.readline() for _ in range(lines))


def small_mcap(src: bytes | None = None, edit=None, messages: int = MCAP_MESSAGES) -> bytes:
    """The sample MCAP's schemas, channels, metadata and first messages, as a new MCAP file;
    `edit(topic, k, data)` may change the k-th message of a topic (None drops it)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    out = io.BytesIO()
    with (io.BytesIO(src) if src is not None else
          open(bundled("sample_data") / SAMPLE_MCAP, "rb")) as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        writer = Writer(out)
        writer.start()
        schemas = {sid: writer.register_schema(s.name, s.encoding, s.data)
                   for sid, s in summary.schemas.items()}
        channels = {cid: writer.register_channel(c.topic, c.message_encoding,
                                                 schemas[c.schema_id], c.metadata)
                    for cid, c in summary.channels.items()}
        for meta in reader.iter_metadata():
            writer.add_metadata(meta.name, meta.metadata)
        seen: dict[int, int] = {}
        for _schema, channel, msg in reader.iter_messages():
            seen[channel.id] = seen.get(channel.id, 0) + 1
            data = msg.data
            if edit is not None:
                data = edit(channel.topic, seen[channel.id] - 1, data)
            if seen[channel.id] <= messages and data is not None:
                writer.add_message(channels[channel.id], msg.log_time, data,
                                   msg.publish_time, msg.sequence)
            if min(seen.get(c, 0) for c in channels) >= messages:
                break
        writer.finish()
    return out.getvalue()


def build_base(root: Path, invoke: Callable[..., object]) -> Base:
    """Run every stage once on the first third of two sample logs (`invoke` runs the CLI and
    asserts exit 0)."""
    (root / "logs").mkdir(parents=True)
    (root / "logs" / SAMPLE_CSV).write_bytes(small_csv(BASE_CSV_LINES))
    (root / "logs" / SAMPLE_MCAP).write_bytes(small_mcap(messages=BASE_MCAP_MESSAGES))
    invoke("ingest", root / "logs" / SAMPLE_CSV, root / "logs" / SAMPLE_MCAP, "-o",
           root / "frames", "-q")
    invoke("segment", root / "frames", "-o", root / "windows", "--stride", "4", "-q")
    invoke("fit", root / "windows", "-o", root / "sets", "--alpha", "1.0,0.5", "--method",
           "greedy", "-q")
    invoke("train", root / "windows", "-o", root / "intent", "--classifier", "logreg",
           "--cv-folds", "2", "-q")
    invoke("evaluate", root / "windows", "--sets", root / "sets", "--model", root / "intent",
           "-o", root / "metrics", *EVAL)
    csv = small_csv()
    (root / "small").mkdir()
    (root / "small" / SAMPLE_CSV).write_bytes(csv)
    invoke("ingest", root / "small" / SAMPLE_CSV, "-o", root / "small-frames", "-q")
    return Base(root, csv, small_mcap(), read_frames(root / "small-frames"))


def read_frames(folder: Path) -> pl.DataFrame:
    return contracts.read_table(folder, contracts.FRAMES).sort("agent_id", "t")


# ---------------------------------------------------------------------------------------------
# how each kind of file is read


#: a config that makes ingest read a CSV in chunks of about 2 kB (the large-file path)
CHUNKED = b"[ingest]\nstream_mb = 0.0\nchunk_mb = 0.002\n"


def ingest(data: bytes | Callable[[Base], bytes], name: str = SAMPLE_CSV, *extra: str,
           config: bytes | None = None):
    def make(d: Path, base: Base):
        bad = d / name
        bad.write_bytes(data(base) if callable(data) else data)
        more = []
        if config is not None:
            (d / "ingest.toml").write_bytes(config)
            more = ["--config", d / "ingest.toml"]
        return ["ingest", bad, "-q", *extra, *more], bad
    return make


def on_stdin(command: str, data: Callable[[Base], bytes], label: str, *extra: str):
    """The bytes on stdin (`-`) of `ers ingest` or `ers fit`."""
    def make(d: Path, base: Base):
        return [command, "-", *extra], label, data(base)
    return make


def with_mapping(text: bytes, mapping_name: str = "mapping.toml", fault: str = "mapping"):
    """A mapping file (TOML) for ingesting the small CSV; the file at fault is the mapping,
    or (`fault="log"`) the log that lacks what it maps."""
    def make(d: Path, base: Base):
        log = d / SAMPLE_CSV
        log.write_bytes(base.csv)
        bad = d / mapping_name
        bad.write_bytes(text(d) if callable(text) else text)
        return ["ingest", log, "--mapping", bad, "-q"], bad if fault == "mapping" else log
    return make


def with_config(text: bytes):
    """A config file for `ers fit`."""
    def make(d: Path, base: Base):
        bad = d / "config.toml"
        bad.write_bytes(text)
        return ["fit", base.windows, "--config", bad, *FIT], bad
    return make


def parquet(kind: str, edit: Callable[[bytes], bytes] | None = None,
            table: Callable[[pl.DataFrame], pl.DataFrame] | None = None, by: str | None = None):
    """A damaged copy of one stage table, given to the stage that reads it (`by`: train or
    evaluate for windows, train for frames)."""
    def make(d: Path, base: Base):
        src = {"frames": base.frames_file(), "windows": base.windows,
               "sets": base.sets / "sets.parquet",
               "membership": base.sets / "membership.parquet",
               "metrics": base.root / "metrics" / "metrics.parquet"}[kind]
        folder = d / ("sets" if kind == "sets" else
                      "run" if kind in ("metrics", "membership") else "in")
        if kind in ("metrics", "membership"):
            for part in ("sets", "metrics"):
                shutil.copytree(base.root / part, folder / part)
                (folder / part / ".ers-manifest.json").unlink()
            bad = folder / ("metrics" if kind == "metrics" else "sets") / src.name
        elif kind == "sets":
            shutil.copytree(base.sets, folder)
            (folder / ".ers-manifest.json").unlink()
            bad = folder / src.name
        else:
            folder.mkdir()
            bad = folder / src.name
        if table is not None:
            table(pl.read_parquet(src)).write_parquet(bad)
        else:
            data = src.read_bytes()
            bad.write_bytes(edit(data) if edit else data)
        args = {"frames": ["segment", bad, "--stride", "4", "-q"],
                "windows": ["fit", bad, *FIT],
                "sets": ["evaluate", base.windows, "--sets", folder, *EVAL],
                "membership": ["report", folder, "-q"],
                "metrics": ["report", folder, "-q"]}[kind]
        if by is not None:
            args = {("windows", "train"): ["train", bad, *TRAIN],
                    ("windows", "evaluate"): ["evaluate", bad, "--sets", base.sets, *EVAL],
                    ("frames", "train"): ["train", base.windows, "--frames", bad, *TRAIN]
                    }[kind, by]
        return args, bad
    return make


def model(edit: Callable[[Path], Path], *, manifest: bool = False):
    """A copy of the intent model folder, edited, given to `ers evaluate --model`."""
    def make(d: Path, base: Base):
        folder = d / "intent"
        shutil.copytree(base.intent, folder)
        if not manifest:
            (folder / ".ers-manifest.json").unlink()
        bad = edit(folder)
        return ["evaluate", base.windows, "--sets", base.sets, "--model", folder, *EVAL], bad
    return make


def model_field(key: str, value):
    def edit(folder: Path) -> Path:
        doc = json.loads((folder / "model.json").read_text())
        doc[key] = value
        (folder / "model.json").write_text(json.dumps(doc))
        return folder / "model.json"
    return edit


def model_bytes(name: str, data: Callable[[bytes], bytes]):
    def edit(folder: Path) -> Path:
        (folder / name).write_bytes(data((folder / name).read_bytes()))
        return folder / name
    return edit


# ---------------------------------------------------------------------------------------------
# byte-level damage


def cut(n: int | float) -> Callable[[bytes], bytes]:
    """The first n bytes (a float: that fraction of the file)."""
    return lambda b: b[:int(len(b) * n) if isinstance(n, float) else n]


def flip(at: float, mask: int = 0x80) -> Callable[[bytes], bytes]:
    def f(b: bytes) -> bytes:
        out = bytearray(b)
        out[int(len(b) * at)] ^= mask
        return bytes(out)
    return f


def flips(seed: int, n: int, lo: float = 0.0, hi: float = 1.0) -> Callable[[bytes], bytes]:
    """n bits flipped at seeded places between fractions lo and hi of the file."""
    def f(b: bytes) -> bytes:
        out = bytearray(b)
        rng = np.random.default_rng(seed)
        a, z = int(len(b) * lo), int(len(b) * hi)
        for bit in rng.choice((z - a) * 8, n, replace=False):
            out[a + bit // 8] ^= 1 << (bit % 8)
        return bytes(out)
    return f


def noise(seed: int, n: int = 4000) -> bytes:
    return np.random.default_rng(seed).bytes(n)


def lines_of(edit: Callable[[list[str]], list[str]]) -> Callable[[Base], bytes]:
    """The small CSV with its lines edited as text."""
    def f(base: Base) -> bytes:
        return "".join(edit(base.csv.decode().splitlines(keepends=True))).encode()
    return f


def field_at(row: int, column: str, value: str) -> Callable[[Base], bytes]:
    """The small CSV with one field replaced (row 1 = the first data line)."""
    def edit(lines: list[str]) -> list[str]:
        header = lines[0].rstrip("\n").split(",")
        cells = lines[row].rstrip("\n").split(",")
        cells[header.index(column)] = value
        lines[row] = ",".join(cells) + "\n"
        return lines
    return lines_of(edit)


def page_flips(seed: int, n: int = 40) -> Callable[[bytes], bytes]:
    def f(b: bytes) -> bytes:
        lo, hi = (x / len(b) for x in _data_pages(io.BytesIO(b)))
        return flips(seed, n, lo, hi)(b)
    return f


# ---------------------------------------------------------------------------------------------
# checks of accepted inputs


def same_frames(d: Path, base: Base) -> None:
    got = read_frames(d / "out")
    want = base.frames_of_csv
    assert got.select(want.columns).equals(want), "frames differ from the clean log's"


def same_windows(d: Path, base: Base) -> None:
    got = contracts.read_table(d / "out", contracts.WINDOWS)
    want = contracts.read_table(base.windows, contracts.WINDOWS).filter(
        pl.col("log_id") == got.get_column("log_id")[0])
    assert got.height == want.height > 0
    assert got.select("window_id", "mode", "x", "y").equals(
        want.select("window_id", "mode", "x", "y")), "windows differ from the clean frames'"


def frames_rows(n: int) -> Callable[[Path, Base], None]:
    def check(d: Path, base: Base) -> None:
        assert read_frames(d / "out").height == n
    return check


# ---------------------------------------------------------------------------------------------
# the corpus


def _skops_of(obj) -> bytes:
    import skops.io as sio
    return sio.dumps(obj)


def _crafted_skops(module: str, name: str) -> Callable[[bytes], bytes]:
    """A valid skops file whose schema names another type (`os.system`, ...)."""
    def f(data: bytes) -> bytes:
        src = zipfile.ZipFile(io.BytesIO(data))
        schema = json.loads(src.read("schema.json"))
        schema["__module__"], schema["__class__"] = module, name
        out = io.BytesIO()
        with zipfile.ZipFile(out, "w") as z:
            for info in src.infolist():
                body = json.dumps(schema).encode() if info.filename == "schema.json" \
                    else src.read(info)
                z.writestr(info, body)
        return out.getvalue()
    return f


def _one_row(lines: list[str]) -> list[str]:
    return lines[:2]


def _ego_rows(lines: list[str]) -> list[int]:
    return [i for i, ln in enumerate(lines) if ",ego,true," in ln]


def _duplicate_time(lines: list[str]) -> list[str]:
    egos = _ego_rows(lines)
    return lines[:egos[10]] + [lines[egos[10]]] + lines[egos[10]:]


def _conflicting_time(lines: list[str]) -> list[str]:
    """An ego row repeated at its time 30 m further on: which is true cannot be told."""
    egos = _ego_rows(lines)
    cells = lines[egos[12]].split(",")
    cells[5] = f"{float(cells[5]) + 30.0:.3f}"
    return lines[:egos[12] + 1] + [",".join(cells)] + lines[egos[12] + 1:]


def _backwards_time(lines: list[str]) -> list[str]:
    """An ego row 2 s back in time, beyond the 0.5 s that is sorted silently."""
    egos = _ego_rows(lines)
    cells = lines[egos[40]].split(",")
    cells[4] = f"{float(cells[4]) - 2.0:.3f}"
    lines[egos[40]] = ",".join(cells)
    return lines


def _ego_field(k: int, key: str, value) -> Callable[[Base], bytes]:
    """The small MCAP with field `key` of the k-th ego state set to `value` (JSON)."""
    def edit(topic: str, i: int, data: bytes) -> bytes:
        if topic != "/ego/state" or i != k:
            return data
        doc = json.loads(data)
        doc[key] = value
        return json.dumps(doc, allow_nan=True).encode()
    return lambda base: small_mcap(base.mcap, edit)


def _ego_data(k: int, data_of: Callable[[bytes], bytes | None]) -> Callable[[Base], bytes]:
    def edit(topic: str, i: int, data: bytes):
        return data_of(data) if topic == "/ego/state" and i == k else data
    return lambda base: small_mcap(base.mcap, edit)


def _chain(d: Path, n: int) -> bytes:
    """n mapping files, each extending the next: the last extends the preset."""
    for i in range(1, n):
        (d / f"m{i}.toml").write_text(f'extends = "m{i + 1}.toml"\n' if i + 1 < n
                                      else 'extends = "sim-csv"\n')
    return b'extends = "m1.toml"\n'


def _delimited(sep: str) -> Callable[[Base], bytes]:
    return lambda base: base.csv.replace(b",", sep.encode())


def _gz(data: Callable[[Base], bytes]) -> Callable[[Base], bytes]:
    return lambda base: gzip.compress(data(base), mtime=0)


def cases() -> list[Case]:
    csv = lambda base: base.csv  # noqa: E731
    mcap = lambda base: base.mcap  # noqa: E731
    out: list[Case] = []
    add = out.append

    # -- CSV logs: truncations at many offsets
    for n in (0, 1, 7, 30, 66, 67, 68, 100, 0.25, 0.5, 0.75, 0.999):
        add(Case(f"csv-cut-{n}", ingest(lambda b, n=n: cut(n)(b.csv))))
    add(Case("csv-cut-last-line", ingest(lambda b: b.csv[:-4])))
    add(Case("csv-cut-last-field", ingest(lambda b: b.csv[:-2])))  # `...,none,` lane gone
    add(Case("accepted-csv-cut-at-a-line-end",
             ingest(lambda b: b"".join(b.csv.splitlines(keepends=True)[:200])),
             check=frames_rows(199)))
    # byte flips: a high bit is invalid UTF-8; a flipped comma shifts the fields
    for at in (0.0, 0.01, 0.3, 0.6, 0.99):
        add(Case(f"csv-flip-{at}", ingest(lambda b, at=at: flip(at)(b.csv))))
    for seed in range(4):
        add(Case(f"csv-random-{seed}", ingest(noise(seed))))
    add(Case("csv-semicolons", ingest(_delimited(";"))))
    add(Case("csv-tabs", ingest(_delimited("\t"))))
    add(Case("csv-utf16", ingest(lambda b: b.csv.decode().encode("utf-16"))))
    add(Case("csv-latin1-id", ingest(lambda b: field_at(3, "agent_id", "caf\xe9")(b)
                                     .replace("caf\xe9".encode(), b"caf\xe9"))))
    add(Case("accepted-csv-bom", ingest(lambda b: b"\xef\xbb\xbf" + b.csv), check=same_frames))
    add(Case("accepted-csv-crlf", ingest(lambda b: b.csv.replace(b"\n", b"\r\n")),
             check=same_frames))
    add(Case("accepted-csv-bom-crlf",
             ingest(lambda b: b"\xef\xbb\xbf" + b.csv.replace(b"\n", b"\r\n")),
             check=same_frames))
    for column, value in (("x", "nan"), ("x", "inf"), ("y", "-inf"), ("speed", "NaN"),
                          ("t", "nan"), ("heading", "inf"), ("lane", "nan"), ("x", "1e308"),
                          ("lane", "1e12"), ("t", "1e308"), ("speed", "-1e9")):
        add(Case(f"csv-{column}-{value}", ingest(field_at(5, column, value))))
    add(Case("accepted-csv-duplicated-row", ingest(lines_of(_duplicate_time)),
             check=same_frames))  # dropped, and counted in the summary
    add(Case("csv-time-backwards", ingest(lines_of(_backwards_time))))
    add(Case("accepted-csv-same-time-twice-first-kept", ingest(lines_of(_conflicting_time)),
             check=same_frames))  # ingest keeps the first row of an (agent, t) and counts it
    add(Case("accepted-csv-one-row", ingest(lines_of(_one_row)), check=frames_rows(1)))
    add(Case("csv-header-only", ingest(lines_of(lambda ls: ls[:1]))))
    add(Case("csv-duplicate-header",
             ingest(lines_of(lambda ls: [ls[0].replace(",speed,", ",x,")] + ls[1:]))))
    add(Case("csv-header-twice", ingest(lines_of(lambda ls: ls[:50] + [ls[0]] + ls[50:]))))
    add(Case("csv-nul-in-id", ingest(field_at(4, "agent_id", "ego\x00x"))))
    add(Case("csv-nul-byte", ingest(lambda b: b.csv[:500] + b"\x00" + b.csv[500:])))
    add(Case("csv-extra-field", ingest(field_at(6, "lane", "0,1"))))
    add(Case("csv-missing-field", ingest(lines_of(
        lambda ls: ls[:8] + [ls[8].rsplit(",", 1)[0] + "\n"] + ls[9:]))))
    for name, edit in (("missing-field", lines_of(
            lambda ls: ls[:8] + [ls[8].rsplit(",", 1)[0] + "\n"] + ls[9:])),
            ("extra-field", field_at(300, "lane", "0,1")), ("cut-last-field", lambda b: b.csv[:-2]),
            ("flip-0.6", lambda b: flip(0.6)(b.csv))):
        add(Case(f"csv-{name}-chunked", ingest(edit, config=CHUNKED)))
    add(Case("accepted-csv-crlf-chunked", ingest(lambda b: b.csv.replace(b"\n", b"\r\n"),
                                                 config=CHUNKED), check=same_frames))
    add(Case("csv-bad-blinker", ingest(field_at(9, "blinker", "hazard"))))
    add(Case("csv-bad-bool", ingest(field_at(9, "is_ego", "maybe"))))
    add(Case("csv-20mb-field", ingest(field_at(7, "agent_id", "A" * 20_000_000))))
    add(Case("csv-2mb-line", ingest(lambda b: b.csv + b"9" * 2_000_000 + b"\n")))
    add(Case("csv-2mb-number", ingest(field_at(7, "x", "1" * 2_000_000))))
    add(Case("csv-unterminated-quote", ingest(field_at(12, "agent_id", '"ego'))))
    add(Case("csv-path-traversal-log-id", ingest(lines_of(
        lambda ls: [ls[0]] + [ln.replace("subj01_sess1,", "../../etc,", 1) for ln in ls[1:]]))))
    add(Case("csv-mcap-named-csv", ingest(mcap)))

    # -- gzip'd CSV
    add(Case("accepted-csv-gz", ingest(_gz(csv), SAMPLE_CSV + ".gz"), check=same_frames))
    for n in (10, 0.5, 0.97):
        add(Case(f"gz-cut-{n}", ingest(lambda b, n=n: cut(n)(_gz(csv)(b)), SAMPLE_CSV + ".gz")))
    add(Case("gz-flip", ingest(lambda b: flip(0.5, 0x10)(_gz(csv)(b)), SAMPLE_CSV + ".gz")))
    for seed in range(2):
        add(Case(f"gz-random-{seed}", ingest(noise(seed), SAMPLE_CSV + ".gz")))
    add(Case("gz-plain-csv", ingest(csv, SAMPLE_CSV + ".gz")))
    add(Case("gz-flip-inside-text", ingest(_gz(lambda b: flip(0.6)(b.csv)), SAMPLE_CSV + ".gz")))
    add(Case("gz-missing-field", ingest(_gz(lines_of(
        lambda ls: ls[:8] + [ls[8].rsplit(",", 1)[0] + "\n"] + ls[9:])), SAMPLE_CSV + ".gz")))
    add(Case("gz-bomb-one-line", ingest(lambda b: gzip.compress(b"a" * 3_000_000, mtime=0),
                                        SAMPLE_CSV + ".gz", "--max-decompressed-mb", "1")))
    add(Case("gz-bomb-rows", ingest(lambda b: gzip.compress(b.csv * 20, mtime=0),
                                    SAMPLE_CSV + ".gz", "--max-decompressed-mb", "0.5")))

    # -- MCAP logs
    add(Case("accepted-mcap-small", ingest(mcap, SAMPLE_MCAP),
             check=frames_rows(2 * MCAP_MESSAGES)))
    for n in (0, 5, 8, 100, 0.3, 0.6, 0.9, 0.999):
        add(Case(f"mcap-cut-{n}", ingest(lambda b, n=n: cut(n)(b.mcap), SAMPLE_MCAP)))
    for seed, (lo, hi) in enumerate(((0.05, 0.5), (0.5, 0.95), (0.0, 1.0))):
        add(Case(f"mcap-flips-{seed}", ingest(lambda b, s=seed, lo=lo, hi=hi:
                                             flips(s, 40, lo, hi)(b.mcap), SAMPLE_MCAP)))
    add(Case("mcap-bad-magic", ingest(lambda b: b"\x89XCAP0\r\n" + b.mcap[8:], SAMPLE_MCAP)))
    for seed in range(2):
        add(Case(f"mcap-random-{seed}", ingest(noise(seed), SAMPLE_MCAP)))
    add(Case("mcap-csv-inside", ingest(csv, SAMPLE_MCAP)))
    for key, value in (("x", float("nan")), ("x", 1e308), ("y", float("inf")),
                       ("speed", -1e9), ("lane", 1e12), ("lane", 0.5), ("x", "12"),
                       ("x", None), ("heading", [1])):
        add(Case(f"mcap-ego-{key}-{value}", ingest(_ego_field(7, key, value), SAMPLE_MCAP)))
    add(Case("mcap-ego-stamp-back-2s", ingest(_ego_field(
        30, "stamp", {"sec": 1700000000, "nanosec": 0}), SAMPLE_MCAP)))
    add(Case("mcap-ego-not-json", ingest(_ego_data(9, lambda b: b[:-3]), SAMPLE_MCAP)))
    add(Case("mcap-ego-latin1", ingest(_ego_data(
        9, lambda b: b.replace(b'"lane"', b'"l\xe9ne"')), SAMPLE_MCAP)))
    add(Case("mcap-ego-a-list", ingest(_ego_data(4, lambda b: b"[1, 2, 3]"), SAMPLE_MCAP)))

    # -- frames Parquet -> segment
    for n in (0, 4, 100, 0.5, 0.99):
        add(Case(f"frames-cut-{n}", parquet("frames", cut(n))))
    add(Case("frames-page-flips", parquet("frames", page_flips(0))))
    add(Case("frames-footer-flip", parquet("frames", flip(0.998, 0xFF))))
    add(Case("frames-random", parquet("frames", lambda b: noise(3, 5000))))
    add(Case("frames-zero-rows", parquet("frames", table=lambda df: df.head(0)),
             where="no rows"))
    add(Case("frames-x-1e308", parquet("frames", table=lambda df: df.with_columns(
        x=pl.when(pl.int_range(pl.len()) == 9).then(1e308).otherwise(pl.col("x"))))))
    add(Case("frames-nan-speed", parquet("frames", table=lambda df: df.with_columns(
        speed=pl.when(pl.int_range(pl.len()) == 3).then(float("nan")).otherwise(pl.col("speed"))))))
    add(Case("frames-no-t", parquet("frames", table=lambda df: df.drop("t")),
             where=KEY))
    add(Case("frames-t-as-text", parquet("frames", table=lambda df: df.with_columns(
        pl.col("t").cast(pl.String))), where=KEY))
    add(Case("frames-lane-1e12", parquet("frames", table=lambda df: df.with_columns(
        pl.col("lane").cast(pl.Int64).fill_null(0) * 10**12))))
    add(Case("frames-lane-as-float", parquet("frames", table=lambda df: df.with_columns(
        pl.col("lane").cast(pl.Float64))), where=KEY))
    add(Case("accepted-frames-shuffled", parquet("frames", table=lambda df: df.sample(
        fraction=1.0, shuffle=True, seed=1)), check=same_windows))  # segment sorts by time
    add(Case("accepted-frames-duplicate-rows", parquet(
        "frames", table=lambda df: pl.concat([df, df])), check=same_windows))
    add(Case("frames-nul-in-agent", parquet("frames", table=lambda df: df.with_columns(
        agent_id=pl.col("agent_id") + "\x00"))))

    # -- windows Parquet -> fit
    for n in (0, 50, 0.5, 0.999):
        add(Case(f"windows-cut-{n}", parquet("windows", cut(n))))
    for seed in range(2):
        add(Case(f"windows-page-flips-{seed}", parquet("windows", page_flips(seed))))
    add(Case("windows-random", parquet("windows", lambda b: noise(4, 3000))))
    add(Case("windows-zero-rows", parquet("windows", table=lambda df: df.head(0)),
             where=ROW_OR_OFFSET + "|no rows|no training windows"))
    add(Case("windows-duplicate-ids", parquet("windows", table=lambda df: pl.concat(
        [df, df.head(1)]))))
    add(Case("windows-x-1e308", parquet("windows", table=lambda df: df.with_columns(
        x=pl.col("x").list.eval(pl.element() * 1e306)))))
    add(Case("windows-ragged", parquet("windows", table=lambda df: df.with_columns(
        x=pl.when(pl.int_range(pl.len()) == 2).then(pl.col("x").list.head(3))
        .otherwise(pl.col("x"))))))
    add(Case("windows-dt-negative", parquet("windows", table=lambda df: df.with_columns(
        dt=-pl.col("dt")))))
    add(Case("windows-bad-mode", parquet("windows", table=lambda df: df.with_columns(
        mode=pl.lit("reverse")))))
    add(Case("windows-nul-in-id", parquet("windows", table=lambda df: df.with_columns(
        window_id=pl.col("window_id") + "\x00"))))

    # -- the same damage seen by the other readers of windows and frames
    for by in ("train", "evaluate"):
        add(Case(f"windows-cut-to-{by}", parquet("windows", cut(0.5), by=by)))
        add(Case(f"windows-page-flips-to-{by}", parquet("windows", page_flips(2), by=by)))
        add(Case(f"windows-ragged-to-{by}", parquet("windows", table=lambda df: df.with_columns(
            y=pl.when(pl.int_range(pl.len()) == 5).then(pl.col("y").list.head(4))
            .otherwise(pl.col("y"))), by=by)))
    add(Case("frames-cut-to-train", parquet("frames", cut(0.7), by="train")))
    add(Case("frames-nul-to-train", parquet("frames", table=lambda df: df.with_columns(
        log_id=pl.col("log_id") + "\x00"), by="train")))

    # -- stdin
    add(Case("stdin-windows-random", on_stdin("fit", lambda b: noise(8, 3000), "<stdin>",
                                              *FIT)))
    add(Case("stdin-windows-cut", on_stdin("fit", lambda b: cut(0.6)(b.windows.read_bytes()),
                                           "<stdin>", *FIT)))
    add(Case("stdin-csv-missing-field", on_stdin("ingest", lines_of(
        lambda ls: ls[:8] + [ls[8].rsplit(",", 1)[0] + "\n"] + ls[9:]), "<stdin>",
        "--mapping", "sim-csv", "-q")))
    add(Case("stdin-csv-nul-in-id", on_stdin("ingest", field_at(4, "agent_id", "ego\x00x"),
                                             "<stdin>", "--mapping", "sim-csv", "-q")))

    # -- sets and membership -> evaluate
    for n in (0, 0.5, 0.99):
        add(Case(f"sets-cut-{n}", parquet("sets", cut(n))))
    add(Case("sets-page-flips", parquet("sets", page_flips(1))))
    add(Case("sets-zero-rows", parquet("sets", table=lambda df: df.head(0)),
             where=ROW_OR_OFFSET + "|no rows"))
    add(Case("sets-nan-bound", parquet("sets", table=lambda df: df.with_columns(
        upper_x=pl.col("upper_x").list.eval(pl.element() * float("nan"))))))
    add(Case("sets-lower-above-upper", parquet("sets", table=lambda df: df.with_columns(
        lower_x=pl.col("upper_x").list.eval(pl.element() + 5.0)))))
    add(Case("sets-alpha-2", parquet("sets", table=lambda df: df.with_columns(alpha=2.0))))
    add(Case("sets-duplicate-rows", parquet("sets", table=lambda df: pl.concat([df, df]))))
    add(Case("membership-cut", parquet("membership", cut(0.5))))
    add(Case("membership-random", parquet("membership", lambda b: noise(5, 2000))))
    add(Case("membership-nul-in-id", parquet("membership", table=lambda df: df.with_columns(
        window_id=pl.col("window_id") + "\x00"))))
    add(Case("membership-alpha-nan", parquet("membership", table=lambda df: df.with_columns(
        alpha=pl.when(pl.int_range(pl.len()) == 5).then(7.0).otherwise(pl.col("alpha"))))))

    # -- metrics -> report
    add(Case("metrics-cut", parquet("metrics", cut(0.5))))
    add(Case("metrics-zero-rows", parquet("metrics", table=lambda df: df.head(0)),
             where=ROW_OR_OFFSET + "|no rows"))
    add(Case("metrics-accuracy-7", parquet("metrics", table=lambda df: df.with_columns(
        accuracy=7.0))))

    # -- the intent model -> evaluate --model
    add(Case("model-json-cut", model(model_bytes("model.json", cut(0.5))),
             where="line \\d+ column \\d+"))
    add(Case("model-json-random", model(model_bytes("model.json", lambda b: noise(6, 800))),
             where=ROW_OR_OFFSET + "|line \\d+|char \\d+"))
    add(Case("model-json-utf16", model(model_bytes(
        "model.json", lambda b: b.decode().encode("utf-16"))), where=ROW_OR_OFFSET + "|line"))
    add(Case("model-json-a-list", model(model_bytes("model.json", lambda b: b"[1, 2]")),
             where=KEY + "|format"))
    for key, value in (("pooled", "../../../../etc/passwd"), ("pooled", "/etc/passwd"),
                       ("pooled", 7), ("features", {"a": 1}), ("features", ["f\x00"]),
                       ("dt", "0.1"), ("dt", 1e308), ("detector", {"hold_steps": -3}),
                       ("detector", {"threshold": "nan"}), ("detector", {"estimator": "../x"}),
                       ("drivers", ["a"]), ("params", 3), ("classifier", "A" * 100_000),
                       ("decision_threshold", float("inf")), ("format_version", 99)):
        add(Case(f"model-json-{key}-{str(value)[:16]}", model(model_field(key, value)),
                 where=KEY + "|format version|names '"))
    add(Case("model-json-edited-under-manifest", model(model_field("dt", 0.2), manifest=True),
             where="model.json does not match the folder's manifest"))
    add(Case("skops-cut", model(model_bytes("pooled.skops", cut(0.5))), where=""))
    add(Case("skops-flips", model(model_bytes("pooled.skops", flips(0, 40))), where=""))
    add(Case("skops-random", model(model_bytes("pooled.skops", lambda b: noise(7))), where=""))
    add(Case("skops-empty-zip", model(model_bytes("pooled.skops", lambda b: _empty_zip())),
             where=""))
    for module, name in (("os", "system"), ("builtins", "eval"), ("subprocess", "Popen"),
                         ("sklearn.preprocessing", "StandardScaler"), ("numpy", "ndarray"),
                         ("builtins", "dict")):
        add(Case(f"skops-crafted-{module}.{name}", model(model_bytes(
            "pooled.skops", _crafted_skops(module, name))), where=""))
    add(Case("skops-a-dict", model(model_bytes("pooled.skops", lambda b: _skops_of({"a": 1}))),
             where=""))
    add(Case("skops-an-array", model(model_bytes(
        "pooled.skops", lambda b: _skops_of(np.zeros(3)))), where=""))

    # -- TOML: mappings and configs
    for seed in range(2):
        add(Case(f"mapping-random-{seed}", with_mapping(noise(seed, 600)),
                 where="line \\d+|byte offset \\d+"))
        add(Case(f"config-random-{seed}", with_config(noise(seed + 10, 600)),
                 where="line \\d+|byte offset \\d+"))
    add(Case("mapping-latin1", with_mapping(
        'extends = "sim-csv"\ndescription = "caf\xe9"\n'.encode("latin-1")),
        where="line \\d+|byte offset \\d+"))
    add(Case("mapping-utf16", with_mapping('extends = "sim-csv"\n'.encode("utf-16")),
             where="line \\d+|byte offset \\d+"))
    add(Case("mapping-cut", with_mapping(b'extends = "sim-c'), where="line \\d+|byte offset \\d+"))
    add(Case("mapping-extends-itself", with_mapping(b'extends = "mapping.toml"\n'),
             where="extends"))
    add(Case("mapping-2mb-column-name", with_mapping(  # tomllib reads 20 MB in ~10 s
        b'extends = "sim-csv"\n[fields]\nx = "' + b"X" * 2_000_000 + b'"\n', fault="log"), where="row 1"))
    add(Case("mapping-1500-chained-extends", with_mapping(lambda d: _chain(d, 1500)),
             where="extends"))
    add(Case("mapping-negative-lane-count", with_mapping(
        b'extends = "sim-csv"\n[lane]\ncount = -3\n'), where="\\[lane\\]|count"))
    add(Case("mapping-rate-negative", with_mapping(
        b'extends = "sim-csv"\n[time]\nunit = "s"\nrate_hz = -25\n'), where="rate_hz|\\[time\\]"))
    add(Case("mapping-field-1e308", with_mapping(b'extends = "sim-csv"\n[fields]\nx = 1e308\n'),
             where="\\[fields\\]|x"))
    add(Case("config-latin1", with_config('[fit]\nmethod = "gr\xe9edy"\n'.encode("latin-1")),
             where="line \\d+|byte offset \\d+"))
    add(Case("config-bad-type", with_config(b'[fit]\ntime_limit = "five"\n'),
             where="\\[fit\\] time_limit"))
    add(Case("config-nan", with_config(b'[fit]\ntime_limit = nan\n'),
             where="\\[fit\\] time_limit"))
    add(Case("config-duplicate-key", with_config(b'[fit]\nmethod = "greedy"\nmethod = "exact"\n'),
             where="line \\d+"))
    add(Case("config-cut", with_config(b'[fit]\nmethod = "gre'), where="line \\d+"))
    add(Case("config-nul", with_config(b'[fit]\nmethod = "gr\x00eedy"\n'),
             where="line \\d+|byte offset \\d+|\\[fit\\] method"))
    return out


def _empty_zip() -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w"):
        pass
    return out.getvalue()
