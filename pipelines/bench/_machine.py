"""Where and with what a benchmark ran, so a figure is never separated from its conditions."""

from __future__ import annotations

import os
import platform
import subprocess
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version

import polars as pl


@lru_cache(maxsize=1)
def machine_info() -> dict[str, str | int]:
    import highspy
    import numpy

    from pipelines import __version__

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    try:
        highs = version("highspy")
    except PackageNotFoundError:  # a source build without metadata
        highs = getattr(highspy, "__version__", "unknown")
    return {
        "ers_commit": _revision(),
        "cores": int(cores),
        "cpu_model": cpu,
        "python": platform.python_version(),
        "ers_version": __version__,
        "highspy_version": highs,
        "numpy_version": numpy.__version__,
    }


def _revision() -> str:
    """The git commit of the source tree (with `+dirty` if files differ), or `unknown`."""
    from pipelines.config import PROJECT_ROOT

    try:
        head = subprocess.run(["git", "-C", str(PROJECT_ROOT), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=5, check=True).stdout
        dirty = subprocess.run(["git", "-C", str(PROJECT_ROOT), "status", "--porcelain",
                                "--untracked-files=no", "--", "pipelines"],
                               capture_output=True, text=True, timeout=5, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head.strip() + ("+dirty" if dirty.strip() else "")


def with_provenance(df: pl.DataFrame, seed: int) -> pl.DataFrame:
    """`df` with the machine, versions and seed as constant columns (queryable in DuckDB)."""
    info = machine_info()
    return df.with_columns(
        pl.lit(info["cores"], dtype=pl.Int64).alias("cores"),
        pl.lit(info["cpu_model"]).alias("cpu_model"),
        pl.lit(info["ers_version"]).alias("ers_version"),
        pl.lit(info["ers_commit"]).alias("ers_commit"),
        pl.lit(info["highspy_version"]).alias("highspy_version"),
        pl.lit(info["numpy_version"]).alias("numpy_version"),
        pl.lit(seed, dtype=pl.Int64).alias("seed"),
    )


def machine_line() -> str:
    i = machine_info()
    return (f"{i['cores']} cores, {i['cpu_model']}; Python {i['python']}, ers {i['ers_version']} "
            f"({i['ers_commit']}), "
            f"highspy {i['highspy_version']}, numpy {i['numpy_version']}")
