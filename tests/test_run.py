"""`ers run` end to end through the real CLI on the bundled sample, and the outputs it promises."""

import json

import duckdb
import polars as pl
import pytest

from pipelines import contracts
from pipelines.report.tables import promise_kept

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("demo_run")

STAGES_WITH_ONE_TABLE = ("frames", "windows")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from conftest import run_ers

    out = tmp_path_factory.mktemp("run") / "ers-out"
    proc = run_ers("run", "-o", out, "--json", timeout=600)
    summary = json.loads(proc.stdout)
    return out, summary


def test_run_writes_every_stage_and_a_report(run_dir):
    out, summary = run_dir
    assert summary["report"] == str(out / "report" / "index.html")
    for sub in ("frames", "windows", "intent", "sets", "metrics", "report"):
        assert (out / sub).is_dir(), sub
    html = (out / "report" / "index.html").read_text()
    assert "<img" in html and "data:image/png;base64," in html


def test_every_output_keeps_its_contract(run_dir):
    out, _ = run_dir
    frames = contracts.read_table(out / "frames", contracts.FRAMES)
    windows = contracts.read_table(out / "windows", contracts.WINDOWS)
    sets = contracts.read_table(out / "sets", contracts.SETS)
    membership = contracts.read_table(out / "sets" / "membership.parquet", contracts.MEMBERSHIP)
    metrics = contracts.read_table(out / "metrics", contracts.METRICS)
    assert frames["log_id"].n_unique() == 6  # 3 CSV + 3 MCAP sessions in sample_data/
    assert set(windows["mode"]) == {"lane_keep", "lane_change"}
    assert set(windows["split"]) == {"train", "test"}
    # the demo fits plain and conformal sets: 2 calibrations x 2 modes x the 10 default alphas
    assert sets.group_by("calibration").len().sort("calibration").rows() == [
        ("conformal", 20), ("none", 20)]
    assert (sets["n_kept"] >= (sets["alpha"] * sets["n_train"] - 1e-9).ceil()).all()
    assert membership.height == int(sets["n_train"].sum())
    assert set(metrics["mode_source"]) == {"oracle", "predicted", "predicted_set"}
    assert set(metrics["calibration"]) == {"none", "conformal"}


def test_report_compares_plain_and_calibrated_sets(run_dir):
    out, _ = run_dir
    report = (out / "report" / "report.md").read_text()
    assert "## Promises on new trajectories" in report
    assert (out / "report" / "figures" / "coverage.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # each calibrated cell says whether held-out accuracy kept its promise
    sets = pl.read_parquet(out / "sets" / "sets.parquet").filter(
        pl.col("calibration") == "conformal")
    metrics = pl.read_parquet(out / "metrics" / "metrics.parquet").filter(
        (pl.col("calibration") == "conformal") & (pl.col("mode_source") == "oracle"))
    cells = metrics.join(sets, on=["mode", "alpha"])
    assert cells.height == 20 and (cells["n_cal_drivers"] >= 1).all()
    # metrics carry each calibrated set's promise beside its held-out accuracy; plain ones none
    assert (cells["promise"] == cells["coverage_guarantee"]).all()
    plain = pl.read_parquet(out / "metrics" / "metrics.parquet").filter(
        pl.col("calibration") == "none")
    assert plain["promise"].null_count() == plain.height
    rows = [line.split(" | ") for line in report.splitlines() if line.count(" | ") == 9]
    verdicts = [r[4] for r in rows if "driver" in r[8]]
    assert len(verdicts) == 20
    broken = sum(promise_kept(a, p, n) == "no" for a, p, n in
                 cells.select("accuracy", "coverage_guarantee", "n_test").iter_rows())
    assert verdicts.count("no") == broken
    assert (f"{broken} promise(s) are broken" in report) == (broken > 0)


@pytest.mark.parametrize("stage", STAGES_WITH_ONE_TABLE)
def test_duckdb_reads_single_table_stages_as_a_glob(run_dir, stage):
    out, _ = run_dir
    glob = f"{out}/{stage}/**/*.parquet"
    n = duckdb.execute(f"select count(*) from read_parquet('{glob}')").fetchone()
    assert n[0] == pl.scan_parquet(glob).select(pl.len()).collect().item()


@pytest.mark.parametrize("stage", ["sets", "metrics"])
def test_duckdb_reads_multi_table_stages(run_dir, stage):
    out, _ = run_dir
    for path in (out / stage).glob("*.parquet"):
        assert duckdb.execute(f"select count(*) from read_parquet('{path}')").fetchone()[0] > 0
    q = f"select count(*) from read_parquet('{out}/{stage}/**/*.parquet', union_by_name = true)"
    assert duckdb.execute(q).fetchone()[0] > 0


def test_sets_beat_the_uniform_baseline_on_precision(run_dir):
    out, _ = run_dir
    m = pl.read_parquet(out / "metrics" / "metrics.parquet").filter(
        (pl.col("alpha") < 1.0) & (pl.col("calibration") == "none"))
    assert (m["precision"] > m["baseline_precision"]).all()


# ---------------------------------------------------------------------------------------------
# `ers run` and the stage-by-stage chain give one answer

STAGED_CONFIG = """
[run]
inputs = ["logs"]
[segment]
stride = 2.0
[report]
tube_alphas = [1.0]
max_trajectories = 40
static_trajectories = 20
svg = false
[train]
classifier = "logreg"
cv_folds = 2
[fit]
alphas = [1.0, 0.7]
method = "greedy"
[evaluate]
baseline_draws = 20
"""


def _table(path) -> pl.DataFrame:
    return pl.read_parquet(path)


# not the demo's run: a group of its own, so that the other worker can take it
@pytest.mark.xdist_group("staged")
def test_run_and_the_staged_commands_write_the_same_tables(tmp_path):
    """Same inputs and config, same tables (bar `seconds`). The sets are fitted greedily: an
    exact solve that reaches its time limit returns whatever bound the clock allowed, which
    no ordering of rows can make repeatable on a loaded machine."""
    from conftest import run_ers

    run_ers("simulate", "-o", tmp_path / "logs", "--subjects", "3", "--lane-changes", "30",
            "--formats", "csv", "-q")
    conf = tmp_path / "run.toml"
    conf.write_text(STAGED_CONFIG)
    run = tmp_path / "run"
    run_ers("run", conf, "-o", run, "-q", timeout=600)
    st = tmp_path / "staged"
    c = ("--config", conf, "-q")
    run_ers("ingest", tmp_path / "logs", "-o", st / "frames", *c)
    run_ers("segment", st / "frames", "-o", st / "windows", *c)
    run_ers("train", st / "windows", "--frames", st / "frames", "-o", st / "intent", *c)
    run_ers("fit", st / "windows", "-o", st / "sets", *c)
    run_ers("evaluate", st / "windows", "--sets", st / "sets", "--model", st / "intent",
            "-o", st / "metrics", *c)

    frames = sorted(p.name for p in (run / "frames").glob("*.parquet"))
    assert frames and frames == sorted(p.name for p in (st / "frames").glob("*.parquet"))
    for name in frames:
        assert _table(run / "frames" / name).equals(_table(st / "frames" / name)), name
    assert _table(run / "windows/windows.parquet").equals(_table(st / "windows/windows.parquet"))
    assert (contracts.read_parquet_metadata(run / "windows/windows.parquet")
            == contracts.read_parquet_metadata(st / "windows/windows.parquet"))
    a, b = (json.loads((d / "intent/model.json").read_text()) for d in (run, st))
    assert a == b
    assert _table(run / "intent/metrics.parquet").equals(_table(st / "intent/metrics.parquet"))
    for name in ("sets/sets.parquet", "sets/membership.parquet"):
        assert _table(run / name).drop("seconds", strict=False).equals(
            _table(st / name).drop("seconds", strict=False)), name
    for name in ("metrics/metrics.parquet", "metrics/windows.parquet"):
        assert _table(run / name).equals(_table(st / name)), name


def test_the_demo_sets_the_papers_tube_beside_its_own(run_dir):
    """`[run] paper_table` (on in the demo): the paper's tube fitted and scored into paper/,
    and the report's tables labelled by what each set holds."""
    out, summary = run_dir
    paper = contracts.read_table(out / "paper", contracts.SETS)
    own = contracts.read_table(out / "sets", contracts.SETS)
    assert set(paper["condition"]) == {"none"} and set(paper["directions"]) == {"pooled"}
    # `auto` (the default): the sample's lead explains its braking, so the demo's tubes are scene
    assert set(own["condition"]) == {"scene"} and set(own["directions"]) == {"mirror"}
    metrics = contracts.read_table(out / "paper" / "metrics.parquet", contracts.METRICS)
    assert set(metrics["mode"]) == {"lane_keep", "lane_change"}
    assert summary["stages"]["paper"]["sets"] == paper.height
    md = (out / "report" / "report.md").read_text()
    assert "condition none, directions pooled" in md and "condition scene, directions mirror" in md
