"""`ers simulate`: write realistic lane-change logs (CSV and/or MCAP) and their ground truth."""

from __future__ import annotations

import click

from ers_cli.options import common_options, console, default, output_option, settings


@click.command("simulate")
@output_option(help="Output folder for the logs and manifest.json.")
@click.option("--subjects", type=click.IntRange(min=1), default=default("simulate", "subjects"),
              show_default=True, help="Drivers, each with their own habits.")
@click.option("--lane-changes", type=click.IntRange(min=1),
              default=default("simulate", "lane_changes"), show_default=True,
              help="Completed ego lane changes to simulate over all logs.")
@click.option("--sessions", type=click.IntRange(min=1), default=default("simulate", "sessions"),
              show_default=True, help="Session logs per subject.")
@click.option("--formats", default=",".join(default("simulate", "formats")), show_default=True,
              help="Comma-separated subset of csv,mcap.")
@click.option("--interleave", is_flag=True, default=default("simulate", "interleave"),
              help="Alternate logs between the formats, each written once into the folder.")
@click.option("--rate-hz", type=click.FloatRange(min=1.0, max=100.0),
              default=default("simulate", "rate_hz"), show_default=True, help="Logging rate.")
@common_options("simulate")
@click.pass_context
def command(ctx, output, subjects, lane_changes, sessions, formats, interleave, rate_hz,
            config_path, seed, jobs, quiet, as_json):
    """Simulate subjects driving the paper's two-lane lane-change scenarios.

    IDM car-following and MOBIL lane changes with per-driver habits, blinkers 1-2 s before the
    lane line is crossed, aborted changes, distracted drifts and sensor noise. Writes one log
    per session and manifest.json (ground truth: scenarios, lane changes, driver parameters).
    Same seed, same bytes.

    \b
    Example:
      ers simulate -o logs/ --subjects 10 --lane-changes 1000
      ers simulate -o sample/ --subjects 6 --lane-changes 250 --interleave --json
    """
    from pipelines.simulate import simulate

    s = settings(ctx, "simulate", subjects=subjects, lane_changes=lane_changes,
                 sessions=sessions, formats=formats, interleave=interleave, rate_hz=rate_hz,
                 seed=seed, jobs=jobs)
    fmts = s["formats"]
    if isinstance(fmts, str):
        fmts = [f.strip() for f in fmts.split(",") if f.strip()]
    with console(quiet, as_json) as con, con.progress("simulating sessions") as progress:
        summary = simulate(output, subjects=s["subjects"], lane_changes=s["lane_changes"],
                           formats=tuple(fmts), rate_hz=s["rate_hz"], seed=s["seed"],
                           sessions=s["sessions"], interleave=s["interleave"],
                           progress=progress)
        con.result(summary, f"wrote {summary['logs']} logs ({summary['lane_changes']} lane "
                            f"changes, {summary['aborted']} aborted, {summary['scenarios']} "
                            f"scenarios) to {output}")
