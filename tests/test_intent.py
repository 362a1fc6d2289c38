"""The intent classifier: training, metrics, the online detector, persistence without pickle."""

from __future__ import annotations

import copy
import json
import zipfile

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from _scenes import Car, Change, Scene, frames, many

from pipelines import contracts, fingerprint
from pipelines.errors import InputError, UsageError
from pipelines.intent import (
    FORMAT_VERSION,
    IntentModel,
    _detector_key,
    _Steps,
    _step_sample,
    _step_tables,
    _tune_boundary,
    conformal_mode_set,
    detector_alarms,
    load_model,
    mode_set_members,
    scores_in_chunks,
    train_intent,
)
from pipelines.segment import segment, segment_options, timeline

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("intent_data")

OPTS = segment_options()
ARGS = {k: OPTS[k] for k in ("horizon", "dt", "stride", "test_fraction", "split_by", "max_gap",
                             "neighbour_radius")}


def fleet(drivers: int = 6, scenes_each: int = 4) -> pl.DataFrame:
    """Drivers who overtake a slow lead and keep their lane behind a fast one."""
    rng = np.random.default_rng(5)
    scenes = []
    for d in range(drivers):
        for j in range(scenes_each):
            overtake = j % 2 == 0
            cars = [Car("lead", 55.0 + rng.uniform(-5, 5), 0, 12.0 if overtake else 19.0)]
            changes = [Change(7.0 + rng.uniform(0, 2), 1)] if overtake else []
            scenes.append(Scene(log_id=f"L{d}-{j}", driver_id=f"D{d}", duration=25,
                                changes=changes, cars=cars))
    return many(scenes)


@pytest.fixture(scope="module")
def data():
    df = fleet()
    return df, segment(df, **ARGS, seed=0)


@pytest.fixture(scope="module")
def trained(data):
    df, w = data
    return train_intent(w, frames=df, classifier="logreg", cv_folds=3, seed=0)


def test_train_reports_window_and_step_metrics(data, trained):
    _, w = data
    _, metrics, summary = trained
    row = metrics.row(0, named=True)
    n_test = w.filter(pl.col("split") == "test").height
    assert row["predictor"] == "pooled" and row["n_test"] == n_test
    assert row["tn"] + row["fp"] + row["fn"] + row["tp"] == n_test
    assert 0.9 <= row["accuracy"] <= 1.0
    assert row["roc_auc"] > 0.9
    assert row["lane_changes"] == w.filter((pl.col("split") == "test")
                                           & (pl.col("mode") == "lane_change")).height
    assert row["lane_keep_minutes"] > 0 and row["false_alarms"] >= 0
    assert summary["classifier"] == "logreg"
    assert {c["classifier"] for c in summary["cv"]} == {"logreg"}
    json.dumps(summary, default=str)


def test_auto_picks_a_family_by_grouped_cv(data):
    _, w = data
    _, metrics, summary = train_intent(w, classifier="auto", cv_folds=3, seed=0)
    assert {c["classifier"] for c in summary["cv"]} == {"svm", "logreg", "gbm"}
    best = max(summary["cv"], key=lambda c: c["balanced_accuracy"])
    assert summary["classifier"] == best["classifier"]
    assert metrics["lead_time_median"].is_null().all()      # no frames, no step metrics


def test_round_trip_without_pickle(tmp_path, data, trained):
    _, w = data
    model = trained[0]
    model.save(tmp_path / "m", metrics=trained[1], summary=trained[2])
    names = sorted(p.name for p in (tmp_path / "m").iterdir())
    expected = [".ers-manifest.json", "metrics.json", "metrics.parquet", "model.json", "pooled.skops"]
    if model.detector is not None:
        expected = [expected[0], "detector.skops", *expected[1:]]
    if model.direction is not None:
        expected = sorted([*expected, "direction.skops"])
    assert names == expected
    assert trained[2]["detector_tuning"]["source"] == ("steps" if model.detector else "window")
    with zipfile.ZipFile(tmp_path / "m" / "pooled.skops") as z:
        assert "schema.json" in z.namelist()
        assert not any(n.endswith((".pkl", ".pickle")) for n in z.namelist())
    doc = json.loads((tmp_path / "m" / "model.json").read_text())
    assert doc["format_version"] == FORMAT_VERSION
    # the training windows, fingerprinted as `ers fit` records its sets' (predict compares)
    assert doc[fingerprint.METADATA_KEY] == fingerprint.train_fingerprint(
        w, ["lane_change", "lane_keep"])
    loaded = load_model(tmp_path / "m")
    assert (loaded.predict(w) == model.predict(w)).all()
    np.testing.assert_array_equal(loaded.decision(w), model.decision(w))
    assert (loaded.alarm_threshold, loaded.alarm_hold, loaded.alarm_release,
            loaded.decision_threshold) == (model.alarm_threshold, model.alarm_hold,
                                           model.alarm_release, model.decision_threshold)
    steps = timeline(data[0], **OPTS).rows
    np.testing.assert_array_equal(loaded.step_scores(steps), model.step_scores(steps))
    assert (loaded.detector is None) == (model.detector is None)
    assert set(model.predict(w)) <= {"lane_keep", "lane_change"}
    np.testing.assert_array_equal(loaded.predict_intent(w), model.predict_intent(w))
    assert loaded.mode_set == model.mode_set == doc["mode_set"]
    for directed in (False, True):
        got, want = (m.predict_mode_set(w, directed=directed) for m in (loaded, model))
        assert got[0] == want[0]
        np.testing.assert_array_equal(got[1], want[1])


def test_scores_in_chunks_and_from_spilled_steps_are_the_whole_table_scores(tmp_path, data,
                                                                          trained):
    """Scoring a chunk of rows at a time, and the test steps from their spill files (joined
    back by step), gives exactly the scores of one pass over the whole table."""
    df, w = data
    model = trained[0]
    whole = model.decision(w)
    for chunk in (64, 128, None):
        np.testing.assert_array_equal(scores_in_chunks(model.decision, w, chunk), whole)
    with pytest.raises(ValueError, match="multiple of 64"):
        scores_in_chunks(model.decision, w, 100)
    test = w.filter(pl.col("split") == "test")
    split_of = w.select("log_id", "agent_id", "split").unique(["log_id", "agent_id"])
    kept = _step_tables(df, OPTS, split_of, 2.0, None, 0)[1]
    spilled = _step_tables(df, OPTS, split_of, 2.0, None, 0, spill=tmp_path)[1]
    assert kept.spilled is None and len(spilled.spilled) > 1     # one file per test log
    assert spilled.rows.equals(kept.rows.select(_Steps.COLUMNS))
    for fn in (model.step_scores, lambda rows: model.decision(rows, per_driver=False)):
        want = fn(kept.rows)
        assert len(want) > 2 * 64
        np.testing.assert_array_equal(kept.scores(fn, chunk=64), want)
        np.testing.assert_array_equal(spilled.scores(fn, chunk=64), want)
    # each test window's start step, as the join on (log, agent, step) finds it
    rows = kept.rows.select("log_id", "agent_id", "k").with_row_index("_r")
    starts = test.select("log_id", "agent_id", k=(pl.col("t0") / kept.dt).round()
                         .cast(pl.Int64), _lc=pl.col("mode") == "lane_change") \
        .join(rows, on=["log_id", "agent_id", "k"], how="left", maintain_order="left") \
        .filter(pl.col("_r").is_not_null())
    r0, is_lc = kept._window_starts(test)
    assert len(r0) > 0 and r0.tolist() == starts["_r"].to_list()
    assert is_lc.tolist() == starts["_lc"].to_list()
    # files read in another order: the scores still go to their steps
    spilled.spilled.reverse()

    def step_id(rows):
        return (rows["seg"] * 10_000 + rows["k"]).cast(pl.Float64).to_numpy()

    np.testing.assert_array_equal(spilled.scores(step_id, chunk=64), step_id(kept.rows))


def test_intent_adds_the_direction_of_a_predicted_change(data, trained):
    """keep / left / right: the mode of `predict`, and for a change the side it goes, which
    the lateral features tell apart on the train split's own changes."""
    _, w = data
    model = trained[0]
    assert model.direction is not None
    intent = model.predict_intent(w)
    mode = model.predict(w)
    assert ((intent == "lane_keep") == (mode == "lane_keep")).all()
    assert set(intent) <= {"lane_keep", "lane_change_left", "lane_change_right"}
    changes = (w["mode"] == "lane_change").to_numpy() & (mode == "lane_change")
    truth = np.where(w["direction"].to_numpy()[changes] == "left", "lane_change_left",
                     "lane_change_right")
    assert (intent[changes] == truth).mean() >= 0.9
    test = w.filter(pl.col("split") == "test")
    pooled = trained[1].filter(pl.col("predictor") == "pooled").row(0, named=True)
    assert pooled["direction_accuracy"] == pytest.approx(float(
        (model.direction.predict(model._matrix(test.filter(pl.col("mode") == "lane_change")))
         == test.filter(pl.col("mode") == "lane_change")["direction"].to_numpy()).mean()))
    blind = copy.copy(model)  # a model without one refuses, it never guesses a side
    blind.direction = None
    with pytest.raises(UsageError, match="no lane-change direction"):
        blind.predict_intent(w)


def test_predict_uses_the_tuned_boundary(data, trained):
    _, w = data
    model = trained[0]
    score = model.decision(w)
    for th in (np.quantile(score, 0.3), np.quantile(score, 0.8)):
        model_th = IntentModel(classifier=model.classifier, params=model.params,
                               features=model.features, pooled=model.pooled,
                               decision_threshold=float(th))
        assert ((model_th.predict(w) == "lane_change") == (score > th)).all()


def scored_rows(test):
    """A property test over out-of-fold scores with their labels (1: lane_change), and the
    lane_keep rows' weight."""
    return settings(max_examples=30, deadline=None)(given(
        st.lists(st.tuples(st.floats(-5, 5), st.booleans()), min_size=2, max_size=40),
        st.floats(0.5, 20.0))(test))


def _scored(rows) -> tuple[np.ndarray, np.ndarray]:
    return np.array([r[0] for r in rows]), np.array([int(r[1]) for r in rows])


@scored_rows
def test_boundary_has_the_best_weighted_accuracy(rows, weight):
    score, y = _scored(rows)
    th, info = _tune_boundary(score, y, weight)
    w = np.where(y == 1, 1.0, weight)

    def acc(t):
        return float((w * ((score > t) == (y == 1))).sum() / w.sum())

    # brute force over every cut between sorted scores (and below all)
    cuts = np.concatenate([[score.min() - 1], np.sort(score)])
    assert acc(th) == pytest.approx(max(acc(t) for t in cuts), abs=1e-9)
    assert info["accuracy"] == pytest.approx(acc(th), abs=1e-4)


@scored_rows
def test_equal_error_boundary_has_the_smallest_worse_class_error(rows, weight):
    score, y = _scored(rows)
    th, info = _tune_boundary(score, y, weight, rule="equal_error")

    def worse(t):   # the larger of the two classes' error rates (weights cancel per class)
        called = score > t
        misses = [1.0 - called[y == 1].mean() if (y == 1).any() else 0.0,
                  called[y == 0].mean() if (y == 0).any() else 0.0]
        return max(misses)

    cuts = np.concatenate([[score.min() - 1], np.sort(score)])
    assert worse(th) == pytest.approx(min(worse(t) for t in cuts), abs=1e-9)
    if len(set(y)) == 2:
        assert max(1 - info["recall_lane_change"],
                   1 - info["recall_lane_keep"]) == pytest.approx(worse(th), abs=1e-4)


def test_gradient_boosting_round_trip(tmp_path, data):
    _, w = data
    model, _, summary = train_intent(w, classifier="gbm", cv_folds=3, seed=0)
    assert summary["classifier"] == "gbm"
    model.save(tmp_path / "g")
    np.testing.assert_array_equal(load_model(tmp_path / "g").decision(w), model.decision(w))


def test_other_format_versions_are_refused(tmp_path, trained):
    trained[0].save(tmp_path / "m")
    meta = tmp_path / "m" / "model.json"
    doc = json.loads(meta.read_text())
    doc["format_version"] = FORMAT_VERSION + 1
    meta.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="format version"):
        load_model(tmp_path / "m")


def test_untrusted_types_are_refused(tmp_path, trained):
    import skops.io as sio
    from sklearn.preprocessing import FunctionTransformer

    trained[0].save(tmp_path / "m")
    (tmp_path / "m" / "pooled.skops").write_bytes(sio.dumps(FunctionTransformer(func=print)))
    with pytest.raises(InputError, match="does not match the folder's manifest"):
        load_model(tmp_path / "m")
    (tmp_path / "m" / ".ers-manifest.json").unlink()  # a folder assembled by hand
    with pytest.raises(InputError, match="refusing"):
        load_model(tmp_path / "m")
    with pytest.raises(InputError, match="model.json"):
        load_model(tmp_path / "nowhere")


def test_missing_feature_column_is_named(data, trained):
    _, w = data
    with pytest.raises(InputError, match="f_lead_ttc"):
        trained[0].predict(w.drop("f_lead_ttc"))


def test_one_mode_only_is_refused(data):
    _, w = data
    with pytest.raises(InputError, match="both modes"):
        train_intent(w.filter(pl.col("mode") == "lane_keep"), classifier="logreg")
    with pytest.raises(UsageError):
        train_intent(w, classifier="forest")


def test_per_driver_models_fall_back_to_pooled(tmp_path):
    df = fleet(drivers=2, scenes_each=24)
    w = segment(df, **{**ARGS, "split_by": "log"}, seed=0)
    model, metrics, summary = train_intent(w, classifier="logreg", cv_folds=3,
                                           per_driver=True)
    assert metrics["predictor"].to_list() == ["pooled", "per_driver"]
    assert summary["per_driver_models"]
    model.save(tmp_path / "m")
    again = load_model(tmp_path / "m")
    assert sorted(again.drivers) == summary["per_driver_models"]
    unknown = w.with_columns(driver_id=pl.lit("stranger"))
    assert (again.predict(unknown) == again.predict(unknown, per_driver=False)).all()


# ---------------------------------------------------------------------------------------------
# the per-step rules, with constant classifiers


def _constant_model(value: int) -> IntentModel:
    from sklearn.dummy import DummyClassifier

    est = DummyClassifier(strategy="constant", constant=value).fit(np.zeros((2, 1)), [0, 1])
    return IntentModel(classifier="dummy", params={}, features=["f_speed"], pooled=est)


def _steps() -> _Steps:
    df = frames(Scene(duration=40, changes=[Change(10, 1)]))
    tl = timeline(df, **OPTS)
    split_of = pl.DataFrame({"log_id": ["log-a"], "agent_id": ["ego"], "split": ["test"]})
    return _Steps(tl, split_of, "test", early_tolerance=2.0), tl


def test_lead_time_and_false_alarms_of_an_always_on_classifier():
    steps, tl = _steps()
    ep = tl.episodes.row(0, named=True)
    res = steps.evaluate(_constant_model(1).alarms(steps.rows))
    assert res["lane_changes"] == 1 and res["detected"] == 1
    # credited from 2 s before the blinker onset, never earlier
    assert res["lead_time_median"] == pytest.approx(ep["t_cross"] - (ep["t_onset"] - 2.0))
    assert res["false_alarms"] == 1      # the one run starts at t = 0, 10 s before the onset
    assert res["lane_keep_alarm_fraction"] == 1.0


def test_a_silent_classifier_misses_and_never_alarms():
    steps, _ = _steps()
    res = steps.evaluate(_constant_model(0).alarms(steps.rows))
    assert res["detected"] == 0 and res["lead_time_median"] is None
    assert res["false_alarms"] == 0 and res["false_alarms_per_minute"] == 0.0


def test_detector_hold_and_release():
    score = np.array([0, 1, 1, 0, 1, 1, 1, 0, 0, 0, 0, 1], dtype=float)
    seg = np.array([0] * 10 + [1, 1])
    assert detector_alarms(score, seg, 0.5, 1, 0).tolist() == (score > 0.5).tolist()
    held = detector_alarms(score, seg, 0.5, 3, 0).astype(int).tolist()
    assert held == [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0]
    kept = detector_alarms(score, seg, 0.5, 2, 2).astype(int).tolist()
    assert kept == [0, 0, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0]   # never across a segment boundary


def test_the_alarm_falls_at_a_crossing_and_stays_down():
    # on from step 2; the lane changes at step 5; the score stays high throughout
    score = np.array([0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1], dtype=float)
    seg = np.zeros(12, dtype=int)
    lane = np.array([0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1])
    plain = detector_alarms(score, seg, 0.5, 1, 3)
    assert plain[2:].all()
    quiet = detector_alarms(score, seg, 0.5, 1, 3, lane=lane, refractory=4).astype(int)
    # down from the crossing (step 5) for 4 steps, then the hold starts afresh
    assert quiet.tolist() == [0, 0, 1, 1, 1, 0, 0, 0, 0, 1, 1, 1]
    held = detector_alarms(score, seg, 0.5, 2, 0, lane=lane, refractory=4).astype(int)
    assert held.tolist() == [0, 0, 0, 1, 1, 0, 0, 0, 0, 0, 1, 1]
    # a release running when the lane changes ends there: it never outlasts the refractory
    short = np.array([0, 0, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0], dtype=float)
    cut = detector_alarms(short, seg, 0.5, 1, 10, lane=lane, refractory=2).astype(int)
    assert cut.tolist() == [0, 0, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0]
    # a lane index that differs between segments is no crossing
    seg2 = np.array([0] * 5 + [1] * 7)
    assert detector_alarms(score, seg2, 0.5, 1, 0, lane=lane, refractory=4)[5:].all()


# ---------------------------------------------------------------------------------------------
# CLI


def test_cli_train_end_to_end(ers, tmp_path, data):
    df, _ = data
    df.write_parquet(tmp_path / "frames.parquet")
    ers("segment", tmp_path / "frames.parquet", "-o", tmp_path / "w", "-q")
    proc = ers("train", tmp_path / "w", "-o", tmp_path / "m", "--frames",
               tmp_path / "frames.parquet", "--classifier", "logreg", "--cv-folds", "3",
               "--json")
    summary = json.loads(proc.stdout)
    assert summary["classifier"] == "logreg"
    metrics = pl.read_parquet(tmp_path / "m" / "metrics.parquet")
    assert metrics.height == 1 and metrics["lead_time_median"].is_not_null().all()
    model = load_model(tmp_path / "m")
    w = contracts.read_table(tmp_path / "w", contracts.WINDOWS)
    assert len(model.predict(w)) == w.height
    proc = ers("train", tmp_path / "w", "-o", "-", expect=2)
    assert b"folder" in proc.stderr


def test_the_detector_learns_the_motion_of_a_change():
    steps, tl = _steps()
    ep = tl.episodes.row(0, named=True)
    rows, y = _step_sample(steps, cap=10_000, seed=0, motion_lead=1.5)
    t = steps.t[rows]
    state = steps.state[rows]
    # positives: the change's steps from 1.5 s before its crossing to its end
    assert y.sum() > 0
    assert (t[y == 1] >= ep["t_cross"] - 1.5 - 1e-9).all()
    assert (state[y == 1] == "lane_change").all()
    # negatives: lane keeping only; the change's earlier steps (scene alone) are left out
    assert set(state[y == 0]) == {"lane_keep"}
    early = (steps.state == "lane_change") & (steps.t < ep["t_cross"] - 1.5 - 1e-9)
    assert early.any() and not np.isin(np.flatnonzero(early), rows).any()
    capped, yc = _step_sample(steps, cap=5, seed=0, motion_lead=1.5)
    assert yc.sum() == 5 and (yc == 0).sum() == 5


def _scene_windows(tl) -> tuple[_Steps, pl.DataFrame]:
    df = frames(Scene(duration=40, changes=[Change(10, 1)]))
    w = segment(df, **ARGS, seed=0).with_columns(split=pl.lit("test"))
    split_of = pl.DataFrame({"log_id": ["log-a"], "agent_id": ["ego"], "split": ["test"]})
    return _Steps(tl, split_of, "test", early_tolerance=2.0), contracts.modelled(w)


def test_detection_accuracy_counts_windows_by_the_detector_verdict():
    _, tl = _steps()
    steps, w = _scene_windows(tl)
    horizon = int(w["x"].list.len().max()) - 1
    modes = w["mode"].value_counts().sort("mode")
    assert modes["mode"].to_list() == ["lane_change", "lane_keep"]
    on = steps.window_detection(np.ones(steps.n, bool), w, horizon)
    off = steps.window_detection(np.zeros(steps.n, bool), w, horizon)
    # always on: every change in time, no lane keeping window clean; silent: the reverse
    assert on["detection_recall_lane_change"] == 1.0 and on["detection_recall_lane_keep"] == 0.0
    assert off["detection_recall_lane_change"] == 0.0 and off["detection_recall_lane_keep"] == 1.0
    assert on["detection_balanced_accuracy"] == off["detection_balanced_accuracy"] == 0.5
    share_keep = float((w["mode"] == "lane_keep").mean())
    assert off["detection_accuracy"] == pytest.approx(share_keep)
    # an alarm of 0.5 s up to the crossing: every window right; one step after it: late
    ep = tl.episodes.row(0, named=True)
    cross = int(np.flatnonzero(steps.k == ep["k_cross"])[0])
    brief = np.zeros(steps.n, bool)
    brief[cross - 5: cross + 1] = True
    res = steps.window_detection(brief, w, horizon)
    assert res["detection_accuracy"] == 1.0
    late = np.zeros(steps.n, bool)
    late[cross + 1: cross + 6] = True
    assert steps.window_detection(late, w, horizon)["detection_recall_lane_change"] == 0.0


def test_motion_toward_a_lane_starts_with_the_lateral_move():
    # two lanes, the ego in the right one; blinker at 10 s, the move from 11.5 s for 4 s
    _, tl = _steps()
    rows = tl.rows.filter(pl.col("agent_id") == "ego").sort("t")
    t = rows["t"].to_numpy()
    toward = rows["f_lateral_velocity_toward_lane"].to_numpy()
    shift = rows["f_lateral_shift_toward_lane"].to_numpy()
    assert np.abs(toward[t < 11.4]).max() < 0.05 and np.abs(shift[t < 11.4]).max() < 0.05
    # moving left toward the only lane beside: positive, and large before the crossing
    ep = tl.episodes.row(0, named=True)
    moving = (t > 12.0) & (t < ep["t_cross"])
    assert (toward[moving] > 0.1).all() and (shift[moving] > 0.05).all()
    # in the left lane afterwards the lane beside is on the right: the same motion reads
    # negative there (away from it), and a drift toward the road edge never reads positive
    after = (t > ep["t_cross"] + 0.5) & (t < ep["t_cross"] + 1.5)
    assert (toward[after] < 0).all()
    first = t[np.argmax(toward > 0.2)]
    assert 11.5 < first < ep["t_cross"]


def test_detector_settings_rank_lead_then_budget_then_alarm_time():
    short = {"lead_time_median": 1.3, "false_alarms_per_minute": 0.04,
             "lane_keep_alarm_fraction": 0.05}
    rare_but_long = {"lead_time_median": 1.3, "false_alarms_per_minute": 0.01,
                     "lane_keep_alarm_fraction": 0.20}
    late = {"lead_time_median": 1.0, "false_alarms_per_minute": 0.0,
            "lane_keep_alarm_fraction": 0.0}
    missed = {"lead_time_median": None, "false_alarms_per_minute": 0.0}
    key = _detector_key
    # within the budget the shorter alarms win; with no budget, the fewer false alarms
    assert key(short, 1.2, 0.05) > key(rare_but_long, 1.2, 0.05)
    assert key(rare_but_long, 1.2, 0.0) > key(short, 1.2, 0.0)
    assert key(rare_but_long, 1.2, 0.02) > key(short, 1.2, 0.02)   # only one within it
    # the lead comes first, and a longer lead is better when none reaches it
    assert min(key(short, 1.2, 0.05), key(rare_but_long, 1.2, 0.05)) > key(late, 1.2, 0.05)
    assert key(late, 1.2, 0.05) > key(missed, 1.2, 0.05)


def test_every_train_setting_reaches_train_intent():
    # `ers run` passes the whole [train] section as keywords
    import inspect

    from pipelines.config import defaults

    params = set(inspect.signature(train_intent).parameters)
    assert set(defaults()["train"]) <= params


def test_cli_train_reads_detector_settings_from_config(ers, tmp_path, data):
    df, _ = data
    df.write_parquet(tmp_path / "frames.parquet")
    ers("segment", tmp_path / "frames.parquet", "-o", tmp_path / "w", "-q")
    (tmp_path / "c.toml").write_text('[train]\ndetector = "window"\ndetector_refractory = 1.0\n')
    proc = ers("train", tmp_path / "w", "-o", tmp_path / "m", "--frames",
               tmp_path / "frames.parquet", "--classifier", "logreg", "--cv-folds", "3",
               "--config", tmp_path / "c.toml", "--json")
    assert json.loads(proc.stdout)["detector_tuning"]["source"] == "window"
    doc = json.loads((tmp_path / "m" / "model.json").read_text())
    assert doc["detector"]["refractory_steps"] == 10 and "estimator" not in doc["detector"]


# ---------------------------------------------------------------------------------------------
# conformal mode sets


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(-6, 6), st.booleans()), min_size=2, max_size=60),
       st.sampled_from(["0.02", "0.05", "0.1", "0.25", "0.45"]))
def test_mode_set_bounds_are_the_conformal_p_value_rule(rows, miss):
    """A mode is in the set of a score exactly when its conformal p-value over the mode's
    calibration scores exceeds the miss rate: (1 + #{s_i <= s}) / (n + 1) for lane_change,
    (1 + #{s_i >= s}) / (n + 1) for lane_keep (integer scores: ties on purpose)."""
    from fractions import Fraction

    score = np.array([r[0] for r in rows], dtype=float) / 2
    y = np.array([int(r[1]) for r in rows])
    eps = Fraction(miss)
    got = conformal_mode_set(score, y, float(eps))
    grid = np.arange(-8.0, 8.01, 0.25)
    for cls, bound, count in (
            (1, got["lane_change_min"], lambda s, c: (c <= s).sum()),
            (0, got["lane_keep_max"], lambda s, c: (c >= s).sum())):
        cal = score[y == cls]
        brute = [Fraction(1 + int(count(s, cal)), len(cal) + 1) > eps for s in grid]
        inside = np.ones(grid.size, bool) if bound is None else (
            grid >= bound if cls == 1 else grid <= bound)
        assert inside.tolist() == brute, (cls, bound)
        # on its own calibration scores a bound misses at most a share eps
        if bound is not None:
            missed = (cal < bound) if cls == 1 else (cal > bound)
            assert missed.sum() <= eps * len(cal)
    assert got["miss"] == float(eps)


def test_mode_set_always_holds_the_boundary_mode_and_the_confident_ones():
    score = np.array([-3.0, -1.0, 0.0, 0.5, 1.0, 3.0])
    sets = mode_set_members(score, 0.2, {"lane_keep_max": 0.6, "lane_change_min": -1.0})
    # keep: score <= 0.6, or the boundary says keep (score <= 0.2); change: score >= -1, or > 0.2
    assert sets[:, 0].tolist() == [True, True, True, True, False, False]
    assert sets[:, 1].tolist() == [False, True, True, True, True, True]
    # both bounds out (confident in neither): the boundary's one mode
    narrow = mode_set_members(score, 0.2, {"lane_keep_max": -5.0, "lane_change_min": 5.0})
    assert (narrow[:, 1] == (score > 0.2)).all() and (narrow.sum(axis=1) == 1).all()
    every = mode_set_members(score, 0.2, {"lane_keep_max": None, "lane_change_min": None})
    assert every.all()
    with pytest.raises(UsageError, match="mode_set_miss"):
        conformal_mode_set(score, np.array([0, 1] * 3), 0.5)


def test_training_stores_mode_sets_of_the_configured_miss(data, trained):
    """The directed set puts the change on `predict_intent`'s side; a bad `mode_set` field is
    refused naming it; a model without the field (before mode sets) loads without them."""
    _, w = data
    model = trained[0]
    from pipelines.config import defaults

    assert model.mode_set["miss"] == pytest.approx(defaults()["train"]["mode_set_miss"])
    modes, member = model.predict_mode_set(w)
    assert modes == ("lane_keep", "lane_change")
    assert (member[np.arange(w.height), (model.predict(w) == "lane_change").astype(int)]).all()
    modes, directed = model.predict_mode_set(w, directed=True)
    assert modes == ("lane_keep", "lane_change_left", "lane_change_right")
    np.testing.assert_array_equal(directed[:, 0], member[:, 0])
    np.testing.assert_array_equal(directed[:, 1:].sum(axis=1), member[:, 1])
    intent = model.predict_intent(w)
    change = intent != "lane_keep"
    col = np.where(intent[change] == "lane_change_left", 1, 2)
    assert directed[np.flatnonzero(change), col].all()
    tighter, _, _ = train_intent(w, classifier="logreg", cv_folds=3, seed=0, mode_set_miss=0.2)
    assert tighter.mode_set["miss"] == pytest.approx(0.2)
    # the same out-of-fold scores at a larger miss: every set within the default's
    assert (tighter.predict_mode_set(w)[1] <= member).all()
    assert tighter.mode_set["n_lane_change"] == model.mode_set["n_lane_change"] > 0


def test_mode_set_field_is_checked_and_optional(tmp_path, trained):
    model = copy.copy(trained[0])
    model.mode_set = None
    model.save(tmp_path / "old")
    assert "mode_set" not in json.loads((tmp_path / "old" / "model.json").read_text())
    old = load_model(tmp_path / "old")
    assert old.mode_set is None
    with pytest.raises(UsageError, match="no mode sets"):
        old.predict_mode_set(pl.DataFrame())
    bad = copy.copy(trained[0])
    bad.mode_set = {"miss": 0.7, "lane_keep_max": 1.0, "lane_change_min": None}
    bad.save(tmp_path / "bad")
    with pytest.raises(InputError) as exc:
        load_model(tmp_path / "bad")
    assert exc.value.column == "mode_set"
