"""One exception family for everything the library refuses to do.

The CLI maps `InputError` (and `UsageError`) to exit code 2 and any other `ErsError` to 1, printing
the message as one line; so messages carry the evidence: file, row or byte offset, column, value.
"""

from __future__ import annotations

from pathlib import Path


class ErsError(Exception):
    """Root of every error ers raises on purpose."""


class UsageError(ErsError):
    """An option, a config value or a combination of them that cannot work."""


class InputError(ErsError):
    """Bad input data: names the file and, where known, the row, column or byte offset."""

    def __init__(
        self,
        message: str,
        *,
        file: str | Path | None = None,
        row: int | None = None,
        column: str | None = None,
        offset: int | None = None,
    ):
        self.file = None if file is None else str(file)
        self.row = row
        self.column = column
        self.offset = offset
        self.reason = message
        where = []
        if self.file is not None:
            where.append(printable(self.file, 1000))
        if row is not None:
            where.append(f"row {row}")
        if offset is not None:
            where.append(f"byte offset {offset}")
        if column is not None:
            where.append(f"column '{printable(str(column))}'")
        super().__init__(f"{', '.join(where)}: {message}" if where else message)


def printable(text: str, limit: int = 80) -> str:
    """`text` with control characters escaped and cut to `limit` characters (the length
    said): a column named by a hostile header or mapping stays one short line."""
    shown = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text[:limit])
    return shown if len(text) <= limit else f"{shown}... ({len(text)} characters)"


class SolverError(ErsError):
    """The optimiser failed in a way that is not the input's fault (exit code 1)."""
