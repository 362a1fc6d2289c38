"""One held-out moment of one test log, with the predicted sets of the vehicles in it.

The scene is picked from the windows, deterministically: the start `t` of the test window
(split == test) with the most other vehicles within `RADIUS` m at `t` (ties: log id, then
`t`). Its vehicle and up to `MAX_PREDICTED - 1` of the nearest others are predicted at `t`
with the library `ers predict` uses (`pipelines.predict`: `latest_steps` puts the recent past
on the lattice with the features `ers segment` computes, `Predictor.predict` gives each the
mode of the intent classifier and places that mode's tube), so the figure draws exactly
the Predictor's boxes. Only the frames of that log near `t` are read, and one predict call
is made for a handful of agents.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from pipelines.errors import InputError, UsageError

RADIUS = 100.0  # m: the vehicles counted around the window's vehicle
MAX_PREDICTED = 4  # the window's vehicle and the nearest others
PAST_S = 10.0  # s of frames before t given to the predictor (its features' recent past)
PANELS = 4  # t, and three moments evenly over the horizon


@dataclass
class Scene:
    """What the scene figure draws (world coordinates)."""

    log_id: str
    t: float
    alpha: float
    dt: float
    window_id: str
    offsets: list[float]  # s after t of each panel
    agents: list[str]  # predicted agents, the window's vehicle first
    modes: list[str]
    scores: np.ndarray  # the classifier's decision score of each
    boxes: np.ndarray  # (agents, T, 4, 2) world corners of each predicted step 1..T
    paths: list[np.ndarray]  # (k, 2) each predicted agent's frames over [t, t + horizon]
    poses: list[pl.DataFrame]  # per panel: agent_id, x, y, heading of every vehicle then


def pick(windows: pl.DataFrame, frames_files) -> dict | None:
    """The test window whose start has the most other vehicles within RADIUS m, or None
    when no test window start has another vehicle near it."""
    test = windows.filter(pl.col("split") == "test")
    if test.height == 0:
        return None
    dt = float(test["dt"][0])
    starts = test.select("window_id", "log_id", "agent_id", "t0",
                         k=(pl.col("t0") / dt).round().cast(pl.Int64))
    keys = starts.select("log_id", "k").unique()
    near = (pl.scan_parquet(frames_files)
            .filter(pl.col("log_id").is_in(keys["log_id"].unique().to_list()))
            .select("log_id", "agent_id", "x", "y", k=(pl.col("t") / dt).round()
                    .cast(pl.Int64))
            .join(keys.lazy(), on=["log_id", "k"], how="semi")
            .unique(["log_id", "agent_id", "k"], keep="first").collect())
    me = starts.join(near, on=["log_id", "agent_id", "k"], how="inner")
    pairs = me.join(near, on=["log_id", "k"], suffix="_o").filter(
        (pl.col("agent_id_o") != pl.col("agent_id"))
        & (((pl.col("x_o") - pl.col("x")) ** 2 + (pl.col("y_o") - pl.col("y")) ** 2)
           <= RADIUS ** 2))
    if pairs.height == 0:
        return None
    best = (pairs.group_by("window_id", "log_id", "agent_id", "t0").agg(n=pl.len())
            .sort(["n", "log_id", "t0", "agent_id"], descending=[True, False, False, False])
            .row(0, named=True))
    row = windows.filter(pl.col("window_id") == best["window_id"]).row(0, named=True)
    return {**best, "dt": dt, "steps": len(row["x"]) - 1}


def build(run_dir: Path, windows: pl.DataFrame | None, frames_files, alpha: float
          ) -> tuple[Scene | None, str | None]:
    """(the scene, None) or (None, why it is skipped)."""
    from pipelines.predict import Predictor, latest_steps
    from pipelines.report import numpy_classifiers

    if not frames_files:
        return None, "no frames/ folder in the run folder"
    if windows is None:
        return None, "no windows/ folder in the run folder"
    if not (run_dir / "intent" / "model.json").is_file():
        return None, "no intent model (intent/model.json) in the run folder"
    chosen = pick(windows, frames_files)
    if chosen is None:
        return None, "no test window starts with another vehicle within 100 m"
    log_id, t0, dt = chosen["log_id"], float(chosen["t0"]), chosen["dt"]
    horizon = chosen["steps"] * dt
    frames = (pl.scan_parquet(frames_files)
              .filter((pl.col("log_id") == log_id)
                      & pl.col("t").is_between(t0 - PAST_S, t0 + horizon + dt)).collect())
    at = _at(frames, t0, dt)
    me = at.filter(pl.col("agent_id") == chosen["agent_id"]).row(0, named=True)
    others = (at.filter(pl.col("agent_id") != me["agent_id"])
              .with_columns(d=(pl.col("x") - me["x"]) ** 2 + (pl.col("y") - me["y"]) ** 2)
              .filter(pl.col("d") <= RADIUS ** 2).sort(["d", "agent_id"]))
    ids = [me["agent_id"], *others["agent_id"].head(MAX_PREDICTED - 1).to_list()]
    try:
        fitted = sorted({float(a) for a in pl.read_parquet(
            run_dir / "sets" / "sets.parquet", columns=["alpha"])["alpha"]})
        near_alpha = min(fitted, key=lambda a: (abs(a - alpha), -a))
        predictor = Predictor.load(run_dir / "sets", run_dir / "intent",
                                   windows=run_dir / "windows", alphas=[near_alpha],
                                   accept_mismatch=True, read=numpy_classifiers.read)
        past = frames.filter(pl.col("t") <= t0 + 1e-9)
        rows = latest_steps(past.filter(pl.col("agent_id").is_in(ids)),
                            past.filter(~pl.col("agent_id").is_in(ids)), predictor.settings)
        rows = rows.filter((pl.col("t") - t0).abs() < dt / 2)
        tubes = predictor.predict(rows)
    except (InputError, UsageError, OSError) as exc:
        return None, f"the predictor could not be used on this run ({exc})"
    ids = rows["agent_id"].to_list()
    if me["agent_id"] not in ids:
        return None, f"{log_id}: the window's vehicle has no lattice step at t = {t0:g} s"
    T = tubes.steps
    offsets = [round(i * T / (PANELS - 1)) * dt for i in range(PANELS)]
    paths = [frames.filter((pl.col("agent_id") == a) & pl.col("t").is_between(
        t0 - 1e-9, t0 + T * dt + 1e-9)).sort("t").select("x", "y").to_numpy() for a in ids]
    return Scene(log_id, t0, float(tubes.alphas[0]), dt, chosen["window_id"], offsets, ids,
                 tubes.mode.tolist(), tubes.mode_score, tubes.corners()[:, 0], paths,
                 [_at(frames, t0 + o, dt) for o in offsets]), None


def _at(frames: pl.DataFrame, t: float, dt: float) -> pl.DataFrame:
    """Every vehicle's frames row nearest `t`, within dt/2."""
    return (frames.filter((pl.col("t") - t).abs() <= dt / 2 + 1e-9)
            .with_columns(gap=(pl.col("t") - t).abs()).sort(["agent_id", "gap"])
            .unique("agent_id", keep="first", maintain_order=True)
            .select("agent_id", "x", "y", "heading"))
