"""`fit_sets`: the ERS of every mode and alpha over the training split of a windows table."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import polars as pl

from pipelines import contracts
from pipelines.calibration import calibrate as conformal
from pipelines.calibration import support_count, violation_bound
from pipelines.conditioning import Conditioning, resolve_condition, resolve_directions
from pipelines.errors import InputError, UsageError
from pipelines.ers._budget import log as _budget_log
from pipelines.ers.problem import ORIGIN_TOLERANCE, Tube
from pipelines.ers.solve import fit_grid
from pipelines.executor import (Executor, in_local_workers, logging_to, relayed_logs,
                                 tasks)

log = logging.getLogger("ers")
DT_TOLERANCE = 1e-9


def mode_trajectories(windows: pl.DataFrame, mode: str, source: str = "<windows>"
                      ) -> tuple[np.ndarray, float, list[str]]:
    """(X, dt, window_ids) of one mode's rows, refusing rows the solver cannot compare."""
    df = windows.filter(pl.col("mode") == mode)
    ids = df.get_column("window_id").to_list()
    lens_x = df.get_column("x").list.len().to_numpy()
    lens_y = df.get_column("y").list.len().to_numpy()
    want = int(lens_x[0])
    for name, lens in (("x", lens_x), ("y", lens_y)):
        bad = np.flatnonzero(lens != want)
        if len(bad):
            r = int(bad[0])
            raise InputError(f"window {ids[r]!r} of mode {mode} has {int(lens[r])} steps in "
                             f"'{name}', others have {want}; a mode's windows must share one "
                             f"length", file=source, column=name)
    if want < 2:
        raise InputError(f"windows of mode {mode} have fewer than 2 steps", file=source,
                         column="x")
    dts = df.get_column("dt").to_numpy()
    bad = np.flatnonzero(np.abs(dts - dts[0]) > DT_TOLERANCE * max(1.0, abs(dts[0])))
    if len(bad):
        r = int(bad[0])
        raise InputError(f"window {ids[r]!r} of mode {mode} has dt {dts[r]}, others {dts[0]}; "
                         f"a mode's windows must share one step length", file=source,
                         column="dt")
    if not dts[0] > 0:
        raise InputError(f"dt must be positive, got {dts[0]}", file=source, column="dt")
    X = np.empty((df.height, want, 2))
    X[:, :, 0] = np.asarray(df.get_column("x").list.to_array(want).to_numpy(), dtype=np.float64)
    X[:, :, 1] = np.asarray(df.get_column("y").list.to_array(want).to_numpy(), dtype=np.float64)
    finite = np.isfinite(X).all(axis=(1, 2))
    if not finite.all():
        r = int(np.argmin(finite))
        col = "x" if not np.isfinite(X[r, :, 0]).all() else "y"
        raise InputError(f"window {ids[r]!r} holds NaN or infinite positions", file=source,
                         column=col)
    off = np.abs(X[:, 0, :]).max(axis=1) > ORIGIN_TOLERANCE
    if off.any():
        r = int(np.argmax(off))
        raise InputError(f"window {ids[r]!r} does not start at the origin "
                         f"({X[r, 0, 0]:.3g}, {X[r, 0, 1]:.3g}); windows must be in the ego "
                         f"frame", file=source, column="x")
    return X, float(dts[0]), ids


def _fit_mode(X, dt, alphas, kw, lines=None):
    """One grid in a worker; its progress lines go on `lines` (`executor.relayed_logs`)."""
    with logging_to(lines, _budget_log.name):
        return fit_grid(X, alphas, dt=dt, **kw)


@dataclass(frozen=True)
class _Part:
    """One (calibration, mode) grid to solve: its fitting trajectories and calibration ones.

    `held_groups` names the driver (or log) of each calibration trajectory; `unit` says
    whether the window or the driver is the exchangeable unit of the conformal promise.
    """

    calibration: str
    mode: str
    X: np.ndarray
    dt: float
    ids: list[str]
    held: np.ndarray | None
    held_groups: np.ndarray | None = None
    unit: str | None = None


def fit_sets(windows: pl.DataFrame, *, alphas, method: str = "exact", weights=(1.0, 1.0),
             time_limit: float = 60.0, mip_gap: float = 1e-6, mode: str | None = None,
             work_limit: float | None = None, progress_seconds: float = 5.0,
             jobs: int = 1, executor: str = "local", scheduler: str | None = None,
             progress=None, seed: int = 0, source: str = "<windows>", calibrate: str = "none",
             calibration_fraction: float = 0.3, beta: float = 1e-3,
             calibration_unit: str = "window", condition: str = "none",
             directions: str = "pooled") -> tuple[pl.DataFrame, pl.DataFrame]:
    """(sets, membership) tables per the contracts, one set per (mode, alpha) of the train split.

    Every set carries `violation_bound`, the scenario-theory bound on the chance that a new
    trajectory leaves it (confidence 1 - beta; docs/calibration.md). With
    `calibrate="conformal"` the sets are fitted on part of the training drivers and inflated
    on the others so that a new trajectory stays inside with probability >= alpha
    (`coverage_guarantee`); membership then lists the fitting windows only. `"both"` fits
    the plain and the conformal sets, told apart by the `calibration` column.
    `calibration_unit="driver"` makes the promise one about a random window of a new driver
    (docs/calibration.md).

    `condition` and `directions` choose what a tube holds (pipelines/conditioning.py): `speed`
    fits x - v0 t, `scene` x less v0 t and the nominal its start scene predicts (`auto`:
    scene where the windows carry its features, else speed), `split` one lane-change tube per
    direction, `mirror` one tube of left changes and reflected right ones (`auto`: mirror
    where every change has a direction, else pooled). `mode` then names a fitted mode (e.g.
    `lane_change_left`).

    `work_limit` (work units per solve; 0 or None: none) makes the sets repeatable on any
    machine and load, `time_limit` staying the wall-clock cap (docs/solver.md).

    Each (calibration, mode) alpha grid is one task for the executor (`jobs` local workers or
    Dask): the grid is solved from the largest alpha down, each solve starting from the
    previous set, so the results do not depend on where or how widely the tasks ran.
    """
    if calibrate not in (*contracts.CALIBRATIONS, "both"):
        raise UsageError(f"unknown calibration {calibrate!r}; expected one of "
                         f"{', '.join(contracts.CALIBRATIONS)}, both")
    alphas = [float(a) for a in alphas]
    if not alphas:
        raise UsageError("no alpha given")
    for a in alphas:
        if not 0.0 < a <= 1.0:
            raise UsageError(f"alpha must be in (0, 1], got {a}")
    if len(set(alphas)) != len(alphas):
        raise UsageError(f"alpha values repeat: {alphas}")
    if calibration_unit not in contracts.CALIBRATION_UNITS:
        raise UsageError(f"unknown calibration unit {calibration_unit!r}; expected one of "
                         f"{', '.join(contracts.CALIBRATION_UNITS)}")
    train = contracts.modelled(windows).filter(pl.col("split") == "train")
    directions, why = resolve_directions(directions, train)
    if why:
        log.warning("directions auto: lane changes pooled into one tube (%s)", why)
    # the nominal is chosen and fitted where the tubes are, never on calibration drivers
    on = train if calibrate == "none" else \
        _calibration_split(train, calibration_fraction, seed, source)[0]
    choice = resolve_condition(condition, on, source)
    if choice.warn:
        log.warning("condition auto: tubes of x - v0 t, without the scene nominal (%s)",
                    choice.why)
    elif choice.why:
        log.info("condition auto: %s (%s)", choice.condition, choice.why)
    cond = Conditioning(choice.condition, directions)
    if mode is not None and mode not in cond.fitted_modes:
        raise UsageError(f"unknown mode {mode!r}; directions = {directions!r} fits "
                         f"{', '.join(cond.fitted_modes)}")
    ex = Executor.of(executor, jobs, scheduler)
    if cond.condition == "scene":
        cond = cond.with_nominal(on, source)
    train = cond.fitting(train, source)
    if mode is not None:
        train = train.filter(pl.col("mode") == mode)
    modes = [m for m in cond.fitted_modes if (train.get_column("mode") == m).any()]
    if not modes:
        what = f"mode {mode}" if mode else "any mode"
        raise InputError(f"no training windows of {what}", file=source, column="split")
    parts: list[_Part] = []
    for c in (contracts.CALIBRATIONS if calibrate == "both" else (calibrate,)):
        fitting, held = train, None
        if c == "conformal":
            fitting, held = _calibration_split(train, calibration_fraction, seed, source)
            k = held.select(contracts.DRIVER_UNIT.n_unique()).item()
            if k < FEW_CALIBRATION_DRIVERS:
                log.warning("conformal calibration rests on %d driver(s): its promises are "
                            "about windows like theirs, and may not hold for other drivers "
                            "(docs/calibration.md)", k)
        for m in modes:
            X, dt, ids = mode_trajectories(fitting, m, source)
            cal = groups = unit = None
            if held is not None:
                cal = mode_trajectories(held, m, source)[0]
                groups = contracts.driver_units(held.filter(pl.col("mode") == m))
                unit = calibration_unit
            parts.append(_Part(c, m, X, dt, ids, cal, groups, unit))
    kw = {"weights": tuple(weights), "method": method, "time_limit": time_limit,
          "mip_gap": mip_gap, "seed": seed, "work_limit": work_limit or None,
          "progress_seconds": progress_seconds}
    grids = _solve(parts, alphas, kw, ex, progress)
    set_rows, mem_rows = [], []
    for part, tubes in zip(parts, grids):
        for a, tube in zip(alphas, tubes):
            set_rows.append({**_set_row(part, a, tube, method, weights, beta),
                             **cond.set_columns()})
            mem_rows.append(pl.DataFrame({
                "mode": [part.mode] * len(part.ids), "alpha": [a] * len(part.ids),
                "window_id": part.ids, "kept": tube.kept.tolist(),
                "calibration": [part.calibration] * len(part.ids)}))
            log.info("%s alpha=%.2f (%s): kept %d/%d, size %.4g, gap %.2g, %s, %.2fs", part.mode,
                     a, part.calibration, tube.n_kept, part.X.shape[0], tube.objective, tube.gap,
                     tube.status, tube.seconds)
    sets = pl.DataFrame(set_rows, schema_overrides={
        "n_train": pl.Int64, "n_kept": pl.Int64, "nodes": pl.Int64, "n_cal": pl.Int64,
        "n_cal_drivers": pl.Int64, "calibration_unit": pl.String,
        "calibration_quantile": pl.Float64, "coverage_guarantee": pl.Float64,
        "violation_bound": pl.Float64,
        **{c: pl.List(pl.Float64) for c in ("lower_x", "upper_x", "lower_y", "upper_y")}})
    return sets, pl.concat(mem_rows)


def _solve(parts: list[_Part], alphas: list[float], kw: dict, ex: Executor, progress
           ) -> list[list[Tube]]:
    """Every part's tubes, in part order; serial runs report progress per solve."""
    total = len(parts) * len(alphas)
    if not ex.parallel:
        grids = []
        for j, part in enumerate(parts):
            base = j * len(alphas)

            def step(done, _total, base=base):
                if progress:
                    progress(base + done, total)

            grids.append(fit_grid(part.X, alphas, dt=part.dt, progress=step, **kw))
        return grids
    grids: list[list[Tube] | None] = [None] * len(parts)
    relay = in_local_workers(ex, len(parts)) and _budget_log.isEnabledFor(logging.INFO)
    with relayed_logs(relay) as lines:  # not with -q: the lines would be dropped here
        work = [(p.X, p.dt, alphas, kw, lines) for p in parts]
        for finished, outcome in enumerate(tasks(_fit_mode, work, ex), start=1):
            part = parts[outcome.index]
            grids[outcome.index] = outcome.unwrap(f"fit {part.mode} ({part.calibration})")
            if progress:
                progress(finished * len(alphas), total)
    return grids  # type: ignore[return-value]


def _set_row(part: _Part, alpha: float, tube: Tube, method: str, weights, beta: float) -> dict:
    """The `sets` row of one tube: plain with its scenario bound, or conformally inflated."""
    lower, upper = tube.lower, tube.upper
    extra = {"calibration": part.calibration, "calibration_quantile": None, "n_cal": 0,
             "n_cal_drivers": 0, "calibration_unit": None, "coverage_guarantee": None,
             "violation_bound": None}
    n = part.X.shape[0]
    if part.held is None:
        s_count = support_count(part.X[tube.kept], lower, upper)
        extra["violation_bound"] = violation_bound(n, s_count + n - tube.n_kept, beta)
    else:
        groups = part.held_groups if part.unit == "driver" else None
        cal = conformal(part.held, lower, upper, alpha, cap=True, groups=groups)
        lower, upper = cal.lower, cal.upper
        extra.update(calibration_quantile=cal.quantile, n_cal=cal.n_cal,
                     n_cal_drivers=len(np.unique(part.held_groups)),
                     calibration_unit=part.unit, coverage_guarantee=cal.coverage)
    return {
        "mode": part.mode, "alpha": alpha, "method": method, "n_train": n,
        "n_kept": tube.n_kept, "dt": part.dt,
        "lower_x": lower[:, 0].tolist(), "upper_x": upper[:, 0].tolist(),
        "lower_y": lower[:, 1].tolist(), "upper_y": upper[:, 1].tolist(),
        "objective": tube.objective, "bound": tube.bound, "gap": tube.gap,
        "status": tube.status, "seconds": tube.seconds, "nodes": tube.nodes,
        "weights_x": float(weights[0]), "weights_y": float(weights[1]), **extra,
    }


#: Below this many calibration drivers, the driver-to-driver spread of coverage (0.04-0.09
#: at alpha 0.5-0.9 on the simulator's drivers, docs/calibration.md) swamps the promise.
FEW_CALIBRATION_DRIVERS = 5


def _calibration_split(train: pl.DataFrame, fraction: float, seed: int, source: str
                       ) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(fitting, calibration) windows, split by driver (log when the driver is unknown).

    Whole drivers go to one side so that calibration scores come from drivers the tube never
    saw, as a new driver's will, not flattered by windows of the drives it was fitted on. With
    the window unit, that calibration windows stand for a new driver's is still an assumption
    (docs/calibration.md); the report checks it on the test drivers.
    """
    if not 0.0 < fraction < 1.0:
        raise UsageError(f"calibration fraction must be in (0, 1), got {fraction}")
    group = contracts.DRIVER_UNIT
    groups = sorted(train.select(group.unique()).to_series().to_list())
    if len(groups) < 2:
        raise InputError("conformal calibration needs training windows of at least two "
                         "drivers (or logs)", file=source, column="driver_id")
    order = np.random.default_rng(seed).permutation(len(groups))
    n_cal = min(len(groups) - 1, max(1, round(fraction * len(groups))))
    held = {groups[i] for i in order[:n_cal]}
    is_held = group.is_in(list(held))
    return train.filter(~is_held), train.filter(is_held)
