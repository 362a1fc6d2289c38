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

from pipelines import contracts
from pipelines.conditioning import CONDITION_CHOICES, DIRECTIONS_CHOICES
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
        data = path.read_bytes()
    except FileNotFoundError:
        raise UsageError(f"{path}: no such config file") from None
    except OSError as exc:
        raise UsageError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return parse_toml(data, path)


def parse_toml(data: bytes, path: str | Path, what: str = "config") -> dict[str, Any]:
    """TOML bytes parsed; bytes that are not UTF-8 or not TOML are a one-line `UsageError`
    naming the file and the byte offset or line (tomllib says "at end of document" for a
    file cut inside a value: that is its last line)."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UsageError(f"{path}: byte offset {exc.start}: not UTF-8 text "
                         f"({data[exc.start:exc.start + 4]!r}); a {what} is a UTF-8 TOML "
                         f"file") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        reason = str(exc).splitlines()[0][:300] if str(exc) else "syntax error"
        reason = reason.replace("(at end of document)",
                                f"(at line {text.count(chr(10)) + 1}, the end of the file)")
        raise UsageError(f"{path}: invalid TOML: {reason!s}".encode("ascii", "backslashreplace")
                         .decode("ascii")) from None
    except RecursionError:
        raise UsageError(f"{path}: invalid TOML: nested too deeply") from None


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
    """Defaults overlaid with the user config at `path`, checked key by key.

    Unknown sections and keys are refused; each value must have its default's type (an integer
    stands for a float, never the reverse) and lie in the key's range (`_RANGES`, `_CHOICES`;
    every other number is >= 0). A violation is a `UsageError` naming the file, section and key.
    """
    merged = defaults()
    if path is None:
        return merged
    user = load_toml(path)
    _overlay(merged, user, str(path), ())
    merged["_path"] = str(path)
    return merged


def _overlay(base: dict[str, Any], user: dict[str, Any], path: str,
             where: tuple[str, ...]) -> None:
    section = f" in [{'.'.join(where)}]" if where else ""
    for key, value in user.items():
        if key not in base:
            raise UsageError(f"{path}: unknown key '{key}'{section}; known: "
                             f"{', '.join(k for k in sorted(base) if not k.startswith('_'))}")
        if isinstance(base[key], dict):
            if not isinstance(value, dict):
                raise UsageError(f"{path}: '{key}' must be a table ([{'.'.join(where + (key,))}])")
            _overlay(base[key], value, path, where + (key,))
        else:
            base[key] = _checked(value, base[key], key, f"{path}: {_name(where, key)}")


def _name(where: tuple[str, ...], key: str) -> str:
    return f"[{'.'.join(where)}] {key}" if where else key


# Ranges beyond "a number >= 0", by key name in whichever section it appears:
# (low, low_open, high, high_open); None = unbounded.
_FRACTION = (0.0, True, 1.0, False)      # (0, 1]: alphas, kept fractions
_OPEN_FRACTION = (0.0, True, 1.0, True)  # (0, 1)
_POSITIVE = (0.0, True, None, False)
_AT_LEAST_1 = (1, False, None, False)
_RANGES: dict[str, tuple] = {
    **dict.fromkeys(["alphas", "tube_alphas", "distribution_alphas", "extended_alphas",
                     "nested_alphas"], _FRACTION),
    **dict.fromkeys(["test_fraction", "calibration_fraction", "beta"], _OPEN_FRACTION),
    **dict.fromkeys(["time_limit", "horizon", "dt", "stride", "max_gap", "neighbour_radius",
                     "settle_offset", "settle_lateral_speed", "ttc_cap", "headway_cap",
                     "lateral_acceleration", "chunk_mb", "weights", "traffic_duration_s",
                     "detector_false_alarm_budget",
                     "traffic_length_m", "max_decompressed_mb"], _POSITIVE),
    **dict.fromkeys(["jobs", "subjects", "lane_changes", "sessions", "chunk_rows",
                     "bucket_rows", "max_train_samples", "max_tuning_steps", "max_trajectories",
                     "detector_max_samples",
                     "static_trajectories",
                     "repeats", "distribution_n", "sigma_sizes", "sigma_draws", "timing_n",
                     "timing_k", "timing_steps", "extended_n", "nested_n", "max_combinations",
                     "traffic_logs", "traffic_vehicles"],
                    _AT_LEAST_1),
    "cv_folds": (2, False, None, False),
    "detector_refractory": (0.0, False, None, False),
    "rate_hz": (1.0, False, 100.0, False),
    "mode_set_miss": (0.0, True, 0.5, True),
    "traffic_lanes": (2, False, 3, False),
}
#: `[train] boundary`: how `ers train` places the window threshold (docs/intent.md)
BOUNDARIES = ("balanced", "equal_error", "accuracy")
#: string settings with a fixed set of values (a list setting: each element)
_CHOICES: dict[str, tuple[str, ...]] = {
    "condition": CONDITION_CHOICES,
    "directions": DIRECTIONS_CHOICES,
    "executor": ("local", "dask"),
    "formats": ("csv", "mcap"),
    "format": ("auto", "csv", "mcap"),
    "on_error": ("fail", "skip"),
    "prefer": ("csv", "mcap"),
    "split_by": ("driver", "log"),
    "classifier": ("svm", "logreg", "gbm", "auto"),
    "method": ("exact", "nested", "greedy", "paper-milp", "leave-k-out"),
    "calibrate": (*contracts.CALIBRATIONS, "both"),
    "calibration": contracts.CALIBRATIONS,
    "calibration_unit": contracts.CALIBRATION_UNITS,
    "split": ("train", "test"),
    "scenario": ("ego", "traffic"),
    "traffic_formats": ("sim-csv", "ngsim", "highd"),
    "aborted": ("exclude", "lane_change"),
    "frame": ("auto", "road", "heading"),
    "boundary": BOUNDARIES,
    "detector": ("window", "steps", "auto"),
    "detector_classifier": ("svm", "logreg", "gbm", "same"),
}
#: sizes in MB are real numbers even where the default is a whole one (`stream_mb = 0.01`)
_REAL_SUFFIX = "_mb"
#: list settings that may also be given as one number (`sigma_draws = 500`: every size)
_SCALAR_OR_LIST = {"sigma_draws"}
_FIXED_LENGTH = {"weights": 2}


def _checked(value: Any, default: Any, key: str, where: str) -> Any:
    """`value` converted to the default's type, or a `UsageError` saying what was expected."""
    if isinstance(default, list):
        if key in _SCALAR_OR_LIST and not isinstance(value, list):
            return _checked_scalar(value, default[0], key, where)
        items = _describe(default[0], key, plural=True) if default else "values"
        if not isinstance(value, list) or not value:
            raise UsageError(f"{where}: {_show(value)} is not a list of {items}")
        if key in _FIXED_LENGTH and len(value) != _FIXED_LENGTH[key]:
            raise UsageError(f"{where}: {_show(value)} is not {_FIXED_LENGTH[key]} {items}")
        return [_checked_scalar(v, default[0], key, f"{where}[{i}]") if default else v
                for i, v in enumerate(value)]
    return _checked_scalar(value, default, key, where)


def _checked_scalar(value: Any, default: Any, key: str, where: str) -> Any:
    if key.endswith(_REAL_SUFFIX) and isinstance(default, int) and not isinstance(default, bool):
        default = float(default)
    wrong = UsageError(f"{where}: {_show(value)} is not {_describe(default, key)}")
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise wrong
        return value
    if isinstance(default, int | float):
        if isinstance(value, bool) or not isinstance(value, int | float) or \
                (isinstance(default, int) and not isinstance(value, int)) or \
                not in_range(value, range_of(key)):
            raise wrong
        return float(value) if isinstance(default, float) else value
    if isinstance(default, str):
        if not isinstance(value, str) or (key in _CHOICES and value not in _CHOICES[key]):
            raise wrong
        return value
    return value


def range_of(key: str) -> tuple:
    """(low, low_open, high, high_open) of a numeric setting; None = unbounded."""
    return _RANGES.get(key, (0, False, None, False))


def in_range(value: float, bounds: tuple) -> bool:
    low, low_open, high, high_open = bounds
    if value != value:  # NaN
        return False
    if low is not None and (value < low or (low_open and value == low)):
        return False
    return high is None or not (value > high or (high_open and value == high))


def number_words(integer: bool, bounds: tuple, plural: bool = False) -> str:
    """'a number in (0, 1]', 'an integer >= 1', 'numbers > 0' (the CLI says the same)."""
    kind = ("integers" if plural else "an integer") if integer else \
        ("numbers" if plural else "a number")
    low, low_open, high, high_open = bounds
    if low is None and high is None:
        return kind
    if high is None:
        return f"{kind} {'>' if low_open else '>='} {low:g}"
    if low is None:
        return f"{kind} {'<' if high_open else '<='} {high:g}"
    return f"{kind} in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"


def _describe(default: Any, key: str, plural: bool = False) -> str:
    """What a setting accepts, in words: 'a number in (0, 1]', 'one of: svm, logreg'."""
    if isinstance(default, bool):
        return "true or false" if not plural else "booleans"
    if isinstance(default, int | float):
        return number_words(isinstance(default, int), range_of(key), plural)
    if isinstance(default, str) and key in _CHOICES:
        return f"{'values' if plural else 'one'} of {', '.join(_CHOICES[key])}"
    if isinstance(default, str):
        return "strings" if plural else "a string"
    return type(default).__name__


def _show(value: Any) -> str:
    """A TOML value as the user wrote it, roughly: strings quoted, lists in brackets."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    return str(value)
