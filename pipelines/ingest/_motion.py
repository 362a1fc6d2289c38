"""Is the mapped heading and speed the motion the positions show? A check on a sample.

A wrong convention or unit passes every per-row check: a compass heading in degrees read as
radians counter-clockwise from +x, speeds in km/h read as m/s, positions in feet read as
metres. Each shows as a disagreement between the mapped value and the one implied by the
agent's consecutive positions. Positions are compared about `MAX_STEP_S` apart (a
span of rows from the log's time step), so position noise stays small beside the distance
travelled. On moving rows (implied speed of at least `MOVING` m/s over the span), the median
angle between the mapped heading (at the middle of the span) and the direction of travel must
stay within `HEADING_DEG`, and the median ratio of mapped to implied speed within
`SPEED_RATIO`; else ingest stops with the figure and the mapping keys
to check (or accepts it when told). Only values the source gives are checked (a heading or
speed derived from motion agrees by construction), on the first `SAMPLE_ROWS` rows in
(agent, t) order, so whole and chunked ingest check the same rows at a bounded cost.
"""

from __future__ import annotations

import math

import polars as pl

from pipelines.errors import InputError
from pipelines.ingest._show import show
from pipelines.ingest.mapping import Mapping

SAMPLE_ROWS = 200_000
MOVING = 2.0  # m/s implied by the positions
MAX_STEP_S = 1.0
MIN_ROWS = 10  # moving rows needed before anything is concluded
HEADING_DEG = 30.0
SPEED_RATIO = (0.7, 1.4)
_HINTS = ((0.3048, "positions in feet read as metres, or speed in m/s read as ft/s"),
          (1 / 0.3048, "speed in ft/s read as m/s, or positions in metres read as feet"),
          (3.6, "speed in km/h read as m/s"), (1 / 3.6, "speed in m/s read as km/h"),
          (1 / 0.44704, "speed in mph read as m/s"), (0.44704, "speed in m/s read as mph"))
_COLUMNS = ["agent_id", "t", "x", "y", "heading", "speed"]
ACCEPT = ("accept it as is with accept_motion = true (in the mapping, or [ingest] in the "
          "config) or --accept-motion")


class MotionCheck:
    """Collects the moving rows of finished frames tables (agents whole, in agent order)
    and gives the verdict once the log is read."""

    def __init__(self, given_heading: bool, given_speed: bool):
        self.heading, self.speed = given_heading, given_speed
        self.parts: list[pl.DataFrame] = []
        self.rows = 0

    def add(self, df: pl.DataFrame) -> None:
        """Keep the rows of `df` (finished frames, after those added before) up to the
        sample size; they are judged together in `verdict`, so the sample is the same
        whether a log comes whole or in buckets and pieces."""
        if not (self.heading or self.speed) or self.rows >= SAMPLE_ROWS or not df.height:
            return
        part = df.slice(0, SAMPLE_ROWS - self.rows).select(_COLUMNS)
        self.rows += part.height
        self.parts.append(part)

    def verdict(self, label: str, mapping: Mapping) -> InputError | None:
        """The error for a disagreeing heading (checked first) or speed, or None."""
        if not self.parts:
            return None
        df = pl.concat(self.parts)
        k = _span(df)
        h = k // 2
        a, t, x, y = (pl.col(c) for c in ("agent_id", "t", "x", "y"))
        dt = t.shift(-k) - t
        dx, dy = x.shift(-k) - x, y.shift(-k) - y
        implied = (dx.pow(2) + dy.pow(2)).sqrt() / dt
        moving = ((a == a.shift(-k)) & (dt > 0) & (dt <= MAX_STEP_S * 2)
                  & (implied >= MOVING))
        turn = pl.arctan2(dy, dx) - pl.col("heading").shift(-h)
        off = (math.pi - (math.pi - turn) % (2 * math.pi)).abs().degrees()
        ratio = (pl.col("speed") + pl.col("speed").shift(-k)) / 2 / implied
        rows = (df.select(a, off.alias("off"), ratio.alias("ratio"), moving.alias("moving"))
                .filter(pl.col("moving")).drop("moving"))
        if rows.height < MIN_ROWS:
            return None
        if self.heading:
            exc = self._judge(rows, "off", label, lambda m: m > HEADING_DEG, mapping)
            if exc is not None:
                return exc
        if self.speed:
            low, high = SPEED_RATIO
            return self._judge(rows, "ratio", label, lambda m: (m < low) | (m > high), mapping)
        return None

    @staticmethod
    def _judge(rows: pl.DataFrame, col: str, label: str, bad, mapping: Mapping
               ) -> InputError | None:
        median = rows.get_column(col).median()
        if median is None or not bad(median):  # `bad` takes a float or an expression
            return None
        agents = (rows.group_by("agent_id", maintain_order=True)
                  .agg(pl.col(col).median().alias("m"), pl.len().alias("n"))
                  .sort("n", descending=True, maintain_order=True))
        worst = agents.filter(bad(pl.col("m")))
        agent, figure, n = (worst if worst.height else agents).row(0)
        where = f"{rows.height} moving rows; agent {show(agent)}: {_fmt(col, figure)} over {n}"
        if col == "off":
            return InputError(
                f"the mapped heading differs from the direction of travel by a median "
                f"{median:.0f} deg ({where}); check [units] heading (now "
                f"{mapping.heading_convention!r}; compass headings are 'cw_from_north'), "
                f"angle (now {mapping.angle_unit!r}) and y_sign, and the mapped heading "
                f"field; or {ACCEPT}", file=label, column="heading")
        factor, text = min(_HINTS, key=lambda h: abs(math.log(max(median, 1e-12) / h[0])))
        hint = f" ({text}?)" if abs(math.log(max(median, 1e-12) / factor)) < 0.05 else ""
        return InputError(
            f"the mapped speed is a median {median:.3g} x the speed implied by the positions"
            f"{hint} ({where}); check [units] speed (now {mapping.speed_unit!r}), length "
            f"(now {mapping.length_unit!r}) and [time] unit (now {mapping.time_unit!r}); or "
            f"{ACCEPT}", file=label, column="speed")


def _span(df: pl.DataFrame) -> int:
    """Rows to step over so that two compared positions lie about `MAX_STEP_S` apart
    (from the median time step of the first rows), so that position noise (GPS, a tracker)
    is small beside the distance travelled; between 1 and 50 rows."""
    head = df.slice(0, 1000)
    steps = head.select(pl.when(pl.col("agent_id") == pl.col("agent_id").shift(1))
                        .then(pl.col("t").diff())).to_series().drop_nulls()
    steps = steps.filter(steps > 0)
    if not steps.len():
        return 1
    return int(min(50, max(1, round(MAX_STEP_S / steps.median()))))


def _fmt(col: str, figure: float) -> str:
    return f"{figure:.0f} deg" if col == "off" else f"{figure:.3g} x"
