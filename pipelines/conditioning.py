"""Which tube a window belongs to, and in which coordinates the tube holds it (issue 16).

The paper's tube holds the window-frame trajectories of one mode as they are. On traffic with
start speeds from 8 to 42 m/s and changes to both sides that tube pools what it should tell
apart, so a set carries two choices (docs/conditioning.md):

* `condition`: `none` holds x as the window has it (the paper); `speed` holds x - v0 t, the
  displacement from the constant-speed path of the window start, so the tube says what the
  driver did beyond keeping the start speed. A window's predicted set is then v0 t plus the
  tube. The shift is a translation per window, so containment, cumulative error and the tube's
  size (and with it precision against R(v0) in the window frame) keep their definitions.
* `directions`: `pooled` fits one `lane_change` tube (the paper); `split` one per direction,
  `lane_change_left` and `lane_change_right`; `mirror` reflects right changes (y -> -y) onto
  left ones, fits one tube from both and reflects it back for right changes.

Fit, evaluate, the report and predict all go through this module, so a window is placed in
its tube the same way everywhere. Left is +y (the window frame's y points to the left).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from pipelines import contracts
from pipelines.errors import InputError, UsageError

CONDITIONS = ("none", "speed")
DIRECTIONS = ("pooled", "split", "mirror")
LANE_KEEP, LANE_CHANGE = contracts.MODES
LEFT, RIGHT = "lane_change_left", "lane_change_right"
#: what a driver does, as the sets of every `directions` choice can score it
INTENTS = (LANE_KEEP, LEFT, RIGHT)
#: sets columns naming the choices (sets written before them are `none` / `pooled`)
CONDITION_COLUMN = "condition"
DIRECTIONS_COLUMN = "directions"
DIRECTION_COLUMN = "direction"  # windows: `left` / `right` on lane_change windows


@dataclass(frozen=True)
class Conditioning:
    condition: str = "none"
    directions: str = "pooled"

    def __post_init__(self) -> None:
        if self.condition not in CONDITIONS:
            raise UsageError(f"unknown condition {self.condition!r}; expected one of "
                             f"{', '.join(CONDITIONS)}")
        if self.directions not in DIRECTIONS:
            raise UsageError(f"unknown directions {self.directions!r}; expected one of "
                             f"{', '.join(DIRECTIONS)}")

    @property
    def directed(self) -> bool:
        """Whether lane changes are told apart by direction (`split` or `mirror`)."""
        return self.directions != "pooled"

    @property
    def fitted_modes(self) -> tuple[str, ...]:
        """The `mode` values of the sets table: one tube is fitted per mode."""
        return (LANE_KEEP, LEFT, RIGHT) if self.directions == "split" else contracts.MODES

    @property
    def scored_modes(self) -> tuple[str, ...]:
        """The modes a window is scored against once mirrored tubes are reflected back
        (`scoring_sets`): per direction unless pooled."""
        return INTENTS if self.directed else contracts.MODES

    def scored_mode(self, intent: np.ndarray) -> np.ndarray:
        """The scored mode of each intent (`intents`; pooled sets forget the direction)."""
        intent = np.asarray(intent, dtype=object)
        if self.directed:
            return intent
        return np.where(intent == LANE_KEEP, LANE_KEEP, LANE_CHANGE).astype(object)

    def fitted_mode(self, scored: str) -> str:
        """The fitted mode behind a scored one (a mirrored left or right tube: `lane_change`)."""
        if self.directions == "mirror" and scored in (LEFT, RIGHT):
            return LANE_CHANGE
        return scored

    def reflected(self, scored: str) -> bool:
        """Whether a scored tube is its fitted tube reflected (y -> -y)."""
        return self.directions == "mirror" and scored == RIGHT

    def columns(self) -> dict[str, str]:
        """The set columns that record these choices."""
        return {CONDITION_COLUMN: self.condition, DIRECTIONS_COLUMN: self.directions}

    # -- coordinates -----------------------------------------------------------------------

    def offset(self, v0: np.ndarray, steps: int, dt: float) -> np.ndarray:
        """(n, steps) x-offset of each window's tube from its window frame: v0 t or 0."""
        v0 = np.asarray(v0, dtype=np.float64)
        if self.condition == "none":
            return np.zeros((v0.shape[0], steps))
        return v0[:, None] * (np.arange(steps) * dt)[None, :]

    def to_tube(self, X: np.ndarray, v0: np.ndarray, dt: float) -> np.ndarray:
        """Window-frame trajectories (n, T+1, 2) in the scored tubes' coordinates (a copy)."""
        out = np.array(X, dtype=np.float64, copy=True)
        if self.condition != "none":
            out[:, :, 0] -= self.offset(v0, X.shape[1], dt)
        return out

    def fitting(self, windows: pl.DataFrame, source: str = "<windows>") -> pl.DataFrame:
        """`windows` as the solver sees them: `mode` the fitted mode, x (and, for mirrored
        right changes, y) in tube coordinates. Rows keep their order and every other column."""
        intent = intents(windows, directed=self.directed, source=source)
        mode = self.scored_mode(intent)
        mirrored = np.zeros(windows.height, dtype=bool)
        if self.directions == "mirror":
            mirrored = intent == RIGHT
            mode = np.where(mirrored, LANE_CHANGE, np.where(intent == LEFT, LANE_CHANGE, mode))
        out = windows.with_columns(pl.Series("mode", mode.astype(str), dtype=pl.String))
        shift = self.condition != "none"
        if not (shift or mirrored.any()):
            return out
        exprs = []
        if shift:  # x[i] - v0 * i * dt, element-wise over each window's list
            t = pl.int_ranges(0, pl.col("x").list.len()).cast(pl.List(pl.Float64))
            exprs.append((pl.col("x") - pl.col("v0") * pl.col("dt") * t).alias("x"))
        if mirrored.any():
            flip = pl.Series("_mirror", mirrored)
            exprs.append(pl.when(flip).then(pl.col("y").list.eval(0.0 - pl.element()))
                         .otherwise(pl.col("y")).alias("y"))
        return out.with_columns(exprs)

    def scoring_sets(self, sets: pl.DataFrame) -> pl.DataFrame:
        """`sets` with one row per scored mode and alpha: a mirrored lane_change tube becomes
        its left tube as fitted and its right tube reflected (y bounds negated and swapped)."""
        if self.directions != "mirror":
            return sets
        change = sets.filter(pl.col("mode") == LANE_CHANGE)
        left = change.with_columns(pl.lit(LEFT).alias("mode"))
        right = change.with_columns(
            pl.lit(RIGHT).alias("mode"),
            pl.col("upper_y").list.eval(0.0 - pl.element()).alias("lower_y"),
            pl.col("lower_y").list.eval(0.0 - pl.element()).alias("upper_y"))
        return pl.concat([sets.filter(pl.col("mode") != LANE_CHANGE), left, right],
                         how="vertical_relaxed")

    def place(self, lower_x: np.ndarray, upper_x: np.ndarray, v0: np.ndarray, dt: float
              ) -> tuple[np.ndarray, np.ndarray]:
        """The x bounds (T+1,) of a scored tube in the frames of windows starting at `v0`:
        (n, T+1) each. y bounds need no placing."""
        off = self.offset(v0, np.asarray(lower_x).shape[0], dt)
        return np.asarray(lower_x)[None, :] + off, np.asarray(upper_x)[None, :] + off


def base_mode(mode: str) -> str:
    """The labelled mode (`lane_keep` / `lane_change`, the rows of the paper's table) of a
    fitted or scored mode."""
    return LANE_KEEP if mode == LANE_KEEP else LANE_CHANGE


def intents(windows: pl.DataFrame, *, directed: bool = True, source: str = "<windows>"
            ) -> np.ndarray:
    """Each window's intent from its labelled mode and direction: `lane_keep`,
    `lane_change_left`, `lane_change_right`, or `lane_change` where the direction is unknown
    (an error when `directed`: such sets need every lane change's direction)."""
    mode = windows.get_column("mode").to_numpy().astype(object)
    if DIRECTION_COLUMN in windows.columns:
        direction = windows.get_column(DIRECTION_COLUMN).to_numpy().astype(object)
    else:
        direction = np.full(windows.height, None, dtype=object)
    out = mode.copy()
    change = mode == LANE_CHANGE
    out[change & (direction == "left")] = LEFT
    out[change & (direction == "right")] = RIGHT
    if directed:
        unknown = np.flatnonzero(out == LANE_CHANGE)
        if unknown.size:
            row = int(unknown[0])
            what = ("has no direction column (written before it existed: segment again)"
                    if DIRECTION_COLUMN not in windows.columns else
                    f"gives no direction for {unknown.size} lane_change window(s)")
            raise InputError(f"the windows table {what}; directions = \"split\" or \"mirror\" "
                             f"need one, \"pooled\" does not", file=source, row=row,
                             column=DIRECTION_COLUMN)
    return out


def of_sets(sets: pl.DataFrame, source: str = "<sets>") -> Conditioning:
    """The choices a sets table was fitted with (one for the whole table)."""
    values = []
    for column, default in ((CONDITION_COLUMN, "none"), (DIRECTIONS_COLUMN, "pooled")):
        if column not in sets.columns:
            values.append(default)
            continue
        found = sets.get_column(column).fill_null(default).unique().sort().to_list()
        if len(found) != 1:
            raise InputError(f"sets mix {column} values {found}; fit one choice per sets "
                             f"table", file=source, column=column)
        values.append(found[0])
    try:
        return Conditioning(*values)
    except UsageError as e:
        raise InputError(str(e), file=source, column=CONDITION_COLUMN) from None
