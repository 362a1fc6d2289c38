"""Bad input through the real CLI: one line on stderr naming the file and where, exit code 2,
no output for that log; `--on-error skip` writes the others and lists the skipped ones."""

from __future__ import annotations

import json
import os

import polars as pl
import pytest
from test_ingest_files import (
    SIM_HEADER,
    read_frames,
    sim_rows,
    write_csv,
    write_sim_csv,
    write_sim_mcap,
)


def _one_error_line(proc) -> str:
    lines = [ln for ln in proc.stderr.decode().splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith("ers: error: ")
    return lines[0]


def _fails(ers, tmp_path, *args):
    proc = ers("ingest", *args, "-o", tmp_path / "out", expect=2)
    line = _one_error_line(proc)
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").glob("*.parquet"))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.ingest-")]
    return line


def _csv_with(tmp_path, edit, name="subj01_sess1.csv"):
    rows = sim_rows()
    edit(rows)
    return write_csv(tmp_path / "logs" / name, rows, SIM_HEADER)


def test_missing_column_lists_what_exists(tmp_path, ers):
    rows = sim_rows()
    header = [c for c in SIM_HEADER if c != "speed"]
    path = write_csv(tmp_path / "logs" / "a.csv", rows, header)
    line = _fails(ers, tmp_path, path, "--mapping", "sim-csv")
    assert str(path) in line and "missing column 'speed'" in line and "'heading', 'blinker'" in line


def test_misnamed_column_is_not_auto_detected_and_presets_are_listed(tmp_path, ers):
    rows = [{("X" if k == "x" else k): v for k, v in r.items()} for r in sim_rows()]
    path = write_csv(tmp_path / "logs" / "a.csv", rows)
    line = _fails(ers, tmp_path, path)
    assert str(path) in line and "sim-csv" in line and "ngsim" in line and "X" in line
    line = _fails(ers, tmp_path, path, "--mapping", "sim-csv")
    assert "missing column 'x'" in line and ", 'X'," in line


def test_non_numeric_value_names_the_line(tmp_path, ers):
    path = _csv_with(tmp_path, lambda rows: rows[7].update(y="abc"))
    line = _fails(ers, tmp_path, path)
    assert f"{path}, row 9, column 'y': non-numeric value 'abc'" in line


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_value_names_the_line(tmp_path, ers, value):
    path = _csv_with(tmp_path, lambda rows: rows[4].update(x=value))
    line = _fails(ers, tmp_path, path)
    assert f"{path}, row 6, column 'x'" in line and "not a finite number" in line


def test_missing_value_in_a_required_column(tmp_path, ers):
    path = _csv_with(tmp_path, lambda rows: rows[3].update(t=""))
    assert f"{path}, row 5, column 't': missing value" in _fails(ers, tmp_path, path)


@pytest.mark.parametrize("content", [b"", ",".join(SIM_HEADER).encode() + b"\n"])
def test_empty_file(tmp_path, ers, content):
    path = tmp_path / "logs" / "subj01_sess1.csv"
    path.parent.mkdir()
    path.write_bytes(content)
    line = _fails(ers, tmp_path, path)
    assert str(path) in line and ("empty file" in line or "no data rows" in line)


def test_duplicates_are_dropped_and_disorder_sorted_and_counted(tmp_path, ers):
    rows = sim_rows()
    rows.insert(10, dict(rows[9]))          # exact duplicate of one row
    rows.insert(21, dict(rows[20], x=-1))   # same agent and time, other values: first kept
    rows[30], rows[33] = rows[33], rows[30]  # two ego rows swapped (0.1 s back)
    path = write_csv(tmp_path / "logs" / "subj01_sess1.csv", rows, SIM_HEADER)
    proc = ers("ingest", path, "-o", tmp_path / "out", "--json")
    log = json.loads(proc.stdout)["logs"][0]
    assert log["dropped_duplicates"] == 2 and log["sorted_out_of_order"] == 1
    df = read_frames(tmp_path / "out")
    assert df.height == 180 and (df["x"] >= 0).all()
    for _, g in df.group_by("agent_id"):
        assert g["t"].is_sorted() and g["t"].n_unique() == g.height


def test_time_going_backwards_beyond_tolerance(tmp_path, ers):
    path = _csv_with(tmp_path, lambda rows: rows[60].update(t=1.0))  # ego at t=2.0 -> 1.0
    line = _fails(ers, tmp_path, path)
    assert f"{path}, row 62, column 't'" in line and "backwards" in line and "0.5 s" in line


def test_unknown_blinker_value(tmp_path, ers):
    path = _csv_with(tmp_path, lambda rows: rows[12].update(blinker="hazard"))
    line = _fails(ers, tmp_path, path)
    assert f"{path}, row 14, column 'blinker'" in line and "'hazard'" in line


def test_truncated_mcap_names_the_offset(tmp_path, ers):
    path = write_sim_mcap(tmp_path / "logs", chunk_size=2000)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    line = _fails(ers, tmp_path, path)
    assert str(path) in line and "byte offset" in line and "truncated MCAP" in line


def test_corrupt_mcap_names_the_offset(tmp_path, ers):
    path = write_sim_mcap(tmp_path / "logs", chunk_size=2000)
    data = bytearray(path.read_bytes())
    for i in range(len(data) // 3, len(data) // 3 + 40):
        data[i] ^= 0x5A
    path.write_bytes(bytes(data))
    line = _fails(ers, tmp_path, path)
    assert str(path) in line and "byte offset" in line and "MCAP" in line


def test_unknown_encoding(tmp_path, ers):
    path = write_sim_mcap(tmp_path / "logs", encoding="msgpack")
    line = _fails(ers, tmp_path, path)
    assert str(path) in line and "unknown message encoding 'msgpack'" in line


def test_topic_that_is_not_there(tmp_path, ers):
    path = write_sim_mcap(tmp_path / "logs", topics=("signal", "objects"))
    line = _fails(ers, tmp_path, path, "--mapping", "sim-mcap")
    assert str(path) in line and "topic '/ego/state'" in line and "/traffic/objects" in line


def test_mapping_with_an_unknown_key(tmp_path, ers):
    path = write_sim_csv(tmp_path / "logs")
    bad = tmp_path / "m.toml"
    bad.write_text('extends = "sim-csv"\n[units]\nlenght = "ft"\n')
    line = _fails(ers, tmp_path, path, "--mapping", bad)
    assert str(bad) in line and "unknown mapping key 'lenght' in [units]" in line


def test_skip_writes_the_others_and_lists_the_skipped(tmp_path, ers):
    good = write_sim_csv(tmp_path / "logs", "subj01_sess1")
    write_sim_mcap(tmp_path / "logs", "subj02_sess1")
    bad = _csv_with(tmp_path, lambda rows: rows[2].update(x="?"), name="subj03_sess1.csv")
    proc = ers("ingest", tmp_path / "logs", "-o", tmp_path / "out", "--on-error", "skip",
               "--json", "--jobs", "2")
    summary = json.loads(proc.stdout)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()
                  if not p.name.startswith(".")) == \
        ["subj01_sess1.parquet", "subj02_sess1.parquet"]
    assert [s["source"] for s in summary["skipped"]] == [str(bad)]
    assert "row 4" in summary["skipped"][0]["error"]
    assert summary["logs"][0]["source"] == str(good)
    assert "skipped" in proc.stderr.decode()
    # without skip the same run fails and leaves the earlier output untouched
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "out").iterdir()}
    ers("ingest", tmp_path / "logs", "-o", tmp_path / "out", expect=2)
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "out").iterdir()} == before


def test_rerun_replaces_and_leaves_no_stale_files(tmp_path, ers):
    write_sim_csv(tmp_path / "logs", "subj01_sess1")
    old = write_sim_csv(tmp_path / "logs", "subj02_sess1")
    out = tmp_path / "out"
    ers("ingest", tmp_path / "logs", "-o", out, "-q")
    mine = out / "notes.parquet"
    pl.DataFrame({"a": [1]}).write_parquet(mine)  # not ours: kept
    os.remove(old)
    proc = ers("ingest", tmp_path / "logs", "-o", out, "--json")
    assert json.loads(proc.stdout)["removed"] == ["subj02_sess1.parquet"]
    assert sorted(p.name for p in out.iterdir()
                  if not p.name.startswith(".")) == ["notes.parquet", "subj01_sess1.parquet"]
