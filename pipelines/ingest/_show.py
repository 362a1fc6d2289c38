"""Values quoted in error messages: escaped and shortened, so no message carries raw bytes.

Every ingest error that echoes something read from a file (a field, a header, a key) passes it
through `show`; `one_line` is the last guard on a whole message. A binary file handed to the
CSV reader, or a 20 MB field, then gives one short readable line on a terminal.
"""

from __future__ import annotations

import re

MAX_VALUE = 80  # characters of one quoted value
MAX_LINE = 600  # characters of one whole message
_UNPRINTABLE = re.compile(r"[^\x20-\x7e\u00a0-\ud7ff\ue000-\ufffd]")


def _escape(text: str) -> str:
    """Characters outside the common printable ranges escaped, unless Python calls them
    printable (letters and symbols beyond the BMP stay as they are)."""
    return _UNPRINTABLE.sub(lambda m: m.group() if m.group().isprintable()
                            else m.group().encode("unicode_escape").decode("ascii"), text)


def show(value, limit: int = MAX_VALUE, ascii: bool = False) -> str:
    """`value` quoted as Python would (`'abc'`, `12.5`, `None`), non-printable characters
    escaped (`\\x00`, `\\n`), and cut to about `limit` characters with the full length said.
    Bytes are shown as text where they are UTF-8, or (`ascii`) every non-ASCII byte escaped."""
    if isinstance(value, bytes):  # cut before escaping: the length said is in bytes
        keep = value[: limit // 2]
        text = keep.decode("ascii" if ascii else "utf-8", errors="backslashreplace")
        more = f"... ({len(value)} bytes)" if len(value) > len(keep) else ""
        return "'" + _escape(text).replace("'", "\\'") + "'" + more
    if ascii and isinstance(value, str):
        value = value.encode("ascii", errors="backslashreplace").decode("ascii")
    if not isinstance(value, str):
        text = repr(value)
        return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"
    size = len(value)
    cut = value[: limit]
    text = "'" + _escape(cut).replace("'", "\\'") + "'"
    if size > limit:
        text += f"... ({size} characters)"
    return text


def show_list(values, limit: int = 12) -> str:
    """Up to `limit` values, each `show`n, comma-separated (with how many more there are)."""
    values = list(values)
    out = ", ".join(show(v, 40) for v in values[:limit])
    return out + (f", ... ({len(values)} in all)" if len(values) > limit else "")


def one_line(message: str, limit: int = MAX_LINE) -> str:
    """`message` as one printable line of at most about `limit` characters."""
    text = _escape(message)
    return text if len(text) <= limit else f"{text[:limit]}... (message cut)"
