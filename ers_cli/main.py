"""The `ers` command group: lazy command loading and the mapping of errors to exit codes.

Exit codes: 0 success, 2 bad input or usage (one line on stderr), 1 internal failure.
"""

from __future__ import annotations

import importlib
import os
import re
import signal
import sys

import click

from pipelines import __version__
from pipelines.config import number_words
from pipelines.errors import ErsError, InputError, UsageError

#: command name -> module in ers_cli; each module defines a click command named `command`.
COMMANDS = {
    "simulate": "simulate",
    "ingest": "ingest",
    "segment": "segment",
    "train": "train",
    "fit": "fit",
    "evaluate": "evaluate",
    "predict": "predict",
    "report": "report",
    "run": "run",
    "bench": "bench",
}


class ErsGroup(click.Group):
    """Loads each command on first use and turns library errors into one line and an exit code."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        """click's own usage errors (a bad flag value, a missing option, an unknown command) in
        the format of ours: `ers: error: --alpha: 'abc' is not a number in (0, 1]`, exit 2."""
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except _NO_ARGS as exc:  # plain `ers`: the help, as click shows it
            exc.show()
            sys.exit(exc.exit_code)
        except click.exceptions.UsageError as exc:
            _fail(usage_line(exc), 2)
        except click.exceptions.ClickException as exc:
            _fail(exc.format_message(), exc.exit_code)
        except click.exceptions.Abort:
            click.echo("ers: interrupted", err=True)
            sys.exit(130)
        if not standalone_mode:
            return rv
        sys.exit(rv if isinstance(rv, int) else 0)

    def list_commands(self, ctx):
        return list(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        return importlib.import_module(f"ers_cli.{COMMANDS[name]}").command

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except (InputError, UsageError) as exc:
            _fail(str(exc), 2)
        except ErsError as exc:
            _fail(str(exc), 1)
        except click.exceptions.ClickException:
            raise
        except KeyboardInterrupt:
            # 128 + SIGINT, as shells report Ctrl-C; click would say "Aborted!" and exit 1
            click.echo("ers: interrupted", err=True)
            sys.exit(130)
        except (click.exceptions.Exit, click.exceptions.Abort):
            raise
        except BrokenPipeError:
            # The reader of our stdout went away (e.g. `| head`); not an error of ours.
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            sys.exit(1)
        except Exception as exc:  # an internal failure: say what, keep the traceback on demand
            if os.environ.get("ERS_DEBUG"):
                raise
            _fail(f"internal error: {type(exc).__name__}: {exc} (set ERS_DEBUG=1 for a traceback)",
                  1)


_NO_ARGS = getattr(click.exceptions, "NoArgsIsHelpError", ())


def usage_line(exc: click.exceptions.UsageError) -> str:
    """One line naming the flag (or argument) at fault, then what is wrong with it."""
    if isinstance(exc, click.exceptions.NoSuchOption):
        near = f" (did you mean {', '.join(sorted(exc.possibilities))}?)" \
            if exc.possibilities else ""
        return f"{exc.option_name}: no such option{near}"
    if isinstance(exc, click.exceptions.MissingParameter):
        kind = "argument" if isinstance(exc.param, click.Argument) else "option"
        return f"{_flag(exc)}: missing (a required {kind})"
    if isinstance(exc, click.exceptions.BadParameter):
        return f"{_flag(exc)}: {_value_message(exc)}"
    if isinstance(exc, click.exceptions.BadOptionUsage):
        text = _sentence(exc.message)
        return text if exc.option_name in text else f"{exc.option_name}: {text}"
    return _sentence(exc.format_message())


_REJECTED = re.compile(r"^'?(?P<value>.*?)'? is not (in the range|a valid|one of)")


def _value_message(exc: click.exceptions.BadParameter) -> str:
    """click's number and choice messages in the words ers uses for flags and configs alike:
    `'abc' is not a number > 0`, `'-1.0' is not a number > 0`, `'x' is not one of a, b`."""
    kind = getattr(exc.param, "type", None)
    found = _REJECTED.match(exc.message or "")
    if found is None or kind is None:
        return _sentence(exc.message)
    value = found["value"]
    if isinstance(kind, click.Choice):
        return f"{value!r} is not one of {', '.join(map(str, kind.choices))}"
    if isinstance(kind, click.types.IntParamType | click.types.FloatParamType):
        bounds = (getattr(kind, "min", None), getattr(kind, "min_open", False),
                  getattr(kind, "max", None), getattr(kind, "max_open", False))
        integer = isinstance(kind, click.types.IntParamType)
        return f"{value!r} is not {number_words(integer, bounds)}"
    return _sentence(exc.message)


def _flag(exc: click.exceptions.BadParameter) -> str:
    hint = exc.param_hint
    if hint is None and exc.param is not None:
        param = exc.param
        hint = list(param.opts) if isinstance(param, click.Option) else \
            param.human_readable_name
    if isinstance(hint, list | tuple):
        hint = max(hint, key=len)  # --output rather than -o
    return str(hint or "value").strip("'\"")


def _sentence(text: str) -> str:
    """click's messages as ours: no capital first letter, no full stop."""
    text = text.strip().rstrip(".")
    if len(text) > 1 and text[0].isupper() and text[1].islower():
        text = text[0].lower() + text[1:]
    return text


def _fail(message: str, code: int) -> None:
    click.echo(f"ers: error: {message}", err=True)
    sys.exit(code)


@click.group(cls=ErsGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", prog_name="ers")
def cli():
    """Empirical Reachable Sets of human driving, learned from driving logs.

    \b
    Example:
      ers run                      # the whole pipeline on the bundled sample
    """
    signal.signal(signal.SIGTERM, _terminated)
    # Dask's own log lines (a cancelled task after our error, a heartbeat to a cluster being
    # closed) carry nothing for a user: our executor turns real failures into our errors. Set
    # before dask is imported, and inherited by worker processes; a user's setting wins.
    os.environ.setdefault("DASK_DISTRIBUTED__LOGGING__DISTRIBUTED", "critical")


def _terminated(signum, _frame) -> None:
    """SIGTERM (`kill`, `timeout`, a batch scheduler) unwinds like Ctrl-C: staged files are
    removed and workers stopped, instead of the process vanishing and leaving them behind."""
    raise SystemExit(128 + signum)


def main() -> None:
    cli(prog_name="ers")
