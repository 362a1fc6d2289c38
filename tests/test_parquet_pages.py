"""`pipelines.parquet_pages`: our walk over the page CRCs catches what pyarrow's checksumming
reader catches (pyarrow is the brute force), on the tables ers writes."""

from __future__ import annotations

import functools
import io

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines import contracts, parquet_pages


def _table(n: int = 400) -> pl.DataFrame:
    rng = np.random.default_rng(0)
    return pl.DataFrame({"id": [f"w{i:05d}" for i in range(n)],
                         "mode": rng.choice(["lane_keep", "lane_change"], n),
                         "v": rng.normal(0, 1, n),
                         "x": [list(rng.normal(0, 1, 8)) for _ in range(n)]})


@functools.cache
def _written() -> bytes:
    buf = io.BytesIO()
    contracts.write_parquet(_table(), buf)
    return buf.getvalue()


def _pages(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of every page body, by our own walk: the regions a CRC covers."""
    meta = pq.ParquetFile(pa.BufferReader(data)).metadata
    out = []
    buf = memoryview(data)
    for g in range(meta.num_row_groups):
        for c in range(meta.num_columns):
            col = meta.row_group(g).column(c)
            pos = min(o for o in (col.data_page_offset, col.dictionary_page_offset) if o)
            end = pos + col.total_compressed_size
            while pos < end:
                size, _, body = parquet_pages._page_header(buf, pos)
                out.append((body, body + size))
                pos = body + size
    return out


def test_every_page_of_our_files_carries_a_crc_and_others_pass_unchecked(tmp_path):
    written = _written()
    assert parquet_pages.verify(written) == len(_pages(written)) > 4  # dictionary pages too
    path = tmp_path / "t.parquet"
    path.write_bytes(written)
    assert parquet_pages.verify(path) == parquet_pages.verify(io.BytesIO(written).read())
    _table().write_parquet(tmp_path / "polars.parquet")  # polars writes no page CRCs
    assert parquet_pages.verify(tmp_path / "polars.parquet") == 0


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_a_flip_in_any_page_is_caught_like_pyarrow_catches_it(data):
    written = _written()
    pages = _pages(written)
    start, end = data.draw(st.sampled_from(pages))
    flips = data.draw(st.lists(st.integers(start * 8, end * 8 - 1), min_size=1, max_size=6,
                               unique=True))
    bad = bytearray(written)
    for bit in flips:
        bad[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises((pa.ArrowException, OSError), match="CRC|checksum"):
        pq.ParquetFile(pa.BufferReader(bytes(bad)), page_checksum_verification=True).read()
    with pytest.raises(parquet_pages.PageChecksumError) as err:
        parquet_pages.verify(bytes(bad))
    assert err.value.offset < start  # the offset of the page's header


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_anywhere_before_the_footer_ours_refuses_what_pyarrow_refuses(data):
    written = _written()
    """Flips in headers too: whenever pyarrow's checksums refuse the file, so do we."""
    footer = pq.ParquetFile(pa.BufferReader(written)).metadata.serialized_size + 8
    i = data.draw(st.integers(4, len(written) - footer - 1))
    bad = bytearray(written)
    bad[i] ^= 1 << data.draw(st.integers(0, 7))
    try:
        pq.ParquetFile(pa.BufferReader(bytes(bad)), page_checksum_verification=True).read()
    except (pa.ArrowException, OSError) as exc:
        if "CRC" in str(exc) or "checksum" in str(exc):
            with pytest.raises(ValueError):
                parquet_pages.verify(bytes(bad))


def test_a_truncated_file_is_refused():
    written = _written()
    with pytest.raises((ValueError, pa.ArrowException)):
        parquet_pages.verify(written[: len(written) // 2])


def test_a_table_of_no_rows_reads_back_through_the_contract(tmp_path):
    """pyarrow writes one row group of 0 rows whose chunks point at no page: nothing to check,
    and no page header to read there (it was refused as damaged)."""
    windows = pl.DataFrame(schema=contracts.WINDOWS.columns)
    path = contracts.write_table(windows, tmp_path / "windows.parquet", contracts.WINDOWS)
    assert parquet_pages.verify(path) == 0
    back = contracts.read_table(path, contracts.WINDOWS)
    assert back.height == 0 and back.columns == windows.columns
