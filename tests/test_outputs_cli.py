"""The output-folder probe of issue 19 through the real CLI: no stage deletes a file it did not
write, a symlinked output is followed, a killed stage leaves the previous output whole, a
second writer gets a lock error, workers die with their parent.

Every stage runs on small real inputs: three sample logs ingested, segmented with a long
stride, fitted greedily, a logistic intent model.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, run_ers

from pipelines import contracts, outputs

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("stage_inputs")

SAMPLES = [ROOT / "sample_data" / n for n in
           ("subj01_sess1.csv", "subj02_sess1.mcap", "subj03_sess1.csv")]
FIT = ("--alpha", "1.0,0.5", "--method", "greedy", "-q")
TRAIN = ("--classifier", "logreg", "--cv-folds", "2", "-q")
EVAL = ("--baseline-draws", "10", "-q")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """frames/, windows/, sets/ and intent/ written by the real stages."""
    root = tmp_path_factory.mktemp("stages")
    run_ers("ingest", *SAMPLES, "-o", root / "frames", "-q")
    run_ers("segment", root / "frames", "-o", root / "windows", "--stride", "4", "-q")
    run_ers("fit", root / "windows", "-o", root / "sets", *FIT)
    run_ers("train", root / "windows", "-o", root / "intent", *TRAIN)
    run_ers("evaluate", root / "windows", "--sets", root / "sets", "-o", root / "metrics",
            *EVAL)
    # what the report stage's tests report on: the two folders a report needs, copied whole
    # (manifests too). Without frames, windows and intent it skips those sections and draws
    # half the figures, and its output folder is written as any report's (tests/test_report.py
    # and tests/test_run.py check a report of every section)
    for part in ("sets", "metrics"):
        shutil.copytree(root / part, root / "lean" / part)
    # the report's tests here are about its output folder, not its figures: PNGs only (the SVGs
    # are a third of a report's drawing; tests/test_report.py checks them)
    (root / "png.toml").write_text("[report]\nsvg = false\n")
    return root


def _plant(folder: Path) -> None:
    """The probe's foreign entries: a dot-file, a dot-folder, a plain file."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / ".env").write_text("secret")
    (folder / ".git").mkdir(exist_ok=True)
    (folder / ".git" / "HEAD").write_text("ref: refs/heads/main")
    (folder / "notes.txt").write_text("mine")


def _planted_intact(folder: Path) -> bool:
    return ((folder / ".env").read_text() == "secret"
            and (folder / ".git" / "HEAD").read_text() == "ref: refs/heads/main"
            and (folder / "notes.txt").read_text() == "mine")


def _one_line(proc) -> str:
    lines = proc.stderr.decode().strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def _stage_args(stage: str, inputs: Path, out: Path) -> list:
    return {
        "fit": ["fit", inputs / "windows", "-o", out, *FIT],
        "evaluate": ["evaluate", inputs / "windows", "--sets", inputs / "sets", "-o", out,
                     *EVAL],
        "train": ["train", inputs / "windows", "-o", out, *TRAIN],
        "ingest": ["ingest", SAMPLES[0], "-o", out, "-q"],
        "segment": ["segment", inputs / "frames", "-o", out, "--stride", "4", "-q"],
        "report": ["report", inputs / "lean", "-o", out, "-q", "--config", inputs / "png.toml"],
    }[stage]


@pytest.mark.parametrize("stage", ["fit", "evaluate", "train", "ingest", "segment", "report"])
def test_a_stage_never_deletes_files_it_did_not_write(inputs, tmp_path, stage):
    out = tmp_path / "out"
    _plant(out)
    args = _stage_args(stage, inputs, out)
    refused = run_ers(*args, expect=2)
    line = _one_line(refused)
    assert str(out) in line and "first: .env" in line and "--force" in line
    assert _planted_intact(out) and sorted(p.name for p in out.iterdir()) == [
        ".env", ".git", "notes.txt"]
    run_ers(*args, "--force")
    assert _planted_intact(out)
    manifest = outputs.verify(out)
    assert manifest["stage"] == {"fit": "fit", "evaluate": "evaluate", "train": "train",
                                 "ingest": "ingest", "segment": "segment",
                                 "report": "report"}[stage]
    assert manifest["files"]
    run_ers(*args)  # a previous output of the same stage: no --force needed, foreign kept
    assert _planted_intact(out)
    assert outputs.verify(out)["files"].keys() == manifest["files"].keys()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_report_keeps_a_foreign_file_beside_an_index_html(inputs, tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    (site / "index.html").write_text("<p>my homepage</p>")
    (site / "cv.pdf").write_text("pdf")
    (site / "blog").mkdir()
    (site / "blog" / "post.html").write_text("post")
    args = ("report", inputs / "lean", "-o", site, "--config", inputs / "png.toml")
    proc = run_ers(*args, expect=2)
    assert "--force" in _one_line(proc)
    assert (site / "index.html").read_text() == "<p>my homepage</p>"
    run_ers(*args, "--force", "-q")
    assert (site / "cv.pdf").read_text() == "pdf"
    assert (site / "blog" / "post.html").read_text() == "post"
    assert "ers report" in (site / "index.html").read_text()


def test_a_stage_refuses_another_stages_folder(inputs, tmp_path):
    shutil.copytree(inputs / "sets", tmp_path / "sets")
    proc = run_ers("evaluate", inputs / "windows", "--sets", inputs / "sets", "-o",
                   tmp_path / "sets", expect=2)
    assert "output of `ers fit`" in _one_line(proc)
    assert outputs.verify(tmp_path / "sets")["stage"] == "fit"


@pytest.mark.parametrize("stage", ["ingest", "report", "fit"])
def test_a_symlinked_output_folder_is_followed(inputs, tmp_path, stage):
    real = tmp_path / "real"
    real.mkdir()
    link = tmp_path / "out"
    link.symlink_to(real)
    run_ers(*_stage_args(stage, inputs, link))
    run_ers(*_stage_args(stage, inputs, link))  # and again, over its own previous output
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert outputs.verify(real)["stage"] == stage
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "real"]


@pytest.mark.xdist_group("outputs_bench")  # no `inputs`: the other worker may take it
def test_bench_keeps_foreign_files_and_its_own_earlier_sections(tmp_path):
    out = tmp_path / "bench"
    _plant(out)
    (out / "index.html").write_text("theirs")
    assert "--force" in _one_line(run_ers("bench", "nested", "-o", out, "--quick",
                                          expect=2))
    run_ers("bench", "nested", "-o", out, "--quick", "-q", "--force")
    run_ers("bench", "distributions", "-o", out, "--quick", "-q")
    assert _planted_intact(out)
    assert (out / "nested.parquet").is_file() and (out / "distributions.parquet").is_file()
    assert "Chained" in (out / "report.md").read_text()  # the earlier section is kept
    assert outputs.verify(out)["stage"] == "bench"


def test_a_second_writer_gets_a_lock_error_not_an_internal_error(inputs, tmp_path):
    out = tmp_path / "sets"
    fd = os.open(tmp_path / ".sets.lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)  # another ers fit holds the folder
    try:
        proc = run_ers("fit", inputs / "windows", "-o", out, *FIT, expect=2)
    finally:
        os.close(fd)
    assert "another ers process is writing" in _one_line(proc)
    assert not out.exists()


def test_two_concurrent_fits_into_one_new_folder(inputs, tmp_path):
    out = tmp_path / "sets"
    env = dict(os.environ, ERS_DEBUG="")
    cmd = [sys.executable, "-m", "ers_cli", "fit", str(inputs / "windows"), "-o", str(out),
           *FIT]
    procs = [subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE)
             for _ in range(2)]
    results = [(p.wait(120), p.stderr.read().decode()) for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes in ([0, 0], [0, 2]), results  # serialised, or the loser is told
    for code, err in results:
        assert "internal error" not in err and "Directory not empty" not in err
        if code == 2:
            assert "another ers process is writing" in err
    assert outputs.verify(out)["stage"] == "fit"


# ---------------------------------------------------------------------------------------------
# kills at injected points


def _tree_digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): outputs.file_digest(p)["sha256"]
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _killed(args: list, point: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, ERS_FAULT=point, ERS_DEBUG="")
    return subprocess.run([sys.executable, "-m", "ers_cli", *map(str, args)], cwd=ROOT,
                          env=env, capture_output=True, timeout=300)


@pytest.mark.parametrize("stage,points", [
    ("fit", [f"fsync:{n}" for n in range(1, 7)] + ["rename:1"]),
    ("train", ["fsync:2", "fsync:5", "rename:1"]),
])
def test_a_stage_killed_at_any_rename_or_fsync_leaves_the_previous_output_whole(
        inputs, tmp_path, stage, points):
    out = tmp_path / "out"
    shutil.copytree(inputs / ("sets" if stage == "fit" else "intent"), out)
    (out / ".env").write_text("secret")
    before = _tree_digest(out)
    args = _stage_args(stage, inputs, out)
    if stage == "fit":
        args = [*args[:-1], "--alpha", "0.9,0.5", "-q"]  # a different result than before
    else:
        args = [*args, "--seed", "3"]
    outcomes = set()
    for point in points:
        proc = _killed(args, point)
        after = _tree_digest(out)
        if proc.returncode == 137:  # killed: the old output, whole
            outcomes.add("old" if after == before else "new")
        else:
            assert proc.returncode == 0, proc.stderr.decode()
            outcomes.add("finished")
        outputs.verify(out)  # whole and consistent, old or new
        assert (out / ".env").read_text() == "secret"
        if stage == "train":
            from pipelines.intent import load_model

            load_model(out)
        else:
            contracts.read_table(out, contracts.SETS)
        before = _tree_digest(out)
    assert "old" in outcomes  # at least one point killed before the swap
    # the next run of the stage removes what the killed ones left beside the folder
    run_ers(*args)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_evaluate_refuses_a_model_folder_mixed_from_two_trainings(inputs, tmp_path):
    """The issue's case: the old model.json beside a new pooled.skops is refused, exit 2."""
    old, new = tmp_path / "old", tmp_path / "new"
    shutil.copytree(inputs / "intent", old)
    run_ers("train", inputs / "windows", "-o", new, *TRAIN, "--seed", "5", "--classifier",
            "svm")
    shutil.copy(new / "pooled.skops", old / "pooled.skops")
    proc = run_ers("evaluate", inputs / "windows", "--sets", inputs / "sets", "--model", old,
                   "-o", tmp_path / "m", expect=2)
    assert "pooled.skops does not match the folder's manifest" in _one_line(proc)
    assert not (tmp_path / "m").exists()


# ---------------------------------------------------------------------------------------------
# inputs from different runs


def test_single_stages_refuse_inputs_of_different_runs(inputs, tmp_path):
    """Sets fitted on other windows than the ones given, and a report over sets refitted after
    their metrics: exit 2 naming both folders, unless --accept-mismatch. The staged chain of the
    `inputs` fixture itself passes (the other tests run on it)."""
    recut = tmp_path / "windows"
    run_ers("segment", inputs / "frames", "-o", recut, "--stride", "3", "-q")
    args = ["evaluate", recut, "--sets", inputs / "sets", *EVAL]
    line = _one_line(run_ers(*args, "-o", tmp_path / "m", expect=2))
    assert line.startswith("ers: error: inputs from different runs: ")
    assert f"{inputs / 'sets'} (written " in line and f"than {recut} (written " in line
    assert "another `ers segment` output" in line and "--accept-mismatch" in line
    assert not (tmp_path / "m").exists()
    run_ers(*args, "-o", tmp_path / "m", "--accept-mismatch")
    assert outputs.verify(tmp_path / "m")["inputs"]["sets"]["path"] == str(inputs / "sets")

    run = tmp_path / "run"
    for part in ("frames", "windows", "sets", "metrics"):
        shutil.copytree(inputs / part, run / part)
    run_ers("fit", run / "windows", "-o", run / "sets", "--alpha", "0.9,0.5", "--method",
            "greedy", "-q")
    line = _one_line(run_ers("report", run, "-o", tmp_path / "r", expect=2))
    assert f"{run / 'metrics'} (written " in line
    assert f"another `ers fit` output than {run / 'sets'}" in line
    assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------------------------------------
# ers run


@pytest.fixture(scope="module")
def run_config(tmp_path_factory):
    conf = tmp_path_factory.mktemp("conf") / "fast.toml"
    conf.write_text(
        "jobs = 1\n[segment]\nstride = 4.0\n[fit]\nalphas = [1.0, 0.5]\nmethod = \"greedy\"\n"
        "[train]\nclassifier = \"logreg\"\ncv_folds = 2\ndetector = \"window\"\n"
        "[evaluate]\nbaseline_draws = 10\n[report]\nmax_trajectories = 40\n"
        "static_trajectories = 20\nsvg = false\n"
        "[run]\ninputs = [" + ", ".join(f'"{p}"' for p in SAMPLES) + "]\n")
    return conf


@pytest.mark.xdist_group("outputs_run")  # no `inputs`: the other worker may take it
def test_run_keeps_foreign_files_and_an_interrupted_run_is_visible_and_refused(
        run_config, tmp_path):
    out = tmp_path / "ers-out"
    _plant(out)
    assert "--force" in _one_line(run_ers("run", run_config, "-o", out, expect=2))
    run_ers("run", run_config, "-o", out, "--force", "-q", timeout=600)
    assert _planted_intact(out)
    for sub in ("frames", "windows", "intent", "sets", "metrics", "report"):
        _plant(out / sub)
    first = outputs.read_manifest(out)
    assert first["stage"] == "run" and first["complete"] is True
    assert list(first["stages"]) == ["ingest", "segment", "train", "fit", "evaluate", "report"]
    sets_before = _tree_digest(out / "sets")

    # kill the rerun as fit swaps its folder in: rename 1 is the run manifest, the frames are
    # kept (the seed does not change them) and recorded (2), then each stage renames its folder
    # in and the run manifest records it (2 renames a stage)
    proc = _killed(["run", run_config, "-o", out, "-q", "--seed", "1"], "rename:7")
    assert proc.returncode == 137, proc.stderr.decode()
    now = outputs.read_manifest(out)
    assert now["complete"] is False and now["run"] != first["run"]
    assert list(now["stages"]) == ["ingest", "segment", "train"]
    assert _tree_digest(out / "sets") == sets_before  # the old sets, whole
    for sub in ("frames", "windows", "intent", "sets", "metrics", "report"):
        assert _planted_intact(out / sub), sub
        outputs.verify(out / sub)
    refused = run_ers("report", out, "-o", tmp_path / "r", expect=2)
    line = _one_line(refused)
    assert "inputs from different runs" in line and "did not finish" in line
    assert "--accept-mismatch" in line

    run_ers("run", run_config, "-o", out, "-q", "--seed", "1", timeout=600)
    assert outputs.read_manifest(out)["complete"] is True
    run_ers("report", out, "-o", tmp_path / "r", "-q", "--config", run_config)
    for sub in ("frames", "windows", "intent", "sets", "metrics", "report"):
        assert _planted_intact(out / sub), sub
    assert _planted_intact(out)
    litter = [p.name for p in out.iterdir() if ".new-" in p.name or ".ingest-" in p.name]
    assert litter == []


# ---------------------------------------------------------------------------------------------
# workers die with their parent


def _descendants(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-e", "-o", "pid=,ppid="], capture_output=True, text=True)
    children: dict[int, list[int]] = {}
    for line in out.stdout.split("\n"):
        if line.strip():
            p, pp = map(int, line.split())
            children.setdefault(pp, []).append(p)
    found, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            found.append(c)
            todo.append(c)
    return found


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _kill_parent_and_check_workers(cmd: list[str]) -> None:
    parent = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    deadline = time.time() + 120
    while time.time() < deadline and len(workers) < 2 and parent.poll() is None:
        workers = _descendants(parent.pid)
        time.sleep(0.1)
    assert parent.poll() is None and len(workers) >= 2, "the pool never started"
    time.sleep(0.5)
    workers = _descendants(parent.pid)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    time.sleep(5.0)
    assert [w for w in workers if _alive(w)] == []


@pytest.mark.xdist_group("outputs_kill")  # no `inputs`: the other worker may take it
def test_fit_workers_die_with_their_parent_under_kill_9(tmp_path):
    from test_ers_cli import _windows

    # two modes of 200 windows at alpha 0.5: each worker's exact solve takes far longer than
    # the few seconds the test waits
    win = _windows(tmp_path / "windows", n_keep=200, n_change=200, steps=20)
    _kill_parent_and_check_workers(
        [sys.executable, "-m", "ers_cli", "fit", str(win), "-o", str(tmp_path / "sets"),
         "--jobs", "2", "--alpha", "0.5", "--time-limit", "120", "-q"])


@pytest.mark.xdist_group("outputs_kill")
def test_run_workers_die_with_their_parent_under_kill_9(run_config, tmp_path):
    _kill_parent_and_check_workers(
        [sys.executable, "-m", "ers_cli", "run", str(run_config), "-o", str(tmp_path / "out"),
         "--jobs", "2", "-q"])


@pytest.mark.xdist_group("outputs_kill")
def test_dask_workers_die_with_their_parent_under_kill_9(tmp_path):
    """The LocalCluster's worker processes (and multiprocessing's resource tracker) too."""
    pytest.importorskip("distributed")
    from test_ers_cli import _windows

    win = _windows(tmp_path / "windows", n_keep=200, n_change=200, steps=20)
    _kill_parent_and_check_workers(
        [sys.executable, "-m", "ers_cli", "fit", str(win), "-o", str(tmp_path / "sets"),
         "--jobs", "2", "--alpha", "0.5", "--time-limit", "120", "--executor", "dask", "-q"])
