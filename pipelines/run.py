"""The whole pipeline from one config: ingest -> segment -> train -> fit -> evaluate -> report.

Each stage writes its own folder under the run directory through the same library functions the
single-stage commands use, so `ers run` and a hand-typed chain of commands give the same files.
A rerun rewrites every stage; each file is replaced atomically.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipelines import config as cfg
from pipelines import contracts
from pipelines.errors import UsageError
from pipelines.executor import Executor

log = logging.getLogger("ers")

STAGES = ("ingest", "segment", "train", "fit", "evaluate", "report")


def resolve_inputs(conf: dict[str, Any], inputs: list[str] | None) -> list[str]:
    """Inputs given on the command line, else the config's, relative to the config file."""
    if inputs:
        return list(inputs)
    base = Path(conf["_path"]).parent if "_path" in conf else cfg.CONFIG_DIR.parent
    out = []
    for item in conf["run"]["inputs"]:
        p = Path(item)
        out.append(str(p if p.is_absolute() else base / p))
    return out


def run_pipeline(conf: dict[str, Any], out_dir: str | Path, inputs: list[str] | None = None,
                 progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run every stage with the settings in `conf` (a merged config, see `config.load_config`).

    With the Dask executor the stages share one client (one LocalCluster for the whole run).
    """
    out = Path(out_dir)
    sources = resolve_inputs(conf, inputs)
    if not sources:
        raise UsageError("no inputs to ingest: give paths or set [run] inputs in the config")
    spread = {k: conf[k] for k in ("jobs", "executor", "scheduler")}
    with Executor.of(conf["executor"], conf["jobs"], conf["scheduler"]).session():
        return _stages(conf, out, sources, spread, progress)


def _stages(conf, out: Path, sources: list[str], spread: dict[str, Any], progress
            ) -> dict[str, Any]:
    from pipelines.ers import fit_sets
    from pipelines.evaluate import evaluate, write_evaluation
    from pipelines.fingerprint import sets_metadata
    from pipelines.ingest import ingest
    from pipelines.intent import train_intent
    from pipelines.report import build_report
    from pipelines.segment import segment, windows_metadata

    seed = conf["seed"]
    summary: dict[str, Any] = {"output": str(out), "stages": {}}
    started = time.perf_counter()

    def stage(i: int, name: str) -> float:
        log.info(f"[{i}/{len(STAGES)}] {name}")
        if progress:
            progress(i - 1, len(STAGES))
        return time.perf_counter()

    t = stage(1, "ingest")
    ing = dict(conf["ingest"])
    summary["stages"]["ingest"] = ingest(sources, out / "frames", fmt=ing.pop("format"),
                                         **spread, **ing)
    _done("ingest", t, summary)

    t = stage(2, "segment")
    windows = segment(out / "frames", seed=seed, **spread, **conf["segment"])
    contracts.write_table(windows, out / "windows", contracts.WINDOWS,
                          metadata=windows_metadata(windows, conf["segment"]))
    summary["stages"]["segment"] = {"windows": windows.height}
    _done("segment", t, summary)

    t = stage(3, "train")
    frames = contracts.read_table(out / "frames", contracts.FRAMES)
    model, intent_metrics, intent_summary = train_intent(
        windows, frames=frames, seed=seed, segment_settings=conf["segment"], **conf["train"])
    model.save(out / "intent", metrics=intent_metrics, summary=intent_summary)
    summary["stages"]["train"] = intent_summary
    _done("train", t, summary)

    t = stage(4, "fit")
    fit = dict(conf["fit"])
    sets, membership = fit_sets(windows, weights=tuple(fit.pop("weights")), seed=seed, **spread,
                                **fit)
    with contracts.folder_update(out / "sets") as staged:
        contracts.write_table(sets, staged, contracts.SETS,
                              metadata=sets_metadata(windows, sets))
        contracts.write_table(membership, staged, contracts.MEMBERSHIP)
    summary["stages"]["fit"] = {"sets": sets.height,
                                "optimal": int((sets["status"] == "optimal").sum()),
                                "max_gap": float(sets["gap"].max())}
    _done("fit", t, summary)

    t = stage(5, "evaluate")
    ev = conf["evaluate"]
    metrics, window_metrics, eval_summary = evaluate(windows, sets, model=model, seed=seed,
                                                     **spread, **ev)
    write_evaluation(out / "metrics", metrics, window_metrics, eval_summary)
    eval_summary.pop("baseline_curve", None)
    summary["stages"]["evaluate"] = eval_summary
    _done("evaluate", t, summary)

    t = stage(6, "report")
    index = build_report(out, out / "report")
    summary["report"] = str(index)
    _done("report", t, summary)
    if progress:
        progress(len(STAGES), len(STAGES))
    summary["seconds"] = round(time.perf_counter() - started, 2)
    return summary


def _done(name: str, started: float, summary: dict[str, Any]) -> None:
    seconds = time.perf_counter() - started
    summary.setdefault("seconds_per_stage", {})[name] = round(seconds, 2)
    log.info(f"      {name} done in {seconds:.1f} s")
