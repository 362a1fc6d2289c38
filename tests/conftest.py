"""Shared test helpers: drive the real CLI in a subprocess, exactly as a user's shell does."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def run_ers(*args: str, stdin: bytes | None = None, cwd: Path | None = None,
            expect: int | None = 0, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run `python -m ers_cli ARGS`; assert the exit code when `expect` is not None."""
    # the checkout's code, also from another cwd (a test's empty folder) when ers is not installed
    path = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    env = dict(os.environ, PYTHONUNBUFFERED="1", ERS_DEBUG="", PYTHONPATH=path)
    proc = subprocess.run(
        [sys.executable, "-m", "ers_cli", *map(str, args)],
        input=stdin, capture_output=True, check=False, cwd=cwd or ROOT, env=env, timeout=timeout,
    )
    if expect is not None and proc.returncode != expect:
        raise AssertionError(
            f"ers {' '.join(map(str, args))} exited {proc.returncode}, expected {expect}\n"
            f"stderr:\n{proc.stderr.decode(errors='replace')[-4000:]}"
        )
    return proc


@pytest.fixture
def ers():
    return run_ers
