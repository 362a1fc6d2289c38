"""What a wheel ships: every code package, every config and sample file, found where installed.

Building a wheel is slow, so CI (.ci/run) builds and runs one; these tests check the
packaging declarations against the tree and the installed-layout lookup without building.
"""

from __future__ import annotations

import fnmatch
import shutil
import subprocess
import sys
import tomllib

import pytest

from conftest import ROOT
from pipelines import config

SETUPTOOLS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def _folder(package: str):
    """The source folder setuptools reads `package` from (its package-dir mapping)."""
    mapping = SETUPTOOLS.get("package-dir", {})
    parts = package.split(".")
    for i in range(len(parts), 0, -1):
        head = ".".join(parts[:i])
        if head in mapping:
            return ROOT / mapping[head] / "/".join(parts[i:])
    return ROOT / "/".join(parts)


def test_every_code_package_is_listed():
    on_disk = {str(p.parent.relative_to(ROOT)).replace("/", ".")
               for top in ("pipelines", "ers_cli") for p in (ROOT / top).rglob("__init__.py")}
    listed = {p for p in SETUPTOOLS["packages"] if not p.startswith("pipelines._bundled")}
    assert on_disk == listed


@pytest.mark.parametrize("top", ["configs", "sample_data"])
def test_every_shipped_file_is_package_data(top):
    declared = {pkg: globs for pkg, globs in SETUPTOOLS["package-data"].items()
                if pkg.startswith(f"pipelines._bundled.{top}")}
    shipped = set()
    for pkg, globs in declared.items():
        folder = _folder(pkg)
        shipped |= {p for p in folder.iterdir()
                    if p.is_file() and any(fnmatch.fnmatch(p.name, g) for g in globs)}
    tracked = {ROOT / line for line in subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", top], capture_output=True, text=True,
        check=True).stdout.split()}
    assert tracked and tracked <= shipped


def test_a_checkout_reads_its_top_level_folders():
    assert config.bundled("configs") == ROOT / "configs"
    assert config.SAMPLE_DATA == ROOT / "sample_data"
    assert config.SAMPLE_CONFIG.is_file() and config.SOURCES_DIR.is_dir()
    with pytest.raises(ValueError):
        config.bundled("docs")


def test_an_installed_layout_reads_the_package_data(tmp_path):
    """The code as a wheel lays it out: pipelines/ with _bundled/{configs,sample_data} inside,
    run from a folder that has no configs/ of its own."""
    site = tmp_path / "site"
    shutil.copytree(ROOT / "pipelines", site / "pipelines",
                    ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "configs", site / "pipelines/_bundled/configs")
    (site / "pipelines/_bundled/sample_data").mkdir()
    default = site / "pipelines/_bundled/configs/default.toml"
    default.write_text(default.read_text().replace("seed = 0 ", "seed = 41 ", 1))
    code = ("from pipelines import config; from pipelines.ingest.mapping import load_mapping; "
            "from pipelines.run import resolve_inputs; "
            "print(config.defaults()['seed']); print(config.SAMPLE_DATA); "
            "print(resolve_inputs(config.load_config(config.SAMPLE_CONFIG), None)[0]); "
            "print(load_mapping('sim-csv').name)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, check=True, env={"PYTHONPATH": str(site)}).stdout.split()
    assert out[0] == "41"
    bundled = site / "pipelines/_bundled"
    assert out[1] == str(bundled / "sample_data")
    assert (tmp_path / out[2]).resolve() == (bundled / "sample_data").resolve()
    assert out[3] == "sim-csv"
