"""The paper's baselines against direct enumeration: both must find the true optimum."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from pipelines.errors import InputError, UsageError
from pipelines.ers.baselines import combinations_count, leave_k_out, paper_milp
from pipelines.ers.problem import n_keep, tube_of, tube_size


def _enumerate(X, alpha, dt, weights):
    """The optimum by trying every kept set of the required size, the slowest honest way."""
    n = X.shape[0]
    keep = n_keep(alpha, n)
    best = math.inf
    for subset in itertools.combinations(range(n), keep):
        mask = np.zeros(n, dtype=bool)
        mask[list(subset)] = True
        best = min(best, tube_size(*tube_of(X, mask), dt, weights))
    return best


def _trajectories(draw_values, n, steps):
    X = np.zeros((n, steps, 2))
    X[:, 1:, :] = np.asarray(draw_values, dtype=np.float64).reshape(n, steps - 1, 2)
    return X


@st.composite
def instances(draw):
    n = draw(st.integers(1, 8))
    steps = draw(st.integers(2, 4))
    # small integer grids give ties and duplicates; floats give the generic case
    if draw(st.booleans()):
        elems = st.integers(-3, 3).map(float)
    else:
        elems = st.floats(-50, 50, allow_nan=False, width=32)
    values = draw(st.lists(elems, min_size=n * (steps - 1) * 2, max_size=n * (steps - 1) * 2))
    X = _trajectories(values, n, steps)
    if draw(st.booleans()):
        X[:, :, 0] = 0.0  # one coordinate constant
    alpha = draw(st.sampled_from([1.0, 0.9, 0.75, 0.6, 0.5, 0.34, 0.2, 0.01]))
    weights = draw(st.sampled_from([(1.0, 1.0), (0.5, 2.0), (1.0, 0.0)]))
    return X, alpha, weights


def _check_tube(tube, X, alpha, dt, weights):
    assert tube.n_kept >= n_keep(alpha, X.shape[0])
    lower, upper = tube_of(X, tube.kept)
    np.testing.assert_array_equal(tube.lower, lower)
    np.testing.assert_array_equal(tube.upper, upper)
    assert tube.objective == pytest.approx(tube_size(lower, upper, dt, weights), abs=1e-12)


FEASIBILITY_TOLERANCE = 1e-7  # HiGHS's default primal feasibility tolerance


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(instances())
@example((np.array([[[0.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 1.0]],
                    [[0.0, 0.0], [0.0, 1.1920929e-07]]]), 0.5, (1.0, 1.0)))
def test_both_baselines_find_the_enumerated_optimum(case):
    X, alpha, weights = case
    dt = 0.1
    best = _enumerate(X, alpha, dt, weights)
    milp = paper_milp(X, alpha, dt=dt, weights=weights, time_limit=30.0)
    brute = leave_k_out(X, alpha, dt=dt, weights=weights)
    for tube in (milp, brute):
        _check_tube(tube, X, alpha, dt, weights)
        assert tube.bound <= best + 1e-9 * max(1.0, best)
        if tube is milp and tube.status == "heuristic":
            # HiGHS's feasibility tolerance (1e-7 per big-M row) hides differences that small
            # (values 0 and 1.2e-7 kept together); the set is then not called optimal
            slack = 2 * FEASIBILITY_TOLERANCE * dt * sum(weights) * (X.shape[1] - 1)
            assert best <= tube.objective <= best + slack and tube.gap > 1e-6
            continue
        assert tube.status == "optimal"
        assert tube.objective == pytest.approx(best, rel=1e-6, abs=1e-9)
        assert 0.0 <= tube.gap <= 1e-6
    assert milp.method == "paper-milp" and brute.method == "leave-k-out"


def test_lane_keeping_like_instance_agrees(lane_keeping):
    X = lane_keeping(40, steps=21, seed=3)
    for alpha in (0.95, 0.925):
        milp = paper_milp(X, alpha)
        brute = leave_k_out(X, alpha)
        assert milp.status == brute.status == "optimal"
        assert milp.objective == pytest.approx(brute.objective, rel=1e-6)
        assert milp.objective < tube_size(*tube_of(X, np.ones(40, bool)), 0.1)


def test_leave_k_out_refuses_absurd_enumerations_and_names_the_count():
    X = _trajectories(np.random.default_rng(0).normal(size=60 * 2), 60, 2)
    with pytest.raises(UsageError, match=r"C\(60, 30\) = 118,264,581,564,861,424"):
        leave_k_out(X, 0.5)
    assert combinations_count(60, 0.5) == math.comb(60, 30)
    with pytest.raises(UsageError, match="max_combinations = 10"):
        leave_k_out(X, 0.95, max_combinations=10)  # C(60, 3) = 34,220


def test_paper_milp_time_limit_returns_a_certified_set(lane_keeping):
    X = lane_keeping(150, steps=51, seed=5)
    tube = paper_milp(X, 0.8, time_limit=0.5)
    assert tube.status == "time_limit"
    assert tube.n_kept >= n_keep(0.8, 150)
    assert 0.0 <= tube.bound <= tube.objective
    assert tube.gap == pytest.approx((tube.objective - tube.bound) / tube.objective)
    _check_tube(tube, X, 0.8, 0.1, (1.0, 1.0))


def test_keeping_everything_is_trivially_optimal():
    X = _trajectories(np.arange(12, dtype=float), 3, 3)
    for fit in (paper_milp, leave_k_out):
        tube = fit(X, 1.0)
        assert tube.kept.all() and tube.status == "optimal" and tube.gap == 0.0


def test_bad_trajectories_and_options_are_refused():
    X = _trajectories(np.arange(12, dtype=float), 3, 3)
    X[1, 2, 0] = np.nan
    with pytest.raises(InputError, match="trajectory 1"):
        paper_milp(X, 0.5)
    good = _trajectories(np.arange(12, dtype=float), 3, 3)
    with pytest.raises(UsageError, match="alpha"):
        leave_k_out(good, 1.5)
    with pytest.raises(UsageError, match="weights"):
        paper_milp(good, 0.5, weights=(1.0, -1.0))


@pytest.fixture
def lane_keeping():
    from pipelines.ers.instances import lane_keeping as generate

    return lambda n, steps, seed: generate(n, steps - 1, seed=seed)
