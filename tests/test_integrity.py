"""Damaged and implausible data stop at the reader with one line naming the file and row:
page checksums, value sanity in the contracts, and the output readers' hostile cases."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_ers_cli import _windows

from pipelines import contracts
from pipelines.errors import InputError

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("model_dir")


def _one_line(proc) -> str:
    lines = proc.stderr.decode().strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def _data_pages(path) -> tuple[int, int]:
    """Byte range of the column chunks (the data pages) of a Parquet file."""
    meta = pq.read_metadata(path)
    starts, ends = [], []
    for g in range(meta.num_row_groups):
        for c in range(meta.num_columns):
            col = meta.row_group(g).column(c)
            start = col.dictionary_page_offset or col.data_page_offset
            starts.append(start)
            ends.append(start + col.total_compressed_size)
    return min(starts), max(ends)


def test_written_tables_carry_page_checksums_and_metadata(tmp_path):
    path = _windows(tmp_path / "w")
    assert pq.ParquetFile(path, page_checksum_verification=True).read().num_rows > 0
    contracts.write_table(pl.read_parquet(path), tmp_path / "m.parquet", contracts.WINDOWS,
                          metadata={"ers.k": "v"})
    assert contracts.read_parquet_metadata(tmp_path / "m.parquet") == {"ers.k": "v"}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forty_flipped_bits_in_the_data_pages_exit_2(ers, tmp_path, seed):
    """The issue's case: 40 flipped bits made `ers fit` print `size 4.797e+296 ... optimal`."""
    path = _windows(tmp_path / "windows")
    lo, hi = _data_pages(path)
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(seed)
    for bit in rng.choice((hi - lo) * 8, 40, replace=False):
        data[lo + bit // 8] ^= 1 << (bit % 8)
    bare = tmp_path / "bare.parquet"  # no manifest: the page checksums alone must catch it
    bare.write_bytes(bytes(data))
    proc = ers("fit", bare, "-o", tmp_path / "sets", expect=2)
    line = _one_line(proc)
    assert str(bare) in line and "not a readable Parquet file" in line
    assert not (tmp_path / "sets").exists()


@pytest.mark.parametrize("column,value,expect", [
    ("x", 4.797e296, "implausible value"),
    ("x", math.nan, "implausible value"),
    ("y", math.inf, "implausible value"),
    ("v0", 400.0, "implausible value 400.0"),
    ("window_id", "lane_keep-000", "duplicate window_id 'lane_keep-000'"),
])
def test_implausible_windows_name_the_row(ers, tmp_path, column, value, expect):
    def mutate(df):
        if column in ("x", "y"):
            pts = df[column].to_list()
            pts[7][3] = value
            return df.with_columns(pl.Series(column, pts))
        vals = df[column].to_list()
        vals[7] = value
        return df.with_columns(pl.Series(column, vals))

    df = pl.read_parquet(_windows(tmp_path / "ok"))
    bad = mutate(df)
    bad.write_parquet(tmp_path / "bad.parquet")  # as another tool would write it
    with pytest.raises(InputError, match=expect) as err:
        contracts.read_table(tmp_path / "bad.parquet", contracts.WINDOWS)
    assert err.value.column == column and err.value.row is not None
    proc = ers("fit", tmp_path / "bad.parquet", "-o", tmp_path / "sets", expect=2)
    line = _one_line(proc)
    assert "bad.parquet" in line and f"column '{column}'" in line and expect in line


def test_implausible_frames_name_the_row(tmp_path):
    frames = pl.DataFrame({
        "log_id": ["a"] * 3, "agent_id": ["ego"] * 3, "driver_id": ["d"] * 3,
        "is_ego": [True] * 3, "t": [0.0, 0.1, 0.2], "x": [0.0, 1e308, 2.0],
        "y": [0.0, 0.0, 0.0], "heading": [0.0] * 3, "speed": [20.0] * 3,
        "blinker": ["none"] * 3, "lane": [1, 1, 1]})
    frames.write_parquet(tmp_path / "f.parquet")
    with pytest.raises(InputError, match=r"row 1, column 'x': implausible value 1e\+308"):
        contracts.read_table(tmp_path / "f.parquet", contracts.FRAMES)


# The value checks screen each column with one cheap query and search rows only where it trips
# (`contracts._screen`); a brute force over the rows must refuse the same row and column.

_CHECKED = contracts.Contract(
    "checked", {"wid": pl.String(), "x": pl.List(pl.Float64()), "y": pl.List(pl.Float64()),
                "v": pl.Float64(), "d": pl.Float64()},
    nullable=frozenset({"d"}), bounds={"x": 10.0, "v": 10.0, "d": 10.0},
    ranges={"v": (-1.0, 5.0)}, ids=("wid",), unique=("wid",), same_length=(("x", "y"),))
_GOOD = [0.0, 1.5, -0.9, 4.0, 5.0, -1.0]
_EDGE = [9.99, -9.99, 5.5, -1.5]  # plausible, outside v's range
_BAD = [10.0, -10.0, 11.0, 1e300, math.nan, math.inf, -math.inf]
_IDS = ["a", "b", "c", "\u00e9" * 200]  # 200 characters in 400 bytes: an id
_BAD_IDS = ["a\x00", "\x7fz", "x" * 257, "\u00e9" * 257]


def _first_fault(rows: list[dict]) -> tuple[str, int] | None:
    """(column, row) of the first check `validate` fails, by looking at every value."""
    def bad(v, nullable):
        if v is None or math.isnan(v):
            return not nullable
        return not abs(v) < 10

    for name in _CHECKED.bounds:
        for i, r in enumerate(rows):
            if any(bad(v, name == "d") for v in (r[name] if name in "xy" else [r[name]])):
                return name, i
    for i, r in enumerate(rows):
        if not math.isnan(r["v"]) and not -1.0 <= r["v"] <= 5.0:
            return "v", i
    for name in ("x", "y"):
        for i, r in enumerate(rows):
            if len(r[name]) != len(rows[0]["x"]):
                return name, i
    for i, r in enumerate(rows):
        if any(ord(ch) < 0x20 or ord(ch) == 0x7F for ch in r["wid"]) or len(r["wid"]) > 256:
            return "wid", i
    seen = set()
    for i, r in enumerate(rows):
        if r["wid"] in seen:
            return "wid", i
        seen.add(r["wid"])
    return None


def _rare(good: list, bad: list):
    """Mostly `good`, now and then one of `bad`: so that most tables reach the later checks."""
    return st.sampled_from(good * 12 + bad)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_the_screened_value_checks_refuse_what_a_brute_force_refuses(data):
    length = data.draw(st.integers(0, 3))
    lengths = _rare([length], [0, 1, 2, 3])
    rows = [{"wid": data.draw(_rare(_IDS, _BAD_IDS)),
             "v": data.draw(_rare(_GOOD, _EDGE + _BAD)),
             "d": data.draw(_rare(_GOOD + [None, math.nan], _BAD)),
             "x": [data.draw(_rare(_GOOD, _BAD + [None])) for _ in range(data.draw(lengths))],
             "y": [data.draw(_rare(_GOOD, _BAD)) for _ in range(data.draw(lengths))]}
            for _ in range(data.draw(st.integers(1, 6)))]
    if data.draw(st.booleans()):  # sorted ids take the screens' other path (neighbours)
        rows.sort(key=lambda r: r["wid"])
    df = pl.DataFrame(rows, schema=_CHECKED.columns)
    want = _first_fault(rows)
    if want is None:
        contracts.validate(df, _CHECKED)
        return
    with pytest.raises(InputError) as err:
        contracts.validate(df, _CHECKED)
    assert (err.value.column, err.value.row) == want


# ---------------------------------------------------------------------------------------------
# output readers (issue items 6 and 7)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    from conftest import run_ers

    root = tmp_path_factory.mktemp("model")
    win = _windows(root / "windows", n_keep=40, n_change=30)
    run_ers("train", win, "-o", root / "intent", "--classifier", "logreg", "--cv-folds", "2",
            "-q")
    run_ers("fit", win, "-o", root / "sets", "--alpha", "1.0", "--method", "greedy", "-q")
    return root


def _evaluate_with(ers, model_dir, tmp_path, edit) -> str:
    """Copy the model folder as a hand-made one (no manifest), edit it, evaluate with it."""
    model = tmp_path / "intent"
    shutil.copytree(model_dir / "intent", model)
    (model / ".ers-manifest.json").unlink()
    edit(model)
    proc = ers("evaluate", model_dir / "windows", "--sets", model_dir / "sets", "--model",
               model, "-o", tmp_path / "m", expect=2)
    assert not (tmp_path / "m").exists()
    return _one_line(proc)


def _set_field(key, value):
    def edit(model):
        doc = json.loads((model / "model.json").read_text())
        doc[key] = value
        (model / "model.json").write_text(json.dumps(doc))
    return edit


@pytest.mark.parametrize("key,value,expect", [
    ("pooled", "../../../../etc/passwd", "not a file of this model folder"),
    ("pooled", ["pooled.skops"], "not a file of this model folder"),
    ("features", "f_gap", "field 'features' is str, expected list"),
    ("features", [], "non-empty list"),
    ("detector", {"threshold": "high"}, "not a number"),
    ("detector", [1, 2], "field 'detector' is list, expected dict"),
    ("dt", -0.1, "impossible dt"),
    ("drivers", {"d0": 7}, "not a file of this model folder"),
    ("classifier", None, "field 'classifier' is NoneType"),
])
def test_malformed_model_json_fields_exit_2_with_one_line(ers, model_dir, tmp_path, key, value,
                                                          expect):
    line = _evaluate_with(ers, model_dir, tmp_path, _set_field(key, value))
    assert "model.json" in line and expect in line


def test_a_trusted_skops_file_of_the_wrong_type_exits_2(ers, model_dir, tmp_path):
    import skops.io as sio
    from sklearn.preprocessing import StandardScaler

    def edit(model):
        (model / "pooled.skops").write_bytes(sio.dumps(StandardScaler().fit([[0.0], [1.0]])))

    line = _evaluate_with(ers, model_dir, tmp_path, edit)
    assert "pooled.skops" in line and "StandardScaler is not a classifier" in line


def test_a_zero_row_sets_table_exits_2(ers, model_dir, tmp_path):
    sets = contracts.read_table(model_dir / "sets", contracts.SETS)
    (tmp_path / "sets").mkdir()
    sets.head(0).write_parquet(tmp_path / "sets" / "sets.parquet")
    proc = ers("evaluate", model_dir / "windows", "--sets", tmp_path / "sets", "-o",
               tmp_path / "m", expect=2)
    assert "sets.parquet" in _one_line(proc) and "no rows" in _one_line(proc)
