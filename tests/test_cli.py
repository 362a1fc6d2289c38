"""The command line as a whole: every command exists, documents itself, and fails cleanly."""

import pytest

from ers_cli.main import COMMANDS


def test_version(ers):
    from pipelines import __version__

    assert ers("--version").stdout.decode().strip().endswith(__version__)


def test_group_help_lists_every_command(ers):
    out = ers("--help").stdout.decode()
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_command_has_help_with_an_example(ers, name):
    out = ers(name, "--help").stdout.decode()
    assert "Example:" in out and f"ers {name}" in out.split("Example:")[1]
    for option in ("--json", "--quiet", "--seed", "--config"):
        assert option in out


@pytest.mark.parametrize("name", [n for n in COMMANDS if n not in ("simulate", "run", "bench")])
def test_wrong_input_path_exits_2_with_one_line(ers, tmp_path, name):
    args = {
        "ingest": ["ingest", tmp_path / "missing", "-o", tmp_path / "out"],
        "segment": ["segment", tmp_path / "missing", "-o", tmp_path / "out"],
        "train": ["train", tmp_path / "missing", "-o", tmp_path / "out"],
        "fit": ["fit", tmp_path / "missing", "-o", tmp_path / "out"],
        "evaluate": ["evaluate", tmp_path / "missing", "--sets", tmp_path / "s", "-o",
                     tmp_path / "out"],
        "report": ["report", tmp_path / "missing", "-o", tmp_path / "out"],
        "predict": ["predict", tmp_path / "missing", "--sets", tmp_path / "missing", "--model",
                    tmp_path / "missing", "-o", tmp_path / "out"],
    }[name]
    proc = ers(*args, expect=2)
    lines = proc.stderr.decode().strip().splitlines()
    assert len(lines) == 1 and "missing" in lines[0], lines
    assert not (tmp_path / "out").exists()
    assert proc.stdout == b""


def test_unknown_config_key_is_a_usage_error(ers, tmp_path):
    conf = tmp_path / "c.toml"
    conf.write_text("[segment]\nhorizn = 3.0\n")
    proc = ers("segment", tmp_path, "-o", tmp_path / "out", "--config", conf, expect=2)
    assert "horizn" in proc.stderr.decode()
