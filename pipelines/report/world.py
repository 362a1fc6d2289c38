"""A few held-out vehicles' predicted sets in world coordinates, along the paths they drove.

A window's tube lives in tube coordinates (`pipelines.conditioning`), its trajectory in the
window frame (`pipelines.window_frame`). To draw both on the map, each step's box is placed in
the window's frame (`Conditioning.place`: + v0 t under `speed`) and its four corners, like the
trajectory, go to the world with the window's pose at t0: the position of the vehicle at t0
(from the frames) and the frame's angle, theta = world heading at t0 - `heading0` (the
vehicle's heading in its own window frame; 0 in the heading frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from pipelines import window_frame
from pipelines.conditioning import Conditioning

CONTEXT_S = 3.0  # the frames path drawn before and after each window (s)


@dataclass
class Case:
    """One held-out window drawn on the map."""

    window_id: str
    mode: str  # its scored mode
    alpha: float
    path: np.ndarray  # (T+1, 2) world positions of the window's trajectory
    boxes: np.ndarray  # (T+1, 4, 2) world corners of the predicted set at each step
    context: np.ndarray  # (k, 2) the vehicle's frames around the window
    first_exit: int  # step of the first exit, -1 inside
    dt: float


def poses(frames: pl.DataFrame, log_id: str, agent_id: str, t0: float
          ) -> tuple[float, float, float] | None:
    """World (x, y, heading) of a vehicle at t0, interpolated between its frames (heading
    unwrapped first); None when t0 is outside its frames."""
    own = frames.filter((pl.col("log_id") == log_id) & (pl.col("agent_id") == agent_id)) \
        .sort("t")
    if own.height == 0:
        return None
    t = own["t"].to_numpy()
    if not t[0] - 1e-9 <= t0 <= t[-1] + 1e-9:
        return None
    h = np.unwrap(own["heading"].to_numpy())
    return (float(np.interp(t0, t, own["x"].to_numpy())),
            float(np.interp(t0, t, own["y"].to_numpy())), float(np.interp(t0, t, h)))


def place(window: dict, bounds: tuple[np.ndarray, ...], cond: Conditioning,
          pose: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(path (T+1, 2), box corners (T+1, 4, 2)) of one window (a windows row, x and y in the
    window frame) and its tube's bounds (tube coordinates) in world coordinates."""
    lx, ux, ly, uy = bounds
    scene = pl.DataFrame({f: [window.get(f)] for f in cond.nominal.reads}) \
        if cond.nominal is not None else None
    plx, pux = cond.place(lx, ux, np.array([window["v0"]]), float(window["dt"]), scene)
    ply, puy = cond.place_y(ly, uy, 1, scene)
    plx, pux, ly, uy = plx[0], pux[0], ply[0], puy[0]
    x0, y0, heading = pose
    theta = heading - float(window.get(window_frame.HEADING_COLUMN) or 0.0)
    px, py = window_frame.to_world(np.asarray(window["x"]), np.asarray(window["y"]), x0, y0,
                                   theta)
    cu = np.stack([plx, pux, pux, plx], axis=1)  # corners in the window frame, (T+1, 4)
    cv = np.stack([ly, ly, uy, uy], axis=1)
    bx, by = window_frame.to_world(cu, cv, x0, y0, theta)
    return np.stack([px, py], axis=1), np.stack([bx, by], axis=2)


def cases(views, windows: pl.DataFrame, frames_files, cond: Conditioning, alpha: float,
          per_mode: int = 2) -> list[Case]:
    """Up to `per_mode` drawn held-out windows per scored mode, one that leaves its tube at
    the fitted alpha nearest `alpha` and one that stays inside where both exist; only their
    vehicles' frames are read."""
    picks = []  # (view, alpha index, [candidate test rows, best first])
    used: set[str] = set()  # logs already shown: vehicles of other logs come first
    for view in views:
        if view.test is None or view.test.height == 0:
            continue
        i = int(np.argmin(np.abs(np.asarray(view.alphas) - alpha)))
        first = np.asarray(view.first[i])
        logs = view.test["log_id"].to_list()
        order = []
        for want in (first >= 0, first < 0):
            rows = [int(j) for j in np.flatnonzero(want)]
            rows.sort(key=lambda j: logs[j] in used)  # stable: seeded sample order otherwise
            order += rows[:1]
            used.update(logs[j] for j in rows[:1])
        order += [j for j in range(first.size) if j not in order][:2 * per_mode]
        picks.append((view, i, order))
    if not picks:
        return []
    ids = [v.test["window_id"][j] for v, _, order in picks for j in order]
    cols = ["window_id", "log_id", "agent_id", "t0", "dt", "v0", "x", "y"] + [
        c for c in (window_frame.HEADING_COLUMN,) if c in windows.columns] + list(
        cond.nominal.reads if cond.nominal is not None else ())
    raw = windows.filter(pl.col("window_id").is_in(ids)).select(cols)
    frames = frames_of(frames_files, raw)
    rows = {r["window_id"]: r for r in raw.iter_rows(named=True)}
    out = []
    for view, i, order in picks:
        taken = 0
        for j in order:
            if taken == per_mode:
                break
            row = rows[view.test["window_id"][j]]
            pose = poses(frames, row["log_id"], row["agent_id"], row["t0"])
            if pose is None:
                continue
            path, boxes = place(row, view.bounds(i), cond, pose)
            t_end = row["t0"] + (len(row["x"]) - 1) * row["dt"]
            ctx = frames.filter((pl.col("log_id") == row["log_id"])
                                & (pl.col("agent_id") == row["agent_id"])
                                & pl.col("t").is_between(row["t0"] - CONTEXT_S,
                                                         t_end + CONTEXT_S)).sort("t")
            out.append(Case(row["window_id"], view.mode, view.alphas[i], path, boxes,
                            ctx.select("x", "y").to_numpy(), int(view.first[i][j]),
                            float(row["dt"])))
            taken += 1
    return out


def frames_of(files, windows: pl.DataFrame) -> pl.DataFrame:
    """The frames rows of the vehicles of `windows` (one scan over the frames files)."""
    logs = windows["log_id"].unique().to_list()
    agents = windows["agent_id"].unique().to_list()
    return (pl.scan_parquet(files)
            .filter(pl.col("log_id").is_in(logs) & pl.col("agent_id").is_in(agents))
            .select("log_id", "agent_id", "t", "x", "y", "heading").collect())
