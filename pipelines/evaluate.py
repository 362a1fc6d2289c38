"""Held-out evaluation of fitted sets: accuracy, precision, cumulative error, uniform baseline.

The paper validates an ERS as a predictor: does a held-out trajectory stay inside the tube of its
mode (accuracy), how much smaller is the tube than a generic physical reachable set (precision),
and how far outside does it stray (cumulative error). These numbers only mean something against
a baseline, so the same metrics are computed for tubes built from training subsets drawn
uniformly at random at the same alpha. Definitions, units and the reachable tube R(v0) are
written down in docs/metrics.md.

Everything is vectorised over windows; the baseline uses one random permutation per draw, whose
prefixes are uniform random subsets of every size at once, so its cost does not grow with the
number of alphas.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from pipelines import conditioning, config, contracts, outputs, window_frame
from pipelines.errors import InputError, UsageError
from pipelines.executor import Executor, tasks

log = logging.getLogger("ers")

SOURCES = contracts.MODE_SOURCES  # ("oracle", "predicted", "predicted_set")
#: joins the scored modes of a hull's name (`used_mode` of a `predicted_set` window)
HULL_JOIN = "+"
_CHUNK = 4096  # windows per block: keeps the (chunk, T+1, 2) temporaries in cache
TASK_ROWS = 50_000  # windows per executor task: enough work to outweigh shipping them
# The baseline curve is also evaluated on a dense alpha grid, so that an ERS can be compared
# with the baseline at equal precision (the trade-off reading of the paper's figure). The tiny
# first value keeps one trajectory: a zero-width tube, precision 1. Below 1 % the grid is
# geometric, so that even with thousands of training windows the few-trajectory tubes (where
# precision climbs fastest) are on it rather than interpolated across.
_DENSE_ALPHAS = np.concatenate([[1e-12], np.geomspace(1e-4, 0.01, 41), np.linspace(0.01, 1, 100)])


@dataclass(frozen=True)
class _Tube:
    mode: str
    alpha: float
    lower: np.ndarray  # (T+1, 2)
    upper: np.ndarray  # (T+1, 2)
    weights: tuple[float, float]
    dt: float
    n_train: int

    @property
    def size(self) -> float:
        w = np.asarray(self.weights)
        return float(self.dt * ((self.upper - self.lower) * w).sum())


# ---------------------------------------------------------------------------------------------
# the constant-speed reachable tube


def reachable_box(v0: np.ndarray, t: np.ndarray, lateral_acceleration: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Axis-aligned box of the positions reachable at time t at constant speed v0.

    The vehicle starts at the origin heading along +x and may steer with curvature at most
    k = a_lat / v0^2 (lateral acceleration v^2 k bounded by a_lat). After arc length s = v0 t its
    heading phi(sigma) obeys |phi(sigma)| <= k sigma, and each extreme is reached by turning at
    full curvature until the extreme heading is met, then holding it:

      x_max = s
      x_min = sin(k s) / k            if k s <= pi,  else -(s - pi / k)
      y_max = (1 - cos(k s)) / k      if k s <= pi/2, else 1/k + (s - pi / (2k))
      y_min = -y_max

    Returns (x_min, x_max, y_max), each of shape broadcast(v0[:, None], t[None, :]).
    """
    v = np.asarray(v0, dtype=np.float64)[:, None]
    t = np.asarray(t, dtype=np.float64)[None, :]
    s = v * t
    with np.errstate(divide="ignore", invalid="ignore"):
        k = lateral_acceleration / (v * v)
        ks = k * s
        x_turn = np.where(ks <= math.pi, np.sin(ks) / k, -(s - math.pi / k))
        y_turn = np.where(ks <= math.pi / 2, (1.0 - np.cos(ks)) / k, 1.0 / k + s - math.pi / (2 * k))
    # Straight-line limits where the curvature bound is zero (a_lat = 0) or the speed is zero.
    x_min = np.where(np.isfinite(x_turn), x_turn, s)
    y_max = np.where(np.isfinite(y_turn), y_turn, 0.0)
    x_min = np.where(s > 0, x_min, 0.0)
    y_max = np.where(s > 0, y_max, 0.0)
    x_max = np.broadcast_to(s, x_min.shape)
    return x_min, np.array(x_max), y_max


def reachable_support(beta: np.ndarray, v0: np.ndarray, t: np.ndarray,
                      lateral_acceleration: float) -> np.ndarray:
    """How far the constant-speed reachable set reaches in a direction `beta` (rad, relative to
    the start heading): its support function, shape broadcast(v0[:, None], t[None, :]).

    Pointwise, the heading that best serves direction beta is clip(beta, -k sigma, k sigma), a
    feasible heading profile, so h(beta) = integral of cos(max(|beta| - k sigma, 0)) over the
    arc: `(sin b - sin(b - k s)) / k` while `k s <= b`, else `sin b / k + s - b / k`.
    At beta = 0, pi/2, pi it gives the `reachable_box` extremes.
    """
    v = np.asarray(v0, dtype=np.float64)[:, None]
    t = np.asarray(t, dtype=np.float64)[None, :]
    b = np.abs(np.arctan2(np.sin(beta), np.cos(beta)))
    b = np.asarray(b, dtype=np.float64).reshape(-1, 1) if np.ndim(b) else b
    s = v * t
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        k = lateral_acceleration / (v * v)
        ks = k * s
        turn = np.where(ks <= b, (np.sin(b) - np.sin(b - ks)) / k, np.sin(b) / k + s - b / k)
    h = np.where(np.isfinite(turn), turn, s * np.cos(b))  # k = 0: straight ahead only
    return np.where(s > 0, h, 0.0)


def reachable_extent(v0: np.ndarray, t: np.ndarray, lateral_acceleration: float,
                     heading0: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x_min, x_max, y_min, y_max) of R(v0) in a window frame where the vehicle starts with
    heading `heading0` (rad, per window; 0 = the heading frame, where this is `reachable_box`).

    A road-frame window (docs/segmentation.md) starts with the vehicle's heading relative to
    the lane, so its reachable box is that of the rotated set, not of the unrotated one.
    """
    v = np.asarray(v0, dtype=np.float64)
    phi = np.zeros(v.shape[0]) if heading0 is None else np.asarray(heading0, dtype=np.float64)
    h = [reachable_support(beta - phi, v, t, lateral_acceleration)
         for beta in (0.0, math.pi, math.pi / 2, -math.pi / 2)]
    return -h[1], h[0], -h[3], h[2]


def reachable_size(v0: np.ndarray, steps: int, dt: float, lateral_acceleration: float,
                   weights: tuple[float, float] = (1.0, 1.0),
                   heading0: np.ndarray | None = None) -> np.ndarray:
    """size(R(v0)) per start speed, with the Riemann sum the solver uses for its tubes, in each
    window's frame (`heading0`: start heading in that frame, see `reachable_extent`)."""
    t = np.arange(steps) * dt
    v0 = np.asarray(v0, dtype=np.float64)
    out = np.empty(v0.shape[0])
    for start in range(0, v0.shape[0], _CHUNK):
        stop = start + _CHUNK
        if heading0 is None:
            x_min, x_max, y_max = reachable_box(v0[start:stop], t, lateral_acceleration)
            y_min = -y_max
        else:
            x_min, x_max, y_min, y_max = reachable_extent(v0[start:stop], t,
                                                          lateral_acceleration,
                                                          heading0[start:stop])
        out[start:stop] = dt * (weights[0] * (x_max - x_min).sum(axis=1)
                                + weights[1] * (y_max - y_min).sum(axis=1))
    return out


# ---------------------------------------------------------------------------------------------
# containment of trajectories in tubes


def containment(X: np.ndarray, lower: np.ndarray, upper: np.ndarray, tolerance: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per trajectory of X (n, T+1, 2) against one tube: inside, first exit step (-1 when
    inside), cumulative error. See `containment_many`."""
    ins, first, cum = containment_many(np.ascontiguousarray(X[..., 0]),
                                       np.ascontiguousarray(X[..., 1]),
                                       lower[None], upper[None], tolerance)
    return ins[0], first[0], cum[0]


def containment_many(Xx: np.ndarray, Xy: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                     tolerance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trajectories (x and y arrays, n x (T+1)) against A tubes (lower/upper A x (T+1) x 2).

    A step is inside when both coordinates lie in their interval widened by `tolerance`; the
    distance of a step that is inside counts as 0, so `inside` and `cumulative_error == 0`
    agree. Returns (inside, first_exit_step with -1 when inside, cumulative_error), each A x n.
    Windows are taken in blocks that stay in cache while every tube is checked.
    """
    n = Xx.shape[0]
    A = lower.shape[0]
    inside = np.empty((A, n), dtype=bool)
    first = np.empty((A, n), dtype=np.int64)
    cum = np.empty((A, n), dtype=np.float64)
    for start in range(0, n, _CHUNK):
        stop = min(n, start + _CHUNK)
        bx, by = Xx[start:stop], Xy[start:stop]
        for a in range(A):
            ex = np.maximum(lower[a, :, 0] - bx, bx - upper[a, :, 0])
            np.maximum(ex, 0.0, out=ex)
            ey = np.maximum(lower[a, :, 1] - by, by - upper[a, :, 1])
            np.maximum(ey, 0.0, out=ey)
            out = np.maximum(ex, ey) > tolerance
            ex *= ex
            ey *= ey
            ex += ey
            np.sqrt(ex, out=ex)
            ex *= out
            cum[a, start:stop] = ex.sum(axis=1)
            ins = ~out.any(axis=1)
            inside[a, start:stop] = ins
            first[a, start:stop] = np.where(ins, -1, out.argmax(axis=1))
    return inside, first, cum


# ---------------------------------------------------------------------------------------------
# the public entry point


def evaluate(windows: pl.DataFrame, sets: pl.DataFrame, **kw: Any
             ) -> tuple[pl.DataFrame, pl.DataFrame, dict[str, Any]]:
    """Score the sets on held-out windows; see `evaluate_sets` for the options.

    Sets that carry plain and calibrated rows side by side (`ers fit --calibrate both`) are
    scored group by group; every output row then names its group in a `calibration` column,
    and the summary's headline numbers are those of the plain sets.
    """
    if sets.height == 0:
        raise InputError("sets table has no rows: nothing to score (was `ers fit` given "
                         "training windows?)", file=kw.get("sets_source", "<sets>"))
    col = contracts.CALIBRATION_COLUMN
    if col not in sets.columns:
        return evaluate_sets(windows, sets, **kw)
    groups = sorted(sets[col].unique().to_list(), key=lambda c: (c != "none", c))
    outs = [evaluate_sets(windows, sets.filter(pl.col(col) == g), **kw,
                          warn_no_mode_sets=i == 0) for i, g in enumerate(groups)]
    metrics = pl.concat([m.with_columns(pl.lit(g).alias(col)) for g, (m, _, _) in
                         zip(groups, outs)], how="diagonal_relaxed")
    if "coverage_guarantee" in sets.columns:  # each calibrated set's promise beside its accuracy
        promise = sets.select("mode", "alpha", col, pl.col("coverage_guarantee").alias("promise"))
        metrics = metrics.join(promise, on=["mode", "alpha", col], how="left",
                               maintain_order="left")
    window_metrics = pl.concat([w.with_columns(pl.lit(g).alias(col)) for g, (_, w, _) in
                                zip(groups, outs)], how="diagonal_relaxed")
    summary = outs[0][2]
    for g, (_, _, part) in zip(groups[1:], outs[1:]):
        part.pop("baseline_curve", None)
        summary[f"{col}_{g}"] = part
    return metrics, window_metrics, summary


def evaluate_sets(windows: pl.DataFrame, sets: pl.DataFrame, *, model: Any = None,
                  split: str = "test",
             lateral_acceleration: float | None = None, baseline_draws: int | None = None,
             seed: int = 0, tolerance: float | None = None, baseline_windows: int | None = None,
             windows_source: str = "<windows>", sets_source: str = "<sets>", jobs: int = 1,
             executor: str = "local", scheduler: str | None = None,
             warn_no_mode_sets: bool = True
             ) -> tuple[pl.DataFrame, pl.DataFrame, dict[str, Any]]:
    """Score the sets on the `split` windows: metrics per (mode, alpha, mode_source).

    `oracle` rows score each window with the set of its labelled mode; `predicted` rows (only
    with a `model`) with the set of the mode `model.predict` gives at the window start, and
    `predicted_set` rows (a model with mode sets, `IntentModel.predict_mode_set`) with the hull
    of the sets of every mode in the window's conformal mode set. All are grouped by the
    labelled mode, as in the paper's per-mode table; `warn_no_mode_sets`: say when the model
    has no mode sets. Options left as None take their values from `[evaluate]` in
    configs/default.toml. `windows_source` / `sets_source`
    name the inputs in error messages. Containment is checked in chunks of windows by the
    executor (`jobs` local workers or Dask) when there are enough windows to be worth it.

    Returns `(metrics_df, window_metrics_df, summary)`, matching `contracts.METRICS` and
    `contracts.WINDOW_METRICS` (plus extra columns, see docs/metrics.md).
    """
    started = time.perf_counter()
    ex = Executor.of(executor, jobs, scheduler)
    conf = config.defaults()["evaluate"]
    a_lat = float(conf["lateral_acceleration"] if lateral_acceleration is None
                  else lateral_acceleration)
    draws = int(conf["baseline_draws"] if baseline_draws is None else baseline_draws)
    tol = float(conf["tolerance"] if tolerance is None else tolerance)
    cap = int(conf["baseline_windows"] if baseline_windows is None else baseline_windows)
    if a_lat < 0 or not math.isfinite(a_lat):
        raise UsageError(f"lateral_acceleration must be a finite number >= 0, got {a_lat}")
    if draws < 0:
        raise UsageError(f"baseline_draws must be >= 0, got {draws}")
    if tol < 0 or not math.isfinite(tol):
        raise UsageError(f"tolerance must be a finite number >= 0, got {tol}")
    if cap < 0:
        raise UsageError(f"baseline_windows must be >= 0 (0 = all), got {cap}")

    windows = contracts.modelled(contracts.validate(windows, contracts.WINDOWS, windows_source))
    sets = contracts.validate(sets, contracts.SETS, sets_source)
    if sets.height == 0:
        raise InputError("sets table holds no rows", file=sets_source)
    # Tubes per scored mode (mirrored ones reflected back), each window in tube coordinates.
    cond = conditioning.of_sets(sets, sets_source)
    tubes = _tubes(cond.scoring_sets(sets), sets_source, cond.scored_modes)
    first_tube = next(iter(tubes.values()))
    steps, dt = first_tube.lower.shape[0], first_tube.dt

    test = windows.filter(pl.col("split") == split).sort("window_id")
    if test.height == 0:
        raise InputError(f"no windows with split == {split!r} "
                         f"(splits present: {sorted(windows['split'].unique().to_list())})",
                         file=windows_source, column="split")
    v0 = test["v0"].to_numpy()
    X = cond.to_tube(_trajectories(test, steps, dt, windows_source), v0, dt, test,
                     windows_source)
    names = list(cond.scored_modes)  # tube codes index this list
    groups = list(contracts.MODES)  # rows of the paper's table: the labelled mode
    group_code = _codes(test["mode"], groups)
    true_code = _codes(pl.Series(cond.scored_mode(conditioning.intents(
        test, directed=cond.directed, source=windows_source)).astype(str)), names)
    set_modes = sorted({m for m, _ in tubes})
    set_groups = sorted({conditioning.base_mode(m) for m in set_modes})
    for mode in sorted(set(test["mode"].unique().to_list()) - set(set_groups)):
        log.warning("no set for mode %s: its %s windows are not scored", mode, split)

    assigned = {"oracle": true_code}
    member = None       # (n, len(names)): the scored modes in each window's predicted set
    if model is not None:
        pred = np.asarray(model.predict_intent(test) if cond.directed
                          else model.predict(test)).astype(str)
        if pred.shape != (test.height,):
            raise UsageError(f"intent model returned {pred.shape} predictions for "
                             f"{test.height} windows")
        pred = cond.scored_mode(pred).astype(str)
        unknown = sorted(set(np.unique(pred)) - set(names))
        if unknown:
            raise UsageError(f"intent model predicts unknown mode(s) {unknown}")
        assigned["predicted"] = _codes(pl.Series(pred), names)
        if getattr(model, "mode_set", None) is not None:
            member = _mode_sets(model, test, names, cond.directed)
        elif warn_no_mode_sets:
            log.warning("the intent model has no mode sets (trained before them): no "
                        "predicted_set rows; retrain it with `ers train` for them")
    hull_names: list[str] = []
    if member is not None:
        set_code, hull_names = _set_codes(member, names)
        assigned["predicted_set"] = set_code
        tubes_all = {**tubes, **_hull_tubes(tubes, hull_names, sets_source)}
    else:
        tubes_all = dict(tubes)
    names_all = names + hull_names  # codes of every source index this list
    # does each source's set hold the window's labelled (scored) mode
    agrees = {src: codes == true_code for src, codes in assigned.items()}
    if member is not None:
        agrees["predicted_set"] = member[np.arange(test.height), true_code]
    n_fitted: dict[tuple[str, float], int] = collections.Counter()  # windows behind a row
    for r in sets.iter_rows(named=True):
        n_fitted[(conditioning.base_mode(r["mode"]), float(r["alpha"]))] += \
            int(r["n_train"]) + int(r.get("n_cal") or 0)

    h0 = window_frame.start_headings(test)  # R(v0) in the windows' own frame
    r_size = {w: reachable_size(v0, steps, dt, a_lat, w, heading0=h0)
              for w in {t.weights for t in tubes.values()}}

    # Every (window, mode) pair some source needs, scored against all of the mode's alphas.
    results: dict[tuple[str, float], tuple[np.ndarray, ...]] = {}
    for mode in set_modes + hull_names:
        code = names_all.index(mode)
        need = np.zeros(test.height, dtype=bool)
        for src in assigned.values():
            need |= src == code
        keys = [k for k in tubes_all if k[0] == mode]
        if not need.any() or not keys:
            continue
        lo = np.stack([tubes_all[k].lower for k in keys])
        hi = np.stack([tubes_all[k].upper for k in keys])
        rows = np.flatnonzero(need)
        ins, first, cum = _containment(np.ascontiguousarray(X[rows, :, 0]),
                                       np.ascontiguousarray(X[rows, :, 1]), lo, hi, tol, ex)
        for i, key in enumerate(keys):
            full = (np.zeros(test.height, dtype=bool), np.full(test.height, -1, dtype=np.int64),
                    np.zeros(test.height))
            full[0][rows], full[1][rows], full[2][rows] = ins[i], first[i], cum[i]
            rs = r_size[tubes_all[key].weights]
            with np.errstate(divide="ignore", invalid="ignore"):
                prec = np.where(rs > 0, 1.0 - tubes_all[key].size / rs, np.nan)
            results[key] = (*full, prec)

    parts: dict[str, list[np.ndarray]] = {k: [] for k in (
        "rows", "mode", "alpha", "source", "inside", "first", "cum", "prec", "used")}
    metric_rows = []
    for s_i, (source, src) in enumerate(assigned.items()):
        for group in set_groups:
            rows = np.flatnonzero(group_code == groups.index(group))
            if rows.size == 0:
                continue
            used = src[rows]
            for alpha in sorted({a for m, a in tubes if conditioning.base_mode(m) == group}):
                missing = sorted({names_all[c] for c in np.unique(used)
                                  if (names_all[c], alpha) not in tubes_all})
                if missing:
                    count = int((used == names_all.index(missing[0])).sum())
                    raise InputError(
                        f"sets hold no tube for mode {missing[0]} at alpha {alpha:g}, which the "
                        f"intent model predicts for {count} {group} windows",
                        file=sets_source, column="mode")
                cols = [np.empty(rows.size, dtype=d) for d in (bool, np.int64, float, float)]
                size = np.empty(rows.size)
                for c in np.unique(used):
                    sel = used == c
                    r = results[(names_all[c], alpha)]
                    for out, res in zip(cols, r):
                        out[sel] = res[rows[sel]]
                    size[sel] = tubes_all[(names_all[c], alpha)].size
                ins, first, cum, prec = cols
                for k, v in (("rows", rows), ("inside", ins), ("first", first), ("cum", cum),
                             ("prec", prec), ("used", used)):
                    parts[k].append(v)
                parts["mode"].append(np.full(rows.size, groups.index(group), dtype=np.int64))
                parts["alpha"].append(np.full(rows.size, alpha))
                parts["source"].append(np.full(rows.size, s_i, dtype=np.int64))
                valid = np.isfinite(prec)
                metric_rows.append({
                    "mode": group, "alpha": alpha, "mode_source": source,
                    "n_test": int(rows.size), "accuracy": float(ins.mean()),
                    "precision": float(prec[valid].mean()) if valid.any() else None,
                    "cumulative_error": float(cum.mean()),
                    "n_train": n_fitted[(group, alpha)],
                    "set_size": float(size.mean()),
                    "mode_agreement": float(agrees[source][rows].mean()),
                    **cond.columns(),
                })

    if not metric_rows:
        raise InputError(f"no {split} window has a mode the sets cover ({', '.join(set_groups)})",
                         file=windows_source, column="mode")
    metrics = pl.DataFrame(metric_rows, schema_overrides={"precision": pl.Float64})
    # a set's hull: the hull of its modes' random tubes of each draw
    hull_members = {len(names) + i: [names.index(m) for m in h.split(HULL_JOIN)]
                    for i, h in enumerate(hull_names)}
    base = _baseline(windows, X, assigned, group_code, tubes, r_size, names, cond, draws, seed,
                     tol, cap, windows_source, hulls=hull_members)
    metrics = _attach_baseline(metrics, base)
    metrics = contracts.validate(metrics, contracts.METRICS).sort(list(contracts.METRICS.sort_by))
    window_metrics = _window_frame(test["window_id"], parts, list(assigned), groups, names_all)
    summary = _summary(metrics, split, draws, a_lat, tol, time.perf_counter() - started)
    summary.update(baseline_windows=cap, seed=seed, baseline_curve=_curve(base))
    return metrics, window_metrics, summary


def _containment(Xx, Xy, lo, hi, tol, ex: Executor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`containment_many`, in row chunks spread over the executor; every figure is per row,
    so the result does not depend on the chunking."""
    n = Xx.shape[0]
    if not ex.parallel or n <= TASK_ROWS:
        return containment_many(Xx, Xy, lo, hi, tol)
    starts = range(0, n, TASK_ROWS)
    found: list = [None] * len(starts)
    work = [(Xx[a:a + TASK_ROWS], Xy[a:a + TASK_ROWS], lo, hi, tol) for a in starts]
    for outcome in tasks(containment_many, work, ex):
        found[outcome.index] = outcome.unwrap(f"evaluate windows {starts[outcome.index]}..")
    return tuple(np.concatenate([f[i] for f in found], axis=1) for i in range(3))


def _codes(series: pl.Series, names: list[str]) -> np.ndarray:
    return series.cast(pl.Enum(names)).to_physical().to_numpy().astype(np.int64)


def _mode_sets(model: Any, test: pl.DataFrame, names: list[str], directed: bool
               ) -> np.ndarray:
    """(n, len(names)) membership of the scored modes in each test window's mode set (pooled
    sets: `lane_keep`, `lane_change`; directed: the change on its predicted side)."""
    modes, got = model.predict_mode_set(test, directed=directed)
    got = np.asarray(got, dtype=bool)
    if got.shape != (test.height, len(modes)):
        raise UsageError(f"intent model returned mode sets of shape {got.shape} for "
                         f"{test.height} windows")
    unknown = sorted(set(modes) - set(names))
    if unknown:
        raise UsageError(f"intent model's mode sets hold unknown mode(s) {unknown}")
    member = np.zeros((test.height, len(names)), dtype=bool)
    for j, m in enumerate(modes):
        member[:, names.index(m)] = got[:, j]
    if not member.any(axis=1).all():
        raise UsageError("intent model returned an empty mode set")
    return member


def _set_codes(member: np.ndarray, names: list[str]) -> tuple[np.ndarray, list[str]]:
    """Each window's set as a code into `names` + the hulls' names: a one-mode set is its
    mode's code, a larger one a hull named by its modes in `names` order, joined by
    `HULL_JOIN` (`lane_keep+lane_change_left`)."""
    bits = member.astype(np.int64) @ (1 << np.arange(member.shape[1], dtype=np.int64))
    code = np.empty(member.shape[0], dtype=np.int64)
    hulls: list[str] = []
    for b in np.unique(bits):
        modes = [j for j in range(member.shape[1]) if b >> j & 1]
        if len(modes) == 1:
            code[bits == b] = modes[0]
        else:
            hulls.append(HULL_JOIN.join(names[j] for j in modes))
            code[bits == b] = len(names) + len(hulls) - 1
    return code, hulls


def hull(parts: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    """The hull of tubes (each with `lower`, `upper` (T+1, 2) in one tube coordinate
    system): per step and coordinate the least lower and the greatest upper bound. It holds
    every trajectory any of them holds, and is itself a tube."""
    return (np.minimum.reduce([p.lower for p in parts]),
            np.maximum.reduce([p.upper for p in parts]))


def _hull_tubes(tubes: dict[tuple[str, float], _Tube], hull_names: list[str],
                source: str = "<sets>") -> dict[tuple[str, float], _Tube]:
    """The hull tube of each hull name at every alpha all its modes have a tube at."""
    out = {}
    for name in hull_names:
        modes = name.split(HULL_JOIN)
        alphas = set.intersection(*({a for m, a in tubes if m == mode} for mode in modes))
        for alpha in sorted(alphas, reverse=True):
            parts = [tubes[(m, alpha)] for m in modes]
            if len({p.weights for p in parts}) != 1:
                raise InputError(f"sets weigh modes {', '.join(modes)} differently at alpha "
                                 f"{alpha:g}: their hull has no one size", file=source,
                                 column="weights_x")
            lower, upper = hull(parts)
            out[(name, alpha)] = _Tube(name, alpha, lower, upper, parts[0].weights,
                                       parts[0].dt, sum(p.n_train for p in parts))
    return out


def _window_frame(ids: pl.Series, parts: dict[str, list[np.ndarray]], sources: list[str],
                  groups: list[str], names: list[str]) -> pl.DataFrame:
    """The per-window table, built in contract order (source, mode, alpha, window_id)."""
    cat = {k: np.concatenate(v) if v else np.empty(0) for k, v in parts.items()}
    first = pl.Series("first_exit_step", cat["first"].astype(np.int64))
    df = pl.DataFrame({
        "window_id": ids.gather(cat["rows"].astype(np.int64)),
        "mode": pl.Series(groups).gather(cat["mode"].astype(np.int64)),
        "alpha": cat["alpha"].astype(np.float64),
        "mode_source": pl.Series(sources).gather(cat["source"].astype(np.int64)),
        "inside": cat["inside"].astype(bool),
        "first_exit_step": first,
        "cumulative_error": cat["cum"].astype(np.float64),
        "precision": cat["prec"].astype(np.float64),
        "used_mode": pl.Series(names).gather(cat["used"].astype(np.int64)),
    }).with_columns(pl.when(first >= 0).then(first).otherwise(None).alias("first_exit_step"))
    return df  # already in contract order: sources, then sorted modes, alphas, window ids


def write_evaluation(out_dir: str | Path | outputs.Output, metrics: pl.DataFrame,
                     window_metrics: pl.DataFrame, summary: dict[str, Any] | None = None, *,
                     force: bool = False) -> Path:
    """Write `OUT/metrics.parquet` and `OUT/windows.parquet` together (`outputs`: one swap, our
    files only); returns the former. `out_dir` may be a folder the caller already claimed.

    With `summary` (from `evaluate`), the settings go into the Parquet key-value metadata as
    `ers.<name>`, so the numbers carry how they were made, and the baseline on its dense alpha
    grid goes to `OUT/baseline.parquet` (the report draws the trade-off baseline from it).
    """
    meta = None
    out = out_dir.dest if isinstance(out_dir, outputs.Output) else Path(out_dir)
    with outputs.target(out_dir, "evaluate", force=force) as target, target.update() as stage:
        if summary is not None:
            meta = {f"ers.{k}": str(summary[k]) for k in _SETTINGS if k in summary}
            curve = pl.DataFrame(summary.get("baseline_curve") or [], schema=BASELINE_CURVE)
            contracts.write_parquet_atomic(curve, stage / "baseline.parquet", metadata=meta)
        contracts.write_table(window_metrics, stage / "windows.parquet",
                              contracts.WINDOW_METRICS, metadata=meta)
        contracts.write_table(metrics, stage / "metrics.parquet", contracts.METRICS,
                              metadata=meta)
    return out / "metrics.parquet"


_SETTINGS = ("split", "lateral_acceleration", "baseline_draws", "baseline_windows", "tolerance",
             "seed")


# ---------------------------------------------------------------------------------------------
# inputs


def _tubes(sets: pl.DataFrame, source: str, modes: tuple[str, ...] = contracts.MODES
           ) -> dict[tuple[str, float], _Tube]:
    has_w = "weights_x" in sets.columns and "weights_y" in sets.columns
    lengths = set()
    dts = set()
    tubes = {}
    for i, row in enumerate(sets.iter_rows(named=True)):
        arrs = []
        for name in ("lower_x", "upper_x", "lower_y", "upper_y"):
            vals = row[name]
            if vals is None or any(v is None for v in vals):
                raise InputError("tube bound is null", file=source, row=i, column=name)
            arrs.append(np.asarray(vals, dtype=np.float64))
        if len({a.size for a in arrs}) != 1:
            raise InputError("tube bounds differ in length", file=source, row=i, column="upper_x")
        lower = np.stack([arrs[0], arrs[2]], axis=1)
        upper = np.stack([arrs[1], arrs[3]], axis=1)
        if not (np.isfinite(lower).all() and np.isfinite(upper).all()):
            raise InputError("tube bound holds NaN or infinity", file=source, row=i,
                             column="lower_x")
        if (lower > upper).any():
            raise InputError("a lower bound exceeds its upper bound", file=source, row=i,
                             column="lower_x")
        w = (float(row["weights_x"]), float(row["weights_y"])) if has_w else (1.0, 1.0)
        key = (row["mode"], float(row["alpha"]))
        if key[0] not in modes:
            raise InputError(f"unknown mode {key[0]!r}; expected one of "
                             f"{', '.join(modes)}", file=source, row=i, column="mode")
        if key in tubes:
            raise InputError(f"two sets for mode {key[0]} at alpha {key[1]:g}", file=source,
                             row=i, column="alpha")
        lengths.add(lower.shape[0])
        dts.add(round(float(row["dt"]), 9))
        # a calibrated set drew on n_train fitting plus n_cal calibration windows
        tubes[key] = _Tube(key[0], key[1], lower, upper, w, float(row["dt"]),
                           int(row["n_train"]) + int(row.get("n_cal") or 0))
    if len(lengths) > 1 or len(dts) > 1:
        raise InputError(f"sets mix horizons (lengths {sorted(lengths)}, dt {sorted(dts)}); "
                         "evaluate one horizon at a time", file=source, column="dt")
    return dict(sorted(tubes.items(), key=lambda kv: (kv[0][0], -kv[0][1])))


def _trajectories(df: pl.DataFrame, steps: int, dt: float, source: str) -> np.ndarray:
    """The windows' x, y lists as an (n, steps, 2) array, refusing any that do not fit the sets."""
    bad_dt = (df["dt"] - dt).abs() > 1e-9
    if bad_dt.any():
        row = int(bad_dt.arg_true()[0])
        raise InputError(f"window step {df['dt'][row]:g} s differs from the sets' {dt:g} s",
                         file=source, row=row, column="dt")
    cols = []
    for name in ("x", "y"):
        lens = df[name].list.len()
        bad = lens != steps
        if bad.any():
            row = int(bad.arg_true()[0])
            raise InputError(f"window has {lens[row]} points, the sets have {steps}",
                             file=source, row=row, column=name)
        flat = df[name].explode().to_numpy().astype(np.float64, copy=False)
        arr = flat.reshape(df.height, steps)
        nonfinite = ~np.isfinite(arr).all(axis=1)
        if nonfinite.any():
            raise InputError("window holds null, NaN or infinite positions", file=source,
                             row=int(np.argmax(nonfinite)), column=name)
        cols.append(arr)
    return np.stack(cols, axis=2)


# ---------------------------------------------------------------------------------------------
# the uniform baseline


def _n_keep(alpha: np.ndarray, n: int) -> np.ndarray:
    return np.clip(np.ceil(alpha * n - 1e-9).astype(np.int64), 1, n)


def _baseline(windows, X, assigned, group_code, tubes, r_size, names, cond, draws, seed, tol,
              cap, source, hulls: dict[int, list[int]] | None = None):
    """Mean and std over `draws` of the metrics of tubes over uniformly random training subsets.

    Per mode and draw, one random permutation of the mode's training trajectories; the subset
    at alpha is its first ceil(alpha n) members. A test window lies inside the prefix tube of
    length k iff, at every coordinate, some member at or below its value (+tol) and some member
    at or above it (-tol) are among the first k. Over the coordinate's sorted training values
    the earliest such member is a prefix (suffix) minimum of permutation ranks, a table built
    once per draw; each window then needs one look-up per coordinate and draw, whatever the
    number of alphas. With `cap` > 0, at most `cap` windows per labelled mode (a seeded
    sample) enter the baseline.

    The training subsets are drawn from the windows each tube was fitted on, in its
    coordinates (`conditioning`: a mirrored tube's left and right tubes share one draw).
    Rows are grouped by labelled mode (`group_code`, codes into contracts.MODES).

    `hulls` maps a source's code past `names` to the codes of the modes whose hull it is (a
    `predicted_set` window's set, `_hull_baseline`): such a window is scored in the hull of
    each member mode's random tube of the draw (the same permutations as the modes' own).

    Returns {(source, group): (grid, acc_mean, acc_std, prec_mean, prec_std)}; {} without draws.
    """
    if draws == 0:
        return {}
    group_names = list(contracts.MODES)
    set_modes = sorted({m for m, _ in tubes})
    groups = [g for g in range(len(group_names)) if (group_code == g).any()
              and any(conditioning.base_mode(m) == group_names[g] for m in set_modes)]
    in_base = np.zeros(group_code.size, dtype=bool)
    sampler = np.random.default_rng(np.random.SeedSequence([seed, 7919]))
    for g in groups:
        rows = np.flatnonzero(group_code == g)
        if cap and rows.size > cap:
            rows = np.sort(sampler.choice(rows, cap, replace=False))
        in_base[rows] = True
    grid = np.unique(np.concatenate([[a for _, a in tubes], _DENSE_ALPHAS]))
    flat_test = X.reshape(X.shape[0], -1)
    train = cond.fitting(windows.filter(pl.col("split") == "train"), source)
    acc = {(s, g): np.zeros((draws, grid.size)) for s in assigned for g in groups}
    psum = {(s, g): np.zeros((draws, grid.size)) for s in assigned for g in groups}
    usable = dict.fromkeys(acc, True)
    for mode in set_modes:
        code = names.index(mode)
        mode_tubes = [t for (m, _), t in tubes.items() if m == mode]
        weights, dt = mode_tubes[0].weights, mode_tubes[0].dt
        need = np.zeros(group_code.size, dtype=bool)
        for src in assigned.values():
            need |= (src == code) & in_base
        if not need.any():
            continue
        rows_tr = train.filter(pl.col("mode") == cond.fitted_mode(mode))
        if rows_tr.height == 0:
            log.warning("no training windows of mode %s: no uniform baseline through it", mode)
            for key in acc:
                if ((assigned[key[0]] == code) & (group_code == key[1]) & in_base).any():
                    usable[key] = False
            continue
        if rows_tr.height != mode_tubes[0].n_train:
            log.warning("mode %s: the windows hold %d training windows, the sets say n_train=%d",
                        mode, rows_tr.height, mode_tubes[0].n_train)
        Xtr, order_t, rng = _draw_source(rows_tr, mode, cond, X.shape[1], dt, seed, source)
        n, C = Xtr.shape
        kgrid = _n_keep(grid, n) - 1  # prefix of length k -> index k - 1
        idx_need = np.flatnonzero(need)
        look = _side_lookup(np.take_along_axis(Xtr, order_t.T, axis=0),
                            np.ascontiguousarray(flat_test[idx_need].T), tol)
        wvec = np.tile(np.asarray(weights, dtype=np.float64), X.shape[1]) * dt
        members = {}
        for key in acc:
            sel = (assigned[key[0]][idx_need] == code) & (group_code[idx_need] == key[1])
            if sel.any():
                rs = r_size[weights][idx_need[sel]]
                members[key] = (np.flatnonzero(sel), float((1.0 / rs[rs > 0]).sum()))
        low = np.empty((C, n + 1), dtype=np.int32)
        high = np.empty((C, n + 1), dtype=np.int32)
        low[:, 0] = n
        high[:, n] = n
        comb = np.zeros(C * (n + 1) + 1, dtype=np.int32)  # last slot: 0, for looked-aside cells
        for d in range(draws):
            perm = rng.permutation(n)
            rank = np.empty(n, dtype=np.int32)
            rank[perm] = np.arange(n, dtype=np.int32)
            rs_sorted = rank[order_t]  # (C, n): rank of the i-th smallest value per coordinate
            np.minimum.accumulate(rs_sorted, axis=1, out=low[:, 1:])
            high[:, :n] = np.minimum.accumulate(rs_sorted[:, ::-1], axis=1)[:, ::-1]
            np.maximum(low, high, out=comb[:-1].reshape(C, n + 1))
            need_rank = comb.take(look.index).max(axis=0)
            if look.cells.size:
                ties = np.maximum(low.ravel().take(look.low), high.ravel().take(look.high))
                np.maximum.at(need_rank, look.cells, ties)
            Xp = Xtr[perm]
            sizes = (np.maximum.accumulate(Xp, axis=0) - np.minimum.accumulate(Xp, axis=0)) @ wvec
            for key, (pos, inv_r) in members.items():
                counts = np.bincount(need_rank[pos], minlength=n + 1).cumsum()
                acc[key][d] += counts[kgrid]
                psum[key][d] += sizes[kgrid] * inv_r
    for h, member_codes in (hulls or {}).items():
        _hull_baseline(h, member_codes, assigned, group_code, in_base, train, tubes, names, cond,
                       X.shape[1], flat_test, grid, r_size, draws, seed, tol, source, acc, psum,
                       usable)
    out = {}
    ddof = 1 if draws > 1 else 0
    for key, inside_counts in acc.items():
        if not usable[key]:
            continue
        rows = (group_code == key[1]) & in_base
        group_w = next(t.weights for (m, _), t in tubes.items()
                       if conditioning.base_mode(m) == group_names[key[1]])
        n_valid = int((r_size[group_w][rows] > 0).sum())
        a = inside_counts / int(rows.sum())
        p = 1.0 - psum[key] / n_valid if n_valid else np.full_like(a, np.nan)
        out[(key[0], group_names[key[1]])] = (grid, a.mean(0), a.std(0, ddof=ddof), p.mean(0),
                                        p.std(0, ddof=ddof))
    return out


def _draw_source(rows_tr: pl.DataFrame, mode: str, cond: Any, steps: int, dt: float,
                 seed: int, source: str) -> tuple[np.ndarray, np.ndarray, np.random.Generator]:
    """A mode's training trajectories in its tube's coordinates, flat (n, C), their per-
    coordinate sort order (C, n), and the mode's draw sequence: one per fitted mode, so a
    mirrored pair, and a hull through either, shares its random subsets."""
    Xtr = _trajectories(rows_tr, steps, dt, source)
    if cond.reflected(mode):
        Xtr[:, :, 1] *= -1.0
    Xtr = Xtr.reshape(rows_tr.height, -1)
    order_t = np.ascontiguousarray(np.argsort(Xtr, axis=0, kind="stable").T)
    rng = np.random.default_rng(np.random.SeedSequence(
        [seed, cond.fitted_modes.index(cond.fitted_mode(mode))]))
    return Xtr, order_t, rng


def _hull_baseline(h, member_codes, assigned, group_code, in_base, train, tubes, names, cond,
                   steps, flat_test, grid, r_size, draws, seed, tol, source, acc, psum, usable):
    """The uniform baseline of the `predicted_set` windows whose set is the hull `h` of the
    modes `member_codes`, added into `acc` / `psum` (see `_baseline`).

    Per draw, each member mode's permutation (its own seeded sequence, so the draws are those
    of its single-mode rows) gives, per coordinate and side, the earliest rank of a member on
    that side; with k(alpha) that mode's prefix length, the side holds from the first grid
    alpha whose k exceeds that rank. The hull's side holds once either mode's does, the window
    once every side of every coordinate holds: one grid index per window and draw."""
    src = assigned.get("predicted_set")
    need = (src == h) & in_base
    if src is None or not need.any():
        return
    idx_need = np.flatnonzero(need)
    keys = [k for k in acc if k[0] == "predicted_set" and (group_code[idx_need] == k[1]).any()]
    V = np.ascontiguousarray(flat_test[idx_need].T)  # (C, J)
    first = next(t for (m, _), t in tubes.items() if m == names[member_codes[0]])
    weights, dt = first.weights, first.dt  # one for all members (`_hull_tubes` checks)
    preps = []
    for code in member_codes:
        mode = names[code]
        rows_tr = train.filter(pl.col("mode") == cond.fitted_mode(mode))
        if rows_tr.height == 0:  # said once by the single-mode pass
            for key in keys:
                usable[key] = False
            return
        Xtr, order_t, rng = _draw_source(rows_tr, mode, cond, steps, dt, seed, source)
        n, C = Xtr.shape
        sorted_vals = np.take_along_axis(Xtr, order_t.T, axis=0)
        a = np.stack([np.searchsorted(sorted_vals[:, c], V[c] + tol, side="right")
                      for c in range(C)])
        b = np.stack([np.searchsorted(sorted_vals[:, c], V[c] - tol, side="left")
                      for c in range(C)])
        kgrid = _n_keep(grid, n) - 1
        first_g = np.searchsorted(kgrid, np.arange(n + 1), side="left")  # rank -> grid index
        preps.append((Xtr, order_t, a, b, kgrid, first_g, rng, n))
    wvec = np.tile(np.asarray(weights, dtype=np.float64), steps) * dt
    members = {}
    for key in keys:
        pos = np.flatnonzero(group_code[idx_need] == key[1])
        rs = r_size[weights][idx_need[pos]]
        members[key] = (pos, float((1.0 / rs[rs > 0]).sum()))
    G = grid.size
    for d in range(draws):
        g_low, g_high, tops, bottoms = [], [], [], []
        for Xtr, order_t, a, b, kgrid, first_g, rng, n in preps:
            perm = rng.permutation(n)
            rank = np.empty(n, dtype=np.int64)
            rank[perm] = np.arange(n)
            rs_sorted = rank[order_t]
            low = np.empty((C, n + 1), dtype=np.int64)
            low[:, 0] = n
            np.minimum.accumulate(rs_sorted, axis=1, out=low[:, 1:])
            high = np.empty((C, n + 1), dtype=np.int64)
            high[:, n] = n
            high[:, :n] = np.minimum.accumulate(rs_sorted[:, ::-1], axis=1)[:, ::-1]
            g_low.append(first_g[np.take_along_axis(low, a, axis=1)])
            g_high.append(first_g[np.take_along_axis(high, b, axis=1)])
            Xp = Xtr[perm]
            tops.append(np.maximum.accumulate(Xp, axis=0)[kgrid])
            bottoms.append(np.minimum.accumulate(Xp, axis=0)[kgrid])
        need_g = np.maximum(np.minimum.reduce(g_low), np.minimum.reduce(g_high)).max(axis=0)
        sizes = (np.maximum.reduce(tops) - np.minimum.reduce(bottoms)) @ wvec  # (G,)
        for key, (pos, inv_r) in members.items():
            acc[key][d] += np.bincount(need_g[pos], minlength=G + 1).cumsum()[:G]
            psum[key][d] += sizes * inv_r


@dataclass(frozen=True)
class _Lookup:
    index: np.ndarray  # (C, J) flat index into the combined (C, n+1) table (+1 zero slot)
    cells: np.ndarray  # windows (positions in J) of cells whose two sides differ (ties)
    low: np.ndarray  # their flat index into the low-side table
    high: np.ndarray  # and into the high-side table


def _side_lookup(sorted_vals: np.ndarray, Vt: np.ndarray, tol: float) -> _Lookup:
    """Where each test value sits among the training values of its coordinate.

    Low side = training values <= v + tol (the first `a` sorted ones), high side = values
    >= v - tol (from sorted position `b` on). Without training values within tol of v, a == b
    and one combined table entry serves both sides; ties are looked up on the side.
    """
    n, C = sorted_vals.shape
    J = Vt.shape[1]
    a = np.empty((C, J), dtype=np.int64)
    b = np.empty((C, J), dtype=np.int64)
    for c in range(C):
        col = sorted_vals[:, c]
        a[c] = np.searchsorted(col, Vt[c] + tol, side="right")
        b[c] = np.searchsorted(col, Vt[c] - tol, side="left")
    offset = (np.arange(C, dtype=np.int64) * (n + 1))[:, None]
    tie = a != b
    # Both sides hold every training value: its earliest member is rank 0, never binding.
    tie_trivial = tie & (a == n) & (b == 0)
    side = tie & ~tie_trivial
    index = a + offset
    index[tie] = C * (n + 1)
    cs, js = np.nonzero(side)
    return _Lookup(index, js, a[cs, js] + cs * (n + 1), b[cs, js] + cs * (n + 1))


BASELINE_CURVE = {"mode": pl.String(), "mode_source": pl.String(), "alpha": pl.Float64(),
                  "accuracy": pl.Float64(), "accuracy_std": pl.Float64(),
                  "precision": pl.Float64(), "precision_std": pl.Float64()}


def _curve(base: dict) -> list[dict[str, Any]]:
    """The baseline on the dense alpha grid, as JSON-able rows (`METRICS/baseline.parquet`)."""
    rows = []
    for (source, mode), (grid, am, asd, pm, psd) in sorted(base.items()):
        for vals in zip(grid, am, asd, pm, psd):
            rows.append(dict(zip(BASELINE_CURVE, (mode, source, *(float(v) for v in vals)))))
    return rows


def _attach_baseline(metrics: pl.DataFrame, base: dict) -> pl.DataFrame:
    cols = {k: [] for k in ("baseline_accuracy", "baseline_accuracy_std", "baseline_precision",
                            "baseline_precision_std", "baseline_accuracy_at_precision")}
    for row in metrics.iter_rows(named=True):
        b = base.get((row["mode_source"], row["mode"]))
        if b is None:
            for v in cols.values():
                v.append(None)
            continue
        grid, am, asd, pm, psd = b
        i = int(np.argmin(np.abs(grid - row["alpha"])))
        cols["baseline_accuracy"].append(float(am[i]))
        cols["baseline_accuracy_std"].append(float(asd[i]))
        cols["baseline_precision"].append(float(pm[i]))
        cols["baseline_precision_std"].append(float(psd[i]))
        if row["precision"] is None or not np.isfinite(pm).all():
            cols["baseline_accuracy_at_precision"].append(None)
        else:
            # Baseline precision falls as alpha grows; np.interp wants it increasing.
            order = np.argsort(pm, kind="stable")
            cols["baseline_accuracy_at_precision"].append(
                float(np.interp(row["precision"], pm[order], am[order])))
    return metrics.with_columns([pl.Series(k, v, dtype=pl.Float64) for k, v in cols.items()])


# ---------------------------------------------------------------------------------------------
# the headline


def beats_baseline(metrics: pl.DataFrame) -> dict[str, dict[str, dict[str, Any]]]:
    """Per mode and source, over every alpha < 1: does the ERS beat the uniform baseline?

    `accuracy` / `precision` compare at equal alpha; `tradeoff` compares accuracy at equal
    precision (the baseline curve interpolated at the ERS's precision), the paper's reading of
    its accuracy/precision figure. None when there is no baseline or no alpha < 1. `misses`
    gives, per comparison, the alphas where the ERS is not ahead (a tie counts: a tube that
    holds no held-out window does not beat a baseline that holds none). Calibrated sets get
    their own entry, named `"<source>, <calibration>"`: a verdict over plain and calibrated
    rows at once would say neither.
    """
    out: dict[str, dict[str, dict[str, Any]]] = {}
    sub = metrics.filter(pl.col("alpha") < 1.0 - 1e-12)
    keys = ["mode", "mode_source"] + (["calibration"] if "calibration" in sub.columns else [])
    for key, part in sub.group_by(keys, maintain_order=True):
        mode, source = key[0], key[1]
        calibration = key[2] if len(key) > 2 else None
        name = source if calibration in (None, "none") else f"{source}, {calibration}"
        verdict: dict[str, Any] = {"misses": {}}
        for what, ers_col, base_col in (("accuracy", "accuracy", "baseline_accuracy"),
                                        ("precision", "precision", "baseline_precision"),
                                        ("tradeoff", "accuracy",
                                         "baseline_accuracy_at_precision")):
            verdict[what], verdict["misses"][what] = _all_greater(part, ers_col, base_col)
        out.setdefault(mode, {})[name] = verdict
    return out


def _all_greater(part: pl.DataFrame, a: str, b: str) -> tuple[bool | None, list[float]]:
    """Whether `a` > `b` on every row, and the alphas where it is not."""
    if b not in part.columns:
        return None, []
    pair = part.select("alpha", a, b).drop_nulls()
    if pair.height == 0 or pair.height < part.height:
        return None, []
    behind = pair.filter(pl.col(a) <= pl.col(b)).sort("alpha", descending=True)
    return behind.height == 0, behind["alpha"].to_list()


def _summary(metrics, split, draws, a_lat, tol, seconds) -> dict[str, Any]:
    table = {}
    for row in metrics.iter_rows(named=True):
        table.setdefault(row["mode"], {}).setdefault(row["mode_source"], []).append({
            k: row[k] for k in ("alpha", "n_test", "accuracy", "precision", "cumulative_error",
                                "baseline_accuracy", "baseline_precision")})
    n_test = {}
    for row in metrics.filter(pl.col("mode_source") == "oracle").unique("mode").iter_rows(
            named=True):
        n_test[row["mode"]] = row["n_test"]
    return {
        "split": split,
        "n_test": n_test,
        "sources": sorted(metrics["mode_source"].unique().to_list()),
        "lateral_acceleration": a_lat,
        "baseline_draws": draws,
        "tolerance": tol,
        "beats_baseline": beats_baseline(metrics),
        "metrics": table,
        "seconds": round(seconds, 3),
    }
