"""The executor: serial, local pool and Dask run the same tasks to the same results, and a
worker that fails is reported with its task; ingest -> segment -> fit on a 2-worker
LocalCluster matches the local run exactly, through the real CLI."""

from __future__ import annotations

import json
import math
import multiprocessing
import operator
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from pipelines import contracts
from pipelines.config import PROJECT_ROOT as ROOT
from pipelines.errors import ErsError, UsageError
from pipelines.executor import Executor, _process_pool, tasks

distributed = pytest.importorskip("distributed")

SAMPLE = ROOT / "sample_data"
LOGS = [SAMPLE / "subj01_sess1.csv", SAMPLE / "subj02_sess1.mcap", SAMPLE / "subj03_sess1.csv"]


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=":0") as c:
        yield c


def _run(ex: Executor, fn, args) -> dict[int, object]:
    return {o.index: o.unwrap() for o in tasks(fn, args, ex)}


@pytest.mark.parametrize("ex", [Executor(), Executor("local", 2)], ids=["serial", "pool"])
def test_local_executors_return_every_result_under_its_index(ex):
    args = [(i, 10) for i in range(7)]
    assert _run(ex, operator.mul, args) == {i: 10 * i for i in range(7)}


def test_dask_on_a_given_scheduler_returns_every_result(cluster):
    ex = Executor("dask", 2, cluster.scheduler_address)
    assert _run(ex, operator.mul, [(i, 3) for i in range(5)]) == {i: 3 * i for i in range(5)}


@pytest.mark.parametrize("kind", ["pool", "dask"])
def test_a_failing_task_is_reported_with_its_index_and_the_others_complete(kind, cluster):
    ex = Executor("local", 2) if kind == "pool" else Executor("dask", 2,
                                                               cluster.scheduler_address)
    outcomes = {o.index: o for o in tasks(math.sqrt, [(4.0,), (-1.0,), (9.0,)], ex)}
    assert sorted(outcomes) == [0, 1, 2]
    assert [outcomes[0].value, outcomes[2].value] == [2.0, 3.0]
    bad = outcomes[1]
    assert not bad.ok and isinstance(bad.error, ValueError)
    with pytest.raises(ErsError, match=r"log 7: worker failed: ValueError: math domain error"):
        bad.unwrap("log 7")


def test_bad_settings_are_usage_errors():
    with pytest.raises(UsageError, match="unknown executor"):
        Executor("spark")
    with pytest.raises(UsageError, match="needs the dask executor"):
        Executor("local", 2, "tcp://127.0.0.1:8786")
    with pytest.raises(UsageError, match="at least 1"):
        Executor("local", 0)


def test_an_unreachable_scheduler_is_a_usage_error(ers, tmp_path, monkeypatch):
    monkeypatch.setenv("DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT", "2s")  # dask's own setting
    proc = ers("ingest", LOGS[0], "-o", tmp_path / "frames", "--executor", "dask",
               "--scheduler", "tcp://127.0.0.1:9", expect=2, timeout=120)
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in proc.stderr.decode()
    assert not (tmp_path / "frames").exists()


def _pipeline(ers, out, *flags):
    ers("ingest", *LOGS, "-o", out / "frames", *flags, "-q")
    ers("segment", out / "frames", "-o", out / "windows", "--stride", "4", *flags, "-q")
    proc = ers("fit", out / "windows", "-o", out / "sets", "--alpha", "1.0,0.9", *flags,
               "--time-limit", "120", "--json")
    return json.loads(proc.stdout)


def test_ingest_segment_fit_on_a_local_cluster_match_the_local_run(ers, tmp_path, cluster):
    _pipeline(ers, tmp_path / "local", "--jobs", "2")
    _pipeline(ers, tmp_path / "dask", "--executor", "dask", "--scheduler",
              cluster.scheduler_address)
    for log in ("subj01_sess1", "subj02_sess1", "subj03_sess1"):
        a, b = (pl.read_parquet(tmp_path / d / "frames" / f"{log}.parquet")
                for d in ("local", "dask"))
        assert a.equals(b), log
    a, b = (pl.read_parquet(tmp_path / d / "windows" / "windows.parquet")
            for d in ("local", "dask"))
    assert a.height > 100 and a.equals(b)
    timing = ["seconds", "nodes"]
    a, b = (pl.read_parquet(tmp_path / d / "sets" / "sets.parquet").drop(timing)
            for d in ("local", "dask"))
    assert (a["status"] == "optimal").all(), "identity is only promised for finished solves"
    assert a.equals(b)
    a, b = (pl.read_parquet(tmp_path / d / "sets" / "membership.parquet")
            for d in ("local", "dask"))
    assert a.equals(b)


def test_containment_in_chunks_on_a_pool_equals_one_pass(monkeypatch):
    import numpy as np

    from pipelines import evaluate

    rng = np.random.default_rng(3)
    Xx, Xy = rng.normal(size=(2, 45, 11))
    lo = np.stack([np.full((11, 2), -q) for q in (0.5, 1.0, 2.0)])
    hi = -lo
    whole = evaluate.containment_many(Xx, Xy, lo, hi, 0.01)
    monkeypatch.setattr(evaluate, "TASK_ROWS", 7)
    chunked = evaluate._containment(Xx, Xy, lo, hi, 0.01, Executor("local", 2))
    for a, b in zip(whole, chunked):
        assert a.shape == b.shape and np.array_equal(a, b)


def test_a_bad_log_on_dask_is_skipped_and_named_while_the_others_land(ers, tmp_path, cluster):
    bad = tmp_path / "logs" / "broken.mcap"
    bad.parent.mkdir()
    data = (SAMPLE / "subj02_sess1.mcap").read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    out = tmp_path / "frames"
    proc = ers("ingest", LOGS[0], bad, LOGS[2], "-o", out, "--on-error", "skip", "--json",
               "--executor", "dask", "--scheduler", cluster.scheduler_address)
    summary = json.loads(proc.stdout)
    assert sorted(p.name for p in out.iterdir()
                  if not p.name.startswith(".")) == ["subj01_sess1.parquet",
                                                      "subj03_sess1.parquet"]
    [skipped] = summary["skipped"]
    assert skipped["source"] == str(bad) and "byte offset" in skipped["error"]
    # the same run under fail stops, names the log, and leaves the folder as it was
    proc = ers("ingest", LOGS[0], bad, "-o", out, "--executor", "dask", "--scheduler",
               cluster.scheduler_address, expect=2)
    assert str(bad) in proc.stderr.decode()
    assert sorted(p.name for p in out.iterdir()
                  if not p.name.startswith(".")) == ["subj01_sess1.parquet",
                                                      "subj03_sess1.parquet"]


def test_stopping_early_stops_the_running_workers():
    # a failure under `fail` stops the iteration: the other worker's long task must not hold
    # the process (and the cores) until it ends
    others = set(multiprocessing.active_children())  # the module's LocalCluster, if started
    start = time.monotonic()
    it = tasks(time.sleep, [(0.0,), (120.0,)], Executor("local", 2))
    assert next(it).index == 0
    it.close()
    assert time.monotonic() - start < 60
    assert set(multiprocessing.active_children()) <= others


def _long_fit_windows(path, n=1500, steps=51):
    rng = np.random.default_rng(0)
    t = np.arange(steps) * 0.1
    x = 15.0 * t[None] + np.cumsum(rng.normal(0, 0.3, (n, steps)), axis=1)
    y = np.cumsum(rng.standard_t(2, (n, steps)) * 0.05, axis=1)
    x[:, 0] = y[:, 0] = 0.0
    return contracts.write_table(pl.DataFrame({
        "window_id": [f"w{i:04d}" for i in range(n)], "log_id": [f"log{i % 6}" for i in range(n)],
        "agent_id": ["ego"] * n, "driver_id": [f"d{i % 6}" for i in range(n)],
        "t0": np.arange(n, dtype=float), "mode": ["lane_keep"] * n, "split": ["train"] * n,
        "dt": [0.1] * n, "x": x.tolist(), "y": y.tolist(), "v0": [15.0] * n}),
        path, contracts.WINDOWS)


@pytest.mark.parametrize("how, quiet", [("sigterm", True), ("ctrl-c", True),
                                        ("sigterm", False)])
def test_a_stopped_fit_stops_its_workers_and_leaves_no_output(tmp_path, how, quiet):
    # `kill`, `timeout` or a batch scheduler signal only the main process (SIGTERM); a
    # terminal's Ctrl-C signals the whole process group (SIGINT). Either way the workers must
    # not outlive the run (they would keep solving, unseen, for up to the time limit). Not
    # quiet, a third process relays the workers' progress lines; it must go too.
    windows = _long_fit_windows(tmp_path / "windows")
    out = tmp_path / "sets"
    cmd = [sys.executable, "-m", "ers_cli", "fit", str(windows), "-o", str(out), "--jobs", "2",
           "--alpha", "0.2", "--time-limit", "300", "--calibrate", "both"] + (
               ["-q"] if quiet else [])
    expected = 2 if quiet else 3
    with open(tmp_path / "stderr", "wb") as err:
        proc = subprocess.Popen(cmd, stderr=err, cwd=ROOT, start_new_session=True)
        deadline = time.monotonic() + 60
        workers: list[str] = []
        while len(workers) < expected and time.monotonic() < deadline:  # the grids started
            time.sleep(0.5)
            workers = [p for p in _children(proc.pid) if "spawn_main" in _cmdline(p)]
        assert len(workers) == expected, "the fit never started its workers"
        time.sleep(2.0)
        if how == "sigterm":
            proc.send_signal(signal.SIGTERM)
        else:
            os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=30) == 128 + (signal.SIGTERM if how == "sigterm"
                                               else signal.SIGINT)
    time.sleep(1.0)
    assert [p for p in workers if os.path.exists(f"/proc/{p}")] == []
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stderr", "windows"]


def _children(pid: int) -> list[str]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[1] == str(pid):  # state, ppid, ...
            kids.append(stat.parent.name)
    return kids


def _cmdline(pid: str) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().decode(errors="replace")
    except OSError:
        return ""


def test_a_pool_left_before_any_worker_started_raises_the_callers_error():
    # the stop has nothing to stop (no task was submitted): it looks again briefly and then
    # lets the caller's exception through unchanged
    others = set(multiprocessing.active_children())
    with pytest.raises(KeyboardInterrupt):
        with _process_pool(2):
            raise KeyboardInterrupt
    assert set(multiprocessing.active_children()) <= others
