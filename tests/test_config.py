"""Config layering: defaults < config file < flags; unknown keys refused; inputs resolved."""

from pathlib import Path

import pytest

from pipelines import config
from pipelines.errors import UsageError
from pipelines.run import resolve_inputs


def test_config_file_overrides_defaults_key_by_key(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("seed = 7\n[segment]\nhorizon = 3.0\n")
    conf = config.load_config(path)
    assert conf["seed"] == 7 and conf["segment"]["horizon"] == 3.0
    assert conf["segment"]["dt"] == config.defaults()["segment"]["dt"]


@pytest.mark.parametrize("text, needle", [("[segmnt]\nx = 1\n", "segmnt"),
                                          ("[fit]\nalpa = 0.5\n", "alpa"),
                                          ("[fit\n", "invalid TOML")])
def test_bad_config_is_a_usage_error_naming_the_key(tmp_path, text, needle):
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(UsageError, match=needle):
        config.load_config(path)


def test_inputs_are_relative_to_the_config_file_or_the_project(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[run]\ninputs = ["logs", "/abs/logs"]\n')
    assert resolve_inputs(config.load_config(path), None) == [str(tmp_path / "logs"),
                                                              "/abs/logs"]
    path.write_text("[fit]\ntime_limit = 1.0\n")  # no inputs: the bundled sample
    assert resolve_inputs(config.load_config(path), None) == [str(config.SAMPLE_DATA)]
    demo = resolve_inputs(config.load_config(config.SAMPLE_CONFIG), None)
    assert Path(demo[0]).resolve() == config.SAMPLE_DATA.resolve()
    assert resolve_inputs(config.load_config(path), ["x.csv"]) == ["x.csv"]
