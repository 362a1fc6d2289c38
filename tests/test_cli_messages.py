"""What the CLI says: one format for every usage error, naming the flag; -q leaves only errors;
third-party warnings become our log lines or nothing."""

from __future__ import annotations

import logging
import warnings

import numpy as np
import polars as pl
import pytest

from ers_cli.options import console
from pipelines import contracts


@pytest.mark.parametrize("args, line", [
    (["--alpha", "abc"], "--alpha: 'abc' is not a number in (0, 1]"),
    (["--alpha", "1.5"], "--alpha: '1.5' is not a number in (0, 1]"),
    (["--alpha", "0.9,0"], "--alpha: '0' is not a number in (0, 1]"),
    (["--weights", "1,-2"], "--weights: '-2' is not a number > 0"),
    (["--time-limit", "abc"], "--time-limit: 'abc' is not a number > 0"),
    (["--time-limit", "-1"], "--time-limit: '-1.0' is not a number > 0"),
    (["--jobs", "0"], "--jobs: '0' is not an integer >= 1"),
    (["--method", "fast"], "--method: 'fast' is not one of exact, nested, greedy, paper-milp, "
                           "leave-k-out"),
    (["--alhpa", "0.5"], "--alhpa: no such option (did you mean --alpha"),
])
def test_every_bad_flag_answers_in_one_format(ers, tmp_path, args, line):
    proc = ers("fit", tmp_path / "windows", "-o", tmp_path / "sets", *args, expect=2)
    lines = proc.stderr.decode().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"ers: error: {line}"), lines
    assert proc.stdout == b"" and not (tmp_path / "sets").exists()


@pytest.mark.parametrize("args, line", [
    (["fit", "w"], "ers: error: --output: missing (a required option)"),
    (["fit", "-o", "s"], "ers: error: WINDOWS: missing (a required argument)"),
    (["fitt"], "ers: error: no such command 'fitt'"),
    (["bench", "speed", "-o", "b"],
     "ers: error: WHICH: 'speed' is not one of distributions, sigma, timing, nested, all"),
    (["bench", "sigma", "-o", "b", "--sizes", "10,x"], "ers: error: --sizes: 'x' is not an "
                                                       "integer >= 1"),
])
def test_missing_and_unknown_things_are_one_line_too(ers, tmp_path, args, line):
    proc = ers(*args, cwd=tmp_path, expect=2)
    assert proc.stderr.decode().splitlines() == [line]


def test_jobs_help_mentions_executor_only_where_there_is_one(ers):
    for name in ("train", "report", "bench", "simulate"):
        text = ers(name, "--help").stdout.decode()
        assert "--executor" not in text and "one process" in text, name
    assert "--executor dask" in ers("fit", "--help").stdout.decode().split("--jobs INTEGER")[1]


def _one_driver_windows(path):
    """Windows whose train split holds one driver: CV cannot be grouped (sklearn warns)."""
    rng = np.random.default_rng(0)
    n, steps = 80, 6
    t = np.arange(steps) * 0.1
    change = np.arange(n) % 4 == 0
    w = pl.DataFrame({
        "window_id": [f"w{i:03d}" for i in range(n)], "log_id": "log", "agent_id": "ego",
        "driver_id": ["d0" if i < 60 else "d1" for i in range(n)],
        "t0": np.arange(n, dtype=float),
        "mode": np.where(change, "lane_change", "lane_keep").tolist(),
        "split": ["train" if i < 60 else "test" for i in range(n)], "dt": 0.1,
        "x": (15 * np.outer(np.ones(n), t)).tolist(), "y": np.zeros((n, steps)).tolist(),
        "v0": np.full(n, 15.0), "f_gap": change + rng.normal(0, 0.3, n)})
    contracts.write_table(w, path, contracts.WINDOWS)


def test_quiet_leaves_stderr_empty_and_third_party_warnings_never_reach_it(ers, tmp_path):
    _one_driver_windows(tmp_path / "windows")
    args = ["train", tmp_path / "windows", "--classifier", "logreg", "--cv-folds", "2"]
    quiet = ers(*args, "-o", tmp_path / "q", "-q")
    assert quiet.stderr == b""
    loud = ers(*args, "-o", tmp_path / "l").stderr.decode()
    assert "one driver in the train split" in loud  # our own warning says it once
    assert "Warning" not in loud and "warnings.warn" not in loud


def test_quiet_dask_run_that_fails_says_only_its_error(ers, tmp_path):
    logs = tmp_path / "logs"
    ers("simulate", "-o", logs, "--subjects", "2", "--lane-changes", "4", "--formats", "csv",
        "-q")
    (logs / "zz.mcap").write_bytes(b"not an mcap file at all")
    proc = ers("ingest", logs, "-o", tmp_path / "frames", "--executor", "dask", "--jobs", "2",
               "-q", expect=2)
    lines = proc.stderr.decode().splitlines()
    assert len(lines) == 1 and "zz.mcap" in lines[0] and "not an MCAP file" in lines[0], lines


def test_a_python_warning_becomes_one_log_line(capfd):
    with console(quiet=False, as_json=False):
        warnings.warn("the sky is falling", RuntimeWarning, stacklevel=1)
        warnings.warn("The groups parameter is ignored by StratifiedKFold", UserWarning)
    err = capfd.readouterr().err.splitlines()
    assert err == ["the sky is falling (RuntimeWarning from test_cli_messages)"]
    with console(quiet=True, as_json=False):
        warnings.warn("the sky is falling", RuntimeWarning, stacklevel=1)
        logging.getLogger("ers").warning("a warning of ours")
        logging.getLogger("ers").error("an error of ours")
    assert capfd.readouterr().err.splitlines() == ["an error of ours"]
