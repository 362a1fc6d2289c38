"""`ers report`: HTML + Markdown + PNG/SVG figures for a run directory."""

from __future__ import annotations

from pathlib import Path

import click

from ers_cli.options import (
    accept_mismatch_option,
    common_options,
    console,
    force_option,
    output_option,
    settings,
)


@click.command("report")
@click.argument("run_dir")
@output_option(help="Report folder (its files replaced as one): index.html, report.md, figures/.")
@click.option("--compare", "compare", type=str, default=None, metavar="METRICS_DIR",
              help="A second evaluate output (its folder or metrics.parquet), e.g. of the "
                   "paper's none/pooled sets: its table of each mode is shown beside the run's, "
                   "each labelled by its condition and directions.")
@accept_mismatch_option
@force_option
@common_options("report", json_help="Print the report's files and headline verdicts as JSON.")
@click.pass_context
def command(ctx, run_dir, output, compare, accept_mismatch, force, config_path, seed, jobs,
            quiet, as_json):
    """Write the paper-style report of a run folder (sets and metrics required).

    Sections whose inputs are missing (frames, windows, intent, membership) are skipped with a
    note. The HTML embeds its figures and their JavaScript, so it opens anywhere as one file,
    offline: the trade-off, coverage and tube figures are interactive (an alpha slider over the
    tubes, hover details, an explorer of held-out windows that leave their tube); every figure
    is also written as PNG and SVG for papers.

    \b
    Example:
      ers report out/ -o out/report
      ers report out/ -o out/report --compare paper/metrics
    """
    if output == "-":
        raise click.BadParameter("the report is a folder; give a path", param_hint="-o")
    conf = settings(ctx, "report", seed=seed, jobs=jobs)
    with console(quiet, as_json) as con:
        from pipelines import contracts
        from pipelines.evaluate import beats_baseline
        from pipelines.report import build_report

        index = build_report(run_dir, output, force=force, compare=compare,
                             accept_mismatch=accept_mismatch, settings=conf["_config"])
        figures = sorted(p.name for p in (Path(output) / "figures").glob("*.png"))
        metrics = contracts.read_table(Path(run_dir) / "metrics" / "metrics.parquet",
                                       contracts.METRICS)
        con.result({"index": str(index), "markdown": str(Path(output) / "report.md"),
                    "figures": figures, "beats_baseline": beats_baseline(metrics)},
                   f"wrote {index} ({len(figures)} figures)")
