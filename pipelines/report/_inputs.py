"""What a run directory holds, read once: each piece optional except sets and metrics."""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl

from pipelines import contracts, outputs
from pipelines.conditioning import (CONDITION_COLUMN, DIRECTIONS_COLUMN, Conditioning,
                                    of_sets)
from pipelines.errors import InputError

log = logging.getLogger("ers")


@dataclass
class RunInputs:
    run_dir: Path
    sets: pl.DataFrame
    metrics: pl.DataFrame
    membership: pl.DataFrame | None = None
    windows: pl.DataFrame | None = None
    window_metrics: pl.DataFrame | None = None
    baseline_curve: pl.DataFrame | None = None  # the baseline on a dense alpha grid
    frames_summary: dict[str, Any] | None = None
    frames_files: list | None = None  # the frames Parquet files, read on demand
    intent_metrics: pl.DataFrame | None = None
    intent_summary: dict[str, Any] | None = None
    calibrated_sets: pl.DataFrame | None = None  # conformal sets beside the plain ones
    calibrated_metrics: pl.DataFrame | None = None
    missing: dict[str, str] = field(default_factory=dict)  # piece -> why it is absent
    conditioning: Conditioning = field(default_factory=Conditioning)  # how the sets hold windows
    compare: tuple[str, pl.DataFrame] | None = None  # (its label, metrics) shown beside ours
    tolerance: float | None = None  # the containment tolerance the metrics were scored with


#: The stage folders of a run that the report reads (checked to come from one run).
PARTS = ("frames", "windows", "intent", "sets", "metrics")


def load_run(run_dir: str | Path, *, accept_mismatch: bool = False) -> RunInputs:
    """Read `run_dir`; sets and metrics are required, the rest is skipped (and noted) if absent.

    Every stage folder with a manifest must match it, and all must come from one `ers run`
    (`outputs.check_run`; `accept_mismatch` accepts a mix)."""
    run = Path(run_dir)
    if not run.is_dir():
        raise InputError("no such run folder", file=run)
    outputs.check_run(run, PARTS, accept=accept_mismatch)
    for part in PARTS:
        if (run / part).is_dir():
            outputs.verify(run / part)
    sets_dir, metrics_dir = run / "sets", run / "metrics"
    for need in (sets_dir / "sets.parquet", metrics_dir / "metrics.parquet"):
        if not need.is_file():
            raise InputError(f"run folder lacks {need.relative_to(run)} (run `ers fit` and "
                             "`ers evaluate` into it first)", file=run)
    metrics, meta = contracts.read_table_and_metadata(metrics_dir / "metrics.parquet",
                                                      contracts.METRICS)
    out = RunInputs(run, contracts.read_table(sets_dir / "sets.parquet", contracts.SETS),
                    metrics, tolerance=_number(meta.get("ers.tolerance")))
    for name, table in (("sets/sets.parquet", out.sets), ("metrics/metrics.parquet",
                                                           out.metrics)):
        if table.height == 0:
            raise InputError("table has no rows: nothing to report", file=run / name)
    out.membership = _optional(out, "membership", sets_dir / "membership.parquet",
                               contracts.MEMBERSHIP)
    out.window_metrics = _optional(out, "per-window metrics", metrics_dir / "windows.parquet",
                                   contracts.WINDOW_METRICS)
    out.windows = _optional(out, "windows", run / "windows", contracts.WINDOWS)
    curve = metrics_dir / "baseline.parquet"
    if curve.is_file():
        try:
            out.baseline_curve = pl.read_parquet(curve)
        except (OSError, pl.exceptions.PolarsError) as exc:
            log.warning("report: %s unreadable (%s); baseline drawn at the set alphas only",
                        curve, type(exc).__name__)
    frames = run / "frames"
    if frames.is_dir() and any(frames.rglob("*.parquet")):
        files = contracts.resolve_parquet(frames, contracts.FRAMES)
        out.frames_files = files
        lf = pl.scan_parquet(files)
        # drivers as the split groups them (a row without a driver stands for its log), and
        # hours summed over the modelled vehicles, not over logs
        agg = lf.select(pl.len().alias("rows"), pl.col("log_id").n_unique().alias("logs"),
                        pl.coalesce("driver_id", pl.lit("log:") + pl.col("log_id"))
                        .n_unique().alias("drivers")).collect()
        per_log = lf.filter(pl.col("is_ego")).group_by("log_id", "agent_id").agg(
            (pl.col("t").max() - pl.col("t").min()).alias("d")).collect()
        out.frames_summary = {"rows": int(agg["rows"][0]), "logs": int(agg["logs"][0]),
                              "drivers": int(agg["drivers"][0]),
                              "hours": float(per_log["d"].sum()) / 3600.0,
                              "files": len(files)}
    else:
        out.missing["frames"] = "no frames/ folder"
    intent = run / "intent"
    if (intent / "metrics.parquet").is_file():
        # The classifier's figures are a side section: a damaged file is noted, not fatal.
        try:
            out.intent_metrics = pl.read_parquet(intent / "metrics.parquet")
        except (OSError, pl.exceptions.PolarsError) as exc:
            out.missing["intent"] = f"unreadable intent/metrics.parquet ({type(exc).__name__})"
            log.warning("report: %s", out.missing["intent"])
        if (intent / "metrics.json").is_file():
            try:
                out.intent_summary = json.loads((intent / "metrics.json").read_text())
            except (OSError, ValueError) as exc:
                log.warning("report: intent/metrics.json unreadable (%s)", exc)
    else:
        out.missing["intent"] = "no intent/metrics.parquet"
    _split_calibrated(out)
    out.conditioning = of_sets(out.sets, str(sets_dir / "sets.parquet"))
    return out


def _split_calibrated(out: RunInputs) -> None:
    """With plain and calibrated sets side by side, the main sections show the plain ones."""
    col = contracts.CALIBRATION_COLUMN
    if col not in out.metrics.columns or col not in out.sets.columns:
        return
    plain = pl.col(col) == "none"
    if not (out.metrics[col] == "none").any() or (out.metrics[col] == "none").all():
        return
    out.calibrated_metrics = out.metrics.filter(~plain)
    out.calibrated_sets = out.sets.filter(~plain)
    out.metrics, out.sets = out.metrics.filter(plain), out.sets.filter(plain)
    for name in ("membership", "window_metrics"):
        table = getattr(out, name)
        if table is not None and col in table.columns:
            setattr(out, name, table.filter(plain))


def _number(text: str | None) -> float | None:
    try:
        value = float(text) if text is not None else None
    except ValueError:
        return None
    return value if value is not None and math.isfinite(value) and value >= 0 else None


def _optional(out: RunInputs, label: str, path: Path, contract) -> pl.DataFrame | None:
    if not path.exists():
        out.missing[label] = f"no {path.relative_to(out.run_dir)}"
        log.info("report: %s missing, its section is skipped", path)
        return None
    return contracts.read_table(path, contract)


def choices_label(metrics: pl.DataFrame, fallback: Conditioning, source: str = "<metrics>"
                  ) -> str:
    """`condition ..., directions ...` of a metrics table (its columns, else `fallback`)."""
    cond = fallback
    if {CONDITION_COLUMN, DIRECTIONS_COLUMN} & set(metrics.columns):
        cond = of_sets(metrics, source)
    return f"condition {cond.condition}, directions {cond.directions}"


def load_compare(path: str | Path) -> tuple[str, pl.DataFrame]:
    """A second evaluate output to show beside the run's: (label, plain metrics rows). Its
    choices come from its columns, else from the sets folder beside it, else none/pooled."""
    p = Path(path)
    file = p / "metrics.parquet" if p.is_dir() else p
    if not file.is_file():
        raise InputError("no metrics.parquet to compare with (give an `ers evaluate` output "
                         "folder or its metrics.parquet)", file=p)
    metrics = contracts.read_table(file, contracts.METRICS)
    col = contracts.CALIBRATION_COLUMN
    if col in metrics.columns and (metrics[col] == "none").any():
        metrics = metrics.filter(pl.col(col) == "none")
    if metrics.height == 0:
        raise InputError("table has no rows: nothing to compare with", file=file)
    fallback = Conditioning()
    sets = file.parent.parent / "sets" / "sets.parquet"
    if sets.is_file():
        try:
            fallback = of_sets(pl.read_parquet(sets), str(sets))
        except (OSError, pl.exceptions.PolarsError, InputError):
            pass  # the label then says none/pooled, as for metrics written before the columns
    return choices_label(metrics, fallback, str(file)), metrics
