"""`ers predict`: the sets of the mode the classifier gives, for every agent and step of a log."""

from __future__ import annotations

import json
import re
from pathlib import Path

import click

from ers_cli.options import common_options, console, default, force_option, parse_floats, settings
from pipelines import contracts, outputs
from pipelines.errors import UsageError


@click.command("predict")
@click.argument("frames")
@click.option("--sets", "sets_path", required=True, help="Sets folder (or sets.parquet) of `ers fit`.")
@click.option("--model", "model_dir", required=True, help="Intent model folder of `ers train`.")
@click.option("-o", "--output", required=True,
              help="Predictions folder: one <log_id>.parquet per log (+ check.parquet with "
                   "--check), or a .mcap file for the scene alone.")
@click.option("--windows", "windows_path", default=None,
              help="The windows the sets were fitted on: their segment settings and frame are "
                   "used, and the sets must have been fitted on their training windows.")
@click.option("--alpha", "alphas", default=None, help="Comma-separated alphas (default: every "
              "alpha of the sets).")
@click.option("--agents", default=default("predict", "agents"), show_default=True,
              help="all, ego, or comma-separated agent ids.")
@click.option("--stride", type=float, default=default("predict", "stride"), show_default=True,
              help="Predict at lattice steps that are multiples of this (s).")
@click.option("--calibration", type=click.Choice(["none", "conformal"]),
              default=default("predict", "calibration"), show_default=True,
              help="Which sets of `ers fit --calibrate both`.")
@click.option("--check", is_flag=True,
              help="Also say whether each vehicle stayed inside each predicted set, where the "
                   "log holds the future (check.parquet: per mode and alpha).")
@click.option("--mcap", "mcap_path", default=None,
              help="Also write the poses and predicted sets as Foxglove SceneUpdate messages.")
@click.option("--accept-mismatch", is_flag=True,
              help="Predict with sets fitted on other training windows than --windows.")
@force_option
@common_options("predict", json_help="Print a JSON summary on stdout.")
@click.pass_context
def command(ctx, frames, sets_path, model_dir, output, windows_path, alphas, agents, stride,
            calibration, check, mcap_path, accept_mismatch, force, config_path, seed, jobs,
            quiet, as_json):
    """Predict the reachable set of every agent at every lattice step, in world coordinates.

    The intent classifier gives each agent's mode from that moment's environment (the same
    features `ers segment` computes); that mode's tube at each alpha is placed from the
    agent's pose, as oriented boxes per future step (docs/predict.md).

    \b
    Example:
      ers predict out/frames --sets out/sets --model out/intent -o out/predictions --check
    """
    s = settings(ctx, "predict", agents=agents, stride=stride, calibration=calibration)
    wanted = parse_floats(alphas, "--alpha")
    scene_only = output.endswith(".mcap")
    if scene_only and mcap_path:
        raise UsageError("give either -o FILE.mcap or --mcap FILE, not both")
    if output == "-":
        raise UsageError("predictions are a folder of files (one per log); give -o a folder")
    if mcap_path and Path(output).absolute() in Path(mcap_path).absolute().parents:
        raise UsageError(f"--mcap {mcap_path}: write it beside the predictions folder, not "
                         f"inside it (the folder holds only what `ers predict` lists)")
    with console(quiet, as_json) as con:
        from pipelines.predict import Predictor, check_table, predict_frames
        from pipelines.predict.stream import ahead

        seg = dict(s["_config"].get("segment", {}))
        predictor = Predictor.load(sets_path, model_dir, windows=windows_path, alphas=wanted,
                                   calibration=s["calibration"], settings=seg,
                                   accept_mismatch=accept_mismatch)
        chunks = ahead(predict_frames(frames, predictor, agents=s["agents"],
                                      stride=s["stride"], check=check))
        meta = {"ers.predict": json.dumps(predictor.describe(), sort_keys=True)}
        mcap = output if scene_only else mcap_path
        if scene_only:
            summaries, counts, updates = _scene_only(chunks, mcap, predictor.dt)
            where = output
        else:
            with outputs.claim(output, "predict", force=force) as target, \
                    target.update() as stage:
                summaries, counts, updates = _write(chunks, stage, meta, mcap, predictor.dt)
                if check:
                    contracts.write_table(check_table(summaries), stage / "check.parquet",
                                          contracts.PREDICTION_CHECKS)
            where = output
        summary = {"output": where, "logs": len(counts), "rows": sum(counts.values()),
                   "agent_steps": sum(c for c in _steps(summaries, predictor)),
                   "alphas": predictor.alphas.tolist(), "frame": predictor.frame}
        if mcap:
            summary.update(mcap=mcap, scene_updates=updates)
        text = f"predicted {summary['rows']} boxes over {len(counts)} log(s); wrote {where}"
        if check:
            table = check_table(summaries)
            summary["check"] = table.to_dicts()
            text += "; " + ", ".join(
                f"{r['mode']} alpha {r['alpha']:g}: "
                + ("n/a" if r["accuracy"] is None else f"{r['accuracy']:.3f}")
                for r in table.iter_rows(named=True))
        con.result(summary, text)


def _steps(summaries, predictor) -> list[int]:
    return [s.height // max(len(predictor.alphas), 1) for s in summaries]


def file_name(log_id: str) -> str:
    """A log's predictions file: its id with anything but letters, digits, `.-_` as `_`."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", log_id).lstrip(".") + ".parquet"


def _write(chunks, stage: Path, meta: dict, mcap: str | None, dt: float):
    """One Parquet file per log from the chunk stream; optionally the scene beside it."""
    from pipelines.predict.foxglove import write_mcap

    summaries, counts, scenes = [], {}, []
    log_tables: list = []

    def parts(first):
        chunk = first
        while True:
            summaries.append(chunk.summary)
            if mcap:
                log_tables.append(chunk.table)
            yield chunk.table
            if chunk.last:
                if mcap:
                    import polars as pl

                    scenes.append((chunk.log_id, chunk.poses, pl.concat(log_tables)))
                    log_tables.clear()
                return
            chunk = next(chunks)

    for first in chunks:
        name = file_name(first.log_id)
        if name in counts:
            raise UsageError(f"two logs map to the predictions file {name}")
        counts[name] = contracts.write_parts_atomic(parts(first), stage / name,
                                                    contracts.PREDICTIONS, meta)
    updates = write_mcap(mcap, scenes, dt) if mcap else 0
    return summaries, counts, updates


def _scene_only(chunks, mcap: str, dt: float):
    import polars as pl

    from pipelines.predict.foxglove import write_mcap

    summaries, counts, scenes, tables = [], {}, [], []
    for chunk in chunks:
        summaries.append(chunk.summary)
        tables.append(chunk.table)
        if chunk.last:
            log_table = pl.concat(tables)
            counts[chunk.log_id] = log_table.height
            scenes.append((chunk.log_id, chunk.poses, log_table))
            tables = []
    return summaries, counts, write_mcap(mcap, scenes, dt)
