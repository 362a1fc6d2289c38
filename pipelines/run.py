"""The whole pipeline from one config: ingest -> segment -> train -> fit -> evaluate -> report.

Each stage writes its own folder under the run directory through the same library functions the
single-stage commands use, so `ers run` and a hand-typed chain of commands give the same files.
Each stage folder is swapped in as one (`pipelines.outputs`) and its manifest records the content
ids of the folders it was made from and a hash of the settings it used. A rerun therefore
resumes: a stage whose folder is whole (verified against its manifest), whose settings are the
same and whose inputs are the very folders now on disk is kept as it is; every other stage, and
all below it, is redone (`fresh` redoes all). The run folder's manifest names the run, its config
hash, its inputs and the stages done (and which were kept), so an interrupted run is visible as
such, and the report refuses stage folders that do not come from one chain of stages.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipelines import config as cfg
from pipelines import contracts, outputs
from pipelines.errors import InputError, UsageError
from pipelines.executor import Executor

log = logging.getLogger("ers")

STAGES = ("ingest", "segment", "train", "fit", "evaluate", "paper", "report")
#: `paper` runs only with `[run] paper_table = true`: the paper's tube (no conditioning, one
#: lane-change tube, plain sets) fitted and scored like the run's sets, for the report to set
#: its table beside theirs (docs/conditioning.md)
PAPER_TUBE = {"condition": "none", "directions": "pooled", "calibrate": "none"}

#: The folder each stage writes, and the stages (by folder) it reads.
FOLDERS = {"ingest": "frames", "segment": "windows", "train": "intent", "fit": "sets",
           "evaluate": "metrics", "paper": "paper", "report": "report"}
READS = {"ingest": (), "segment": ("frames",), "train": ("windows", "frames"),
         "fit": ("windows",), "evaluate": ("windows", "sets", "intent"),
         "paper": ("windows", "intent"),
         "report": ("frames", "windows", "intent", "sets", "metrics")}
#: The config sections whose values change what a stage writes, and the stages that draw on
#: the seed.
SECTIONS = {"ingest": ("ingest",), "segment": ("segment",), "train": ("train", "segment"),
            "fit": ("fit",), "evaluate": ("evaluate",), "paper": ("fit", "evaluate"),
            "report": ("report", "run")}
SEEDED = ("segment", "train", "fit", "evaluate", "paper")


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
                 progress: Callable[[int, int], None] | None = None, *, force: bool = False,
                 fresh: bool = False) -> dict[str, Any]:
    """Run every stage with the settings in `conf` (a merged config, see `config.load_config`),
    keeping the stages of a previous run that are up to date unless `fresh`.

    With the Dask executor the stages share one client (one LocalCluster for the whole run).
    `force` lets the run (and each stage) write beside files ers did not write.
    """
    out = Path(out_dir)
    sources = resolve_inputs(conf, inputs)
    if not sources:
        raise UsageError("no inputs to ingest: give paths or set [run] inputs in the config")
    with outputs.claim(out, "run", force=force) as target:
        run_id = uuid.uuid4().hex
        out.mkdir(parents=True, exist_ok=True)
        logs = _fingerprints(sources)
        manifest = {"stage": "run", "run": run_id, "complete": False,
                    "config_sha256": _config_hash(conf), "inputs": logs, "stages": {},
                    "kept": []}
        outputs.write_manifest(target.dest, manifest)
        with outputs.run_scope(run_id), \
                Executor.of(conf["executor"], conf["jobs"], conf["scheduler"]).session():
            summary = _Run(conf, out, sources, logs, progress, force, fresh,
                           lambda name, kept: _stage_done(target.dest, manifest, name, kept)
                           ).all()
        manifest["complete"] = True
        outputs.write_manifest(target.dest, manifest)
        return summary


def _stage_done(folder: Path, manifest: dict[str, Any], name: str, kept: bool) -> None:
    manifest["stages"][name] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    if kept:
        manifest["kept"].append(name)
    outputs.write_manifest(folder, manifest)
    outputs.fault_point("stage")


def _config_hash(conf: dict[str, Any]) -> str:
    doc = {k: v for k, v in conf.items() if not k.startswith("_")}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def _fingerprints(sources: list[str]) -> list[dict[str, Any]]:
    """Path, size and mtime of every input file (what a rerun would have to match)."""
    out = []
    for src in sources:
        p = Path(src)
        files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
        for f in files:
            try:
                st = f.stat()
            except OSError:
                continue
            out.append({"path": str(f), "size": st.st_size, "mtime_ns": st.st_mtime_ns})
    return out


def settings_hash(conf: dict[str, Any], stage: str) -> str:
    """What decides a stage's output beside its inputs: its config sections, the seed, the
    version of ers, and the content of a mapping file the ingest settings name."""
    doc: dict[str, Any] = {"ers": _version(), "seed": conf["seed"] if stage in SEEDED else None,
                           **{sec: conf.get(sec, {}) for sec in SECTIONS[stage]}}
    mapping = Path(str(conf.get("ingest", {}).get("mapping", ""))) if stage == "ingest" else None
    if mapping is not None and mapping.is_file():
        doc["mapping_sha256"] = outputs.file_digest(mapping)["sha256"]
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def _version() -> str:
    from pipelines import __version__

    return __version__


def _same_inputs(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Two lineages name the same folders' contents (paths and run ids aside)."""
    def key(lin: dict[str, Any]) -> dict[str, tuple]:
        return {r: (e.get("stage"), e.get("id")) for r, e in lin.items() if isinstance(e, dict)}
    return key(a) == key(b)


class _Run:
    """The stages of one `ers run`, each redone or kept, and the tables they hand on."""

    def __init__(self, conf, out: Path, sources: list[str], logs: list[dict[str, Any]], progress,
                 force: bool, fresh: bool, done: Callable[[str, bool], None]):
        self.conf, self.out, self.sources, self.progress = conf, out, sources, progress
        self.force, self.fresh, self.done = force, fresh, done
        self.spread = {k: conf[k] for k in ("jobs", "executor", "scheduler")}
        digest = hashlib.sha256(json.dumps(logs, sort_keys=True).encode()).hexdigest()
        self.logs = {"logs": {"stage": "logs", "id": digest, "run": None, "path": None}}
        self.summary: dict[str, Any] = {"output": str(out), "stages": {}}
        self._tables: dict[str, Any] = {}

    def all(self) -> dict[str, Any]:
        started = time.perf_counter()
        stages = [s for s in STAGES if s != "paper" or self.conf["run"]["paper_table"]]
        for i, name in enumerate(stages, 1):
            log.info(f"[{i}/{len(stages)}] {name}")
            if self.progress:
                self.progress(i - 1, len(stages))
            t = time.perf_counter()
            inputs = self.logs if name == "ingest" else outputs.lineage(
                {f: self.out / f for f in READS[name]})
            settings = settings_hash(self.conf, name)
            kept = not self.fresh and self._up_to_date(name, inputs, settings)
            if kept:
                self.summary["stages"][name] = {"kept": True}
            else:
                with outputs.recording(inputs, settings):
                    getattr(self, name)()
            self.done(name, kept)
            seconds = time.perf_counter() - t
            self.summary.setdefault("seconds_per_stage", {})[name] = round(seconds, 2)
            log.info(f"      {name} {'kept (up to date)' if kept else 'done'} in {seconds:.1f} s")
        self.summary["report"] = str(self.out / "report" / "index.html")
        if self.progress:
            self.progress(len(stages), len(stages))
        self.summary["seconds"] = round(time.perf_counter() - started, 2)
        return self.summary

    def _up_to_date(self, name: str, inputs: dict[str, Any], settings: str) -> bool:
        """The stage's folder is whole and was made by this stage, with these settings, from
        the folders now on disk."""
        folder = self.out / FOLDERS[name]
        try:
            manifest = outputs.read_manifest(folder) if folder.is_dir() else None
            if (manifest is None or manifest["stage"] != name or not manifest.get("complete")
                    or manifest.get("settings") != settings
                    or not _same_inputs(manifest.get("inputs") or {}, inputs)):
                return False
            outputs.verify(folder)
        except InputError:
            return False
        return True

    # -- what the later stages take from the earlier ones (read back when those were kept) ---

    def table(self, name: str):
        if name not in self._tables:
            if name == "windows":
                self._tables[name] = contracts.read_table(self.out / "windows", contracts.WINDOWS)
            elif name == "sets":
                self._tables[name] = contracts.read_table(self.out / "sets", contracts.SETS)
            elif name == "model":
                from pipelines.intent import load_model

                self._tables[name] = load_model(self.out / "intent")
        return self._tables[name]

    # -- the stages ----------------------------------------------------------------------------

    def ingest(self) -> None:
        from pipelines.ingest import ingest

        ing = dict(self.conf["ingest"])
        self.summary["stages"]["ingest"] = ingest(self.sources, self.out / "frames",
                                                  fmt=ing.pop("format"), force=self.force,
                                                  **self.spread, **ing)

    def segment(self) -> None:
        from pipelines.segment import segment_to_file

        conf = self.conf
        # streamed log by log as `ers segment` does; later stages read the file back
        with outputs.claim(self.out / "windows", "segment", force=self.force) as target, \
                target.update() as staged:
            done = segment_to_file(self.out / "frames",
                                   contracts.output_file(staged, contracts.WINDOWS),
                                   settings=conf["segment"], seed=conf["seed"], **self.spread,
                                   **conf["segment"])
        self._tables.pop("windows", None)
        self.summary["stages"]["segment"] = {"windows": done["windows"]}

    def train(self) -> None:
        from pipelines.intent import train_intent

        conf = self.conf
        model, intent_metrics, intent_summary = train_intent(
            self.table("windows"), frames=self.out / "frames", seed=conf["seed"],
            segment_settings=conf["segment"], **conf["train"])
        model.save(self.out / "intent", metrics=intent_metrics, summary=intent_summary,
                   force=self.force)
        self._tables["model"] = model
        self.summary["stages"]["train"] = intent_summary

    def fit(self) -> None:
        from pipelines.ers import fit_sets
        from pipelines.fingerprint import sets_metadata

        windows = self.table("windows")
        fit = dict(self.conf["fit"])
        sets, membership = fit_sets(windows, weights=tuple(fit.pop("weights")),
                                    seed=self.conf["seed"], **self.spread, **fit)
        with outputs.claim(self.out / "sets", "fit", force=self.force) as target, \
                target.update() as staged:
            contracts.write_table(sets, staged, contracts.SETS,
                                  metadata=sets_metadata(windows, sets))
            contracts.write_table(membership, staged, contracts.MEMBERSHIP)
        self._tables["sets"] = sets
        self.summary["stages"]["fit"] = {"sets": sets.height,
                                         "optimal": int((sets["status"] == "optimal").sum()),
                                         "max_gap": float(sets["gap"].max())}

    def evaluate(self) -> None:
        from pipelines.evaluate import evaluate, write_evaluation

        metrics, window_metrics, eval_summary = evaluate(
            self.table("windows"), self.table("sets"), model=self.table("model"),
            seed=self.conf["seed"], **self.spread, **self.conf["evaluate"])
        write_evaluation(self.out / "metrics", metrics, window_metrics, eval_summary,
                         force=self.force)
        eval_summary.pop("baseline_curve", None)
        self.summary["stages"]["evaluate"] = eval_summary

    def paper(self) -> None:
        from pipelines.ers import fit_sets
        from pipelines.evaluate import evaluate
        from pipelines.fingerprint import sets_metadata

        windows = self.table("windows")
        fit = {**self.conf["fit"], **PAPER_TUBE}
        sets, membership = fit_sets(windows, weights=tuple(fit.pop("weights")),
                                    seed=self.conf["seed"], **self.spread, **fit)
        metrics, window_metrics, _ = evaluate(
            windows, sets, model=self.table("model"), seed=self.conf["seed"], **self.spread,
            **self.conf["evaluate"])
        with outputs.claim(self.out / "paper", "paper", force=self.force) as target, \
                target.update() as staged:
            contracts.write_table(sets, staged, contracts.SETS,
                                  metadata=sets_metadata(windows, sets))
            contracts.write_table(membership, staged, contracts.MEMBERSHIP)
            contracts.write_table(metrics, staged / "metrics.parquet", contracts.METRICS)
            contracts.write_table(window_metrics, staged / "windows.parquet",
                                  contracts.WINDOW_METRICS)
        self.summary["stages"]["paper"] = {"sets": sets.height, **PAPER_TUBE}

    def report(self) -> None:
        from pipelines.report import build_report

        compare = self.out / "paper" / "metrics.parquet"
        index = build_report(self.out, self.out / "report", force=self.force,
                             compare=compare if self.conf["run"]["paper_table"] else None,
                             settings=self.conf)
        self.summary["stages"]["report"] = {"index": str(index)}
