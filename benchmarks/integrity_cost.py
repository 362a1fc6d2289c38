"""What the integrity checks of issue 19 cost the stages users run, not only their Parquet I/O.

Each stage command runs four times per round, in alternating order, as a user runs it (a
fresh `ers` process): as shipped, twice (their ratio is the noise floor); with the checks
taken out in the child before the CLI starts (page checksums neither written nor walked, no
value checks: finite values, plausible ranges, unique ids); and the same with polars'
writer, as before issue 19. What stays on every side: the type, null and allowed-value
checks that came before issue 19, and the stage folders' manifests (they record what a stage
wrote, so that it never removes what it did not). `benchmarks/parquet_io.py` measures the
Parquet I/O alone.

    python benchmarks/integrity_cost.py --logs LOGS --rounds 5 --work /tmp/ic [--json]

LOGS: CSV driving logs (e.g. `ers simulate -o LOGS --formats csv`). The stages: `ers ingest`
of LOGS, `ers segment` of those frames, `ers evaluate` of those windows against sets fitted
once (a short work-limited `ers fit`, not timed: the solver does no I/O worth measuring).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def checks_off(writer: str) -> None:
    """The stages' Parquet I/O without issue 19's checks: no page CRCs written (`writer`
    "pyarrow": our writer's settings otherwise; "polars": polars' writer, as before issue 19),
    no page walk on reading, no value checks."""
    import pyarrow.parquet as pq

    from pipelines import contracts, parquet_pages

    if writer == "polars":
        def write_parquet(df, sink, metadata=None):
            df.write_parquet(sink, compression="zstd", metadata=metadata)

        contracts.write_parquet = write_parquet
    keep_table, keep_writer = pq.write_table, pq.ParquetWriter

    def write_table(*args, **kw):
        kw["write_page_checksum"] = False
        keep_table(*args, **kw)

    class Writer(keep_writer):
        def __init__(self, *args, **kw):
            kw["write_page_checksum"] = False
            super().__init__(*args, **kw)

    pq.write_table, pq.ParquetWriter = write_table, Writer
    parquet_pages.verify = lambda source: 0
    contracts._check_values = lambda *args, **kw: None


SIDES = {"on": "as shipped", "again": "as shipped, a second time (the noise floor)",
         "off": "no checks, same writer", "before": "no checks, polars' writer (before issue 19)"}


def _child(side: str, argv: list[str]) -> None:
    sys.path.insert(0, str(ROOT))
    if side in ("off", "before"):
        checks_off("pyarrow" if side == "off" else "polars")
    from ers_cli.main import cli

    cli.main(argv, prog_name="ers")


def _run(side: str, argv: list[str]) -> tuple[float, float]:
    """Wall and CPU seconds (user + sys of the child) of one stage command."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run([sys.executable, __file__, "--child", side, "--", *argv], check=True,
                   stdout=subprocess.DEVNULL, cwd=ROOT)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=Path)
    ap.add_argument("--work", type=Path, default=Path("/tmp/integrity-cost"))
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--stages", default="ingest,segment,evaluate",
                    help="Comma-separated stages to time (ingest is always run once first).")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--child", choices=tuple(SIDES), help=argparse.SUPPRESS)
    ap.add_argument("argv", nargs="*", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        _child(a.child, a.argv)
        return
    if a.logs is None:
        ap.error("--logs is required")
    w = a.work
    shutil.rmtree(w, ignore_errors=True)
    w.mkdir(parents=True)
    q = ["-q"]
    stages = {
        "ingest": lambda s: ["ingest", str(a.logs), "-o", str(w / f"frames-{s}"), *q],
        "segment": lambda s: ["segment", str(w / "frames-on"), "-o", str(w / f"windows-{s}"),
                              *q],
        "evaluate": lambda s: ["evaluate", str(w / "windows-on"), "--sets", str(w / "sets"),
                               "-o", str(w / f"metrics-{s}"), *q],
    }
    timed = [st for st in stages if st in a.stages.split(",")]
    if "ingest" not in timed:
        _run("on", stages["ingest"]("on"))
    if "evaluate" in timed and "segment" not in timed:
        _run("on", stages["segment"]("on"))
    stages = {st: stages[st] for st in timed}
    best = {st: {s: [float("inf"), float("inf")] for s in SIDES} for st in stages}
    started = time.strftime("%H:%M", time.gmtime())
    load = [os.getloadavg()[0]]
    for r in range(a.rounds):
        for st, argv in stages.items():
            for s in (list(SIDES) if r % 2 == 0 else list(SIDES)[::-1]):
                if st == "evaluate" and not (w / "sets").exists():
                    subprocess.run([sys.executable, "-m", "ers_cli", "fit", str(w / "windows-on"),
                                    "-o", str(w / "sets"), "--alpha", "1,0.9,0.7,0.5",
                                    "--work-limit", "200", "-q"], check=True, cwd=ROOT)
                wall, cpu = _run(s, argv(s))
                b = best[st][s]
                b[0], b[1] = min(b[0], wall), min(b[1], cpu)
        load.append(os.getloadavg()[0])
    rows = {st: {**{f"{s}_s": [round(x, 2) for x in v[s]] for s in SIDES},
                 **{f"on/{s}": [round(v["on"][i] / v[s][i], 3) for i in (0, 1)]
                    for s in SIDES if s != "on"}} for st, v in best.items()}
    out = {"rounds": a.rounds, "utc": f"{started}-{time.strftime('%H:%M', time.gmtime())}",
           "load": [round(x, 1) for x in (min(load), max(load))], "stages": rows}
    if a.json:
        print(json.dumps(out))
        return
    print(f"best of {a.rounds} alternating rounds, {out['utc']} UTC, load {out['load']}")
    print("wall / CPU seconds (best of the rounds) and ratios; "
          + "; ".join(f"{s}: {what}" for s, what in SIDES.items()))
    print("| stage | on | again | off | before | on / again | on / off | on / before |")
    print("|---|---|---|---|---|---|---|---|")
    for st, v in rows.items():
        cells = [" / ".join(map(str, v[k])) for k in
                 ("on_s", "again_s", "off_s", "before_s", "on/again", "on/off", "on/before")]
        print(f"| {st} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
