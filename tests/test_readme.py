"""The README's two set-up commands are the project's promise; CI must run the second one."""

import re
import shlex

from conftest import ROOT


def _shell_blocks() -> list[str]:
    text = (ROOT / "README.md").read_text()
    return [b.strip() for b in re.findall(r"```sh\n(.*?)```", text, flags=re.DOTALL)]


def test_readme_starts_with_the_two_setup_commands():
    first, second = _shell_blocks()[:2]
    assert "pip install" in first and first.endswith("ers run")
    assert "pip install" in second and "pytest" in second


def test_ci_runs_exactly_the_readme_test_command():
    test_command = _shell_blocks()[1]
    ci_lines = [line.strip() for line in (ROOT / ".ci/run").read_text().splitlines()]
    assert test_command in ci_lines


#: the README recipe's commands made small: fewer drivers and lane changes, lane keeping
#: every 2 s, two CV folds, two alphas, a small baseline
SHORTER = {"simulate": ["--subjects", "3", "--lane-changes", "40"],
           "segment": ["--stride", "2"],
           "train": ["--classifier", "logreg", "--cv-folds", "2"],
           "fit": ["--alpha", "0.9,0.5", "--time-limit", "2"],
           "evaluate": ["--baseline-draws", "20"]}


def _recipe() -> list[list[str]]:
    """The `ers ...` lines of the README's stage-by-stage block that make one pipeline run."""
    text = (ROOT / "README.md").read_text()
    block = text.split("## The pipeline, stage by stage", 1)[1]
    block = re.search(r"```sh\n(.*?)```", block, flags=re.DOTALL).group(1)
    lines = [shlex.split(line, comments=True) for line in block.splitlines()]
    return [words[1:] for words in lines if words and words[1] not in ("run", "bench")]


def test_the_stage_by_stage_recipe_runs_as_written(tmp_path, ers):
    recipe = _recipe()
    assert [c[0] for c in recipe] == ["simulate", "ingest", "segment", "train", "fit",
                                      "evaluate", "report"]
    logs = {}
    for command in recipe:
        proc = ers(*command, *SHORTER.get(command[0], []), cwd=tmp_path, timeout=300)
        logs[command[0]] = proc.stderr.decode()
    # simulate writes every log as CSV and MCAP; ingest reads each once, says so in one line
    assert sorted(p.suffix for p in (tmp_path / "logs").rglob("subj01_sess1.*")) == [".csv",
                                                                                       ".mcap"]
    said = [line for line in logs["ingest"].splitlines() if "both CSV and MCAP" in line]
    assert len(said) == 1 and said[0].startswith("3 log(s)") and "CSV copies" in said[0]
    assert len(list((tmp_path / "out/frames").glob("*.parquet"))) == 3
    assert (tmp_path / "out/report/index.html").is_file()
