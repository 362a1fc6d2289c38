"""`ers evaluate`: accuracy, precision and cumulative error of the sets on held-out windows."""

from __future__ import annotations

import contextlib
from pathlib import Path

import click

from ers_cli.options import (
    accept_mismatch_option,
    common_options,
    console,
    default,
    executor_options,
    force_option,
    output_option,
    settings,
)
from pipelines import contracts, outputs


@click.command("evaluate")
@click.argument("windows")
@click.option("--sets", "sets_path", required=True, help="Sets folder (or sets.parquet) of `ers fit`.")
@click.option("--model", "model_dir", default=None,
              help="Intent model folder of `ers train`; adds the `predicted` (and, with mode "
                   "sets, `predicted_set`) rows.")
@output_option(help="Metrics folder: metrics.parquet + windows.parquet ('-': metrics on stdout).")
@click.option("--split", type=click.Choice(contracts.SPLITS), default=default("evaluate", "split"),
              show_default=True, help="Windows to score.")
@click.option("--lateral-acceleration", type=click.FloatRange(min=0),
              default=default("evaluate", "lateral_acceleration"), show_default=True,
              help="Bound (m/s^2) of the constant-speed reachable tube R(v0) behind precision.")
@click.option("--baseline-draws", type=click.IntRange(min=0),
              default=default("evaluate", "baseline_draws"), show_default=True,
              help="Seeded random subsets per mode for the uniform baseline (0 = none).")
@click.option("--tolerance", type=click.FloatRange(min=0), default=default("evaluate", "tolerance"),
              show_default=True, help="Distance (m) outside a box that still counts as inside.")
@click.option("--baseline-windows", type=click.IntRange(min=0),
              default=default("evaluate", "baseline_windows"), show_default=True,
              help="At most this many test windows per mode (seeded sample) enter the baseline; "
                   "0 = all.")
@accept_mismatch_option
@executor_options
@force_option
@common_options("evaluate", json_help="Print the headline numbers as JSON on stdout.")
@click.pass_context
def command(ctx, windows, sets_path, model_dir, output, split, lateral_acceleration,
            baseline_draws, tolerance, baseline_windows, accept_mismatch, executor, scheduler,
            force, config_path, seed, jobs, quiet, as_json):
    """Score each mode's sets on held-out windows against the uniform baseline.

    Rows per mode, alpha and mode source: `oracle` uses the labelled mode's set, `predicted`
    (with --model) the set of the mode the intent classifier predicts at the window start,
    `predicted_set` the hull of the sets of every mode in its conformal mode set.

    \b
    Example:
      ers evaluate out/windows --sets out/sets --model out/intent -o out/metrics
    """
    s = settings(ctx, "evaluate", split=split, lateral_acceleration=lateral_acceleration,
                 baseline_draws=baseline_draws, tolerance=tolerance,
                 baseline_windows=baseline_windows, seed=seed, jobs=jobs, executor=executor,
                 scheduler=scheduler)
    with console(quiet, as_json) as con, contextlib.ExitStack() as held:
        from pipelines.evaluate import evaluate, write_evaluation

        from pipelines.fingerprint import check_fitted_on

        target = None if output == "-" else held.enter_context(
            outputs.claim(output, "evaluate", force=force, accept_mismatch=accept_mismatch,
                          inputs={"windows": windows, "sets": sets_path, "intent": model_dir}))
        win = contracts.read_table(windows, contracts.WINDOWS)
        sets, sets_meta = contracts.read_table_and_metadata(sets_path, contracts.SETS)
        sets_source = str(contracts.resolve_parquet(sets_path, contracts.SETS)[0]) \
            if sets_path != "-" else "<stdin>"
        check_fitted_on(win, sets_meta, windows_source=windows, sets_source=sets_source,
                        accept=accept_mismatch)
        model = None
        if model_dir is not None:
            from pipelines.intent import load_model

            model = load_model(model_dir)
        metrics, window_metrics, summary = evaluate(
            win, sets, model=model, split=s["split"],
            lateral_acceleration=s["lateral_acceleration"], baseline_draws=s["baseline_draws"],
            seed=s["seed"], tolerance=s["tolerance"],
            baseline_windows=s["baseline_windows"], windows_source=windows,
            sets_source=sets_source, jobs=s["jobs"], executor=s["executor"],
            scheduler=s["scheduler"])
        if output == "-":
            contracts.write_table(metrics, con.stdout, contracts.METRICS)
            where = "stdout"
        else:
            write_evaluation(target, metrics, window_metrics, summary)
            where = str(Path(output) / "metrics.parquet")
        summary.pop("baseline_curve", None)  # in baseline.parquet; not a headline number
        summary["output"] = where
        con.result(summary, f"scored {sum(summary['n_test'].values())} {s['split']} windows "
                            f"over {metrics.height} (mode, alpha, source) rows; wrote {where}")
