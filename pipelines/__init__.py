"""ers: Empirical Reachable Sets of human driving, learned from driving logs.

The library behind the ``ers`` command. Every stage is importable and usable without the CLI;
nothing here prints or imports click. Progress and diagnostics go through the ``ers`` logger.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ers")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
