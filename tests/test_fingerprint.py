"""Sets remember the training windows they were fitted on; evaluate refuses other windows."""

from __future__ import annotations

import json
import logging

import numpy as np
import polars as pl
import pytest

from pipelines import contracts
from pipelines.errors import InputError
from pipelines.fingerprint import METADATA_KEY, check_fitted_on, sets_metadata, train_fingerprint

DT = 0.1


def _windows(n: int = 30, steps: int = 8, seed: int = 0) -> pl.DataFrame:
    rng = np.random.default_rng(seed)
    t = np.arange(steps + 1) * DT
    x = rng.uniform(12, 18, (n, 1)) * t
    y = rng.normal(0, 0.3, (n, 1)) * t
    modes = ["lane_keep", "lane_change"] * (n // 2)
    return pl.DataFrame({
        "window_id": [f"w{i:03d}" for i in range(n)], "log_id": "log", "agent_id": "ego",
        "driver_id": [f"d{i % 3}" for i in range(n)], "t0": np.arange(n, dtype=float),
        "mode": modes, "split": ["train" if i % 5 else "test" for i in range(n)], "dt": DT,
        "x": x.tolist(), "y": y.tolist(), "v0": np.full(n, 15.0)})


MODES = ["lane_change", "lane_keep"]


def test_the_fingerprint_sees_ids_positions_and_the_split_but_not_row_order():
    w = _windows()
    base = train_fingerprint(w, MODES)
    assert base["lane_keep"]["n"] == w.filter((pl.col("mode") == "lane_keep")
                                              & (pl.col("split") == "train")).height
    assert train_fingerprint(w.sample(fraction=1.0, shuffle=True, seed=3), MODES) == base
    # test windows are not what the sets were fitted on
    test_moved = w.with_columns(x=pl.when(pl.col("split") == "test")
                                .then(pl.col("x").list.eval(pl.element() + 1.0))
                                .otherwise(pl.col("x")))
    assert train_fingerprint(test_moved, MODES) == base
    one_moved = w.with_columns(y=pl.when(pl.col("window_id") == "w001")
                               .then(pl.col("y").list.eval(pl.element() + 1e-9))
                               .otherwise(pl.col("y")))
    got = train_fingerprint(one_moved, MODES)
    assert got["lane_change"] != base["lane_change"] and got["lane_keep"] == base["lane_keep"]
    renamed = w.with_columns(window_id=pl.col("window_id").str.replace("w002", "v002"))
    assert train_fingerprint(renamed, MODES)["lane_keep"]["sha256"] != base["lane_keep"]["sha256"]


def test_check_refuses_other_windows_unless_accepted(caplog):
    w = _windows()
    sets = pl.DataFrame({"mode": MODES})
    meta = sets_metadata(w, sets)
    check_fitted_on(w, meta, windows_source="w", sets_source="s")  # the same windows: passes
    fewer = w.filter(pl.col("window_id") != "w003")
    with pytest.raises(InputError) as err:
        check_fitted_on(fewer, meta, windows_source="out/windows", sets_source="out/sets.parquet")
    n_keep = json.loads(meta[METADATA_KEY])["lane_change"]["n"]
    assert str(err.value) == (
        f"out/sets.parquet: fitted on other training windows than out/windows (mode "
        f"lane_change: {n_keep} training windows, out/windows holds {n_keep - 1}); refit, or "
        f"give --accept-mismatch to evaluate them anyway")
    with caplog.at_level(logging.WARNING, logger="ers"):
        check_fitted_on(fewer, meta, windows_source="w", sets_source="s", accept=True)
    assert "--accept-mismatch" in caplog.text
    check_fitted_on(fewer, {}, windows_source="w", sets_source="s")  # no record: not checked
    with pytest.raises(InputError, match="unreadable"):
        check_fitted_on(w, {METADATA_KEY: "{"}, windows_source="w", sets_source="s")


def test_evaluate_refuses_sets_fitted_on_other_windows(tmp_path, ers):
    w = _windows(40)
    contracts.write_table(w, tmp_path / "windows", contracts.WINDOWS)
    ers("fit", tmp_path / "windows", "-o", tmp_path / "sets", "--alpha", "0.8", "-q")
    meta = contracts.read_parquet_metadata(tmp_path / "sets" / "sets.parquet")
    assert json.loads(meta[METADATA_KEY]) == train_fingerprint(w, MODES)
    other = w.with_columns(x=pl.when(pl.col("window_id") == "w001")
                           .then(pl.col("x").list.eval(pl.element() * 1.01))
                           .otherwise(pl.col("x")))
    contracts.write_table(other, tmp_path / "other", contracts.WINDOWS)
    args = ["--sets", tmp_path / "sets", "--baseline-draws", "2"]
    ers("evaluate", tmp_path / "windows", *args, "-o", tmp_path / "m", "-q")
    proc = ers("evaluate", tmp_path / "other", *args, "-o", tmp_path / "m2", expect=2)
    lines = proc.stderr.decode().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"ers: error: {tmp_path / 'sets' / 'sets.parquet'}: fitted on other training windows")
    assert "the same number, other windows" in lines[0] and not (tmp_path / "m2").exists()
    proc = ers("evaluate", tmp_path / "other", *args, "-o", tmp_path / "m3",
               "--accept-mismatch")
    assert "evaluating anyway" in proc.stderr.decode() and (tmp_path / "m3").is_dir()
    # through a pipe: the fingerprint travels with the Parquet bytes on stdin
    piped = ers("fit", tmp_path / "windows", "-o", "-", "--alpha", "0.8", "-q").stdout
    ers("evaluate", tmp_path / "other", "--sets", "-", "-o", "-", stdin=piped, expect=2)
    assert ers("evaluate", tmp_path / "windows", "--sets", "-", "-o", "-", "-q",
               stdin=piped).stdout[:4] == b"PAR1"


def test_the_fingerprint_from_files_is_the_one_of_the_table(tmp_path):
    """Positions read a row group at a time, over two files: the digest of the whole table;
    windows out of id order are handed back (None) for the in-memory digest."""
    import pyarrow.parquet as pq

    from pipelines.fingerprint import train_fingerprint_from_files

    w = _windows(n=40)
    files = [tmp_path / "a.parquet", tmp_path / "b.parquet"]
    pq.write_table(w[:25].to_arrow(), files[0], row_group_size=7)
    pq.write_table(w[25:].to_arrow(), files[1], row_group_size=4)
    meta = pl.read_parquet(files, columns=["window_id", "mode", "split"])
    assert train_fingerprint_from_files(files, meta, MODES) == train_fingerprint(w, MODES)
    moved = pl.concat([w[:24], w[24:25].with_columns(x=pl.col("x").list.eval(pl.element() + 1))])
    pq.write_table(moved.to_arrow(), files[0], row_group_size=7)
    assert train_fingerprint_from_files(files, meta, MODES)["lane_keep"] \
        != train_fingerprint(w, MODES)["lane_keep"]
    assert train_fingerprint_from_files(files[::-1], pl.read_parquet(
        files[::-1], columns=["window_id", "mode", "split"]), MODES) is None
