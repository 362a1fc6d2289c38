"""Scenarios of the paper's lane-change experiment, simulated a batch at a time.

A scenario is 20-40 s on a straight two-lane one-way road: the ego (a subject) tries to hold
its desired speed among one to three traffic vehicles whose speeds change from an initial to a
final value at a random time. A scenario is drawn to last 30-40 s and is reset 4-8 s after the
ego has returned to the right lane (but not before 20 s). A lead vehicle that slows down makes the subject overtake when the
other lane has room (MOBIL); a lead that stays fast needs no lane change; three vehicles can
force several. Traffic is IDM-driven and keeps its lane; it reacts to the ego as soon as the ego
starts moving into its lane.

All scenarios of a batch advance in lockstep as numpy arrays of shape (batch, agents), agent 0
being the ego, so the per-step cost is a fixed few dozen array operations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipelines.simulate import _lateral
from pipelines.simulate.drivers import Subject, idm, mobil_safe, mobil_wants

LANE_WIDTH = 3.7
LANE_CENTRES = np.array([1.85, 5.55])
VEHICLE_LENGTH = 4.5
N_TRAFFIC = 3

KEEP, PENDING, CHANGE, ABORT, DRIFT_OUT, DRIFT_BACK = range(6)
MIN_DURATION = 20.0
#: no new lane change or drift this close to the end of a scenario (s), so all finish inside it
END_MARGIN = 7.0


@dataclass
class ScenarioBatch:
    """Initial conditions and traffic scripts of `n` scenarios (arrays, one row per scenario)."""

    n: int
    steps: np.ndarray
    ego_lane: np.ndarray
    ego_x0: np.ndarray
    ego_v0: np.ndarray
    ego_vdes: np.ndarray
    active: np.ndarray      # (n, 3) traffic slot used
    lane: np.ndarray        # (n, 3)
    x0: np.ndarray
    v_init: np.ndarray
    v_final: np.ndarray
    t_change: np.ndarray
    ramp_time: np.ndarray
    y_offset: np.ndarray
    headway: np.ndarray
    a_max: np.ndarray
    b_comf: np.ndarray
    s0: np.ndarray


@dataclass
class BatchResult:
    """True (noise-free) states per step, ego blinker, lane-change events and counts."""

    batch: ScenarioBatch
    steps: np.ndarray       # (n,) steps actually run (a scenario may end early, see above)
    x: np.ndarray           # (steps, n, 4), agent 0 = ego
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    lane: np.ndarray        # (steps, n, 4) int
    blinker: np.ndarray     # (steps, n) int8: 0 none, 1 left, -1 right
    completed: np.ndarray   # (n,) completed ego lane changes
    aborted: np.ndarray
    events: list[dict] = field(default_factory=list)


def sample_batch(rng: np.random.Generator, subject: Subject, n: int, rate_hz: float
                 ) -> ScenarioBatch:
    """Draw `n` scenarios: the varied parameters are those the paper lists (ego start speed and
    lane, number and placement of vehicles, their initial and final speeds)."""
    u = rng.uniform
    steps = np.round(u(30.0, 40.0, n) * rate_hz).astype(np.int64)
    ego_lane = (rng.random(n) < 0.3).astype(np.int64)
    vdes = np.clip(subject.desired_speed + u(-0.5, 0.5, n), 15.0, 20.0)
    ego_v0 = np.clip(vdes + u(-3.0, 1.0, n), 12.0, 20.0)
    n_traffic = rng.choice([1, 2, 3], size=n, p=[0.35, 0.4, 0.25])
    active = np.arange(N_TRAFFIC)[None, :] < n_traffic[:, None]
    # slot 0: a lead in the ego's lane, usually slowing down; slot 1: a vehicle in the other
    # lane, ahead or behind; slot 2: often a second slow vehicle further up the right lane
    # (overtake, return, overtake again), else anywhere
    second = rng.random(n) < 0.5
    lane = np.stack([ego_lane, 1 - ego_lane, np.where(second, 0, rng.integers(0, 2, n))], axis=1)
    lo = np.column_stack([np.full(n, 15.0), np.full(n, -60.0), np.where(second, 110.0, -50.0)])
    hi = np.column_stack([np.full(n, 50.0), np.full(n, 60.0), np.where(second, 180.0, 120.0)])
    x0 = u(lo, hi)
    v_init = np.column_stack([vdes + u(-6.0, -1.0, n), u(12.0, 22.0, n),
                              np.where(second, u(11.0, 15.0, n), u(12.0, 22.0, n))])
    slows = rng.random(n) < 0.85
    v_final = np.column_stack([np.where(slows, u(11.0, 14.5, n), u(16.0, 24.0, n)),
                               u(11.0, 24.0, n),
                               np.where(second, u(11.0, 15.0, n), u(11.0, 24.0, n))])
    t_change = u(0.0, 12.0, (n, N_TRAFFIC))
    ramp_time = np.maximum(np.abs(v_final - v_init) / u(0.4, 1.5, (n, N_TRAFFIC)), 0.1)
    ego_x0 = u(0.0, 2.0, n)
    for _ in range(40):
        bad = _crowded(ego_x0, ego_v0, ego_lane, x0, v_init, lane, active)
        if not bad.any():
            break
        x0 = np.where(bad, u(lo, hi), x0)
    active &= ~_crowded(ego_x0, ego_v0, ego_lane, x0, v_init, lane, active)
    return ScenarioBatch(
        n=n, steps=steps, ego_lane=ego_lane, ego_x0=ego_x0, ego_v0=ego_v0, ego_vdes=vdes,
        active=active, lane=lane, x0=x0, v_init=v_init, v_final=v_final, t_change=t_change,
        ramp_time=ramp_time, y_offset=u(-0.2, 0.2, (n, N_TRAFFIC)),
        headway=u(1.0, 1.6, (n, N_TRAFFIC)), a_max=u(1.0, 1.8, (n, N_TRAFFIC)),
        b_comf=u(1.5, 2.5, (n, N_TRAFFIC)), s0=u(1.5, 2.5, (n, N_TRAFFIC)),
    )


def _crowded(ego_x0, ego_v0, ego_lane, x0, v_init, lane, active):
    """Traffic slots placed too close to a vehicle ahead of or behind them in the same lane.

    "Too close" is a gap below a safe following distance for the closing speed, so no scenario
    starts with a crash that no driver could avoid.
    """
    xs = np.column_stack([ego_x0, x0])
    vs = np.column_stack([ego_v0, v_init])
    lanes = np.column_stack([ego_lane, lane])
    on = np.column_stack([np.ones_like(ego_x0, dtype=bool), active])
    bad = np.zeros_like(active)
    for j in range(1, N_TRAFFIC + 1):
        for i in range(j):
            same = on[:, i] & on[:, j] & (lanes[:, i] == lanes[:, j])
            behind_j = xs[:, j] < xs[:, i]
            xf = np.where(behind_j, xs[:, j], xs[:, i])
            xl = np.where(behind_j, xs[:, i], xs[:, j])
            vf = np.where(behind_j, vs[:, j], vs[:, i])
            vl = np.where(behind_j, vs[:, i], vs[:, j])
            need = 8.0 + 1.0 * vf + np.maximum(0.0, vf - vl) ** 2 / 6.0
            bad[:, j - 1] |= same & (xl - xf - VEHICLE_LENGTH < need)
    return bad


def simulate_batch(subject: Subject, sc: ScenarioBatch, rng: np.random.Generator,
                   dt: float) -> BatchResult:
    """Advance every scenario of the batch to its end; return true states and events."""
    n, steps = sc.n, int(sc.steps.max())
    ones = np.ones(n)
    x = np.column_stack([sc.ego_x0, sc.x0])
    v = np.column_stack([sc.ego_v0, sc.v_init])
    active = np.column_stack([np.ones(n, dtype=bool), sc.active])
    params = [np.column_stack([ones * ego, tr]) for ego, tr in (
        (subject.time_headway, sc.headway), (subject.max_accel, sc.a_max),
        (subject.comfort_decel, sc.b_comf), (subject.standstill_gap, sc.s0))]
    lane_tr = sc.lane
    n_steps = sc.steps.copy()
    t_end = n_steps * dt
    rows = np.arange(n)
    not_self = ~np.eye(N_TRAFFIC + 1, dtype=bool)

    # ego lateral state: one quintic segment at a time
    mode = np.full(n, KEEP)
    lane_from = sc.ego_lane.copy()
    lane_to = sc.ego_lane.copy()
    centre = LANE_CENTRES[lane_from]
    coef = _lateral.coefficients(centre, 0 * ones, 0 * ones, centre, ones)
    seg_t0 = np.zeros(n)
    seg_d = ones.copy()
    pend_d = ones.copy()
    t_move = np.full(n, np.inf)
    t_on = np.full(n, np.inf)
    t_off = np.full(n, -np.inf)
    t_abort = np.full(n, np.inf)
    blink_dir = np.zeros(n, dtype=np.int8)
    eligible = rng.uniform(2.0, 5.0, n)
    hold = np.zeros(n, dtype=np.int64)
    next_drift = rng.exponential(60.0 / subject.drift_rate, n)
    event = np.full(n, -1)
    events: list[dict] = []
    completed = np.zeros(n, dtype=np.int64)
    aborted = np.zeros(n, dtype=np.int64)

    wander = np.zeros(n)
    wander_v = np.zeros(n)
    kicks = rng.standard_normal((steps, n))
    tau_u = 1.0
    kick = subject.steering_noise * np.sqrt(2.0 * dt / tau_u)
    react_steps = max(1, round(subject.reaction_time / dt))
    lag = min(1.0, dt / max(0.5 * subject.reaction_time, dt))
    a_ego = np.zeros(n)

    out_x = np.empty((steps, n, N_TRAFFIC + 1))
    out_y = np.empty_like(out_x)
    out_h = np.empty_like(out_x)
    out_v = np.empty_like(out_x)
    out_lane = np.empty(out_x.shape, dtype=np.int64)
    out_blink = np.zeros((steps, n), dtype=np.int8)
    y_tr = LANE_CENTRES[lane_tr] + sc.y_offset

    for k in range(steps):
        t = k * dt
        if k >= n_steps.max():
            break
        live = k < n_steps
        y, vy, ay, _ = _lateral.evaluate(coef, seg_t0, seg_d, t)
        seg_done = (t - seg_t0) >= seg_d - 1e-9

        # --- maneuver state transitions --------------------------------------------------
        fin = (mode == CHANGE) & seg_done
        if fin.any():
            mode[fin] = KEEP
            lane_from[fin] = lane_to[fin]
            completed[fin] += 1
            eligible[fin] = t + rng.uniform(1.0, 3.0, fin.sum())
            # back in the right lane: the run is reset a few seconds later (not before 20 s),
            # as a simulator operator would once the maneuver is over
            returned = fin & (lane_to == 0)
            reset_at = np.maximum(MIN_DURATION, t + rng.uniform(4.0, 8.0, returned.sum()))
            n_steps[returned] = np.minimum(n_steps[returned],
                                           np.ceil(reset_at / dt - 1e-9).astype(np.int64))
            t_end = n_steps * dt
            for b in np.flatnonzero(fin):
                events[event[b]]["status"] = "completed"
                events[event[b]]["t_end"] = t
        fin = (mode == ABORT) & seg_done
        if fin.any():
            mode[fin] = KEEP
            lane_to[fin] = lane_from[fin]
            eligible[fin] = t + rng.uniform(3.0, 6.0, fin.sum())
            for b in np.flatnonzero(fin):
                events[event[b]]["t_end"] = t
        fin = (mode == DRIFT_BACK) & seg_done
        mode[fin] = KEEP
        fin = (mode == DRIFT_OUT) & seg_done
        if fin.any():
            m = fin.sum()
            seg_d[fin] = rng.uniform(1.0, 2.0, m)
            coef[fin] = _lateral.coefficients(y[fin], vy[fin], ay[fin],
                                              LANE_CENTRES[lane_from[fin]], seg_d[fin])
            seg_t0[fin] = t
            mode[fin] = DRIFT_BACK
        start = (mode == PENDING) & (t >= t_move - 1e-9)
        if start.any():
            coef[start] = _lateral.coefficients(y[start], 0 * y[start], 0 * y[start],
                                                LANE_CENTRES[lane_to[start]], pend_d[start])
            seg_t0[start] = t_move[start]
            seg_d[start] = pend_d[start]
            mode[start] = CHANGE
            y, vy, ay, _ = _lateral.evaluate(coef, seg_t0, seg_d, t)
        stop = (mode == CHANGE) & (t >= t_abort)
        if stop.any():
            m = stop.sum()
            back = rng.uniform(1.5, 2.5, m)
            origin = LANE_CENTRES[lane_from[stop]]
            c = _lateral.coefficients(y[stop], vy[stop], ay[stop], origin, back)
            for _ in range(4):  # a quicker return overshoots less; never cross the line
                over = _lateral.peak_offset(c, origin) > 1.5
                if not over.any():
                    break
                back = np.where(over, back * 0.8, back)
                c = _lateral.coefficients(y[stop], vy[stop], ay[stop], origin, back)
            coef[stop] = c
            seg_t0[stop] = t
            seg_d[stop] = back
            mode[stop] = ABORT
            t_abort[stop] = np.inf
            t_off[stop] = np.minimum(t_off[stop], t + rng.uniform(0.2, 0.6, m))
            never_on = stop & (t_on > t)
            t_on[never_on] = np.inf
            aborted[stop] += 1
            for b in np.flatnonzero(stop):
                events[event[b]]["status"] = "aborted"
                events[event[b]]["t_abort"] = t
                if never_on[b]:
                    events[event[b]]["t_blinker"] = None

        # --- lateral wander (steering noise), damped while changing lanes ----------------
        tau_w = np.where((mode == CHANGE) | (mode == ABORT), 0.6, 3.0)
        wander_v += -wander_v * dt / tau_u + kick * kicks[k]
        wander_rate = wander_v - wander / tau_w
        wander = np.clip(wander + wander_rate * dt, -0.35, 0.35)
        y_ego = y + wander
        vy_ego = vy + wander_rate
        lane_ego = (y_ego >= LANE_WIDTH).astype(np.int64)

        # --- who leads whom, per lane ------------------------------------------------------
        moving = (mode == CHANGE) | (mode == ABORT)
        occ = np.zeros((n, N_TRAFFIC + 1, 2), dtype=bool)
        occ[rows, 0, lane_from] = True
        occ[moving, 0, :] = True
        occ[:, 1:, 0] = active[:, 1:] & (lane_tr == 0)
        occ[:, 1:, 1] = active[:, 1:] & (lane_tr == 1)
        dx = x[:, None, :] - x[:, :, None]                    # dx[b, i, j] = x_j - x_i
        cand = ((dx > 0) & not_self)[..., None] & occ[:, None, :, :]
        gaps = np.where(cand, dx[..., None] - VEHICLE_LENGTH, np.inf)
        lead_j = gaps.argmin(axis=2)                          # (n, agents, lanes)
        lead_gap = np.take_along_axis(gaps, lead_j[:, :, None, :], axis=2)[:, :, 0, :]
        lead_v = np.take_along_axis(np.broadcast_to(v[:, None, :, None], gaps.shape),
                                    lead_j[:, :, None, :], axis=2)[:, :, 0, :]
        v0 = np.column_stack([sc.ego_vdes, sc.v_init + (sc.v_final - sc.v_init)
                              * np.clip((t - sc.t_change) / sc.ramp_time, 0.0, 1.0)])
        acc_lane = idm(v[..., None], v0[..., None], lead_gap, lead_v,
                       *(p[..., None] for p in params))
        acc_tr = np.take_along_axis(acc_lane[:, 1:, :], lane_tr[..., None], axis=2)[..., 0]
        acc_cur = acc_lane[rows, 0, lane_from]
        acc_cmd = np.where(moving, acc_lane[:, 0, :].min(axis=1), acc_cur)

        # --- MOBIL lane-change decision ----------------------------------------------------
        can = (mode == KEEP) & (t >= eligible) & (t <= t_end - END_MARGIN) & live
        if can.any():
            decide = _mobil(subject, can, x, v, v0, params, lane_from, lane_tr, active,
                            lead_gap, lead_v, acc_lane, acc_tr, acc_cur)
            hold = np.where(decide, hold + 1, 0)
            go = hold >= react_steps
        else:
            hold[:] = 0
            go = np.zeros(n, dtype=bool)
        if go.any():
            m = go.sum()
            dur = np.clip(subject.lc_duration + rng.normal(0.0, 0.4, m), 3.0, 6.0)
            lead = np.clip(subject.blinker_lead + rng.normal(0.0, 0.15, m), 1.1, 1.9)
            forgot = rng.random(m) < subject.forget_rate
            gives_up = rng.random(m) < subject.abort_rate
            abort_tau = rng.uniform(0.12, 0.32, m)
            off_frac = rng.uniform(0.3, 0.9, m)
            tm = t + np.maximum(0.0, lead - dur / 2)
            t_move[go] = tm
            pend_d[go] = dur
            t_on[go] = np.where(forgot, np.inf, tm + dur / 2 - lead)
            t_off[go] = tm + dur / 2 * (1 + off_frac)
            t_abort[go] = np.where(gives_up, tm + abort_tau * dur, np.inf)
            lane_to[go] = 1 - lane_from[go]
            blink_dir[go] = np.where(lane_to[go] > lane_from[go], 1, -1)
            mode[go] = PENDING
            hold[go] = 0
            for i, b in enumerate(np.flatnonzero(go)):
                event[b] = len(events)
                events.append({
                    "scenario": int(b), "direction": "left" if blink_dir[b] > 0 else "right",
                    "t_decision": t, "t_blinker": None if forgot[i] else float(t_on[b]),
                    "t_move": float(tm[i]), "t_cross": float(tm[i] + dur[i] / 2),
                    "duration": float(dur[i]), "blinker_lead": None if forgot[i] else
                    float(lead[i]), "status": "incomplete", "t_end": None,
                })

        # --- distracted drift towards the lane edge ----------------------------------------
        due = (mode == KEEP) & (t >= next_drift)
        if due.any():
            ok = due & (hold == 0) & (t <= t_end - END_MARGIN)
            m = ok.sum()
            if m:
                side = np.where(rng.random(m) < 0.5, -1.0, 1.0)
                target = LANE_CENTRES[lane_from[ok]] + side * rng.uniform(0.6, 1.25, m)
                seg_d[ok] = rng.uniform(2.5, 5.0, m)
                coef[ok] = _lateral.coefficients(y[ok], vy[ok], ay[ok], target, seg_d[ok])
                seg_t0[ok] = t
                mode[ok] = DRIFT_OUT
            next_drift[due] = t + rng.exponential(60.0 / subject.drift_rate, due.sum())

        # --- record this step (true values; sensor noise is added by the caller) -----------
        out_x[k] = x
        out_y[k, :, 0] = y_ego
        out_y[k, :, 1:] = y_tr
        out_h[k, :, 0] = np.arctan2(vy_ego, np.maximum(v[:, 0], 0.1))
        out_h[k, :, 1:] = 0.0
        out_v[k, :, 0] = np.hypot(v[:, 0], vy_ego)
        out_v[k, :, 1:] = v[:, 1:]
        out_lane[k, :, 0] = lane_ego
        out_lane[k, :, 1:] = lane_tr
        out_blink[k] = np.where((t >= t_on) & (t < t_off), blink_dir, 0)

        # --- longitudinal update -----------------------------------------------------------
        a_ego = a_ego + (acc_cmd - a_ego) * lag
        urgent = acc_cmd < np.minimum(a_ego, -subject.comfort_decel)
        a_ego = np.clip(np.where(urgent, acc_cmd, a_ego), -9.0, 3.0)
        acc = np.column_stack([a_ego, np.clip(acc_tr, -9.0, 3.0)])
        v_next = v + acc * dt
        halts = v_next < 0
        step = np.where(halts, -v**2 / (2 * np.minimum(acc, -1e-9)), v * dt + 0.5 * acc * dt**2)
        x = x + step
        v = np.maximum(v_next, 0.0)

    return BatchResult(batch=sc, steps=n_steps, x=out_x, y=out_y, heading=out_h, speed=out_v, lane=out_lane,
                       blinker=out_blink, completed=completed, aborted=aborted, events=events)


def _mobil(subject, can, x, v, v0, params, lane_from, lane_tr, active, lead_gap, lead_v,
           acc_lane, acc_tr, acc_cur):
    """Rows where changing to the other lane is both wanted and safe, right now."""
    n = len(can)
    rows = np.arange(n)
    cur, tgt = lane_from, 1 - lane_from
    tr = np.s_[:, 1:]
    dx = x[tr] - x[:, :1]                                   # traffic ahead > 0
    # new follower: nearest traffic behind the ego in the target lane
    in_tgt = active[tr] & (lane_tr == tgt[:, None]) & (dx < 0)
    nf = np.where(in_tgt, dx, -np.inf).argmax(axis=1)
    has_nf = in_tgt.any(axis=1)
    rear_gap = np.where(has_nf, -dx[rows, nf] - VEHICLE_LENGTH, np.inf)
    p_nf = [p[tr][rows, nf] for p in params]
    nf_new = idm(v[tr][rows, nf], v0[tr][rows, nf], rear_gap, v[:, 0], *p_nf)
    gain_nf = np.where(has_nf, nf_new - acc_tr[rows, nf], 0.0)
    # old follower: nearest traffic behind the ego in its own lane, which would follow the
    # ego's current leader instead of the ego
    in_cur = active[tr] & (lane_tr == cur[:, None]) & (dx < 0)
    of = np.where(in_cur, dx, -np.inf).argmax(axis=1)
    has_of = in_cur.any(axis=1)
    of_gap = lead_gap[rows, 0, cur] - dx[rows, of]
    p_of = [p[tr][rows, of] for p in params]
    of_new = idm(v[tr][rows, of], v0[tr][rows, of], of_gap, lead_v[rows, 0, cur], *p_of)
    gain_of = np.where(has_of, of_new - acc_tr[rows, of], 0.0)
    own_new = acc_lane[rows, 0, tgt]
    # drivers judge their own gain a few seconds ahead: a slower lead is overtaken before the
    # ego has had to brake for it, as people do
    ahead = np.maximum(lead_gap[:, 0, :] - np.maximum(v[:, :1] - lead_v[:, 0, :], 0.0)
                       * subject.anticipation, 0.1)
    own = idm(v[:, :1], v0[:, :1], ahead, lead_v[:, 0, :], *(p[:, :1] for p in params))
    wants = mobil_wants(own[rows, tgt] - own[rows, cur], gain_nf, gain_of,
                        politeness=subject.politeness,
                        threshold=subject.threshold, keep_right_bias=subject.keep_right_bias,
                        to_left=tgt > cur)
    safe = mobil_safe(np.where(has_nf, nf_new, 0.0), lead_gap[rows, 0, tgt], rear_gap, own_new,
                      safe_decel=subject.safe_decel,
                      accepted_front_gap=subject.accepted_front_gap,
                      accepted_rear_gap=subject.accepted_rear_gap)
    return can & wants & safe
