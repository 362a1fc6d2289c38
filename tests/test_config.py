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


@pytest.mark.parametrize("text, message", [
    ('[fit]\ntime_limit = "five"\n', "[fit] time_limit: 'five' is not a number > 0"),
    ("[fit]\nalphas = 0.9\n", "[fit] alphas: 0.9 is not a list of numbers in (0, 1]"),
    ("[fit]\nalphas = [0.9, 1.5]\n", "[fit] alphas[1]: 1.5 is not a number in (0, 1]"),
    ("[fit]\nalphas = []\n", "[fit] alphas: [] is not a list of numbers in (0, 1]"),
    ("[simulate]\nsubjects = -3\n", "[simulate] subjects: -3 is not an integer >= 1"),
    ("[evaluate]\nbaseline_draws = -1\n",
     "[evaluate] baseline_draws: -1 is not an integer >= 0"),
    ("jobs = 0\n", "jobs: 0 is not an integer >= 1"),
    ("seed = 1.5\n", "seed: 1.5 is not an integer >= 0"),
    ("[simulate]\ninterleave = 1\n", "[simulate] interleave: 1 is not true or false"),
    ('[train]\nclassifier = "svn"\n',
     "[train] classifier: 'svn' is not one of svm, logreg, gbm, auto"),
    ('[simulate]\nformats = ["csv", "bag"]\n',
     "[simulate] formats[1]: 'bag' is not one of csv, mcap"),
    ("[fit]\nweights = [1]\n", "[fit] weights: [1] is not 2 numbers > 0"),
    ("[fit]\nmip_gap = nan\n", "[fit] mip_gap: nan is not a number >= 0"),
    ("[segment]\nhorizon = { a = 1 }\n", "[segment] horizon: a table is not a number > 0"),
    ('[run]\ninputs = "logs"\n', "[run] inputs: 'logs' is not a list of strings"),
    ("[bench.quick]\nrepeats = -1\n", "[bench.quick] repeats: -1 is not an integer >= 1"),
    ("[bench.quick]\nrepats = 1\n", "unknown key 'repats' in [bench.quick]"),
    ("fit = 1\n", "'fit' must be a table ([fit])"),
])
def test_a_wrongly_typed_value_names_file_section_and_key(tmp_path, text, message):
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(UsageError) as err:
        config.load_config(path)
    assert str(err.value).startswith(f"{path}: {message}")


def test_integers_stand_for_floats_and_a_number_for_a_list_of_draws(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[fit]\ntime_limit = 5\nalphas = [1, 0.5]\n[bench]\nsigma_draws = 40\n"
                    "[ingest]\nstream_mb = 0.01\n")
    conf = config.load_config(path)
    assert conf["ingest"]["stream_mb"] == 0.01  # sizes in MB are real numbers
    assert conf["fit"]["time_limit"] == 5.0 and isinstance(conf["fit"]["time_limit"], float)
    assert conf["fit"]["alphas"] == [1.0, 0.5] and conf["bench"]["sigma_draws"] == 40


def test_the_defaults_and_the_sample_pass_their_own_checks(tmp_path):
    path = tmp_path / "all.toml"
    path.write_text(config.DEFAULT_CONFIG.read_text())
    assert config.load_config(path)["fit"] == config.defaults()["fit"]
    assert config.load_config(config.SAMPLE_CONFIG)["fit"]["time_limit"] == 5.0


def test_a_bad_config_value_through_the_cli_is_one_line_and_exit_2(tmp_path, ers):
    path = tmp_path / "c.toml"
    path.write_text('[fit]\ntime_limit = "five"\n')
    proc = ers("run", path, "-o", tmp_path / "out", expect=2)
    assert proc.stderr.decode().splitlines() == [
        f"ers: error: {path}: [fit] time_limit: 'five' is not a number > 0"]
    assert not (tmp_path / "out").exists()
