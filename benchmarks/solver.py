"""Run the ERS methods side by side on generated instances; write their table at the head of
docs/benchmarks-solver.md (the `## ` sections below it, written by hand, are kept).

    python benchmarks/solver.py [speedup n500 n200 grid lanechange timelimit scale ...]
        [--time-limit S] [--grid-time-limit S] [--paper-time-limit S] [--limit-time-limit S]
        [--quick] [--doc PATH]

Instances: lane-keeping-like (smooth curves of 50 steps, correlated noise, a few outliers),
heavy-tailed (Student-t spreads) and, for `lanechange`, the simulator's lane-change windows
(`ers simulate` -> `ingest` -> `segment`, generated into a temporary folder); `timelimit` runs
the bundled sample's lane-keeping training windows at a short limit; `scale` the grid at
20k-100k trajectories (overruns, gaps, peak RSS, a work limit run twice, and with
`--previous PATH` the previous code's grid on the same instance, run at the same time).
Otherwise one process, one solve at a time: the machine is shared.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipelines.errors import UsageError
from pipelines.ers import fit_grid, fit_tube, n_keep
from pipelines.ers._coords import make_coords
from pipelines.ers.instances import heavy_tailed, lane_keeping
from pipelines.ers.solve import _solve_one

ROOT = Path(__file__).resolve().parent.parent
GRID = [1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1]
ROWS: list[dict] = []


def _row(scenario, instance, n, alpha, method, tube=None, **extra):
    k = None if np.isnan(alpha) else n - n_keep(alpha, n)  # NaN alpha: whole-grid summary
    r = {"scenario": scenario, "instance": instance, "N": n, "alpha": alpha, "k": k,
         "method": method}
    if tube is not None:
        r.update(objective=tube.objective, bound=tube.bound, gap=tube.gap, status=tube.status,
                 seconds=tube.seconds, nodes=tube.nodes)
    r.update(extra)
    ROWS.append(r)
    print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                   for k, v in r.items()), file=sys.stderr, flush=True)
    return r


def rank_milp(X, alpha, time_limit):
    """The plain rank MILP in HiGHS (same heuristics and warm start), for comparison."""
    from pipelines.ers.problem import relative_gap

    t0 = time.perf_counter()
    C = make_coords(X, 0.1, (1.0, 1.0))
    K = n_keep(alpha, X.shape[0])
    kept, bound, status, nodes = _solve_one(C, K, [], method="exact", time_limit=time_limit,
                                            mip_gap=1e-6, seed=0, engine="highs")
    obj = C.size(kept)
    return {"objective": obj, "bound": bound, "gap": relative_gap(obj, bound),
            "status": status, "seconds": time.perf_counter() - t0, "nodes": nodes}


def speedup(args):
    X = lane_keeping(100, 50, seed=11)
    ks = [1, 5, 10] if args.quick else list(range(1, 11))
    for k in ks:
        alpha = (100 - k) / 100
        # exact takes a millisecond or less here: the median of three runs, so one scheduler
        # hiccup on the shared machine does not decide the speedup (paper-milp runs once)
        runs = sorted((fit_tube(X, alpha, time_limit=args.time_limit) for _ in range(3)),
                      key=lambda t: t.seconds)
        ex = runs[1]
        try:
            pm = fit_tube(X, alpha, method="paper-milp", time_limit=args.paper_time_limit)
        except UsageError as exc:  # baselines missing: compare against the rank MILP only
            pm = None
            print(f"paper-milp unavailable: {exc}", file=sys.stderr)
        rm = rank_milp(X, alpha, args.paper_time_limit)
        _row("speedup", "lane-keeping", 100, alpha, "exact", ex)
        if pm is not None:
            _row("speedup", "lane-keeping", 100, alpha, "paper-milp", pm,
                 speedup=pm.seconds / max(ex.seconds, 1e-9),
                 agrees=abs(pm.objective - ex.objective) <= 1e-6 * max(1.0, ex.objective))
        _row("speedup", "lane-keeping", 100, alpha, "rank-milp (HiGHS)", None, **rm,
             speedup=rm["seconds"] / max(ex.seconds, 1e-9))


def single(args, scenario, n, alpha, with_rank=True):
    for name, make in (("lane-keeping", lane_keeping), ("heavy-tailed", heavy_tailed)):
        X = make(n, 50, seed=12)
        ex = fit_tube(X, alpha, time_limit=args.time_limit)
        gr = fit_tube(X, alpha, method="greedy")
        _row(scenario, name, n, alpha, "exact", ex)
        _row(scenario, name, n, alpha, "greedy", gr)
        if with_rank and not args.quick:
            rm = rank_milp(X, alpha, args.paper_time_limit)
            _row(scenario, name, n, alpha, "rank-milp (HiGHS)", None, **rm)


def grid(args, X=None, instance="lane-keeping", scenario="grid"):
    if X is None:
        X = lane_keeping(1000, 50, seed=13)
    n = X.shape[0]
    for method in ("exact", "nested", "greedy"):
        t0 = time.perf_counter()
        tubes = fit_grid(X, GRID, method=method, time_limit=args.grid_time_limit)
        total = time.perf_counter() - t0
        for a, t in zip(GRID, tubes):
            _row(scenario, instance, n, a, method, t)
        _row(scenario, instance, n, float("nan"), f"{method} (whole grid)", None,
             seconds=total, gap=max(t.gap for t in tubes),
             status=f"{sum(t.status == 'optimal' for t in tubes)}/{len(tubes)} optimal")
        if args.quick:
            break


def _train_windows(scenario: str, commands):
    """The training windows made by running `commands(tmp)` (ers argument lists whose last one
    writes `tmp/windows`) through the real CLI, or None after saying which command failed."""
    import polars as pl
    from click.testing import CliRunner

    from ers_cli.main import cli

    with tempfile.TemporaryDirectory() as tmp:
        runner = CliRunner()
        for cmd in commands(tmp):
            res = runner.invoke(cli, cmd)
            if res.exit_code != 0:
                print(f"{scenario}: {cmd[0]} failed: {res.output}", file=sys.stderr)
                return None
        return pl.read_parquet(f"{tmp}/windows/windows.parquet").filter(
            pl.col("split") == "train")


def lanechange(args):
    from pipelines.ers.sets import mode_trajectories

    df = _train_windows("lanechange", lambda tmp: [
        ["simulate", "-o", f"{tmp}/logs", "--subjects", "4", "--lane-changes", "300",
         "--formats", "csv", "-q"],
        ["ingest", f"{tmp}/logs", "-o", f"{tmp}/frames", "-q"],
        ["segment", f"{tmp}/frames", "-o", f"{tmp}/windows", "-q"]])
    if df is None:
        return
    X, _, _ = mode_trajectories(df, "lane_change")
    grid(args, X, instance=f"simulated lane change (N={X.shape[0]})", scenario="lanechange")


def timelimit(args):
    """Time limits on the bundled sample's lane-keeping windows (thousands of trajectories).

    Each solve must end within ~10% or 0.5 s of its limit: `overrun` is wall time minus limit.
    """
    from pipelines.ers.sets import mode_trajectories

    df = _train_windows("timelimit", lambda tmp: [
        ["ingest", str(ROOT / "sample_data"), "-o", f"{tmp}/frames", "-q"],
        ["segment", f"{tmp}/frames", "-o", f"{tmp}/windows", "-q"]])
    if df is None:
        return
    X, dt, _ = mode_trajectories(df, "lane_keep")
    n = X.shape[0]
    for a in GRID[1:]:
        t0 = time.perf_counter()
        t = fit_tube(X, a, dt=dt, time_limit=args.limit_time_limit)
        wall = time.perf_counter() - t0
        _row("timelimit", f"sample lane keeping (N={n})", n, a, "exact", t,
             limit=args.limit_time_limit, overrun=wall - args.limit_time_limit)


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


PREVIOUS = """
import sys, time, json
sys.path.insert(0, {root!r})
from pipelines.ers import fit_grid
from pipelines.ers.instances import heavy_tailed, lane_keeping
X = {make}({n}, 50, seed=21)
tubes = fit_grid(X, {grid!r}, time_limit={limit})
print(json.dumps([dict(objective=t.objective, bound=t.bound, gap=t.gap, status=t.status,
                       seconds=t.seconds) for t in tubes]))
"""


def _previous(args, make: str, n: int, limit: float):
    """The previous code's whole grid on the same instance, started in a process of its own
    so that it runs beside the current code, under the same load."""
    import subprocess

    if not args.previous:
        return None
    code = PREVIOUS.format(root=args.previous, make=make, n=n, grid=GRID, limit=limit)
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _previous_rows(proc) -> list[dict] | None:
    import json

    if proc is None:
        return None
    out, err = proc.communicate(timeout=7200)
    if proc.returncode != 0:
        print(f"scale: previous code failed: {err[-500:]}", file=sys.stderr)
        return None
    return json.loads(out.strip().splitlines()[-1])


def scale(args):
    """The grid at 20k-100k trajectories: time limits held (worst overrun), gaps, peak RSS;
    two runs under one work limit compared; with `--previous`, the previous code's grid on
    the same instance at the same time (`prev_gap`, and `gap_ratio` = gap / prev_gap)."""
    limits = dict(zip(args.scale_sizes, args.scale_time_limits))
    for n in args.scale_sizes:
        kinds = (("lane-keeping", lane_keeping), ("heavy-tailed", heavy_tailed))
        for name, make in kinds[: 2 if n <= args.heavy_up_to else 1]:
            limit = limits[n]
            prev = _previous(args, make.__name__, n, limit)
            X = make(n, 50, seed=21)
            t0 = time.perf_counter()
            tubes = fit_grid(X, GRID, time_limit=limit)
            total = time.perf_counter() - t0
            old = _previous_rows(prev)
            for j, (a, t) in enumerate(zip(GRID, tubes)):
                extra = {}
                if old is not None:
                    o = old[j]
                    extra = dict(prev_objective=o["objective"], prev_bound=o["bound"],
                                 prev_gap=o["gap"], prev_overrun=o["seconds"] - limit,
                                 gap_ratio=t.gap / o["gap"] if o["gap"] > 0 else None)
                _row("scale", name, n, a, "exact", t, limit=limit, overrun=t.seconds - limit,
                     **extra)
            extra = {}
            if old is not None:
                extra = dict(prev_gap=max(o["gap"] for o in old),
                             prev_overrun=max(o["seconds"] for o in old) - limit)
            _row("scale", name, n, float("nan"), "exact (whole grid)", None, seconds=total,
                 gap=max(t.gap for t in tubes), limit=limit,
                 overrun=max(t.seconds for t in tubes) - limit, rss_mb=_peak_rss_mb(),
                 status=f"{sum(t.status == 'optimal' for t in tubes)}/{len(tubes)} optimal",
                 **extra)
            del X, tubes
    n = args.scale_sizes[0]
    X = lane_keeping(n, 50, seed=21)
    runs = [fit_grid(X, [0.9, 0.5], time_limit=10 * args.scale_work_limit,
                     work_limit=args.scale_work_limit) for _ in range(2)]
    for a, t, u in zip([0.9, 0.5], *runs):
        same = bool(np.array_equal(t.kept, u.kept) and t.bound == u.bound
                    and t.status == u.status)
        _row("scale", "lane-keeping", n, a, f"exact, work limit {args.scale_work_limit:g}", t,
             agrees=same, other_seconds=u.seconds)


def _fmt(v, key):
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return ""
    if key == "gap":
        return f"{v:.1e}"
    if key in ("prev_gap",):
        return f"{v:.1e}"
    if key == "gap_ratio":
        return f"{v:.2f}"
    if key in ("seconds", "overrun", "other_seconds", "prev_overrun"):
        return f"{v:+.2f}" if key.endswith("overrun") else f"{v:.2f}"
    if key == "rss_mb":
        return f"{v:.0f}"
    if key == "speedup":
        return f"{v:.0f}x"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _kept_sections(path: Path) -> str:
    """The hand-written part of the doc: everything from its first `## ` heading."""
    if not path.exists():
        return ""
    text = path.read_text()
    at = text.find("\n## ")
    return "" if at < 0 else text[at:]


def write_doc(path: Path, argv: list[str]) -> None:
    cols = ["scenario", "instance", "N", "alpha", "k", "method", "objective", "bound", "gap",
            "status", "seconds", "nodes", "speedup", "agrees", "limit", "overrun"]
    if any("rss_mb" in r or "other_seconds" in r for r in ROWS):
        cols += ["other_seconds", "rss_mb"]
    if any("prev_gap" in r for r in ROWS):
        cols += ["prev_objective", "prev_bound", "prev_gap", "gap_ratio", "prev_overrun"]
    lines = [
        "# ERS solver benchmarks",
        "",
        f"Command: `python benchmarks/solver.py {' '.join(argv)}`  ",
        (f"Machine: {platform.platform()}, {os.cpu_count()} cores (shared), Python "
        f"{platform.python_version()}, HiGHS {_highs_version()}; "
        f"{_dt.datetime.now().strftime('%Y-%m-%d %H:%M')}."),
        "",
        ("`exact` is the default method (Lagrangian min-cut branch and bound; below alpha "
        "0.6 the box search, whose small cells are settled by min cuts and that branch and "
        "bound, see docs/solver.md); `rank-milp "
        "(HiGHS)` is the rank formulation handed to HiGHS with the same warm start; "
        "`paper-milp` the paper's big-M MILP. Seconds are per solve; gap = "
        "(objective - bound) / objective with a proven bound. `timelimit` rows: wall time of "
        "`fit_tube` minus its time limit (`overrun`)."),
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for r in ROWS:
        lines.append("| " + " | ".join(_fmt(r.get(c), c) for c in cols) + " |")
    path.parent.mkdir(parents=True, exist_ok=True)
    kept = _kept_sections(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n" + kept)
    tmp.replace(path)


def _highs_version() -> str:
    try:
        from importlib.metadata import version

        return version("highspy")
    except ImportError:
        return "?"


SCENARIOS = {
    "speedup": speedup,
    "n500": lambda a: single(a, "n500", 500, 0.9),
    "n200": lambda a: single(a, "n200", 200, 0.5),
    "grid": grid,
    "lanechange": lanechange,
    "timelimit": timelimit,
    "scale": scale,
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("which", nargs="*", default=list(SCENARIOS), help=", ".join(SCENARIOS))
    p.add_argument("--time-limit", type=float, default=60.0, help="exact, per solve")
    p.add_argument("--grid-time-limit", type=float, default=10.0, help="per solve in grids")
    p.add_argument("--paper-time-limit", type=float, default=120.0,
                   help="paper-milp and rank-milp, per solve")
    p.add_argument("--limit-time-limit", type=float, default=5.0,
                   help="per solve in the timelimit scenario")
    p.add_argument("--scale-sizes", type=lambda t: [int(v) for v in t.split(",")],
                   default=[20000, 50000, 100000], help="N of the scale scenario")
    p.add_argument("--scale-time-limits", type=lambda t: [float(v) for v in t.split(",")],
                   default=[12.0, 30.0, 60.0], help="per solve, one per size")
    p.add_argument("--scale-work-limit", type=float, default=3000.0,
                   help="work units per solve of the repeated runs")
    p.add_argument("--heavy-up-to", type=int, default=20000,
                   help="heavy-tailed instances too up to this N")
    p.add_argument("--previous", default=None,
                   help="a checkout of the previous code: its scale grids run beside")
    p.add_argument("--quick", action="store_true", help="fewer k values and methods")
    p.add_argument("--doc", default=str(ROOT / "docs" / "benchmarks-solver.md"))
    args = p.parse_args(argv)
    unknown = [w for w in args.which if w not in SCENARIOS]
    if unknown:
        p.error(f"unknown scenario(s) {unknown}; choose from {', '.join(SCENARIOS)}")
    for name in args.which:
        SCENARIOS[name](args)
        write_doc(Path(args.doc), argv)  # after each scenario: a late failure keeps the rest
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
