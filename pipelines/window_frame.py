"""The window frame: where a trajectory's points live once it is cut into a window.

A window's positions are expressed in a frame fixed at its start: origin at the position at
`t0`, +x along an angle `theta` (world frame, rad), +y to its left. Which angle is the window's
`frame` (docs/segmentation.md, section 4):

* `heading`: the vehicle's heading at `t0` (the paper's convention).
* `road`: the estimated lane direction at the vehicle's position at `t0`, so that `y` is the
  change of lateral offset and a lane change of one lane width reads `y` = one lane width,
  whatever the heading noise at the start.

Segment, evaluate, the report and predict all go through this module, so a point, a heading and
the reachable tube R(v0) are rotated the same way everywhere.
"""

from __future__ import annotations

import numpy as np
import polars as pl

FRAMES = ("road", "heading")
#: windows column: which frame a window's x, y are in
FRAME_COLUMN = "frame"
#: windows column: the vehicle's heading at t0 in the window frame (rad; 0 in the heading frame)
HEADING_COLUMN = "heading0"


def to_window(x: np.ndarray, y: np.ndarray, x0: np.ndarray, y0: np.ndarray,
              theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (x, y) into the frame with origin (x0, y0) and +x along `theta`.

    Broadcasts: (n, T+1) points against (n, 1) origins and angles, or any compatible shapes.
    """
    c, s = np.cos(theta), np.sin(theta)
    dx = np.asarray(x, dtype=np.float64) - x0
    dy = np.asarray(y, dtype=np.float64) - y0
    return c * dx + s * dy, -s * dx + c * dy


def to_world(u: np.ndarray, v: np.ndarray, x0: np.ndarray, y0: np.ndarray,
             theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of `to_window`: window-frame points back into the world frame."""
    c, s = np.cos(theta), np.sin(theta)
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    return x0 + c * u - s * v, y0 + s * u + c * v


def smoothing_points(seconds: float, dt: float, n_points: int) -> int:
    """The samples a `[segment] smooth` span of `seconds` covers (rounded down to an odd
    count, at most a window's `n_points`); below 3 there is nothing to smooth."""
    k = min(int(round(seconds / dt)) + 1 if seconds > 0 else 1, n_points)
    k -= 1 - k % 2
    return k if k >= 3 else 1


def smooth(u: np.ndarray, v: np.ndarray, points: int) -> tuple[np.ndarray, np.ndarray]:
    """Each window's points (rows of `u`, `v`) with the logging noise filtered out: a local
    quadratic (Savitzky-Golay) over `points` samples, fitted to the first and last samples at
    the ends, and the origin moved to the smoothed start so that every window starts at 0.

    White position noise makes each step's extreme an independent draw, so a held-out window
    leaves a tube of noisy training windows at some early step by centimetres far more often
    than 1 - alpha says (docs/segmentation.md, section 4); the motion itself, over a 5 s
    horizon, changes little within a second or two.
    """
    if points < 3:
        return u, v
    su, sv = (_savgol_quadratic(np.asarray(a, dtype=np.float64), points) for a in (u, v))
    return su - su[..., :1], sv - sv[..., :1]


def _savgol_quadratic(a: np.ndarray, points: int) -> np.ndarray:
    """scipy's `savgol_filter(a, points, 2, axis=-1, mode="interp")` in numpy (equal to 1e-14
    of the values): importing scipy.signal cost ers segment and ers predict 1.5 s of CPU, more
    than smoothing a fleet's windows. Row i of the hat matrix H of a quadratic least-squares
    fit over `points` samples gives the fitted value at sample i: the middle row slides over
    the interior, the first and last half-windows take their rows of the end windows' fits."""
    from numpy.lib.stride_tricks import sliding_window_view

    t = np.arange(points, dtype=np.float64) - points // 2
    basis = np.stack([np.ones_like(t), t, t * t], axis=1)
    hat = basis @ np.linalg.solve(basis.T @ basis, basis.T)
    h, n = points // 2, a.shape[-1]
    out = np.empty_like(a)
    out[..., h:n - h] = sliding_window_view(a, points, axis=-1) @ hat[h]
    out[..., :h] = a[..., :points] @ hat[:h].T
    out[..., n - h:] = a[..., n - points:] @ hat[h + 1:].T
    return out


def angle_in_window(angle: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """A world-frame angle (a heading) in the window frame, wrapped into (-pi, pi]."""
    d = np.asarray(angle, dtype=np.float64) - theta
    return np.arctan2(np.sin(d), np.cos(d))


def start_headings(windows: pl.DataFrame) -> np.ndarray:
    """Each window's heading at t0 in its own frame (0 for windows written before the column
    existed, which are all in the heading frame)."""
    if HEADING_COLUMN not in windows.columns:
        return np.zeros(windows.height)
    return windows[HEADING_COLUMN].fill_null(0.0).to_numpy().astype(np.float64)


def x_label(windows: pl.DataFrame | None) -> str:
    """An axis label for the windows' x, saying which frame they are in."""
    frames = set() if windows is None or FRAME_COLUMN not in windows.columns else \
        set(windows[FRAME_COLUMN].drop_nulls().unique().to_list())
    if frames == {"road"}:
        return "x (m, along the lane at the start)"
    if frames == {"road", "heading"}:
        return "x (m, along the lane or the heading at the start)"
    return "x (m, along the start heading)"
