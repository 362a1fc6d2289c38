"""Evaluation metrics against hand-computed cases, the reachable tube against its geometry, the
uniform baseline against a plain re-implementation, and `ers evaluate` end to end."""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines import contracts
from pipelines.errors import InputError
from pipelines.evaluate import (
    beats_baseline,
    containment,
    evaluate,
    reachable_box,
    reachable_size,
)

DT = 0.1


def windows_frame(X: np.ndarray, modes, splits, v0=None, ids=None) -> pl.DataFrame:
    n = X.shape[0]
    return pl.DataFrame({
        "window_id": ids or [f"w{i:04d}" for i in range(n)],
        "log_id": "log", "agent_id": "ego", "driver_id": [f"d{i % 3}" for i in range(n)],
        "t0": np.arange(n, dtype=float), "mode": list(modes), "split": list(splits), "dt": DT,
        "x": X[:, :, 0].tolist(), "y": X[:, :, 1].tolist(),
        "v0": np.full(n, 15.0) if v0 is None else np.asarray(v0, dtype=float),
        "f_gap": np.linspace(0, 1, n),
    })


def sets_frame(tubes: dict[tuple[str, float], tuple[np.ndarray, np.ndarray, int]]
               ) -> pl.DataFrame:
    rows = []
    for (mode, alpha), (lo, hi, n_train) in tubes.items():
        rows.append({
            "mode": mode, "alpha": alpha, "method": "hand", "n_train": n_train,
            "n_kept": max(1, math.ceil(alpha * n_train - 1e-9)), "dt": DT,
            "lower_x": lo[:, 0].tolist(), "upper_x": hi[:, 0].tolist(),
            "lower_y": lo[:, 1].tolist(), "upper_y": hi[:, 1].tolist(),
            "objective": DT * float((hi - lo).sum()), "bound": 0.0, "gap": 0.0,
            "status": "heuristic", "seconds": 0.0})
    return pl.DataFrame(rows)


def driving(n: int, steps: int = 20, seed: int = 0, lateral: float = 0.0) -> np.ndarray:
    """Trajectories from the origin: speed 12-18 m/s, mild acceleration, a lateral drift."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps + 1) * DT
    v = rng.uniform(12, 18, n)[:, None]
    a = rng.normal(0, 0.5, n)[:, None]
    u = t / t[-1]
    y = (lateral + rng.normal(0, 0.4, n))[:, None] * u ** 2 * (3 - 2 * u)
    return np.stack([v * t + 0.5 * a * t ** 2, np.broadcast_to(y, (n, steps + 1))], axis=2)


def nested_tubes(X: np.ndarray, mode: str, alphas) -> dict:
    """Pointwise min/max over nested kept sets (closest to the median first)."""
    score = np.abs(X - np.median(X, axis=0)).sum(axis=(1, 2))
    order = np.argsort(score, kind="stable")
    out = {}
    for a in alphas:
        k = max(1, math.ceil(a * len(X) - 1e-9))
        kept = X[order[:k]]
        out[(mode, a)] = (kept.min(axis=0), kept.max(axis=0), len(X))
    return out


# ---------------------------------------------------------------------------------------------
# hand-computed containment


def unit_tube(steps=4):
    lo = np.zeros((steps, 2))
    hi = np.ones((steps, 2))
    lo[0] = hi[0] = 0.0
    return lo, hi


def test_point_on_the_box_edge_counts_as_inside():
    lo, hi = unit_tube()
    X = np.array([[[0, 0], [1, 1], [0, 1], [1, 0]]], dtype=float)
    ins, first, cum = containment(X, lo, hi, tolerance=1e-6)
    assert ins.tolist() == [True] and first.tolist() == [-1] and cum.tolist() == [0.0]


def test_within_tolerance_is_inside_with_zero_error_and_beyond_is_not():
    lo, hi = unit_tube()
    X = np.array([[[0, 0], [1 + 5e-7, 0.5], [0.5, 0.5], [0.5, 0.5]],
                  [[0, 0], [1 + 5e-6, 0.5], [0.5, 0.5], [0.5, 0.5]]])
    ins, first, cum = containment(X, lo, hi, tolerance=1e-6)
    assert ins.tolist() == [True, False]
    assert cum[0] == 0.0 and cum[1] == pytest.approx(5e-6)
    assert first.tolist() == [-1, 1]


def test_cumulative_error_of_a_one_metre_shift_at_three_steps_is_three():
    lo, hi = unit_tube()
    X = np.array([[[0, 0], [2, 0.5], [0.5, -1], [0.5, 2]]], dtype=float)
    ins, first, cum = containment(X, lo, hi, tolerance=1e-6)
    assert not ins[0] and first[0] == 1
    assert cum[0] == pytest.approx(3.0)


def test_error_outside_a_corner_is_euclidean():
    lo, hi = unit_tube()
    X = np.array([[[0, 0], [0.5, 0.5], [4, 5], [0.5, 0.5]]], dtype=float)  # (3, 4) off the corner
    ins, first, cum = containment(X, lo, hi, tolerance=1e-6)
    assert not ins[0] and first[0] == 2 and cum[0] == pytest.approx(5.0)


def test_evaluate_means_match_the_hand_computed_windows():
    lo, hi = unit_tube()
    lo_t, hi_t = lo * 0, hi * 0  # zero-size training part is irrelevant; test windows matter
    test = np.array([[[0, 0], [1, 1], [0, 1], [1, 0]],          # inside, on edges
                     [[0, 0], [2, 0.5], [0.5, -1], [0.5, 2]],   # 3 m outside in total
                     [[0, 0], [0.5, 0.5], [4, 5], [0.5, 0.5]]])  # 5 m outside
    train = np.stack([lo, hi])
    X = np.concatenate([test, train])
    w = windows_frame(X, ["lane_keep"] * 5, ["test"] * 3 + ["train"] * 2, v0=[10.0] * 5)
    sets = sets_frame({("lane_keep", 1.0): (lo, hi, 2)})
    metrics, per_window, summary = evaluate(w, sets, baseline_draws=3, seed=1)
    row = metrics.row(0, named=True)
    assert row["n_test"] == 3 and row["mode_source"] == "oracle"
    assert row["accuracy"] == pytest.approx(1 / 3)
    assert row["cumulative_error"] == pytest.approx((0 + 3 + 5) / 3)
    r_size = reachable_size(np.array([10.0]), 4, DT, 4.0)[0]
    assert row["precision"] == pytest.approx(1 - DT * 6.0 / r_size)
    assert per_window["first_exit_step"].to_list() == [None, 1, 2]
    assert per_window["inside"].to_list() == [True, False, False]
    # Both training trajectories span the tube: every random subset of size 2 is the tube.
    assert row["baseline_accuracy"] == pytest.approx(1 / 3)
    assert row["baseline_accuracy_std"] == 0.0
    assert summary["n_test"] == {"lane_keep": 3}
    del lo_t, hi_t


# ---------------------------------------------------------------------------------------------
# the reachable tube R(v0)


def test_reachable_box_straight_extent_and_symmetry():
    t = np.arange(51) * DT
    v0 = np.array([5.0, 15.0, 30.0])
    x_min, x_max, y_max = reachable_box(v0, t, 4.0)
    assert np.allclose(x_max, v0[:, None] * t)
    assert (y_max >= 0).all() and (x_min <= x_max + 1e-12).all()
    # Early on the lateral reach is the parabola of constant lateral acceleration.
    assert y_max[1, 1] == pytest.approx(0.5 * 4.0 * t[1] ** 2, rel=1e-3)


def test_reachable_box_at_zero_speed_or_zero_acceleration():
    t = np.arange(5) * DT
    x_min, x_max, y_max = reachable_box(np.array([0.0]), t, 4.0)
    assert np.all(x_min == 0) and np.all(x_max == 0) and np.all(y_max == 0)
    x_min, x_max, y_max = reachable_box(np.array([10.0]), t, 0.0)
    assert np.allclose(x_min, x_max) and np.all(y_max == 0)
    assert reachable_size(np.array([0.0]), 5, DT, 4.0)[0] == 0.0


def _integrate(heading_rate: np.ndarray, v: float, dt: float) -> np.ndarray:
    """Positions of a unicycle at constant speed under a heading-rate profile (fine steps)."""
    phi = np.concatenate([[0.0], np.cumsum(heading_rate) * dt])
    mid = 0.5 * (phi[1:] + phi[:-1])
    x = np.concatenate([[0.0], np.cumsum(np.cos(mid)) * v * dt])
    y = np.concatenate([[0.0], np.cumsum(np.sin(mid)) * v * dt])
    return np.stack([x, y], axis=1)


@settings(max_examples=40, deadline=None)
@given(v=st.floats(1.0, 35.0), a=st.floats(0.5, 9.0), seed=st.integers(0, 10_000))
def test_random_bounded_curvature_paths_stay_in_the_box_and_extremes_are_reached(v, a, seed):
    horizon, fine = 5.0, 2000
    dt = horizon / fine
    rate = a / v  # heading-rate bound at constant speed
    t = np.arange(fine + 1) * dt
    x_min, x_max, y_max = (arr[0] for arr in reachable_box(np.array([v]), t, a))
    rng = np.random.default_rng(seed)
    controls = [rng.uniform(-rate, rate, fine),
                np.repeat(rng.choice([-rate, rate], 20), fine // 20)]
    for u in controls:
        p = _integrate(u, v, dt)
        assert (p[:, 0] <= x_max + 1e-6).all() and (p[:, 0] >= x_min - 1e-3).all()
        assert (np.abs(p[:, 1]) <= y_max + 1e-3).all()
    # The extremal controls of the closed form: turn fully, then hold the extreme heading.
    i = fine
    s = v * t[i]
    k = a / v ** 2
    t_quarter = (math.pi / 2) / rate
    turn = np.where(t[:-1] < t_quarter, rate, 0.0)
    assert _integrate(turn, v, dt)[i, 1] == pytest.approx(y_max[i], abs=2e-3 * max(1, s))
    t_half = math.pi / rate
    back = np.where(t[:-1] < t_half, rate, 0.0)
    assert _integrate(back, v, dt)[i, 0] == pytest.approx(x_min[i], abs=2e-3 * max(1, s))
    assert k > 0


# ---------------------------------------------------------------------------------------------
# monotonicity and the baseline


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 1000), n=st.integers(5, 40))
def test_training_accuracy_never_falls_as_alpha_rises_with_nested_sets(seed, n):
    X = driving(n, steps=10, seed=seed)
    alphas = [1.0, 0.9, 0.75, 0.5, 0.3, 0.1]
    w = windows_frame(X, ["lane_keep"] * n, ["train"] * n)
    sets = sets_frame(nested_tubes(X, "lane_keep", alphas))
    metrics, _, _ = evaluate(w, sets, split="train", baseline_draws=5, seed=seed)
    m = metrics.sort("alpha")
    acc = m["accuracy"].to_numpy()
    assert (np.diff(acc) >= -1e-12).all()
    assert acc[-1] == 1.0  # alpha = 1 holds every training trajectory
    for a, acc_a in zip(m["alpha"], acc):
        assert acc_a >= math.ceil(a * n - 1e-9) / n - 1e-12
    base = m["baseline_accuracy"].to_numpy()
    assert (np.diff(base) >= -1e-12).all()


def test_exact_sets_from_the_solver_are_monotone_on_training_windows():
    from pipelines import ers

    X = driving(14, steps=5, seed=3)
    w = windows_frame(X, ["lane_keep"] * 14, ["train"] * 14)
    sets, membership = ers.fit_sets(w, alphas=[1.0, 0.8, 0.6], method="exact",
                                    time_limit=10.0)
    metrics, _, _ = evaluate(w, sets, split="train", baseline_draws=0)
    acc = metrics.sort("alpha")["accuracy"].to_numpy()
    assert (np.diff(acc) >= -1e-12).all() and acc[-1] == 1.0
    kept = membership.group_by("alpha").agg(pl.col("kept").sum()).sort("alpha")["kept"]
    assert (acc * 14 >= kept.to_numpy() - 1e-9).all()


def _plain_baseline(Xtr, Xte, v0, alphas, draws, seed, code, tol=1e-6):
    """The baseline written the slow, obvious way: same permutations, explicit tubes."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, code]))
    n = len(Xtr)
    r = reachable_size(v0, Xte.shape[1], DT, 4.0)
    acc = np.zeros((draws, len(alphas)))
    prec = np.zeros((draws, len(alphas)))
    for d in range(draws):
        perm = rng.permutation(n)
        for j, a in enumerate(alphas):
            sub = Xtr[perm[:max(1, math.ceil(a * n - 1e-9))]]
            lo, hi = sub.min(axis=0), sub.max(axis=0)
            ins, _, _ = containment(Xte, lo, hi, tol)
            acc[d, j] = ins.mean()
            prec[d, j] = (1 - DT * (hi - lo).sum() / r).mean()
    return acc.mean(0), acc.std(0, ddof=1), prec.mean(0), prec.std(0, ddof=1)


def test_baseline_matches_a_plain_implementation_including_ties():
    Xtr = np.round(driving(30, steps=6, seed=5), 1)  # rounding makes ties between windows
    Xte = np.round(driving(25, steps=6, seed=6), 1)
    Xte[3] = Xtr[7]  # a test window equal to a training one: ties at every coordinate
    X = np.concatenate([Xtr, Xte])
    v0 = np.full(len(X), 14.0)
    w = windows_frame(X, ["lane_change"] * len(X), ["train"] * 30 + ["test"] * 25, v0=v0)
    alphas = [1.0, 0.8, 0.5, 0.2]
    sets = sets_frame(nested_tubes(Xtr, "lane_change", alphas))
    metrics, _, _ = evaluate(w, sets, baseline_draws=30, seed=11, baseline_windows=0)
    m = metrics.sort("alpha", descending=True)
    am, asd, pm, psd = _plain_baseline(Xtr, Xte, v0[30:], alphas, 30, 11,
                                       contracts.MODES.index("lane_change"))
    assert np.allclose(m["baseline_accuracy"], am)
    assert np.allclose(m["baseline_accuracy_std"], asd)
    assert np.allclose(m["baseline_precision"], pm)
    assert np.allclose(m["baseline_precision_std"], psd)


def test_dense_baseline_curve_runs_from_one_trajectory_to_all(tmp_path):
    X = driving(60, steps=8, seed=9)
    w = windows_frame(X, ["lane_keep"] * 60, ["train"] * 30 + ["test"] * 30)
    sets = sets_frame(nested_tubes(X[:30], "lane_keep", [1.0, 0.5]))
    metrics, per_window, summary = evaluate(w, sets, baseline_draws=15, seed=2)
    from pipelines.evaluate import write_evaluation

    write_evaluation(tmp_path, metrics, per_window, summary)
    curve = pl.read_parquet(tmp_path / "baseline.parquet").sort("alpha")
    assert curve["precision"][0] == pytest.approx(1.0)  # one trajectory: a zero-width tube
    assert curve["accuracy"][0] == 0.0
    assert (np.diff(curve["accuracy"].to_numpy()) >= -1e-12).all()
    assert (np.diff(curve["precision"].to_numpy()) <= 1e-12).all()
    full = metrics.filter(pl.col("alpha") == 1.0).row(0, named=True)
    assert curve["accuracy"][-1] == pytest.approx(full["accuracy"])
    assert contracts.read_parquet_metadata(tmp_path / "metrics.parquet")[
        "ers.baseline_draws"] == "15"


def test_baseline_is_reproducible_for_a_seed_and_varies_with_it():
    X = driving(80, steps=10, seed=2)
    w = windows_frame(X, ["lane_keep"] * 80, ["train"] * 40 + ["test"] * 40)
    sets = sets_frame(nested_tubes(X[:40], "lane_keep", [1.0, 0.7, 0.4]))
    a, wa, _ = evaluate(w, sets, baseline_draws=20, seed=4)
    b, wb, _ = evaluate(w, sets, baseline_draws=20, seed=4)
    c, _, _ = evaluate(w, sets, baseline_draws=20, seed=5)
    assert a.equals(b) and wa.equals(wb)
    assert not a["baseline_accuracy"].equals(c["baseline_accuracy"]) or \
        not a["baseline_precision"].equals(c["baseline_precision"])


# ---------------------------------------------------------------------------------------------
# the predicted path, with the real intent classifier


def test_predicted_rows_use_the_classifier_mode_and_group_by_the_true_mode():
    """`predicted` rows score the boundary's one mode; `predicted_set` rows the hull of every
    mode of the window's conformal mode set (a noisy feature: many sets hold both modes),
    never less accurate than the one mode, with no uniform baseline."""
    from pipelines import intent
    from pipelines.evaluate import HULL_JOIN

    keep = driving(60, steps=10, seed=7)
    change = driving(60, steps=10, seed=8, lateral=3.5)
    X = np.concatenate([keep, change])
    modes = ["lane_keep"] * 60 + ["lane_change"] * 60
    splits = (["train"] * 40 + ["test"] * 20) * 2
    w = windows_frame(X, modes, splits, ids=[f"w{i:04d}" for i in range(120)])
    rng = np.random.default_rng(0)
    w = w.with_columns(
        f_gap=pl.Series(np.where(np.array(modes) == "lane_change", 1.0, 0.0)
                        + rng.normal(0, 0.6, 120)),
        driver_id=pl.Series([f"d{i % 4}" for i in range(120)]))
    # a miss rate that 40 calibration windows per mode can resolve (k = floor(0.1 * 41) = 4)
    model, _, _ = intent.train_intent(w, classifier="logreg", cv_folds=2, seed=0,
                                      mode_set_miss=0.1)
    sets = sets_frame({**nested_tubes(keep[:40], "lane_keep", [1.0, 0.5]),
                       **nested_tubes(change[:40], "lane_change", [1.0, 0.5])})
    metrics, per_window, summary = evaluate(w, sets, model=model, baseline_draws=5)
    assert set(metrics["mode_source"]) == {"oracle", "predicted", "predicted_set"}
    test = w.filter(pl.col("split") == "test").sort("window_id")
    pred = model.predict(test)
    used = per_window.filter(pl.col("mode_source") == "predicted", pl.col("alpha") == 1.0) \
        .sort("window_id")["used_mode"].to_numpy()
    assert (used == pred).all()
    both = metrics.filter(pl.col("alpha") == 1.0).sort("mode", "mode_source")
    assert both.group_by("mode").agg(pl.col("n_test").n_unique())["n_test"].to_list() == [1, 1]
    assert "predicted" in summary["beats_baseline"]["lane_keep"]

    # the set rows: used_mode names the set; a two-mode set is scored with the direct hull
    _, member = model.predict_mode_set(test)
    names = np.where(member.all(axis=1), f"lane_keep{HULL_JOIN}lane_change",
                     np.where(member[:, 0], "lane_keep", "lane_change"))
    assert 0 < member.all(axis=1).sum() < test.height
    tube = {(r["mode"], r["alpha"]): (np.stack([r["lower_x"], r["lower_y"]], 1),
                                      np.stack([r["upper_x"], r["upper_y"]], 1))
            for r in sets.iter_rows(named=True)}
    Xt = np.stack([np.array(test["x"].to_list()), np.array(test["y"].to_list())], axis=2)
    for alpha in (1.0, 0.5):
        got = per_window.filter(pl.col("mode_source") == "predicted_set",
                                pl.col("alpha") == alpha).sort("window_id")
        assert (got["used_mode"].to_numpy() == names).all()
        (lk, uk), (lc, uc) = tube[("lane_keep", alpha)], tube[("lane_change", alpha)]
        lo = np.where(member.all(axis=1)[:, None, None], np.minimum(lk, lc),
                      np.where(member[:, :1, None], lk, lc))
        hi = np.where(member.all(axis=1)[:, None, None], np.maximum(uk, uc),
                      np.where(member[:, :1, None], uk, uc))
        direct = ((Xt >= lo - 1e-6) & (Xt <= hi + 1e-6)).all(axis=(1, 2))
        assert (got["inside"].to_numpy() == direct).all()
        single = per_window.filter(pl.col("mode_source") == "predicted",
                                   pl.col("alpha") == alpha).sort("window_id")
        assert (got["inside"].to_numpy() >= single["inside"].to_numpy()).all()
    by = metrics.pivot(on="mode_source", index=["mode", "alpha"], values="accuracy")
    assert (by["predicted_set"] >= by["predicted"]).all()
    rows = metrics.filter(pl.col("mode_source") == "predicted_set").sort("mode", "alpha")
    truth = (test["mode"] == "lane_change").to_numpy().astype(int)
    for r in rows.iter_rows(named=True):
        sel = (test["mode"] == r["mode"]).to_numpy()
        assert r["mode_agreement"] == pytest.approx(member[sel, truth[sel]].mean())
    # the baseline of the set rows, the slow way: each draw's random tube of every mode of a
    # window's set (the modes' own permutations), their hull, explicit containment
    train = {m: X[:40] if m == "lane_keep" else X[60:100] for m in contracts.MODES}
    rngs = {m: np.random.default_rng(np.random.SeedSequence([0, contracts.MODES.index(m)]))
            for m in contracts.MODES}
    r_size = reachable_size(test["v0"].to_numpy(), Xt.shape[1], DT, 4.0)
    acc = {key: [] for key in rows.select("mode", "alpha").iter_rows()}
    prec = {key: [] for key in acc}
    for _ in range(5):
        perm = {m: rngs[m].permutation(40) for m in contracts.MODES}
        for mode, alpha in acc:
            k = max(1, math.ceil(alpha * 40 - 1e-9))
            box = {m: (train[m][perm[m][:k]].min(axis=0), train[m][perm[m][:k]].max(axis=0))
                   for m in contracts.MODES}
            sel = np.flatnonzero((test["mode"] == mode).to_numpy())
            inside, p = [], []
            for i in sel:
                held = [box[m] for m, j in zip(contracts.MODES, member[i]) if j]
                lo = np.minimum.reduce([b[0] for b in held])
                hi = np.maximum.reduce([b[1] for b in held])
                inside.append(containment(Xt[i:i + 1], lo, hi, 1e-6)[0][0])
                p.append(1 - DT * (hi - lo).sum() / r_size[i])
            acc[(mode, alpha)].append(np.mean(inside))
            prec[(mode, alpha)].append(np.mean(p))
    for r in rows.iter_rows(named=True):
        assert r["baseline_accuracy"] == pytest.approx(np.mean(acc[(r["mode"], r["alpha"])]))
        assert r["baseline_precision"] == pytest.approx(np.mean(prec[(r["mode"], r["alpha"])]))
    assert "predicted_set" in summary["beats_baseline"]["lane_keep"]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 6))
def test_hull_holds_what_either_tube_holds_and_is_the_pointwise_min_max(seed, steps):
    from pipelines.evaluate import _Tube, hull

    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(2):
        a, b = rng.normal(0, 2, (2, steps, 2))
        parts.append(_Tube("m", 1.0, np.minimum(a, b), np.maximum(a, b), (1.0, 1.0), DT, 1))
    lo, hi = hull(parts)
    np.testing.assert_array_equal(lo, np.minimum(parts[0].lower, parts[1].lower))
    np.testing.assert_array_equal(hi, np.maximum(parts[0].upper, parts[1].upper))
    X = rng.normal(0, 2, (200, steps, 2))
    X[:20] = parts[0].lower + rng.uniform(0, 1, (20, steps, 2)) * (parts[0].upper -
                                                                    parts[0].lower)
    X[20:40] = parts[1].lower + rng.uniform(0, 1, (20, steps, 2)) * (parts[1].upper -
                                                                      parts[1].lower)
    either = containment(X, parts[0].lower, parts[0].upper, 0.0)[0] | \
        containment(X, parts[1].lower, parts[1].upper, 0.0)[0]
    assert either[:40].all()
    assert containment(X, lo, hi, 0.0)[0][either].all()


# ---------------------------------------------------------------------------------------------
# bad input


def test_window_length_that_does_not_fit_the_sets_names_row_and_column():
    X = driving(6, steps=10)
    w = windows_frame(X, ["lane_keep"] * 6, ["train"] * 3 + ["test"] * 3)
    sets = sets_frame(nested_tubes(X[:3, :8], "lane_keep", [1.0]))
    with pytest.raises(InputError) as exc:
        evaluate(w, sets, baseline_draws=0)
    assert exc.value.row == 0 and exc.value.column == "x" and "8" in str(exc.value)


def test_no_test_windows_is_an_input_error():
    X = driving(4, steps=5)
    w = windows_frame(X, ["lane_keep"] * 4, ["train"] * 4)
    with pytest.raises(InputError, match="split"):
        evaluate(w, sets_frame(nested_tubes(X, "lane_keep", [1.0])), baseline_draws=0)


# ---------------------------------------------------------------------------------------------
# the CLI


@pytest.fixture
def evaluation_inputs(tmp_path):
    keep = driving(40, steps=10, seed=1)
    change = driving(40, steps=10, seed=2, lateral=3.5)
    X = np.concatenate([keep, change])
    w = windows_frame(X, ["lane_keep"] * 40 + ["lane_change"] * 40,
                      (["train"] * 25 + ["test"] * 15) * 2)
    sets = sets_frame({**nested_tubes(keep[:25], "lane_keep", [1.0, 0.6, 0.2]),
                       **nested_tubes(change[:25], "lane_change", [1.0, 0.6, 0.2])})
    contracts.write_table(w, tmp_path / "windows", contracts.WINDOWS)
    contracts.write_table(sets, tmp_path / "sets", contracts.SETS)
    return tmp_path


def test_cli_writes_both_tables_and_prints_json(ers, evaluation_inputs):
    d = evaluation_inputs
    proc = ers("evaluate", d / "windows", "--sets", d / "sets", "-o", d / "metrics", "--json",
               "--baseline-draws", "10")
    summary = json.loads(proc.stdout)
    assert summary["n_test"] == {"lane_change": 15, "lane_keep": 15}
    assert set(summary["beats_baseline"]) == {"lane_keep", "lane_change"}
    metrics = contracts.read_table(d / "metrics", contracts.METRICS)
    per_window = contracts.read_table(d / "metrics" / "windows.parquet",
                                      contracts.WINDOW_METRICS)
    assert metrics.height == 6 and per_window.height == 6 * 15
    assert metrics["baseline_accuracy"].null_count() == 0


def test_cli_metrics_to_stdout(ers, evaluation_inputs):
    d = evaluation_inputs
    proc = ers("evaluate", d / "windows", "--sets", d / "sets", "-o", "-", "-q",
               "--baseline-draws", "5")
    import io

    df = pl.read_parquet(io.BytesIO(proc.stdout))
    assert df.height == 6 and {"accuracy", "baseline_precision_std"} <= set(df.columns)


def test_cli_bad_sets_exit_2_with_one_line_and_no_output(ers, evaluation_inputs):
    d = evaluation_inputs
    bad = pl.read_parquet(d / "sets" / "sets.parquet").with_columns(
        lower_x=pl.col("lower_x").list.head(3))
    bad.write_parquet(d / "bad.parquet")
    proc = ers("evaluate", d / "windows", "--sets", d / "bad.parquet", "-o", d / "out",
               expect=2)
    lines = proc.stderr.decode().strip().splitlines()
    assert len(lines) == 1 and "bad.parquet" in lines[0] and "row 0" in lines[0]
    assert "length" in lines[0]
    assert not (d / "out").exists()


def test_cli_with_a_saved_intent_model_adds_predicted_rows(ers, evaluation_inputs, caplog):
    from pipelines import intent

    d = evaluation_inputs
    w = contracts.read_table(d / "windows", contracts.WINDOWS)
    w = w.with_columns(f_gap=(pl.col("mode") == "lane_change").cast(pl.Float64)
                       + pl.Series(np.random.default_rng(1).normal(0, 0.2, w.height)),
                       driver_id=pl.Series([f"d{i % 4}" for i in range(w.height)]))
    contracts.write_table(w, d / "windows", contracts.WINDOWS)
    model, metrics, summary = intent.train_intent(w, classifier="logreg", cv_folds=2, seed=0)
    model.save(d / "model", metrics=metrics, summary=summary)
    proc = ers("evaluate", d / "windows", "--sets", d / "sets", "--model", d / "model",
               "-o", d / "metrics", "--json", "--baseline-draws", "5")
    out = json.loads(proc.stdout)
    assert out["sources"] == ["oracle", "predicted", "predicted_set"]
    assert "baseline_curve" not in out
    m = contracts.read_table(d / "metrics", contracts.METRICS)
    assert m.filter(pl.col("mode_source") == "predicted").height == 6
    assert m.filter(pl.col("mode_source") == "predicted_set").height == 6
    assert (d / "metrics" / "baseline.parquet").is_file()
    # a model from before mode sets (no `mode_set` in model.json): no set rows, said once,
    # also for sets of two calibration groups (scored one after the other)
    model.mode_set = None
    model.save(d / "old")
    assert "mode_set" not in json.loads((d / "old" / "model.json").read_text())
    sets = contracts.read_table(d / "sets", contracts.SETS)
    sets = pl.concat([sets.with_columns(calibration=pl.lit(c)) for c in ("none", "conformal")])
    with caplog.at_level(logging.WARNING, logger="ers"):
        old, _, _ = evaluate(w, sets, model=intent.load_model(d / "old"), baseline_draws=0)
    assert set(old["mode_source"]) == {"oracle", "predicted"}
    warned = [r for r in caplog.records if "mode sets" in r.getMessage()]
    assert len(warned) == 1 and "retrain" in warned[0].getMessage()


def test_beats_baseline_judges_calibrated_sets_apart_and_names_the_alphas_behind():
    rows = []
    for cal, acc in (("none", [0.0, 0.30, 0.60]), ("conformal", [0.20, 0.40, 0.70])):
        for alpha, a in zip((0.1, 0.5, 0.9), acc):
            rows.append(dict(mode="lane_keep", mode_source="oracle", calibration=cal,
                             alpha=alpha, accuracy=a, precision=0.9, baseline_accuracy=0.8,
                             baseline_precision=0.5, baseline_accuracy_at_precision=0.0 if
                             alpha == 0.1 else a - 0.1))
    rows.append(dict(rows[0], alpha=1.0, accuracy=0.5, baseline_accuracy_at_precision=0.9))
    verdict = beats_baseline(pl.DataFrame(rows))["lane_keep"]
    assert set(verdict) == {"oracle", "oracle, conformal"}
    # plain: a tie at 0 (no held-out window in either tube) is not ahead; alpha = 1 is not judged
    assert verdict["oracle"]["tradeoff"] is False
    assert verdict["oracle"]["misses"]["tradeoff"] == [0.1]
    assert verdict["oracle, conformal"]["tradeoff"] is True
    assert verdict["oracle, conformal"]["misses"]["tradeoff"] == []
    assert verdict["oracle"]["misses"]["accuracy"] == [0.9, 0.5, 0.1]
    assert verdict["oracle"]["precision"] is True
