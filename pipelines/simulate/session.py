"""A session log: scenarios of one subject strung together, with sensor noise and ground truth.

Scenarios are simulated in batches and taken in order until the subject has completed the
session's share of lane changes. Between two scenarios the log has a silent gap of at least
3 s and the ego restarts near x = 0, as when a driving-simulator run is reset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import polars as pl

from pipelines.errors import ErsError
from pipelines.simulate.drivers import Subject
from pipelines.simulate.scenario import sample_batch, simulate_batch

BATCH = 24
MIN_GAP_S = 3.0
#: per-axis standard deviation of logging noise: (x, y, heading, speed) in m, m, rad, m/s
EGO_NOISE = (0.03, 0.03, 0.003, 0.05)
TRAFFIC_NOISE = (0.15, 0.08, 0.01, 0.15)


@dataclass
class Session:
    """Frames of one log (with integer `step` = t * rate_hz) and its ground truth."""

    log_id: str
    driver_id: str
    rate_hz: float
    frames: pl.DataFrame
    scenarios: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)

    @property
    def completed(self) -> int:
        return sum(s["lane_changes"] for s in self.scenarios)

    @property
    def aborted(self) -> int:
        return sum(s["aborted"] for s in self.scenarios)

    @property
    def duration(self) -> float:
        return float(self.frames["t"].max()) if self.frames.height else 0.0


def build_session(subject: Subject, log_id: str, target: int, rate_hz: float,
                  rng: np.random.Generator) -> Session:
    """Simulate scenarios until `target` ego lane changes are completed (at least one scenario)."""
    dt = 1.0 / rate_hz
    picked: list[tuple] = []
    done = 0
    max_batches = 20 + 4 * target
    for _ in range(max_batches):
        batch = sample_batch(rng, subject, BATCH, rate_hz)
        result = simulate_batch(subject, batch, rng, dt)
        for b in range(batch.n):
            picked.append((result, b))
            done += int(result.completed[b])
            if done >= target:
                break
        if done >= target:
            break
    else:
        raise ErsError(f"{log_id}: {done} of {target} lane changes after {max_batches} batches "
                       "of scenarios; the driver model never changes lanes")
    return _assemble(subject, log_id, picked, rate_hz, rng)


def _assemble(subject: Subject, log_id: str, picked, rate_hz: float, rng) -> Session:
    gap_min = math.ceil(MIN_GAP_S * rate_hz)
    parts = []
    scenarios, events = [], []
    step0 = 0
    for idx, (res, b) in enumerate(picked):
        sc = res.batch
        n = int(res.steps[b])
        on = np.concatenate([[True], sc.active[b]])
        agents = np.flatnonzero(on)
        names = ["ego"] + [f"s{idx + 1:03d}_v{j}" for j in agents[1:]]
        k = len(agents)
        step = np.repeat(np.arange(step0, step0 + n), k)
        pick = (slice(0, n), b, agents)
        blink = np.zeros((n, k), dtype=np.int8)
        blink[:, 0] = res.blinker[:n, b]
        parts.append({
            "step": step, "agent": np.tile(np.array(names, dtype=object), n),
            "is_ego": np.tile(agents == 0, n),
            "x": res.x[pick].ravel(), "y": res.y[pick].ravel(),
            "heading": res.heading[pick].ravel(), "speed": res.speed[pick].ravel(),
            "lane": res.lane[pick].ravel(), "blink": blink.ravel(),
        })
        t0 = step0 / rate_hz
        lc = [e for e in res.events if e["scenario"] == b]
        scenarios.append({
            "scenario": idx + 1, "t_start": round(t0, 3),
            "t_end": round((step0 + n - 1) / rate_hz, 3),
            "vehicles": int(k - 1), "ego_start_lane": int(sc.ego_lane[b]),
            "lead_final_speed": round(float(sc.v_final[b, 0]), 2) if sc.active[b, 0] else None,
            "lane_changes": int(res.completed[b]), "aborted": int(res.aborted[b]),
        })
        for e in lc:
            events.append({
                "scenario": idx + 1, "direction": e["direction"], "status": e["status"],
                **{key: (None if e[key] is None else round(t0 + e[key], 3)) for key in
                   ("t_decision", "t_blinker", "t_move", "t_cross", "t_end")},
                **({"t_abort": round(t0 + e["t_abort"], 3)} if "t_abort" in e else {}),
                "duration": round(e["duration"], 3),
            })
        step0 += n + gap_min + int(rng.integers(0, int(2 * rate_hz) + 1))
    cols = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    ego = cols["is_ego"]
    _add_noise(cols, ego, rng)
    blink = cols.pop("blink")
    blinker = np.where(blink > 0, "left", np.where(blink < 0, "right", "none")).astype(object)
    blinker[~ego] = None
    frames = pl.DataFrame({
        "step": cols["step"],
        "t": cols["step"] / rate_hz,
        "agent_id": pl.Series(cols["agent"], dtype=pl.String),
        "is_ego": ego,
        "x": cols["x"], "y": cols["y"], "heading": cols["heading"], "speed": cols["speed"],
        "blinker": pl.Series(blinker, dtype=pl.String),
        "lane": pl.Series(cols["lane"], dtype=pl.Int32),
    })
    return Session(log_id=log_id, driver_id=subject.driver_id, rate_hz=rate_hz, frames=frames,
                   scenarios=scenarios, events=events)


def _add_noise(cols: dict, ego: np.ndarray, rng) -> None:
    """Logging noise, smaller for the ego's own localisation than for tracked traffic."""
    size = len(ego)
    for key, e_sd, t_sd in zip(("x", "y", "heading", "speed"), EGO_NOISE, TRAFFIC_NOISE):
        cols[key] = cols[key] + rng.standard_normal(size) * np.where(ego, e_sd, t_sd)
    cols["speed"] = np.abs(cols["speed"])
    cols["heading"] = np.angle(np.exp(1j * cols["heading"]))


__all__ = ["Session", "build_session"]
