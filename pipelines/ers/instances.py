"""Generated ERS instances for tests and benchmarks, shaped like the data the solver meets.

Lane keeping: smooth forward motion at a per-driver speed with slowly varying lateral drift
(correlated noise), plus a few outliers that swerve. Heavy-tailed: the same with Student-t
lateral amplitudes, so the tube's edges are held by a handful of extreme trajectories.
"""

from __future__ import annotations

import numpy as np


def _smooth_noise(rng: np.random.Generator, n: int, steps: int, scale: float,
                  corr: float = 0.9) -> np.ndarray:
    """AR(1) noise integrated once: smooth, like a driver's slowly wandering offset."""
    e = rng.standard_normal((n, steps)) * scale
    out = np.empty_like(e)
    acc = np.zeros(n)
    for t in range(steps):
        acc = corr * acc + e[:, t]
        out[:, t] = acc
    return np.cumsum(out, axis=1) * 0.1


def lane_keeping(n: int, steps: int = 50, *, dt: float = 0.1, outliers: float = 0.03,
                 seed: int = 0) -> np.ndarray:
    """(n, steps+1, 2) trajectories from the origin; a fraction `outliers` swerve away."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, steps + 1) * dt
    speed = rng.normal(25.0, 2.0, n)[:, None]
    accel = rng.normal(0.0, 0.4, n)[:, None]
    x = speed * t + 0.5 * accel * t**2 + _smooth_noise(rng, n, steps, 0.05)
    y = _smooth_noise(rng, n, steps, 0.08)
    n_out = round(outliers * n)
    if n_out:
        idx = rng.choice(n, n_out, replace=False)
        sign = rng.choice([-1.0, 1.0], n_out)[:, None]
        y[idx] += sign * rng.uniform(0.3, 1.0, (n_out, 1)) * t**2
    X = np.zeros((n, steps + 1, 2))
    X[:, 1:, 0] = x
    X[:, 1:, 1] = y
    return X


def heavy_tailed(n: int, steps: int = 50, *, dt: float = 0.1, df: float = 2.0,
                 seed: int = 0) -> np.ndarray:
    """Smooth trajectories whose lateral and longitudinal spreads follow a Student-t law."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, steps + 1) * dt
    speed = 20.0 + 2.0 * rng.standard_t(df, n)[:, None]
    lat = 0.3 * rng.standard_t(df, n)[:, None]
    x = speed * t + _smooth_noise(rng, n, steps, 0.05)
    y = lat * t**2 + _smooth_noise(rng, n, steps, 0.05)
    X = np.zeros((n, steps + 1, 2))
    X[:, 1:, 0] = x
    X[:, 1:, 1] = y
    return X
