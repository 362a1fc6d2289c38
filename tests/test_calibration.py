"""Conformal inflation keeps its coverage promise; the scenario bound holds against Monte Carlo."""

import math

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines import calibration as cal
from pipelines import contracts
from pipelines.conditioning import of_sets
from pipelines.report.tables import promise_kept


def _walks(rng, n, steps=6):
    """Random-walk trajectories from the origin with heavy-ish tails (exchangeable draws)."""
    inc = rng.standard_t(df=4, size=(n, steps, 2)) * [0.3, 0.1] + [1.0, 0.0]
    X = np.concatenate([np.zeros((n, 1, 2)), np.cumsum(inc, axis=1)], axis=1)
    return X


def _central_tube(X, alpha):
    lo = np.quantile(X, (1 - alpha) / 2, axis=0)
    hi = np.quantile(X, 1 - (1 - alpha) / 2, axis=0)
    return lo, hi


def _inside(X, lower, upper):
    return ((X >= lower - 1e-12) & (X <= upper + 1e-12)).all(axis=(1, 2))


@pytest.mark.parametrize("alpha", [0.5, 0.8, 0.9, 0.95])
def test_calibrated_coverage_is_at_least_alpha(alpha):
    rng = np.random.default_rng(7)
    coverages = []
    for _ in range(300):
        fit, calib, test = _walks(rng, 60), _walks(rng, 40), _walks(rng, 400)
        lower, upper = _central_tube(fit, alpha)
        c = cal.calibrate(calib, lower, upper, alpha)
        coverages.append(_inside(test, c.lower, c.upper).mean())
    coverages = np.array(coverages)
    se = coverages.std(ddof=1) / math.sqrt(len(coverages))
    assert coverages.mean() >= alpha - 3 * se
    # and the promise is not kept by giving everything away: close to alpha, not to 1
    assert coverages.mean() <= alpha + (1 - alpha) * 0.6 + 3 * se


def test_inflated_tube_contains_exactly_the_low_scores():
    rng = np.random.default_rng(1)
    X = _walks(rng, 30)
    lower, upper = _central_tube(X, 0.5)
    c = cal.calibrate(X, lower, upper, 0.8)
    scores = cal.conformity_scores(X, lower, upper, cal.score_scale(lower, upper))
    assert np.array_equal(_inside(X, c.lower, c.upper), scores <= c.quantile + 1e-12)
    assert c.n_cal == 30


def test_too_few_calibration_trajectories_give_an_unbounded_tube():
    X = _walks(np.random.default_rng(2), 5)
    lower, upper = _central_tube(X, 0.9)
    c = cal.calibrate(X, lower, upper, 0.95)  # ceil(6 * 0.95) = 6 > 5
    assert math.isinf(c.quantile) and np.isinf(c.upper).all()


def test_shrinking_never_inverts_a_box():
    X = np.zeros((20, 3, 2))
    X[:, 1:, 0] = np.linspace(0, 1, 20)[:, None]
    lower, upper = X.min(axis=0) - 5.0, X.max(axis=0) + 5.0
    c = cal.calibrate(X, lower, upper, 0.5)
    assert c.quantile < 0 and (c.upper >= c.lower).all()


def test_a_tube_holding_too_much_shrinks_to_alpha_from_a_common_origin():
    """Windows all start at their origin, where the tube is one point: the score leaves that
    step out, so a tube that holds nearly every window (the hull of the fitting ones) shrinks
    to alpha instead of being kept as fitted; its start box stays the origin."""
    rng = np.random.default_rng(3)
    alpha, coverages = 0.5, []
    for _ in range(200):
        fit, calib, test = _walks(rng, 60), _walks(rng, 40), _walks(rng, 400)
        lower, upper = fit.min(axis=0), fit.max(axis=0)
        c = cal.calibrate(calib, lower, upper, alpha)
        assert c.quantile < 0 and (c.upper >= c.lower).all()
        assert (c.lower[0] == 0).all() and (c.upper[0] == 0).all()
        scores = cal.conformity_scores(calib, lower, upper, cal.score_scale(lower, upper))
        assert _inside(calib[scores <= c.quantile], c.lower, c.upper).all()
        coverages.append(_inside(test, c.lower, c.upper).mean())
    coverages = np.array(coverages)
    se = coverages.std(ddof=1) / math.sqrt(len(coverages))
    assert alpha - 3 * se <= coverages.mean() <= alpha + 0.1


def test_support_count_counts_trajectories_touching_a_bound():
    X = np.zeros((4, 2, 2))
    X[:, 1, 0] = [0.0, 1.0, 2.0, 3.0]
    X[:, 1, 1] = [0.5, 0.5, 0.5, 0.5]
    lower, upper = X.min(axis=0), X.max(axis=0)
    assert cal.support_count(X, lower, upper) == 4  # y is constant: everyone touches it
    X[:, 1, 1] = [0.0, 0.2, 0.3, 1.0]  # now only the first and last attain a bound
    assert cal.support_count(X, X.min(axis=0), X.max(axis=0)) == 2


@given(n=st.integers(2, 400), k=st.integers(0, 30), beta=st.sampled_from([1e-6, 1e-3, 0.05]))
@settings(max_examples=60, deadline=None)
def test_violation_bound_is_a_probability_and_grows_with_complexity(n, k, beta):
    eps = cal.violation_bound(n, k, beta)
    assert 0.0 < eps <= 1.0
    assert cal.violation_bound(n, k + 1, beta) >= eps - 1e-12
    assert cal.violation_bound(n, k, beta * 0.5) >= eps - 1e-12


@pytest.mark.parametrize("n,k,beta", [(2, 0, 0.05), (40, 3, 1e-3), (400, 30, 1e-6),
                                        (5000, 120, 1e-3), (300, 299, 0.05)])
def test_violation_bound_is_the_root_scipy_finds(n, k, beta):
    """The numpy/stdlib root (no scipy at fit time) is the one of scipy's gammaln, logsumexp
    and brentq, within brentq's tolerance."""
    from scipy.optimize import brentq
    from scipy.special import gammaln, logsumexp

    m = np.arange(k, n)
    c_mk = gammaln(m + 1) - gammaln(k + 1) - gammaln(m - k + 1)
    c_nk = gammaln(n + 1) - gammaln(k + 1) - gammaln(n - k + 1)

    def f(log_t):
        return math.log(beta / n) + logsumexp(c_mk + (m - k) * log_t) - (c_nk + (n - k) * log_t)

    lo = -1.0
    while f(lo) < 0:
        lo *= 2.0
    ref = -math.expm1(brentq(f, lo, 0.0, xtol=1e-14, rtol=1e-12))
    assert cal.violation_bound(n, k, beta) == pytest.approx(ref, rel=1e-11, abs=1e-13)


def test_violation_bound_holds_against_monte_carlo():
    """Uniform points in the unit square, boxes of the kept points, true violation known."""
    rng = np.random.default_rng(3)
    n, beta, reps = 200, 0.05, 300
    exceed, slack = 0, []
    for _ in range(reps):
        P = rng.random((n, 1, 2))
        X = np.concatenate([np.zeros((n, 1, 2)), P], axis=1)
        lower, upper = X.min(axis=0), X.max(axis=0)
        true_violation = 1.0 - np.prod(upper[1] - lower[1])
        s = cal.support_count(X, lower, upper)
        eps = cal.violation_bound(n, s, beta)
        exceed += true_violation > eps
        slack.append(eps / true_violation)
    assert exceed / reps <= beta + 3 * math.sqrt(beta * (1 - beta) / reps)
    assert np.median(slack) < 5.0  # informative, not vacuous


def test_violation_bound_with_discarding_holds_against_monte_carlo():
    """ERS at alpha = 0.9 on uniform points: complexity = support + discarded."""
    from pipelines.ers import fit_tube

    rng = np.random.default_rng(4)
    n, beta, reps = 100, 0.05, 120
    exceed = 0
    for _ in range(reps):
        X = np.concatenate([np.zeros((n, 1, 2)), rng.random((n, 1, 2))], axis=1)
        tube = fit_tube(X, 0.9, dt=1.0)
        true_violation = 1.0 - np.prod(tube.upper[1] - tube.lower[1])
        s = cal.support_count(X[tube.kept], tube.lower, tube.upper)
        eps = cal.violation_bound(n, s + n - tube.n_kept, beta)
        exceed += true_violation > eps
    assert exceed / reps <= beta + 3 * math.sqrt(beta * (1 - beta) / reps)


# --- the driver as the exchangeable unit --------------------------------------------------------


def _drivers(rng, k, m, steps=6):
    """k drivers with m windows each, (k, m, steps+1, 2): a pace and a lateral bias per driver
    make one driver's windows alike and unlike another driver's (not exchangeable windows)."""
    pace = rng.lognormal(0.0, 0.25, size=(k, 1, 1))
    bias = rng.normal(0.0, 0.15, size=(k, 1, 1))
    inc = rng.standard_t(df=4, size=(k, m, steps, 2)) * [0.2, 0.08]
    inc[..., 0] += pace
    inc[..., 1] += bias
    return np.concatenate([np.zeros((k, m, 1, 2)), np.cumsum(inc, axis=2)], axis=2)


@pytest.mark.parametrize("alpha", [0.5, 0.8, 0.9, 0.95])
def test_driver_unit_covers_a_random_window_of_a_new_driver(alpha):
    rng = np.random.default_rng(11)
    k, m = 19, 10  # 19 calibration drivers reach alpha up to 19/20
    groups = np.repeat(np.arange(k), m)
    coverages = []
    for _ in range(300):
        fit = _drivers(rng, 10, 20).reshape(-1, 7, 2)
        calib = _drivers(rng, k, m).reshape(-1, 7, 2)
        new = _drivers(rng, 1, 100)[0]
        lower, upper = _central_tube(fit, alpha)
        c = cal.calibrate(calib, lower, upper, alpha, groups=groups)
        assert math.isfinite(c.quantile) and c.coverage == alpha
        coverages.append(_inside(new, c.lower, c.upper).mean())
    coverages = np.array(coverages)
    se = coverages.std(ddof=1) / math.sqrt(len(coverages))
    assert coverages.mean() >= alpha - 3 * se
    assert coverages.mean() <= alpha + (1 - alpha) * 0.7 + 3 * se


def test_driver_quantile_weighs_each_driver_equally():
    # driver a: 4 windows scoring 0..3; driver b: 1 window scoring 10; the new driver 1/3 at +inf
    scores = np.array([0.0, 1.0, 2.0, 3.0, 10.0])
    groups = np.array(["a", "a", "a", "a", "b"])
    # weights 1/12 each for a, 1/3 for b: cumulative 1/12, 2/12, 3/12, 4/12, 8/12
    assert cal.conformal_threshold(scores, 0.3, groups) == (3.0, 0.3)
    assert cal.conformal_threshold(scores, 0.5, groups) == (10.0, 0.5)
    assert cal.conformal_threshold(scores, 2 / 3, groups) == (10.0, 2 / 3)
    # beyond K/(K+1) = 2/3 nothing finite promises alpha: +inf, or the largest score capped
    assert cal.conformal_threshold(scores, 0.7, groups) == (math.inf, 0.7)
    assert cal.conformal_threshold(scores, 0.7, groups, cap=True) == (10.0, 2 / 3)
    # the window unit counts windows: ceil(6 * 0.5) = 3rd smallest
    assert cal.conformal_threshold(scores, 0.5) == (2.0, 0.5)
    assert cal.conformal_threshold(scores, 0.9, cap=True) == (10.0, 5 / 6)


@given(scores=st.lists(st.floats(-5, 5), min_size=1, max_size=40),
       alpha=st.floats(0.05, 1.0))
@settings(max_examples=100, deadline=None)
def test_one_window_per_driver_is_plain_split_conformal(scores, alpha):
    s = np.array(scores)
    by_driver = cal.conformal_threshold(s, alpha, groups=np.arange(len(s)), cap=True)
    by_window = cal.conformal_threshold(s, alpha, cap=True)
    assert by_driver[0] == by_window[0]
    assert by_driver[1] == pytest.approx(by_window[1])


def _window_table(path, drivers=6, per_driver=12, steps=8):
    rng = np.random.default_rng(5)
    X = _drivers(rng, drivers, per_driver, steps)
    rows = []
    for d in range(drivers):
        for j in range(per_driver):
            for mode in ("lane_keep", "lane_change"):
                rows.append({"window_id": f"{mode}-{d}-{j:02d}", "log_id": f"log{d}",
                             "agent_id": "ego", "driver_id": f"d{d}", "t0": float(j),
                             "mode": mode, "split": "train", "dt": 0.1,
                             "x": X[d, j, :, 0].tolist(), "y": X[d, j, :, 1].tolist(),
                             "v0": 10.0})
    return contracts.write_table(pl.DataFrame(rows), path, contracts.WINDOWS)


def test_fit_cli_calibrates_by_driver(ers, tmp_path):
    win = _window_table(tmp_path / "windows")
    out = tmp_path / "sets"
    proc = ers("fit", win, "-o", out, "--alpha", "0.5,0.9", "--calibrate", "conformal",
               "--calibration-fraction", "0.5", "--calibration-unit", "driver")
    sets = pl.read_parquet(out / "sets.parquet")
    windows = pl.read_parquet(win)
    mem = pl.read_parquet(out / "membership.parquet")
    held = windows.filter(~pl.col("window_id").is_in(mem["window_id"].implode()))
    held = of_sets(sets).fitting(held)  # as the sets hold them (x - v0 t by default)
    k = held["driver_id"].n_unique()
    assert k == 3
    # three calibration drivers are too few for a promise about other drivers: said on stderr
    assert b"rests on 3 driver(s)" in proc.stderr
    for row in sets.iter_rows(named=True):
        # 0.9 is beyond what 3 drivers can promise (3/4): capped at the largest score
        assert row["coverage_guarantee"] == pytest.approx(min(row["alpha"], k / (k + 1)))
        part = held.filter(pl.col("mode") == row["mode"])
        assert row["n_cal"] == part.height
        assert row["n_cal_drivers"] == k and row["calibration_unit"] == "driver"
        lo = np.stack([row["lower_x"], row["lower_y"]], axis=1)
        hi = np.stack([row["upper_x"], row["upper_y"]], axis=1)
        share = []
        for _, drv in part.group_by("driver_id"):
            X = np.stack([np.array(drv["x"].to_list()), np.array(drv["y"].to_list())], axis=2)
            share.append(_inside(X, lo - 1e-9, hi + 1e-9).mean())
        # the weighted quantile: (1/(k+1)) * sum of the drivers' shares reaches the promise
        assert np.sum(share) / (k + 1) >= row["coverage_guarantee"] - 1e-9


def test_unknown_calibration_unit_is_a_usage_error(ers, tmp_path):
    win = _window_table(tmp_path / "windows", drivers=2, per_driver=3, steps=3)
    proc = ers("fit", win, "-o", tmp_path / "s", "--calibrate", "conformal",
               "--calibration-unit", "lane", expect=2)
    assert b"lane" in proc.stderr


@pytest.mark.parametrize(("accuracy", "promise", "n_test", "verdict"), [
    (0.91, 0.9, 400, "yes"),
    (0.9, 0.9, 400, "yes"),
    # 3 standard errors at 0.9 over 400 windows: 3 * 0.015 = 0.045
    (0.86, 0.9, 400, "within noise"),
    (0.85, 0.9, 400, "no"),
    (0.455, 0.7, 451, "no"),
    (None, 0.9, 400, "—"),
    (0.5, None, 400, "—"),
])
def test_promise_kept_allows_three_standard_errors(accuracy, promise, n_test, verdict):
    assert promise_kept(accuracy, promise, n_test) == verdict
