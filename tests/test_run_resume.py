"""`ers run` interrupted and run again: the run folder says what is done, a rerun redoes only what
is not up to date, and no kill leaves stage folders of two runs that the manifests let pass.

Real runs through the CLI on three sample logs with the cheapest settings (a long stride,
greedy fits, a logistic intent model whose scores also serve as the detector, a small
baseline, few trajectories drawn, PNG figures only); ERS_FAULT kills the process like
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
from pipelines.run import FOLDERS as ALL_FOLDERS
from pipelines.run import STAGES as ALL_STAGES

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("clean_run")

# these runs leave `[run] paper_table` off: no `paper` stage
STAGES = tuple(s for s in ALL_STAGES if s != "paper")
FOLDERS = {s: f for s, f in ALL_FOLDERS.items() if s != "paper"}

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
detector = "window"
[evaluate]
baseline_draws = 10
[report]
max_trajectories = 40
static_trajectories = 20
svg = false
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


def _killed(args: list, point: str, **env: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, ERS_FAULT=point, ERS_DEBUG="", **env)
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


def _state(out: Path, reference: dict[str, str]) -> tuple:
    """Which stage folders are still the clean run's (by run id), and the stages recorded; every
    stage folder must be whole, old or new."""
    top = outputs.read_manifest(out)
    folders = tuple("old" if outputs.verify(out / sub)["run"] == reference[sub] else "new"
                    for sub in FOLDERS.values())
    return folders, tuple(top["stages"]), top["complete"]


def test_no_point_of_a_rerun_leaves_an_unmarked_mix(clean, tmp_path):
    """A rerun with other alphas (fit, evaluate and the report are redone) with ERS_SNAPSHOT:
    the run folder as a kill -9 at each rename, fsync and stage record would leave it. In every
    copy each stage folder is whole, and when the redone stages are of two runs the run folder
    says it is incomplete and the manifest check refuses it: 0 mixes that pass. Two real kills
    (the first and the last point that leave a mix) leave what their copies show."""
    conf, reference = clean
    ref = {sub: outputs.read_manifest(reference / sub)["run"] for sub in FOLDERS.values()}
    other = _config(tmp_path / "other.toml", alphas="1.0, 0.8")
    parts = tuple(FOLDERS.values())
    out, snaps = tmp_path / "out", tmp_path / "snaps"
    shutil.copytree(reference, out, symlinks=True)
    proc = _killed(["run", other, "-o", out, "-q"], "none:0", ERS_SNAPSHOT=f"{out}={snaps}")
    assert proc.returncode == 0, proc.stderr.decode()
    points = sorted(snaps.iterdir())
    assert {p.name.split("-", 1)[1] for p in points} == {"rename", "fsync", "stage"}
    mixed_renames = []
    renames = 0
    for snap in points:
        renames += snap.name.endswith("-rename")
        folders, stages, complete = _state(snap, ref)
        redone = set(folders[list(parts).index(sub)] for sub in ("sets", "metrics", "report"))
        if len(redone) > 1:
            assert not complete, snap.name
            with pytest.raises(InputError, match="inputs from different runs.*did not finish"):
                outputs.check_run(snap, parts)
            if snap.name.endswith("-rename"):
                mixed_renames.append((renames, snap))
        else:
            outputs.check_run(snap, parts)
    assert len(mixed_renames) >= 2, [p.name for p in points]
    for n, snap in (mixed_renames[0], mixed_renames[-1]):
        killed = tmp_path / f"k{n}"
        shutil.copytree(reference, killed, symlinks=True)
        proc = _killed(["run", other, "-o", killed, "-q"], f"rename:{n}")
        assert proc.returncode == 137, proc.stderr.decode()
        assert _state(killed, ref) == _state(snap, ref)
    # the run that got through kept what the other alphas do not change, redid the rest
    top = outputs.read_manifest(out)
    assert top["complete"] is True and top["kept"] == list(STAGES[:3])
    assert set(pl.read_parquet(out / "sets/sets.parquet")["alpha"]) == {1.0, 0.8}
    outputs.check_run(out, parts)


def test_a_change_of_the_report_section_redoes_the_report_alone(clean, tmp_path):
    """The report's settings are part of what it was made from: a rerun with other `[report]`
    values keeps every stage before it and rebuilds the report with them."""
    conf, reference = clean
    out = tmp_path / "out"
    shutil.copytree(reference, out, symlinks=True)
    changed = tmp_path / "run.toml"
    changed.write_text(conf.read_text().replace("static_trajectories = 20",
                                                "static_trajectories = 10"))
    summary = json.loads(run_ers("run", changed, "-o", out, "--json", timeout=600).stdout)
    assert [s for s in STAGES if summary["stages"][s].get("kept")] == list(STAGES[:-1])
    assert outputs.verify(out / "report")["run"] != outputs.verify(reference / "report")["run"]
