"""The report's test scene (issue 17): on a run of real stages (the session fixture `work` of
tests/conftest.py), the scene is the test window start with the most vehicles around it, its
boxes, modes and scores are the Predictor's (its model rebuilt with numpy, as skops' scores),
the figure is in the page and report.md, and a run without an intent model skips it with a
note."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from pipelines import contracts
from pipelines.intent import load_model
from pipelines.predict import Predictor
from pipelines.report import numpy_classifiers, scene

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("predict_work")

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _near_counts(windows: pl.DataFrame, frames: pl.DataFrame) -> dict[str, int]:
    """Brute force: other vehicles within RADIUS m of each test window's vehicle at t0."""
    out = {}
    for r in windows.filter(pl.col("split") == "test").iter_rows(named=True):
        at = frames.filter((pl.col("log_id") == r["log_id"])
                           & ((pl.col("t") - r["t0"]).abs() < r["dt"] / 2))
        me = at.filter(pl.col("agent_id") == r["agent_id"])
        if me.height == 0:
            continue
        d = np.hypot(at["x"].to_numpy() - me["x"][0], at["y"].to_numpy() - me["y"][0])
        other = (at["agent_id"] != r["agent_id"]).to_numpy()
        out[r["window_id"]] = int(((d <= scene.RADIUS) & other).sum())
    return out


def test_scene_is_the_busiest_test_start_and_draws_the_predictors_boxes(work):
    windows = contracts.read_table(work / "windows", contracts.WINDOWS)
    files = contracts.resolve_parquet(work / "frames", contracts.FRAMES)
    sc, why = scene.build(work, windows, files, 0.8)
    assert sc is not None, why
    frames = pl.read_parquet(files)
    counts = _near_counts(windows, frames)
    assert counts[sc.window_id] == max(counts.values()) >= 1
    win = windows.filter(pl.col("window_id") == sc.window_id).row(0, named=True)
    assert win["split"] == "test" and sc.agents[0] == win["agent_id"] and sc.t == win["t0"]
    assert 2 <= len(sc.agents) <= scene.MAX_PREDICTED
    assert sc.alpha == 1.0  # of the fitted alphas 1 and 0.5, the nearest 0.8

    # the same agents through the planner's API at the same moment: the same boxes and modes
    p = Predictor.load(work / "sets", work / "intent", windows=work / "windows",
                       alphas=[sc.alpha])
    past = frames.filter((pl.col("log_id") == sc.log_id)
                         & pl.col("t").is_between(sc.t - scene.PAST_S, sc.t + 1e-9))
    mine = pl.col("agent_id").is_in(sc.agents)
    tubes = p.predict(past.filter(mine), past.filter(~mine))
    order = [sc.agents.index(a) for a in sorted(sc.agents)]
    np.testing.assert_allclose(sc.boxes[order], tubes.corners()[:, 0], atol=1e-9)
    assert [sc.modes[i] for i in order] == tubes.mode.tolist()
    np.testing.assert_allclose(sc.scores[order], tubes.mode_score, rtol=1e-9, atol=1e-12)
    # the scene's model is rebuilt with numpy (no scikit-learn import), scoring as skops' does
    light = load_model(work / "intent", read=numpy_classifiers.read)
    assert not isinstance(light.pooled, numpy_classifiers.Deferred)
    np.testing.assert_allclose(light.decision(windows), p.model.decision(windows), rtol=1e-9,
                               atol=1e-12)
    assert (light.predict_intent(windows) == p.model.predict_intent(windows)).all()
    # every vehicle of the log is drawn in each panel, at its pose then
    assert len(sc.poses) == len(sc.offsets) == scene.PANELS and sc.offsets[0] == 0.0
    end = sc.poses[-1].filter(pl.col("agent_id") == sc.agents[0])
    assert np.allclose(end.select("x", "y").to_numpy()[0], sc.paths[0][-1], atol=1.0)


def test_report_holds_the_scene_and_skips_it_without_a_model(ers, work, tmp_path):
    out = tmp_path / "report"
    ers("report", work, "-o", out, "-q")
    png = (out / "figures" / "scene.png").read_bytes()
    assert png[:8] == PNG_MAGIC and len(png) > 10_000
    assert b"<svg" in (out / "figures" / "scene.svg").read_bytes()[:2000]
    page = (out / "index.html").read_text()
    assert "<h2>One test scene</h2>" in page and "at alpha 1," in page
    assert "![scene](figures/scene.png)" in (out / "report.md").read_text()

    windows = contracts.read_table(work / "windows", contracts.WINDOWS)
    files = contracts.resolve_parquet(work / "frames", contracts.FRAMES)
    sc, why = scene.build(tmp_path, windows, files, 0.8)  # a folder without intent/
    assert sc is None and "no intent model" in why
    assert scene.build(work, windows, None, 0.8)[1].startswith("no frames")


def test_numpy_classifiers_score_as_scikit_learn(tmp_path):
    """Each kind `ers train` writes, saved by skops and rebuilt with numpy, scores and predicts
    as scikit-learn does; another kind (gradient boosting) and a damaged file go to skops."""
    import pytest
    import skops.io as sio
    from sklearn.dummy import DummyClassifier
    from sklearn.ensemble import GradientBoostingClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    from pipelines.errors import InputError
    from pipelines.report.numpy_classifiers import Deferred, read

    rng = np.random.default_rng(3)
    X = rng.normal(size=(120, 5)) * [1.0, 5.0, 0.1, 2.0, 1.0] + [0.0, 3.0, 0.0, -1.0, 0.0]
    y = np.where(X[:, 0] + 0.3 * X[:, 1] + rng.normal(scale=0.5, size=120) > 1.0, "right",
                 "left")
    Xq = rng.normal(size=(40, 5)) * 2.0
    made = {
        "svm_rbf": make_pipeline(StandardScaler(), SVC(kernel="rbf", class_weight="balanced")),
        "svm_linear": make_pipeline(StandardScaler(), SVC(kernel="linear", C=10.0)),
        "svm_poly": SVC(kernel="poly", degree=2, coef0=1.0),
        "logreg": make_pipeline(StandardScaler(), LogisticRegression(max_iter=1000)),
        "dummy": DummyClassifier(strategy="most_frequent"),
        "gbm": GradientBoostingClassifier(n_estimators=5, max_depth=2, random_state=0),
    }
    for name, est in made.items():
        est.fit(X, y if name != "svm_poly" else (y == "right").astype(int))
        file = tmp_path / f"{name}.skops"
        sio.dump(est, file)
        light = read(file)
        assert isinstance(light, Deferred) == (name == "gbm"), name
        assert list(light.classes_) == list(est.classes_), name
        assert (light.predict(Xq) == est.predict(Xq)).all(), name
        if hasattr(est, "decision_function"):
            np.testing.assert_allclose(light.decision_function(Xq), est.decision_function(Xq),
                                       rtol=1e-9, atol=1e-12, err_msg=name)
    bad = tmp_path / "bad.skops"
    bad.write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(InputError, match="refusing to load model file"):
        read(bad).decision_function(Xq)
