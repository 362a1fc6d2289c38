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
import re
import sys
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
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
                             "or another stage's output (those files are kept).")(fn)


def accept_mismatch_option(fn: Callable) -> Callable:
    """`--accept-mismatch`: use inputs that do not come from one chain of stages."""
    return click.option("--accept-mismatch", is_flag=True,
                        help="Use inputs that do not come from one chain of stages (sets fitted "
                             "on other training windows, folders of different runs, an output "
                             "re-made after the one made from it); refused otherwise.")(fn)


def common_options(section: str | None, *, json_help: str = "Print a JSON summary on stdout."):
    """`--config --seed --jobs --quiet --json`, bound to the config `section` of the command."""

    def wrap(fn: Callable) -> Callable:
        fn = click.option("--json", "as_json", is_flag=True, help=json_help)(fn)
        fn = click.option("-q", "--quiet", is_flag=True,
                          help="Only errors on stderr: no progress, log or warnings.")(fn)
        fn = click.option("--jobs", type=click.IntRange(min=1), default=default(None, "jobs"),
                          show_default=True, help=_JOBS_ONE_PROCESS)(fn)
        fn = click.option("--seed", type=int, default=default(None, "seed"), show_default=True,
                          help="Seed for every random choice.")(fn)
        fn = click.option("--config", "config_path", type=click.Path(dir_okay=False),
                          help="TOML config; flags given here override its values.")(fn)
        fn.__ers_section__ = section
        return fn

    return wrap


_JOBS_ONE_PROCESS = ("Accepted so that every command takes it; this one runs in one process.")
_JOBS_SPREAD = "Workers: local processes, or LocalCluster workers with --executor dask."


def executor_options(fn: Callable) -> Callable:
    """`--executor --scheduler` for the stages that spread their work (docs/scaling.md); their
    `--jobs` (from `common_options`, applied before) then says what it spreads over."""
    for param in getattr(fn, "__click_params__", []):
        if param.name == "jobs":
            param.help = _JOBS_SPREAD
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


#: comma-separated flags -> the config key whose range they share
_LIST_FLAGS = {"--alpha": "alphas", "--weights": "weights"}


def parse_floats(text: str | None, name: str) -> list[float] | None:
    """`"1.0,0.9"` -> `[1.0, 0.9]`; a part that is no number in the setting's range is a usage
    error naming the option: `--alpha: 'abc' is not a number in (0, 1]` (1.5 alike)."""
    if text is None:
        return None
    bounds = cfg.range_of(_LIST_FLAGS.get(name, ""))
    values = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            value = float(part)
        except ValueError:
            value = float("nan")
        if not cfg.in_range(value, bounds):
            raise click.BadParameter(f"{part!r} is not {cfg.number_words(False, bounds)}",
                                     param_hint=name)
        values.append(value)
    return values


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


#: Third-party warnings that carry nothing for a user: (message start, category). The groups
#: one repeats our own "one driver in the train split; CV is not grouped".
SILENCED_WARNINGS = [
    ("The groups parameter is ignored by", UserWarning),
]


def _warning_to_log(message, category, filename, lineno, file=None, line=None) -> None:
    """Any other warning becomes one log line of ours (none with --quiet), not two raw ones."""
    parts = Path(filename).parts
    source = parts[parts.index("site-packages") + 1] if "site-packages" in parts else \
        Path(filename).stem
    logging.getLogger("ers").warning("%s (%s from %s)", str(message).strip(), category.__name__,
                                     source)


@contextlib.contextmanager
def console(quiet: bool, as_json: bool) -> Iterator[Console]:
    """Point fd 1 at stderr for the duration; hand the real stdout to `Console.write_stdout`.

    Our log goes to stderr as plain lines: progress at info, problems at warning, and with
    `quiet` only errors. Python warnings raised meanwhile (by us or a dependency) become log
    lines too, or nothing when `SILENCED_WARNINGS` lists them.
    """
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    level = logging.ERROR if quiet else logging.INFO
    log = logging.getLogger("ers")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    log.addHandler(handler)
    log.setLevel(level)
    try:
        with warnings.catch_warnings():
            for start, category in SILENCED_WARNINGS:
                warnings.filterwarnings("ignore", message=re.escape(start), category=category)
            warnings.showwarning = _warning_to_log
            yield Console(quiet, as_json, saved)
    finally:
        log.removeHandler(handler)
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
