"""Bad and hostile input at ingest: every case exits 2 with one line naming the file and the
row or byte offset, writes nothing, and echoes no raw bytes (issues 18 and 19)."""

from __future__ import annotations

import gzip
import re
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest
from test_ingest_files import SIM_HEADER, sim_rows, write_csv, write_sim_csv, write_sim_mcap

from conftest import ROOT

_RAW = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f\ufffd]")


def refused(ers, tmp_path, src, *args, names=None, where=None) -> str:
    """Run ingest on `src`, expect exit 2 and one clean line; return it."""
    out = tmp_path / "out"
    proc = ers("ingest", src, "-o", out, *args, expect=2)
    err = proc.stderr.decode("utf-8")
    lines = err.strip().splitlines()
    assert len(lines) == 1, err[:2000]
    line = lines[0]
    assert not _RAW.search(line), line
    assert len(line) < 1200, len(line)
    assert str(names or src) in line, line
    if where is not None:
        assert re.search(where, line), line
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]
    return line


def _sim(tmp_path, edit=None, **kw):
    rows = sim_rows(seconds=3.0, **kw)
    if edit:
        edit(rows)
    return write_csv(tmp_path / "logs" / "subj01_sess1.csv", rows, SIM_HEADER)


@pytest.mark.parametrize("seed", range(8))
def test_random_bytes_named_csv(tmp_path, ers, seed):
    src = tmp_path / f"noise{seed}.csv"
    src.write_bytes(np.random.default_rng(seed).bytes(4000))
    refused(ers, tmp_path, src, where=r"row \d+|byte offset \d+")


def test_an_mcap_file_given_to_a_csv_mapping(tmp_path, ers):
    src = write_sim_mcap(tmp_path / "logs")
    line = refused(ers, tmp_path, src, "--mapping", "sim-csv", where="byte offset 0")
    assert "this is an MCAP file, not a CSV" in line


def test_lane_of_1e12(tmp_path, ers):
    src = _sim(tmp_path, lambda rows: rows[7].update(lane=1e12))
    line = refused(ers, tmp_path, src, where="row 9, column 'lane'")
    assert "lane 1e+12 is not a lane number" in line


@pytest.mark.parametrize("column,value,what", [
    ("x", 1e308, r"\|x\| >= 1e\+07 m"), ("y", -2e7, r"\|y\| >= 1e\+07 m"),
    ("speed", 400.0, r"\|speed\| >= 150 m/s")])
def test_absurd_positions_and_speeds(tmp_path, ers, column, value, what):
    src = _sim(tmp_path, lambda rows: rows[11].update({column: value}))
    line = refused(ers, tmp_path, src, where=f"row 13, column '{column}'")
    assert re.search(what, line)


def test_absurd_positions_in_feet_are_judged_in_metres(tmp_path, ers):
    rows = [{"t": 0.1 * k, "agent_id": "a", "x": 3e7 + k, "y": 0.0} for k in range(20)]
    src = write_csv(tmp_path / "ft.csv", rows)  # 3e7 ft = 9,144 km: a position
    (tmp_path / "m.toml").write_text('extends = "generic-csv"\n[units]\nlength = "ft"\n')
    ers("ingest", src, "-o", tmp_path / "ok", "--mapping", tmp_path / "m.toml")
    (tmp_path / "m.toml").write_text('extends = "generic-csv"\n')
    refused(ers, tmp_path, src, "--mapping", tmp_path / "m.toml", where="row 2, column 'x'")


def _gz(tmp_path, name="subj01_sess1.csv.gz"):
    src = write_sim_csv(tmp_path / "plain", seconds=20.0)
    path = tmp_path / "logs" / name
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(gzip.compress(src.read_bytes()))
    return path


@pytest.mark.parametrize("damage", ["truncated", "corrupt"])
def test_truncated_or_corrupt_gzip(tmp_path, ers, damage):
    path = _gz(tmp_path)
    data = bytearray(path.read_bytes())
    if damage == "truncated":
        data = data[: len(data) // 2]
    else:
        data[len(data) // 2: len(data) // 2 + 64] = bytes(64)
    path.write_bytes(bytes(data))
    line = refused(ers, tmp_path, path, where=r"byte offset \d+")
    assert "corrupt or truncated gzip data" in line


def test_non_utf8_mapping(tmp_path, ers):
    mapping = tmp_path / "m.toml"
    data = b'extends = "sim-csv"\nname = "caf\xe9"\n'
    mapping.write_bytes(data)
    at = data.index(b"\xe9")
    line = refused(ers, tmp_path, _sim(tmp_path), "--mapping", mapping, names=mapping,
                   where=f"byte offset {at}")
    assert "not UTF-8" in line


def test_extends_chained_1500_times_and_in_a_cycle(tmp_path, ers):
    maps = tmp_path / "maps"
    maps.mkdir()
    for i in range(1500):
        (maps / f"m{i}.toml").write_text(f'extends = "m{i + 1}.toml"\n' if i < 1499 else
                                         'extends = "sim-csv"\n')
    line = refused(ers, tmp_path, _sim(tmp_path), "--mapping", maps / "m0.toml",
                   names=maps / "m31.toml")
    assert "more than 32 mappings chained" in line
    (maps / "a.toml").write_text('extends = "b.toml"\n')
    (maps / "b.toml").write_text('extends = "a.toml"\n')
    line = refused(ers, tmp_path, _sim(tmp_path), "--mapping", maps / "a.toml",
                   names=maps / "b.toml")
    assert "loops back" in line


def test_last_row_cut_mid_line(tmp_path, ers):
    src = _sim(tmp_path)
    data = src.read_bytes().rstrip(b"\r\n")
    cut = data[: data.rfind(b",", 0, data.rfind(b","))]  # lane and blinker cut off
    src.write_bytes(cut)
    rows = data.count(b"\n")  # the header is line 1; the cut line is rows + 1
    line = refused(ers, tmp_path, src, where=f"row {rows + 1}")
    fields = cut.rsplit(b"\n", 1)[-1].count(b",") + 1
    assert f"cut short: {fields} of 11 fields" in line and fields < 11
    conf = tmp_path / "c.toml"  # the chunked path finds it too
    conf.write_text("[ingest]\nstream_mb = 0\nchunk_mb = 0.002\n")
    refused(ers, tmp_path, src, "--config", conf, where=f"row {rows + 1}")


def test_duplicate_header(tmp_path, ers):
    rows = sim_rows(seconds=1.0)
    src = tmp_path / "dup.csv"
    text = ",".join(SIM_HEADER + ["x"]) + "\n" + "".join(
        ",".join(str(r[k]) for k in SIM_HEADER) + ",0\n" for r in rows)
    src.write_text(text)
    line = refused(ers, tmp_path, src, where="row 1, column 'x'")
    assert "appears 2 times in the header (fields 6, 12)" in line


def test_nul_bytes_inside_agent_ids(tmp_path, ers):
    src = _sim(tmp_path, lambda rows: rows[4].update(agent_id="car\x000"))
    line = refused(ers, tmp_path, src, where="row 6, column 'agent_id'")
    assert "'car\\x000' holds a control character" in line


@pytest.mark.parametrize("toml,what", [
    ('[time]\nunit = "frame"\nrate_hz = -25\n', "rate_hz = -25.0"),
    ('[lane]\nnumbering = "left_to_right"\ncount = -3\n', "count = -3"),
    ('[blinker]\nlead_time = nan\n', "lead_time"),
])
def test_mapping_values_out_of_range(tmp_path, ers, toml, what):
    mapping = tmp_path / "m.toml"
    mapping.write_text('extends = "generic-csv"\n' + toml)
    line = refused(ers, tmp_path, _sim(tmp_path), "--mapping", mapping, names=mapping)
    assert what in line


def test_a_20_mb_field_is_not_echoed(tmp_path, ers):
    src = _sim(tmp_path, lambda rows: rows[2].update(x="a" * 20_000_000))
    line = refused(ers, tmp_path, src, where="row 4, column 'x'")
    assert "(20000000 characters)" in line


def _bomb(path, header: bytes = b"", gib: float = 1.0):
    """A gzip file of `header` and then `gib` GiB of one character, built from one
    compressed block repeated (so no test inflates a gigabyte to build it)."""
    block = b"a" * (1 << 20)
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = c.compress(header) + c.flush(zlib.Z_FULL_FLUSH) if header else b""
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    body = c.compress(block) + c.flush(zlib.Z_FULL_FLUSH)
    n = int(gib * 1024)
    crc = zlib.crc32(header)
    for _ in range(n):
        crc = zlib.crc32(block, crc)
    end = zlib.compressobj(9, zlib.DEFLATED, -15).flush(zlib.Z_FINISH)
    size = (len(header) + n * len(block)) & 0xFFFFFFFF
    path.write_bytes(b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x02\xff" + head + body * n + end +
                     struct.pack("<II", crc, size))
    return path


def _peak_rss_mb(args) -> tuple[int, bytes, float]:
    """(exit code, stderr, peak RSS in MB) of `ers ARGS` in a child of a fresh process."""
    probe = ("import resource, subprocess, sys\n"
             "p = subprocess.run([sys.executable, '-m', 'ers_cli', *sys.argv[1:]],"
             " capture_output=True)\n"
             "sys.stderr.buffer.write(p.stderr)\n"
             "print(p.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n")
    proc = subprocess.run([sys.executable, "-c", probe, *map(str, args)], cwd=ROOT,
                          capture_output=True, timeout=300, check=False)
    code, rss = proc.stdout.split()
    return int(code), proc.stderr, int(rss) / 1024


@pytest.mark.parametrize("header", [b"", b"log_id,agent_id,t,x,y\n"])
def test_gzip_bomb_is_refused_in_bounded_memory(tmp_path, header):
    path = _bomb(tmp_path / "bomb.csv.gz", header)
    assert path.stat().st_size < 1_200_000
    code, err, rss = _peak_rss_mb(["ingest", path, "-o", tmp_path / "out", "--mapping",
                                   "generic-csv"])
    line = err.decode().strip()
    assert code == 2 and len(line.splitlines()) == 1 and len(line) < 400, line[:400]
    assert str(path) in line and ("row 1" in line if not header else "row 2" in line)
    assert rss <= 500, rss
    assert not (tmp_path / "out").exists()


def test_decompressed_size_budget(tmp_path, ers):
    path = _gz(tmp_path)
    assert len(gzip.decompress(path.read_bytes())) > 20_000
    line = refused(ers, tmp_path, path, "--max-decompressed-mb", "0.02",
                   where=r"byte offset \d+")
    assert "more than 0.02 MB" in line and "--max-decompressed-mb" in line
    assert "max_decompressed_mb" in line
    ers("ingest", path, "-o", tmp_path / "ok", "--max-decompressed-mb", "5")


def test_latin1_bytes_name_their_line_and_offset(tmp_path, ers):
    src = tmp_path / "latin.csv"
    data = b"t,agent_id,x,y\n0,a,1,2\n0.1,caf\xe9,2,2\n"
    src.write_bytes(data)
    line = refused(ers, tmp_path, src, "--mapping", "generic-csv", where="row 3")
    at = data.index(b"\xe9")
    assert f"'\\xe9,2,' at byte offset {at}" in line
