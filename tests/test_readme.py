"""The README's two set-up commands are the project's promise; CI must run the second one."""

import re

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
