"""`ers run`: the whole pipeline from one TOML config."""

from __future__ import annotations

import click

from ers_cli.options import (
    common_options,
    console,
    default,
    executor_options,
    force_option,
    settings,
)
from pipelines import config as cfg
from pipelines.run import run_pipeline


@click.command("run")
@click.argument("config_file", required=False, type=click.Path(dir_okay=False))
@click.option("-o", "--output", default=default("run", "output"), show_default=True,
              help="Run folder (one subfolder per stage).")
@click.option("-i", "--input", "inputs", multiple=True,
              help="Logs to ingest instead of the config's [run] inputs (repeatable).")
@click.option("--fresh", is_flag=True,
              help="Redo every stage (by default a stage whose folder is whole and whose "
                   "inputs and settings are unchanged is kept).")
@executor_options
@force_option
@common_options("run")
@click.pass_context
def command(ctx, config_file, output, inputs, fresh, executor, scheduler, force, config_path, seed, jobs,
            quiet, as_json):
    """Run ingest -> segment -> train -> fit -> evaluate -> report from one config.

    With no CONFIG_FILE, runs the bundled demo (configs/sample.toml: the defaults of
    configs/default.toml with a few overrides) on sample_data/ into ./ers-out/. A config may
    also be given as --config; flags override its values.

    A rerun into the same folder resumes: each stage whose folder is whole and was made from
    the same inputs with the same settings is kept (verified against its manifest); the others
    are redone. An interrupted run is marked incomplete in the run folder's manifest.

    \b
    Example:
      ers run                       # bundled sample -> ers-out/report/index.html
      ers run fleet.toml --executor dask --scheduler tcp://head:8786
    """
    if config_file and config_path:
        raise click.UsageError("give the config either as an argument or with --config")
    ctx.params["config_path"] = config_file or config_path or str(cfg.SAMPLE_CONFIG)
    s = settings(ctx, "run", output=output, seed=seed, jobs=jobs, executor=executor,
                 scheduler=scheduler)
    conf = s["_config"]
    for key in ("seed", "jobs", "executor", "scheduler"):
        conf[key] = s[key]
    with console(quiet, as_json) as con:
        summary = run_pipeline(conf, s["output"], inputs=list(inputs) or None, force=force,
                               fresh=fresh)
        con.result(summary, f"report: {summary['report']}")
