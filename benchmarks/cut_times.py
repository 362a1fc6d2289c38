"""Every min cut of a time-limited grid, timed: how long cuts take against their foresight,
and what the cut server adds to each (docs/solver.md, "Budgets"; docs/benchmarks-solver.md,
"Cuts that run long are abandoned").

    python benchmarks/cut_times.py --kind heavy_tailed --n 20000 --time-limit 12
    python benchmarks/cut_times.py --kind lane_keeping --n 4000 --alphas 0.2,0.1 --round-trip
    python benchmarks/cut_times.py --windows W --mode lane_keep --work-limit 4000 --time-limit 120
    python benchmarks/cut_times.py --windows W ... --no-switch --dump SLOW   # then:
    python benchmarks/cut_times.py --recut SLOW

Prints each solve's overrun (or, under `--work-limit`, its time and status), then the cuts on
150k-300k elements by tree reuse (microseconds per element) and by how far the cut set moved,
the slowest cuts, how many graphs went over to push-relabel, and with `--round-trip` the time a
remote cut took in the solve beyond the server's own max flow. `--windows` fits one mode of an
`ers segment` table's training windows as `ers fit` places them (`--condition`, default the
one `auto` picks), instead of a generated instance. `--no-switch` leaves every cut to
Boykov-Kolmogorov (the code before push-relabel; the same sets), `--dump DIR` saves the graph and
capacities of every cut slower than `--dump-over` seconds, and `--recut DIR` cuts each saved
graph afresh by both max flows and compares their answers. `--max-elements` sets
`_lagrange.MAX_ELEMENTS`, `--bnb-max-elements` the large-alpha branch and bound's
`BNB_MAX_ELEMENTS`, `--bnb-from` its `BNB_FROM`, and `--bnb-share` stops it on block sums at
that share of its budget. Session 14's screens: `--child-step` (a node's first dual step
from its parent's multiplier), `--level-units-everywhere` (the block dual's per-element unit
foresight above BNB_FROM too), `--block-dual-levels 1,2,3,5,7,10`, and `--log-cuts` (every
cut of the solves: graph elements, multiplier, cut set size, dual value, seconds). Run two at
once to see them under load.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.ers import _cutchild, _cutgraph, _lagrange, fit_grid  # noqa: E402
from pipelines.ers.instances import heavy_tailed, lane_keeping  # noqa: E402

GRID = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1)


def _record(server_log: Path, dump: Path | None = None, dump_over: float = 3.0
            ) -> tuple[list[dict], list[float]]:
    """Wrap the engine's and the server's cuts: the solve's rows, and its remote cuts' times
    (the server appends its own to `server_log`); cuts slower than `dump_over` seconds are
    saved in `dump`."""
    rows: list[dict] = []
    remote_times: list[float] = []
    engine_cut, remote_cut, graph_cut = (_lagrange.CutEngine.cut, _cutchild.RemoteGraph.cut,
                                         _cutgraph.Graph.cut)

    def cut(self, lam, forced, forbidden):
        before, foreseen = getattr(self, "_last_size", None), self.last_seconds
        t = time.perf_counter()
        value, kept = engine_cut(self, lam, forced, forbidden)
        self._last_size = int(kept.sum())
        if dump is not None and time.perf_counter() - t > dump_over:
            a, b = self._edges
            np.savez(dump / f"cut{len(rows):05d}.npz", a=a, b=b, cost=self.cost, n=self.n,
                     lam=lam, big=self.big, forced=forced | self.always, forbidden=forbidden,
                     took=time.perf_counter() - t)
        rows.append(dict(elements=self.elements, n=self.n, foreseen=foreseen,
                         took=time.perf_counter() - t, reuse=self.reuse and self.cuts > 1,
                         moved=None if before is None else abs(self._last_size - before) / self.n))
        return value, kept

    def remote(self, *args):
        t = time.perf_counter()
        out = remote_cut(self, *args)
        remote_times.append(time.perf_counter() - t)
        return out

    def graph(self, *args):  # in the server (forked after this is set): its own time
        t = time.perf_counter()
        out = graph_cut(self, *args)
        if os.getpid() != parent:
            with open(server_log, "a") as f:
                f.write(f"{time.perf_counter() - t}\n")
        return out

    parent = os.getpid()
    _lagrange.CutEngine.cut, _cutchild.RemoteGraph.cut, _cutgraph.Graph.cut = cut, remote, graph
    return rows, remote_times


def _windows(path: str, mode: str, condition: str) -> tuple[np.ndarray, float]:
    """One mode's training trajectories of a windows table, placed as `ers fit` places them."""
    import polars as pl

    from pipelines import conditioning, contracts
    from pipelines.ers.sets import mode_trajectories

    windows = contracts.modelled(pl.read_parquet(Path(path) / "windows.parquet"))
    train = windows.filter(pl.col("split") == "train")
    chosen = conditioning.resolve_condition(condition, train).condition
    directions = conditioning.resolve_directions(conditioning.AUTO, train)[0]
    cond = conditioning.Conditioning(chosen, directions).with_nominal(train)
    print(f"condition {chosen}, directions {directions}")
    X, dt, _ = mode_trajectories(cond.fitting(train), mode)
    return X, dt


def _recut(folder: Path) -> None:
    """Each saved cut again, on a fresh graph, by both max flows."""
    print("cut | trajectories | elements | in the solve s | Boykov-Kolmogorov s | "
          "push-relabel s | same set and cost")
    for path in sorted(folder.glob("cut*.npz")):
        f = np.load(path)
        n, a, b, cost = int(f["n"]), f["a"], f["b"], f["cost"]
        want = np.full(n, float(f["lam"]))
        want[f["forced"]] = float(f["big"])
        want[f["forbidden"]] = 0.0
        answers, seconds = [], []
        for kind in (_cutgraph.Graph, _cutgraph.PushRelabel):
            t = time.perf_counter()
            answers.append(kind(n, a, b, cost).cut(want, f["forbidden"], False))
            seconds.append(time.perf_counter() - t)
        same = answers[0][0] == answers[1][0] and np.array_equal(answers[0][1], answers[1][1])
        print(f"{path.stem} | {n} | {len(cost) + len(a)} | {float(f['took']):.2f} | "
              f"{seconds[0]:.2f} | {seconds[1]:.2f} | {same}")


def _session14(a) -> None:
    """The screens of session 14 (docs/benchmarks-solver.md), set on the modules."""
    from pipelines.ers import _bnb, bounds, solve

    if a.child_step is not None:
        _bnb.FAR_STEP = a.child_step  # (the root keeps its CLOSE_STEP when hinted)
    if a.level_units_everywhere or a.block_dual_levels:
        whole = solve.block_lagrangian
        levels = (tuple(int(v) for v in a.block_dual_levels.split(","))
                  if a.block_dual_levels else bounds.BLOCK_DUAL_LEVELS)

        def block_dual(*args, **kw):
            if a.level_units_everywhere:
                kw["level_units"] = solve.LEVEL_UNITS
            return whole(*args, levels=levels, **kw)

        solve.block_lagrangian = block_dual
    if a.log_cuts:
        cut = _lagrange.CutEngine.cut

        def logged(self, lam, forced, forbidden):
            t = time.perf_counter()
            value, kept = cut(self, lam, forced, forbidden)
            print(f"  cut: {self.elements} elements, multiplier {lam:.4g}, |S| "
                  f"{int(kept.sum())} (K {self.K}), L {value + lam * self.K:.4f}, "
                  f"{time.perf_counter() - t:.2f} s", flush=True)
            return value, kept

        _lagrange.CutEngine.cut = logged


def _max_elements(limit: int) -> None:
    """Min-cut graphs up to `limit` elements wherever `_lagrange.MAX_ELEMENTS` caps them (the
    box search's cells, the neighbourhood search, `nested`); `--bnb-max-elements` sets the
    large-alpha branch and bound's own cap."""
    from pipelines.ers import _bnb, solve

    _lagrange.MAX_ELEMENTS = _bnb.MAX_ELEMENTS = solve.MAX_ELEMENTS = limit
    _lagrange.engine_fits.__defaults__ = (limit,)


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kind", choices=("lane_keeping", "heavy_tailed"), default="heavy_tailed")
    p.add_argument("--n", type=int, default=20000)
    p.add_argument("--seed", type=int, default=21)
    p.add_argument("--time-limit", type=float, default=12.0)
    p.add_argument("--alphas", default=",".join(map(str, GRID)))
    p.add_argument("--round-trip", action="store_true",
                   help="also the time each remote cut spent outside the server's max flow")
    p.add_argument("--windows", help="an ers segment windows table instead of --kind")
    p.add_argument("--mode", default="lane_keep")
    p.add_argument("--condition", default="auto")
    p.add_argument("--work-limit", type=float, default=None)
    p.add_argument("--no-switch", action="store_true",
                   help="never give a cut up for push-relabel")
    p.add_argument("--dump", type=Path, help="save the cuts slower than --dump-over here")
    p.add_argument("--dump-over", type=float, default=3.0)
    p.add_argument("--recut", type=Path, help="cut the saved cuts again, and do nothing else")
    p.add_argument("--max-elements", type=int, default=None)
    p.add_argument("--bnb-max-elements", type=int, default=None,
                   help="the cap of the branch and bound at K >= BNB_FROM N")
    p.add_argument("--bnb-from", type=float, default=None,
                   help="the kept fraction from which the branch and bound runs")
    p.add_argument("--bnb-share", type=float, default=None,
                   help="stop the branch and bound on block sums at this share of its budget, "
                        "the box search getting the rest (tried in session 13, not kept)")
    p.add_argument("--child-step", type=float, default=None,
                   help="first dual step of a node from its parent's multiplier (FAR_STEP)")
    p.add_argument("--level-units-everywhere", action="store_true",
                   help="the block dual's per-element unit foresight at every kept fraction")
    p.add_argument("--block-dual-levels", default=None,
                   help="comma-separated blocks per component of the block dual's levels")
    p.add_argument("--log-cuts", action="store_true", help="print every cut of the solves")
    a = p.parse_args(argv)
    if a.recut:
        _recut(a.recut)
        return
    if a.no_switch:
        _cutchild.SWITCH_MIN_SECONDS = np.inf
    if a.max_elements:
        _max_elements(a.max_elements)
    from pipelines.ers import solve

    if a.bnb_max_elements:
        solve.BNB_MAX_ELEMENTS = a.bnb_max_elements
    if a.bnb_from is not None:
        solve.BNB_FROM = a.bnb_from
    if a.bnb_share is not None:
        whole = solve.branch_and_bound

        def shared(on, K, kept, *, time_limit, **kw):
            on_blocks = kw.get("cutoff", np.inf) < np.inf  # (its cutoff is the real incumbent)
            return whole(on, K, kept, time_limit=a.bnb_share * time_limit if on_blocks
                         else time_limit, **kw)

        solve.branch_and_bound = shared
    _session14(a)
    if a.dump:
        a.dump.mkdir(parents=True, exist_ok=True)
    alphas = [float(x) for x in a.alphas.split(",")]
    server_log = Path(tempfile.mkstemp(prefix="ers-cuts-")[1])
    rows, remote_times = _record(server_log, a.dump, a.dump_over)
    switched = []
    build = _cutchild.RemoteGraph._build

    def counting(self):
        switched.append(self.push_relabel)
        build(self)

    _cutchild.RemoteGraph._build = counting
    dt = 0.1
    if a.windows:
        X, dt = _windows(a.windows, a.mode, a.condition)
    else:
        X = (lane_keeping if a.kind == "lane_keeping" else heavy_tailed)(a.n, 50, seed=a.seed)
    started = time.perf_counter()
    tubes = fit_grid(X, alphas, dt=dt, time_limit=a.time_limit, work_limit=a.work_limit)
    print(f"{len(X)} trajectories, grid {time.perf_counter() - started:.1f} s")
    for alpha, t in zip(alphas, tubes):
        print(f"alpha {alpha:g}: gap {100 * t.gap:.2f}%, {t.status}, {t.seconds:.1f} s, "
              f"overrun {t.seconds - a.time_limit:+.2f} s")
    slow = [r["took"] for r in rows if r["took"] > 1.0]
    print(f"\n{len(rows)} cuts, {sum(r['took'] for r in rows):.1f} s; over 1 s: {len(slow)}, "
          f"{sum(slow):.1f} s")
    big = [r for r in rows if 150_000 <= r["elements"] < 300_000 and r["moved"] is not None]
    print("\ncuts on 150k-300k elements | count | us per element: median / p90 / p99 / max | s")
    for reuse in (True, False):
        rate = np.array([1e6 * r["took"] / r["elements"] for r in big if r["reuse"] == reuse])
        took = sum(r["took"] for r in big if r["reuse"] == reuse)
        print(f"{'reused trees' if reuse else 'fresh graph'} | {len(rate)} | "
              + " / ".join(f"{_pct(rate, q):.2f}" for q in (50, 90, 99, 100)) + f" | {took:.1f}")
    print("\nreused cuts by set move (share of the cell) | count | us per element: median / max")
    for lo, hi in ((0, 0.03), (0.03, 0.1), (0.1, 1.01)):
        rate = [1e6 * r["took"] / r["elements"] for r in big
                if r["reuse"] and lo <= r["moved"] < hi]
        print(f"{lo:g}-{hi:g} | {len(rate)} | {_pct(rate, 50):.2f} / {_pct(rate, 100):.2f}")
    print("\nslowest cuts: elements / trajectories / reused / seconds")
    for r in sorted(rows, key=lambda r: -r["took"])[:5]:
        print(f"{r['elements']} / {r['n']} / {r['reuse']} / {r['took']:.2f}")
    print(f"\ngraphs sent to a server: {len(switched)}, of them for push-relabel after a slow "
          f"cut: {sum(switched)}")
    worst = max(rows, key=lambda r: r["took"] / max(r["foreseen"], 1e-9), default=None)
    if worst is not None:
        print(f"\nworst against its foresight: {worst['took']:.2f} s where "
              f"{worst['foreseen']:.2f} s was foreseen ({worst['elements']} elements)")
    if a.round_trip:
        server = [float(x) for x in server_log.read_text().split()]
        extra = np.array(remote_times[: len(server)]) - np.array(server[: len(remote_times)])
        print(f"\nremote cuts: {len(extra)}, round trip beyond max flow: median "
              f"{1e3 * _pct(extra, 50):.2f} ms, max {1e3 * _pct(extra, 100):.2f} ms")
    server_log.unlink()


if __name__ == "__main__":
    main()
