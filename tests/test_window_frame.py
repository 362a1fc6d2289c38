"""The window-frame transform (pose at t0 -> window frame) and R(v0) in a rotated frame."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.evaluate import reachable_box, reachable_extent
from pipelines.window_frame import (angle_in_window, smooth, smoothing_points, to_window,
                                    to_world)

coord = st.floats(-1e4, 1e4)
angle = st.floats(-math.pi, math.pi)


def _track(seed: int, n: int = 12) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=n) * 5), np.cumsum(rng.normal(size=n) * 5)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10**6), x0=coord, y0=coord, theta=angle)
def test_inverse_round_trips(seed, x0, y0, theta):
    x, y = _track(seed)
    u, v = to_window(x, y, x0, y0, theta)
    bx, by = to_world(u, v, x0, y0, theta)
    np.testing.assert_allclose(bx, x, atol=1e-6)
    np.testing.assert_allclose(by, y, atol=1e-6)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10**6), rot=angle, tx=coord, ty=coord, theta=angle)
def test_window_points_do_not_depend_on_where_the_world_is(seed, rot, tx, ty, theta):
    """Moving and turning the world (and the frame's angle with it) leaves the window as is."""
    x, y = _track(seed)
    ref = to_window(x, y, x[0], y[0], theta)
    c, s = math.cos(rot), math.sin(rot)
    mx, my = c * x - s * y + tx, s * x + c * y + ty
    moved = to_window(mx, my, mx[0], my[0], theta + rot)
    np.testing.assert_allclose(moved[0], ref[0], atol=1e-6)
    np.testing.assert_allclose(moved[1], ref[1], atol=1e-6)
    assert moved[0][0] == 0.0 and moved[1][0] == 0.0


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10**6), theta=angle)
def test_distances_and_headings_are_kept(seed, theta):
    x, y = _track(seed)
    u, v = to_window(x, y, x[0], y[0], theta)
    np.testing.assert_allclose(np.hypot(np.diff(u), np.diff(v)), np.hypot(np.diff(x),
                                                                             np.diff(y)),
                               rtol=1e-9, atol=1e-9)
    # the direction of travel of the first step, seen in the frame, is the world one minus theta
    world = math.atan2(y[1] - y[0], x[1] - x[0])
    assert math.isclose(math.atan2(v[1], u[1]), float(angle_in_window(world, theta)),
                        abs_tol=1e-9) or abs(abs(math.atan2(v[1], u[1])) - math.pi) < 1e-9


def test_angles_wrap_into_the_half_open_circle():
    out = angle_in_window(np.array([3.0, -3.0, math.pi]), np.array([-3.0, 3.0, 0.0]))
    assert np.all(out > -math.pi) and np.all(out <= math.pi)
    np.testing.assert_allclose(out[:2], [6.0 - 2 * math.pi, -6.0 + 2 * math.pi])


def test_reachable_extent_is_the_box_in_the_heading_frame():
    t = np.arange(51) * 0.1
    v = np.array([0.0, 3.0, 15.0, 40.0])
    x_min, x_max, y_max = reachable_box(v, t, 4.0)
    e = reachable_extent(v, t, 4.0, np.zeros(len(v)))
    np.testing.assert_allclose(e[0], x_min, atol=1e-9)
    np.testing.assert_allclose(e[1], x_max, atol=1e-9)
    np.testing.assert_allclose(e[2], -y_max, atol=1e-9)
    np.testing.assert_allclose(e[3], y_max, atol=1e-9)


@settings(max_examples=10, deadline=None)
@given(phi=st.floats(-1.0, 1.0), v=st.floats(2.0, 40.0), seed=st.integers(0, 1000))
def test_reachable_extent_bounds_every_path_and_is_reached(phi, v, seed):
    """Brute force: random curvature-bounded paths from heading phi stay in the box, and the
    paths that turn at full curvature toward each side then hold come within a step of it."""
    a_lat, T, steps = 4.0, 5.0, 400
    k = a_lat / v ** 2
    ds = v * T / steps
    rng = np.random.default_rng(seed)
    curv = rng.uniform(-k, k, size=(300, steps))
    ph = phi + np.concatenate([np.zeros((300, 1)), np.cumsum(curv * ds, axis=1)[:, :-1]], 1)
    px, py = np.cos(ph).sum(1) * ds, np.sin(ph).sum(1) * ds
    x_min, x_max, y_min, y_max = (float(a[0, 0]) for a in
                                  reachable_extent(np.array([v]), np.array([T]), a_lat,
                                                   np.array([phi])))
    tol = 2 * ds
    assert px.max() <= x_max + tol and px.min() >= x_min - tol
    assert py.max() <= y_max + tol and py.min() >= y_min - tol
    sig = np.arange(steps) * ds
    for target, extreme, axis in ((0.0, x_max, 0), (math.pi / 2, y_max, 1),
                                  (-math.pi / 2, -y_min, 1)):
        want = target - phi
        head = phi + np.clip(want, -k * sig, k * sig)
        reach = (np.cos(head) if axis == 0 else np.sin(head) * np.sign(target)).sum() * ds
        assert abs(reach - extreme) <= tol


def test_smoothing_spans_an_odd_number_of_points_within_the_window():
    assert smoothing_points(1.5, 0.1, 51) == 15
    assert smoothing_points(1.0, 0.1, 51) == 11
    assert smoothing_points(9.0, 0.1, 51) == 51       # at most the window
    assert smoothing_points(9.0, 0.1, 50) == 49       # ... and odd
    assert smoothing_points(0.0, 0.1, 51) == 1        # off
    assert smoothing_points(0.1, 0.1, 51) == 1        # 2 points: nothing to smooth
    u = np.arange(12.0)[None, :] ** 1.5
    assert smooth(u, u, 1)[0] is u


@settings(max_examples=30, deadline=None)
@given(a=st.floats(-5, 5), b=st.floats(-40, 40), c=st.floats(-3, 3), points=st.sampled_from(
    [3, 5, 9, 15, 21]))
def test_smoothing_keeps_quadratic_motion_and_starts_every_window_at_zero(a, b, c, points):
    """A local quadratic leaves constant-acceleration motion as it is, ends included."""
    t = np.arange(51) * 0.1
    u = np.stack([b * t + 0.5 * a * t ** 2, c * t ** 2])
    su, sv = smooth(u, u[::-1], points)
    np.testing.assert_allclose(su, u - u[:, :1], atol=1e-8)
    np.testing.assert_allclose(sv[:, 0], 0.0, atol=1e-12)


def test_smoothing_removes_most_of_white_position_noise():
    rng = np.random.default_rng(0)
    t = np.arange(51) * 0.1
    truth = np.tile(20.0 * t + 0.3 * t ** 2, (2000, 1))
    noisy = truth + rng.normal(0.0, 0.05, truth.shape)
    noisy -= noisy[:, :1]
    su, _ = smooth(noisy, noisy, smoothing_points(1.5, 0.1, 51))
    raw_err = np.abs(noisy - truth).max(axis=1)
    err = np.abs(su - truth).max(axis=1)
    assert np.median(err) < 0.5 * np.median(raw_err)


@pytest.mark.parametrize("n,points", [(51, 15), (51, 51), (10, 3), (50, 49)])
def test_smoothing_is_scipys_savitzky_golay_filter(n, points):
    """The numpy filter gives scipy's `savgol_filter(..., mode="interp")`, ends included."""
    from scipy.signal import savgol_filter

    a = np.random.default_rng(n + points).normal(size=(40, n)).cumsum(axis=1) * 3.0
    su, _ = smooth(a, a, points)
    ref = savgol_filter(a, points, 2, axis=-1, mode="interp")
    np.testing.assert_allclose(su, ref - ref[:, :1], rtol=0, atol=1e-11)
