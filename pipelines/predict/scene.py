"""Every agent of a log on the lattice, with the classifier's features at every step.

The same functions `ers segment` cuts windows with (`segment.resample`, `features.road_frame`,
`features.environment_features`), applied to every agent rather than only the ego ones, so a
prediction at a window start sees exactly the features and the frame that window got.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from pipelines import window_frame
from pipelines.errors import UsageError
from pipelines.features import environment_features, road_frame
from pipelines.segment import resample

#: the `[segment]` settings the features and the lattice depend on
SCENE_KEYS = ("dt", "max_gap", "neighbour_radius", "ttc_cap", "headway_cap", "lane_width",
              "frame")


def select_agents(lattice: pl.DataFrame, agents: str | list[str]) -> pl.DataFrame:
    """The rows of the agents to predict: `all`, `ego` (those with `is_ego`) or a list of ids."""
    if isinstance(agents, str):
        if agents == "all":
            return lattice
        if agents == "ego":
            return lattice.filter(pl.col("is_ego"))
        agents = [a for a in agents.split(",") if a]
    return lattice.filter(pl.col("agent_id").is_in(list(agents)))


def scene_steps(frames: pl.DataFrame, settings: dict, agents: str | list[str] = "all"
                ) -> pl.DataFrame:
    """The lattice rows of `agents` in one log's `frames`, sorted by (agent, segment, step),
    with `seg`, `k`, the road frame (`lane_dir`, `lane_source`, ...) and every `f_*` feature.

    Neighbours are every agent of the log, whichever are predicted."""
    lattice = road_frame(resample(frames, dt=settings["dt"], max_gap=settings["max_gap"]),
                         lane_width=settings["lane_width"])
    rows = select_agents(lattice, agents)
    return environment_features(rows, lattice, dt=settings["dt"],
                                neighbour_radius=settings["neighbour_radius"],
                                ttc_cap=settings["ttc_cap"], headway_cap=settings["headway_cap"])


def frame_angle(rows: pl.DataFrame, frame: str, source: str = "<frames>") -> np.ndarray:
    """The world angle of each row's window frame (`pipelines.window_frame`): the lane
    direction in the road frame, the heading in the heading frame.

    The road frame needs a road: rows of a log with no lane estimate (`lane_source` none)
    cannot be placed in it, which is a frame mismatch (`UsageError`)."""
    if frame == "heading":
        return rows["heading"].to_numpy().astype(np.float64)
    if frame != "road":
        raise UsageError(f"unknown frame {frame!r}; expected one of "
                         f"{', '.join(window_frame.FRAMES)}")
    if "lane_dir" not in rows.columns:
        raise UsageError(f"{source}: the sets are in the road frame but the states carry no "
                         f"lane_dir (the lane direction at the vehicle)")
    if "lane_source" in rows.columns:
        none = np.flatnonzero((rows["lane_source"] == "none").to_numpy())
        if len(none):
            log = rows["log_id"][int(none[0])] if "log_id" in rows.columns else "?"
            raise UsageError(f"{source}: log {log!r} has no lanes (no lane index and "
                             f"lane_width 0), so its windows would be in the heading frame, "
                             f"but the sets were fitted in the road frame")
    return rows["lane_dir"].to_numpy().astype(np.float64)


def futures(rows: pl.DataFrame, at: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray,
                                                                       np.ndarray]:
    """World positions (n, steps) of the lattice rows 1..steps after each row index `at`, and
    whether each is there (the same agent's gap-free segment still runs then)."""
    n = rows.height
    seg = rows["seg"].to_numpy()
    grid = at[:, None] + np.arange(1, steps + 1)[None, :]
    held = grid < n
    gc = np.minimum(grid, max(n - 1, 0))
    held &= seg[gc] == seg[at][:, None]
    x = rows["x"].to_numpy()[gc]
    y = rows["y"].to_numpy()[gc]
    return x, y, held
