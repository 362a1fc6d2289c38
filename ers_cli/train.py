"""`ers train`: the intent classifier theta(e, E), with its held-out metrics."""

from __future__ import annotations

import json
from pathlib import Path

import click

from ers_cli.options import (
    accept_mismatch_option,
    common_options,
    console,
    default,
    force_option,
    output_option,
    settings,
)
from pipelines import contracts, outputs
from pipelines.errors import UsageError


@click.command("train")
@click.argument("windows")
@output_option(help="Model folder: model.json + *.skops, metrics.parquet, metrics.json.")
@click.option("--frames", "frames_path", default=None,
              help="Frames of `ers ingest`; adds the lead time and false alarms per step.")
@click.option("--classifier", type=click.Choice(["svm", "logreg", "gbm", "auto"]),
              default=default("train", "classifier"), show_default=True,
              help="Model family; auto picks the best by grouped CV.")
@click.option("--cv-folds", type=click.IntRange(min=2), default=default("train", "cv_folds"),
              show_default=True, help="Grouped CV folds on the train split.")
@click.option("--per-driver", is_flag=True,
              help="Also fit one model per train driver (pooled model as fallback).")
@accept_mismatch_option
@force_option
@common_options("train")
@click.pass_context
def command(ctx, windows, output, frames_path, classifier, cv_folds, per_driver,
            accept_mismatch, force, config_path, seed, jobs, quiet, as_json):
    """Train the mode classifier on the train split and score it on the test split.

    The metrics (accuracy, balanced accuracy, F1, ROC AUC, confusion matrix and, with
    --frames, the detection lead time and false alarms per minute) are defined in
    docs/intent.md.

    \b
    Example:
      ers train out/windows -o out/intent --frames out/frames
    """
    s = settings(ctx, "train", classifier=classifier, cv_folds=cv_folds, seed=seed, jobs=jobs)
    if output == "-":
        raise UsageError("a model is a folder of files; give -o a folder, not '-'")
    with console(quiet, as_json) as con, outputs.claim(
            output, "train", force=force, accept_mismatch=accept_mismatch,
            inputs={"windows": windows, "frames": frames_path}) as target:
        from pipelines.intent import read_windows, train_intent
        from pipelines.segment import segment_options

        # read by train_intent (`read_windows`: without the positions, their fingerprint read
        # from the files), which then holds the only reference and frees the table as it
        # splits it; the frames are read one log at a time where the timeline is built
        win, fitted_on = read_windows(windows) if windows == "-" else (windows, None)
        seg = _segment_settings(windows, s["_config"])
        frames = None if frames_path is None else (
            contracts.read_table(frames_path, contracts.FRAMES) if frames_path == "-"
            else frames_path)
        model, metrics, summary = train_intent(
            win, frames=frames, fitted_on=fitted_on, classifier=s["classifier"],
            cv_folds=s["cv_folds"],
            seed=s["seed"], per_driver=per_driver, max_train_samples=s["max_train_samples"],
            early_tolerance=s["early_tolerance"], detector_min_lead=s["detector_min_lead"],
            max_tuning_steps=s["max_tuning_steps"],
            segment_settings=segment_options(**seg),
            **{k: s[k] for k in ("boundary", "detector", "detector_classifier",
                                 "detector_motion_lead", "detector_false_alarm_budget",
                                 "detector_max_samples", "detector_refractory",
                                 "mode_set_miss") if k in s})
        model.save(target, metrics=metrics, summary=summary)
        path = Path(output) / "model.json"
        row = metrics.row(0, named=True)
        text = (f"{summary['classifier']}: test accuracy {_fmt(row['accuracy'])}, balanced "
                f"{_fmt(row['balanced_accuracy'])}")
        if row["lead_time_median"] is not None or row["false_alarms_per_minute"] is not None:
            text += (f", median lead {_fmt(row['lead_time_median'])} s, "
                     f"{_fmt(row['false_alarms_per_minute'])} false alarms/min")
        summary["output"] = str(Path(path).parent)
        con.result(summary, f"{text}; wrote {Path(path).parent}")


def _segment_settings(windows: str, conf: dict) -> dict:
    """The segment settings the windows were cut with (their Parquet metadata), else config."""
    seg = dict(conf.get("segment", {}))
    try:
        files = contracts.resolve_parquet(windows, contracts.WINDOWS) if windows != "-" else []
        meta = contracts.read_parquet_metadata(files[0]) if files else {}
        seg.update(json.loads(meta.get("ers.segment", "{}")))
    except (OSError, ValueError):
        pass
    return seg


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.3f}"
