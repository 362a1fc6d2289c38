"""One log found as both CSV and MCAP is ingested once, from the preferred copy."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipelines.errors import UsageError
from pipelines.ingest._source import describe_ignored, resolve_inputs


def _touch(root: Path, *names: str) -> None:
    for name in names:
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(b"t,x\n")


def _names(sources) -> list[str]:
    return sorted(Path(s.path).relative_to(Path(s.path).parents[1]).as_posix() for s in sources)


@pytest.mark.parametrize("prefer, kept", [("csv", "csv/a.csv"), ("mcap", "mcap/a.mcap")])
def test_one_folder_below_an_input_is_the_same_log(tmp_path, prefer, kept):
    _touch(tmp_path, "csv/a.csv", "mcap/a.mcap", "csv/b.csv")
    sources, ignored = resolve_inputs([str(tmp_path)], prefer=prefer)
    assert _names(sources) == sorted([kept, "csv/b.csv"])
    other = "mcap/a.mcap" if prefer == "csv" else "csv/a.csv"
    assert [i["source"] for i in ignored] == [str(tmp_path / other)]
    line = describe_ignored(ignored, prefer)
    assert line.startswith("1 log(s)") and f"{prefer.upper()} copies" in line


def test_one_format_twice_stays_two_logs(tmp_path):
    """Two CSVs of one name in two subfolders are not a format duplicate: both are read (and
    their log ids clash later, with an error naming both)."""
    _touch(tmp_path, "day1/a.csv", "day2/a.csv", "day2/a.mcap")
    sources, ignored = resolve_inputs([str(tmp_path)], prefer="csv")
    assert _names(sources) == ["day1/a.csv", "day2/a.csv"]
    assert [Path(i["source"]).name for i in ignored] == ["a.mcap"]


def test_separate_inputs_are_separate_logs(tmp_path):
    _touch(tmp_path, "x/a.csv", "y/a.mcap")
    sources, ignored = resolve_inputs([str(tmp_path / "x"), str(tmp_path / "y")])
    assert len(sources) == 2 and ignored == [] and describe_ignored(ignored, "csv") is None


def test_prefer_is_checked(tmp_path):
    _touch(tmp_path, "a.csv")
    with pytest.raises(UsageError, match="prefer 'parquet'"):
        resolve_inputs([str(tmp_path)], prefer="parquet")


def test_prefer_flag_through_the_cli(tmp_path, ers):
    logs = tmp_path / "logs"
    ers("simulate", "-o", logs, "--subjects", "2", "--lane-changes", "4", "-q")
    proc = ers("ingest", logs, "-o", tmp_path / "frames", "--prefer", "mcap", "--json")
    summary = json.loads(proc.stdout)
    assert summary["written"] == 2
    assert sorted(Path(i["source"]).suffix for i in summary["ignored"]) == [".csv", ".csv"]
    bad = ers("ingest", logs, "-o", tmp_path / "f2", "--prefer", "json", expect=2)
    assert b"--prefer" in bad.stderr
