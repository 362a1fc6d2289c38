"""Hand-built driving scenes (frames contract) for the segmentation, feature and intent tests.

Two lanes 3.7 m wide along +x (centres y = 1.85 and 5.55), 10 Hz, like the simulator. Each lane
change is given as (blinker onset time, direction, options): the lateral move starts 1.5 s after
the onset and takes `duration` seconds on a smooth (cosine) profile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import polars as pl

LANE_WIDTH = 3.7
CENTRES = (1.85, 5.55)


@dataclass
class Change:
    onset: float                  # blinker onset (s)
    to_lane: int                  # target lane
    blinker: bool = True          # False: a lane change without a blinker
    aborted: bool = False         # True: blinker on, no lateral move, blinker off after 2 s
    delay: float = 1.5            # onset to start of the lateral move (s)
    duration: float = 4.0         # lateral move (s)


@dataclass
class Car:
    agent_id: str
    x0: float
    lane: int
    speed: float


@dataclass
class Scene:
    log_id: str = "log-a"
    driver_id: str | None = "driver-a"
    t_start: float = 0.0
    duration: float = 60.0
    speed: float = 18.0
    start_lane: int = 0
    changes: list[Change] = field(default_factory=list)
    cars: list[Car] = field(default_factory=list)
    rate: float = 10.0
    ego_id: str = "ego"


def ego_track(scene: Scene) -> dict[str, np.ndarray]:
    """Ego positions, lanes and blinker over the scene's time stamps."""
    t = scene.t_start + np.arange(round(scene.duration * scene.rate)) / scene.rate
    y = np.full(len(t), CENTRES[scene.start_lane])
    lane = np.full(len(t), scene.start_lane)
    blinker = np.array(["none"] * len(t), dtype=object)
    current = scene.start_lane
    for ch in scene.changes:
        direction = "left" if ch.to_lane > current else "right"
        if ch.aborted:
            on = (t >= ch.onset) & (t < ch.onset + 2.0)
            blinker[on] = direction
            continue
        start = ch.onset + ch.delay
        end = start + ch.duration
        frac = np.clip((t - start) / ch.duration, 0, 1)
        shape = 0.5 - 0.5 * np.cos(math.pi * frac)
        moving = t >= start
        y = np.where(moving, CENTRES[current] + (CENTRES[ch.to_lane] - CENTRES[current]) * shape,
                     y)
        if ch.blinker:
            blinker[(t >= ch.onset) & (t < end)] = direction
        current = ch.to_lane
    lane = np.where(y >= LANE_WIDTH, 1, 0)
    x = scene.speed * (t - scene.t_start)
    vy = np.gradient(y, t) if len(t) > 1 else np.zeros_like(t)
    heading = np.arctan2(vy, scene.speed)
    return {"t": t, "x": x, "y": y, "lane": lane, "blinker": blinker, "heading": heading}


def frames(scene: Scene) -> pl.DataFrame:
    """The scene as a frames table (ego plus constant-speed cars)."""
    ego = ego_track(scene)
    n = len(ego["t"])
    parts = [pl.DataFrame({
        "log_id": [scene.log_id] * n, "agent_id": [scene.ego_id] * n,
        "driver_id": [scene.driver_id] * n, "is_ego": [True] * n,
        "t": ego["t"], "x": ego["x"], "y": ego["y"], "heading": ego["heading"],
        "speed": np.full(n, scene.speed), "blinker": list(ego["blinker"]),
        "lane": ego["lane"].astype(np.int32),
    }, schema_overrides={"driver_id": pl.String, "lane": pl.Int32})]
    for car in scene.cars:
        parts.append(pl.DataFrame({
            "log_id": [scene.log_id] * n, "agent_id": [car.agent_id] * n,
            "driver_id": [None] * n, "is_ego": [False] * n, "t": ego["t"],
            "x": car.x0 + car.speed * (ego["t"] - scene.t_start),
            "y": np.full(n, CENTRES[car.lane]), "heading": np.zeros(n),
            "speed": np.full(n, car.speed), "blinker": ["none"] * n,
            "lane": np.full(n, car.lane, dtype=np.int32),
        }, schema_overrides={"driver_id": pl.String, "lane": pl.Int32}))
    return pl.concat(parts)


def many(scenes: list[Scene]) -> pl.DataFrame:
    return pl.concat([frames(s) for s in scenes])
