"""Promises about new trajectories: split-conformal inflation of a tube and scenario bounds.

alpha in the ERS problem is a fraction of the *training* trajectories; nothing in the solve says
how often a new trajectory will stay inside. Two complementary answers live here.

*Split conformal.* Fit the tube on one part of the training windows, score every trajectory of a
disjoint calibration part by how far (in per-step scale units) the tube must grow to contain it,
and inflate the tube by the ceil((n+1) alpha)-th smallest score. If calibration and future
trajectories are exchangeable, P(new trajectory inside) >= alpha (Vovk et al. 2005; Lei et al.
2018, "Distribution-free predictive inference for regression", JASA, Thm 2.2 for the split form).

Windows of one driver are not exchangeable with a new driver's: they share the driver's speed
and habits. Passing `groups` (the driver of each calibration window) makes the driver the
exchangeable unit instead: each of the K calibration drivers carries weight 1/(K+1), spread over
its windows, and the unseen new driver the remaining 1/(K+1) at +inf (the hierarchical conformal
quantile of Lee, Barber & Willett 2023, "Distribution-free inference with hierarchical data").
Then a window drawn at random from a new driver's windows is inside with probability >= alpha
whenever the drivers are exchangeable, however dependent one driver's windows are; the price is
that no finite inflation promises more than K/(K+1).

*Scenario theory.* For a tube fitted on N samples with k discarded and s support trajectories,
the wait-and-judge bound of Campi & Garatti (2018, "Wait-and-judge scenario optimization", Math.
Programming 167:155-189, Thm. 1) with complexity k + s gives the violation probability epsilon
that holds with confidence 1 - beta. The docs (docs/calibration.md) state both assumptions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipelines.errors import UsageError

SCALE_FLOOR = 0.05  # metres; keeps the score finite where the tube has zero width (t = 0)
TOUCH_TOLERANCE = 1e-9  # metres; a kept trajectory this close to a bound supports it


@dataclass(frozen=True)
class Calibration:
    """A conformally inflated tube and what it was calibrated on."""

    lower: np.ndarray  # (T+1, 2)
    upper: np.ndarray  # (T+1, 2)
    quantile: float  # inflation in scale units (may be negative: the tube shrinks)
    n_cal: int
    coverage: float  # the coverage promised: alpha, or n/(n+1) (K/(K+1) drivers) when capped


def score_scale(lower: np.ndarray, upper: np.ndarray, floor: float = SCALE_FLOOR) -> np.ndarray:
    """Per-step, per-coordinate unit of the score: the tube's half-width plus a floor.

    Growing every box by the same multiple of its own half-width keeps scores comparable along
    the horizon: a metre at t = 0.5 s (a narrow box) weighs more than a metre at t = 5 s.
    """
    return 0.5 * (upper - lower) + floor


def conformity_scores(X: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                      scale: np.ndarray) -> np.ndarray:
    """For each trajectory, the smallest q with lower - q*scale <= x <= upper + q*scale at
    every step after the start.

    Every window starts at its own origin (docs/segmentation.md), where the tube is the one
    point they all hold: scored there, every trajectory would score at least 0, and a tube that
    holds more than alpha of the calibration windows could never shrink to alpha. The start box
    is kept as fitted instead (`calibrate`).
    """
    first = 1 if X.shape[1] > 1 else 0
    excess = np.maximum(lower[None, first:] - X[:, first:],
                        X[:, first:] - upper[None, first:]) / scale[None, first:]
    return excess.reshape(len(X), -1).max(axis=1)


def conformal_rank(n: int, alpha: float) -> int:
    """r = ceil((n+1) alpha): the r-th smallest of n scores covers a new one w.p. >= r/(n+1)."""
    if n == 0:
        raise UsageError("conformal calibration needs at least one calibration trajectory")
    return math.ceil((n + 1) * alpha - 1e-9)


def conformal_threshold(scores: np.ndarray, alpha: float, groups=None, cap: bool = False
                        ) -> tuple[float, float]:
    """(q, promise): the inflation that holds a new trajectory w.p. >= promise.

    Window unit (`groups` None): q is the ceil((n+1) alpha)-th smallest score. Driver unit: q is
    the alpha-quantile of the scores weighted 1/((K+1) n_k) for the n_k windows of each of the K
    drivers, with the missing mass 1/(K+1) at +inf. When alpha is out of reach (fewer than
    ceil(1/(1-alpha)) - 1 windows, or alpha > K/(K+1) drivers) q is +inf, or with `cap` the
    largest score, whose promise n/(n+1) or K/(K+1) is returned instead of alpha.
    """
    scores = np.asarray(scores, dtype=np.float64)
    n = len(scores)
    if n == 0:
        raise UsageError("conformal calibration needs at least one calibration trajectory")
    order = np.argsort(scores, kind="stable")
    if groups is None:
        rank = conformal_rank(n, alpha)
        if rank <= n:
            return float(scores[order[rank - 1]]), alpha
        return (float(scores[order[-1]]), n / (n + 1)) if cap else (math.inf, alpha)
    _, codes, counts = np.unique(np.asarray(groups), return_inverse=True, return_counts=True)
    if len(codes) != n:
        raise UsageError(f"{len(codes)} groups for {n} calibration scores")
    k = len(counts)
    weight = 1.0 / ((k + 1) * counts[codes])
    reach = np.cumsum(weight[order])
    hit = np.flatnonzero(reach >= alpha - 1e-12)
    if hit.size:
        return float(scores[order[hit[0]]]), alpha
    return (float(scores[order[-1]]), k / (k + 1)) if cap else (math.inf, alpha)


def calibrate(X_cal: np.ndarray, lower: np.ndarray, upper: np.ndarray, alpha: float,
              floor: float = SCALE_FLOOR, cap: bool = False, groups=None) -> Calibration:
    """Inflate (or shrink) the tube so that it holds a new trajectory with probability >= alpha.

    `groups` (one driver id per calibration trajectory) makes the promise one about a random
    window of a new driver (see the module docstring). When no finite inflation promises alpha
    the tube becomes the whole plane, or, with `cap`, grows to the largest score and promises
    only what that score can (recorded in `coverage`). A shrink is capped at the tube's centre
    line, step by step, so that boxes never invert; the start box stays as fitted (the
    windows' common origin, see `conformity_scores`). A trajectory scoring at most q is inside
    either way, so the promise holds for shrunk tubes too.
    """
    scale = score_scale(lower, upper, floor)
    scores = conformity_scores(np.asarray(X_cal, dtype=np.float64), lower, upper, scale)
    q, promise = conformal_threshold(scores, alpha, groups, cap)
    if math.isinf(q):
        return Calibration(np.full_like(lower, -np.inf), np.full_like(upper, np.inf), math.inf,
                           len(scores), alpha)
    centre = 0.5 * (lower + upper)
    lo, hi = np.minimum(lower - q * scale, centre), np.maximum(upper + q * scale, centre)
    if len(lo) > 1:
        lo[0], hi[0] = lower[0], upper[0]
    return Calibration(lo, hi, q, len(scores), min(alpha, promise))


def support_count(X_kept: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                  tol: float = TOUCH_TOLERANCE) -> int:
    """Kept trajectories that attain some bound of the tube after t = 0 (its support)."""
    X = np.asarray(X_kept)[:, 1:]
    touch = (np.abs(X - lower[None, 1:]) <= tol) | (np.abs(X - upper[None, 1:]) <= tol)
    return int(touch.reshape(len(X), -1).any(axis=1).sum())


def violation_bound(n: int, complexity: int, beta: float = 1e-3) -> float:
    """epsilon(k) of wait-and-judge: P(violation > epsilon(k)) <= beta for complexity k of n.

    epsilon(k) = 1 - t(k), t(k) the root in (0, 1) of
    (beta / n) * sum_{m=k}^{n-1} C(m, k) t^(m-k) = C(n, k) t^(n-k); epsilon(n) = 1.
    """
    if not 0.0 < beta < 1.0:
        raise UsageError(f"beta must be in (0, 1), got {beta}")
    if n <= 0 or complexity < 0:
        raise UsageError(f"need n > 0 and complexity >= 0, got n={n}, complexity={complexity}")
    k = int(complexity)
    if k >= n:
        return 1.0
    m = np.arange(k, n)
    log_c_mk = _log_binomial(m, k)
    log_c_nk = _log_binomial(np.array([n]), k)[0]
    log_lead = math.log(beta / n)

    def f(log_t: float) -> float:
        a = log_c_mk + (m - k) * log_t
        top = a.max()
        return log_lead + top + math.log(np.exp(a - top).sum()) - (log_c_nk + (n - k) * log_t)

    # f -> +inf as t -> 0 and f(1) = log(beta (n-k) / (n (k+1))) < 0: one root in between.
    hi = 0.0
    lo = -1.0
    while f(lo) < 0:
        lo *= 2.0
    log_t = _bisect(f, lo, hi, xtol=1e-14, rtol=1e-12)
    return float(-math.expm1(log_t))


# numpy and the standard library rather than scipy.special and scipy.optimize: importing
# scipy.optimize was half of `ers fit`'s start-up (0.6-1 s of CPU) for one root per set


def _log_binomial(m: np.ndarray, k: int) -> np.ndarray:
    """log C(m, k) for each m >= k (scipy.special.gammaln's values, to an ulp or two)."""
    lgamma = math.lgamma
    return np.fromiter((lgamma(x + 1) - lgamma(k + 1) - lgamma(x - k + 1) for x in m.tolist()),
                       dtype=np.float64, count=len(m))


def _bisect(f, lo: float, hi: float, xtol: float, rtol: float) -> float:
    """The root of `f` in [lo, hi] (f(lo) >= 0 > f(hi)) within xtol + rtol |root|, as
    scipy.optimize.brentq promises: a bisection, some fifty evaluations of f."""
    while hi - lo > xtol + rtol * min(abs(lo), abs(hi)):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if f(mid) >= 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
