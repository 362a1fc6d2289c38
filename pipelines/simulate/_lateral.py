"""Minimum-jerk (quintic) lateral segments with arbitrary start state, for a batch at once.

A segment moves from lateral position/velocity/acceleration (y0, v0, a0) to rest at y1 over
duration D. Starting from the current state keeps the path smooth when a maneuver is cut short
(an aborted lane change turns back without a kink).
"""

from __future__ import annotations

import numpy as np


def coefficients(y0, v0, a0, y1, duration):
    """Coefficients c0..c5 (last axis) of p(tau), tau in [0, 1], for the boundary conditions."""
    c0 = y0
    c1 = v0 * duration
    c2 = 0.5 * a0 * duration**2
    r0 = y1 - c0 - c1 - c2
    r1 = -c1 - 2.0 * c2
    r2 = -2.0 * c2
    c3 = 10.0 * r0 - 4.0 * r1 + 0.5 * r2
    c4 = -15.0 * r0 + 7.0 * r1 - r2
    c5 = 6.0 * r0 - 3.0 * r1 + 0.5 * r2
    return np.stack([c0, c1, c2, c3, c4, c5], axis=-1)


def evaluate(coef, t0, duration, t):
    """Position, velocity, acceleration at time `t`; constant at the end point after the segment."""
    tau = np.clip((t - t0) / duration, 0.0, 1.0)
    c0, c1, c2, c3, c4, c5 = (coef[..., k] for k in range(6))
    y = c0 + tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5))))
    dy = c1 + tau * (2 * c2 + tau * (3 * c3 + tau * (4 * c4 + tau * 5 * c5)))
    ddy = 2 * c2 + tau * (6 * c3 + tau * (12 * c4 + tau * 20 * c5))
    running = (t - t0) < duration
    vel = np.where(running, dy / duration, 0.0)
    acc = np.where(running, ddy / duration**2, 0.0)
    return y, vel, acc, tau


def peak_offset(coef, origin):
    """Largest |p(tau) - origin| over the segment (sampled finely; used to bound aborts)."""
    tau = np.linspace(0.0, 1.0, 41)
    powers = tau[:, None] ** np.arange(6)[None, :]
    values = coef @ powers.T
    return np.abs(values - np.asarray(origin)[..., None]).max(axis=-1)
