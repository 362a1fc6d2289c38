"""Unit and property tests of the small stream and message helpers of ingest."""

from __future__ import annotations

import gzip
import io
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.errors import InputError
from pipelines.ingest._inflate import Inflated
from pipelines.ingest._show import MAX_LINE, one_line, show
from pipelines.ingest._source import Prefixed

_RAW = re.compile(r"[\x00-\x1f\x7f-\x9f]")


@given(st.one_of(st.text(), st.binary(), st.floats(), st.integers()),
       st.integers(4, 200))
@settings(max_examples=300, deadline=None)
def test_show_is_printable_short_and_keeps_short_text(value, limit):
    out = show(value, limit)
    assert not _RAW.search(out)
    assert len(out) <= 4 * limit + 40  # escapes may grow a character to \U0001f600
    if isinstance(value, str) and len(value) <= limit and value.isprintable() \
            and "'" not in value and "\\" not in value:
        assert out == f"'{value}'"


@given(st.text())
@settings(max_examples=200, deadline=None)
def test_one_line_is_one_printable_line(text):
    out = one_line(text)
    assert "\n" not in out and not _RAW.search(out)
    assert len(out) <= MAX_LINE + 20


@given(st.binary(max_size=300), st.integers(0, 300),
       st.lists(st.tuples(st.booleans(), st.integers(-1, 40)), max_size=40))
@settings(max_examples=300, deadline=None)
def test_prefixed_reads_like_one_file(data, split, calls):
    """Head then stream reads exactly as the whole bytes would, lines with limits too."""
    split = min(split, len(data))
    a, b = Prefixed(data[:split], io.BytesIO(data[split:])), io.BytesIO(data)
    for line, n in calls:
        if line:
            assert a.readline(n) == b.readline(n)
        else:
            assert a.read(n) == b.read(n)
    assert a.read() == b.read()


@given(st.binary(max_size=5000), st.lists(st.integers(1, 700), min_size=1, max_size=30))
@settings(max_examples=100, deadline=None)
def test_inflated_gives_the_bytes_and_keeps_the_budget(data, sizes):
    packed = gzip.compress(data)
    budget = 0.001  # 1000 bytes
    stream = Inflated(io.BytesIO(packed), "x.csv.gz", budget)
    got = b""
    try:
        for n in sizes * 20:
            piece = stream.read(n)
            if not piece:
                break
            got += piece
        got += stream.read()
    except InputError as exc:
        assert len(data) > 1000 and "more than 0.001 MB" in str(exc)
        assert len(got) <= 1000
        return
    assert got == data and len(data) <= 1000


def test_inflated_names_the_offset_of_a_truncated_stream():
    packed = gzip.compress(bytes(range(256)) * 400)
    stream = Inflated(io.BytesIO(packed[: len(packed) // 2]), "x.csv.gz", 100)
    with pytest.raises(InputError, match=r"x.csv.gz, byte offset \d+: corrupt or truncated"):
        while stream.read(1000):
            pass
