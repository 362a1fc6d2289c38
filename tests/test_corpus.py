"""Every bad input is exit 2 with one line (issue 19): the corpus of tests/corpus.py through the
real CLI, in this process (click's CliRunner on `ers_cli.main.cli`), and a few of its cases as
real subprocesses to prove that the in-process path sees what a shell sees."""

from __future__ import annotations

import re
import signal
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import run_ers
from corpus import Base, Case, build_base, cases

from ers_cli.main import cli

# its tests share one expensive fixture: one xdist worker runs them all
pytestmark = pytest.mark.xdist_group("corpus_base")

#: control characters, C1 controls, the replacement character: raw bytes echoed
RAW = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f\ufffd]")
MAX_LINE = 1200
CASES = cases()
#: run again as subprocesses (the CSV, TOML and Parquet readers, one accepted input);
#: stages that import scikit-learn cost ~10 s of imports per process on a loaded machine
SUBPROCESS = ("csv-cut-last-line", "mapping-latin1", "frames-zero-rows", "accepted-csv-bom-crlf")


def invoke(*args, stdin: bytes | None = None):
    """`ers ARGS` in this process: (exit code, stdout, stderr), as a shell would see them."""
    term = signal.getsignal(signal.SIGTERM)  # the CLI makes SIGTERM unwind; not for pytest
    try:
        result = CliRunner().invoke(cli, [str(a) for a in args], input=stdin, prog_name="ers",
                                    env={"ERS_DEBUG": ""})
    finally:
        signal.signal(signal.SIGTERM, term)
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture(scope="session")
def base(tmp_path_factory) -> Base:
    def ok(*args):
        code, _out, err = invoke(*args)
        assert code == 0, (args, err[-2000:])
    return build_base(tmp_path_factory.mktemp("corpus-base"), ok)


def _listing(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in folder.rglob("*")}


def judge(case: Case, d: Path, base: Base, code: int, err: str) -> None:
    """The promise for one case, given what the CLI returned."""
    if case.accepted:
        assert code == 0, err[-2000:]
        case.check(d, base)
        return
    lines = err.splitlines()
    assert code == 2 and len(lines) == 1, (code, err[:3000])
    line = lines[0]
    assert line.startswith("ers: error: "), line
    assert not RAW.search(line), ascii(line[:600])
    assert len(line) <= MAX_LINE, len(line)


def run_case(case: Case, d: Path, base: Base, runner) -> tuple[int, str]:
    """Write the case into the empty folder `d`, run it, check the promise; return code, stderr."""
    d.mkdir()
    args, bad, *stdin = case.make(d, base)
    before = _listing(d)
    code, out, err = runner(*args, "-o", d / "out", **({"stdin": stdin[0]} if stdin else {}))
    judge(case, d, base, code, err)
    if not case.accepted:
        assert not out, out[:200]  # nothing on stdout either
        line = err.strip()
        # the file, or its folder and its name ("intent: model.json does not match ..."), or
        # what stands for stdin
        named = f"ers: error: {bad}," in line or f"ers: error: {bad}:" in line \
            if isinstance(bad, str) else \
            str(bad) in line or (f"{bad.parent}: " in line and bad.name in line)
        assert named, line
        assert re.search(case.where, line), (case.where, line)
        assert _listing(d) == before, "something was written"
    return code, err


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_corpus_case(case: Case, base: Base, tmp_path: Path):
    run_case(case, tmp_path / "case", base, invoke)


@pytest.mark.parametrize("name", SUBPROCESS)
def test_in_process_matches_a_real_process(name: str, base: Base, tmp_path: Path):
    case = next(c for c in CASES if c.name == name)

    def as_process(*args):
        proc = run_ers(*args, expect=None)
        return proc.returncode, proc.stdout, proc.stderr.decode("utf-8")

    code_p, err_p = run_case(case, tmp_path / "p", base, as_process)
    code_i, err_i = run_case(case, tmp_path / "i", base, invoke)
    assert code_p == code_i
    # the same words, once each case folder's path is set aside
    assert err_p.replace(str(tmp_path / "p"), "D") == err_i.replace(str(tmp_path / "i"), "D")


@pytest.mark.parametrize("whole,other", [
    ("csv-missing-field", "csv-missing-field-chunked"), ("csv-flip-0.6", "csv-flip-0.6-chunked"),
    ("csv-flip-0.6", "gz-flip-inside-text"), ("csv-missing-field", "gz-missing-field")])
def test_every_csv_path_names_the_same_place(whole: str, other: str, base: Base,
                                              tmp_path: Path):
    """A whole file, the chunked reader of large files and a gzip'd copy: the same row and
    byte offset, once the file names are set aside."""
    lines = []
    for name in (whole, other):
        case = next(c for c in CASES if c.name == name)
        d = tmp_path / name
        _code, err = run_case(case, d, base, invoke)
        lines.append(err.split(", ", 1)[1])  # after "ers: error: FILE, "
    assert lines[0] == lines[1]


def test_the_corpus_is_large_and_names_accepted_cases():
    assert len(CASES) >= 100
    assert len({c.name for c in CASES}) == len(CASES)
    assert all((c.check is not None) == c.accepted for c in CASES)
