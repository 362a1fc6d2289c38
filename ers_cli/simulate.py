"""`ers simulate`: write realistic driving logs and their ground truth: the paper's ego
scenario (CSV and/or MCAP) or full traffic (every vehicle a driver; sim-csv, NGSIM, highD)."""

from __future__ import annotations

import click
from click.core import ParameterSource

from ers_cli.options import common_options, console, default, output_option, settings


@click.command("simulate")
@output_option(help="Output folder for the logs and manifest.json.")
@click.option("--scenario", type=click.Choice(["ego", "traffic"]),
              default=default("simulate", "scenario"), show_default=True,
              help="ego: subjects in the paper's lane-change scenarios; traffic: a highway on "
                   "which every vehicle is logged with its own driver id.")
@click.option("--subjects", type=click.IntRange(min=1), default=default("simulate", "subjects"),
              show_default=True, help="ego: drivers, each with their own habits.")
@click.option("--lane-changes", type=click.IntRange(min=1),
              default=default("simulate", "lane_changes"), show_default=True,
              help="ego: completed ego lane changes to simulate over all logs.")
@click.option("--sessions", type=click.IntRange(min=1), default=default("simulate", "sessions"),
              show_default=True, help="ego: session logs per subject.")
@click.option("--logs", "traffic_logs", type=click.IntRange(min=1),
              default=default("simulate", "traffic_logs"),
              show_default=True, help="traffic: logs to simulate.")
@click.option("--duration", "traffic_duration_s", type=click.FloatRange(min=10.0, max=3600.0),
              default=default("simulate", "traffic_duration_s"), show_default=True,
              help="traffic: seconds per log.")
@click.option("--vehicles", "traffic_vehicles", type=click.IntRange(min=1),
              default=default("simulate", "traffic_vehicles"), show_default=True,
              help="traffic: vehicles seen per log (approximately; sets the inflow).")
@click.option("--lanes", "traffic_lanes", type=click.IntRange(min=2, max=3),
              default=default("simulate", "traffic_lanes"), show_default=True,
              help="traffic: lanes of the one-way road.")
@click.option("--road-length", "traffic_length_m", type=click.FloatRange(min=200.0, max=20000.0),
              default=default("simulate", "traffic_length_m"), show_default=True,
              help="traffic: length of the road section (m).")
@click.option("--formats", default=None,
              help="ego: subset of csv,mcap (default csv,mcap); traffic: subset of "
                   "sim-csv,ngsim,highd (default all three).")
@click.option("--interleave", is_flag=True, default=default("simulate", "interleave"),
              help="ego: alternate logs between the formats, each written once into the folder.")
@click.option("--rate-hz", type=click.FloatRange(min=1.0, max=100.0),
              default=default("simulate", "rate_hz"), show_default=True, help="Logging rate.")
@common_options("simulate")
@click.pass_context
def command(ctx, output, scenario, subjects, lane_changes, sessions, traffic_logs,
            traffic_duration_s, traffic_vehicles, traffic_lanes, traffic_length_m, formats,
            interleave, rate_hz, config_path, seed, jobs, quiet, as_json):
    """Simulate driving logs with their ground truth (same seed, same bytes).

    ego (default): subjects driving the paper's two-lane lane-change scenarios, IDM
    car-following and MOBIL lane changes with per-driver habits, blinkers 1-2 s before the
    lane line is crossed, aborted changes, distracted drifts and sensor noise; one log per
    session and manifest.json.

    traffic: a straight 2-3 lane highway on which every vehicle (cars and trucks) is logged
    with its own driver id, blinker leads of 0.5-15 s, blocked drivers who signal and give up,
    forgotten blinkers, heading noise; written in the simulator's CSV layout and in the NGSIM
    and highD layouts, with truth/*.parquet (lane changes, aborted blinker episodes, vehicles).

    \b
    Example:
      ers simulate -o logs/ --subjects 10 --lane-changes 1000
      ers simulate -o sample/ --subjects 6 --lane-changes 250 --interleave --json
      ers simulate -o traffic/ --scenario traffic --logs 2 --duration 240
    """
    s = settings(ctx, "simulate", scenario=scenario, subjects=subjects,
                 lane_changes=lane_changes, sessions=sessions, traffic_logs=traffic_logs,
                 traffic_duration_s=traffic_duration_s, traffic_vehicles=traffic_vehicles,
                 traffic_lanes=traffic_lanes, traffic_length_m=traffic_length_m,
                 interleave=interleave, rate_hz=rate_hz,
                 seed=seed, jobs=jobs)
    given = ctx.get_parameter_source("formats") in (ParameterSource.COMMANDLINE,
                                                   ParameterSource.ENVIRONMENT)
    traffic = s["scenario"] == "traffic"
    fmts = formats if given else s.get("traffic_formats" if traffic else "formats")
    if isinstance(fmts, str):
        fmts = [f.strip() for f in fmts.split(",") if f.strip()]
    if traffic:
        from pipelines.simulate.traffic_logs import simulate_traffic_logs

        with console(quiet, as_json) as con, con.progress("simulating traffic logs") as progress:
            summary = simulate_traffic_logs(
                output, logs=s["traffic_logs"], duration_s=s["traffic_duration_s"],
                vehicles=s["traffic_vehicles"], lanes=s["traffic_lanes"],
                length_m=s["traffic_length_m"], formats=tuple(fmts), rate_hz=s["rate_hz"],
                seed=s["seed"], progress=progress)
            con.result(summary, f"wrote {summary['logs']} traffic logs ({summary['vehicles']} "
                                f"vehicles, {summary['lane_changes']} lane changes, "
                                f"{summary['aborted']} aborted blinker episodes) to {output}")
        return
    from pipelines.simulate import simulate

    with console(quiet, as_json) as con, con.progress("simulating sessions") as progress:
        summary = simulate(output, subjects=s["subjects"], lane_changes=s["lane_changes"],
                           formats=tuple(fmts), rate_hz=s["rate_hz"], seed=s["seed"],
                           sessions=s["sessions"], interleave=s["interleave"],
                           progress=progress)
        con.result(summary, f"wrote {summary['logs']} logs ({summary['lane_changes']} lane "
                            f"changes, {summary['aborted']} aborted, {summary['scenarios']} "
                            f"scenarios) to {output}")
