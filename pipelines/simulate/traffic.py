"""Full traffic: a straight one-way highway on which every vehicle is a logged driver.

Vehicles (cars and trucks, each with its own habits) enter a section of 2-3 lanes at x = 0,
follow their leaders (IDM), change lanes (MOBIL incentive with the keep-right rule, plus gap
acceptance) with a minimum-jerk lateral motion of 2-6 s, and leave at x = length. Blinkers
follow human habits: most drivers signal before they move, some only once they are moving
(leads down to 0.5 s), some forget; a driver blocked by the target lane keeps signalling,
sometimes for 10 s and more, and either gets a gap (a long lead) or gives up (an aborted
episode: a blinker and no change). A temporary slow zone sends a congestion wave upstream.

All vehicles advance together as numpy arrays, one handful of array operations per step and
lane; ground truth (every lane-line crossing, every aborted blinker episode) comes from the
noise-free states. See docs/simulator.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter

from pipelines.simulate import _lateral
from pipelines.simulate.drivers import idm

CAR, TRUCK = 0, 1
#: world frame: +x along the road, y to the left, the right road edge at y = 0; lane k (0 =
#: rightmost) spans [k, k + 1) * lane_width, so the lane of a position is floor(y / width)
KEEP, WANT, MOVE = 0, 1, 2


@dataclass(frozen=True)
class TrafficSpec:
    """What one traffic log looks like (the defaults are the test bed's)."""

    lanes: int = 3
    lane_width: float = 3.7
    length_m: float = 3000.0
    duration_s: float = 240.0
    vehicles: int = 180          # vehicles seen in the log, approximately (sets the inflow)
    truck_share: float = 0.12
    warmup_s: float = 30.0       # simulated before the log starts, so the log opens on traffic
    rate_hz: float = 10.0
    slowdown: bool = True        # a temporary slow zone (congestion wave)

    def __post_init__(self):
        from pipelines.errors import UsageError

        if self.lanes not in (2, 3):
            raise UsageError(f"traffic lanes must be 2 or 3, got {self.lanes}")
        if not 10.0 <= self.duration_s <= 3600.0:
            raise UsageError(f"traffic duration must be 10-3600 s, got {self.duration_s}")
        if self.vehicles < 1:
            raise UsageError("traffic vehicles must be at least 1")
        if not 200.0 <= self.length_m <= 20000.0:
            raise UsageError(f"traffic road length must be 200-20000 m, got {self.length_m}")


@dataclass
class TrafficLog:
    """True states per logged step (shape (steps, vehicles), NaN where a vehicle is absent),
    each vehicle's constants, and the ground truth of lane changes and aborted blinkers."""

    log_id: str
    spec: TrafficSpec
    vehicles: dict[str, np.ndarray]     # per vehicle: id, driver, class, length, width, v0 ...
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    ax: np.ndarray
    lane: np.ndarray                    # int8, -1 absent
    blinker: np.ndarray                 # int8: 1 left, -1 right, 0 off
    lane_changes: list[dict] = field(default_factory=list)
    aborted: list[dict] = field(default_factory=list)
    interventions: int = 0              # overlaps the safety net had to resolve (0 expected)

    @property
    def present(self) -> np.ndarray:
        return self.lane >= 0

    @property
    def dt(self) -> float:
        return 1.0 / self.spec.rate_hz


def _population(rng, n: int, spec: TrafficSpec) -> dict[str, np.ndarray]:
    """Each vehicle's type and its driver's habits (one driver per vehicle)."""
    u = rng.uniform
    truck = rng.random(n) < spec.truck_share
    habit = rng.random(n)
    car_v0 = np.clip(rng.normal(32.0, 5.0, n), 21.0, 42.0)
    return {
        "truck": truck,
        "length": np.where(truck, u(12.0, 18.5, n), u(3.9, 5.2, n)),
        "width": np.where(truck, u(2.4, 2.6, n), u(1.7, 2.0, n)),
        "v0": np.where(truck, u(22.0, 25.5, n), car_v0),
        "T": np.where(truck, u(1.4, 2.2, n), u(0.9, 1.8, n)),
        "a_max": np.where(truck, u(0.4, 0.8, n), u(1.0, 2.0, n)),
        "b": np.where(truck, u(1.2, 2.0, n), u(1.5, 2.5, n)),
        "s0": u(1.5, 3.0, n),
        "politeness": u(0.0, 0.5, n),
        "threshold": u(0.1, 0.3, n),
        "bias": u(0.2, 0.5, n),              # keep-right asymmetry (m/s^2)
        "b_safe": u(3.0, 4.5, n),
        "lc_dur": np.where(truck, u(4.0, 6.0, n), u(2.5, 5.5, n)),
        "reaction": u(0.5, 1.5, n),
        # blinker this long before moving (early signallers): most 0.5-3 s, some signal
        # far ahead (3-8 s, and 8-13 s), as drivers do who see the slow truck coming
        "pre_signal": np.select([habit < 0.72, habit < 0.9],
                                [u(0.5, 3.0, n), u(3.0, 8.0, n)], u(8.0, 13.0, n)),
        "late": rng.random(n) < 0.25,        # signals only once moving
        "forget": u(0.0, 0.15, n),           # share of changes without a blinker
        "patience": u(4.0, 12.0, n),         # how long a blocked driver keeps signalling
        "wander": u(0.03, 0.08, n),          # lateral wander velocity spread (m/s)
        "heading_sd": np.deg2rad(u(0.5, 2.0, n)),
        "speed_sd": u(0.05, 0.25, n),
    }


def simulate_traffic(log_id: str, spec: TrafficSpec, rng: np.random.Generator) -> TrafficLog:
    """Simulate one log; same generator state, same log."""
    dt = 1.0 / spec.rate_hz
    n_lanes, width, length = spec.lanes, spec.lane_width, spec.length_m
    v_mean = 29.0
    flow = spec.vehicles / (spec.duration_s + length / v_mean)   # vehicles per second
    warm = int(round(spec.warmup_s * spec.rate_hz))
    steps = warm + int(round(spec.duration_s * spec.rate_hz))
    t_first = -warm * dt

    # the initial population, spread over the road, then Poisson arrivals at x = 0
    n_init = max(1, int(round(flow * length / v_mean)))
    arrivals = t_first + np.cumsum(rng.exponential(1.0 / flow, int(flow * steps * dt * 1.5) + 20))
    arrivals = arrivals[arrivals < t_first + steps * dt]
    n = n_init + len(arrivals)
    p = _population(rng, n, spec)
    truck_top = 0 if n_lanes == 2 else 1            # trucks keep to the right lane(s)
    top = np.where(p["truck"], truck_top, n_lanes - 1)
    speedy = (p["v0"] - 21.0) / 21.0 * n_lanes + rng.uniform(-0.8, 0.8, n)
    entry_lane = np.clip(np.floor(speedy), 0, top).astype(np.int64)
    entry_lane[p["truck"]] = 0
    sched = np.concatenate([np.full(n_init, -np.inf), arrivals])

    x = np.full(n, np.nan)
    v = np.zeros(n)
    lane = entry_lane.copy()
    for k in range(n_lanes):            # initial vehicles spread along the road, lane by lane
        ids = np.flatnonzero((np.arange(n) < n_init) & (lane == k))
        spacing = length / max(ids.size, 1)
        pos = length - rng.uniform(0.0, spacing)
        for i in ids:
            v[i] = min(p["v0"][i], 24.0 + 3.0 * k) * rng.uniform(0.9, 1.0)
            x[i] = pos
            safe = p["length"][i] + p["s0"][i] + 1.3 * v[i] * p["T"][i]
            pos -= max(safe, spacing * rng.uniform(0.6, 1.4))
        drop = ids[x[ids] < 0]
        x[drop] = np.nan
        sched[drop] = t_first                    # those that did not fit enter at x = 0
    status = np.where(np.isfinite(x), 1, 0)      # 0 waiting, 1 on the road, 2 gone

    centre = (np.arange(n_lanes) + 0.5) * width
    mode = np.zeros(n, np.int8)
    want_dir = np.zeros(n, np.int64)
    t_want = np.zeros(n)
    desire_run = np.zeros(n)
    desire_dir = np.zeros(n, np.int64)
    safe_run = np.zeros(n)
    lost_run = np.zeros(n)
    cooldown = np.full(n, t_first) + rng.uniform(0.0, 5.0, n)
    signalled = np.zeros(n, bool)
    pre = np.zeros(n)
    patience = np.zeros(n)
    on_t = np.full(n, np.inf)
    off_t = np.full(n, np.inf)
    bl_dir = np.zeros(n, np.int8)
    move_t = np.zeros(n)
    move_d = np.ones(n)
    move_from = np.zeros(n, np.int64)
    move_to = np.zeros(n, np.int64)
    coef = np.zeros((n, 6))
    event_of = np.full(n, -1)
    off = np.zeros(n)          # lateral wander offset from the lane centre
    off_v = np.zeros(n)
    y = np.where(np.isfinite(x), centre[np.minimum(lane, n_lanes - 1)], np.nan)
    vy = np.zeros(n)
    a = np.zeros(n)

    log_steps = steps - warm
    rec = {k: np.full((log_steps, n), np.nan) for k in ("x", "y", "vx", "vy", "ax")}
    rec_lane = np.full((log_steps, n), -1, np.int8)
    rec_blink = np.zeros((log_steps, n), np.int8)
    events: list[dict] = []
    aborted: list[dict] = []
    interventions = 0

    zone = (0.7 * length, 0.78 * length)
    zone_t = (t_first + spec.warmup_s + 0.2 * spec.duration_s,
              t_first + spec.warmup_s + 0.55 * spec.duration_s)
    zone_cap = 8.0

    for step in range(steps):
        t = t_first + step * dt
        _enter(t, sched, status, x, v, y, lane, entry_lane, centre, p, n_lanes)
        act = np.flatnonzero(status == 1)
        if act.size == 0:
            continue
        xa, va, la, lna = x[act], v[act], p["length"][act], lane[act]
        moving = mode[act] == MOVE
        occ = np.zeros((n_lanes, act.size), bool)
        occ[lna, np.arange(act.size)] = True
        occ[move_from[act][moving], np.flatnonzero(moving)] = True
        occ[move_to[act][moving], np.flatnonzero(moving)] = True
        lead, foll = _neighbours(xa, occ)
        v0 = p["v0"][act]
        if spec.slowdown and zone_t[0] <= t < zone_t[1]:
            d = zone[0] - xa
            cap = np.where(d > 0, np.sqrt(zone_cap**2 + 2.0 * 1.2 * np.maximum(d, 0)), zone_cap)
            v0 = np.where(xa < zone[1], np.minimum(v0, cap), v0)
        pars = {k: p[k][act] for k in ("T", "a_max", "b", "s0")}

        def accel(li):
            """IDM acceleration of every vehicle behind the leaders `li` (-1: free road)."""
            has = li >= 0
            gap = np.where(has, xa[li] - xa - 0.5 * (la[li] + la), np.inf)
            return idm(va, v0, gap, np.where(has, va[li], va), pars["T"], pars["a_max"],
                       pars["b"], pars["s0"], comfortable_above=True), gap

        own = np.arange(act.size)
        a_cur, _ = accel(lead[lna, own])
        other = np.where(lna == move_from[act], move_to[act], move_from[act])
        a_oth, _ = accel(lead[other, own])
        acc = np.where(moving, np.minimum(a_cur, a_oth), a_cur)
        acc = np.clip(acc, -9.0, pars["a_max"])

        # lane-change decisions of those not moving
        idle = (mode[act] != MOVE) & (t >= cooldown[act])
        inc = np.full((2, act.size), -np.inf)
        safe = np.zeros((2, act.size), bool)
        blocked = np.zeros((2, act.size), bool)
        for j, d in enumerate((1, -1)):
            tgt = lna + d
            ok = idle & (tgt >= 0) & (tgt <= top[act])
            tg = np.clip(tgt, 0, n_lanes - 1)
            nl, nf = lead[tg, own], foll[tg, own]
            a_new, gap_f = accel(nl)
            has_f = nf >= 0
            fi = np.where(has_f, nf, 0)
            gap_r = np.where(has_f, xa - xa[fi] - 0.5 * (la + la[fi]), np.inf)
            vf = va[fi]
            a_f_after = np.where(has_f, idm(vf, v0[fi], gap_r, va, pars["T"][fi],
                                            pars["a_max"][fi], pars["b"][fi], pars["s0"][fi],
                                            comfortable_above=True), 0.0)
            f_gap_before = np.where(has_f & (nl >= 0),
                                    xa[np.maximum(nl, 0)] - xa[fi]
                                    - 0.5 * (la[np.maximum(nl, 0)] + la[fi]), np.inf)
            vfl = np.where(nl >= 0, va[np.maximum(nl, 0)], vf)
            a_f_before = np.where(has_f, idm(vf, v0[fi], f_gap_before, vfl, pars["T"][fi],
                                             pars["a_max"][fi], pars["b"][fi],
                                             pars["s0"][fi], comfortable_above=True), 0.0)
            gain = a_new - a_cur + p["politeness"][act] * (a_f_after - a_f_before)
            bar = p["threshold"][act] + (p["bias"][act] if d > 0 else -p["bias"][act])
            clear = (gap_f > 0) & (gap_r > 0)
            inc[j] = np.where(ok & clear, gain - bar, -np.inf)
            blocked[j] = ok & ~clear
            safe[j] = ok & clear & (a_f_after >= -p["b_safe"][act]) & \
                (gap_f >= pars["s0"] + 0.3 * va) & \
                (gap_r >= p["s0"][fi] + 0.3 * vf + 2.0 * np.maximum(vf - va, 0.0))

        m = mode[act]
        # KEEP: an incentive that persists for the reaction time becomes an intention
        best = np.argmax(inc, axis=0)
        best_inc = inc[best, own]
        best_dir = np.where(best == 0, 1, -1)
        keep = (m == KEEP) & idle
        wanting = keep & (best_inc > 0)
        same = wanting & (desire_dir[act] == best_dir)
        desire_run[act] = np.where(same, desire_run[act] + dt, np.where(wanting, dt, 0.0))
        desire_dir[act] = np.where(wanting, best_dir, 0)
        start_want = act[wanting & (desire_run[act] >= p["reaction"][act])]
        if start_want.size:
            k = start_want.size
            mode[start_want] = WANT
            want_dir[start_want] = desire_dir[start_want]
            t_want[start_want] = t
            safe_run[start_want] = 0.0
            lost_run[start_want] = 0.0
            signalled[start_want] = rng.random(k) >= p["forget"][start_want]
            early = signalled[start_want] & ~p["late"][start_want]
            pre[start_want] = np.where(
                early, np.minimum(p["pre_signal"][start_want] * rng.uniform(0.7, 1.3, k), 11.5),
                rng.uniform(0.2, 0.6, k))
            # blocked for longer than this, a driver gives up: leads stay within ~15 s
            patience[start_want] = np.clip(p["patience"][start_want] * rng.uniform(0.5, 1.4, k),
                                           pre[start_want] + rng.uniform(1.0, 4.0, k), 12.5)
            on_t[start_want] = np.where(early, t, np.inf)
            off_t[start_want] = np.inf
            bl_dir[start_want] = np.where(signalled[start_want], want_dir[start_want], 0)

        # WANT: wait for a gap; start moving, or give up
        w_loc = np.flatnonzero(mode[act] == WANT)
        if w_loc.size:
            wi = act[w_loc]
            j = np.where(want_dir[wi] > 0, 0, 1)
            # WANT vehicles are past their cooldown, so inc / safe / blocked cover them
            still = inc[j, w_loc] > -0.1
            blk = blocked[j, w_loc]
            sf = safe[j, w_loc]
            lost_run[wi] = np.where(still | blk, 0.0, lost_run[wi] + dt)
            safe_run[wi] = np.where(sf & still, safe_run[wi] + dt, 0.0)
            go = (safe_run[wi] >= 0.3) & (t - t_want[wi] >= pre[wi])
            give_up = ~go & ((lost_run[wi] >= 1.5) | (t - t_want[wi] >= patience[wi]))
            for i in wi[give_up]:
                if np.isfinite(on_t[i]) and on_t[i] <= t:
                    aborted.append({"agent": int(i), "direction": int(want_dir[i]),
                                    "t_onset": float(on_t[i]), "t_end": float(t),
                                    "from_lane": int(lane[i])})
            gu = wi[give_up]
            mode[gu] = KEEP
            on_t[gu] = np.inf
            bl_dir[gu] = 0
            cooldown[gu] = t + rng.uniform(2.0, 5.0, gu.size)
            desire_run[gu] = 0.0
            starters = wi[go]
            if starters.size:
                k = starters.size
                dur = np.clip(p["lc_dur"][starters] * rng.uniform(0.85, 1.15, k), 2.0, 6.0)
                tgt = lane[starters] + want_dir[starters]
                coef[starters] = _lateral.coefficients(y[starters], vy[starters], 0.0,
                                                       centre[tgt], dur)
                mode[starters] = MOVE
                move_t[starters] = t
                move_d[starters] = dur
                move_from[starters] = lane[starters]
                move_to[starters] = tgt
                late = signalled[starters] & ~np.isfinite(on_t[starters])
                on_t[starters] = np.where(
                    late, t + rng.uniform(0.0, 1.0, k) * np.maximum(0.5 * dur - 0.5, 0.0),
                    on_t[starters])
                off_t[starters] = np.where(signalled[starters],
                                           t + dur * rng.uniform(0.75, 1.0, k), np.inf)
                for i in starters:
                    event_of[i] = len(events)
                    events.append({"agent": int(i), "direction": int(want_dir[i]),
                                   "from_lane": int(lane[i]), "to_lane": int(move_to[i]),
                                   "t_decision": float(t_want[i]), "t_move": float(t),
                                   "duration": float(move_d[i]),
                                   "t_onset": float(on_t[i]) if signalled[i] else None,
                                   "t_cross": None})

        # longitudinal motion
        v_new = np.maximum(va + acc * dt, 0.0)
        x[act] = xa + 0.5 * (va + v_new) * dt
        v[act] = v_new
        a[act] = acc

        # lateral motion: wander around the lane centre, or the lane change
        sd = p["wander"][act]
        off_v[act] += -off_v[act] / 1.5 * dt + sd * math.sqrt(2.0 * dt / 1.5) * \
            rng.standard_normal(act.size)
        off_v[act] -= off[act] / 6.0 * dt
        off[act] += off_v[act] * dt
        y_prev = y[act].copy()
        mv = act[mode[act] == MOVE]
        y_keep = centre[lane[act]] + off[act]
        y[act] = y_keep
        vy[act] = off_v[act]
        if mv.size:
            ym, vym, _, _ = _lateral.evaluate(coef[mv], move_t[mv], move_d[mv], t + dt)
            y[mv] = ym
            vy[mv] = vym
            new_lane = np.clip(np.floor(y[mv] / width).astype(np.int64),
                               np.minimum(move_from[mv], move_to[mv]),
                               np.maximum(move_from[mv], move_to[mv]))
            crossed = mv[new_lane != lane[mv]]
            yp = y_prev[np.searchsorted(act, crossed)]
            for i, y0 in zip(crossed, yp):
                bound = max(lane[i], move_to[i]) * width
                frac = (bound - y0) / (y[i] - y0) if y[i] != y0 else 1.0
                events[event_of[i]]["t_cross"] = float(t + frac * dt)
            lane[mv] = new_lane
            done = mv[t + dt >= move_t[mv] + move_d[mv] - 1e-9]
            mode[done] = KEEP
            off[done] = 0.0
            off_v[done] = 0.0
            y[done] = centre[lane[done]]
            vy[done] = 0.0
            cooldown[done] = t + rng.uniform(3.0, 8.0, done.size)
            desire_run[done] = 0.0
            event_of[done] = -1

        interventions += _no_overlap(act, x, v, lane, mode, move_from, move_to, p["length"],
                                     n_lanes)
        gone = act[x[act] > length]
        status[gone] = 2

        if step >= warm - 1 and step + 1 - warm < log_steps:
            r = step + 1 - warm
            here = act[status[act] == 1]
            rec["x"][r, here] = x[here]
            rec["y"][r, here] = y[here]
            rec["vx"][r, here] = v[here]
            rec["vy"][r, here] = vy[here]
            rec["ax"][r, here] = a[here]
            rec_lane[r, here] = lane[here]
            tn = t + dt
            lit = here[(on_t[here] <= tn + 1e-9) & (tn < off_t[here] - 1e-9)]
            rec_blink[r, lit] = bl_dir[lit]

    # keep the vehicles seen in the log, numbered in order of first appearance
    seen = rec_lane >= 0
    first = np.where(seen.any(axis=0), seen.argmax(axis=0), log_steps)
    keep = np.flatnonzero(seen.any(axis=0))
    keep = keep[np.argsort(first[keep], kind="stable")]
    number = np.full(n, -1)
    number[keep] = np.arange(1, keep.size + 1)
    vehicles = {
        "number": np.arange(1, keep.size + 1),
        "agent_id": np.array([f"v{i:04d}" for i in range(1, keep.size + 1)], dtype=object),
        "driver_id": np.array([f"{log_id}_d{i:04d}" for i in range(1, keep.size + 1)],
                              dtype=object),
        **{k: p[k][keep] for k in p},
    }
    log_end = spec.duration_s

    def inside(tv):
        return tv is not None and 0.0 <= tv <= log_end

    def who(i):
        return {"number": int(number[i]), "agent_id": f"v{number[i]:04d}",
                "driver_id": f"{log_id}_d{number[i]:04d}"}

    lane_changes = [{**who(e["agent"]), **{k: e[k] for k in e if k != "agent"}}
                    for e in events if inside(e["t_cross"]) and number[e["agent"]] > 0]
    aborts = [{**who(e["agent"]), **{k: e[k] for k in e if k != "agent"}}
              for e in aborted if e["t_end"] >= 0.0 and e["t_onset"] <= log_end
              and number[e["agent"]] > 0]
    return TrafficLog(
        log_id=log_id, spec=spec, vehicles=vehicles,
        x=rec["x"][:, keep], y=rec["y"][:, keep], vx=rec["vx"][:, keep],
        vy=rec["vy"][:, keep], ax=rec["ax"][:, keep], lane=rec_lane[:, keep],
        blinker=rec_blink[:, keep], lane_changes=lane_changes, aborted=aborts,
        interventions=int(interventions))


def _enter(t, sched, status, x, v, y, lane, entry_lane, centre, p, n_lanes) -> None:
    """Let the first waiting vehicle of each lane onto the road when its entry gap is safe."""
    waiting = np.flatnonzero((status == 0) & (sched <= t))
    if waiting.size == 0:
        return
    on = np.flatnonzero(status == 1)
    for k in range(n_lanes):
        cand = waiting[entry_lane[waiting] == k]
        if cand.size == 0:
            continue
        i = cand[np.argmin(sched[cand])]
        in_lane = on[lane[on] == k]
        speed = p["v0"][i] * 0.95
        if in_lane.size:
            last = in_lane[np.argmin(x[in_lane])]
            gap = x[last] - 0.5 * (p["length"][last] + p["length"][i])
            if gap < 150.0:
                speed = min(speed, v[last] + 1.0)
            if gap < p["s0"][i] + speed * p["T"][i] * 0.9 or gap < 5.0:
                continue
        status[i] = 1
        x[i] = 0.0
        v[i] = speed
        lane[i] = k
        y[i] = centre[k]


def _neighbours(xa: np.ndarray, occ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leader and follower (local indices, -1 for none) of every vehicle in every lane, from
    the vehicles occupying that lane; a vehicle is never its own neighbour."""
    lanes, n = occ.shape
    lead = np.full((lanes, n), -1)
    foll = np.full((lanes, n), -1)
    own = np.arange(n)
    for k in range(lanes):
        members = np.flatnonzero(occ[k])
        if members.size == 0:
            continue
        order = members[np.argsort(xa[members], kind="stable")]
        xs = xa[order]
        pos = np.searchsorted(xs, xa, side="right")
        lead[k] = np.where(pos < order.size, order[np.minimum(pos, order.size - 1)], -1)
        fpos = pos - 1
        selfhit = (fpos >= 0) & (order[np.maximum(fpos, 0)] == own)
        fpos = np.where(selfhit, fpos - 1, fpos)
        foll[k] = np.where(fpos >= 0, order[np.maximum(fpos, 0)], -1)
        # a vehicle exactly level with another in this lane is its leader, not itself
        lead[k] = np.where(lead[k] == own, -1, lead[k])
    return lead, foll


def _no_overlap(act, x, v, lane, mode, move_from, move_to, length, n_lanes) -> int:
    """Safety net: a vehicle whose front passed the rear of the one ahead in a lane it occupies
    is put back behind it at the leader's speed. Counts the interventions (0 expected)."""
    count = 0
    moving = mode[act] == MOVE
    for k in range(n_lanes):
        inl = act[(lane[act] == k) | (moving & ((move_from[act] == k) | (move_to[act] == k)))]
        if inl.size < 2:
            continue
        order = inl[np.argsort(x[inl], kind="stable")]
        rear = x[order[1:]] - 0.5 * length[order[1:]]
        front = x[order[:-1]] + 0.5 * length[order[:-1]]
        bad = np.flatnonzero(front >= rear - 0.05)
        for b in bad[::-1]:
            f, ld = order[b], order[b + 1]
            x[f] = x[ld] - 0.5 * (length[ld] + length[f]) - 0.1
            v[f] = min(v[f], v[ld])
            count += 1
    return count


def frames_arrays(tl: TrafficLog, rng: np.random.Generator, rate_hz: float | None = None):
    """The logged rows (one per present vehicle and step) with measurement noise, as arrays
    sorted by time then vehicle. `rate_hz` other than the simulation's resamples the true
    states linearly first (highD's 25 Hz). Returns a dict of 1-D arrays."""
    x, y, vx, vy, ax = tl.x, tl.y, tl.vx, tl.vy, tl.ax
    lane, blink = tl.lane, tl.blinker
    sim_dt = tl.dt
    if rate_hz is not None and abs(rate_hz - tl.spec.rate_hz) > 1e-9:
        n_out = int(math.floor((x.shape[0] - 1) * sim_dt * rate_hz + 1e-9)) + 1
        tq = np.arange(n_out) / rate_hz
        pos = tq / sim_dt
        i0 = np.minimum(np.floor(pos + 1e-9).astype(np.int64), x.shape[0] - 1)
        i1 = np.minimum(i0 + 1, x.shape[0] - 1)
        w = (pos - i0)[:, None]

        def lin(arr):
            return arr[i0] * (1 - w) + arr[i1] * w

        x, y, vx, vy, ax = (lin(arr) for arr in (x, y, vx, vy, ax))
        ok = (lane[i0] >= 0) & (lane[i1] >= 0)
        width = tl.spec.lane_width
        lane = np.where(ok, np.clip(np.floor(y / width), 0, tl.spec.lanes - 1), -1).astype(np.int8)
        blink = blink[i0]
        step_dt = 1.0 / rate_hz
    else:
        step_dt = sim_dt
    steps, nv = x.shape
    present = lane >= 0
    heading_true = np.arctan2(vy, vx)
    sd_h = tl.vehicles["heading_sd"][None, :]
    rho = math.exp(-step_dt / 3.0)
    white = rng.standard_normal((steps, nv)) * math.sqrt(1 - rho**2)
    drift = lfilter([1.0], [1.0, -rho], white, axis=0) * sd_h
    heading = np.angle(np.exp(1j * (heading_true + drift)))
    speed = np.abs(np.hypot(vx, vy) + rng.standard_normal((steps, nv))
                   * tl.vehicles["speed_sd"][None, :])
    xn = x + rng.standard_normal((steps, nv)) * 0.08
    yn = y + rng.standard_normal((steps, nv)) * 0.04
    r, c = np.nonzero(present)           # row-major: sorted by step, then vehicle number
    return {
        "step": r, "t": r * step_dt, "vehicle": c,
        "x": xn[r, c], "y": yn[r, c], "x_true": x[r, c], "y_true": y[r, c],
        "vx": vx[r, c], "vy": vy[r, c], "ax": ax[r, c], "heading": heading[r, c],
        "speed": speed[r, c], "lane": lane[r, c].astype(np.int32), "blinker": blink[r, c],
    }


__all__ = ["CAR", "TRUCK", "TrafficLog", "TrafficSpec", "frames_arrays", "simulate_traffic"]
