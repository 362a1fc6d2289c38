"""Options every command spells the same way, settings merging, and the stdout discipline.

Precedence of a setting: a flag given on the command line, else the `--config` file, else
`configs/default.toml`. stdout carries only results (Parquet with `-o -`, JSON with `--json`);
while a command runs, file descriptor 1 points at stderr so that nothing else (HiGHS's banner,
a stray print in a dependency) can corrupt a pipe.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
from collections.abc import Callable, Iterator
from typing import Any

import click
from click.core import ParameterSource

from pipelines import config as cfg

DEFAULTS = cfg.defaults()


def default(section: str | None, key: str) -> Any:
    """The bundled default for `[section] key` (top-level key when section is None)."""
    return DEFAULTS[key] if section is None else DEFAULTS[section][key]


def output_option(required: bool = True, help: str = "Output folder (or '-' for stdout)."):
    return click.option("-o", "--output", required=required, type=str, help=help)


def force_option(fn: Callable) -> Callable:
    """`--force`: write into a folder that holds files ers did not write (they are kept)."""
    return click.option("--force", is_flag=True,
                        help="Write into an output folder that holds files ers did not write "
                             "or another stage's output (those files are kept), and use "
                             "inputs from different runs.")(fn)


def common_options(section: str | None, *, json_help: str = "Print a JSON summary on stdout."):
    """`--config --seed --jobs --quiet --json`, bound to the config `section` of the command."""

    def wrap(fn: Callable) -> Callable:
        fn = click.option("--json", "as_json", is_flag=True, help=json_help)(fn)
        fn = click.option("-q", "--quiet", is_flag=True, help="No progress or log on stderr.")(fn)
        fn = click.option("--jobs", type=click.IntRange(min=1), default=default(None, "jobs"),
                          show_default=True,
                          help="Workers: local processes, or LocalCluster workers with "
                               "--executor dask.")(fn)
        fn = click.option("--seed", type=int, default=default(None, "seed"), show_default=True,
                          help="Seed for every random choice.")(fn)
        fn = click.option("--config", "config_path", type=click.Path(dir_okay=False),
                          help="TOML config; flags given here override its values.")(fn)
        fn.__ers_section__ = section
        return fn

    return wrap


def executor_options(fn: Callable) -> Callable:
    """`--executor --scheduler` for the stages that spread their work (docs/scaling.md)."""
    fn = click.option("--scheduler", default=default(None, "scheduler") or None,
                      metavar="ADDRESS",
                      help="Dask scheduler (tcp://host:8786); without it --executor dask "
                           "starts a LocalCluster of --jobs workers.")(fn)
    return click.option("--executor", type=click.Choice(["local", "dask"]),
                        default=default(None, "executor"), show_default=True,
                        help="Where tasks run: local processes or Dask.")(fn)


def settings(ctx: click.Context, section: str | None, **params: Any) -> dict[str, Any]:
    """Merge defaults, the `--config` file and explicit flags for `section`.

    `params` are the command's parameters as click passed them; a parameter counts as given only
    when it came from the command line (or an environment variable).
    """
    conf = cfg.load_config(ctx.params.get("config_path"))
    merged: dict[str, Any] = dict(conf.get(section, {})) if section else {}
    for key in ("seed", "jobs", "executor", "scheduler"):
        merged[key] = conf[key]
    for name, value in params.items():
        source = ctx.get_parameter_source(name)
        if source in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT) or \
                name not in merged:
            merged[name] = value
    merged["_config"] = conf
    return merged


def parse_floats(text: str | None, name: str) -> list[float] | None:
    """`"1.0,0.9"` -> `[1.0, 0.9]`, with a usage error naming the option on bad input."""
    if text is None:
        return None
    try:
        return [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated numbers, got {text!r}",
                                 param_hint=name) from None


# ---------------------------------------------------------------------------------------------
# stdout discipline and reporting


class Console:
    """What a running command may say: logs/progress on stderr, results on the real stdout."""

    def __init__(self, quiet: bool, as_json: bool, real_stdout: int):
        self.quiet = quiet
        self.as_json = as_json
        self._stdout_fd = real_stdout

    @property
    def interactive(self) -> bool:
        return not self.quiet and sys.stderr.isatty()

    def info(self, message: str) -> None:
        if not self.quiet:
            click.echo(message, err=True)

    @property
    def stdout(self):
        """The real stdout as a binary stream (fd 1 itself points at stderr meanwhile)."""
        return os.fdopen(os.dup(self._stdout_fd), "wb")

    def sink(self, output: str):
        """`output` itself, or the real stdout stream when it is `-`."""
        return self.stdout if output == "-" else output

    def write_stdout(self, data: bytes) -> None:
        sys.stdout.flush()
        view = memoryview(data)
        while view:
            n = os.write(self._stdout_fd, view)
            view = view[n:]

    def result(self, summary: dict[str, Any], text: str | None = None) -> None:
        """End of a command: JSON on stdout with `--json`, else a short line on stderr."""
        if self.as_json:
            self.write_stdout((json.dumps(summary, indent=2, default=_jsonable) + "\n").encode())
        elif text:
            self.info(text)

    @contextlib.contextmanager
    def progress(self, label: str) -> Iterator[Callable[[int, int], None]]:
        """A `progress(done, total)` callback for the library: a bar on a terminal, else silent."""
        if not self.interactive:
            yield lambda done, total: None
            return
        state: dict[str, Any] = {}

        def update(done: int, total: int) -> None:
            bar = state.get("bar")
            if bar is None:
                bar = state["bar"] = click.progressbar(length=total, label=label, file=sys.stderr)
                bar.__enter__()
                state["done"] = 0
            bar.update(done - state["done"])
            state["done"] = done

        try:
            yield update
        finally:
            if "bar" in state:
                state["bar"].__exit__(None, None, None)


def _jsonable(value: Any) -> Any:
    if hasattr(value, "item"):
        return value.item()
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


@contextlib.contextmanager
def console(quiet: bool, as_json: bool) -> Iterator[Console]:
    """Point fd 1 at stderr for the duration; hand the real stdout to `Console.write_stdout`."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    level = logging.WARNING if quiet else logging.INFO
    log = logging.getLogger("ers")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    log.addHandler(handler)
    log.setLevel(level)
    try:
        yield Console(quiet, as_json, saved)
    finally:
        log.removeHandler(handler)
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
