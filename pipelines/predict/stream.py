"""Predictions for every agent and lattice step of frames, log by log, in bounded memory.

`predict_frames` reads the frames one log at a time, computes every predicted agent's
features on the lattice (`scene.scene_steps`), and yields the `predictions` table of each log
in chunks of agent-steps, so neither the frames of other logs nor a whole log's boxes (which
outgrow the frames by the horizon times the alphas) are ever held at once. With `check`,
each chunk also says whether the agent stayed inside each predicted box, where the log holds
the future (docs/predict.md).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from pipelines import contracts
from pipelines.errors import InputError, UsageError
from pipelines.predict.predictor import Predictor, Tubes
from pipelines.predict.scene import futures, scene_steps

#: agent-steps predicted (and turned into rows) at once; a chunk holds this x alphas x T rows
CHUNK_AGENT_STEPS = 20_000


@dataclass(frozen=True)
class Chunk:
    """Consecutive predictions of one log: `table` (contract `PREDICTIONS`: one row per
    agent-step and alpha, the future steps as lists) and `summary` (the same rows' log_id,
    agent_id, t, mode, mode_score, alpha and, with check, `inside`)."""

    log_id: str
    table: pl.DataFrame
    summary: pl.DataFrame
    last: bool  # the log's last chunk
    #: on a log's last chunk: the log's frames (for drawing every agent's pose), else None
    poses: pl.DataFrame | None = None


def log_frames(frames: pl.DataFrame | str | Path) -> Iterator[tuple[str, pl.DataFrame]]:
    """(log_id, frames of that log), one log at a time, in log order; a path is read file by
    file (a log spread over several files is read once all its files are)."""
    if isinstance(frames, pl.DataFrame):
        for part in sorted(frames.partition_by("log_id", maintain_order=True),
                           key=lambda p: p["log_id"][0]):
            yield part["log_id"][0], part
        return
    files = contracts.resolve_parquet(frames, contracts.FRAMES)
    logs: dict[str, list[Path]] = {}
    for f in files:
        ids = pl.scan_parquet(f).select(pl.col("log_id").unique()).collect()["log_id"]
        for lg in ids.to_list():
            logs.setdefault(lg, []).append(f)
    for lg in sorted(logs):
        parts = [contracts.read_table(f, contracts.FRAMES).filter(pl.col("log_id") == lg)
                 for f in logs[lg]]
        yield lg, pl.concat(parts, how="vertical_relaxed")


def predict_frames(frames: pl.DataFrame | str | Path, predictor: Predictor, *,
                   agents: str | list[str] = "all", stride: float | None = None,
                   check: bool = False, tolerance: float | None = None,
                   chunk: int = CHUNK_AGENT_STEPS) -> Iterator[Chunk]:
    """The predictions of every agent (`all`, `ego` or a list of agent ids) at every lattice
    step that is a multiple of `stride` seconds (default: every step), log by log.

    `check` adds each box's `step_inside` and each prediction's `inside` (`tolerance` metres
    outside a box still count as inside, as in `ers evaluate`; default `[evaluate]
    tolerance`). Logs where no requested agent has a lattice step yield nothing; frames
    where none has one are an `InputError`.
    """
    from pipelines.config import defaults

    dt = predictor.dt
    every = 1 if stride is None else round(stride / dt)
    if every < 1 or (stride is not None and abs(every * dt - stride) > 1e-6 * max(stride, 1)):
        raise UsageError(f"stride {stride:g} s is not a positive multiple of the lattice step "
                         f"{dt:g} s")
    explicit = not (isinstance(agents, str) and agents in ("all", "ego"))
    if explicit and isinstance(agents, str):
        agents = [a.strip() for a in agents.split(",") if a.strip()]
    tol = float(defaults()["evaluate"]["tolerance"] if tolerance is None else tolerance)
    steps = predictor.lower_x.shape[2] - 1
    found = False
    for log_id, log in log_frames(frames):
        rows = scene_steps(log, predictor.settings, agents)
        at = np.flatnonzero(rows["k"].to_numpy() % every == 0)
        if not len(at):
            continue
        found = True
        for start in range(0, len(at), chunk):
            pick = at[start:start + chunk]
            last = start + chunk >= len(at)
            yield _chunk(log_id, rows, pick, predictor, steps, check, tol, last,
                         log if last else None)
    if not found:
        where = "<frames>" if isinstance(frames, pl.DataFrame) else str(frames)
        which = ", ".join(agents) if explicit else agents
        raise InputError(f"no agent {which} in the frames (nothing to predict)", file=where,
                         column="agent_id")


def ahead(items: Iterator, depth: int = 2) -> Iterator:
    """`items`, produced by a background thread up to `depth` ahead of the consumer: the
    next chunk is computed (polars, numpy) while the last one is written (pyarrow), both of
    which release the GIL. An exception in the producer is raised in the consumer."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        q.put((item, None), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put((done, None))
        except BaseException as exc:  # handed to the consumer
            q.put((done, exc))

    worker = threading.Thread(target=produce, name="ers-predict", daemon=True)
    worker.start()
    try:
        while True:
            item, exc = q.get()
            if item is done:
                if exc is not None:
                    raise exc
                return
            yield item
    finally:
        stop.set()
        worker.join(timeout=5)


def _chunk(log_id: str, rows: pl.DataFrame, pick: np.ndarray, predictor: Predictor,
           steps: int, check: bool, tol: float, last: bool, poses) -> Chunk:
    now = rows[pick]
    tubes = predictor.predict(now, source=f"log {log_id!r}")
    step_in = inside = None
    if check:
        step_in, inside = _containment(now, rows, pick, predictor, tubes, steps, tol)
    table = _rows(now, tubes, step_in, inside)
    keep = ["log_id", "agent_id", "t", "mode", "mode_score", "alpha"] + (["inside"] if check
                                                                          else [])
    return Chunk(log_id, table, table.select(keep), last, poses)


def _rows(now: pl.DataFrame, tubes: Tubes, step_in: np.ndarray | None,
          inside: np.ndarray | None) -> pl.DataFrame:
    """The `PREDICTIONS` rows of a chunk: one per (agent-step, alpha), in C order of the
    arrays, the T future steps as list elements (Arrow lists straight from the arrays)."""
    import pyarrow as pa

    n, A, T = tubes.x.shape
    idx = np.repeat(np.arange(n), A)
    offsets = pa.array(np.arange(0, n * A * T + 1, T, dtype=np.int32))

    def lists(values: np.ndarray, mask: np.ndarray | None = None) -> pl.Series:
        flat = pa.array(values.reshape(-1), mask=None if mask is None else mask.reshape(-1))
        return pl.from_arrow(pa.ListArray.from_arrays(offsets, flat))

    out = now.select("log_id", "agent_id", "t")[idx].with_columns(
        pl.Series("mode", tubes.mode[idx], dtype=pl.String),
        pl.Series("mode_score", tubes.mode_score[idx]),
        pl.Series("alpha", np.tile(tubes.alphas, n)),
        pl.Series("yaw", tubes.yaw[idx]),
        lists(tubes.x).alias("x"), lists(tubes.y).alias("y"),
        lists(tubes.half_length).alias("half_length"),
        lists(tubes.half_width).alias("half_width"),
    )
    if step_in is not None:
        out = out.with_columns(lists(step_in == 1, step_in < 0).alias("step_inside"),
                               _nullable_bool(inside.reshape(-1)).alias("inside"))
    return out


def _nullable_bool(codes: np.ndarray) -> pl.Series:
    """int8 codes (1 inside, 0 outside, -1 unknown) as a nullable boolean column."""
    s = pl.Series(codes.astype(np.int8))
    return pl.select(pl.when(s >= 0).then(s == 1)).to_series()


def _containment(now, rows, pick, predictor: Predictor, tubes: Tubes, steps: int,
                 tol: float) -> tuple[np.ndarray, np.ndarray]:
    """(n, A, T) step codes and (n, A) prediction codes: 1 inside, 0 outside, -1 unknown
    (the log does not hold that step). A step is inside when both coordinates lie within
    `tol` of their interval, as `evaluate.containment_many` counts it."""
    fx, fy, held = futures(rows, pick, steps)
    px, py = predictor.tube_coordinates(now, tubes.mode, fx, fy, tubes.yaw, held)
    n, A, T = tubes.x.shape
    codes = np.full((n, A, T), -1, dtype=np.int8)
    mode = tubes.mode
    for m, name in enumerate(predictor.modes):
        sel = np.flatnonzero(mode == name)
        if not len(sel):
            continue
        for a in range(A):
            ex = np.maximum(predictor.lower_x[m, a, 1:] - px[sel], px[sel]
                            - predictor.upper_x[m, a, 1:])
            ey = np.maximum(predictor.lower_y[m, a, 1:] - py[sel], py[sel]
                            - predictor.upper_y[m, a, 1:])
            ok = np.maximum(np.maximum(ex, ey), 0.0) <= tol
            codes[sel, a] = np.where(held[sel], ok, -1)
    whole = held.all(axis=1)[:, None]
    pred = np.where(whole, (codes == 1).all(axis=2), -1).astype(np.int8)
    return codes, pred


def check_table(summaries: list[pl.DataFrame]) -> pl.DataFrame:
    """Per (mode, alpha): predictions made, those whose horizon the log holds, and the share
    of those where the vehicle stayed inside every box (contract `PREDICTION_CHECKS`)."""
    if not summaries:
        return pl.DataFrame(schema=contracts.PREDICTION_CHECKS.columns)
    both = pl.concat(summaries, how="vertical_relaxed")
    return both.group_by("mode", "alpha").agg(
        n_predictions=pl.len().cast(pl.Int64),
        n_checked=pl.col("inside").is_not_null().sum().cast(pl.Int64),
        accuracy=pl.col("inside").cast(pl.Float64).mean(),
    ).sort("mode", "alpha")
