"""`ers bench`: the paper's "Algorithm Evaluation" section, reproduced and measured against.

Four sub-benchmarks (`distributions`, `sigma`, `timing`, `nested`), each writing a Parquet table,
PNG figures and a report section into one folder; `report.md` and `index.html` there cover every
sub-benchmark that has run into it. Every table carries the machine, versions and seed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipelines.bench import distributions, nested, sigma, timing
from pipelines.bench._machine import machine_info, machine_line, with_provenance
from pipelines import outputs
from pipelines.bench._output import Section, write_report
from pipelines.bench._settings import BenchSettings, resolve_settings
from pipelines.errors import UsageError

__all__ = ["SUITES", "BenchSettings", "resolve_settings", "run_bench"]

log = logging.getLogger("ers")

#: name -> (module, report title)
SUITES: dict[str, tuple[Any, str]] = {
    "distributions": (distributions, "Distribution analysis"),
    "sigma": (sigma, "Sets against sigma intervals"),
    "timing": (timing, "Computation time: exact vs the paper's baselines"),
    "nested": (nested, "Chained (nested) sweep vs independent exact solves"),
}


def run_bench(which: str, out_dir: str | Path, settings: BenchSettings, *, seed: int = 0,
              progress: Callable[[str, int, int], None] | None = None, force: bool = False
              ) -> dict[str, Any]:
    """Run one sub-benchmark or `all` into `out_dir`; returns a summary of what was written.

    `progress(name, done, total)` is called as each sub-benchmark advances.
    """
    names = list(SUITES) if which == "all" else [which]
    if any(n not in SUITES for n in names):
        raise UsageError(f"unknown benchmark {which!r}; choose from "
                         f"{', '.join(SUITES)} or all")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"{out_dir}: exists and is not a folder")
    # a bench folder accumulates sub-benchmarks: our files that a run does not rewrite stay
    with outputs.claim(out_dir, "bench", force=force, keep_ours=True) as target:
        return _run(names, out_dir, target, settings, seed, progress)


def _run(names, out_dir: Path, target: outputs.Output, settings: BenchSettings, seed: int,
         progress) -> dict[str, Any]:
    summary: dict[str, Any] = {"output": str(out_dir), "machine": machine_info(), "seed": seed,
                               "quick": settings.quick, "benchmarks": {}}
    for name in names:
        module, title = SUITES[name]
        start = time.perf_counter()
        with target.update() as staged:
            section = Section(name, title, staged)
            cb = (lambda done, total, _n=name: progress(_n, done, total)) if progress else None
            df = module.run(section, settings, seed, cb)
            section.parquet(with_provenance(df, seed), name)
            section.close()
            files = [out_dir / p.relative_to(staged) for p in sorted(staged.rglob("*"))
                     if p.is_file()]
        seconds = time.perf_counter() - start
        log.info("bench %s: %d rows in %.1f s", name, df.height, seconds)
        summary["benchmarks"][name] = {"rows": df.height, "seconds": round(seconds, 3),
                                       "files": [str(f) for f in files]}
    header = (f"Machine: {machine_line()}. Seed {seed}"
              f"{'; --quick sizes' if settings.quick else ''}. Tables: one Parquet file per "
              f"sub-benchmark beside this report (with machine, version and seed columns).")
    with target.update() as staged:
        write_report(target.dest, header, into=staged)
    md, page = out_dir / "report.md", out_dir / "index.html"
    summary["report"], summary["html"] = str(md), str(page)
    return summary
