"""Primal heuristics: good kept sets fast, the incumbents that exact search starts from.

Greedy peeling removes, one at a time, the trajectory whose removal shrinks the tube most
(only a trajectory that alone holds a tube edge can shrink it). Swap search then exchanges a
kept edge trajectory for a rejected one while that pays. Both work on `Coords`.
"""

from __future__ import annotations

import numpy as np

from pipelines.ers import _budget
from pipelines.ers._coords import Coords


WALK = 16  # ranks a pointer looks ahead at once
UNIQUE_FROM = 2000  # from this many trajectories a peel step sums gains over edge owners only
BATCH_FROM = 2000  # a peel this far from K drops several trajectories a step ...
BATCH_PARTS = 200  # ... this share of what is left to drop


_WALK = np.arange(WALK)[None, :]


def _down(alive: np.ndarray, p: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Per coordinate of `cols`, the highest rank <= p whose trajectory is kept (`alive`:
    kept flags in each coordinate's sorted order), or 0 at the bottom."""
    while True:
        idx = p[:, None] - _WALK
        ok = alive[cols[:, None], np.maximum(idx, 0)] | (idx <= 0)
        first = ok.argmax(axis=1)
        found = ok.any(axis=1)
        p = np.where(found, p - first, p - WALK)
        if found.all():
            return p


def _up(alive: np.ndarray, p: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Per coordinate of `cols`, the lowest rank >= p whose trajectory is kept, or the top."""
    top = alive.shape[1] - 1
    while True:
        idx = p[:, None] + _WALK
        ok = alive[cols[:, None], np.minimum(idx, top)] | (idx >= top)
        first = ok.argmax(axis=1)
        found = ok.any(axis=1)
        p = np.where(found, p + first, p + WALK)
        if found.all():
            return p


def _pointers(alive: np.ndarray):
    """Per coordinate, the ranks of the kept max, the kept rank next below it, the kept min
    and the kept rank next above it (at least two kept)."""
    d, n = alive.shape
    ar = np.arange(d)
    hi = _down(alive, np.full(d, n - 1), ar)
    lo = _up(alive, np.zeros(d, dtype=np.int64), ar)
    return hi, _down(alive, hi - 1, ar), lo, _up(alive, lo + 1, ar)


def _drop(alive, r, hi, hi2, lo, lo2):
    """Move, in place, the pointers a trajectory of ranks `r` held, its flags in `alive`
    already cleared; the coordinates whose top and bottom pointers moved. hi2 is the kept
    rank next below hi, so when the trajectory held hi, hi2 takes its place; either way hi2
    walks on from below itself (and likewise at the bottom). The other pointers would find
    their rank kept where it is."""
    top = np.flatnonzero((r == hi) | (r == hi2))
    if len(top):  # (a step usually moves one side only: empty walks cost a tenth of it)
        hi[top] = np.where(r[top] == hi[top], hi2[top], hi[top])
        hi2[top] = _down(alive, hi2[top] - 1, top)
    bottom = np.flatnonzero((r == lo) | (r == lo2))
    if len(bottom):
        lo[bottom] = np.where(r[bottom] == lo[bottom], lo2[bottom], lo[bottom])
        lo2[bottom] = _up(alive, lo2[bottom] + 1, bottom)
    return top, bottom


def _drop_farthest(C: Coords, kept: np.ndarray, K: int) -> np.ndarray:
    """Keep the K kept trajectories nearest (weighted L1) to their coordinatewise median."""
    idx = np.flatnonzero(kept)
    _budget.charge_elements(4 * len(idx) * C.d)
    # the median of at most ~2000 of them: this runs when time is up, and a full median of
    # 90,000 x 100 values took 0.7 s (loaded)
    sample = idx[:: max(1, len(idx) // 2000)]
    # and on every k-th coordinate when there are millions of values (then 9M took 1.1 s)
    cols = np.arange(0, C.d, max(1, len(idx) * C.d // 2_000_000))
    dist = np.abs(C.V[np.ix_(idx, cols)] - np.median(C.V[np.ix_(sample, cols)], axis=0)) \
        @ C.c[cols]
    out = np.zeros_like(kept)
    out[idx[np.argsort(dist, kind="stable")[:K]]] = True
    return out


def peel(C: Coords, K: int, kept: np.ndarray | None = None, *,
         record: dict[int, np.ndarray] | None = None, deadline: float | None = None
         ) -> np.ndarray:
    """Greedy peeling from `kept` (default: everything) down to K kept trajectories.

    `record`, when given, maps sizes of interest to the mask seen at that size, so one peel
    serves a whole alpha grid. Past `deadline` (a `_budget.now()` value) the rest is
    dropped in one go, farthest from the median first: a time limit must hold even where one
    peel costs seconds (thousands of trajectories).
    """
    n, d = C.n, C.d
    kept = np.ones(n, dtype=bool) if kept is None else kept.copy()
    count = int(kept.sum())
    if record is not None and count in record:
        record[count] = kept.copy()
    if d == 0:
        idx = np.flatnonzero(kept)[K:]
        kept[idx] = False
        if record is not None:
            for m in record:
                if m <= count and record[m] is None:
                    record[m] = kept.copy()
        return kept
    if count <= K:
        return kept
    ar = np.arange(d)
    order, S, c = C.order, C.S, C.c
    # kept flags in each coordinate's sorted order: the pointers below jump over rejected
    # ranks WALK at a time (one at a time, pointer walks were 80% of a peel at N=20k)
    alive = kept[order]
    hi, hi2, lo, lo2 = _pointers(alive)
    # the tube edges' owners and what each would save alone, [top edges, bottom edges]: a
    # step rewrites only the coordinates whose pointers moved, with the same arithmetic
    who = np.concatenate([order[ar, hi], order[ar, lo]])
    w = np.concatenate([c * (S[ar, hi] - S[ar, hi2]), c * (S[ar, lo2] - S[ar, lo])])
    steps = 0
    while count > K:
        steps += 1
        if steps % 32 == 0:
            _budget.charge_elements(32 * 40 * d)  # the last 32 steps' gains
            if deadline is not None and _budget.now() > deadline:
                return _drop_farthest(C, kept, K)  # sizes in `record` not reached stay unset
        # only the owners of a tube edge can shrink it: gains over them alone (at most 2D),
        # not over all N (a bincount of length N per step made a peel O(N^2))
        if n <= UNIQUE_FROM:  # a bincount over all N is cheaper than sorting the owners here
            gain = np.bincount(who, weights=w, minlength=n)
            edges = np.bincount(who, minlength=n)
            owners = np.flatnonzero(edges)
            gain, edges = gain[owners], edges[owners]
        else:
            owners, inv = _unique(who)
            gain = np.bincount(inv, weights=w, minlength=len(owners))
            edges = np.bincount(inv, minlength=len(owners))
        best = gain.max()
        batch = (count - K) // BATCH_PARTS if record is None and count - K > BATCH_FROM else 1
        if batch > 1:
            # far from K (N=100k, alpha 0.1: 90,000 steps) drop the owners of the largest
            # gains together, a share of what is left to drop at a time
            drop = owners[np.argsort(-gain, kind="stable")[:min(batch, len(owners) // 4 + 1)]]
            kept[drop] = False
            alive[ar[None, :], C.rank[drop]] = False
            count -= len(drop)
        else:
            cand = np.flatnonzero(gain >= best - 1e-12 * max(best, 1.0))
            i = int(owners[cand[np.argmax(edges[cand])]])
            kept[i] = False
            r = C.rank[i]
            alive[ar, r] = False
            count -= 1
        if record is not None and count in record:
            record[count] = kept.copy()
        if count <= 1:
            continue
        if batch == 1:
            top, bottom = _drop(alive, r, hi, hi2, lo, lo2)
            who[top] = order[top, hi[top]]
            w[top] = c[top] * (S[top, hi[top]] - S[top, hi2[top]])
            who[d + bottom] = order[bottom, lo[bottom]]
            w[d + bottom] = c[bottom] * (S[bottom, lo2[bottom]] - S[bottom, lo[bottom]])
            continue
        hi = _down(alive, hi, ar)
        lo = _up(alive, lo, ar)
        hi2 = _down(alive, np.minimum(hi2, hi - 1), ar)
        lo2 = _up(alive, np.maximum(lo2, lo + 1), ar)
        who = np.concatenate([order[ar, hi], order[ar, lo]])
        w = np.concatenate([c * (S[ar, hi] - S[ar, hi2]), c * (S[ar, lo2] - S[ar, lo])])
    return kept


def _unique(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`np.unique(a, return_inverse=True)` for a short integer array, at half its cost: it
    took a fifth of a peel step at 4,227 trajectories."""
    s = np.sort(a)
    first = np.empty(len(s), dtype=bool)
    first[:1] = True
    np.not_equal(s[1:], s[:-1], out=first[1:])
    values = s[first]
    return values, np.searchsorted(values, a)


def widening(V: np.ndarray, hi: np.ndarray, lo: np.ndarray, out: np.ndarray | None = None,
             spare: np.ndarray | None = None) -> np.ndarray:
    """How far each row of V lies outside [lo, hi], per column: max(v - hi, 0) + max(lo - v, 0).

    With hi >= lo at most one term is positive, so this computes max(v - hi, lo - v, 0), the
    same bit for bit, in three passes into `out` and `spare` (buffers of V's shape, which a
    caller may reuse) where the sum of two maxima made five fresh temporaries."""
    out = np.subtract(V, hi, out=out)
    np.maximum(out, np.subtract(lo, V, out=spare), out=out)
    return np.maximum(out, 0.0, out=out)


def swap_search(C: Coords, kept: np.ndarray, *, allowed: np.ndarray | None = None,
                max_rounds: int = 200, deadline: float | None = None) -> np.ndarray:
    """Best-improvement 1-for-1 exchanges between kept edge trajectories and rejected ones.

    `allowed` restricts which trajectories may enter (the nested sweep's search region).
    What a round needs is kept up to date from the last: the tube's two outer ranks per side
    and coordinate (pointers in sorted order, as in `peel`) and how far each rejected
    trajectory lies outside the tube, rewritten only on the coordinates whose edges the
    exchange moved; a candidate is priced on the columns whose edges it owns. (Until session
    16 each candidate priced every rejected trajectory on every column; until session 17
    each round recomputed the extremes and the prices.) The units charged are still those
    of the first way, so every budget takes the steps it took then.
    """
    kept = kept.copy()
    n, d = C.n, C.d
    if d == 0 or kept.all() or (deadline is not None and _budget.now() > deadline):
        return kept
    rej = np.flatnonzero(~kept if allowed is None else (~kept & allowed))
    if len(rej) == 0 or kept.sum() < 2:
        # nothing may enter, or one kept trajectory holds every edge alone: no exchange can
        # gain (charged the one round that used to find that out)
        _budget.charge_elements(3 * n * d)
        return kept
    V, c, S, order, rank = C.V, C.c, C.S, C.order, C.rank
    ar = np.arange(d)
    alive = kept[order]
    hr, hr2, lr, lr2 = _pointers(alive)
    hi, lo = S[ar, hr], S[ar, lr]
    # the trajectories that may enter, a column each (a candidate's columns are rows), and
    # how far each lies outside the tube; an exchange puts the one leaving in the slot of
    # the one entering (barred from entering again if `allowed` bars it)
    Vt = np.ascontiguousarray(V[rej].T)
    cost = widening(Vt, hi[:, None], lo[:, None])
    base = c @ cost
    for _ in range(max_rounds):
        if deadline is not None and _budget.now() > deadline:
            break
        _budget.charge_elements(3 * n * d)
        ti, bi = order[ar, hr], order[ar, lr]
        hi2, lo2 = S[ar, hr2], S[ar, lr2]
        gain = np.bincount(ti, weights=c * (hi - hi2), minlength=n) \
            + np.bincount(bi, weights=c * (lo2 - lo), minlength=n)
        edge = np.flatnonzero(gain > 0)
        if len(edge) == 0:
            break
        best = (1e-9 * float((c * (hi - lo)).sum()), -1, -1)
        for tried, i in enumerate(edge[np.argsort(-gain[edge])]):
            if gain[i] <= best[0]:
                break
            _budget.charge_elements(3 * len(rej) * d)
            if deadline is not None and tried % 4 == 3 and _budget.now() > deadline:
                break
            cols = np.flatnonzero((ti == i) | (bi == i))
            h = np.where(ti[cols] == i, hi2[cols], hi[cols])  # the tube without i: h >= lw
            lw = np.where(bi[cols] == i, lo2[cols], lo[cols])
            add = base + c[cols] @ (widening(Vt[cols], h[:, None], lw[:, None]) - cost[cols])
            slot = int(np.argmin(add))
            delta = gain[i] - add[slot]
            if delta > best[0]:
                best = (delta, int(i), slot)
        if best[1] < 0:
            break
        i, slot = best[1], best[2]
        j = int(rej[slot])
        kept[i], kept[j] = False, True
        # j in first (every side then keeps two), then i out, as a peel step moves pointers
        rj, ri = rank[j], rank[i]
        alive[ar, rj] = True
        hr2 = np.where(rj > hr, hr, np.maximum(hr2, rj))
        hr = np.maximum(hr, rj)
        lr2 = np.where(rj < lr, lr, np.minimum(lr2, rj))
        lr = np.minimum(lr, rj)
        alive[ar, ri] = False
        _drop(alive, ri, hr, hr2, lr, lr2)
        new_hi, new_lo = S[ar, hr], S[ar, lr]
        moved = np.flatnonzero((new_hi != hi) | (new_lo != lo))
        hi, lo = new_hi, new_lo
        rej[slot] = i
        Vt[:, slot] = V[i]
        cost[:, slot] = widening(V[i], hi, lo)
        base[slot] = c @ cost[:, slot] if allowed is None or allowed[i] else np.inf
        if len(moved):
            fresh = widening(Vt[moved], hi[moved, None], lo[moved, None])
            base += c[moved] @ (fresh - cost[moved])
            cost[moved] = fresh
    return kept


def grow(C: Coords, K: int, seed: np.ndarray, allowed: np.ndarray | None = None, *,
         deadline: float | None = None) -> np.ndarray:
    """From the `seed` mask, add the trajectory that widens the tube least until K are kept.

    The cost of adding each candidate is kept up to date column by column: adding one
    trajectory moves only the few tube edges it crosses, so an addition costs O(n * moved)
    rather than O(n * d). Past `deadline` the cheapest of the rest are added in one go.
    """
    kept = seed.copy()
    pool = np.ones(C.n, bool) if allowed is None else allowed.copy()
    sub = C.V[kept]
    hi, lo = sub.max(axis=0), sub.min(axis=0)
    cand = np.flatnonzero(pool & ~kept)
    need = K - int(kept.sum())
    if need <= 0 or len(cand) == 0:
        return kept
    Vc, c = C.V[cand], C.c

    def excess(cols):
        v = Vc[:, cols]
        return widening(v, hi[cols], lo[cols])

    every = np.arange(C.d)
    contrib = excess(every)
    _budget.charge_elements(4 * contrib.size)
    add = contrib @ c
    taken = np.zeros(len(cand), dtype=bool)
    for step in range(min(need, len(cand))):
        if deadline is not None and step % 16 == 15 and _budget.now() > deadline:
            rest = np.flatnonzero(~taken)
            kept[cand[rest[np.argsort(add[rest], kind="stable")[: need - step]]]] = True
            break
        _budget.charge_elements(2 * len(cand))
        j = int(np.argmin(add))
        kept[cand[j]] = True
        taken[j] = True
        moved = np.flatnonzero((Vc[j] > hi) | (Vc[j] < lo))
        if len(moved):
            _budget.charge_elements(6 * len(cand) * len(moved))
            hi[moved] = np.maximum(hi[moved], Vc[j, moved])
            lo[moved] = np.minimum(lo[moved], Vc[j, moved])
            fresh = excess(moved)
            add -= (contrib[:, moved] - fresh) @ c[moved]
            contrib[:, moved] = fresh
        add[taken] = np.inf
    return kept


def seeds(C: Coords, count: int, allowed: np.ndarray | None = None) -> np.ndarray:
    """Central trajectories: smallest weighted L1 distance to the coordinatewise median."""
    pool = np.flatnonzero(np.ones(C.n, bool) if allowed is None else allowed)
    _budget.charge_elements(4 * len(pool) * C.d)
    V = C.V[pool]
    # the median of at most ~5000 of them (of 100k: 2.3 s loaded)
    dist = np.abs(V - np.median(V[:: max(1, len(pool) // 5000)], axis=0)) @ C.c
    return pool[np.argsort(dist)[:count]]


def multi_start(C: Coords, K: int, *, starts: int = 8, allowed: np.ndarray | None = None,
                incumbent: np.ndarray | None = None, deadline: float | None = None
                ) -> np.ndarray:
    """Best of growth from several central seeds, each polished by swap search.

    Stops starting new seeds once `deadline` (a `_budget.now()` value) has passed, so a
    large instance spends its time limit searching rather than warming up.
    """
    best = incumbent
    best_val = np.inf if best is None else C.size(best)
    for s in seeds(C, starts, allowed):
        if deadline is not None and best is not None and _budget.now() > deadline:
            break
        m = np.zeros(C.n, bool)
        m[s] = True
        cand = swap_search(C, grow(C, K, m, allowed, deadline=deadline), allowed=allowed,
                           deadline=deadline)
        v = C.size(cand)
        if v < best_val - 1e-12:
            best, best_val = cand, v
    return best
