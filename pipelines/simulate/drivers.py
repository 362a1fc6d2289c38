"""Driver models: IDM car-following, MOBIL lane-change decisions, and per-subject parameters.

Every function works on numpy arrays of any shape, so a whole batch of scenarios advances in a
handful of array operations per time step instead of one Python object per vehicle.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: IDM acceleration exponent (the usual value; the model is not sensitive to it).
IDM_DELTA = 4.0


@dataclass(frozen=True)
class Subject:
    """One human driver's habits, drawn once from the seed and kept for all their sessions.

    Speeds in m/s, accelerations in m/s^2, gaps in m, times in s; rates per maneuver or per
    minute as named.
    """

    driver_id: str
    desired_speed: float       # speed the driver tries to hold (15-20 m/s, as in the paper)
    time_headway: float        # IDM T
    max_accel: float           # IDM a
    comfort_decel: float       # IDM b
    standstill_gap: float      # IDM s0
    politeness: float          # MOBIL p
    threshold: float           # MOBIL switching threshold (m/s^2)
    keep_right_bias: float     # MOBIL asymmetric bias towards the right lane (m/s^2)
    safe_decel: float          # MOBIL safety: deceleration the new follower must not exceed
    accepted_front_gap: float  # smallest gap to the new leader the driver accepts
    accepted_rear_gap: float   # smallest gap to the new follower the driver accepts
    lc_duration: float         # mean duration of the lateral motion of a lane change
    blinker_lead: float        # mean time from blinker onset to crossing the lane line
    anticipation: float        # how far ahead (s) the driver projects gaps when judging a change
    reaction_time: float       # how long an incentive must persist before acting; also accel lag
    steering_noise: float      # spread of the lateral wander velocity (m/s)
    abort_rate: float          # share of lane changes given up half-way
    forget_rate: float         # share of lane changes made without a blinker
    drift_rate: float          # distracted drifts towards the lane edge, per minute

    def as_dict(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def draw_subject(rng: np.random.Generator, driver_id: str) -> Subject:
    """A plausible driver: ranges follow the paper's setup and published IDM/MOBIL calibrations."""
    u = rng.uniform
    return Subject(
        driver_id=driver_id,
        desired_speed=float(u(15.5, 19.5)),
        time_headway=float(u(1.0, 1.8)),
        max_accel=float(u(1.0, 2.0)),
        comfort_decel=float(u(1.5, 2.5)),
        standstill_gap=float(u(1.5, 3.0)),
        politeness=float(u(0.0, 0.5)),
        threshold=float(u(0.05, 0.25)),
        keep_right_bias=float(u(0.3, 0.6)),
        safe_decel=float(u(3.0, 4.5)),
        accepted_front_gap=float(u(6.0, 14.0)),
        accepted_rear_gap=float(u(6.0, 18.0)),
        lc_duration=float(u(3.5, 5.5)),
        blinker_lead=float(u(1.25, 1.75)),
        anticipation=float(u(1.5, 3.5)),
        reaction_time=float(u(0.4, 1.2)),
        steering_noise=float(u(0.03, 0.09)),
        abort_rate=float(u(0.02, 0.07)),
        forget_rate=float(u(0.01, 0.05)),
        drift_rate=float(u(0.1, 0.6)),
    )


def idm(v, v0, gap, v_lead, headway, a_max, b_comf, s0, *, comfortable_above=False):
    """IDM acceleration; `gap` is bumper to bumper and may be `inf` (free road).

    Gaps are floored at 0.1 m so that an overlap found during a lane-change check yields a very
    strong braking demand rather than a sign flip. With `comfortable_above`, a driver faster
    than the desired speed (a lower limit has just come into force) slows at most at `b_comf`:
    the free-road term of Treiber and Kesting's improved IDM, -b (1 - (v0/v)^(a delta / b)),
    which meets the plain term with the same slope at v = v0. The plain term, a (1 - (v/v0)^4),
    asks -15 a at v = 2 v0: an emergency stop on an empty road.
    """
    s_star = s0 + np.maximum(0.0, v * headway + v * (v - v_lead) / (2.0 * np.sqrt(a_max * b_comf)))
    v0 = np.maximum(v0, 0.1)
    free = 1.0 - (v / v0) ** IDM_DELTA
    if comfortable_above:
        above = -(b_comf / a_max) * (1.0 - (v0 / np.maximum(v, v0)) ** (IDM_DELTA * a_max / b_comf))
        free = np.where(v > v0, above, free)
    interaction = (s_star / np.maximum(gap, 0.1)) ** 2
    return a_max * (free - interaction)


def mobil_wants(gain_self, gain_new_follower, gain_old_follower, *, politeness, threshold,
                keep_right_bias, to_left):
    """MOBIL incentive criterion with the keep-right asymmetry of right-hand traffic.

    Changing left must beat the threshold plus the bias; changing right only the threshold minus
    it, so a driver returns to the right lane once it is free (which yields overtake-and-return
    pairs, as drivers on two-lane roads do).
    """
    gain = gain_self + politeness * (gain_new_follower + gain_old_follower)
    bar = np.where(to_left, threshold + keep_right_bias, threshold - keep_right_bias)
    return gain > bar


def mobil_safe(new_follower_accel, new_leader_gap, new_follower_gap, own_accel, *, safe_decel,
               accepted_front_gap, accepted_rear_gap):
    """MOBIL safety criterion plus the driver's own minimum accepted gaps."""
    return ((new_follower_accel >= -safe_decel) & (own_accel >= -safe_decel)
            & (new_leader_gap >= accepted_front_gap) & (new_follower_gap >= accepted_rear_gap))
