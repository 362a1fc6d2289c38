"""The report of sets fitted with a conditioning (issue 16): tubes drawn in the coordinates
they hold (x - v0 t under `speed`), one panel per direction when lane changes are split or
mirrored, the drawn sample reaching every tube edge, and exits that agree with containment
tested in the window frame."""

from __future__ import annotations

import re

import numpy as np
import polars as pl
import pytest
from test_evaluate import DT, driving, nested_tubes, sets_frame, windows_frame

from pipelines import contracts
from pipelines.conditioning import Conditioning
from pipelines.ers.sets import fit_sets
from pipelines.evaluate import evaluate, write_evaluation
from pipelines.report import tubeview

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("speed_split_run")

ALPHAS = [1.0, 0.5]
N = 24  # windows per intent: 16 train, 8 test


def _windows() -> pl.DataFrame:
    keep = driving(N, steps=8, seed=3)
    left = driving(N, steps=8, seed=4, lateral=3.5)
    right = driving(N, steps=8, seed=5, lateral=-3.5)
    X = np.concatenate([keep, left, right])
    modes = ["lane_keep"] * N + ["lane_change"] * (2 * N)
    splits = (["train"] * 16 + ["test"] * 8) * 3
    v0 = X[:, 1, 0] / DT  # the speed over the first step
    w = windows_frame(X, modes, splits, v0=v0)
    rng = np.random.default_rng(6)
    return w.with_columns(direction=pl.Series([None] * N + ["left"] * N + ["right"] * N,
                                              dtype=pl.String),
                          driver_id=pl.Series([f"d{i % 4}" for i in range(3 * N)]),
                          agent_id=pl.Series([f"a{i:02d}" for i in range(3 * N)]),
                          frame=pl.lit("road"),
                          heading0=pl.Series(rng.uniform(-0.05, 0.05, 3 * N)))


def _frames(w: pl.DataFrame) -> pl.DataFrame:
    """Each window's vehicle on the map: a pose at t0 (position, heading), the window's
    points turned into the world with theta = heading - heading0, one frame per step."""
    from pipelines.window_frame import to_world

    rng = np.random.default_rng(7)
    parts = []
    for r in w.iter_rows(named=True):
        x0, y0, heading = rng.uniform(-500, 500), rng.uniform(-500, 500), rng.uniform(-3, 3)
        px, py = to_world(np.array(r["x"]), np.array(r["y"]), x0, y0, heading - r["heading0"])
        n = len(px)
        parts.append(pl.DataFrame({
            "log_id": r["log_id"], "agent_id": r["agent_id"], "driver_id": r["driver_id"],
            "is_ego": True, "t": r["t0"] + np.arange(n) * DT, "x": px, "y": py,
            "heading": np.full(n, heading), "speed": np.full(n, r["v0"]), "blinker": "none",
            "lane": pl.Series([0] * n, dtype=pl.Int32)}))
    return pl.concat(parts)


def _fit(w: pl.DataFrame, cond: Conditioning) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Sets (pointwise min/max of nested subsets, in tube coordinates) and membership."""
    fitting = cond.fitting(w).filter(pl.col("split") == "train")
    tubes, mem = {}, []
    for mode in cond.fitted_modes:
        part = fitting.filter(pl.col("mode") == mode)
        X = np.stack([np.array(part["x"].to_list()), np.array(part["y"].to_list())], axis=2)
        nested = nested_tubes(X, mode, ALPHAS)
        tubes.update(nested)
        for a in ALPHAS:
            lo, hi, _ = nested[(mode, a)]
            inside = ((X >= lo - 1e-12) & (X <= hi + 1e-12)).all(axis=(1, 2))
            mem += [{"mode": mode, "alpha": a, "window_id": i, "kept": bool(k)}
                    for i, k in zip(part["window_id"], inside)]
    sets = sets_frame(tubes).with_columns(**{k: pl.lit(v) for k, v in cond.columns().items()})
    return sets, pl.DataFrame(mem)


def _run_folder(root, w: pl.DataFrame, condition: str, directions: str):
    """A run folder (frames, windows, sets, metrics) of `w` through the real fit and
    evaluate."""
    contracts.write_table(_frames(w), root / "frames", contracts.FRAMES)
    contracts.write_table(w, root / "windows", contracts.WINDOWS)
    sets, mem = fit_sets(w, alphas=ALPHAS, condition=condition, directions=directions)
    contracts.write_table(sets, root / "sets", contracts.SETS)
    contracts.write_table(mem, root / "sets" / "membership.parquet", contracts.MEMBERSHIP)
    metrics, per_window, summary = evaluate(w, sets, baseline_draws=5)
    write_evaluation(root / "metrics", metrics, per_window, summary)
    return root


@pytest.fixture(scope="module")
def speed_split_run(tmp_path_factory):
    """A run folder of speed/split sets."""
    return _run_folder(tmp_path_factory.mktemp("speed_split"), _windows(), "speed", "split")


def _first_exits(raw: pl.DataFrame, cond: Conditioning, row: dict) -> np.ndarray:
    """First exit step (-1 inside) of window-frame trajectories against a placed tube."""
    Xw, Yw = np.array(raw["x"].to_list()), np.array(raw["y"].to_list())
    lx, ux, ly, uy = (np.asarray(row[k]) for k in ("lower_x", "upper_x", "lower_y", "upper_y"))
    plx, pux = cond.place(lx, ux, raw["v0"].to_numpy(), DT)
    out = (Xw < plx - 1e-9) | (Xw > pux + 1e-9) | (Yw < ly - 1e-9) | (Yw > uy + 1e-9)
    return np.where(out.any(axis=1), out.argmax(axis=1), -1)


@pytest.mark.parametrize("cond", [Conditioning("speed", "split"), Conditioning("none", "mirror"),
                                  Conditioning("speed", "pooled")], ids=str)
def test_drawn_sample_reaches_every_tube_edge_and_exits_match_window_frame(cond):
    w = _windows()
    sets, mem = _fit(w, cond)
    cap = 12  # fewer than the 16 training windows of a mode: the sample is drawn
    views = tubeview.views(sets, cond, w, mem, None, cap, 1e-9)
    assert [v.mode for v in views] == sorted(cond.scored_modes)
    for view in views:
        assert view.train.height == cap
        assert view.n_train == (32 if view.mode == "lane_change" else 16)
        X = np.stack([np.array(view.train[k].to_list()) for k in ("x", "y")], axis=2)
        for i in range(len(view.alphas)):
            lx, ux, ly, uy = view.bounds(i)
            kept = np.asarray(view.kept[i], dtype=bool)
            own = X[kept]
            if cond.directions == "mirror" and view.mode != "lane_keep":
                # the shared tube's edges may come from the other side: only inclusion holds
                assert (own[:, :, 1] <= uy + 1e-9).all() and (own[:, :, 1] >= ly - 1e-9).all()
                continue
            np.testing.assert_allclose(own[:, :, 0].min(axis=0), lx, atol=1e-9)
            np.testing.assert_allclose(own[:, :, 0].max(axis=0), ux, atol=1e-9)
            np.testing.assert_allclose(own[:, :, 1].min(axis=0), ly, atol=1e-9)
            np.testing.assert_allclose(own[:, :, 1].max(axis=0), uy, atol=1e-9)
        # first exits, brute force in the window frame against the placed tube
        raw = w.filter(pl.col("window_id").is_in(view.test["window_id"].implode())) \
            .sort("window_id")
        for i in range(len(view.alphas)):
            want = _first_exits(raw, cond, view.part.row(i, named=True))
            assert view.first[i] == want.tolist()
        assert any(f >= 0 for row in view.first for f in row)  # some window leaves
    if cond.directed:
        right = next(v for v in views if v.mode == "lane_change_right")
        assert np.array(right.test["y"].to_list())[:, -1].mean() < 0  # right changes, as driven
        if cond.directions == "mirror":
            left = next(v for v in views if v.mode == "lane_change_left")
            np.testing.assert_allclose(right.bounds(0)[3], -left.bounds(0)[2])


def test_report_of_speed_split_sets_draws_each_direction_in_tube_coordinates(ers,
                                                                            speed_split_run,
                                                                            tmp_path):
    """Through the CLI, with `--compare` a none/pooled evaluation of the same windows: its
    paper table beside the run's per mode, each labelled by its choices, its numbers the
    compared metrics'. (Without `--compare` one table per mode: tests/test_report.py.)"""
    from pipelines.report._inputs import load_run

    run = load_run(speed_split_run)
    assert run.conditioning == Conditioning("speed", "split")
    views = tubeview.views(run.sets, run.conditioning, run.windows, run.membership,
                           run.window_metrics, 300, 1e-6)
    for view in views:  # evaluate's first exits are where the drawn window leaves the tube
        raw = run.windows.filter(pl.col("window_id").is_in(view.test["window_id"].implode())
                                 ).sort("window_id")
        for i in range(len(view.alphas)):
            assert view.first[i] == _first_exits(raw, run.conditioning,
                                                 view.part.row(i, named=True)).tolist()
    w = _windows()
    pooled, _ = _fit(w, Conditioning())
    metrics, per_window, summary = evaluate(w, pooled.drop("condition", "directions"),
                                            baseline_draws=5)
    write_evaluation(tmp_path / "paper", metrics, per_window, summary)  # no choice columns
    out = tmp_path / "report"
    ers("report", speed_split_run, "-o", out, "--compare", tmp_path / "paper", "-q")
    names = {p.stem for p in (out / "figures").glob("*.png")}
    assert {"tubes_lane_keep", "tubes_lane_change_left", "tubes_lane_change_right"} <= names
    assert "tubes_lane_change" not in names
    page = (out / "index.html").read_text()
    assert page.count("x - v0 t (m") >= 3  # one bird's-eye axis per scored mode
    assert "condition <code>speed</code>, directions <code>split</code>" in page
    assert page.count("<caption>lane keeping, condition speed, directions split:") == 1
    svg = (out / "figures" / "tubes_lane_change_right.svg").read_text()
    assert "x - v0 t (m" in svg and "lane changing, right" in svg
    assert "world" in names and "Predicted sets on the map" in page
    sides = re.findall(r"<div class='side'>(.*?)</div>", page, flags=re.S)
    assert len(sides) == 2  # lane changing, lane keeping
    for side, mode in zip(sides, ("lane_change", "lane_keep")):
        caps = re.findall(r"<caption>([^<]*)</caption>", side)
        assert caps[0].endswith("condition speed, directions split")
        assert caps[1].endswith("condition none, directions pooled")
        second = side.split("</table>")[1]
        row = metrics.filter((pl.col("mode") == mode) & (pl.col("mode_source") == "oracle")
                             & (pl.col("alpha") == 0.5)).row(0, named=True)
        assert (f"<tr><td>0.50</td><td>{row['accuracy']:.2f}</td>"
                f"<td>{row['precision']:.2f}</td>") in second
    md = (out / "report.md").read_text()
    assert md.count("condition none, directions pooled*") == 2


def test_compare_with_no_metrics_exits_2_with_one_line(ers, speed_split_run, tmp_path):
    proc = ers("report", speed_split_run, "-o", tmp_path / "bad", "--compare",
               tmp_path / "nowhere", expect=2)
    err = proc.stderr.decode()
    assert "nowhere" in err and "metrics.parquet" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "bad").exists()


def _inside_box(p: np.ndarray, box: np.ndarray, theta: float, tol: float = 1e-6) -> bool:
    """Whether p lies in a box whose corners run lower-left, lower-right, upper-right,
    upper-left in a frame turned by `theta` (boxes may be thin as a line)."""
    along, across = np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta),
                                                                        np.cos(theta)])
    d = p - box[0]
    width, height = (box[1] - box[0]) @ along, (box[3] - box[0]) @ across
    assert abs((box[1] - box[0]) @ across) < 1e-6 and abs((box[3] - box[0]) @ along) < 1e-6
    return bool(-tol <= d @ along <= width + tol and -tol <= d @ across <= height + tol)


@pytest.fixture(scope="module")
def scene_run(tmp_path_factory):
    """A run folder of scene/mirror sets: the windows carry the nominal's features, each
    window's lead closing at its own speed."""
    from pipelines.conditioning import SCENE_FEATURES

    w = _windows()
    rng = np.random.default_rng(8)
    n = w.height
    values = {"f_speed": w["v0"].to_numpy(), "f_accel": rng.normal(0, 0.3, n),
              "f_lead_present": np.ones(n), "f_lead_gap": rng.uniform(10, 50, n),
              "f_lead_rel_speed": rng.uniform(-5, 0, n), "f_lead_ttc": rng.uniform(2, 10, n)}
    w = w.with_columns([pl.Series(f, values[f]) for f in SCENE_FEATURES])
    return _run_folder(tmp_path_factory.mktemp("scene"), w, "scene", "mirror")


@pytest.mark.parametrize("fixture", ["speed_split_run", "scene_run"])
def test_world_placement_follows_the_frames_and_boxes_hold_the_path(fixture, request):
    """On the map, a window's path is its vehicle's frames, and each step's predicted box
    (its tube placed with v0 t, and the window's own nominal under scene, turned with theta =
    heading - heading0) holds the path wherever evaluate says the window is inside."""
    from pipelines.report import world
    from pipelines.report._inputs import load_run

    run = load_run(request.getfixturevalue(fixture))
    frames = pl.read_parquet(run.frames_files)
    views = tubeview.views(run.sets, run.conditioning, run.windows, run.membership,
                           run.window_metrics, 300, 1e-6)
    shown = world.cases(views, run.windows, run.frames_files, run.conditioning, 1.0)
    assert len(shown) == 2 * len(views)
    assert {c.mode for c in shown} == {"lane_keep", "lane_change_left", "lane_change_right"}
    assert any(c.first_exit >= 0 for c in shown)
    for case in shown:
        r = run.windows.filter(pl.col("window_id") == case.window_id).row(0, named=True)
        own = frames.filter(pl.col("agent_id") == r["agent_id"]).sort("t")
        np.testing.assert_allclose(case.path, own.select("x", "y").to_numpy(), atol=1e-6)
        theta = own["heading"][0] - r["heading0"]
        inside = [_inside_box(p, q, theta) for p, q in zip(case.path, case.boxes)]
        if case.first_exit < 0:
            assert all(inside)
        else:
            assert inside[:case.first_exit] == [True] * case.first_exit
            assert not inside[case.first_exit]


def test_share_figure_legends_cover_no_plotted_point(speed_split_run):
    """A legend never hides a point or the baseline (a new user found one over them)."""
    from pipelines.report import figures
    from pipelines.report._inputs import load_run

    run = load_run(speed_split_run)
    for fig in (figures.tradeoff(run.metrics, run.baseline_curve),
                figures.exits(run.window_metrics, run.sets, [1.0, 0.5])):
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        for ax in fig.axes:
            legend = ax.get_legend()
            assert legend is not None
            box = legend.get_window_extent(renderer)
            pts = [ax.transData.transform(line.get_xydata()) for line in ax.get_lines()]
            pts = np.concatenate([p for p in pts if len(p)])
            pts = pts[np.isfinite(pts).all(axis=1)]
            assert len(pts) > 10
            inside = ((pts[:, 0] >= box.x0) & (pts[:, 0] <= box.x1)
                      & (pts[:, 1] >= box.y0) & (pts[:, 1] <= box.y1))
            assert not inside.any(), f"legend over {inside.sum()} points of {ax.get_title()}"


def test_html_shows_code_spans_in_tables_and_text_never_raw_backticks():
    from pipelines.report.tables import Table, inline

    assert inline("use `none` & <b>") == "use <code>none</code> &amp; &lt;b&gt;"
    assert "`" not in inline("an odd ` one")
    page = Table(["`mode`"], [["`a`"]], "caption `x`").html()
    assert "`" not in page and page.count("<code>") == 3
