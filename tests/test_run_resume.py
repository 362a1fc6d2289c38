"""`ers run` interrupted and run again: the run folder says what is done, a rerun redoes only what
is not up to date, and no kill leaves stage folders of two runs that the manifests let pass.

Real runs through the CLI on three sample logs with the cheapest settings (a long stride,
greedy fits, a logistic intent model, a small baseline); ERS_FAULT kills the process like
kill -9 at the chosen point (pipelines/outputs.py).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest
from conftest import ROOT, run_ers

from pipelines import outputs
from pipelines.errors import InputError
from pipelines.run import FOLDERS, STAGES

SAMPLES = [ROOT / "sample_data" / n for n in
           ("subj01_sess1.csv", "subj02_sess1.mcap", "subj03_sess1.csv")]
CONFIG = """jobs = 1
[segment]
stride = 4.0
[fit]
alphas = [{alphas}]
method = "greedy"
[train]
classifier = "logreg"
cv_folds = 2
[evaluate]
baseline_draws = 10
[run]
inputs = [{inputs}]
"""
KEPT_BY_A_RESUME = ("frames", "windows", "intent", "sets")


def _config(path: Path, alphas: str = "1.0, 0.5") -> Path:
    path.write_text(CONFIG.format(alphas=alphas, inputs=", ".join(f'"{p}"' for p in SAMPLES)))
    return path


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A run that was never interrupted, and its config."""
    root = tmp_path_factory.mktemp("clean")
    conf = _config(root / "run.toml")
    run_ers("run", conf, "-o", root / "out", "-q", timeout=600)
    return conf, root / "out"


def _killed(args: list, point: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, ERS_FAULT=point, ERS_DEBUG="")
    return subprocess.run([sys.executable, "-m", "ers_cli", *map(str, args)], cwd=ROOT,
                          env=env, capture_output=True, timeout=600)


def _stats(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_ino, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _same_tables(a: Path, b: Path) -> None:
    """The tables of two runs are equal (bar the solver's wall-clock `seconds`)."""
    for sub in ("frames", "windows", "sets", "metrics", "intent"):
        names = sorted(p.name for p in (a / sub).glob("*.parquet"))
        assert names and names == sorted(p.name for p in (b / sub).glob("*.parquet")), sub
        for name in names:
            x, y = (pl.read_parquet(d / sub / name).drop("seconds", strict=False)
                    for d in (a, b))
            assert x.equals(y), f"{sub}/{name}"
    assert json.loads((a / "intent/model.json").read_text()) == \
        json.loads((b / "intent/model.json").read_text())
    assert sorted(outputs.verify(a / "report")["files"]) == \
        sorted(outputs.verify(b / "report")["files"])


def test_a_run_killed_after_fit_resumes_without_redoing_the_stages_done(clean, tmp_path):
    conf, reference = clean
    out = tmp_path / "out"
    proc = _killed(["run", conf, "-o", out, "-q"], "stage:4")  # just after fit is recorded
    assert proc.returncode == 137, proc.stderr.decode()
    top = outputs.read_manifest(out)
    assert top["complete"] is False and list(top["stages"]) == list(STAGES[:4])
    assert not (out / "metrics").exists() and not (out / "report").exists()
    before = {sub: _stats(out / sub) for sub in KEPT_BY_A_RESUME}

    summary = json.loads(run_ers("run", conf, "-o", out, "--json", timeout=600).stdout)
    assert [s for s in STAGES if summary["stages"][s].get("kept")] == list(STAGES[:4])
    top = outputs.read_manifest(out)
    assert top["complete"] is True and top["kept"] == list(STAGES[:4])
    assert list(top["stages"]) == list(STAGES)
    for sub in KEPT_BY_A_RESUME:  # the very files: not rewritten, not even touched
        assert _stats(out / sub) == before[sub], sub
    outputs.check_run(out, tuple(FOLDERS.values()))
    _same_tables(out, reference)


def _run_ids(out: Path) -> dict[str, str | None]:
    ids = {}
    for sub in FOLDERS.values():
        manifest = outputs.verify(out / sub)  # every stage folder is whole, old or new
        ids[sub] = manifest["run"]
    return ids


def test_no_kill_of_a_rerun_leaves_an_unmarked_mix(clean, tmp_path):
    """Kill a rerun (other alphas: fit, evaluate and the report are redone) at every rename
    of the output code, one point after another until the run gets through: after each kill
    every stage folder is whole, and when the redone stages carry two runs' ids the run folder
    says it is incomplete and the manifest check refuses it (0 mixes that pass).

    Renames are the only points where names on disk change; a kill at an fsync leaves the
    names of the rename before it (the per-stage fault tests also kill at every fsync)."""
    conf, reference = clean
    other = _config(tmp_path / "other.toml", alphas="1.0, 0.8")
    parts = tuple(FOLDERS.values())
    outcomes = []
    for n in range(1, 40):
        out = tmp_path / f"k{n}"
        shutil.copytree(reference, out, symlinks=True)
        proc = _killed(["run", other, "-o", out, "-q"], f"rename:{n}")
        if proc.returncode == 0:
            break
        assert proc.returncode == 137, proc.stderr.decode()
        top = outputs.read_manifest(out)
        redone = {_run_ids(out)[sub] for sub in ("sets", "metrics", "report")}
        if len(redone) > 1:
            outcomes.append("mixed")
            assert top["complete"] is False
            with pytest.raises(InputError, match="inputs from different runs.*did not finish"):
                outputs.check_run(out, parts)
        else:
            outcomes.append("whole")
            outputs.check_run(out, parts)
        shutil.rmtree(out)
    else:
        pytest.fail("the rerun never got through")
    # before the first swap, between swaps, after the last one
    assert outcomes.count("mixed") >= 2 and outcomes[0] == "whole", outcomes
    # the run that got through kept what the other alphas do not change, redid the rest
    top = outputs.read_manifest(out)
    assert top["complete"] is True and top["kept"] == list(STAGES[:3])
    assert set(pl.read_parquet(out / "sets/sets.parquet")["alpha"]) == {1.0, 0.8}
    outputs.check_run(out, parts)
