"""Check the CRC32 of every page of a Parquet file without decoding it.

ers writes its Parquet files with a checksum on every page (`contracts.write_parquet`). pyarrow
can verify them while it reads, but its reader is about twice as slow as polars' on our tables;
walking the pages ourselves (the footer gives each column chunk's extent, each page header its
compressed size and CRC) costs one CRC32 pass over the bytes (ISA-L's, at several GB/s), after
which polars reads the file.
Pages without a CRC (files of other writers) are not checked, as pyarrow does.
"""

from __future__ import annotations

import mmap
from pathlib import Path
from typing import BinaryIO

from isal.isal_zlib import crc32  # zlib's CRC32, about four times as fast


class PageChecksumError(ValueError):
    """A page's bytes do not match the CRC32 in its header (`offset`: the page's header)."""

    def __init__(self, offset: int):
        super().__init__(f"page checksum mismatch in the page at byte offset {offset}")
        self.offset = offset


def verify(source: str | Path | bytes | BinaryIO) -> int:
    """Raise `PageChecksumError` at the first page whose CRC32 differs; return the pages checked.

    `source` is a path, the file's bytes, or a binary file object. A damaged footer or page
    header raises `ValueError` (or pyarrow's error for the footer)."""
    import pyarrow.parquet as pq

    if isinstance(source, (str, Path)):
        with open(source, "rb") as fh:
            if not fh.seek(0, 2):
                raise ValueError("empty file")
            with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                return _walk(memoryview(mm), pq.ParquetFile(fh).metadata)
    data = source if isinstance(source, (bytes, bytearray, memoryview)) else source.read()
    import pyarrow as pa

    return _walk(memoryview(data), pq.ParquetFile(pa.BufferReader(data)).metadata)


def _walk(buf: memoryview, meta) -> int:
    checked = 0
    try:
        for rg in range(meta.num_row_groups):
            group = meta.row_group(rg)
            if group.num_rows == 0:  # a table of no rows: its chunks point at no pages
                continue
            for c in range(group.num_columns):
                col = group.column(c)
                start = col.data_page_offset
                if col.has_dictionary_page and col.dictionary_page_offset:
                    start = min(start, col.dictionary_page_offset)
                end = start + col.total_compressed_size
                if start < 0 or end > len(buf):
                    raise ValueError(f"column chunk outside the file at byte offset {start}")
                pos = start
                while pos < end:
                    size, crc, body = _page_header(buf, pos)
                    if body + size > end:
                        raise ValueError(f"page at byte offset {pos} runs past its column chunk")
                    if crc is not None:
                        if crc32(buf[body:body + size]) != crc & 0xFFFFFFFF:
                            raise PageChecksumError(pos)
                        checked += 1
                    pos = body + size
    finally:
        buf.release()
    return checked


# Thrift compact protocol: just enough to read PageHeader's fields 3 (compressed_page_size)
# and 4 (crc) and to skip the rest.

_STOP, _TRUE, _FALSE, _BYTE, _I16, _I32, _I64, _DOUBLE, _BINARY, _LIST, _SET, _MAP, _STRUCT = \
    range(13)


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise ValueError(f"damaged page header near byte offset {pos}")
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if not b & 0x80:
            return value, pos
        shift += 7


def _zigzag(n: int) -> int:
    return (n >> 1) ^ -(n & 1)


def _page_header(buf: memoryview, pos: int) -> tuple[int, int | None, int]:
    """(compressed page size, crc or None, offset of the page body) of the header at `pos`."""
    size = crc = None
    field = 0
    while True:
        if pos >= len(buf):
            raise ValueError(f"damaged page header near byte offset {pos}")
        byte = buf[pos]
        pos += 1
        kind = byte & 0x0F
        if kind == _STOP:
            break
        delta = byte >> 4
        if delta:
            field += delta
        else:
            raw, pos = _varint(buf, pos)
            field = _zigzag(raw)
        if field in (3, 4) and kind == _I32:
            raw, pos = _varint(buf, pos)
            if field == 3:
                size = _zigzag(raw)
            else:
                crc = _zigzag(raw)
        else:
            pos = _skip(buf, pos, kind)
    if size is None or size < 0:
        raise ValueError(f"page header without a size at byte offset {pos}")
    return size, crc, pos


def _skip(buf: memoryview, pos: int, kind: int, depth: int = 0) -> int:
    if depth > 32:
        raise ValueError(f"damaged page header near byte offset {pos}")
    if kind in (_TRUE, _FALSE):
        return pos
    if kind == _BYTE:
        return pos + 1
    if kind in (_I16, _I32, _I64):
        return _varint(buf, pos)[1]
    if kind == _DOUBLE:
        return pos + 8
    if kind == _BINARY:
        n, pos = _varint(buf, pos)
        return pos + n
    if kind in (_LIST, _SET):
        head = buf[pos]
        pos += 1
        n, elem = head >> 4, head & 0x0F
        if n == 15:
            n, pos = _varint(buf, pos)
        for _ in range(n):
            pos = pos + 1 if elem in (_TRUE, _FALSE) else _skip(buf, pos, elem, depth + 1)
        return pos
    if kind == _MAP:
        n, pos = _varint(buf, pos)
        if n:
            types = buf[pos]
            pos += 1
            for _ in range(n):
                pos = _skip(buf, pos, types >> 4, depth + 1)
                pos = _skip(buf, pos, types & 0x0F, depth + 1)
        return pos
    if kind == _STRUCT:
        while True:
            if pos >= len(buf):
                raise ValueError(f"damaged page header near byte offset {pos}")
            byte = buf[pos]
            pos += 1
            if byte & 0x0F == _STOP:
                return pos
            if not byte >> 4:
                pos = _varint(buf, pos)[1]
            pos = _skip(buf, pos, byte & 0x0F, depth + 1)
    raise ValueError(f"damaged page header near byte offset {pos}")
