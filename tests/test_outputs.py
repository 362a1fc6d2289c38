"""`pipelines.outputs`: a stage replaces only its own files, as one, and refuses folders not its.

Unit tests on plain files; the stage-by-stage probe through the real CLI is in
tests/test_outputs_cli.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from pipelines import outputs
from pipelines.errors import InputError, UsageError


def _write(out: outputs.Output, files: dict[str, str]) -> None:
    with out.update() as stage:
        for name, text in files.items():
            (stage / name).parent.mkdir(parents=True, exist_ok=True)
            (stage / name).write_text(text)


def _tree(folder) -> dict[str, str]:
    return {str(p.relative_to(folder)): p.read_text() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != outputs.MANIFEST}


def test_first_write_creates_the_folder_with_a_manifest_and_no_litter(tmp_path):
    with outputs.claim(tmp_path / "sets", "fit") as out:
        _write(out, {"sets.parquet": "a", "membership.parquet": "b"})
    doc = json.loads((tmp_path / "sets" / outputs.MANIFEST).read_text())
    assert doc["stage"] == "fit" and doc["complete"] is True
    assert sorted(doc["files"]) == ["membership.parquet", "sets.parquet"]
    assert doc["files"]["sets.parquet"]["size"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sets"]
    assert (tmp_path / "sets").stat().st_mode & 0o755 == 0o755  # not mkdtemp's 0700


def test_rewrite_swaps_our_files_as_one_and_keeps_foreign_entries(tmp_path):
    dest = tmp_path / "sets"
    with outputs.claim(dest, "fit") as out:
        _write(out, {"sets.parquet": "old", "membership.parquet": "old", "stale.parquet": "x"})
    (dest / ".env").write_text("secret")
    (dest / ".git").mkdir()
    (dest / ".git" / "HEAD").write_text("ref")
    (dest / "notes.txt").write_text("mine")
    os.symlink("notes.txt", dest / "link")
    inode = (dest / "notes.txt").stat().st_ino
    before = dest.stat().st_ino
    with outputs.claim(dest, "fit") as out:
        _write(out, {"sets.parquet": "new", "membership.parquet": "new"})
    assert dest.stat().st_ino != before  # one exchange of the whole folder
    assert _tree(dest) == {".env": "secret", ".git/HEAD": "ref", "link": "mine",
                           "membership.parquet": "new", "notes.txt": "mine",
                           "sets.parquet": "new"}
    assert (dest / "notes.txt").stat().st_ino == inode  # the same file, hard-linked
    assert os.readlink(dest / "link") == "notes.txt"
    assert not (dest / "stale.parquet").exists()  # ours, not rewritten: removed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sets"]


def test_a_failing_block_changes_nothing(tmp_path):
    dest = tmp_path / "sets"
    with outputs.claim(dest, "fit") as out:
        _write(out, {"sets.parquet": "old"})
    with pytest.raises(RuntimeError), outputs.claim(dest, "fit") as out, out.update() as stage:
        (stage / "sets.parquet").write_text("half")
        raise RuntimeError("solver died")
    assert _tree(dest) == {"sets.parquet": "old"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sets"]


@pytest.mark.parametrize("entry", [".env", "notes.txt", ".git"])
def test_a_folder_of_other_files_is_refused_and_left_alone(tmp_path, entry):
    dest = tmp_path / "sets"
    dest.mkdir()
    (dest / entry).write_text("secret")
    with pytest.raises(UsageError, match=rf"{dest}.*first: {entry}.*--force"):
        outputs.claim(dest, "fit").__enter__()
    assert _tree(dest) == {entry: "secret"}


def test_another_stages_folder_is_refused(tmp_path):
    with outputs.claim(tmp_path / "metrics", "evaluate") as out:
        _write(out, {"metrics.parquet": "m"})
    with pytest.raises(UsageError, match=r"output of `ers evaluate`.*--force"):
        outputs.claim(tmp_path / "metrics", "fit").__enter__()


def test_force_writes_beside_foreign_files_and_replaces_only_same_names(tmp_path):
    dest = tmp_path / "site"
    dest.mkdir()
    (dest / "index.html").write_text("theirs")
    (dest / "about.html").write_text("theirs")
    with outputs.claim(dest, "report", force=True) as out:
        _write(out, {"index.html": "ours", "figures/a.png": "png"})
    assert _tree(dest) == {"about.html": "theirs", "figures/a.png": "png", "index.html": "ours"}
    # now a report folder of ours: a rerun without --force replaces only our files
    with outputs.claim(dest, "report") as out:
        _write(out, {"index.html": "ours2"})
    assert _tree(dest) == {"about.html": "theirs", "index.html": "ours2"}


def test_a_foreign_file_under_one_of_our_names_is_refused_without_force(tmp_path):
    dest = tmp_path / "sets"
    with outputs.claim(dest, "fit") as out:
        _write(out, {"sets.parquet": "old"})
    (dest / "membership.parquet").write_text("hand-made")
    with pytest.raises(UsageError, match="membership.parquet"), \
            outputs.claim(dest, "fit") as out:
        _write(out, {"sets.parquet": "new", "membership.parquet": "new"})
    assert _tree(dest) == {"membership.parquet": "hand-made", "sets.parquet": "old"}


def test_a_symlinked_output_folder_is_followed(tmp_path):
    real = tmp_path / "real"
    with outputs.claim(real, "fit") as out:
        _write(out, {"sets.parquet": "old"})
    (tmp_path / "sets").symlink_to(real)
    with outputs.claim(tmp_path / "sets", "fit") as out:
        _write(out, {"sets.parquet": "new"})
    assert (tmp_path / "sets").is_symlink()
    assert _tree(real) == {"sets.parquet": "new"}


def test_keep_ours_accumulates(tmp_path):
    dest = tmp_path / "bench"
    with outputs.claim(dest, "bench", keep_ours=True) as out:
        _write(out, {"a.parquet": "a"})
        _write(out, {"b.parquet": "b"})
    with outputs.claim(dest, "bench", keep_ours=True) as out:
        _write(out, {"a.parquet": "a2"})
    assert _tree(dest) == {"a.parquet": "a2", "b.parquet": "b"}
    assert outputs.verify(dest)["stage"] == "bench"


def test_verify_refuses_a_changed_missing_or_mixed_file(tmp_path):
    dest = tmp_path / "intent"
    with outputs.claim(dest, "train") as out:
        _write(out, {"model.json": "{}", "pooled.skops": "old"})
    assert outputs.verify(dest)["stage"] == "train"
    (dest / "pooled.skops").write_text("new")  # another training's file
    with pytest.raises(InputError, match=r"pooled.skops does not match.*ers train"):
        outputs.verify(dest)
    (dest / "pooled.skops").unlink()
    with pytest.raises(InputError, match="pooled.skops listed .* missing"):
        outputs.verify(dest)
    assert outputs.verify(tmp_path) is None  # no manifest: hand-made, read as it is


def test_a_manifest_naming_a_path_outside_the_folder_is_refused(tmp_path):
    dest = tmp_path / "intent"
    with outputs.claim(dest, "train") as out:
        _write(out, {"model.json": "{}"})
    doc = json.loads((dest / outputs.MANIFEST).read_text())
    doc["files"]["../../etc/passwd"] = {"size": 1, "sha256": "0"}
    (dest / outputs.MANIFEST).write_text(json.dumps(doc))
    with pytest.raises(InputError, match="outside the folder"):
        outputs.verify(dest)


def test_stale_temporaries_of_ours_are_removed_and_nothing_else(tmp_path):
    dest = tmp_path / "frames"
    with outputs.claim(dest, "ingest") as out:
        _write(out, {"a.parquet": "a"})
    litter = [tmp_path / ".frames.new-abcd1234", tmp_path / ".frames.ingest-x1y2z3w4",
              tmp_path / ".frames.q1w2e3r4.tmp", dest / ".a.parquet.k9j8h7g6.tmp",
              dest / ".staging-zz11yy22"]
    kept = [tmp_path / ".frames.new-user", tmp_path / ".other.new-abcd1234",
            dest / ".a.parquet.tmp", tmp_path / "frames.new-abcd1234"]
    for p in litter + kept:
        if p.name.startswith(".frames.new-") or p.name.startswith(".staging"):
            p.mkdir()
            (p / "x").write_text("x")
        else:
            p.write_text("x")
    old = time.time() - 60
    for p in litter + kept:
        os.utime(p, (old, old))
    fresh = tmp_path / ".frames.new-fresh123"  # a temp of this very run (younger): kept
    fresh.mkdir()
    os.utime(fresh, (time.time() + 60, time.time() + 60))
    with outputs.claim(dest, "ingest") as out:
        _write(out, {"a.parquet": "a2"})
    assert not any(p.exists() for p in litter)
    assert all(p.exists() for p in kept) and fresh.exists()
    assert (dest / ".a.parquet.tmp").read_text() == "x"


def test_a_second_writer_gets_a_lock_error(tmp_path):
    dest = tmp_path / "sets"
    with outputs.claim(dest, "fit"):
        with pytest.raises(UsageError, match="another ers process is writing"):
            outputs.claim(dest, "fit").__enter__()
        code = ("import sys; from pipelines import outputs\n"
                "try:\n    outputs.claim(sys.argv[1], 'fit').__enter__()\n"
                "except Exception as e:\n    print(type(e).__name__, e); sys.exit(2)\n")
        proc = subprocess.run([sys.executable, "-c", code, str(dest)], capture_output=True,
                              text=True, cwd=os.path.dirname(os.path.dirname(__file__)))
        assert proc.returncode == 2 and "UsageError" in proc.stdout, proc.stderr
    with outputs.claim(dest, "fit") as out:  # released
        _write(out, {"sets.parquet": "a"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sets"]


def test_in_place_fallback_commits_with_the_manifest(tmp_path, monkeypatch):
    """Where the exchange is impossible, files move one by one and the manifest commits."""
    dest = tmp_path / "intent"
    with outputs.claim(dest, "train") as out:
        _write(out, {"model.json": "old", "pooled.skops": "old", "driver-000.skops": "old"})
    (dest / ".env").write_text("secret")
    monkeypatch.setattr(outputs, "_exchange", lambda a, b: False)
    with outputs.claim(dest, "train") as out:
        _write(out, {"model.json": "new", "pooled.skops": "new"})
    assert _tree(dest) == {".env": "secret", "model.json": "new", "pooled.skops": "new"}
    assert outputs.verify(dest)["stage"] == "train"
    assert not (dest / ".ers-manifest.pending").exists()


def _stage(folder, stage: str, text: str, inputs: dict | None = None,
           run: str | None = None) -> dict:
    """Write a one-file stage folder as the CLI does: inputs checked and recorded."""
    with outputs.run_scope(run), outputs.claim(folder, stage, inputs=inputs) as out:
        _write(out, {"t.parquet": text})
    return outputs.read_manifest(folder)


def test_a_manifest_records_its_inputs_content_ids(tmp_path):
    w = _stage(tmp_path / "windows", "segment", "w1")
    s = _stage(tmp_path / "sets", "fit", "s1", {"windows": tmp_path / "windows"})
    assert s["inputs"] == {"windows": {"stage": "segment", "id": w["id"], "run": None,
                                       "path": str(tmp_path / "windows")}}
    # the id is the content's: the same bytes written again keep it, other bytes change it
    assert _stage(tmp_path / "windows", "segment", "w1")["id"] == w["id"]
    assert _stage(tmp_path / "windows", "segment", "w2")["id"] != w["id"]
    # a file inside a stage folder stands for its folder; stdin and no input record nothing
    got = outputs.lineage({"windows": tmp_path / "windows" / "t.parquet", "model": None,
                           "piped": "-"})
    assert list(got) == ["windows"] and got["windows"]["path"] == str(tmp_path / "windows")


def test_inputs_remade_after_their_downstream_are_refused_naming_both(tmp_path, caplog):
    w, s = tmp_path / "windows", tmp_path / "sets"
    _stage(w, "segment", "w1", run="a" * 32)
    _stage(s, "fit", "s1", {"windows": w}, run="a" * 32)
    outputs.lineage({"windows": w, "sets": s})  # one chain: passes
    _stage(w, "segment", "w2", run="b" * 32)  # windows re-cut after the sets were fitted
    for order in ({"windows": w, "sets": s}, {"sets": s, "windows": w}):
        with pytest.raises(InputError) as err:
            outputs.lineage(order)
        text = str(err.value)
        assert "\n" not in text and "inputs from different runs" in text
        assert f"{s} (run {'a' * 12}) was made from another `ers segment` output than {w} " \
               f"(run {'b' * 12})" in text and "--accept-mismatch" in text
    with caplog.at_level("WARNING", logger="ers"):
        assert set(outputs.lineage({"windows": w, "sets": s}, accept=True)) == {"windows", "sets"}
    assert "using them anyway" in caplog.text
    # a claim with those inputs is refused before anything is written
    with pytest.raises(InputError):
        _stage(tmp_path / "metrics", "evaluate", "m", {"windows": w, "sets": s})
    assert not (tmp_path / "metrics").exists()


def test_the_staged_chain_and_unrecorded_folders_pass(tmp_path):
    """Single-stage commands run one by one form one chain; folders without a manifest, or
    whose manifest records no inputs (an older ers), cannot be proven mixed."""
    f, w = tmp_path / "frames", tmp_path / "windows"
    _stage(f, "ingest", "f")
    _stage(w, "segment", "w", {"frames": f})
    _stage(tmp_path / "intent", "train", "i", {"windows": w, "frames": f})
    _stage(tmp_path / "sets", "fit", "s", {"windows": w})
    _stage(tmp_path / "metrics", "evaluate", "m", {"windows": w, "sets": tmp_path / "sets",
                                                   "intent": tmp_path / "intent"})
    parts = ("frames", "windows", "intent", "sets", "metrics")
    outputs.check_run(tmp_path, parts)
    hand = tmp_path / "hand"
    hand.mkdir()
    (hand / "t.parquet").write_text("x")
    old = tmp_path / "old"
    _stage(old, "fit", "s")
    doc = json.loads((old / outputs.MANIFEST).read_text())
    del doc["inputs"], doc["id"]
    (old / outputs.MANIFEST).write_text(json.dumps(doc))
    assert set(outputs.lineage({"windows": hand, "sets": old, "frames": f})) == {"sets", "frames"}


def test_check_run_refuses_stage_folders_of_two_runs(tmp_path):
    run = tmp_path / "out"
    run.mkdir()
    _stage(run / "windows", "segment", "old", run="old")
    _stage(run / "sets", "fit", "old", {"windows": run / "windows"}, run="old")
    outputs.write_manifest(run, {"stage": "run", "run": "new", "complete": False,
                                 "stages": {"ingest": "t", "segment": "t"}})
    _stage(run / "windows", "segment", "new", run="new")
    with pytest.raises(InputError, match=r"sets \(run old\) was made from another `ers segment` "
                                         r".*did not finish \(stages done: ingest, segment\)"):
        outputs.check_run(run, ("windows", "sets"))
    assert outputs.check_run(run, ("windows", "sets"), accept=True)["run"] == "new"
    assert outputs.check_run(run, ("windows",))["run"] == "new"


def test_a_file_changed_in_place_is_hashed_even_with_its_mtime_put_back(tmp_path):
    """Files that keep the identity recorded at writing are not hashed again; any write moves
    the ctime, so a same-size change with the old mtime restored is still refused."""
    dest = tmp_path / "sets"
    with outputs.claim(dest, "fit") as out:
        _write(out, {"sets.parquet": "abcd", "membership.parquet": "efgh"})
    recorded = outputs.read_manifest(dest)["files"]["sets.parquet"]["stat"]
    assert recorded[1] == (dest / "sets.parquet").stat().st_ino
    outputs.verify(dest)
    st = (dest / "sets.parquet").stat()
    time.sleep(0.01)
    with open(dest / "sets.parquet", "r+") as fh:
        fh.write("abcX")
    os.utime(dest / "sets.parquet", ns=(st.st_atime_ns, st.st_mtime_ns))
    assert (dest / "sets.parquet").stat().st_mtime_ns == st.st_mtime_ns
    with pytest.raises(InputError, match="sets.parquet does not match"):
        outputs.verify(dest)
