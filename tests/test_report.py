"""`ers report` through the CLI on a real run folder: every figure a valid PNG (and SVG), the
HTML self-contained with no missing file, sections skipped when their input is absent, and the
report folder replaced whole on a rerun."""

from __future__ import annotations

import base64
import json
import re
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from test_evaluate import driving, nested_tubes, sets_frame, windows_frame

from pipelines import contracts
from pipelines.evaluate import evaluate, write_evaluation
from pipelines.intent import train_intent

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ALPHAS = [1.0, 0.5, 0.2]


def _membership(X, mode, ids, alphas):
    score = np.abs(X - np.median(X, axis=0)).sum(axis=(1, 2))
    order = np.argsort(score, kind="stable")
    rows = []
    for a in alphas:
        k = max(1, int(np.ceil(a * len(X) - 1e-9)))
        kept = np.zeros(len(X), dtype=bool)
        kept[order[:k]] = True
        rows += [{"mode": mode, "alpha": a, "window_id": w, "kept": bool(f)}
                 for w, f in zip(ids, kept)]
    return rows


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run folder written by the real stages (sets by pointwise min/max of nested subsets)."""
    root = tmp_path_factory.mktemp("run")
    keep, change = driving(60, steps=10, seed=1), driving(60, steps=10, seed=2, lateral=3.5)
    X = np.concatenate([keep, change])
    modes = ["lane_keep"] * 60 + ["lane_change"] * 60
    splits = (["train"] * 40 + ["test"] * 20) * 2
    ids = [f"w{i:04d}" for i in range(120)]
    w = windows_frame(X, modes, splits, ids=ids)
    rng = np.random.default_rng(0)
    w = w.with_columns(f_gap=pl.Series(np.where(np.array(modes) == "lane_change", 1.0, 0.0)
                                       + rng.normal(0, 0.3, 120)),
                       driver_id=pl.Series([f"d{i % 4}" for i in range(120)]))
    contracts.write_table(w, root / "windows", contracts.WINDOWS)
    sets = sets_frame({**nested_tubes(keep[:40], "lane_keep", ALPHAS),
                       **nested_tubes(change[:40], "lane_change", ALPHAS)})
    contracts.write_table(sets, root / "sets", contracts.SETS)
    mem = pl.DataFrame(_membership(keep[:40], "lane_keep", ids[:40], ALPHAS)
                       + _membership(change[:40], "lane_change", ids[60:100], ALPHAS))
    contracts.write_table(mem, root / "sets" / "membership.parquet", contracts.MEMBERSHIP)
    model, im, isum = train_intent(w, classifier="logreg", cv_folds=2, seed=0)
    model.save(root / "intent", metrics=im, summary=isum)
    metrics, per_window, summary = evaluate(w, sets, model=model, baseline_draws=20)
    write_evaluation(root / "metrics", metrics, per_window, summary)
    assert (root / "metrics" / "baseline.parquet").is_file()
    return root


def _html_outside_scripts(page: str) -> str:
    """The page less its inlined scripts (BokehJS holds strings that look like attributes)."""
    return re.sub(r"<script\b.*?</script>", "", page, flags=re.S)


def _check_report(report: Path) -> str:
    index = report / "index.html"
    page = index.read_text()
    assert not re.search(r"<script[^>]+src=", page), "the page must not load scripts from files"
    figures = sorted((report / "figures").glob("*.png"))
    assert figures, "no figures written"
    for png in figures:
        assert png.read_bytes()[:8] == PNG_MAGIC, png
        svg = png.with_suffix(".svg")
        assert svg.is_file() and b"<svg" in svg.read_bytes()[:2000], svg
    refs = re.findall(r"""(?:src|href)=['"]([^'"]+)['"]""", _html_outside_scripts(page))
    assert refs
    for ref in refs:
        if ref.startswith("data:image/png;base64,"):
            assert base64.b64decode(ref.split(",", 1)[1])[:8] == PNG_MAGIC
        else:
            assert not re.match(r"^[a-z]+://", ref), f"external reference {ref}"
            assert (report / ref).is_file(), f"index.html references missing {ref}"
    embedded = sum(r.startswith("data:image/png") for r in refs)
    live = set(re.findall(r"data-figure='([^']+)'", page))
    assert embedded + len(live) == len(figures)
    assert live <= {p.stem for p in figures}
    md = (report / "report.md").read_text()
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md):
        assert (report / link).is_file(), link
    return page


def test_report_through_the_cli_has_every_figure_and_no_missing_file(ers, run_dir, tmp_path):
    out = tmp_path / "report"
    proc = ers("report", run_dir, "-o", out, "--json")
    summary = json.loads(proc.stdout)
    assert Path(summary["index"]) == out / "index.html"
    page = _check_report(out)
    names = {p.stem for p in (out / "figures").glob("*.png")}
    assert {"tradeoff", "area_reduction", "tubes_lane_keep", "tubes_lane_change", "solver",
            "dataset", "exits"} <= names
    assert set(summary["beats_baseline"]) == {"lane_keep", "lane_change"}
    for mode in ("lane keeping", "lane changing"):
        for source in ("oracle", "predicted"):
            assert re.search(f"<tr><td>{mode}</td><td>{source}</td>"
                             r"(<td>(yes|no|no \(alpha [0-9., a-z]+\))</td>){3}</tr>",
                             page), (mode, source)
    assert "`" not in _html_outside_scripts(page), "raw backticks in the HTML"
    assert "<div class='side'>" not in page  # no --compare: one paper table per mode
    assert page.count("<caption>lane keeping, condition none, directions pooled:") == 1
    # The interactive figures are in the page; the static ones stay beside it for papers.
    assert {"tradeoff", "tubes_lane_keep", "tubes_lane_change"} <= set(
        re.findall(r"data-figure='([^']+)'", page))
    assert "test drivers</td>" in page and "test logs</td>" in page
    md = (out / "report.md").read_text()
    assert "| alpha | accuracy (oracle) | precision (oracle) | cum. error m (oracle)" in md
    assert "intent_confusion" in names
    assert "accuracy (predicted)" in md

    # A rerun replaces the report's own files: a file of someone else's stays, nothing is
    # left beside the folder (pipelines/outputs.py).
    (out / "figures" / "mine.png").write_bytes(PNG_MAGIC)
    ers("report", run_dir, "-o", out, "-q")
    assert (out / "figures" / "mine.png").read_bytes() == PNG_MAGIC
    assert (out / "report.md").read_text() == md
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]


def test_report_without_optional_inputs_skips_those_sections(ers, run_dir, tmp_path):
    bare = tmp_path / "bare"
    (bare / "sets").mkdir(parents=True)
    (bare / "metrics").mkdir()
    shutil.copy(run_dir / "sets" / "sets.parquet", bare / "sets")
    shutil.copy(run_dir / "metrics" / "metrics.parquet", bare / "metrics")
    out = tmp_path / "report"
    ers("report", bare, "-o", out, "-q")
    page = _check_report(out)
    assert "Skipped windows" in page and "Skipped intent" in page
    assert "Skipped frames" in page
    assert (out / "figures" / "tubes_lane_keep.png").is_file()  # tubes alone, no trajectories


def test_report_takes_its_section_of_the_config_and_the_metrics_tolerance(ers, run_dir,
                                                                          tmp_path):
    """`[report]` of `--config` shapes the figures (it was once read from the bundled defaults
    only), `svg = false` leaves the SVGs out (files, links, manifest), and the exits drawn use
    the tolerance the metrics were scored with."""
    from matplotlib.image import imread

    from pipelines import outputs
    from pipelines.report._inputs import load_run

    config = tmp_path / "report.toml"
    config.write_text("[report]\ntube_alphas = [1.0]\nsvg = false\n")
    ers("report", run_dir, "-o", tmp_path / "one", "--config", config, "-q")
    ers("report", run_dir, "-o", tmp_path / "four", "-q")
    one, four = (imread(tmp_path / d / "figures" / "tubes_lane_keep.png").shape[1]
                 for d in ("one", "four"))
    assert one < four / 2  # one panel per alpha drawn: 1 against the default 4
    pngs = {p.stem for p in (tmp_path / "four" / "figures").glob("*.png")}
    assert {p.stem for p in (tmp_path / "four" / "figures").glob("*.svg")} == pngs
    assert {p.stem for p in (tmp_path / "one" / "figures").glob("*.png")} == pngs
    assert not list((tmp_path / "one" / "figures").glob("*.svg"))
    assert not [f for f in outputs.verify(tmp_path / "one")["files"] if f.endswith(".svg")]
    page = (tmp_path / "one" / "index.html").read_text()
    assert "figures/tubes_lane_keep.png'>PNG</a>" in page and ".svg'>SVG" not in page
    assert load_run(run_dir).tolerance == 1e-6


def test_report_refuses_to_replace_a_folder_that_is_not_a_report(ers, run_dir, tmp_path):
    precious = tmp_path / "data"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me")
    proc = ers("report", run_dir, "-o", precious, expect=2)
    assert "files ers did not write (first: notes.txt)" in proc.stderr.decode()
    assert (precious / "notes.txt").read_text() == "keep me"


def test_report_without_metrics_exits_2_with_one_line(ers, run_dir, tmp_path):
    bare = tmp_path / "bare"
    (bare / "sets").mkdir(parents=True)
    shutil.copy(run_dir / "sets" / "sets.parquet", bare / "sets")
    proc = ers("report", bare, "-o", tmp_path / "report", expect=2)
    lines = proc.stderr.decode().strip().splitlines()
    assert len(lines) == 1 and "metrics" in lines[0]
    assert not (tmp_path / "report").exists()


def test_exits_computed_from_windows_agree_with_the_evaluation(run_dir):
    """Without per-window metrics the tube figure computes first exits and cumulative errors
    itself; on the same windows and sets they must be the evaluation's."""
    from pipelines.report._inputs import load_run
    from pipelines.report.tubeview import exits

    run = load_run(run_dir)
    for mode in ("lane_keep", "lane_change"):
        part = run.sets.filter(pl.col("mode") == mode).sort("alpha", descending=True)
        test = run.windows.filter((pl.col("mode") == mode) & (pl.col("split") == "test")) \
            .sort("window_id")
        stored = exits(test, mode, part, run.window_metrics, 1e-6)
        computed = exits(test, mode, part, None, 1e-6)
        assert stored[0] == computed[0]
        assert any(f >= 0 for row in stored[0] for f in row)  # some window leaves
        np.testing.assert_allclose(stored[1], computed[1], rtol=1e-9, atol=1e-9)


def test_tradeoff_draws_every_mode_source_the_metrics_hold():
    """The predicted mode set's rows get their own curve beside oracle and predicted, in the
    static figure and the interactive one."""
    from bokeh.embed import json_item

    from pipelines.report import figures, interactive

    rows = [{"mode": mode, "alpha": a, "mode_source": src, "accuracy": a - d,
             "precision": 0.5 + 0.4 * (1 - a) - d, "baseline_accuracy": a - 0.2,
             "baseline_precision": 0.4, "n_test": 40, "cumulative_error": 0.1}
            for mode in ("lane_keep", "lane_change") for a in (1.0, 0.8, 0.5)
            for src, d in (("oracle", 0.0), ("predicted", 0.05), ("predicted_set", 0.02))]
    metrics = pl.DataFrame(rows)
    fig = figures.tradeoff(metrics)
    labels = [t.get_text() for ax in fig.axes if ax.get_legend()
              for t in ax.get_legend().get_texts()]
    labels += [line.get_label() for ax in fig.axes for line in ax.get_lines()]
    assert {"ERS, oracle mode", "ERS, predicted mode",
            "ERS, predicted mode set (hull)"} <= set(labels)
    page = json.dumps(json_item(interactive.tradeoff(metrics).model))
    assert "ERS, predicted mode set (hull)" in page
    without = figures.tradeoff(metrics.filter(pl.col("mode_source") != "predicted_set"))
    assert "ERS, predicted mode set (hull)" not in [
        line.get_label() for ax in without.axes for line in ax.get_lines()]


def test_headline_names_the_alphas_where_the_ers_is_not_ahead():
    from pipelines.report import tables

    verdict = {"lane_change": {
        "oracle": {"precision": True, "accuracy": False, "tradeoff": False,
                   "misses": {"precision": [], "accuracy": [0.9, 0.8, 0.7, 0.5, 0.1],
                              "tradeoff": [0.1]}},
        "oracle, conformal": {"precision": None, "accuracy": True, "tradeoff": True,
                              "misses": {"precision": [], "accuracy": [], "tradeoff": []}}}}
    table = tables.verdicts(verdict, ["lane_change"])
    assert table.rows == [
        ["lane changing", "oracle", "yes", "no (alpha 0.90, 0.80, 0.70 and 2 more)",
         "no (alpha 0.10)"],
        ["lane changing", "oracle, conformal", "not evaluated", "yes", "yes"]]
