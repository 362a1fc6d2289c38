"""Contracts: validation names file and column; writes are atomic; stdin/folder/glob reads."""

import os

import polars as pl
import pytest

from pipelines import contracts
from pipelines.errors import InputError


def _frames(n=3):
    return pl.DataFrame({
        "log_id": ["a"] * n, "agent_id": ["ego"] * n, "driver_id": ["d1"] * n,
        "is_ego": [True] * n, "t": [0.0, 0.1, 0.2][:n], "x": [0.0, 1.0, 2.0][:n],
        "y": [0.0] * n, "heading": [0.0] * n, "speed": [10.0] * n,
        "blinker": ["none", None, "left"][:n], "lane": [0, 0, 1][:n],
    })


def test_validate_casts_compatible_types_to_the_contract():
    df = _frames().with_columns(pl.col("lane").cast(pl.Int64), pl.col("x").cast(pl.Float32))
    out = contracts.validate(df, contracts.FRAMES)
    assert out.schema["lane"] == pl.Int32 and out.schema["x"] == pl.Float64


def test_missing_column_names_file_and_lists_what_exists(tmp_path):
    path = tmp_path / "f.parquet"
    _frames().drop("speed").write_parquet(path)
    with pytest.raises(InputError) as err:
        contracts.read_table(path, contracts.FRAMES)
    msg = str(err.value)
    assert str(path) in msg and "speed" in msg and "heading" in msg


def test_another_stages_table_is_named_for_what_it_is(tmp_path):
    path = tmp_path / "frames.parquet"
    _frames().write_parquet(path)
    with pytest.raises(InputError) as err:
        contracts.read_table(path, contracts.WINDOWS)
    msg = str(err.value)
    assert "lacks column(s) window_id" in msg
    assert "it is a frames table (written by `ers ingest`)" in msg and "it has" not in msg


def test_wrong_type_and_unknown_value_name_the_column(tmp_path):
    bad_type = _frames().with_columns(pl.col("t").cast(pl.String))
    with pytest.raises(InputError, match="column 't'"):
        contracts.validate(bad_type, contracts.FRAMES, "x.parquet")
    bad_value = _frames().with_columns(pl.lit("hazard").alias("blinker"))
    with pytest.raises(InputError, match=r"row 0, column 'blinker'.*hazard"):
        contracts.validate(bad_value, contracts.FRAMES, "x.parquet")


def test_null_in_required_column_names_the_row():
    df = _frames().with_columns(pl.when(pl.col("t") > 0.15).then(None).otherwise(pl.col("x"))
                                .alias("x"))
    with pytest.raises(InputError, match="row 2, column 'x'"):
        contracts.validate(df, contracts.FRAMES)


def test_write_then_read_folder_and_glob(tmp_path):
    out = contracts.write_table(_frames(), tmp_path / "frames", contracts.FRAMES)
    assert out == tmp_path / "frames" / "frames.parquet"
    assert contracts.read_table(tmp_path / "frames", contracts.FRAMES).height == 3
    assert contracts.read_table(str(tmp_path / "**" / "*.parquet"), contracts.FRAMES).height == 3
    assert not [p for p in os.listdir(tmp_path / "frames") if p.endswith(".tmp")]


def test_failed_write_leaves_no_file(tmp_path):
    with pytest.raises(InputError):
        contracts.write_table(_frames().drop("x"), tmp_path / "out", contracts.FRAMES)
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_unreadable_parquet_is_an_input_error(tmp_path):
    path = tmp_path / "broken.parquet"
    path.write_bytes(b"PAR1 this is not parquet")
    with pytest.raises(InputError, match="broken.parquet"):
        contracts.read_table(path, contracts.FRAMES)


def test_missing_path_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        contracts.read_table(tmp_path / "nope", contracts.FRAMES)
