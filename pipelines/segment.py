"""Maneuver windows from frames: resampling, blinker-labelled modes, the window frame, splits.

The pipeline works on a *lattice*: every agent resampled to the absolute times `k * dt` by linear
interpolation inside gap-free stretches of its log (a gap longer than `max_gap` starts a new
segment and is never bridged). Every agent of a log shares the lattice, so neighbours are found
per `(log_id, k)`, and window ids derived from `k` are stable across reruns.

Modes follow the rule in docs/segmentation.md: a blinker-signalled lane change is `lane_change`
from the blinker onset until the vehicle settles in the target lane, and gives exactly one
`lane_change` window, which holds the crossing (at the onset, or later when the blinker lead is
long). A blinker episode without a crossing gives an `aborted` window, `excluded` by default.
`lane_keep` windows start every `stride` seconds where the whole horizon is clean lane keeping.
Lane changes without a blinker give no window and keep every `lane_keep` window away from them.
Windows are in the road or the heading frame (`pipelines.window_frame`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from pipelines import contracts, window_frame
from pipelines.config import defaults
from pipelines.errors import InputError, UsageError
from pipelines.executor import Executor, tasks
from pipelines.features import environment_features, feature_names, road_frame

log = logging.getLogger("ers")

_BLINKER_CODE = {"none": 0, "left": 1, "right": 2}
#: per-step state of an ego agent on the lattice
LANE_KEEP, LANE_CHANGE, EXCLUDED = 0, 1, 2
STATE_NAMES = ("lane_keep", "lane_change", "excluded")
_EPS = 1e-6
#: `[segment] aborted`: what a blinker episode that ends without a crossing becomes
ABORTED = ("exclude", "lane_change")
EXCLUDED_COLUMN = contracts.EXCLUDED_COLUMN
#: the columns `pick_windows` adds beyond the contract and the features (docs/architecture.md)
WINDOW_EXTRAS = {"aborted": pl.Boolean(), EXCLUDED_COLUMN: pl.Boolean(),
                 "direction": pl.String(), "frame": pl.String(), "heading0": pl.Float64(),
                 "lane_source": pl.String()}


@dataclass(frozen=True)
class Timeline:
    """Every lattice step of every ego agent, with features and state, plus the maneuvers.

    `rows`: lattice columns, road frame, `f_*` features and `state` (`lane_keep`,
    `lane_change`, `excluded`). `episodes`: one row per maneuver with `kind` (`signalled`,
    `aborted` = blinker without a lane change, `unsignalled`), lattice steps `k_onset`,
    `k_cross` (first step in the target lane; null when aborted), `k_end`, and the same as times.
    """

    rows: pl.DataFrame
    episodes: pl.DataFrame
    dt: float


def segment_options(**overrides) -> dict:
    """The `[segment]` settings (config defaults overlaid with `overrides` that are not None)."""
    opts = defaults()["segment"]
    opts.update({k: v for k, v in overrides.items() if v is not None})
    return opts


# ---------------------------------------------------------------------------------------------
# resampling


def resample(frames: pl.DataFrame, *, dt: float, max_gap: float) -> pl.DataFrame:
    """Every agent on the lattice `t = k * dt`, interpolated inside gap-free segments.

    Positions, speed and (unwrapped) heading are linear; blinker and lane come from the nearest
    sample. Returns the frames columns plus `seg` (a segment number, global and increasing in
    log/agent/time order) and `k`, sorted by `seg, k`.
    """
    if dt <= 0 or max_gap <= 0:
        raise UsageError(f"dt and max_gap must be positive (got dt={dt}, max_gap={max_gap})")
    df = frames.select("log_id", "agent_id", "driver_id", "is_ego", "t", "x", "y", "heading",
                       "speed", "blinker", "lane").sort("log_id", "agent_id", "t")
    new_track = ((pl.col("log_id") != pl.col("log_id").shift(1))
                 | (pl.col("agent_id") != pl.col("agent_id").shift(1))).fill_null(True)
    df = df.with_columns(_new=new_track)
    df = df.filter(pl.col("_new") | (pl.col("t") - pl.col("t").shift(1) > 1e-9))
    if df.height == 0:
        return _empty_lattice()
    t = df["t"].to_numpy()
    new = df["_new"].to_numpy() | np.concatenate([[True], np.diff(t) > max_gap + _EPS])
    seg_of_row = np.cumsum(new) - 1
    first = np.flatnonzero(new)
    last = np.concatenate([first[1:], [len(t)]]) - 1
    ts, te = t[first], t[last]
    kstart = np.ceil(ts / dt - _EPS).astype(np.int64)
    kend = np.floor(te / dt + _EPS).astype(np.int64)
    count = np.maximum(kend - kstart + 1, 0)
    seg = np.repeat(np.arange(len(first)), count)
    offsets = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    k = kstart[seg] + offsets
    tg = k * dt

    span = float((te - ts).max()) + 1.0
    tau = (t - ts[seg_of_row]) + seg_of_row * span
    tau_g = (tg - ts[seg]) + seg * span
    i = np.searchsorted(tau, tau_g + _EPS * 1e-3, side="right") - 1
    i = np.clip(i, first[seg], last[seg])
    j = np.minimum(i + 1, last[seg])
    gap = tau[j] - tau[i]
    w = np.where(gap > 0, np.clip((tau_g - tau[i]) / np.where(gap > 0, gap, 1.0), 0.0, 1.0), 0.0)

    def lerp(values: np.ndarray) -> np.ndarray:
        return values[i] + w * (values[j] - values[i])

    heading = np.unwrap(df["heading"].to_numpy())
    nearest = np.where(w > 0.5, j, i)
    base = df.select("log_id", "agent_id", "driver_id", "is_ego")[i]
    picks = df.select("blinker", "lane")[nearest]
    h = lerp(heading)
    out = pl.concat([base, picks], how="horizontal").with_columns(
        seg=pl.Series(seg, dtype=pl.Int64),
        k=pl.Series(k, dtype=pl.Int64),
        t=pl.Series(tg),
        x=pl.Series(lerp(df["x"].to_numpy())),
        y=pl.Series(lerp(df["y"].to_numpy())),
        heading=pl.Series(np.arctan2(np.sin(h), np.cos(h))),
        speed=pl.Series(lerp(df["speed"].to_numpy())),
    )
    return out


def _empty_lattice() -> pl.DataFrame:
    schema = dict(contracts.FRAMES.columns)
    schema.update(seg=pl.Int64(), k=pl.Int64())
    return pl.DataFrame(schema=schema)


# ---------------------------------------------------------------------------------------------
# the per-step timeline of every ego agent


def timeline(frames: pl.DataFrame, *, dt: float, max_gap: float, neighbour_radius: float,
             settle_offset: float, settle_lateral_speed: float, blinker_lookback: float,
             ttc_cap: float, headway_cap: float, lane_width: float = 0.0,
             egos: pl.DataFrame | None = None, **_ignored) -> Timeline:
    """Resample, estimate the road, compute features and label the state of every ego step.

    `egos`, when given, is a frame of `(log_id, agent_id)` pairs to restrict the ego agents to
    (the scene still uses every agent). `lane_width` > 0 derives lane indices from positions
    in logs that carry none. Extra keyword arguments (other `[segment]` settings) are
    accepted and ignored so callers can pass the whole section.
    """
    lattice = road_frame(resample(frames, dt=dt, max_gap=max_gap), lane_width=lane_width)
    ego = lattice.filter(pl.col("is_ego"))
    if egos is not None:
        ego = ego.join(egos.select("log_id", "agent_id").unique(), on=["log_id", "agent_id"],
                       how="semi").sort("seg", "k")
    ego = environment_features(ego, lattice, dt=dt, neighbour_radius=neighbour_radius,
                               ttc_cap=ttc_cap, headway_cap=headway_cap)
    state, episodes = _label(ego, dt=dt, settle_offset=settle_offset,
                             settle_lateral_speed=settle_lateral_speed,
                             blinker_lookback=blinker_lookback)
    rows = ego.with_columns(state=pl.Series(np.asarray(STATE_NAMES)[state]))
    return Timeline(rows, episodes, dt)


def timeline_by_log(frames: pl.DataFrame | str | Path, *, keep: list[str] | None = None,
                    **kw) -> Timeline:
    """`timeline` log by log, joined into one (segment numbers stay distinct and increasing):
    the same rows and maneuvers, with only one log's intermediate tables in memory at once.

    `frames` is a frames table or a frames file, folder or glob, read one log at a time
    (`frames_by_log`). `keep`, when given, trims each log's rows to those columns and the
    `f_*` features before they are joined (a caller that needs no positions)."""
    parts = list(timelines_by_log(frames, keep=keep, **kw))
    return Timeline(pl.concat([p.rows for p in parts], how="vertical_relaxed"),
                    pl.concat([p.episodes for p in parts], how="vertical_relaxed"), parts[0].dt)


def timelines_by_log(frames: pl.DataFrame | str | Path, *, keep: list[str] | None = None,
                     **kw) -> Iterator[Timeline]:
    """The timeline of each log in log-id order, its segment numbers offset past the previous
    logs' (as `timeline_by_log` joins them), for callers that reduce each log as it comes."""
    offset = 0
    for part in frames_by_log(frames):
        tl = timeline(part, **kw)
        r = tl.rows if keep is None else tl.rows.select(
            *keep, *(c for c in contracts.feature_columns(tl.rows) if c not in keep))
        yield Timeline(r.with_columns(pl.col("seg") + offset),
                       tl.episodes.with_columns(pl.col("seg") + offset), tl.dt)
        if tl.rows.height:
            offset += int(tl.rows["seg"].max()) + 1


def frames_by_log(frames: pl.DataFrame | str | Path) -> Iterator[pl.DataFrame]:
    """The frames of each log in log-id order, from a table or from files (file, folder,
    glob): each file's log ids are read first (one column), then each log from the files that
    hold it, the last file read kept for the next log (so a file of many logs is read once
    when its logs come in order)."""
    if isinstance(frames, pl.DataFrame):
        parts = frames.partition_by("log_id", maintain_order=True) if frames.height else [frames]
        yield from sorted(parts, key=lambda p: p["log_id"][0] if p.height else "")
        return
    where: dict[str | None, list[Path]] = {}
    where_count: dict[Path, int] = {}
    for f in contracts.resolve_parquet(frames, contracts.FRAMES):
        try:
            ids = pl.read_parquet(f, columns=["log_id"])["log_id"].unique().to_list()
        except (pl.exceptions.PolarsError, OSError):
            ids = [None]  # not readable as frames: `read_table` below names what is wrong
        where_count[f] = len(ids)
        for lg in ids:
            where.setdefault(lg, []).append(f)
    if not where:
        yield contracts.read_table(frames, contracts.FRAMES)
        return
    held: tuple[Path, pl.DataFrame] | None = None
    for lg in sorted(where, key=lambda v: (v is not None, v or "")):
        parts = []
        for f in where[lg]:
            if held is None or held[0] != f:
                held = (f, contracts.read_table(f, contracts.FRAMES))
            whole = lg is None or where_count[f] == 1
            parts.append(held[1] if whole else held[1].filter(pl.col("log_id") == lg))
        yield pl.concat(parts, how="vertical_relaxed") if len(parts) > 1 else parts[0]


def _label(ego: pl.DataFrame, *, dt: float, settle_offset: float, settle_lateral_speed: float,
           blinker_lookback: float) -> tuple[np.ndarray, pl.DataFrame]:
    """The state of each ego step and the table of maneuvers (rule: docs/segmentation.md)."""
    n = ego.height
    state = np.zeros(n, dtype=np.int8)
    if n == 0:
        return state, _episodes_frame(ego, [], [], [], [], [])
    seg = ego["seg"].to_numpy()
    lane = ego["lane"].fill_null(-10**6).to_numpy().astype(np.int64)
    blink = ego["blinker"].replace_strict(_BLINKER_CODE, default=-1,
                                          return_dtype=pl.Int8).to_numpy()
    settled = ((np.abs(ego["lane_offset"].to_numpy()) <= settle_offset)
               & (np.abs(ego["f_lateral_speed"].to_numpy()) <= settle_lateral_speed))
    same_prev = np.concatenate([[False], seg[1:] == seg[:-1]])
    idx = np.arange(n)

    # crossings: first step in a new lane (both lanes known), direction by the index change
    cross = np.flatnonzero(same_prev & (lane != np.roll(lane, 1)) & (lane > -10**6)
                           & (np.roll(lane, 1) > -10**6))
    direction = np.where(lane[cross] > lane[cross - 1], 1, 2)  # 1 = left, 2 = right
    seg_start = np.where(~same_prev, idx, 0)
    seg_start = np.maximum.accumulate(seg_start)
    same_next = np.concatenate([seg[1:] == seg[:-1], [False]])
    seg_end = np.where(~same_next, idx, n)
    seg_end = np.minimum.accumulate(seg_end[::-1])[::-1]
    prev_settled = np.maximum.accumulate(np.where(settled, idx, -1))
    next_settled = np.minimum.accumulate(np.where(settled, idx, n)[::-1])[::-1]
    # the maneuver spans from the last settled step before the crossing to the first settled
    # step in the target lane (segment ends bound both)
    m_start = np.maximum(np.where(cross > 0, prev_settled[np.maximum(cross - 1, 0)], -1),
                         seg_start[cross])
    m_end = np.minimum(next_settled[cross], seg_end[cross])

    # blinker runs: maximal stretches of one direction inside a segment
    on = blink > 0
    run_start = np.flatnonzero(on & ~(same_prev & (blink == np.roll(blink, 1))))
    run_end_of = np.flatnonzero(on & ~(same_next & (blink == np.roll(blink, -1))))
    lookback = round(blinker_lookback / dt)

    onset = np.full(len(cross), -1, dtype=np.int64)
    for code in (1, 2):
        mine = blink[run_start] == code
        starts, ends = run_start[mine], run_end_of[mine]
        if not len(starts):
            continue
        sel = np.flatnonzero(direction == code)
        pos = np.searchsorted(starts, cross[sel], side="right") - 1
        ok = pos >= 0
        cand = np.where(ok, starts[np.maximum(pos, 0)], -1)
        last_on = np.where(ok, ends[np.maximum(pos, 0)], -1)
        # signalled when the run is on at some step of the lookback before the crossing, so a
        # blinker held for longer than the lookback (a driver waiting for a gap) still counts
        ok &= (cand >= seg_start[cross[sel]]) & (last_on >= cross[sel] - lookback)
        onset[sel] = np.where(ok, cand, -1)

    onsets_used = set(onset[onset >= 0].tolist())
    kinds, on_rows, cross_rows, end_rows, dirs = [], [], [], [], []
    # a blinker run that signals several crossings gives one episode, to the last completion
    by_onset: dict[int, int] = {}
    for c, o, ms, me, dc in zip(cross.tolist(), onset.tolist(), m_start.tolist(),
                                m_end.tolist(), direction.tolist()):
        if o < 0:
            state[ms:me + 1] = np.where(state[ms:me + 1] == LANE_KEEP, EXCLUDED,
                                        state[ms:me + 1])
            kinds.append("unsignalled")
            dirs.append(dc)
            on_rows.append(ms)
            cross_rows.append(c)
            end_rows.append(me)
            continue
        state[ms:o] = np.where(state[ms:o] == LANE_KEEP, EXCLUDED, state[ms:o])
        state[o:me + 1] = LANE_CHANGE
        if o in by_onset:
            end_rows[by_onset[o]] = max(end_rows[by_onset[o]], me)
            continue
        by_onset[o] = len(kinds)
        kinds.append("signalled")
        dirs.append(dc)
        on_rows.append(o)
        cross_rows.append(c)
        end_rows.append(me)
    for s, e in zip(run_start.tolist(), run_end_of.tolist()):
        if s in onsets_used:
            continue
        state[s:e + 1] = np.where(state[s:e + 1] == LANE_KEEP, LANE_CHANGE, state[s:e + 1])
        kinds.append("aborted")
        dirs.append(int(blink[s]))
        on_rows.append(s)
        cross_rows.append(-1)
        end_rows.append(e)
    return state, _episodes_frame(ego, kinds, on_rows, cross_rows, end_rows, dirs)


_DIRECTIONS = ("", "left", "right")


def _episodes_frame(ego, kinds, on_rows, cross_rows, end_rows, dirs=()) -> pl.DataFrame:
    schema = {"log_id": pl.String(), "agent_id": pl.String(), "driver_id": pl.String(),
              "seg": pl.Int64(), "kind": pl.String(), "direction": pl.String(),
              "k_onset": pl.Int64(),
              "k_cross": pl.Int64(), "k_end": pl.Int64(), "t_onset": pl.Float64(),
              "t_cross": pl.Float64(), "t_end": pl.Float64()}
    if not kinds:
        return pl.DataFrame(schema=schema)
    on = np.asarray(on_rows)
    cr = np.asarray(cross_rows)
    en = np.asarray(end_rows)
    base = ego.select("log_id", "agent_id", "driver_id", "seg")[on]
    k = ego["k"].to_numpy()
    t = ego["t"].to_numpy()
    has_cross = cr >= 0
    crs = np.maximum(cr, 0)
    return base.with_columns(
        kind=pl.Series(kinds, dtype=pl.String),
        direction=pl.Series([_DIRECTIONS[d] for d in dirs], dtype=pl.String),
        k_onset=pl.Series(k[on]), k_cross=pl.Series(np.where(has_cross, k[crs], 0)),
        k_end=pl.Series(k[en]), t_onset=pl.Series(t[on]),
        t_cross=pl.Series(np.where(has_cross, t[crs], np.nan)), t_end=pl.Series(t[en]),
    ).with_columns(
        k_cross=pl.when(pl.Series(has_cross)).then(pl.col("k_cross")),
        t_cross=pl.col("t_cross").fill_nan(None),
    ).sort("log_id", "agent_id", "k_onset").select(list(schema))


# ---------------------------------------------------------------------------------------------
# windows


#: the `[segment]` settings that shape the windows of one log (beyond horizon and stride)
RULE_KEYS = ("settle_offset", "settle_lateral_speed", "blinker_lookback", "ttc_cap",
             "headway_cap", "lane_width")
WINDOW_KEYS = ("frame", "aborted", "lane_change_tail", "smooth")


def segment(frames: pl.DataFrame | str | Path, *, horizon: float, dt: float, stride: float,
            test_fraction: float, split_by: str, max_gap: float, neighbour_radius: float,
            seed: int, settle_offset: float | None = None,
            settle_lateral_speed: float | None = None, blinker_lookback: float | None = None,
            ttc_cap: float | None = None, headway_cap: float | None = None,
            lane_width: float | None = None, frame: str | None = None,
            aborted: str | None = None, lane_change_tail: float | None = None,
            smooth: float | None = None, jobs: int = 1,
            executor: str = "local", scheduler: str | None = None) -> pl.DataFrame:
    """Cut maneuver windows (contract `WINDOWS`) from frames, with features and a split.

    `frames` is a frames table, or a frames file, folder or glob that each task reads its own
    part of. Logs are independent (neighbours are looked up within a log), so each log is one
    task for the executor (`jobs` local workers or Dask); only the split is decided over all
    of them. Unset settings (`settle_offset`, `settle_lateral_speed`, `blinker_lookback`,
    `ttc_cap`, `headway_cap`, `lane_width`, `frame`, `aborted`, `lane_change_tail`,
    `smooth`) come from `configs/default.toml`. Rows come sorted by `window_id`, so the table
    does not depend on how the logs were split into tasks or files. `segment_to_file` writes
    the same table without holding it.
    """
    ex, rule, cut, parts = _plan(frames, horizon=horizon, dt=dt, stride=stride,
                                 test_fraction=test_fraction, split_by=split_by,
                                 max_gap=max_gap, neighbour_radius=neighbour_radius,
                                 settle_offset=settle_offset,
                                 settle_lateral_speed=settle_lateral_speed,
                                 blinker_lookback=blinker_lookback, ttc_cap=ttc_cap,
                                 headway_cap=headway_cap, lane_width=lane_width, frame=frame,
                                 aborted=aborted, lane_change_tail=lane_change_tail,
                                 smooth=smooth, jobs=jobs,
                                 executor=executor, scheduler=scheduler)
    found: list[pl.DataFrame | None] = [None] * len(parts)
    for outcome in tasks(_log_windows, [(p, rule, cut) for p in parts], ex):
        found[outcome.index] = outcome.unwrap(f"segment {_what(parts[outcome.index])}")
    windows = pl.concat(found, how="vertical_relaxed").sort("window_id")  # type: ignore[arg-type]
    return assign_split(windows, test_fraction=test_fraction, split_by=split_by, seed=seed)


def _plan(frames, *, horizon, dt, stride, test_fraction, split_by, max_gap, neighbour_radius,
          jobs=1, executor="local", scheduler=None, **settings
          ) -> tuple[Executor, dict, dict, list]:
    """Check the settings; the executor, the rule and cut settings and the tasks' inputs."""
    _check(horizon=horizon, dt=dt, stride=stride, test_fraction=test_fraction,
           split_by=split_by, max_gap=max_gap, neighbour_radius=neighbour_radius)
    ex = Executor.of(executor, jobs, scheduler)
    opts = segment_options(**settings)
    if opts["frame"] not in ("auto", *window_frame.FRAMES):
        raise UsageError(f"frame must be auto, road or heading, got {opts['frame']!r}")
    if opts["aborted"] not in ABORTED:
        raise UsageError(f"aborted must be one of {', '.join(ABORTED)}, got {opts['aborted']!r}")
    if not opts["lane_width"] >= 0:
        raise UsageError(f"lane_width must be >= 0, got {opts['lane_width']}")
    rule = {"dt": dt, "max_gap": max_gap, "neighbour_radius": neighbour_radius,
            **{k: opts[k] for k in RULE_KEYS}}
    cut = {"horizon": horizon, "stride": stride, **{k: opts[k] for k in WINDOW_KEYS}}
    if isinstance(frames, pl.DataFrame):
        parts: list = frames.partition_by("log_id", maintain_order=True) or [frames]
    else:
        parts = [str(p.absolute()) for p in contracts.resolve_parquet(frames, contracts.FRAMES)]
    return ex, rule, cut, parts


def _what(part) -> str:
    return part if isinstance(part, str) else f"log {part['log_id'].first()!r}"


def segment_to_file(frames: pl.DataFrame | str | Path, path: str | Path, *, settings: dict,
                    seed: int, **kw) -> dict:
    """`segment`'s table written to the Parquet file `path` without holding it in memory.

    Each task writes the windows of each of its logs to a spill file (Arrow IPC, in a
    temporary folder beside `path`) and returns only their groups and counts. The split is
    then drawn over the groups of every log, as `assign_split` does, and the spills are
    written in `window_id` order as the row groups of one file (`write_parts_atomic`:
    validated, page checksums, atomic), with `windows_metadata`. Peak memory is one log's
    windows (a few logs' when their ids share a prefix). The rows, their order, the split and
    the metadata are those of `segment` + `contracts.write_table`. `kw`: `segment`'s keyword
    arguments; `settings`: the `[segment]` section for the metadata. Returns the windows
    count and the `mode/split` counts.
    """
    import shutil
    import tempfile

    ex, rule, cut, parts = _plan(frames, **kw)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    spill = Path(tempfile.mkdtemp(prefix=f".{path.name}.spill-", dir=path.parent))
    try:
        logs: list[dict] = []
        args = [(p, rule, cut, str(spill / f"{i:06d}")) for i, p in enumerate(parts)]
        for outcome in tasks(_spill_windows, args, ex):
            logs.extend(outcome.unwrap(f"segment {_what(parts[outcome.index])}"))
        counts = pl.concat([lg["counts"] for lg in logs], how="vertical_relaxed") \
            .rename({kw["split_by"]: "group"})
        test = held_out_groups(counts["group"].unique().to_list(),
                               test_fraction=kw["test_fraction"], split_by=kw["split_by"],
                               seed=seed)
        frames_seen = sorted({f for lg in logs for f in lg["frames"]})
        derived = sorted({lg["log_id"] for lg in logs if lg["derived"]})
        meta = _metadata(frames_seen, derived, settings)

        def ordered():
            wrote, empty = False, None
            for batch in _by_window_order(logs):
                part = pl.concat([pl.read_ipc(lg["file"]) for lg in batch],
                                 how="vertical_relaxed")
                if part.height == 0:
                    empty = part if empty is None else empty
                    continue
                wrote = True
                yield _with_split(part.sort("window_id") if len(batch) > 1 else part, test,
                                  kw["split_by"])
            if not wrote:  # no windows at all: one empty part gives the file its schema
                yield _with_split(empty if empty is not None else _empty_windows(
                    feature_names()), test, kw["split_by"])

        if sum(lg["rows"] for lg in logs):
            n = contracts.write_parts_atomic(ordered(), path, contracts.WINDOWS, metadata=meta)
        else:  # no windows at all: an empty table, as `contracts.write_table` writes it
            n = 0
            contracts.write_table(next(ordered()), path, contracts.WINDOWS, metadata=meta)
    finally:
        shutil.rmtree(spill, ignore_errors=True)
    counts = counts.with_columns(split=pl.when(pl.col("group").is_in(list(test)))
                                 .then(pl.lit("test")).otherwise(pl.lit("train")))
    by = {f"{m}/{sp}": int(c) for m, sp, c in counts.group_by("mode", "split")
          .agg(pl.col("len").sum()).sort("mode", "split").iter_rows()}
    return {"windows": n, "counts": by}


def _spill_windows(part: pl.DataFrame | str, rule: dict, cut: dict, prefix: str) -> list[dict]:
    """One task of `segment_to_file`: each log's windows to `prefix-<i>.arrow`; their log,
    file, (group, mode) counts, frames and whether the log's lanes were derived."""
    frames = _read_frames(part)
    logs = frames.partition_by("log_id", maintain_order=True) if frames.height else [frames]
    out = []
    for i, f in enumerate(logs):
        w = pick_windows(timeline(f, **rule), dt=rule["dt"], **cut).sort("window_id")
        file = f"{prefix}-{i:05d}.arrow"
        w.write_ipc(file, compression="lz4")
        counts = w.select(driver=split_groups(w, "driver"), log=split_groups(w, "log"),
                          mode="mode").group_by("driver", "log", "mode").len()
        out.append({"log_id": f["log_id"][0] if f.height else "", "file": file,
                    "rows": w.height, "counts": counts,
                    "frames": set(w[window_frame.FRAME_COLUMN].unique().to_list()),
                    "derived": bool((w["lane_source"] == "derived").any())})
    return out


def _by_window_order(logs: list[dict]) -> Iterator[list[dict]]:
    """The spilled logs in the order of their window ids (`<log_id>/...`), in batches: logs
    whose id followed by `/` is a prefix of the next one's (ids with a `/`, or one log in
    several files) may interleave, so they are merged and sorted together."""
    order = sorted(logs, key=lambda lg: lg["log_id"] + "/")
    batch: list[dict] = []
    for lg in order:
        if batch and not (lg["log_id"] + "/").startswith(batch[-1]["log_id"] + "/"):
            yield batch
            batch = []
        batch.append(lg)
    if batch:
        yield batch


def _read_frames(part: pl.DataFrame | str) -> pl.DataFrame:
    frames = part if isinstance(part, pl.DataFrame) else \
        contracts.read_table(part, contracts.FRAMES)
    if frames.height == 0 and isinstance(part, str):
        raise InputError("frames table has no rows: nothing to segment", file=part)
    return frames


def _log_windows(part: pl.DataFrame | str, rule: dict, cut: dict) -> pl.DataFrame:
    """The windows (no split yet) of one frames table or file, log by log."""
    frames = _read_frames(part)
    logs = frames.partition_by("log_id", maintain_order=True) if frames.height else [frames]
    return pl.concat([pick_windows(timeline(f, **rule), dt=rule["dt"], **cut) for f in logs],
                     how="vertical_relaxed")


def windows_metadata(windows: pl.DataFrame, settings: dict) -> dict[str, str]:
    """The Parquet key-value metadata of a windows file: the `[segment]` settings it was cut
    with (`ers.segment`, JSON), its frame (`ers.frame`: road, heading or mixed) and the logs
    whose lanes were derived from positions (`ers.derived_lanes`, a JSON list)."""
    frames = sorted(set(windows[window_frame.FRAME_COLUMN].unique().to_list())) \
        if window_frame.FRAME_COLUMN in windows.columns and windows.height else []
    derived = sorted(windows.filter(pl.col("lane_source") == "derived")["log_id"].unique()
                     .to_list()) if "lane_source" in windows.columns else []
    return _metadata(frames, derived, settings)


def _metadata(frames: list[str], derived: list[str], settings: dict) -> dict[str, str]:
    """`windows_metadata` from the frames the windows are in and the derived-lane logs."""
    import json

    keys = ("horizon", "dt", "stride", "test_fraction", "split_by", "max_gap",
            "neighbour_radius", *RULE_KEYS, *WINDOW_KEYS)
    opts = segment_options(**{k: settings.get(k) for k in keys})
    return {"ers.segment": json.dumps({k: opts[k] for k in keys}),
            "ers.frame": frames[0] if len(frames) == 1 else ("mixed" if frames else ""),
            "ers.derived_lanes": json.dumps(derived)}


def _check(*, horizon, dt, stride, test_fraction, split_by, max_gap, neighbour_radius) -> None:
    for name, value in (("horizon", horizon), ("dt", dt), ("stride", stride),
                        ("max_gap", max_gap), ("neighbour_radius", neighbour_radius)):
        if not value > 0:
            raise UsageError(f"{name} must be positive, got {value}")
    if horizon < dt:
        raise UsageError(f"horizon ({horizon}) must be at least one step dt ({dt})")
    if not 0 <= test_fraction < 1:
        raise UsageError(f"test_fraction must be in [0, 1), got {test_fraction}")
    if split_by not in ("driver", "log"):
        raise UsageError(f"split_by must be 'driver' or 'log', got {split_by!r}")
    if max_gap < dt - _EPS:
        log.warning("max_gap %.3g s is below dt %.3g s: a gap shorter than one step ends a "
                    "window", max_gap, dt)


def windows_from_timeline(tl: Timeline, *, horizon: float, dt: float, stride: float,
                          test_fraction: float, split_by: str, seed: int, **cut) -> pl.DataFrame:
    """Pick window starts on a timeline, transform to the window frame and assign the split."""
    return assign_split(pick_windows(tl, horizon=horizon, dt=dt, stride=stride, **cut),
                        test_fraction=test_fraction, split_by=split_by, seed=seed)


def pick_windows(tl: Timeline, *, horizon: float, dt: float, stride: float,
                 frame: str = "auto", aborted: str = "exclude",
                 lane_change_tail: float | None = None, smooth: float | None = None
                 ) -> pl.DataFrame:
    """Window starts on a timeline, transformed to the window frame; `split` is left null.

    `frame`: `road`, `heading`, or `auto` (road where the log has lanes, given or derived).
    `aborted`: whether windows of blinker episodes without a crossing are `excluded`
    (`exclude`) or enter the lane_change sets like the others (`lane_change`).
    `lane_change_tail`: a signalled window starts at the blinker onset, or later so that the
    crossing lies at least this long before its end (docs/segmentation.md, section 3).
    `smooth`: each window's points are smoothed over this span (s; 0: the logged points),
    `window_frame.smooth`.
    """
    if frame not in ("auto", *window_frame.FRAMES):
        raise UsageError(f"frame must be auto, road or heading, got {frame!r}")
    if aborted not in ABORTED:
        raise UsageError(f"aborted must be one of {', '.join(ABORTED)}, got {aborted!r}")
    if lane_change_tail is None:
        lane_change_tail = defaults()["segment"]["lane_change_tail"]
    if smooth is None:
        smooth = defaults()["segment"]["smooth"]
    rows = tl.rows
    n_steps = round(horizon / dt)
    n = rows.height
    names = feature_names()
    if n == 0:
        return _empty_windows(names)
    seg = rows["seg"].to_numpy()
    k = rows["k"].to_numpy()
    state = rows["state"].replace_strict({s: i for i, s in enumerate(STATE_NAMES)},
                                         return_dtype=pl.Int8).to_numpy()
    fits = np.zeros(n, dtype=bool)
    fits[: max(n - n_steps, 0)] = seg[n_steps:] == seg[: max(n - n_steps, 0)]

    bad = np.concatenate([[0], np.cumsum(state != LANE_KEEP)])
    clean = np.zeros(n, dtype=bool)
    head = np.arange(max(n - n_steps, 0))
    clean[head] = bad[head + n_steps + 1] - bad[head] == 0
    stride_steps = max(1, round(stride / dt))
    keep_start = np.flatnonzero(fits & clean & (k % stride_steps == 0))

    change_start, change_dir, change_aborted = _change_starts(
        tl, rows, fits, n_steps, max(0, round(lane_change_tail / dt)), horizon)

    starts = np.concatenate([keep_start, change_start])
    modes = np.array(["lane_keep"] * len(keep_start) + ["lane_change"] * len(change_start))
    dirs = np.concatenate([np.full(len(keep_start), None, dtype=object),
                           change_dir.astype(object)])
    abort = np.concatenate([np.zeros(len(keep_start), dtype=bool), change_aborted])
    order = np.argsort(starts, kind="stable")
    starts, modes, dirs, abort = starts[order], modes[order], dirs[order], abort[order]
    if len(starts) == 0:
        return _empty_windows(names)

    picked = rows[starts]
    source = picked["lane_source"].to_numpy().astype(str)
    if frame == "auto":
        use_road = source != "none"
    else:
        use_road = np.full(len(starts), frame == "road")
    heading = rows["heading"].to_numpy()
    lane_dir = rows["lane_dir"].to_numpy()
    theta = np.where(use_road, lane_dir[starts], heading[starts])
    grid = starts[:, None] + np.arange(n_steps + 1)[None, :]
    x = rows["x"].to_numpy()
    y = rows["y"].to_numpy()
    ex, ey = window_frame.to_window(x[grid], y[grid], x[starts][:, None], y[starts][:, None],
                                    theta[:, None])
    ex[:, 0] = 0.0
    ey[:, 0] = 0.0
    ex, ey = window_frame.smooth(ex, ey, window_frame.smoothing_points(smooth, dt, n_steps + 1))

    t0 = picked["t"].to_numpy()
    decimals = max(2, int(np.ceil(-np.log10(dt) - 1e-9)))
    ids = [f"{lg}/{ag}/{tt:.{decimals}f}" for lg, ag, tt in
           zip(picked["log_id"].to_list(), picked["agent_id"].to_list(), t0.tolist())]
    out = picked.select(
        pl.Series("window_id", ids, dtype=pl.String),
        "log_id", "agent_id", "driver_id",
        pl.col("t").alias("t0"),
        pl.Series("mode", modes, dtype=pl.String),
        pl.lit(None, pl.String).alias("split"),
        pl.lit(float(dt)).alias("dt"),
        pl.Series("x", ex).cast(pl.List(pl.Float64)),
        pl.Series("y", ey).cast(pl.List(pl.Float64)),
        pl.col("speed").alias("v0"),
        *names,
        pl.Series("aborted", abort, dtype=pl.Boolean),
        pl.Series(EXCLUDED_COLUMN, abort & (aborted == "exclude"), dtype=pl.Boolean),
        pl.Series("direction", dirs.tolist(), dtype=pl.String),
        pl.Series(window_frame.FRAME_COLUMN, np.where(use_road, "road", "heading"),
                  dtype=pl.String),
        pl.Series(window_frame.HEADING_COLUMN,
                  window_frame.angle_in_window(heading[starts], theta)),
        pl.col("lane_source"),
    )
    return out


def _change_starts(tl: Timeline, rows: pl.DataFrame, fits: np.ndarray, n_steps: int,
                   tail: int, horizon: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows where lane_change windows start, their direction and whether they are aborted.

    A signalled change starts at its onset `o`, unless its crossing `c` would then fall in the
    last `tail` steps of the window or beyond it: then at `c - (n_steps - tail)`. If that start
    runs into a gap or the log end, the latest start that fits is taken, as long as it is not
    before `o` and the window still holds `c`. An aborted episode starts at its onset.
    """
    ep = tl.episodes.filter(pl.col("kind") != "unsignalled")
    key = rows.select("log_id", "agent_id", "k").with_row_index("_r")

    def row_of(col: str) -> np.ndarray:
        got = ep.select("log_id", "agent_id", pl.col(col).fill_null(-1).alias("k")).join(
            key, on=["log_id", "agent_id", "k"], how="left", maintain_order="left")
        return got["_r"].fill_null(-1).to_numpy().astype(np.int64)

    on_rows, cross_rows = row_of("k_onset"), row_of("k_cross")
    is_aborted = (ep["kind"] == "aborted").to_numpy()
    n = len(fits)
    seg = rows["seg"].to_numpy()
    start = on_rows.copy()
    late = (~is_aborted) & (cross_rows >= 0) & (cross_rows - on_rows > n_steps - tail)
    start[late] = cross_rows[late] - (n_steps - tail)
    ok = (on_rows >= 0) & (start >= 0)
    start_c = np.clip(start, 0, max(n - 1, 0))
    # the latest start that fits in the segment: n_steps before its last row
    last = np.flatnonzero(np.concatenate([seg[1:] != seg[:-1], [True]]))
    seg_last = last[np.searchsorted(last, start_c)]
    latest = seg_last - n_steps
    need = ok & ~fits[start_c]
    shifted = np.where(need, np.minimum(start_c, latest), start_c)
    holds = np.where(is_aborted, True, (cross_rows >= shifted) & (cross_rows <= shifted + n_steps))
    good = ok & (shifted >= on_rows) & (shifted >= 0) & holds
    good &= fits[np.clip(shifted, 0, max(n - 1, 0))]
    dropped = int((~good).sum())
    if dropped:
        log.info("%d lane-change onset(s) lack a full %.3g s horizon before a gap or the log "
                 "end; no window for them", dropped, horizon)
    return (shifted[good], ep["direction"].to_numpy()[good].astype(str),
            is_aborted[good])


def _empty_windows(names: list[str]) -> pl.DataFrame:
    schema = dict(contracts.WINDOWS.columns)
    schema.update({name: pl.Float64() for name in names})
    schema.update(WINDOW_EXTRAS)
    return pl.DataFrame(schema=schema)


def split_groups(df: pl.DataFrame, split_by: str) -> pl.Series:
    """The grouping key of each row: its log, or its driver (its log when the driver is null)."""
    if split_by == "log":
        return df["log_id"]
    return df.select(pl.coalesce(pl.col("driver_id"),
                                 pl.lit("log:") + pl.col("log_id"))).to_series()


def assign_split(df: pl.DataFrame, *, test_fraction: float, split_by: str, seed: int
                 ) -> pl.DataFrame:
    """Hold out `round(test_fraction * groups)` whole drivers (or logs), chosen by `seed`.

    Groups are sorted before the seeded permutation, so the split depends only on the set of
    groups and the seed, never on row order. At least one group stays in train and, when
    `test_fraction > 0` and there are two or more groups, at least one is held out.
    """
    groups = split_groups(df, split_by)
    test = held_out_groups(groups.unique().to_list(), test_fraction=test_fraction,
                           split_by=split_by, seed=seed)
    return _with_split(df, test, split_by)


def held_out_groups(groups: list[str], *, test_fraction: float, split_by: str, seed: int
                    ) -> set[str]:
    """The groups `assign_split` holds out, from the set of groups alone."""
    names = sorted(set(groups))
    n_test = round(test_fraction * len(names))
    if test_fraction > 0 and len(names) >= 2:
        n_test = min(max(n_test, 1), len(names) - 1)
    else:
        n_test = 0
        if test_fraction > 0:
            log.warning("only one %s: every window goes to the train split", split_by)
    rng = np.random.default_rng(seed)
    return {names[i] for i in rng.permutation(len(names))[:n_test]}


def _with_split(df: pl.DataFrame, test: set[str], split_by: str) -> pl.DataFrame:
    groups = split_groups(df, split_by)
    split = np.where(np.isin(np.asarray(groups.to_list(), dtype=object), list(test)),
                     "test", "train") if test else np.full(df.height, "train")
    return df.with_columns(split=pl.Series(split, dtype=pl.String))
