"""`ers bench`: the paper's algorithm-evaluation experiments, into one folder of results."""

from __future__ import annotations

import contextlib

import click
from click.core import ParameterSource

from ers_cli.options import (
    common_options,
    console,
    default,
    force_option,
    output_option,
    settings,
)
from pipelines.bench import SUITES, resolve_settings, run_bench
from pipelines.errors import UsageError


@click.command("bench")
@click.argument("which", type=click.Choice([*SUITES, "all"]), default="all")
@output_option(help="Folder for the tables, figures, report.md and index.html.")
@click.option("--repeats", type=click.IntRange(min=1), default=default("bench", "repeats"),
              show_default=True, help="Data draws per distribution; timing runs per cell.")
@click.option("--time-limit", type=click.FloatRange(min=0, min_open=True),
              default=default("bench", "time_limit"), show_default=True,
              help="Per solve, for every method (s); reaching it counts as a timeout.")
@click.option("--sizes", type=str, default=None,
              help="sigma: comma-separated sample sizes N. [default: "
                   + ",".join(str(n) for n in default("bench", "sigma_sizes")) + "]")
@click.option("--draws", type=str, default=None,
              help="sigma: draws per size, one number or one per size. [default: "
                   + ",".join(str(n) for n in default("bench", "sigma_draws")) + "]")
@click.option("--quick", is_flag=True, help="Tiny sizes ([bench.quick]), for smoke tests.")
@force_option
@common_options("bench")
@click.pass_context
def command(ctx, which, output, repeats, time_limit, sizes, draws, quick, force, config_path,
            seed, jobs, quiet, as_json):
    """Reproduce the paper's distribution, sigma, timing and nested-sweep experiments.

    Writes one Parquet table per benchmark, PNG figures, report.md and index.html into the
    output folder; every table records the machine, versions and seed.

    \b
    Example:
      ers bench timing -o bench/ --time-limit 60
      ers bench sigma -o bench/ --sizes 250,1000,4000,16000 --draws 1000,1000,500,250
      ers bench all -o bench/ --quick
    """
    if output == "-":
        raise UsageError("ers bench writes a folder of files; give -o FOLDER, not '-'")
    s = settings(ctx, "bench", repeats=repeats, time_limit=time_limit, seed=seed, jobs=jobs)
    explicit = {name: s[name] for name in ("repeats", "time_limit")
                if ctx.get_parameter_source(name) in (ParameterSource.COMMANDLINE,
                                                      ParameterSource.ENVIRONMENT)}
    explicit.update(sigma_sizes=_ints(sizes, "--sizes"), sigma_draws=_ints(draws, "--draws"))
    bench_settings = resolve_settings(s["_config"]["bench"], quick=quick, **explicit)
    with console(quiet, as_json) as con:
        current: dict = {}

        def progress(name: str, done: int, total: int) -> None:
            if current.get("name") != name:
                if "stack" in current:
                    current["stack"].close()
                stack = contextlib.ExitStack()
                current.update(name=name, stack=stack,
                               update=stack.enter_context(con.progress(f"bench {name}")))
            current["update"](done, total)

        try:
            summary = run_bench(which, output, bench_settings, seed=s["seed"], progress=progress,
                                force=force)
        finally:
            if "stack" in current:
                current["stack"].close()
        ran = ", ".join(f"{n} ({v['seconds']:.1f} s)" for n, v in summary["benchmarks"].items())
        con.result(summary, f"bench {ran}; report in {summary['report']}")


def _ints(text: str | None, name: str) -> list[int] | None:
    if text is None:
        return None
    values = []
    for part in (p.strip() for p in text.split(",")):
        if part and (not part.isdigit() or int(part) < 1):
            raise click.BadParameter(f"{part!r} is not an integer >= 1", param_hint=name)
        values += [int(part)] if part else []
    return values
