"""Source mappings: a TOML file that says how a log's columns or MCAP topics become frames.

A mapping is data, never code: every key is checked against the schema below, unknown keys
are refused (a typo must not silently fall back to a default), and values are parsed into a
frozen `Mapping`. Presets live in `configs/sources/<name>.toml`; a user mapping may start from
one with `extends = "<preset>"` and override single keys. `docs/mappings.md` documents every key.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipelines import config
from pipelines.config import SOURCES_DIR
from pipelines.errors import UsageError
from pipelines.ingest._show import show

FORMATS = ("csv", "mcap")
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9, "ros": 1e-9, "frame": None}
LENGTH_UNITS = {"m": 1.0, "ft": 0.3048, "km": 1000.0, "mi": 1609.344}
SPEED_UNITS = {"m/s": 1.0, "ft/s": 0.3048, "km/h": 1 / 3.6, "mph": 0.44704}
ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
HEADING_CONVENTIONS = ("ccw_from_x", "cw_from_north")
BLINKER_ENCODINGS = ("string", "integer", "bitmask", "autoware")
LANE_NUMBERING = ("right_to_left", "left_to_right")
EGO_SELECT = ("column", "id", "topic", "all")
ROLES = ("ego", "objects", "signal")
MAX_EXTENDS = 32  # mappings chained by `extends`
MAX_LANES = 1000  # no road has more lanes; a lane number beyond this is an error, not a lane

#: fields a CSV column or an MCAP message path can feed
STATE_FIELDS = ("x", "y", "heading", "speed", "vx", "vy", "qx", "qy", "qz", "qw", "lane")
CSV_FIELDS = ("t", "agent_id", *STATE_FIELDS, "blinker")
ROLE_FIELDS = {
    "ego": ("t", *STATE_FIELDS, "blinker"),
    "objects": ("t", "agent_id", *STATE_FIELDS),
    "signal": ("t", "blinker"),
}
DEFAULT_BLINKER_VALUES = {"none": ("none", "off"), "left": ("left",), "right": ("right",)}
AUTOWARE_VALUES = {"none": ("1",), "left": ("2",), "right": ("3",), None: ("0",)}


@dataclass(frozen=True)
class Ref:
    """Where a per-log value (log id, driver id) comes from: `kind` is file, column, metadata,
    value or none; `arg` the column name, `record.key`, or the constant."""

    kind: str
    arg: str = ""


@dataclass(frozen=True)
class Topic:
    role: str
    topic: str
    fields: dict[str, str]
    list: str | None = None
    required: bool = True


@dataclass(frozen=True)
class Blinker:
    encoding: str = "string"
    values: dict[str | None, tuple[str, ...]] = field(default_factory=dict)
    left_bit: int = 1
    right_bit: int = 0
    unknown: str = "error"
    derive: bool = False
    lead_time: float = 3.0


@dataclass(frozen=True)
class Lane:
    numbering: str = "right_to_left"
    first: int = 0
    count: int = 0


@dataclass(frozen=True)
class Ego:
    select: str = "column"
    column: str = "is_ego"
    ids: tuple[str, ...] = ()
    agent_id: str = "ego"


@dataclass(frozen=True)
class Mapping:
    """A validated mapping; see docs/mappings.md for the meaning of every field."""

    name: str
    format: str
    description: str = ""
    fields: dict[str, str] = field(default_factory=dict)
    optional: frozenset[str] = frozenset()
    topics: dict[str, Topic] = field(default_factory=dict)
    time_unit: str = "s"
    rate_hz: float | None = None
    length_unit: str = "m"
    speed_unit: str = "m/s"
    angle_unit: str = "rad"
    heading_convention: str = "ccw_from_x"
    y_sign: float = 1.0
    blinker: Blinker = field(default_factory=Blinker)
    lane: Lane = field(default_factory=Lane)
    ego: Ego = field(default_factory=Ego)
    log_id: Ref = Ref("file")
    driver_id: Ref = Ref("none")
    accept_motion: bool = False
    origin: str = "<memory>"

    def has(self, name: str) -> bool:
        """Whether the source provides field `name` (in any topic, for MCAP)."""
        if self.format == "csv":
            return name in self.fields
        return any(name in t.fields for t in self.topics.values())

    def csv_columns(self) -> list[str]:
        """The CSV columns this mapping reads (field columns, ego and per-log columns)."""
        cols = list(self.fields.values())
        if self.ego.select == "column":
            cols.append(self.ego.column)
        for ref in (self.log_id, self.driver_id):
            if ref.kind == "column":
                cols.append(ref.arg)
        return list(dict.fromkeys(cols))


# ---------------------------------------------------------------------------------------------
# loading


def preset_names() -> list[str]:
    return sorted(p.stem for p in SOURCES_DIR.glob("*.toml"))


def load_mapping(name_or_path: str | Path) -> Mapping:
    """A preset by name (`sim-csv`) or a mapping TOML file, validated."""
    raw, origin = _load_raw(str(name_or_path), None, ())
    return parse_mapping(raw, origin)


def _locate(text: str, holder: Path | None) -> Path:
    """The file behind a mapping reference: a path (inside a mapping, `holder`, relative to
    that mapping's folder; on the command line, to the current one), else a preset name."""
    path = Path(text)
    if holder is not None and not path.is_absolute():
        path = holder.parent / path
    if path.is_file():
        return path
    preset = SOURCES_DIR / f"{text}.toml"
    if path.suffix != ".toml" and "/" not in text and preset.is_file():
        return preset
    what = (f"{holder}: extends = {show(text)} is neither a file (looked for {path}) nor a "
            f"preset" if holder is not None else
            f"mapping {show(text)} is neither a file nor a preset")
    raise UsageError(f"{what}; presets: {', '.join(preset_names())}")


def _load_raw(text: str, holder: Path | None, seen: tuple[str, ...]) -> tuple[dict, str]:
    path = _locate(text, holder)
    key = str(path.resolve())
    if key in seen:
        raise UsageError(f"{holder}: 'extends' loops back to {path}")
    if len(seen) >= MAX_EXTENDS:
        raise UsageError(f"{holder}: more than {MAX_EXTENDS} mappings chained by 'extends' "
                         f"(starting at {seen[0]})")
    raw = read_toml(path)
    base_name = raw.pop("extends", None)
    if base_name is not None:
        if not isinstance(base_name, str) or not base_name:
            raise UsageError(f"{path}: 'extends' must be a preset name or a mapping file, "
                             f"got {show(base_name)}")
        base, _ = _load_raw(base_name, path, seen + (key,))
        base.pop("name", None)
        raw = _merge(base, raw)
        raw.setdefault("name", path.stem)
    return raw, str(path)


def read_toml(path: Path) -> dict:
    """A mapping file parsed; unreadable, non-UTF-8 or invalid TOML is a one-line
    `UsageError` naming the file and where in it."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise UsageError(f"{path}: cannot read ({exc.strerror})") from None
    return config.parse_toml(data, path, "mapping")


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict) and key != "values":
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


class _Table:
    """Reads keys from one TOML table, remembering which were used, so leftovers are refused."""

    def __init__(self, data: Any, where: str, origin: str):
        if not isinstance(data, dict):
            raise UsageError(f"{origin}: {where} must be a table")
        self.data, self.where, self.origin = data, where, origin
        self.used: set[str] = set()

    def get(self, key: str, default: Any = None, *, kind: type | tuple = str,
            choices: Any = None) -> Any:
        self.used.add(key)
        if key not in self.data:
            return default
        value = self.data[key]
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            names = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
            raise UsageError(f"{self.origin}: {self.key(key)} must be {names}, got {show(value)}")
        if choices is not None and value not in choices:
            raise UsageError(f"{self.origin}: {self.key(key)} = {show(value)}; expected one of "
                             f"{', '.join(map(str, choices))}")
        return value

    def sub(self, key: str) -> _Table:
        self.used.add(key)
        where = key if not self.where else f"{self.where}.{key}"
        return _Table(self.data.get(key, {}), where, self.origin)

    def key(self, key: str) -> str:
        return f"'{key}'" if not self.where else f"'{key}' in [{self.where}]"

    def done(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            known = ", ".join(sorted(self.used))
            where = f" in [{self.where}]" if self.where else ""
            raise UsageError(f"{self.origin}: unknown mapping key {show(extra[0])}{where}; "
                             f"known: {known}")


def parse_mapping(raw: dict[str, Any], origin: str = "<memory>") -> Mapping:
    """Validate a parsed TOML mapping; every error is a `UsageError` naming file and key."""
    top = _Table(raw, "", origin)
    name = top.get("name", Path(origin).stem)
    fmt = top.get("format", choices=FORMATS)
    if fmt is None:
        raise UsageError(f"{origin}: 'format' is required (csv or mcap)")
    description = top.get("description", "")
    accept_motion = top.get("accept_motion", False, kind=bool)

    fields: dict[str, str] = {}
    topics: dict[str, Topic] = {}
    if fmt == "csv":
        fields = _fields(top.sub("fields"), CSV_FIELDS)
        for need in ("t", "x", "y"):
            if need not in fields:
                raise UsageError(f"{origin}: [fields] must map '{need}'")
    else:
        tt = top.sub("topics")
        for role in ROLES:
            if role in tt.data:
                topics[role] = _topic(tt.sub(role), role)
        tt.done()
        if "ego" not in topics and "objects" not in topics:
            raise UsageError(f"{origin}: [topics] needs an 'ego' or an 'objects' topic")
    optional = top.get("optional", [], kind=list)
    for item in optional:
        if item not in CSV_FIELDS:
            raise UsageError(f"{origin}: 'optional' lists {show(item)}, not a field; fields: "
                             f"{', '.join(CSV_FIELDS)}")

    time = top.sub("time")
    time_unit = time.get("unit", "s", choices=tuple(TIME_UNITS))
    rate = time.get("rate_hz", None, kind=float)
    if time_unit == "frame" and not rate:
        raise UsageError(f"{origin}: [time] unit = 'frame' needs rate_hz")
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        raise UsageError(f"{origin}: [time] rate_hz = {rate!r}; it must be a positive number "
                         f"of frames per second")
    time.done()

    units = top.sub("units")
    length = units.get("length", "m", choices=tuple(LENGTH_UNITS))
    speed = units.get("speed", "m/s", choices=tuple(SPEED_UNITS))
    angle = units.get("angle", "rad", choices=tuple(ANGLE_UNITS))
    convention = units.get("heading", "ccw_from_x", choices=HEADING_CONVENTIONS)
    y_sign = units.get("y_sign", 1, kind=int, choices=(1, -1))
    units.done()

    blinker = _blinker(top.sub("blinker"))
    if blinker.derive and _provides(fmt, fields, topics, "blinker"):
        raise UsageError(f"{origin}: [blinker] derive = true is for logs without a blinker; "
                         f"this mapping maps one")

    lt = top.sub("lane")
    lane = Lane(lt.get("numbering", "right_to_left", choices=LANE_NUMBERING),
                lt.get("first", 0, kind=int), lt.get("count", 0, kind=int))
    lt.done()
    if not 0 <= lane.count <= MAX_LANES:
        raise UsageError(f"{origin}: [lane] count = {lane.count}; expected 0 (count from the "
                         f"log) to {MAX_LANES} lanes")
    if abs(lane.first) > MAX_LANES:
        raise UsageError(f"{origin}: [lane] first = {lane.first}; expected a lane number "
                         f"within +-{MAX_LANES}")

    et = top.sub("ego")
    select = et.get("select", "topic" if fmt == "mcap" else "column", choices=EGO_SELECT)
    ids = et.get("ids", [], kind=list)
    ego = Ego(select, et.get("column", "is_ego"), tuple(str(i) for i in ids),
              et.get("agent_id", "ego"))
    et.done()
    if select == "topic" and "ego" not in topics:
        raise UsageError(f"{origin}: [ego] select = 'topic' needs [topics.ego]")
    if select == "column" and fmt == "mcap":
        raise UsageError(f"{origin}: [ego] select = 'column' is for CSV; use topic, id or all")
    if select == "id" and not ids:
        raise UsageError(f"{origin}: [ego] select = 'id' needs ids = [...]")

    lg = top.sub("log")
    log_id = _ref(lg, "log_id", "file", fmt)
    driver_id = _ref(lg, "driver_id", "none", fmt)
    lg.done()
    if log_id.kind == "none":
        raise UsageError(f"{origin}: [log] log_id cannot be 'none'")
    top.done()
    return Mapping(name=name, format=fmt, description=description, fields=fields,
                   optional=frozenset(optional), topics=topics, time_unit=time_unit,
                   rate_hz=rate, length_unit=length, speed_unit=speed, angle_unit=angle,
                   heading_convention=convention, y_sign=float(y_sign), blinker=blinker,
                   lane=lane, ego=ego, log_id=log_id, driver_id=driver_id,
                   accept_motion=accept_motion, origin=origin)


def _provides(fmt, fields, topics, name) -> bool:
    if fmt == "csv":
        return name in fields
    return any(name in t.fields for t in topics.values())


def _fields(table: _Table, allowed: tuple[str, ...]) -> dict[str, str]:
    out = {}
    for key in allowed:
        value = table.get(key)
        if value is not None:
            out[key] = value
    table.done()
    _check_quaternion(out, table)
    return out


def _check_quaternion(fields: dict[str, str], table: _Table) -> None:
    quat = [k for k in ("qx", "qy", "qz", "qw") if k in fields]
    if quat and len(quat) != 4:
        raise UsageError(f"{table.origin}: a quaternion needs all of qx, qy, qz, qw"
                         f"{' in [' + table.where + ']' if table.where else ''}")
    if quat and "heading" in fields:
        raise UsageError(f"{table.origin}: map either heading or a quaternion, not both")


def _topic(table: _Table, role: str) -> Topic:
    topic = table.get("topic")
    if not topic:
        raise UsageError(f"{table.origin}: [{table.where}] needs 'topic'")
    lst = table.get("list") if role == "objects" else None
    required = table.get("required", True, kind=bool)
    fields = {}
    for key in ROLE_FIELDS[role]:
        value = table.get(key)
        if value is not None:
            fields[key] = value
    table.done()
    _check_quaternion(fields, table)
    if "t" not in fields:
        raise UsageError(f"{table.origin}: [{table.where}] needs 't' (a field path, "
                         f"'@log_time' or '@publish_time')")
    need = {"ego": ("x", "y"), "objects": ("agent_id", "x", "y"), "signal": ("blinker",)}[role]
    for key in need:
        if key not in fields:
            raise UsageError(f"{table.origin}: [{table.where}] needs '{key}'")
    return Topic(role, topic, fields, lst, required)


def _blinker(table: _Table) -> Blinker:
    encoding = table.get("encoding", "string", choices=BLINKER_ENCODINGS)
    vt = table.sub("values")
    values: dict[str | None, tuple[str, ...]] = {}
    for state in ("none", "left", "right", "unknown"):
        got = vt.get(state, kind=list)
        if got is not None:
            values[None if state == "unknown" else state] = tuple(str(v).strip().lower()
                                                                  for v in got)
    vt.done()
    if not values:
        values = dict(AUTOWARE_VALUES if encoding == "autoware" else DEFAULT_BLINKER_VALUES)
    if encoding == "integer" and values is not None and "none" not in values:
        raise UsageError(f"{table.origin}: [blinker.values] must say which value means 'none'")
    out = Blinker(encoding, values, table.get("left_bit", 1, kind=int),
                  table.get("right_bit", 0, kind=int),
                  table.get("unknown", "error", choices=("error", "null")),
                  table.get("derive", False, kind=bool),
                  table.get("lead_time", 3.0, kind=float))
    table.done()
    if not (math.isfinite(out.lead_time) and out.lead_time >= 0):
        raise UsageError(f"{table.origin}: [blinker] lead_time must be a number >= 0 "
                         f"(seconds), got {out.lead_time!r}")
    for key in ("left_bit", "right_bit"):
        if not 0 <= getattr(out, key) <= 62:
            raise UsageError(f"{table.origin}: [blinker] {key} = {getattr(out, key)}; "
                             f"expected a bit number from 0 to 62")
    return out


def _ref(table: _Table, key: str, default: str, fmt: str) -> Ref:
    text = table.get(key, default)
    kind, _, arg = text.partition(":")
    kinds = {"file", "column", "metadata", "value", "none"}
    if key == "driver_id":
        kinds.add("agent")
    if kind not in kinds or (kind in ("column", "metadata", "value") and not arg) or \
            (kind in ("file", "none", "agent") and arg):
        extra = ", agent" if key == "driver_id" else ""
        raise UsageError(f"{table.origin}: {table.key(key)} = {show(text)}; expected file, "
                         f"none{extra}, column:NAME, metadata:RECORD.KEY or value:TEXT")
    if kind == "column" and fmt != "csv":
        raise UsageError(f"{table.origin}: {table.key(key)}: column: is for CSV mappings")
    if kind == "metadata" and (fmt != "mcap" or "." not in arg):
        raise UsageError(f"{table.origin}: {table.key(key)}: metadata:RECORD.KEY is for MCAP")
    return Ref(kind, arg)
