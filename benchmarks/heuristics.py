"""Swap search and peeling, timed one after the other with another checkout's code on the
same instances: the sets they return and the seconds they take, each the best of
`--repeats` after an untimed call (issue 15, sessions 16 and 17; docs/benchmarks-solver.md,
"The same sets, sooner" and "Peeling and swap search keep their pointers").

    python benchmarks/heuristics.py [--n 4227] [--ks 3800,2100,423] [--repeats 3] \
        [--previous OLD]

Per K on `lane_keeping(n, 50)`: a batched peel from every trajectory down to K (as the grid's
warm-up runs it), a step-by-step one (`record`, as a grid's shared peel runs it), and swap
search from the peel's set. The digest names the kept set, so equal digests mean equal sets.
`--previous PATH` runs the same in a process whose `pipelines` comes from PATH, then prints
both and their ratio."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(n: int, ks: list[int], repeats: int) -> list[dict]:
    from pipelines.ers._coords import make_coords
    from pipelines.ers.heuristics import peel, swap_search
    from pipelines.ers.instances import lane_keeping

    C = make_coords(lane_keeping(n, 50, seed=0), 0.1, (1.0, 1.0))

    def best(fn):
        times, out = [], fn()  # a first call untimed: imports and first-touch pages
        for _ in range(repeats):
            t = time.perf_counter()
            out = fn()
            times.append(time.perf_counter() - t)
        return min(times), out

    rows = []
    for K in ks:
        peel_s, kept = best(lambda: peel(C, K))
        steps_s, _ = best(lambda: peel(C, K, record={K: None}))
        swap_s, swapped = best(lambda: swap_search(C, kept))
        rows.append({"K": K, "peel_s": peel_s, "peel_steps_s": steps_s, "swap_s": swap_s,
                     "size": C.size(swapped),
                     "digest": hashlib.sha1(swapped.tobytes()).hexdigest()[:10]})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=4227, help="trajectories (4,227: the default "
                    "dataset's stride-2 lane keeping)")
    ap.add_argument("--ks", default="3800,2100,423", help="kept counts")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--previous", default=None, help="a checkout of the code to compare")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # the child's output
    a = ap.parse_args()
    ks = [int(k) for k in a.ks.split(",")]
    if a.json:
        print(json.dumps(measure(a.n, ks, a.repeats)))
        return
    sys.path.insert(0, str(ROOT))
    now = measure(a.n, ks, a.repeats)
    old = None
    if a.previous:
        env = dict(os.environ, PYTHONPATH=str(Path(a.previous).resolve()))
        out = subprocess.run([sys.executable, __file__, "--json", "--n", str(a.n), "--ks", a.ks,
                              "--repeats", str(a.repeats)], env=env, check=True,
                             capture_output=True, text=True).stdout
        old = {r["K"]: r for r in json.loads(out)}
    print(f"lane_keeping({a.n}, 50), best of {a.repeats}; seconds" +
          (" (previous / this code = ratio)" if old else ""))
    print("| K | peel | step-by-step peel | swap search | size after swaps | same sets |")
    print("|---|---|---|---|---|---|")
    for r in now:
        p = old.get(r["K"]) if old else None

        def cell(key):
            return f"{p[key]:.3f} / {r[key]:.3f} = {p[key] / r[key]:.1f}x" if p else \
                f"{r[key]:.3f}"
        same = "—" if p is None else ("yes" if p["digest"] == r["digest"] else "no")
        print(f"| {r['K']} | {cell('peel_s')} | {cell('peel_steps_s')} | {cell('swap_s')} | "
              f"{r['size']:.4f} | {same} |")


if __name__ == "__main__":
    main()
