"""One rank model's max-flow graph: trajectory capacities in, the maximal minimum cut out.

Lambda and the fixings only change the terminal capacities of the trajectory nodes, so one
graph serves every cut of an engine, and Boykov-Kolmogorov max flow reuses its search trees
across such changes. The graph lives in the solve's process or in a cut server
(`_cutchild.py`), the same code either way.

Capacities are integers, in units of 1 / `Scale.scale`: the max flow is then exact, and so is
the set every cut reports, the maximal source side (the nodes that cannot reach the sink in
the residual network). That set is the same whichever algorithm found the flow, so a cut that
Boykov-Kolmogorov takes far too long over can be cut again by push-relabel (`PushRelabel`)
with the same answer: which of them ran depends on the machine, what the solve does next does
not. Rounding the capacities down costs each bound at most `rounding_slack`.
"""

from __future__ import annotations

import maxflow
import numpy as np

#: capacity sums stay below this: int64 flows, and OR-Tools' overflow check on the source
ROOM = 2.0 ** 62
#: Boykov-Kolmogorov adds a constant to its flow count whenever a node gets capacity on both
#: sides; past this the graph starts afresh (its trees only), before the count could overflow
FLOW_COUNT_LIMIT = 2 ** 61


def _scale(n: int, cost: np.ndarray) -> tuple[float, float]:
    """(infinite capacity, units per capacity unit). An infinite capacity need only exceed the
    minimum cut, which is at most the chains' total (keep every trajectory), so it is that
    total plus one; the scale fills `ROOM` with n + 1 of them."""
    inf = float(cost[n:].sum()) + 1.0
    return inf, ROOM / ((n + 1) * inf)


def rounding_slack(n: int, cost: np.ndarray) -> float:
    """What rounding the capacities down may cost a cut: each finite arc (n trajectories and
    the chains' nodes) loses less than one unit, so a cut's true value exceeds the minimum by
    less than their number of units."""
    return len(cost) / _scale(n, cost)[1]


class Scale:
    """A graph's integer capacities (`_scale`)."""

    def __init__(self, n: int, cost: np.ndarray):
        self.inf, self.scale = _scale(n, cost)
        self.chain = np.floor(cost[n:] * self.scale).astype(np.int64)
        self.inf_int = np.int64(np.floor(self.inf * self.scale))

    def terminal(self, want: np.ndarray) -> np.ndarray:
        return np.floor(np.minimum(want, self.inf) * self.scale).astype(np.int64)


def _answer(sink_side: np.ndarray, n: int, cost: np.ndarray, forbidden: np.ndarray
            ) -> tuple[float, np.ndarray]:
    sel = ~sink_side
    # a forbidden trajectory on the source side has no profit and is dropped (the cut stays
    # minimal); the rule is the same for every algorithm
    sel[:n] &= ~forbidden
    return float(cost[sel].sum()), sel[:n].copy()


class Graph:
    """Boykov-Kolmogorov max flow on a kept graph, its search trees reused between cuts."""

    def __init__(self, n: int, a: np.ndarray, b: np.ndarray, cost: np.ndarray):
        self.n, self.a, self.b, self.cost = n, a, b, cost
        self.caps = Scale(n, cost)
        self.nodes = np.arange(len(cost), dtype=np.int32)
        self.reset()

    def reset(self) -> None:
        n, a = self.n, self.a
        g = maxflow.Graph[int](len(self.cost), len(a))
        g.add_nodes(len(self.cost))
        g.add_edges(a, self.b, np.full(len(a), self.caps.inf_int), np.zeros(len(a), np.int64))
        chain = self.nodes[n:]
        g.add_grid_tedges(chain, np.zeros(len(chain), np.int64), self.caps.chain)
        self.g = g
        self.net = np.zeros(n, np.int64)  # source minus sink capacity of each trajectory node
        # sink capacity added to trajectory nodes so far: Boykov-Kolmogorov counts it as flow
        # (capacity on both sides of a node passes straight through), the max flow is the rest
        self.counted = 0
        self.fresh = True

    def cut(self, want: np.ndarray, forbidden: np.ndarray, reuse_trees: bool
            ) -> tuple[float, np.ndarray, int]:
        """(cost of the source side, its trajectories, max flows run) under the trajectory
        capacities `want` (source minus sink, >= 0)."""
        if not self.fresh and (not reuse_trees or self.counted > FLOW_COUNT_LIMIT):
            self.reset()
        target = self.caps.terminal(want)
        n = self.n
        for attempt in range(2):
            reuse = not self.fresh
            delta = target - self.net
            ch = np.flatnonzero(delta).astype(np.int32)
            if len(ch):
                d = delta[ch]
                ds, dt = np.maximum(d, 0), np.maximum(-d, 0)
                self.g.add_grid_tedges(ch, ds, dt)
                self.counted += int(dt.sum())
                if reuse:
                    self.g.mark_grid_nodes(ch)
                self.net = target
            flow = int(self.g.maxflow(reuse_trees=reuse)) - self.counted
            self.fresh = False
            sink_side = self.g.get_grid_segments(self.nodes)
            # max flow = min cut certifies the cut; tree reuse after capacity changes can
            # leave a stale segmentation, and then a fresh graph decides
            cut = int(self.net[sink_side[:n]].sum()) + int(self.caps.chain[~sink_side[n:]].sum())
            if not reuse or cut == flow:
                break
            self.reset()
        cost, kept = _answer(sink_side, n, self.cost, forbidden)
        return cost, kept, attempt + 1


class PushRelabel:
    """The same graph cut by OR-Tools' push-relabel max flow: nothing reused between cuts
    (0.1-0.7 s on 200k-320k elements where Boykov-Kolmogorov's cuts take 0.01-0.2 s),
    but no long tail either (the same cuts took Boykov-Kolmogorov 4-50 s;
    docs/benchmarks-solver.md, "Two max flows, one answer")."""

    def __init__(self, n: int, a: np.ndarray, b: np.ndarray, cost: np.ndarray):
        from ortools.graph.python import max_flow

        self.n, self.cost = n, cost
        self.caps = Scale(n, cost)
        nodes = len(cost)
        self.source, self.sink = nodes, nodes + 1
        mf = max_flow.SimpleMaxFlow()
        mf.add_arcs_with_capacity(a.astype(np.int64), b.astype(np.int64),
                                  np.full(len(a), self.caps.inf_int))
        self.arcs = mf.add_arcs_with_capacity(np.full(n, self.source, np.int64),
                                              np.arange(n, dtype=np.int64),
                                              np.zeros(n, np.int64))
        mf.add_arcs_with_capacity(np.arange(n, nodes, dtype=np.int64),
                                  np.full(nodes - n, self.sink, np.int64), self.caps.chain)
        self.mf, self.optimal = mf, max_flow.SimpleMaxFlow.OPTIMAL

    def cut(self, want: np.ndarray, forbidden: np.ndarray, reuse_trees: bool
            ) -> tuple[float, np.ndarray, int]:
        self.mf.set_arcs_capacity(self.arcs, self.caps.terminal(want))
        status = self.mf.solve(self.source, self.sink)
        if status != self.optimal:
            raise RuntimeError(f"push-relabel max flow ended with status {status}")
        sink_side = np.zeros(len(self.cost) + 2, bool)
        sink_side[self.mf.get_sink_side_min_cut()] = True
        cost, kept = _answer(sink_side[: len(self.cost)], self.n, self.cost, forbidden)
        return cost, kept, 1
