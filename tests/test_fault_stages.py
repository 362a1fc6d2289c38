"""A stage killed at any rename or fsync of the output code leaves its previous output whole:
ingest, segment, evaluate and report (fit and train: tests/test_outputs_cli.py).

Each stage rewrites a previous output of its own (with a foreign dot-file in it) once, with
ERS_SNAPSHOT set: at every rename and fsync point the output code copies the folder as a kill
there would leave it. Every copy must be the old folder or the new one, byte for byte, and read
back through its contract. A real kill (ERS_FAULT) of ingest, segment and evaluate checks that a
killed process leaves what the copy at that point shows (litter of killed stages is removed by
their next run: tests/test_outputs_cli.py). Inputs are tiny: two sample logs, a long stride,
greedy sets at one alpha, a report of sets and metrics only (PNG figures: each file is
written the same way, the SVGs only add points).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, run_ers

from pipelines import contracts, outputs

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("fault_done")

SAMPLES = [ROOT / "sample_data" / n for n in ("subj01_sess1.csv", "subj03_sess1.csv",
                                              "subj02_sess1.mcap")]


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    """Every stage's output once, from two sample logs (two drivers: a train and a test one)."""
    root = tmp_path_factory.mktemp("faults")
    run_ers("ingest", *SAMPLES[:2], "-o", root / "frames", "-q")
    run_ers("segment", root / "frames", "-o", root / "windows", "--stride", "4", "-q")
    run_ers("fit", root / "windows", "-o", root / "sets", "--alpha", "1.0", "--method",
            "greedy", "-q")
    run_ers("evaluate", root / "windows", "--sets", root / "sets", "-o", root / "metrics",
            "--baseline-draws", "2", "-q")
    for run in ("run-a", "run-b"):  # two run folders: two reports with other titles
        for part in ("sets", "metrics"):
            shutil.copytree(root / part, root / run / part)
    (root / "png.toml").write_text("[report]\nsvg = false\n")  # the SVGs: tests/test_report.py
    run_ers("report", root / "run-a", "-o", root / "report", "-q", "--config", root / "png.toml")
    return root


def _rewrite(stage: str, root: Path, out: Path) -> list:
    """The stage's command writing other content than its output in `done`."""
    return {
        "ingest": ["ingest", *SAMPLES, "-o", out, "-q"],
        "segment": ["segment", root / "frames", "-o", out, "--stride", "5", "-q"],
        "evaluate": ["evaluate", root / "windows", "--sets", root / "sets", "-o", out,
                     "--baseline-draws", "3", "-q"],
        "report": ["report", root / "run-b", "-o", out, "-q", "--config", root / "png.toml"],
    }[stage]


FOLDER = {"ingest": "frames", "segment": "windows", "evaluate": "metrics", "report": "report"}


def _read_back(stage: str, folder: Path) -> None:
    """Whole and consistent: the manifest's files are there with their hashes, and the tables
    read through their contracts (the report: its page and markdown)."""
    manifest = outputs.verify(folder)
    assert manifest["stage"] == stage
    if stage == "ingest":
        assert contracts.read_table(folder, contracts.FRAMES).height > 0
    elif stage == "segment":
        assert contracts.read_table(folder, contracts.WINDOWS).height > 0
    elif stage == "evaluate":
        contracts.read_table(folder / "metrics.parquet", contracts.METRICS)
        contracts.read_table(folder / "windows.parquet", contracts.WINDOW_METRICS)
    else:
        assert "ers report" in (folder / "index.html").read_text()
        assert (folder / "report.md").read_text().startswith("#")
    assert (folder / ".env").read_text() == "secret"


def _tree(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): outputs.file_digest(p)["sha256"]
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _cli(args: list, **env: str) -> subprocess.CompletedProcess:
    path = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    return subprocess.run([sys.executable, "-m", "ers_cli", *map(str, args)], cwd=ROOT,
                          env=dict(os.environ, ERS_DEBUG="", PYTHONPATH=path, **env),
                          capture_output=True, timeout=300)


@pytest.mark.parametrize("stage", ["ingest", "segment", "evaluate", "report"])
def test_a_kill_at_any_point_leaves_the_old_output_or_the_new_one(done, tmp_path, stage):
    out = tmp_path / "out"
    shutil.copytree(done / FOLDER[stage], out)
    (out / ".env").write_text("secret")
    old = _tree(out)
    snaps = tmp_path / "snaps"
    proc = _cli(_rewrite(stage, done, out), ERS_SNAPSHOT=f"{out}={snaps}")
    assert proc.returncode == 0, proc.stderr.decode()
    new = _tree(out)
    assert new != old
    _read_back(stage, out)
    seen = []
    points = sorted(snaps.iterdir())
    kinds = {p.name.split("-", 1)[1] for p in points}
    assert kinds == {"rename", "fsync"}, kinds
    for snap in points:
        tree = _tree(snap)
        assert tree in (old, new), f"{snap.name}: neither the old output nor the new one"
        seen.append("old" if tree == old else "new")
        _read_back(stage, snap)
    assert "old" in seen and "new" in seen and seen == sorted(seen, key=["old", "new"].index)

    if stage == "report":
        return  # the slowest stage; its copies are proven by the real kills of the others
    # a real kill at the swap (the first rename of the output code) leaves what its copy shows
    shutil.rmtree(out)
    shutil.copytree(done / FOLDER[stage], out)
    (out / ".env").write_text("secret")
    first_rename = next(i for i, p in enumerate(points) if p.name.endswith("rename"))
    killed = _cli(_rewrite(stage, done, out), ERS_FAULT="rename:1")
    assert killed.returncode == 137, killed.stderr.decode()
    assert _tree(out) == _tree(points[first_rename]) == old
    _read_back(stage, out)
