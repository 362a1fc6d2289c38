"""What a tube holds (speed offset, directions split or mirrored), through fit and evaluate:
each choice against the plain tube of hand-transformed windows."""

from __future__ import annotations

import logging

import numpy as np
import polars as pl
import pytest
from test_evaluate import DT, driving, windows_frame

from pipelines.conditioning import Conditioning, intents, of_sets
from pipelines.errors import InputError, UsageError
from pipelines.ers import fit_sets
from pipelines.evaluate import containment, evaluate, reachable_size

STEPS = 10
FIT = dict(alphas=[1.0, 0.6], time_limit=20.0, seed=0)


def traffic(seed: int = 0) -> pl.DataFrame:
    """Lane keeping at 8-40 m/s and changes of 3.5 m to both sides."""
    rng = np.random.default_rng(seed)
    keep = driving(40, STEPS, seed)
    v_keep = (keep[:, 1, 0] - keep[:, 0, 0]) / DT
    speed = rng.uniform(8, 40, 40)
    keep[:, :, 0] *= (speed / v_keep)[:, None]
    left = driving(24, STEPS, seed + 1, lateral=3.5)
    right = driving(24, STEPS, seed + 2, lateral=3.5)
    right[:, :, 1] *= -1
    X = np.concatenate([keep, left, right])
    v0 = (X[:, 1, 0] - X[:, 0, 0]) / DT
    modes = ["lane_keep"] * 40 + ["lane_change"] * 48
    split = np.where(rng.random(X.shape[0]) < 0.7, "train", "test")
    w = windows_frame(X, modes, split, v0=v0)
    return w.with_columns(pl.Series("direction", [None] * 40 + ["left"] * 24 + ["right"] * 24,
                                    dtype=pl.String))


def test_fitting_shifts_by_the_constant_speed_path_and_mirrors_right_changes():
    w = traffic()
    t = np.arange(STEPS + 1) * DT
    X = np.stack([np.array(w["x"].to_list()), np.array(w["y"].to_list())], axis=2)
    v0 = w["v0"].to_numpy()
    for directions, modes in (("pooled", {"lane_keep", "lane_change"}),
                              ("split", {"lane_keep", "lane_change_left", "lane_change_right"}),
                              ("mirror", {"lane_keep", "lane_change"})):
        f = Conditioning("speed", directions).fitting(w)
        assert set(f["mode"]) == modes
        np.testing.assert_allclose(np.array(f["x"].to_list()), X[:, :, 0] - v0[:, None] * t)
        y = np.array(f["y"].to_list())
        right = (w["direction"] == "right").fill_null(False).to_numpy()
        np.testing.assert_allclose(y[right], -X[right, :, 1] if directions == "mirror"
                                   else X[right, :, 1])
        np.testing.assert_allclose(y[~right], X[~right, :, 1])
    plain = Conditioning().fitting(w)
    assert plain["x"].to_list() == w["x"].to_list()


def test_directed_choices_need_every_change_to_have_a_direction():
    w = traffic().with_columns(pl.when(pl.col("window_id") == "w0050").then(None)
                               .otherwise(pl.col("direction")).alias("direction"))
    with pytest.raises(InputError, match="no direction for 1 lane_change") as e:
        Conditioning("none", "split").fitting(w, "w.parquet")
    assert e.value.row == 50
    assert set(intents(w, directed=False)) == {"lane_keep", "lane_change", "lane_change_left",
                                               "lane_change_right"}
    Conditioning("none", "pooled").fitting(w)  # pooled sets do not need it
    with pytest.raises(UsageError, match="unknown condition"):
        Conditioning("fast")


def test_a_mirrored_tube_is_reflected_for_right_changes():
    w = traffic()
    sets, _ = fit_sets(w, condition="none", directions="mirror", **FIT)
    assert set(sets["mode"]) == {"lane_keep", "lane_change"}
    assert of_sets(sets) == Conditioning("none", "mirror")
    scored = of_sets(sets).scoring_sets(sets).filter(pl.col("alpha") == 1.0)
    left = scored.filter(pl.col("mode") == "lane_change_left").row(0, named=True)
    right = scored.filter(pl.col("mode") == "lane_change_right").row(0, named=True)
    np.testing.assert_allclose(right["lower_y"], -np.array(left["upper_y"]))
    np.testing.assert_allclose(right["upper_y"], -np.array(left["lower_y"]))
    assert right["lower_x"] == left["lower_x"]


@pytest.mark.parametrize("directions", ["pooled", "split", "mirror"])
def test_evaluate_scores_each_window_in_its_own_tube_coordinates(directions):
    """Every per-window figure equals the plain containment of the hand-transformed window
    in the tube of its intent, and precision keeps its definition against R(v0)."""
    w = traffic()
    cond = Conditioning("speed", directions)
    sets, _ = fit_sets(w, condition="speed", directions=directions, **FIT)
    metrics, per_window, _ = evaluate(w, sets, baseline_draws=20)
    assert set(metrics["condition"]) == {"speed"} and set(metrics["directions"]) == {directions}
    test = w.filter(pl.col("split") == "test").sort("window_id")
    X = np.stack([np.array(test["x"].to_list()), np.array(test["y"].to_list())], axis=2)
    v0 = test["v0"].to_numpy()
    T = cond.to_tube(X, v0, DT)
    scored = cond.scoring_sets(sets)
    intent = cond.scored_mode(intents(test, directed=cond.directed))
    r_size = reachable_size(v0, STEPS + 1, DT, 4.0)
    for alpha in (1.0, 0.6):
        got = per_window.filter((pl.col("alpha") == alpha) & (pl.col("mode_source") == "oracle"))
        got = got.sort("window_id")
        assert got["window_id"].to_list() == test["window_id"].to_list()
        for mode in set(intent):
            row = scored.filter((pl.col("mode") == mode) & (pl.col("alpha") == alpha)).row(
                0, named=True)
            lo = np.stack([row["lower_x"], row["lower_y"]], axis=1)
            hi = np.stack([row["upper_x"], row["upper_y"]], axis=1)
            sel = intent == mode
            inside, _, cum = containment(T[sel], lo, hi, 1e-6)
            np.testing.assert_array_equal(got["inside"].to_numpy()[sel], inside)
            np.testing.assert_allclose(got["cumulative_error"].to_numpy()[sel], cum)
            size = DT * float((hi - lo).sum())
            np.testing.assert_allclose(got["precision"].to_numpy()[sel],
                                       1 - size / r_size[sel])
    # at alpha = 1 the random subset is the whole training set: the baseline is the set
    full = metrics.filter(pl.col("alpha") == 1.0)
    np.testing.assert_allclose(full["baseline_accuracy"], full["accuracy"])
    np.testing.assert_allclose(full["baseline_precision"], full["precision"])


def test_speed_conditioning_shrinks_the_tubes_of_mixed_speeds():
    w = traffic()
    plain, _ = fit_sets(w, condition="none", **FIT)
    speed, _ = fit_sets(w, condition="speed", **FIT)
    size = {name: s.filter(pl.col("alpha") == 1.0).sort("mode")["objective"].to_numpy()
            for name, s in (("none", plain), ("speed", speed))}
    change, keep = 0, 1  # sorted modes; lane keeping spans 8-40 m/s, changes 12-18 m/s
    assert size["speed"][keep] < 0.2 * size["none"][keep]
    assert size["speed"][change] < size["none"][change]


def test_split_fits_a_tube_per_direction_and_mode_names_one():
    w = traffic()
    sets, membership = fit_sets(w, directions="split", **FIT)
    assert set(sets["mode"]) == {"lane_keep", "lane_change_left", "lane_change_right"}
    left_ids = set(w.filter((pl.col("direction") == "left") & (pl.col("split") == "train"))
                   ["window_id"])
    assert set(membership.filter(pl.col("mode") == "lane_change_left")["window_id"]) == left_ids
    one, _ = fit_sets(w, directions="split", mode="lane_change_right", **FIT)
    assert set(one["mode"]) == {"lane_change_right"}
    with pytest.raises(UsageError, match="fits lane_keep, lane_change$"):
        fit_sets(w, directions="mirror", mode="lane_change_left", **FIT)


def test_cli_fits_mirrored_speed_sets_and_scores_them_with_the_side_classifier(ers, tmp_path):
    from pipelines import contracts, intent

    w = traffic()
    side = np.where(w["direction"].to_numpy() == "left", 1.0,
                    np.where(w["direction"].to_numpy() == "right", -1.0, 0.0))
    noise = np.random.default_rng(3).normal(0, 0.2, (2, w.height))
    w = w.with_columns(f_gap=pl.Series((w["mode"] == "lane_change").to_numpy() + noise[0]),
                       f_side=pl.Series(side + noise[1]))
    contracts.write_table(w, tmp_path / "windows", contracts.WINDOWS)
    model, metrics, summary = intent.train_intent(w, classifier="logreg", cv_folds=2, seed=0)
    model.save(tmp_path / "model", metrics=metrics, summary=summary)
    ers("fit", tmp_path / "windows", "-o", tmp_path / "sets", "--condition", "speed",
        "--directions", "mirror", "--alpha", "1,0.6", "-q")
    sets = contracts.read_table(tmp_path / "sets", contracts.SETS)
    assert set(sets["condition"]) == {"speed"} and set(sets["mode"]) == {"lane_keep",
                                                                        "lane_change"}
    ers("evaluate", tmp_path / "windows", "--sets", tmp_path / "sets", "--model",
        tmp_path / "model", "-o", tmp_path / "metrics", "--baseline-draws", "5", "-q")
    m = contracts.read_table(tmp_path / "metrics", contracts.METRICS)
    assert set(m["mode"]) == {"lane_keep", "lane_change"}
    assert set(m["directions"]) == {"mirror"} and set(m["mode_source"]) == {
        "oracle", "predicted", "predicted_set"}
    per = pl.read_parquet(tmp_path / "metrics" / "windows.parquet")
    used = per.filter((pl.col("mode") == "lane_change") & (pl.col("mode_source") == "oracle"))
    assert set(used["used_mode"]) == {"lane_change_left", "lane_change_right"}
    # mode sets: a change on its predicted side, hulls in the same (shifted, mirrored) tube
    # coordinates, so a set never holds fewer windows than its boundary mode alone
    key = ["mode", "alpha", "window_id"]
    one, hull = (per.filter(pl.col("mode_source") == s).sort(key)
                 for s in ("predicted", "predicted_set"))
    assert set(hull["used_mode"]) <= {"lane_keep", "lane_change_left", "lane_change_right",
                                      "lane_keep+lane_change_left",
                                      "lane_keep+lane_change_right"}
    assert (hull["inside"].to_numpy() >= one["inside"].to_numpy()).all()


def _fit_heard(w: pl.DataFrame, level: int = logging.INFO, **kw) -> tuple[pl.DataFrame, list]:
    """fit_sets, and what it logged at `level` and above (the CLI's own handlers may keep
    `ers` from the root logger; an in-process `-q` run may have raised its level)."""
    heard: list[str] = []
    said = logging.Handler()
    said.emit = lambda record: heard.append(record.getMessage())
    ers_log = logging.getLogger("ers")
    old = ers_log.level
    ers_log.addHandler(said)
    ers_log.setLevel(level)
    try:
        return fit_sets(w, **{**FIT, **kw})[0], heard
    finally:
        ers_log.removeHandler(said)
        ers_log.setLevel(old)


def test_auto_mirrors_where_every_change_has_a_side_and_pools_otherwise():
    w = traffic()
    sets, _ = fit_sets(w, directions="auto", **FIT)
    assert set(sets["directions"]) == {"mirror"}
    heard = []
    for old in (w.drop("direction"),
                w.with_columns(pl.lit(None, dtype=pl.String).alias("direction"))):
        sets, said = _fit_heard(old, logging.WARNING, directions="auto")
        assert set(sets["directions"]) == {"pooled"}
        heard += said
    assert sum("lane changes pooled into one tube" in m for m in heard) == 2
    with pytest.raises(InputError, match="no direction column"):
        fit_sets(w.drop("direction"), directions="mirror", **FIT)


# -- the scene condition ------------------------------------------------------------------------

SCENE = ("f_accel", "f_lead_present", "f_lead_gap", "f_lead_rel_speed")


def closing(seed: int = 0, n: int = 120) -> pl.DataFrame:
    """Lane keeping behind leads: each driver brakes in proportion to the speed it closes on
    its lead at (known at the window start), so x - v0 t is mostly the scene's, plus a little
    of the driver's own."""
    rng = np.random.default_rng(seed)
    t = np.arange(STEPS + 1) * DT
    v0 = rng.uniform(12, 30, n)
    rel = np.where(rng.random(n) < 0.6, rng.uniform(-8, 0, n), 0.0)
    present = (rel < 0).astype(float)
    gap = np.where(present > 0, rng.uniform(10, 50, n), 50.0)
    x = v0[:, None] * t + 0.4 * rel[:, None] * t ** 2 + rng.normal(0, 0.05, (n, 1)) * t ** 2
    y = rng.normal(0, 0.3, (n, 1)) * (t / t[-1])
    w = windows_frame(np.stack([x, y], axis=2), ["lane_keep"] * n,
                      np.where(np.arange(n) % 4 == 0, "test", "train"), v0=v0)
    return w.with_columns(
        f_speed=pl.Series(v0), f_accel=pl.Series(rng.normal(0, 0.2, n)),
        f_lead_present=pl.Series(present), f_lead_gap=pl.Series(gap),
        f_lead_rel_speed=pl.Series(rel),
        f_lead_ttc=pl.Series(np.minimum(gap / np.maximum(-rel, 1e-3), 10.0)),
        driver_id=pl.Series([f"d{i % 6}" for i in range(n)]))


def test_the_scene_nominal_recovers_how_drivers_brake_for_a_closing_lead():
    from pipelines.conditioning import fit_nominal
    w = closing()
    nominal = fit_nominal(w.filter(pl.col("split") == "train"))
    assert nominal.features == SCENE and nominal.coef.shape == (STEPS + 1, 1 + len(SCENE))
    t = np.arange(STEPS + 1) * DT
    # the planted slope on the closing speed, 0.4 t^2, within the drivers' own spread
    np.testing.assert_allclose(nominal.coef[:, 1 + SCENE.index("f_lead_rel_speed")],
                               0.4 * t ** 2, atol=0.05 * t[-1] ** 2)
    np.testing.assert_allclose(nominal.coef[0], 0.0, atol=1e-9)  # t = 0: nothing to predict
    speed, _ = fit_sets(w, condition="speed", **FIT)
    scene, _ = fit_sets(w, condition="scene", **FIT)
    along = {n: (np.array(s.filter(pl.col("alpha") == 1.0)["upper_x"][0])
                 - np.array(s.filter(pl.col("alpha") == 1.0)["lower_x"][0])).sum()
             for n, s in (("speed", speed), ("scene", scene))}
    assert along["scene"] < 0.3 * along["speed"]


@pytest.mark.parametrize("directions", ["pooled", "mirror"])
def test_scene_sets_place_each_window_by_its_own_scene(tmp_path, directions):
    """Held-out figures equal plain containment of each window less v0 t and the nominal
    written in the sets, and the nominal survives a Parquet round trip."""
    w = closing()
    if directions == "mirror":  # changes to both sides join the closing lane keepers
        t = traffic().with_columns(
            [pl.lit(v).alias(c) for c, v in zip(SCENE, (15.0, 0.0, 0.0, 50.0, 0.0, 10.0))])
        w = pl.concat([w.with_columns(pl.lit(None, dtype=pl.String).alias("direction")),
                       t.filter(pl.col("mode") == "lane_change")
                       .with_columns(pl.format("c{}", "window_id").alias("window_id"))],
                      how="diagonal_relaxed")
    sets, _ = fit_sets(w, condition="scene", directions=directions, **FIT)
    sets.write_parquet(tmp_path / "sets.parquet")
    cond = of_sets(pl.read_parquet(tmp_path / "sets.parquet"))
    assert cond.condition == "scene" and cond.nominal is not None
    coef = np.array(sets["scene_coef"][0]).reshape(STEPS + 1, -1)
    np.testing.assert_allclose(cond.nominal.coef, coef)
    metrics, per_window, _ = evaluate(w, sets, baseline_draws=10)
    assert set(metrics["condition"]) == {"scene"}
    test = w.filter(pl.col("split") == "test").sort("window_id")
    t = np.arange(STEPS + 1) * DT
    F = test.select(SCENE).to_numpy()
    x = np.array(test["x"].to_list()) - test["v0"].to_numpy()[:, None] * t \
        - (coef[:, 0][None, :] + F @ coef[:, 1:].T)
    y = np.array(test["y"].to_list())
    _inside_as_placed_by_hand(per_window, cond, sets, test, x, y, 1.0)


def _inside_as_placed_by_hand(per_window, cond, sets, test, x, y, alpha):
    """Evaluate's oracle verdict per test window (`test` sorted by window_id) equals plain
    containment of its hand-placed points `x`, `y` in the tube of its intent; returns the
    last mode's tube row and windows, for more checks."""
    intent = cond.scored_mode(intents(test, directed=cond.directed))
    scored = cond.scoring_sets(sets)
    got = per_window.filter((pl.col("alpha") == alpha) & (pl.col("mode_source") == "oracle")) \
        .sort("window_id")
    for mode in set(intent):
        row = scored.filter((pl.col("mode") == mode) & (pl.col("alpha") == alpha)).row(
            0, named=True)
        lo = np.stack([row["lower_x"], row["lower_y"]], axis=1)
        hi = np.stack([row["upper_x"], row["upper_y"]], axis=1)
        sel = intent == mode
        inside, _, _ = containment(np.stack([x, y], axis=2)[sel], lo, hi, 1e-6)
        np.testing.assert_array_equal(got["inside"].to_numpy()[sel], inside)
    return row, sel


def test_the_scene_nominal_never_sees_the_calibration_drivers():
    w = closing()
    sets, members = fit_sets(w, condition="scene", calibrate="conformal", **FIT)
    fitting = set(members["window_id"])
    held = w.filter((pl.col("split") == "train") & ~pl.col("window_id").is_in(list(fitting)))
    assert held.height > 0
    bent = w.with_columns(pl.when(pl.col("window_id").is_in(held["window_id"].to_list()))
                          .then(pl.col("x").list.eval(pl.element() * 1.5))
                          .otherwise(pl.col("x")).alias("x"))
    again, _ = fit_sets(bent, condition="scene", calibrate="conformal", **FIT)
    assert again["scene_coef"][0].to_list() == sets["scene_coef"][0].to_list()


def test_scene_needs_the_features_and_a_whole_nominal(tmp_path):
    w = closing()
    with pytest.raises(InputError, match="needs the feature column.*f_lead_gap") as e:
        fit_sets(w.drop("f_lead_gap"), condition="scene", source="w.parquet", **FIT)
    assert e.value.column == "f_lead_gap"
    sets, _ = fit_sets(w, condition="scene", **FIT)
    cut = sets.with_columns(pl.col("scene_coef").list.head(7))  # not (steps, 1 + features)
    with pytest.raises(InputError, match="coefficients"):
        of_sets(cut, "sets.parquet")
    mixed = sets.with_columns(pl.when(pl.col("alpha") == 1.0)
                              .then(pl.col("scene_coef").list.eval(pl.element() + 1))
                              .otherwise(pl.col("scene_coef")).alias("scene_coef"))
    with pytest.raises(InputError, match="different scene nominals"):
        of_sets(mixed, "sets.parquet")
    with pytest.raises(InputError, match="no scene nominal"):
        evaluate(w, sets.drop("scene_coef", "scene_features"))


def test_auto_is_scene_where_its_nominal_earns_its_place_and_speed_otherwise():
    """`auto` checks the nominal on training drivers it was not fitted on: scene where the
    lead explains the braking, speed where the features say nothing of it (shuffled across
    windows) or are missing, each choice said once."""
    from pipelines.conditioning import SCENE_MIN_GAIN, scene_spread_ratio
    w = closing()
    train = w.filter(pl.col("split") == "train")
    assert scene_spread_ratio(train, train["driver_id"].to_numpy()) < 0.5
    assert scene_spread_ratio(train, np.full(train.height, "one")) is None
    sets, heard = _fit_heard(w, condition="auto")
    assert set(sets["condition"]) == {"scene"}
    assert [m for m in heard if "condition auto: scene (its nominal narrows" in m]
    rng = np.random.default_rng(3)
    noise = w.with_columns(pl.col(f).shuffle(seed=int(rng.integers(1 << 30)))
                           for f in SCENE)
    ratio = scene_spread_ratio(noise.filter(pl.col("split") == "train"),
                               train["driver_id"].to_numpy())
    assert ratio > 1.0 - SCENE_MIN_GAIN
    sets, heard = _fit_heard(noise, condition="auto")
    assert set(sets["condition"]) == {"speed"} and "scene_coef" not in sets.columns
    assert len([m for m in heard if "condition auto: speed (the scene nominal" in m]) == 1
    sets, heard = _fit_heard(w.drop("f_lead_gap"), logging.WARNING, condition="auto")
    assert set(sets["condition"]) == {"speed"} and "scene_coef" not in sets.columns
    assert any("without the scene nominal" in m and "f_lead_gap" in m for m in heard)


def lateral(seed: int = 0) -> pl.DataFrame:
    """Closing lane keepers that drift back to their lane centre, and changes to both sides
    that end at the next lane's centre: where lateral motion ends is known from the start's
    offset from the lane centre."""
    rng = np.random.default_rng(seed)
    t = np.arange(STEPS + 1) * DT
    s = t / t[-1]
    keep = closing(seed)
    off_keep = rng.uniform(-0.5, 0.5, keep.height)
    keep = keep.with_columns(
        y=pl.Series([(-o * s + rng.normal(0, 0.02) * s).tolist() for o in off_keep]),
        f_lane_offset=pl.Series(off_keep), direction=pl.lit(None, dtype=pl.String))
    change = traffic(seed).filter(pl.col("mode") == "lane_change")
    side = np.where(change["direction"].to_numpy() == "left", 1.0, -1.0)
    off = rng.uniform(-0.5, 0.5, change.height)
    shape = 3 * s ** 2 - 2 * s ** 3
    change = change.with_columns(
        y=pl.Series([((sd * 3.5 - o) * shape + rng.normal(0, 0.02) * s).tolist()
                     for sd, o in zip(side, off)]),
        f_lane_offset=pl.Series(off),
        window_id=pl.format("c{}", "window_id"),
        **{c: pl.lit(v) for c, v in zip(SCENE, (0.0, 0.0, 50.0, 0.0))})
    return pl.concat([keep, change], how="diagonal_relaxed")


def test_the_lateral_nominal_ends_motion_at_a_lane_centre():
    from pipelines.conditioning import fit_nominal
    w = lateral()
    nominal = fit_nominal(w.filter(pl.col("split") == "train"))
    assert nominal.lateral == ("f_lane_offset",)
    assert nominal.coef_y.shape == (STEPS + 1, 1)
    # minus the offset at the end, whatever the mode or side (their own intercepts differ)
    assert nominal.coef_y[-1, 0] == pytest.approx(-1.0, abs=0.05)
    assert nominal.coef_y[0, 0] == pytest.approx(0.0, abs=1e-9)
    # windows without the feature: no lateral part, as before session 15
    assert not fit_nominal(w.filter(pl.col("split") == "train").drop("f_lane_offset")).lateral
    y_width = {}
    for name, frame in (("with", w), ("without", w.drop("f_lane_offset"))):
        sets, _ = fit_sets(frame, condition="scene", directions="mirror", **FIT)
        row = sets.filter((pl.col("mode") == "lane_change") & (pl.col("alpha") == 1.0))
        y_width[name] = (np.array(row["upper_y"][0]) - np.array(row["lower_y"][0])).sum()
    assert y_width["with"] < 0.3 * y_width["without"]


@pytest.mark.parametrize("directions", ["pooled", "mirror"])
def test_the_lateral_nominal_places_each_window_by_its_own_offset(tmp_path, directions):
    """Held-out figures equal plain containment of each window less both nominals, in the
    tube of its intent; the lateral part survives a Parquet round trip, and sets without it
    (written before session 15) leave y as it is."""
    w = lateral()
    sets, _ = fit_sets(w, condition="scene", directions=directions, **FIT)
    sets.write_parquet(tmp_path / "sets.parquet")
    cond = of_sets(pl.read_parquet(tmp_path / "sets.parquet"))
    coef_y = np.array(sets["scene_coef_y"][0]).reshape(STEPS + 1, -1)
    np.testing.assert_allclose(cond.nominal.coef_y, coef_y)
    # the solver's coordinates: y less the nominal, then mirrored for right changes
    train = w.filter(pl.col("split") == "train")
    fitted = np.array(cond.fitting(train)["y"].to_list())
    own = np.array(train["y"].to_list()) - train["f_lane_offset"].to_numpy()[:, None] \
        * coef_y[:, 0][None, :]
    right = (train["direction"] == "right").fill_null(False).to_numpy()
    np.testing.assert_allclose(fitted, np.where(right[:, None] & (directions == "mirror"),
                                                -own, own))
    metrics, per_window, _ = evaluate(w, sets, baseline_draws=10)
    test = w.filter(pl.col("split") == "test").sort("window_id")
    t = np.arange(STEPS + 1) * DT
    coef = cond.nominal.coef
    x = np.array(test["x"].to_list()) - test["v0"].to_numpy()[:, None] * t \
        - (coef[:, 0][None, :] + test.select(SCENE).to_numpy() @ coef[:, 1:].T)
    y = np.array(test["y"].to_list()) - test["f_lane_offset"].to_numpy()[:, None] \
        * coef_y[:, 0][None, :]
    row, sel = _inside_as_placed_by_hand(per_window, cond, sets, test, x, y, 0.6)
    # a window placed back: its tube's y bounds in its own frame hold it where the tube does
    ly, uy = cond.place_y(np.array(row["lower_y"]), np.array(row["upper_y"]), int(sel.sum()),
                          test.filter(pl.Series(sel)))
    Y = np.array(test["y"].to_list())[sel]
    np.testing.assert_array_equal((Y >= ly - 1e-6) & (Y <= uy + 1e-6),
                                  (y[sel] >= np.array(row["lower_y"]) - 1e-6)
                                  & (y[sel] <= np.array(row["upper_y"]) + 1e-6))
    old = of_sets(sets.drop("scene_coef_y", "scene_lateral_features"))
    assert old.nominal is not None and not old.nominal.lateral
    X = np.stack([np.array(test["x"].to_list()), np.array(test["y"].to_list())], axis=2)
    np.testing.assert_array_equal(old.to_tube(X, test["v0"].to_numpy(), DT, test)[:, :, 1],
                                  X[:, :, 1])


def test_a_lateral_nominal_that_does_not_fit_the_sets_is_refused():
    sets, _ = fit_sets(lateral(), condition="scene", **FIT)
    with pytest.raises(InputError, match="lateral nominal has 7 steps, the nominal 11") as e:
        of_sets(sets.with_columns(pl.col("scene_coef_y").list.head(7)), "sets.parquet")
    assert e.value.column == "scene_coef_y"
    with pytest.raises(InputError, match="without scene_lateral_features"):
        of_sets(sets.drop("scene_lateral_features"), "sets.parquet")
    with pytest.raises(InputError, match="needs the feature column.*f_lane_offset"):
        evaluate(lateral().drop("f_lane_offset"), sets)
