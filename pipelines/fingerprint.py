"""Which training windows a table of sets was fitted on, so evaluate can refuse other ones.

`ers fit` stores, per mode, the number of training windows and a SHA-256 over their sorted
window ids and x/y positions in the sets' Parquet key-value metadata (`ers_train_fingerprint`,
a JSON object). `ers evaluate` recomputes it from the windows it is given: sets fitted on other
windows (another segmentation, another split, another dataset) would be scored against a
baseline and a training set they never saw, so a mismatch is bad input unless accepted.
"""

from __future__ import annotations

import hashlib
import json
import logging
from typing import Any

import polars as pl

from pipelines.conditioning import base_mode
from pipelines.errors import InputError

log = logging.getLogger("ers")

METADATA_KEY = "ers_train_fingerprint"


def train_fingerprint(windows: pl.DataFrame, modes: list[str]) -> dict[str, dict[str, Any]]:
    """{mode: {"n": training windows, "sha256": digest of their ids and positions}}."""
    train = windows.filter(pl.col("split") == "train")
    out = {}
    for mode in sorted(modes):
        part = train.filter(pl.col("mode") == mode).select("window_id", "x", "y")
        part = part.sort("window_id")
        digest = hashlib.sha256("\n".join(part["window_id"].to_list()).encode())
        for name in ("x", "y"):
            col = part[name]
            digest.update(col.list.len().to_numpy().astype("<i8").tobytes())
            digest.update(col.explode().to_numpy().astype("<f8").tobytes())
        out[mode] = {"n": part.height, "sha256": digest.hexdigest()}
    return out


def train_fingerprint_from_files(files: list, windows: pl.DataFrame, modes: list[str]
                                 ) -> dict[str, dict[str, Any]] | None:
    """`train_fingerprint` of the windows in Parquet `files`, read without holding x and y.

    `windows` holds `window_id`, `mode` and `split` of the files' rows in file order (as
    `contracts.read_table` reads them); the positions are read a row group at a time, twice
    per column (lengths, then values), into the same digest. None when a mode's train windows
    are not in `window_id` order in the files or the windows' positions are missing or of
    different lengths: the caller then reads the whole table (whose checks name a bad row) and
    calls `train_fingerprint`.
    """
    import numpy as np
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    train = windows.get_column("split") == "train"
    masks, digests = {}, {}
    for mode in sorted(modes):
        mask = (train & (windows.get_column("mode") == mode)).to_numpy()
        ids = windows.get_column("window_id").filter(pl.Series(mask))
        if not ids.is_sorted():
            return None
        masks[mode] = mask
        digests[mode] = hashlib.sha256("\n".join(ids.to_list()).encode())

    def chunks(name: str):
        at = 0
        for f in files:
            pf = pq.ParquetFile(f)
            for g in range(pf.num_row_groups):
                col = pf.read_row_group(g, columns=[name]).column(0).combine_chunks()
                yield at, col
                at += len(col)

    points = None  # every window's length, x and y alike (a ragged table: read it whole)
    for name in ("x", "y"):
        lengths: dict[str, list] = {mode: [] for mode in masks}
        for at, col in chunks(name):
            n = pc.list_value_length(col).to_numpy(zero_copy_only=False).astype("<i8")
            if len(n) and points is None:
                points = int(n[0])
            if (n <= 0).any() or (n != points).any():
                return None
            for mode, mask in masks.items():
                lengths[mode].append(n[mask[at:at + len(n)]])
        for mode in masks:
            digests[mode].update(np.concatenate(lengths[mode] or [np.zeros(0, "<i8")])
                                 .astype("<i8").tobytes())
        for at, col in chunks(name):
            for mode, mask in masks.items():
                part = col.filter(pa.array(mask[at:at + len(col)]))
                digests[mode].update(pc.list_flatten(part).to_numpy(zero_copy_only=False)
                                     .astype("<f8").tobytes())
    return {mode: {"n": int(masks[mode].sum()), "sha256": digests[mode].hexdigest()}
            for mode in masks}


def sets_metadata(windows: pl.DataFrame, sets: pl.DataFrame) -> dict[str, str]:
    """The Parquet metadata that ties `sets` to the training windows they were fitted on
    (per labelled mode: a tube per direction is fitted on that mode's windows), and the frame
    of those windows (`ers.frame`: `ers predict` refuses another)."""
    modes = sorted({base_mode(m) for m in sets["mode"].to_list()})
    meta = {METADATA_KEY: json.dumps(train_fingerprint(windows, modes), sort_keys=True)}
    if "frame" in windows.columns and windows.height:
        frames = sorted(set(windows.filter(pl.col("split") == "train")["frame"].drop_nulls()
                            .to_list()))
        if frames:
            meta["ers.frame"] = frames[0] if len(frames) == 1 else "mixed"
    return meta


def check_fitted_on(windows: pl.DataFrame, metadata: dict[str, str], *, windows_source: str,
                    sets_source: str, accept: bool = False) -> None:
    """Refuse (`InputError`) sets whose recorded training windows differ from `windows`'.

    Sets without a fingerprint (written by another tool, or before ers recorded one) pass
    unchecked with an info line; `accept=True` turns a mismatch into a warning.
    """
    raw = metadata.get(METADATA_KEY)
    if raw is None:
        log.debug("%s records no training windows; not checked against %s", sets_source,
                 windows_source)
        return
    try:
        recorded = json.loads(raw)
        modes = sorted(recorded)
    except (ValueError, TypeError):
        raise InputError(f"unreadable {METADATA_KEY} metadata", file=sets_source) from None
    have = train_fingerprint(windows, modes)
    for mode in modes:
        want, got = recorded[mode], have[mode]
        if want == got:
            continue
        same_n = "the same number, other windows" if want.get("n") == got["n"] else \
            f"{windows_source} holds {got['n']}"
        text = (f"fitted on other training windows than {windows_source} (mode {mode}: "
                f"{want.get('n')} training windows, {same_n})")
        if accept:
            log.warning("%s: %s; evaluating anyway (--accept-mismatch)", sets_source, text)
            return
        raise InputError(f"{text}; refit, or give --accept-mismatch to evaluate them anyway",
                         file=sets_source)
