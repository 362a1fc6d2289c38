"""The chunked (external sort) path gives exactly what the whole-log path gives.

Chunk and bucket sizes are set tiny so that small real files (CSV written by the csv module,
MCAP written by the mcap library) are read in many chunks and sorted in many buckets, with
duplicate and out-of-order rows on both sides of chunk boundaries.
"""

from __future__ import annotations

import gzip
import json
import shutil

import polars as pl
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType, Writer
from test_ingest_files import SIM_HEADER, _schema, _stamp, sim_rows, write_csv, write_sim_mcap

from pipelines import contracts
from pipelines.errors import InputError
from pipelines.ingest import ingest

TINY = {"stream_mb": 0, "chunk_mb": 0.002, "chunk_rows": 40, "bucket_rows": 50, "hold_mb": 0}
WHOLE = {"stream_mb": 1e6, "chunk_mb": 1e6, "chunk_rows": 10**9, "bucket_rows": 10**9}


def _both(tmp_path, src, tiny=TINY, **kw):
    """(summary, frames) of the whole-log path and of the chunked path on `src`."""
    out = []
    for name, sizes in (("whole", WHOLE), ("chunked", tiny)):
        dest = tmp_path / f"out-{name}"
        shutil.rmtree(dest, ignore_errors=True)
        summary = ingest([str(src)], dest, **sizes, **kw)
        files = sorted(dest.glob("*.parquet"))
        meta = [contracts.read_parquet_metadata(f) for f in files]
        assert all(m["ers_stage"] == "ingest" for m in meta)  # reruns know the file as ours
        out.append(((summary["logs"], [{k: v for k, v in m.items() if k != "source"}
                                       for m in meta]), pl.read_parquet(files)))
    return out


def _same(tmp_path, src, **kw):
    (sa, fa), (sb, fb) = _both(tmp_path, src, **kw)
    assert sa == sb
    assert fa.equals(fb)
    return sa[0][0], fa


def _error(tmp_path, src, sizes, **kw) -> str:
    with pytest.raises(InputError) as info:
        ingest([str(src)], tmp_path / "err", **sizes, **kw)
    assert not (tmp_path / "err").exists()
    return str(info.value)


def _messy_rows():
    """A session whose rows are not clean: duplicates and small steps back in time, spread
    through the file so that chunks cut between them."""
    rows = sim_rows(seconds=8.0, traffic=3)
    for i in range(30, len(rows) - 20, 37):
        rows.insert(i + 5, dict(rows[i]))                   # an exact duplicate, later on
        rows[i + 9], rows[i + 13] = rows[i + 13], rows[i + 9]  # a step back in time
    return rows


def test_csv_chunked_equals_whole_with_duplicates_and_reordering(tmp_path):
    src = write_csv(tmp_path / "logs" / "subj01_sess1.csv", _messy_rows(), SIM_HEADER)
    assert src.stat().st_size > 5 * TINY["chunk_mb"] * 1e6  # many chunks
    stats, frames = _same(tmp_path, src)
    assert stats["dropped_duplicates"] > 5
    assert stats["sorted_out_of_order"] > 5
    assert frames.height == stats["rows"]
    assert frames["agent_id"].n_unique() == 4


def test_gzip_csv_is_chunked_too(tmp_path):
    plain = write_csv(tmp_path / "plain.csv", _messy_rows(), SIM_HEADER)
    src = tmp_path / "logs" / "subj01_sess1.csv.gz"
    src.parent.mkdir()
    src.write_bytes(gzip.compress(plain.read_bytes()))
    _same(tmp_path, src)


def test_quoted_newlines_do_not_split_a_record(tmp_path):
    rows = sim_rows(seconds=4.0, traffic=2)
    for r in rows[::7]:
        r["driver_id"] = "subj01"
    header = [*SIM_HEADER, "note"]
    for i, r in enumerate(rows):
        r["note"] = "line one\nline two" if i % 3 == 0 else "plain"
    src = write_csv(tmp_path / "logs" / "subj01_sess1.csv", rows, header)
    _same(tmp_path, src)


def _mcap_messy(path, steps=60, objects=3, back_every=11, dup_every=13, delay=1):
    """The simulator's MCAP layout with some object messages repeated or sent late."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=2048)
        w.start(profile="", library="ers-tests")
        ids = {}
        for role, topic, name in (("ego", "/ego/state", "ers.EgoState"),
                                  ("signal", "/ego/turn_signal", "ers.TurnSignal"),
                                  ("objects", "/traffic/objects", "ers.TrackedObjects")):
            ids[role] = w.register_channel(topic, "json", w.register_schema(
                name, "jsonschema", _schema(name, {})))
        late, held = [], None
        for k in range(steps):
            t = k / 10
            ns = 1_700_000_000 * 10**9 + round(t * 1e9)
            stamp = _stamp(t)
            ego = {"stamp": stamp, "x": 2.0 * k, "y": 0.1 * k, "heading": 0.01, "speed": 20.0,
                   "lane": 1 if k > steps // 2 else 0}
            if k % 17 == 3:  # this ego state arrives after the next one: behind in time
                held = (ns, json.dumps(ego).encode())
            else:
                w.add_message(ids["ego"], ns, json.dumps(ego).encode(), ns)
                if held is not None:
                    w.add_message(ids["ego"], held[0], held[1], ns)
                    held = None
            if k % dup_every == 0:
                w.add_message(ids["ego"], ns, json.dumps(ego).encode(), ns)
            state = "left" if steps // 3 < k <= steps // 2 else "none"
            w.add_message(ids["signal"], ns, json.dumps({"stamp": stamp, "state": state})
                          .encode(), ns)
            objs = {"stamp": stamp, "objects": [
                {"id": f"car{j}", "x": 2.0 * k + 10 * j, "y": 3.5 * (j % 2), "heading": 0.0,
                 "speed": 19.0, "lane": j % 2} for j in range(objects)]}
            data = json.dumps(objs).encode()
            if k % back_every == 5:
                late.append((k + delay, ns, data))  # sent `delay` steps later: behind in time
                continue
            w.add_message(ids["objects"], ns, data, ns)
            for item in [item for item in late if item[0] <= k]:
                w.add_message(ids["objects"], item[1], item[2], ns)
                late.remove(item)
        w.add_metadata("session", {"log_id": "subj01_sess1", "driver_id": "subj01"})
        w.finish()
    return path


@pytest.mark.parametrize("bucket_rows", [50, 9])
def test_mcap_chunked_equals_whole_with_duplicates_and_reordering(tmp_path, bucket_rows):
    src = _mcap_messy(tmp_path / "logs" / "subj01_sess1.mcap")
    stats, frames = _same(tmp_path, src, tiny={**TINY, "bucket_rows": bucket_rows})
    assert stats["dropped_duplicates"] >= 4
    assert stats["sorted_out_of_order"] >= 4
    assert set(frames["blinker"].drop_nulls()) == {"left", "none"}
    assert frames.filter(pl.col("agent_id") != "ego")["blinker"].null_count() == \
        frames.filter(pl.col("agent_id") != "ego").height


@pytest.mark.parametrize("edit, expect", [
    (lambda rows: rows[170].update(x="abc"), "non-numeric value 'abc'"),
    (lambda rows: rows[150].update(t=rows[150]["t"] - 3.0), "time goes backwards"),
    (lambda rows: rows[160].update(blinker="hazard"), "unknown blinker value"),
    (lambda rows: rows[140].update(is_ego="maybe"), "is_ego value"),
    (lambda rows: rows[175].update(log_id="other"), "log_id changes"),
    (lambda rows: rows[120].update(y="inf"), "not a finite number"),
])
@pytest.mark.parametrize("bucket_rows", [50, 8])
def test_csv_errors_are_the_same_in_chunks(tmp_path, edit, expect, bucket_rows):
    rows = sim_rows(seconds=8.0, traffic=3)
    edit(rows)
    if expect == "time goes backwards":  # a second one later, on an agent sorted earlier
        rows[301].update(t=rows[301]["t"] - 4.0)
    else:  # a second error, earlier in the file but ranked later: the first kind wins
        rows[60]["lane"] = 0.5
    src = write_csv(tmp_path / "logs" / "subj01_sess1.csv", rows, SIM_HEADER)
    whole = _error(tmp_path, src, WHOLE)
    assert expect in whole
    assert _error(tmp_path, src, {**TINY, "bucket_rows": bucket_rows}) == whole


@pytest.mark.parametrize("bucket_rows", [50, 9])
def test_mcap_backwards_error_is_the_same_in_chunks(tmp_path, bucket_rows):
    src = _mcap_messy(tmp_path / "logs" / "subj01_sess1.mcap", back_every=17, delay=30)
    whole = _error(tmp_path, src, WHOLE)
    assert "time goes backwards" in whole and "offset" in whole
    assert _error(tmp_path, src, {**TINY, "bucket_rows": bucket_rows}) == whole


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_any_chunking_of_a_shuffled_log_gives_the_same_frames(tmp_path, data):
    rows = sim_rows(seconds=3.0, traffic=data.draw(st.integers(0, 3)))
    n = len(rows)
    for _ in range(data.draw(st.integers(0, 6))):  # duplicates anywhere
        rows.insert(data.draw(st.integers(0, n)), dict(rows[data.draw(st.integers(0, n - 1))]))
    for _ in range(data.draw(st.integers(0, 6))):  # swaps of nearby rows (within tolerance)
        i = data.draw(st.integers(0, len(rows) - 6))
        j = i + data.draw(st.integers(1, 5))
        rows[i], rows[j] = rows[j], rows[i]
    folder = tmp_path / f"h{data.draw(st.integers(0, 10**9))}"
    src = write_csv(folder / "subj01_sess1.csv", rows, SIM_HEADER)
    sizes = {"stream_mb": 0, "chunk_mb": data.draw(st.sampled_from([0.0005, 0.001, 0.003])),
             "chunk_rows": 10, "bucket_rows": data.draw(st.integers(1, 400))}
    got = {}
    for name, kw in (("whole", WHOLE), ("chunked", sizes)):
        try:
            summary = ingest([str(src)], folder / name, **kw)
            got[name] = (summary["logs"], pl.read_parquet(folder / name / "subj01_sess1.parquet"))
        except InputError as exc:  # a swap across a lane or time jump may be refused: alike
            got[name] = str(exc)
    if isinstance(got["whole"], str):
        assert got["chunked"] == got["whole"]
    else:
        assert got["chunked"][0] == got["whole"][0]
        assert got["chunked"][1].equals(got["whole"][1])
    shutil.rmtree(folder)


def test_ers_ingest_takes_the_chunk_settings_from_its_config(tmp_path, ers):
    src = write_csv(tmp_path / "logs" / "messy.csv", _messy_rows())
    conf = tmp_path / "small.toml"
    conf.write_text("[ingest]\nstream_mb = 0.0\nchunk_mb = 0\n")
    proc = ers("ingest", src, "-o", tmp_path / "frames", "--config", conf, expect=2)
    assert "chunk_mb" in proc.stderr.decode() and not (tmp_path / "frames").exists()
    conf.write_text("[ingest]\nstream_mb = 0.0\nchunk_mb = 0.002\nbucket_rows = 7\n")
    ers("ingest", src, "-o", tmp_path / "chunked", "--config", conf)
    ers("ingest", src, "-o", tmp_path / "whole")
    a, b = (pl.read_parquet(sorted((tmp_path / d).glob("*.parquet")))
            for d in ("chunked", "whole"))
    assert a.height > 0 and a.equals(b)


def _traffic_rows(agents: int, steps: int, grouped: bool) -> list[dict]:
    """Many agents, written time-major (every agent at each step) or grouped by agent (as
    NGSIM-style files are), with a few duplicates and small steps back: almost sorted."""
    rows = []
    for k in range(steps):
        for j in range(agents):
            rows.append({"log_id": "subj02_sess1", "driver_id": "subj02",
                         "agent_id": "ego" if j == 0 else f"car{j:03d}",
                         "is_ego": "true" if j == 0 else "false", "t": round(k / 10, 6),
                         "x": 20.0 * k / 10 + 7 * j, "y": 3.5 * (j % 3), "heading": 0.0,
                         "speed": 20.0, "blinker": "none" if j == 0 else "", "lane": j % 3})
    if grouped:
        rows.sort(key=lambda r: r["agent_id"])
    for i in range(17, len(rows) - 3, 97):
        rows[i], rows[i + 1] = rows[i + 1], rows[i]   # neighbours swapped: a step back, or
        rows.insert(i + 2, dict(rows[i + 2]))          # two agents' order; then a duplicate
    return rows


@pytest.mark.parametrize("grouped", [False, True])
@pytest.mark.parametrize("bucket_rows", [10**9, 300])
def test_many_agents_time_major_or_grouped_equal_whole(tmp_path, grouped, bucket_rows):
    """One bucket of 120 agents over ~25 chunks is more slices than are read agent by agent
    (it is read chunk by chunk and sorted); small buckets are read agent by agent. A log
    grouped by agent is spilled without reordering. Each gives the whole-log frames."""
    rows = _traffic_rows(agents=120, steps=40, grouped=grouped)
    src = write_csv(tmp_path / "logs" / "subj02_sess1.csv", rows, SIM_HEADER)
    sizes = {**TINY, "chunk_mb": src.stat().st_size / 25e6, "bucket_rows": bucket_rows}
    summaries, tables = [], []
    for name, kw in (("whole", WHOLE), ("chunked", sizes)):
        summaries.append(ingest([str(src)], tmp_path / name, **kw)["logs"])
        tables.append(pl.read_parquet(tmp_path / name / "subj02_sess1.parquet"))
    assert summaries[0] == summaries[1]
    assert tables[0].equals(tables[1])
    stats = summaries[0][0]
    assert stats["agents"] == 120 and stats["dropped_duplicates"] > 10
    assert (stats["sorted_out_of_order"] > 0) == grouped  # time-major swaps are across agents


def test_byte_order_mark_and_gaps_in_a_streamed_csv(tmp_path):
    """A BOM before the header and an unmapped column read the same in batches."""
    rows = _messy_rows()
    for i, r in enumerate(rows):
        r["note"] = f"n{i}" if i % 5 else ""
    src = write_csv(tmp_path / "logs" / "subj01_sess1.csv", rows, [*SIM_HEADER, "note"])
    src.write_bytes(b"\xef\xbb\xbf" + src.read_bytes())
    _same(tmp_path, src)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from("abc"), st.integers(0, 6)), min_size=1,
                max_size=40), st.booleans())
def test_time_order_shortcuts_agree_with_the_grouped_count(rows, grouped):
    """`time_order`'s shortcuts (a log in time order, or agents in single runs) give what
    counting each agent's rows behind its running maximum gives."""
    from pipelines.ingest import frames

    if grouped:
        rows = sorted(rows, key=lambda r: r[0])
    df = pl.DataFrame({"agent_id": [a for a, _ in rows], "t": [float(t) for _, t in rows]})
    latest: dict[str, float] = {}
    behind = 0
    for agent, t in rows:
        behind += t < latest.get(agent, -1.0)
        latest[agent] = max(latest.get(agent, -1.0), t)
    assert frames.time_order(df, tolerance=10.0)[0] == behind


@pytest.mark.parametrize("hold_mb", [0.01, 100.0])
@pytest.mark.parametrize("kind", ["csv", "mcap"])
def test_chunks_held_in_memory_give_the_same_frames(tmp_path, kind, hold_mb):
    """Sorted chunks kept in memory (all of them, or the first few and the rest on disk)."""
    if kind == "csv":
        src = write_csv(tmp_path / "logs" / "subj01_sess1.csv", _messy_rows(), SIM_HEADER)
    else:
        src = _mcap_messy(tmp_path / "logs" / "subj01_sess1.mcap")
    stats, _ = _same(tmp_path, src, tiny={**TINY, "hold_mb": hold_mb})
    assert stats["dropped_duplicates"] > 0 and stats["sorted_out_of_order"] > 0


@pytest.mark.parametrize("gz", [False, True])
def test_stdin_larger_than_stream_mb_is_read_in_chunks(tmp_path, ers, gz):
    """A CSV on stdin above `stream_mb` streams through the byte chunks (gzip is read whole)
    and gives the frames of the same file on disk."""
    src = write_csv(tmp_path / "logs" / "subj01_sess1.csv", _messy_rows(), SIM_HEADER)
    data = gzip.compress(src.read_bytes()) if gz else src.read_bytes()
    conf = tmp_path / "small.toml"
    conf.write_text("[ingest]\nstream_mb = 0.01\nchunk_mb = 0.002\nbucket_rows = 60\n")
    proc = ers("ingest", "-", "-o", tmp_path / "piped", "--config", conf, "--json",
               stdin=data)
    piped = json.loads(proc.stdout)["logs"][0]
    ers("ingest", src, "-o", tmp_path / "file")
    assert piped["source"] == "<stdin>" and piped["dropped_duplicates"] > 0
    a, b = (pl.read_parquet(tmp_path / d / "subj01_sess1.parquet") for d in ("piped", "file"))
    assert a.equals(b)


def test_stdin_errors_name_the_line_when_streamed(tmp_path, ers):
    rows = _messy_rows()
    rows[250]["x"] = "abc"
    src = write_csv(tmp_path / "subj01_sess1.csv", rows, SIM_HEADER)
    conf = tmp_path / "small.toml"
    conf.write_text("[ingest]\nstream_mb = 0.01\nchunk_mb = 0.002\n")
    piped = ers("ingest", "-", "-o", tmp_path / "piped", "--config", conf,
                stdin=src.read_bytes(), expect=2).stderr.decode()
    whole = ers("ingest", src, "-o", tmp_path / "file", expect=2).stderr.decode()
    assert "non-numeric value 'abc'" in piped and "row 252" in whole
    assert piped.replace("<stdin>", str(src)) == whole


def _in_order_rows(blank_heading: bool = False) -> list[dict]:
    """A session in time order with runs of repeated rows (2 and 3 long), so that pieces of an
    agent start and end inside runs; optionally a few headings left blank (then derived)."""
    rows = sim_rows(seconds=8.0, traffic=3)
    for i in range(len(rows) - 8, 10, -23):
        rows[i + 1:i + 1] = [dict(rows[i]) for _ in range(1 + i % 2)]
    if blank_heading:
        for r in rows[40::50]:
            r["heading"] = ""
    return rows


@pytest.mark.parametrize("bucket_rows", [7, 9, 30])
@pytest.mark.parametrize("rows", ["in order", "steps back", "blank heading"])
def test_agents_larger_than_a_bucket_equal_whole(tmp_path, bucket_rows, rows):
    """Agents of ~100 rows with buckets of 7-30 rows are finished a piece at a time: rows
    that may still be overtaken (within the tolerance of the latest time) are carried into
    the next piece, repeats across pieces are dropped as within one. An agent whose heading
    must be derived from its motion is finished whole. Either way: the whole log's frames."""
    made = {"in order": _in_order_rows, "steps back": _messy_rows,
            "blank heading": lambda: _in_order_rows(blank_heading=True)}[rows]()
    src = write_csv(tmp_path / "logs" / "subj01_sess1.csv", made, SIM_HEADER)
    stats, _ = _same(tmp_path, src, tiny={**TINY, "bucket_rows": bucket_rows})
    assert stats["dropped_duplicates"] > 5
    assert (stats["sorted_out_of_order"] > 0) == (rows == "steps back")


@pytest.mark.parametrize("bucket_rows", [11, 50])
def test_mcap_agents_larger_than_a_bucket_equal_whole(tmp_path, bucket_rows):
    """The ego (with its turn signal joined) and the traffic, each longer than a bucket."""
    src = write_sim_mcap(tmp_path / "logs", seconds=8.0, traffic=3)
    stats, frames = _same(tmp_path, src, tiny={**TINY, "bucket_rows": bucket_rows})
    assert stats["rows"] == 320 and set(frames["blinker"].drop_nulls()) == {"left", "none"}
