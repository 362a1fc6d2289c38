"""Pipeline configuration: `configs/default.toml` is the one place for every default.

A user config (TOML) has the same sections; its values override the defaults, and command-line
flags override both. Unknown sections or keys are refused, so a typo never passes silently.
"""

from __future__ import annotations

import copy
import importlib.resources
import tomllib
from pathlib import Path
from typing import Any

from pipelines.errors import UsageError

#: The source checkout (or, once installed, site-packages): only for git provenance and tests.
PROJECT_ROOT = Path(__file__).resolve().parent.parent


def bundled(folder: str) -> Path:
    """The shipped folder `configs` or `sample_data`, wherever ers runs from.

    The repository keeps both at its top level; a wheel or a non-editable install carries them
    as package data under `pipelines/_bundled/` (pyproject.toml maps the folders there). The
    installed copy wins; a checkout or an editable install has none and uses its top level.
    Every path to a shipped file goes through here.
    """
    if folder not in ("configs", "sample_data"):
        raise ValueError(f"no bundled folder {folder!r}")
    installed = importlib.resources.files("pipelines") / "_bundled" / folder
    if installed.is_dir():
        # pip unpacks wheels, so package data is a real folder (zip imports are not supported)
        return Path(str(installed))
    return PROJECT_ROOT / folder


CONFIG_DIR = bundled("configs")
DEFAULT_CONFIG = CONFIG_DIR / "default.toml"
SAMPLE_CONFIG = CONFIG_DIR / "sample.toml"  # what `ers run` runs when given no config
SAMPLE_DATA = bundled("sample_data")
SOURCES_DIR = CONFIG_DIR / "sources"


def load_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file, turning syntax errors into a one-line `UsageError` naming the file."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise UsageError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{path}: invalid TOML: {exc}") from None


_DEFAULTS: dict[str, Any] | None = None


def defaults() -> dict[str, Any]:
    """The bundled defaults (a fresh copy each call, safe to mutate)."""
    global _DEFAULTS
    if _DEFAULTS is None:
        _DEFAULTS = load_toml(DEFAULT_CONFIG)
        # the default inputs are the shipped ones, whichever config later leaves them unset
        _DEFAULTS["run"]["inputs"] = [str(CONFIG_DIR.parent / p)
                                      for p in _DEFAULTS["run"]["inputs"]]
    return copy.deepcopy(_DEFAULTS)


def load_config(path: str | Path | None) -> dict[str, Any]:
    """Defaults overlaid with the user config at `path` (checked key by key)."""
    merged = defaults()
    if path is None:
        return merged
    user = load_toml(path)
    for key, value in user.items():
        if key not in merged:
            raise UsageError(f"{path}: unknown config key '{key}'; "
                             f"known: {', '.join(sorted(merged))}")
        if isinstance(merged[key], dict):
            if not isinstance(value, dict):
                raise UsageError(f"{path}: '{key}' must be a table ([{key}])")
            for sub, subval in value.items():
                if sub not in merged[key]:
                    raise UsageError(f"{path}: unknown key '{sub}' in [{key}]; known: "
                                     f"{', '.join(sorted(merged[key]))}")
                merged[key][sub] = subval
        else:
            merged[key] = value
    merged["_path"] = str(path)
    return merged
