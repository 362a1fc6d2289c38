"""`ers bench` end to end at tiny sizes: each sub-benchmark writes its table, figures, report."""

from __future__ import annotations

import itertools
import json

import polars as pl
import pytest

from pipelines.bench import resolve_settings
from pipelines.bench.nested import chained_sweep
from pipelines.config import defaults
from pipelines.errors import UsageError
from pipelines.ers.baselines import paper_milp
from pipelines.ers.instances import lane_keeping

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("bench_dir")

PROVENANCE = {"cores", "cpu_model", "ers_version", "ers_commit", "highspy_version", "numpy_version",
              "seed"}
FIGURES = {
    "distributions": ["distributions_sets.png", "distributions_area.png"],
    "sigma": ["sigma_sets.png", "sigma_convergence.png"],
    "timing": ["timing.png"],
    "nested": ["nested_gap.png"],
}


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory):
    """Every sub-benchmark run one after the other into the same folder, as a user would."""
    from conftest import run_ers

    out = tmp_path_factory.mktemp("bench") / "b"
    summaries = {}
    for name in FIGURES:
        proc = run_ers("bench", name, "-o", out, "--quick", "--seed", "7", "--json")
        summaries[name] = json.loads(proc.stdout)
    return out, summaries


@pytest.mark.parametrize("name", list(FIGURES))
def test_each_benchmark_writes_its_table_figures_and_section(bench_dir, name):
    out, summaries = bench_dir
    summary = summaries[name]
    assert list(summary["benchmarks"]) == [name] and summary["seed"] == 7
    df = pl.read_parquet(out / f"{name}.parquet")
    assert df.height == summary["benchmarks"][name]["rows"] > 0
    assert PROVENANCE <= set(df.columns)
    assert df["seed"].unique().to_list() == [7] and df["cores"][0] >= 1
    for fig in FIGURES[name]:
        assert (out / "figures" / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.startswith(".staging")]


def test_report_gathers_every_benchmark_run_into_the_folder(bench_dir):
    out, _ = bench_dir
    report = (out / "report.md").read_text()
    for title in ("Distribution analysis", "sigma intervals", "Computation time", "nested"):
        assert title in report
    page = (out / "index.html").read_text()
    assert page.count("data:image/png;base64,") == sum(len(v) for v in FIGURES.values())
    assert "Intel" in report or "cores" in report


def test_distribution_sets_reach_the_scalar_optimum(bench_dir):
    out, _ = bench_dir
    df = pl.read_parquet(out / "distributions.parquet")
    assert set(df["distribution"]) == {"uniform", "normal", "gumbel", "lognormal"}
    tol = 1e-6 * df["optimum"].abs().clip(1e-9)
    # every set is certified: bound <= true optimum <= size; proven-optimal sets hit it
    assert ((df["bound"] <= df["optimum"] + tol) & (df["optimum"] <= df["size"] + tol)).all()
    proven = df.filter(pl.col("status") == "optimal")
    assert proven.height > 0
    assert ((proven["size"] - proven["optimum"]).abs()
            <= 1e-6 * proven["optimum"].abs().clip(1e-9)).all()
    assert (df.filter(pl.col("alpha") == 1.0)["area_reduction"] == 0.0).all()
    assert (df["area_reduction"] >= 0).all() and (df["area_reduction"] < 1).all()


def test_sigma_errors_are_measured_against_the_true_interval(bench_dir):
    out, _ = bench_dir
    df = pl.read_parquet(out / "sigma.parquet")
    assert sorted(set(df["alpha"])) == [0.68, 0.95]
    one = df.filter(pl.col("k_sigma") == 1.0)
    assert ((one["error_upper"] - (one["upper"] - 1.0)).abs() < 1e-12).all()
    assert ((one["deviation_upper"] - (one["upper"] - 0.99446)).abs() < 1e-4).all()
    assert (df["empirical_coverage"] >= df["alpha"] - 1e-9).all()
    # every set is the scalar optimum, so the spread below is the estimator's, not the solver's
    assert ((df["width"] - df["optimum_width"]).abs() <= 1e-9 * df["width"]).all()
    assert (df["within"] == (df["error_max"] <= 0.10)).all()


def test_sigma_study_errors_shrink_with_n_and_the_report_reads_the_target(bench_dir):
    out, _ = bench_dir
    quick = defaults()["bench"]["quick"]
    sizes, draws = quick["sigma_sizes"], quick["sigma_draws"]
    df = pl.read_parquet(out / "sigma.parquet")
    assert df.group_by("n").len().sort("n").rows() == [(n, 2 * d) for n, d in zip(sizes, draws)]
    summary = pl.read_parquet(out / "sigma_summary.parquet").sort("alpha", "n")
    assert summary.height == 2 * len(sizes) and PROVENANCE <= set(summary.columns)
    for alpha in (0.68, 0.95):
        g = summary.filter(pl.col("alpha") == alpha)
        first, last = g.row(0, named=True), g.row(-1, named=True)
        for col in ("bound_error_median", "width_error_median", "centre_deviation_median",
                    "width_deviation_median"):
            assert 0 < last[col] < first[col], (alpha, col)
        assert last["within_fraction"] >= first["within_fraction"]
        assert (g["bound_error_median"] <= g["bound_error_p90"]).all()
        assert (g["bound_error_p95"] <= g["bound_error_max"]).all()
        assert g["within_fraction"].is_between(0, 1).all()
    report = (out / "report.md").read_text()
    assert "*Read as the mean over draws*" in report and "*Read per draw*" in report
    assert "N = 1,000" in report and "measured rate" in report


def test_sigma_sizes_and_draws_from_the_command_line(ers, tmp_path):
    out = tmp_path / "b"
    ers("bench", "sigma", "-o", out, "--sizes", "800,50,200", "--draws", "10,30,20", "-q")
    df = pl.read_parquet(out / "sigma.parquet")
    assert df.group_by("n").len().sort("n").rows() == [(50, 60), (200, 40), (800, 20)]
    report = (out / "report.md").read_text()
    assert "not read, N = 1,000 is not among the sizes run" in report
    assert report.count("+/- ") >= 6  # a rate with its standard error per quantity and alpha
    ers("bench", "sigma", "-o", out, "--sizes", "60", "--draws", "5", "-q")
    assert pl.read_parquet(out / "sigma.parquet")["n"].unique().to_list() == [60]
    for bad in (["--sizes", "50,200", "--draws", "1,2,3"], ["--sizes", "5"],
                ["--sizes", "50,x"], ["--sizes", "50,50"]):
        proc = ers("bench", "sigma", "-o", tmp_path / "c", *bad, expect=2)
        assert b"sizes" in proc.stderr or b"draws" in proc.stderr
    assert not (tmp_path / "c").exists()


def test_timing_marks_refused_leave_k_out_cells_as_timeouts(ers, tmp_path):
    conf = tmp_path / "bench.toml"
    conf.write_text("[bench]\ntiming_n = [12]\ntiming_k = [1, 3]\ntiming_steps = 6\n"
                    "extended_n = [12]\nextended_alphas = [0.5]\nmax_combinations = 100\n"
                    "repeats = 1\n")
    ers("bench", "timing", "-o", tmp_path / "b", "--config", conf, "--time-limit", "20", "-q")
    df = pl.read_parquet(tmp_path / "b" / "timing.parquet")
    lko = df.filter(pl.col("method") == "leave-k-out").sort("k")
    assert lko["status"].to_list() == ["optimal", "refused"]
    assert "C(12, 3) = 220" in lko["note"][1]
    milp = df.filter(pl.col("method") == "paper-milp").sort("k")
    assert milp["finished"].all()
    assert abs(milp["objective"][0] - lko["objective"][0]) <= 1e-6 * lko["objective"][0]
    report = (tmp_path / "b" / "report.md").read_text()
    assert "—" in report and "Time limit 20 s" in report


def test_bad_requests_exit_2_without_output(ers, tmp_path):
    proc = ers("bench", "speed", "-o", tmp_path / "b", expect=2)
    assert b"speed" in proc.stderr
    conf = tmp_path / "bad.toml"
    conf.write_text("[bench]\nrepeats = 0\n")
    proc = ers("bench", "sigma", "-o", tmp_path / "b", "--config", conf, expect=2)
    assert b"repeats" in proc.stderr
    proc = ers("bench", "sigma", "-o", "-", expect=2)
    assert proc.stdout == b""
    assert not (tmp_path / "b").exists()


def test_quick_sizes_yield_to_explicit_flags():
    section = defaults()["bench"]
    s = resolve_settings(section, quick=True, repeats=3)
    assert s.repeats == 3 and s.timing_n == tuple(section["quick"]["timing_n"]) and s.quick
    full = resolve_settings(section)
    assert full.timing_n == (100, 500) and full.timing_k == (1, 2, 3, 4, 5, 10)
    with pytest.raises(UsageError, match="alpha"):
        resolve_settings(section, nested_alphas=[0.5, 1.5])


def test_chained_sweep_gives_nested_sets_no_smaller_than_the_optimum():
    X = lane_keeping(14, 5, seed=2)
    alphas = [1.0, 0.8, 0.6, 0.4]
    chain = chained_sweep(paper_milp, X, alphas, dt=0.1)
    for (_, _, outer), (_, _, inner) in itertools.pairwise(chain):
        assert not (inner & ~outer).any()
    for alpha, tube, kept in chain:
        assert kept.sum() >= int(alpha * 14 - 1e-9)
        assert tube.objective >= paper_milp(X, alpha).objective - 1e-9
