"""Shared test helpers: drive the real CLI in a subprocess, exactly as a user's shell does."""

from __future__ import annotations

import os
import shutil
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


PREDICT_LOGS = ("subj01_sess1.csv", "subj02_sess1.mcap", "subj03_sess1.csv")


@pytest.fixture(scope="session")  # tests/test_predict.py and tests/test_report_scene.py
def work(tmp_path_factory):
    """frames, windows (a lane-keeping window every 2 s), intent (logreg), sets (alpha 1 and
    0.5, a small work budget; informative: speed-conditioned, right changes mirrored onto left)
    and metrics of three logs."""
    w = tmp_path_factory.mktemp("predict")
    logs = w / "logs"
    logs.mkdir()
    for name in PREDICT_LOGS:
        shutil.copy(ROOT / "sample_data" / name, logs / name)
    run_ers("ingest", logs, "-o", w / "frames", "-q")
    run_ers("segment", w / "frames", "-o", w / "windows", "-q", "--stride", "2")
    run_ers("train", w / "windows", "-o", w / "intent", "-q", "--classifier", "logreg",
            "--cv-folds", "2")
    run_ers("fit", w / "windows", "-o", w / "sets", "-q", "--alpha", "1,0.5", "--condition",
            "speed", "--directions", "mirror", "--work-limit", "200")
    run_ers("evaluate", w / "windows", "--sets", w / "sets", "--model", w / "intent", "-o",
            w / "metrics", "-q", "--baseline-draws", "0")
    return w
