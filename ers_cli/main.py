"""The `ers` command group: lazy command loading and the mapping of errors to exit codes.

Exit codes: 0 success, 2 bad input or usage (one line on stderr), 1 internal failure.
"""

from __future__ import annotations

import importlib
import os
import signal
import sys

import click

from pipelines import __version__
from pipelines.errors import ErsError, InputError, UsageError

#: command name -> module in ers_cli; each module defines a click command named `command`.
COMMANDS = {
    "simulate": "simulate",
    "ingest": "ingest",
    "segment": "segment",
    "train": "train",
    "fit": "fit",
    "evaluate": "evaluate",
    "report": "report",
    "run": "run",
    "bench": "bench",
}


class ErsGroup(click.Group):
    """Loads each command on first use and turns library errors into one line and an exit code."""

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


def _terminated(signum, _frame) -> None:
    """SIGTERM (`kill`, `timeout`, a batch scheduler) unwinds like Ctrl-C: staged files are
    removed and workers stopped, instead of the process vanishing and leaving them behind."""
    raise SystemExit(128 + signum)


def main() -> None:
    cli(prog_name="ers")
