"""CPU time of `ers report` in two checkouts, alternating, on the same run folder.

Each pair runs checkout A then checkout B (the order flips every pair, so a load that drifts
over the loop falls on both alike); the figure is user + sys CPU of the child (`os.wait4`),
which a shared machine inflates far less than wall time. Prints one row per run and the
medians with their ratio, for docs/benchmarks-report.md.

    /work/venv/bin/python benchmarks/report_cpu.py RUN_DIR BASE_CHECKOUT NEW_CHECKOUT \
        [--pairs 4] [--out /tmp/report_cpu]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path


def one(checkout: Path, run_dir: Path, out: Path) -> tuple[float, float, float]:
    """(wall s, user + sys CPU s, peak RSS MB) of one `ers report` in `checkout`."""
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "ers_cli", "report", str(run_dir), "-o",
                             str(out), "-q", "--force"], cwd=checkout,
                            env={**os.environ, "PYTHONPATH": str(checkout)})
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"ers report failed in {checkout} (status {status})")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("base", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--out", type=Path, default=Path("/tmp/report_cpu"))
    args = ap.parse_args()
    sides = {"base": args.base.resolve(), "new": args.new.resolve()}
    cpu: dict[str, list[float]] = {"base": [], "new": []}
    print("| pair | side | wall (s) | user + sys CPU (s) | peak RSS (MB) | load (1 min) |")
    print("|---|---|---|---|---|---|")
    for i in range(args.pairs):
        order = ["base", "new"] if i % 2 == 0 else ["new", "base"]
        for side in order:
            wall, used, rss = one(sides[side], args.run_dir.resolve(), args.out / side)
            cpu[side].append(used)
            print(f"| {i + 1} | {side} | {wall:.2f} | {used:.2f} | {rss:.0f} | "
                  f"{os.getloadavg()[0]:.2f} |", flush=True)
    b, n = statistics.median(cpu["base"]), statistics.median(cpu["new"])
    pairs = ", ".join(f"{100 * (y / x - 1):+.0f}%" for x, y in zip(cpu["base"], cpu["new"]))
    print(f"\nmedian CPU: base {b:.2f} s, new {n:.2f} s, new/base {n / b:.3f} "
          f"({100 * (n / b - 1):+.1f}%); pairs {pairs}")


if __name__ == "__main__":
    main()
