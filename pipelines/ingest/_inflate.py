"""Compressed input read as a stream under a budget: no gzip file is inflated whole.

A 1 MB `.csv.gz` may hold 1 GiB of one character (a decompression bomb). Ingest reads gzip
through `Inflated`, which hands out bounded reads only, counts what it inflates and refuses
to go past `[ingest] max_decompressed_mb`; a truncated or corrupt stream is an `InputError`
naming the compressed byte offset, not an `OSError`.
"""

from __future__ import annotations

import gzip
import zlib

from pipelines.errors import InputError

GZIP_MAGIC = b"\x1f\x8b"


def is_gzip(name: str | None, data: bytes | None = None) -> bool:
    if data is not None:
        return data[:2] == GZIP_MAGIC
    return bool(name) and name.lower().endswith(".gz")


class Inflated:
    """A read-only binary stream of the inflated bytes of `raw` (a gzip stream), at most
    `budget_mb` MB of them."""

    def __init__(self, raw, label: str, budget_mb: float):
        self._raw = raw
        self._gz = gzip.GzipFile(fileobj=raw, mode="rb")
        self.label = label
        self.budget_mb = budget_mb
        self.budget = int(budget_mb * 1e6)
        self.total = 0

    def _offset(self) -> int | None:
        try:
            return int(self._raw.tell())
        except (OSError, AttributeError, ValueError):
            return None

    def _take(self, call, n: int) -> bytes:
        room = self.budget + 1 - self.total
        n = room if n is None or n < 0 else min(n, room)
        try:
            out = call(max(n, 0))
        except (OSError, EOFError, zlib.error) as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise InputError(f"corrupt or truncated gzip data ({first[:120]}) after "
                             f"{self.total} inflated bytes", file=self.label,
                             offset=self._offset()) from None
        self.total += len(out)
        if self.total > self.budget:
            raise InputError(f"inflates to more than {self.budget_mb:g} MB, the limit for a "
                             f"compressed input (raise it with [ingest] max_decompressed_mb "
                             f"or --max-decompressed-mb)", file=self.label,
                             offset=self._offset())
        return out

    def read(self, n: int = -1) -> bytes:
        return self._take(self._gz.read, n)

    def readline(self, limit: int = -1) -> bytes:
        return self._take(self._gz.readline, limit)

    def close(self) -> None:
        self._gz.close()
        self._raw.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
