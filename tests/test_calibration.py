"""Conformal inflation keeps its coverage promise; the scenario bound holds against Monte Carlo."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines import calibration as cal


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
