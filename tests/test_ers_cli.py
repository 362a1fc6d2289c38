"""`ers fit` through the real CLI on a real windows Parquet file."""

from __future__ import annotations

import io
import json

import numpy as np
import polars as pl
import pytest

from pipelines import contracts
from pipelines.conditioning import of_sets
from pipelines.ers.instances import lane_keeping


def _windows(path, *, n_keep=24, n_change=14, steps=12, mutate=None):
    rows = []
    for mode, n, seed in (("lane_keep", n_keep, 1), ("lane_change", n_change, 2)):
        X = lane_keeping(n, steps, seed=seed)
        for i, tr in enumerate(X):
            rows.append({"window_id": f"{mode}-{i:03d}", "log_id": "log0", "agent_id": "ego",
                             "driver_id": f"d{i % 4}", "t0": float(i), "mode": mode,
                             "split": "test" if i % 5 == 0 else "train", "dt": 0.1,
                             "x": tr[:, 0].tolist(), "y": tr[:, 1].tolist(), "v0": 25.0, "f_gap": 10.0})
    df = pl.DataFrame(rows)
    if mutate:
        df = mutate(df)
    return contracts.write_table(df, path, contracts.WINDOWS)


def test_fit_writes_sets_and_membership(ers, tmp_path):
    win = _windows(tmp_path / "windows")
    out = tmp_path / "sets"
    proc = ers("fit", win, "-o", out, "--alpha", "1.0,0.9,0.6", "--json")
    summary = json.loads(proc.stdout)
    assert summary["sets"] == 6 and summary["optimal"] == 6
    sets = contracts.read_table(out, contracts.SETS)
    mem = contracts.read_table(out / "membership.parquet", contracts.MEMBERSHIP)
    windows = pl.read_parquet(win)
    for row in sets.iter_rows(named=True):
        train = windows.filter((pl.col("mode") == row["mode"]) & (pl.col("split") == "train"))
        assert row["n_train"] == train.height
        assert row["n_kept"] >= np.ceil(row["alpha"] * train.height - 1e-9)
        assert row["bound"] <= row["objective"] + 1e-9
        kept_ids = mem.filter((pl.col("mode") == row["mode"]) & (pl.col("alpha") == row["alpha"])
                              & pl.col("kept")).get_column("window_id")
        assert kept_ids.len() == row["n_kept"]
        # the tube holds the windows as fitted: x - v0 t (`auto` is speed on these windows;
        # docs/conditioning.md)
        assert (row["condition"], row["directions"]) == ("speed", "pooled")
        kept = of_sets(sets).fitting(train.filter(pl.col("window_id").is_in(kept_ids.implode())))
        xs = np.array(kept.get_column("x").to_list())
        np.testing.assert_allclose(row["upper_x"], xs.max(axis=0))
        np.testing.assert_allclose(row["lower_x"], xs.min(axis=0))
    assert mem.height == 3 * windows.filter(pl.col("split") == "train").height


def test_fit_pipes_parquet_with_clean_stdout(ers, tmp_path):
    win = _windows(tmp_path / "windows")
    proc = ers("fit", "-", "-o", "-", "--alpha", "0.8", "--mode", "lane_keep",
               stdin=win.read_bytes())
    assert proc.stdout[:4] == b"PAR1"
    sets = pl.read_parquet(io.BytesIO(proc.stdout))
    assert sets.height == 1 and sets["mode"][0] == "lane_keep"
    assert sets["status"][0] == "optimal"


@pytest.mark.parametrize("mutate, needle", [
    (lambda df: df.with_columns(
        pl.when(pl.col("window_id") == "lane_keep-003")
        .then(pl.col("x").list.slice(0, 5)).otherwise(pl.col("x")).alias("x")), "lane_keep-003"),
    (lambda df: df.with_columns(
        pl.when(pl.col("window_id") == "lane_keep-004").then(0.2).otherwise(pl.col("dt"))
        .alias("dt")), "dt"),
    (lambda df: df.with_columns(
        pl.when(pl.col("window_id") == "lane_keep-006")
        .then(pl.col("y").list.eval(pl.element() + 1.0)).otherwise(pl.col("y")).alias("y")),
     "origin"),
])
def test_fit_refuses_bad_windows(ers, tmp_path, mutate, needle):
    win = _windows(tmp_path / "windows")
    mutate(pl.read_parquet(win)).write_parquet(win)  # as another tool would write it
    (win.parent / ".ers-manifest.json").unlink(missing_ok=True)
    out = tmp_path / "sets"
    proc = ers("fit", win, "-o", out, "--alpha", "0.9", expect=2)
    assert needle in proc.stderr.decode()
    assert not out.exists()


def test_fit_refuses_bad_options(ers, tmp_path):
    win = _windows(tmp_path / "windows")
    proc = ers("fit", win, "-o", tmp_path / "s", "--alpha", "1.5", expect=2)
    assert "alpha" in proc.stderr.decode()
    proc = ers("fit", win, "-o", tmp_path / "s", "--weights", "1", expect=2)
    assert "weights" in proc.stderr.decode()


def test_parallel_modes_give_the_same_sets(tmp_path):
    from pipelines.ers import fit_sets

    win = contracts.read_table(_windows(tmp_path / "windows"), contracts.WINDOWS)
    one, mem_one = fit_sets(win, alphas=[1.0, 0.7], method="exact", jobs=1)
    two, mem_two = fit_sets(win, alphas=[1.0, 0.7], method="exact", jobs=2)
    key = ["mode", "alpha"]
    assert one.sort(key)["objective"].to_list() == two.sort(key)["objective"].to_list()
    assert mem_one.sort([*key, "window_id"])["kept"].to_list() == \
        mem_two.sort([*key, "window_id"])["kept"].to_list()


def test_every_plain_set_carries_a_scenario_violation_bound(ers, tmp_path):
    win = _windows(tmp_path / "windows")
    out = tmp_path / "sets"
    ers("fit", win, "-o", out, "--alpha", "1.0,0.6", "--beta", "0.01")
    sets = pl.read_parquet(out / "sets.parquet")
    assert (sets["calibration"] == "none").all()
    bounds = sets.sort("mode", "alpha")["violation_bound"].to_numpy()
    assert ((bounds > 0) & (bounds <= 1)).all()
    # discarding trajectories adds to the complexity: the looser set has the larger bound
    for mode in ("lane_keep", "lane_change"):
        part = sets.filter(pl.col("mode") == mode).sort("alpha")
        assert part["violation_bound"][0] >= part["violation_bound"][1]


def test_conformal_sets_are_fitted_and_calibrated_on_disjoint_drivers(ers, tmp_path):
    win = _windows(tmp_path / "windows", n_keep=60, n_change=40)
    plain, calibrated = tmp_path / "plain", tmp_path / "cal"
    ers("fit", win, "-o", plain, "--alpha", "0.8")
    ers("fit", win, "-o", calibrated, "--alpha", "0.8", "--calibrate", "conformal",
        "--calibration-fraction", "0.25")
    sets = pl.read_parquet(calibrated / "sets.parquet")
    assert (sets["calibration"] == "conformal").all() and sets["violation_bound"].is_null().all()
    windows = pl.read_parquet(win).filter(pl.col("split") == "train")
    mem = pl.read_parquet(calibrated / "membership.parquet")
    fit_drivers = set(windows.filter(pl.col("window_id").is_in(mem["window_id"].implode()))
                      ["driver_id"])
    assert len(fit_drivers) == 3  # one of the four drivers calibrates
    for row in sets.iter_rows(named=True):
        n_mode = windows.filter(pl.col("mode") == row["mode"]).height
        assert row["n_train"] + row["n_cal"] == n_mode
        assert row["coverage_guarantee"] <= 0.8 + 1e-12
    # the calibration drivers' windows: at least ceil((n+1) alpha) of the n lie inside
    held = of_sets(sets).fitting(windows.filter(~pl.col("driver_id").is_in(list(fit_drivers))))
    for row in sets.iter_rows(named=True):
        part = held.filter(pl.col("mode") == row["mode"])
        inside = 0
        for x, y in zip(part["x"], part["y"]):
            inside += bool(np.all((np.array(x) >= np.array(row["lower_x"]) - 1e-9)
                                  & (np.array(x) <= np.array(row["upper_x"]) + 1e-9)
                                  & (np.array(y) >= np.array(row["lower_y"]) - 1e-9)
                                  & (np.array(y) <= np.array(row["upper_y"]) + 1e-9)))
        n = part.height
        assert n == row["n_cal"]
        assert inside >= min(int(np.ceil((n + 1) * 0.8 - 1e-9)), n)


def test_quiet_fit_with_highs_says_nothing(ers, tmp_path):
    win = _windows(tmp_path / "windows", n_keep=12, n_change=10, steps=6)
    proc = ers("fit", win, "-o", "-", "--alpha", "0.9", "--method", "paper-milp", "-q")
    assert proc.stderr == b""  # not even HiGHS's banner
    assert pl.read_parquet(io.BytesIO(proc.stdout)).height == 2


def test_fit_with_a_work_limit_repeats_to_the_byte(ers, tmp_path):
    """Two runs with the same --work-limit write the same tables, `seconds` apart, and the
    sets the budget stopped say so (status work_limit)."""
    win = _windows(tmp_path / "windows", n_keep=250, n_change=20, steps=20)
    tables = []
    for run in ("a", "b"):
        out = tmp_path / run
        ers("fit", win, "-o", out, "--alpha", "0.6,0.3", "--work-limit", "15",
            "--time-limit", "60")
        tables.append((pl.read_parquet(out / "sets.parquet").drop("seconds"),
                       pl.read_parquet(out / "membership.parquet")))
    (sets_a, mem_a), (sets_b, mem_b) = tables
    assert "work_limit" in set(sets_a["status"])
    assert sets_a.equals(sets_b) and mem_a.equals(mem_b)


def test_fit_reports_progress_inside_a_long_solve_unless_quiet(ers, tmp_path):
    win = _windows(tmp_path / "windows", n_keep=600, n_change=12, steps=20)
    conf = tmp_path / "ers.toml"
    conf.write_text("[fit]\nprogress_seconds = 0.2\nwork_limit = 0\n")
    args = ("fit", win, "-o", tmp_path / "s", "--alpha", "0.2", "--mode", "lane_keep",
            "--config", conf)
    err = ers(*args, "--time-limit", "1.2").stderr.decode()
    lines = [ln for ln in err.splitlines() if "best set" in ln and "bound" in ln]
    assert len(lines) >= 2, err  # stderr is a pipe here, not a terminal
    assert ers(*args, "--time-limit", "0.5", "-q").stderr == b""


def test_fit_in_worker_processes_reports_their_progress_too(ers, tmp_path):
    """With --jobs 2 each mode's grid runs in a spawned worker, whose progress lines reach
    the parent's stderr (they were lost until session 15), and nothing with -q."""
    win = _windows(tmp_path / "windows", n_keep=600, n_change=60, steps=20)
    conf = tmp_path / "ers.toml"
    conf.write_text("[fit]\nprogress_seconds = 0.2\nwork_limit = 0\n")
    args = ("fit", win, "-o", tmp_path / "s", "--alpha", "0.2", "--jobs", "2",
            "--config", conf, "--force")
    err = ers(*args, "--time-limit", "1.2").stderr.decode()
    lines = [ln for ln in err.splitlines() if "best set" in ln and "bound" in ln]
    assert len(lines) >= 2, err
    assert ers(*args, "--time-limit", "0.5", "-q").stderr == b""


def test_sigterm_stops_a_long_fit_within_two_seconds(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from conftest import ROOT

    win = _windows(tmp_path / "windows", n_keep=3000, n_change=12, steps=50)
    conf = tmp_path / "ers.toml"
    conf.write_text("[fit]\nprogress_seconds = 0.5\n")
    cmd = [sys.executable, "-m", "ers_cli", "fit", str(win), "-o", str(tmp_path / "s"),
           "--alpha", "0.9,0.5,0.2", "--time-limit", "120", "--work-limit", "0",
           "--config", str(conf)]
    with open(tmp_path / "err", "wb") as err:
        proc = subprocess.Popen(cmd, stderr=err, cwd=ROOT,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        # signal only once a solve is under way (its first progress line), however long the
        # imports take on a loaded machine, and a few seconds into it
        waited = time.perf_counter()
        while b"best set" not in (tmp_path / "err").read_bytes():
            assert proc.poll() is None and time.perf_counter() - waited < 120
            time.sleep(0.2)
        time.sleep(2.0)
        assert proc.poll() is None
        sent = time.perf_counter()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=60)
        took = time.perf_counter() - sent
    assert code == 128 + signal.SIGTERM
    assert took <= 2.0, took
    assert not (tmp_path / "s").exists()
