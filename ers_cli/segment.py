"""`ers segment`: maneuver windows with modes, environment features and a train/test split."""

from __future__ import annotations

import contextlib
from pathlib import Path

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
from pipelines import contracts, outputs


@click.command("segment")
@click.argument("frames")
@output_option(help="Windows folder (gets windows.parquet), a .parquet file, or '-' for stdout.")
@click.option("--horizon", type=float, default=default("segment", "horizon"), show_default=True,
              help="Window length (s).")
@click.option("--dt", type=float, default=default("segment", "dt"), show_default=True,
              help="Resampling step (s).")
@click.option("--stride", type=float, default=default("segment", "stride"), show_default=True,
              help="Spacing of lane-keeping window starts (s).")
@click.option("--test-fraction", type=float, default=default("segment", "test_fraction"),
              show_default=True, help="Share of drivers (or logs) held out for testing.")
@click.option("--split-by", type=click.Choice(["driver", "log"]),
              default=default("segment", "split_by"), show_default=True,
              help="What the train/test split keeps together.")
@click.option("--max-gap", type=float, default=default("segment", "max_gap"), show_default=True,
              help="A log gap longer than this (s) ends a window; it is never bridged.")
@click.option("--neighbour-radius", type=float, default=default("segment", "neighbour_radius"),
              show_default=True, help="Surrounding vehicles considered for features (m).")
@click.option("--frame", type=click.Choice(["auto", "road", "heading"]),
              default=default("segment", "frame"), show_default=True,
              help="Window frame: +x along the lane (road) or the heading at the start.")
@click.option("--aborted", type=click.Choice(["exclude", "lane_change"]),
              default=default("segment", "aborted"), show_default=True,
              help="Blinker episodes without a crossing: kept out of the sets, or lane_change.")
@click.option("--smooth", type=click.FloatRange(min=0), default=default("segment", "smooth"),
              show_default=True, metavar="SECONDS",
              help="Smooth each window's points over this span (local quadratic; 0: as logged).")
@executor_options
@force_option
@common_options("segment")
@click.pass_context
def command(ctx, frames, output, horizon, dt, stride, test_fraction, split_by, max_gap,
            neighbour_radius, frame, aborted, smooth, executor, scheduler, force, config_path, seed,
            jobs, quiet, as_json):
    """Cut blinker-labelled maneuver windows, in the ego frame, from frames.

    FRAMES is a frames folder, Parquet file, glob, or '-' (Parquet on stdin). The mode rule
    and the features are described in docs/segmentation.md.

    \b
    Example:
      ers segment out/frames -o out/windows
      ers segment out/frames -o - | python -c "import sys, polars as pl; print(pl.read_parquet(sys.stdin.buffer)['mode'].value_counts())"
    """
    s = settings(ctx, "segment", horizon=horizon, dt=dt, stride=stride,
                 test_fraction=test_fraction, split_by=split_by, max_gap=max_gap,
                 neighbour_radius=neighbour_radius, frame=frame, aborted=aborted, smooth=smooth,
                 seed=seed, jobs=jobs, executor=executor, scheduler=scheduler)
    folder = output != "-" and Path(output).suffix != ".parquet"
    args = dict(horizon=s["horizon"], dt=s["dt"], stride=s["stride"],
                test_fraction=s["test_fraction"], split_by=s["split_by"], max_gap=s["max_gap"],
                neighbour_radius=s["neighbour_radius"], seed=s["seed"],
                settle_offset=s["settle_offset"], settle_lateral_speed=s["settle_lateral_speed"],
                blinker_lookback=s["blinker_lookback"], ttc_cap=s["ttc_cap"],
                headway_cap=s["headway_cap"], lane_width=s["lane_width"], frame=s["frame"],
                aborted=s["aborted"], lane_change_tail=s["lane_change_tail"],
                smooth=s["smooth"], jobs=s["jobs"],
                executor=s["executor"], scheduler=s["scheduler"])
    with console(quiet, as_json) as con, contextlib.ExitStack() as held:
        from pipelines.segment import segment, segment_to_file, windows_metadata

        target = held.enter_context(outputs.claim(output, "segment", force=force,
                                                    inputs={"frames": frames})) \
            if folder else None
        # files are read by the tasks themselves, log by log; a pipe only here
        source = contracts.read_table(frames, contracts.FRAMES) if frames == "-" else frames
        if output == "-":  # a pipe: the table in memory, then one write
            windows = segment(source, **args)
            path = contracts.write_table(windows, con.sink(output), contracts.WINDOWS,
                                         metadata=windows_metadata(windows, s))
            n = windows.height
            counts = {f"{m}/{sp}": c for m, sp, c in windows.group_by("mode", "split").len()
                      .sort("mode", "split").iter_rows()}
        else:  # a file: streamed to it log by log (pipelines.segment.segment_to_file)
            with target.update() if folder else contextlib.nullcontext(None) as stage:
                path = contracts.output_file(stage if folder else output, contracts.WINDOWS)
                done = segment_to_file(source, path, settings=s, **args)
            if folder:
                path = contracts.output_file(output, contracts.WINDOWS)
            n, counts = done["windows"], done["counts"]
        summary = {"windows": n, "counts": counts, "frames": _rows(source),
                   "output": str(path) if path else "stdout"}
        con.result(summary, f"wrote {n} windows ({counts}) to "
                            f"{path if path else 'stdout'}")


def _rows(frames) -> int:
    """Frames behind the input, from the Parquet footers when the tasks read the files."""
    if not isinstance(frames, str):
        return frames.height
    import pyarrow.parquet as pq

    return sum(pq.ParquetFile(p).metadata.num_rows
               for p in contracts.resolve_parquet(frames, contracts.FRAMES))
