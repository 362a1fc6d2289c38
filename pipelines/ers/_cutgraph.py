"""One rank model's max-flow graph: trajectory capacities in, the minimal cut out.

Lambda and the fixings only change the terminal capacities of the trajectory nodes, so one
graph serves every cut of an engine, and Boykov-Kolmogorov max flow reuses its search trees
across such changes. The graph lives in the solve's process or in a cut server
(`_cutchild.py`), the same code either way.
"""

from __future__ import annotations

import maxflow
import numpy as np


class Graph:
    def __init__(self, n: int, a: np.ndarray, b: np.ndarray, cost: np.ndarray, big: float):
        self.n, self.a, self.b, self.cost, self.big = n, a, b, cost, big
        self.nodes = np.arange(len(cost), dtype=np.int32)
        self.reset()

    def reset(self) -> None:
        n, a, b = self.n, self.a, self.b
        g = maxflow.Graph[float](len(self.cost), len(a))
        g.add_nodes(len(self.cost))
        g.add_edges(a, b, np.full(len(a), self.big), np.zeros(len(a)))
        chain = self.nodes[n:]
        g.add_grid_tedges(chain, np.zeros(len(chain)), self.cost[n:])
        self.g = g
        self.net = np.zeros(n)  # source minus sink capacity of each trajectory node
        self.tot_s = np.zeros(n)  # capacities added so far, source and sink side
        self.tot_t = np.zeros(n)
        self.fresh = True

    def cut(self, want: np.ndarray, forbidden: np.ndarray, reuse_trees: bool
            ) -> tuple[float, np.ndarray, int]:
        """(cost of the source side, its trajectories, max flows run) under the trajectory
        capacities `want` (source minus sink)."""
        if not reuse_trees and not self.fresh:
            self.reset()
        n = self.n
        for attempt in range(2):
            reuse = not self.fresh
            delta = want - self.net
            ch = np.flatnonzero(delta != 0.0).astype(np.int32)
            if len(ch):
                d = delta[ch]
                ds, dt = np.maximum(d, 0.0), np.maximum(-d, 0.0)
                self.g.add_grid_tedges(ch, ds, dt)
                self.tot_s[ch] += ds
                self.tot_t[ch] += dt
                if reuse:
                    self.g.mark_grid_nodes(ch)
                self.net = want
            flow = self.g.maxflow(reuse_trees=reuse)
            self.fresh = False
            sel = ~self.g.get_grid_segments(self.nodes)
            # nodes in neither search tree are reported on the source side; a forbidden
            # trajectory among them has no profit and is dropped (the cut stays minimal)
            sel[:n] &= ~forbidden
            kept = sel[:n]
            # max flow = min cut certifies the cut; tree reuse after capacity changes can
            # leave a stale segmentation, and then a fresh graph decides
            cut = (float(self.tot_s[~kept].sum()) + float(self.tot_t[kept].sum())
                   + float(self.cost[n:][sel[n:]].sum()))
            if not reuse or abs(cut - flow) <= 1e-9 * max(1.0, abs(flow)):
                break
            self.reset()
        return float(self.cost[sel].sum()), kept.copy(), attempt + 1
