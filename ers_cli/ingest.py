"""`ers ingest`: CSV and MCAP driving logs into frames Parquet files (one per log)."""

from __future__ import annotations

import click

from ers_cli.options import (
    common_options,
    console,
    default,
    executor_options,
    force_option,
    output_option,
    settings,
)


@click.command("ingest")
@click.argument("inputs", nargs=-1, required=True)
@output_option(help="Frames folder; one <log_id>.parquet per log.")
@click.option("--mapping", default=default("ingest", "mapping"), show_default=True,
              help="Preset name (configs/sources/*.toml) or a mapping TOML file; auto picks "
                   "the preset that fits each file's CSV header or MCAP topics.")
@click.option("--format", "format", type=click.Choice(["auto", "csv", "mcap"]),
              default=default("ingest", "format"), show_default=True,
              help="Input format; auto = by file suffix (or magic bytes for stdin).")
@click.option("--on-error", "on_error", type=click.Choice(["fail", "skip"]),
              default=default("ingest", "on_error"), show_default=True,
              help="fail: a bad log stops the run and nothing is written; skip: write the "
                   "others and list the bad ones.")
@click.option("--prefer", type=click.Choice(["csv", "mcap"]),
              default=default("ingest", "prefer"), show_default=True,
              help="A log found as both CSV and MCAP under one input folder is read from this "
                   "copy only.")
@click.option("--accept-motion", "accept_motion", is_flag=True, default=False,
              help="Keep a mapped heading or speed that disagrees with the motion of the "
                   "positions (default: an error naming the mapping keys to check).")
@click.option("--max-decompressed-mb", "max_decompressed_mb", type=click.FloatRange(min=0,
              min_open=True), default=default("ingest", "max_decompressed_mb"),
              show_default=True, help="Refuse a compressed input (.csv.gz) that inflates "
                                      "beyond this many MB.")
@executor_options
@force_option
@common_options("ingest")
@click.pass_context
def command(ctx, inputs, output, mapping, format, on_error, prefer, accept_motion,
            max_decompressed_mb, executor, scheduler, force, config_path, seed, jobs, quiet,
            as_json):
    """Read driving logs (files, folders, globs or - for stdin) into frames Parquet.

    \b
    Example:
      ers ingest logs/ -o out/frames
      ers ingest 'us101/*.csv' --mapping ngsim -o out/frames --jobs 2 --json
      ers ingest fleet/ -o out/frames --executor dask --scheduler tcp://head:8786
    """
    s = settings(ctx, "ingest", mapping=mapping, format=format, on_error=on_error, prefer=prefer,
                 seed=seed, jobs=jobs, executor=executor, scheduler=scheduler,
                 accept_motion=accept_motion, max_decompressed_mb=max_decompressed_mb)
    from pipelines.ingest import ingest

    with console(quiet, as_json) as con, con.progress("ingest") as progress:
        summary = ingest(list(inputs), output, mapping=s["mapping"], fmt=s["format"],
                         on_error=s["on_error"], jobs=s["jobs"], executor=s["executor"],
                         scheduler=s["scheduler"], progress=progress,
                         backwards_tolerance=s["backwards_tolerance"], prefer=s["prefer"],
                         force=force,
                         **{k: s[k] for k in ("stream_mb", "chunk_mb", "chunk_rows",
                                              "bucket_rows", "hold_mb", "accept_motion",
                                              "max_decompressed_mb")})
        skipped = f", skipped {len(summary['skipped'])}" if summary["skipped"] else ""
        con.result(summary, f"wrote {summary['written']} log(s), {summary['rows']} rows to "
                            f"{summary['output']}{skipped}")
