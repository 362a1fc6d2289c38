"""`ers fit`: the ERS of every mode and alpha of a windows table's training split."""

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
    parse_floats,
    settings,
)
from pipelines import contracts, outputs
from pipelines.conditioning import CONDITION_CHOICES, DIRECTIONS_CHOICES, LEFT, RIGHT
from pipelines.errors import UsageError
from pipelines.fingerprint import sets_metadata

_METHODS = ("exact", "nested", "greedy", "paper-milp", "leave-k-out")


@click.command("fit")
@click.argument("windows")
@output_option(help="Output folder for sets.parquet and membership.parquet "
                    "('-' writes sets.parquet to stdout).")
@click.option("--alpha", "alphas", type=str, default=None,
              help="Comma-separated kept fractions. [default: "
                   + ",".join(f"{a:g}" for a in default("fit", "alphas")) + "]")
@click.option("--method", type=click.Choice(_METHODS), default=default("fit", "method"),
              show_default=True, help="Solver.")
@click.option("--time-limit", type=click.FloatRange(min=0, min_open=True),
              default=default("fit", "time_limit"), show_default=True,
              help="Wall-clock seconds per solve, preparation included (with a work limit: "
                   "its cap, reached only under heavy load); then the best set found, its "
                   "certified gap and status time_limit.")
@click.option("--work-limit", type=click.FloatRange(min=0),
              default=default("fit", "work_limit"), show_default=True,
              help="Work units per solve (each about 1-4 ms of CPU; 0: none): "
                   "the same sets on any machine and load, status work_limit when it stops a "
                   "solve. The time limit stays a cap.")
@click.option("--mip-gap", type=click.FloatRange(min=0),
              default=default("fit", "mip_gap"), show_default=True,
              help="Relative gap at which a solve counts as optimal.")
@click.option("--weights", type=str, default=None,
              help="w_x,w_y of the tube size. [default: "
                   + ",".join(f"{w:g}" for w in default("fit", "weights")) + "]")
@click.option("--mode", type=click.Choice((*contracts.MODES, LEFT, RIGHT)), default=None,
              help="Fit only this mode (per direction with --directions split).")
@click.option("--condition", type=click.Choice(CONDITION_CHOICES),
              default=default("fit", "condition"), show_default=True,
              help="speed: tubes of x - v0 t, the motion beyond the start speed; scene: also "
                   "less what the start scene (acceleration, lead vehicle) predicts; none: "
                   "of x as driven (the paper); auto: scene where the windows carry its "
                   "features and its nominal narrows held-out training drivers' spread by "
                   "at least 5%, else speed.")
@click.option("--directions", type=click.Choice(DIRECTIONS_CHOICES),
              default=default("fit", "directions"), show_default=True,
              help="split: a lane-change tube per direction; mirror: right changes reflected "
                   "onto left ones, one tube; pooled: one tube (the paper); auto: mirror "
                   "where every change has a direction, else pooled.")
@click.option("--calibrate", type=click.Choice((*contracts.CALIBRATIONS, "both")),
              default=default("fit", "calibrate"), show_default=True,
              help="conformal: grow sets to hold new trajectories w.p. alpha; both: plain and "
                   "conformal sets side by side.")
@click.option("--calibration-fraction", type=click.FloatRange(0, 1, min_open=True, max_open=True),
              default=default("fit", "calibration_fraction"), show_default=True,
              help="Share of training drivers that calibrate conformal sets.")
@click.option("--calibration-unit", type=click.Choice(contracts.CALIBRATION_UNITS),
              default=default("fit", "calibration_unit"), show_default=True,
              help="driver: promise alpha for a random window of a new driver, not a new window.")
@click.option("--beta", type=click.FloatRange(0, 1, min_open=True, max_open=True),
              default=default("fit", "beta"), show_default=True,
              help="violation_bound holds with confidence 1 - beta.")
@executor_options
@force_option
@common_options("fit")
@click.pass_context
def command(ctx, windows, output, alphas, method, time_limit, work_limit, mip_gap, weights, mode,
            condition, directions, calibrate, calibration_fraction, calibration_unit, beta, executor, scheduler,
            force, config_path, seed, jobs, quiet, as_json):
    """Fit the smallest tubes holding a fraction alpha of each mode's training windows.

    Every set carries a proven lower bound and its gap; a budget gives the best set
    found, status work_limit or time_limit, never a silent approximation. With the
    defaults a grid of 10 alphas on ~20k windows of a mode takes a few minutes; a long solve
    says its best set and bound every few seconds on stderr (not with -q).

    \b
    Example:
      ers fit out/windows -o out/sets --alpha 1.0,0.9,0.5 --time-limit 30
      ers fit out/windows -o out/calibrated --calibrate conformal
    """
    s = settings(ctx, "fit", alphas=parse_floats(alphas, "--alpha"), method=method,
                 time_limit=time_limit, work_limit=work_limit, mip_gap=mip_gap,
                 weights=parse_floats(weights, "--weights"), calibrate=calibrate,
                 calibration_fraction=calibration_fraction, calibration_unit=calibration_unit,
                 beta=beta, seed=seed, jobs=jobs, condition=condition, directions=directions,
                 executor=executor, scheduler=scheduler)
    if s["alphas"] is None:
        s["alphas"] = s["_config"]["fit"]["alphas"]
    if s["weights"] is None:
        s["weights"] = s["_config"]["fit"]["weights"]
    if len(s["weights"]) != 2:
        raise UsageError(f"--weights takes two numbers w_x,w_y, got {s['weights']}")
    if output != "-" and Path(output).suffix == ".parquet":
        raise UsageError("-o takes a folder (it holds sets.parquet and membership.parquet)")
    with console(quiet, as_json) as con, contextlib.ExitStack() as held:
        target = None if output == "-" else held.enter_context(
            outputs.claim(output, "fit", force=force, inputs={"windows": windows}))
        df = contracts.read_table(windows, contracts.WINDOWS)
        source = "<stdin>" if windows == "-" else str(windows)
        with con.progress("fitting") as progress:
            from pipelines.ers import fit_sets

            sets, membership = fit_sets(
                df, alphas=s["alphas"], method=s["method"], weights=s["weights"],
                time_limit=s["time_limit"], work_limit=s["work_limit"] or None,
                mip_gap=s["mip_gap"], progress_seconds=s["progress_seconds"], mode=mode,
                jobs=s["jobs"],
                executor=s["executor"], scheduler=s["scheduler"], progress=progress,
                seed=s["seed"], source=source, calibrate=s["calibrate"],
                calibration_fraction=s["calibration_fraction"], beta=s["beta"],
                calibration_unit=s["calibration_unit"], condition=s["condition"],
                directions=s["directions"])
        meta = sets_metadata(df, sets)  # which training windows: evaluate checks it
        if output == "-":
            with con.stdout as fh:
                contracts.write_table(sets, fh, contracts.SETS, metadata=meta)
            path = "<stdout>"
        else:
            with target.update() as stage:
                contracts.write_table(membership, stage, contracts.MEMBERSHIP)
                contracts.write_table(sets, stage, contracts.SETS, metadata=meta)
            path = contracts.output_file(output, contracts.SETS)
        worst = float(sets.get_column("gap").max())
        con.result({"sets": sets.height, "modes": sorted(set(sets.get_column("mode"))),
                    "optimal": int((sets.get_column("status") == "optimal").sum()),
                    "max_gap": worst, "output": str(path)},
                   f"wrote {sets.height} sets to {path} (max gap {worst:.2g})")
