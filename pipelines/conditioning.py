"""Which tube a window belongs to, and in which coordinates the tube holds it (issue 16).

The paper's tube holds the window-frame trajectories of one mode as they are. On traffic with
start speeds from 8 to 42 m/s and changes to both sides that tube pools what it should tell
apart, so a set carries two choices (docs/conditioning.md):

* `condition`: `none` holds x as the window has it (the paper); `speed` holds x - v0 t, the
  displacement from the constant-speed path of the window start, so the tube says what the
  driver did beyond keeping the start speed. A window's predicted set is then v0 t plus the
  tube. `scene` also subtracts what the scene at the window start predicts of that
  displacement (a ridge fit, per step, on the ego's acceleration and its lead vehicle:
  `Nominal`), so the tube holds only what the scene does not explain: a driver
  closing on a slower lead brakes, and the tube need not be wide enough for every window to
  brake. Each shift is a translation per window, so containment, cumulative error and the
  tube's size (and with it precision against R(v0) in the window frame) keep their
  definitions.
* `directions`: `pooled` fits one `lane_change` tube (the paper); `split` one per direction,
  `lane_change_left` and `lane_change_right`; `mirror` reflects right changes (y -> -y) onto
  left ones, fits one tube from both and reflects it back for right changes.

Fit, evaluate, the report and predict all go through this module, so a window is placed in
its tube the same way everywhere. Left is +y (the window frame's y points to the left).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import polars as pl

from pipelines import contracts
from pipelines.errors import InputError, UsageError

CONDITIONS = ("none", "speed", "scene")
DIRECTIONS = ("pooled", "split", "mirror")
#: `auto` (the defaults of `ers fit`): `mirror` where every lane change has a direction, and
#: `scene` where the windows carry the scene features and its nominal earns its place
#: (`resolve_condition`; else `speed`)
AUTO = "auto"
DIRECTIONS_CHOICES = (AUTO, *DIRECTIONS)
CONDITION_CHOICES = (AUTO, *CONDITIONS)
LANE_KEEP, LANE_CHANGE = contracts.MODES
LEFT, RIGHT = "lane_change_left", "lane_change_right"
#: what a driver does, as the sets of every `directions` choice can score it
INTENTS = (LANE_KEEP, LEFT, RIGHT)
#: sets columns naming the choices (sets written before them are `none` / `pooled`)
CONDITION_COLUMN = "condition"
DIRECTIONS_COLUMN = "directions"
DIRECTION_COLUMN = "direction"  # windows: `left` / `right` on lane_change windows
#: sets columns of a `scene` nominal (the same on every row): its feature names, and its
#: coefficients flattened step-major, (steps, 1 + features) with the intercept first
SCENE_FEATURES_COLUMN = "scene_features"
SCENE_COEF_COLUMN = "scene_coef"
#: sets columns of the nominal's lateral part: its feature names, and its slopes flattened
#: step-major, (steps, features), no intercept (sets written before session 15 have none)
SCENE_LATERAL_COLUMN = "scene_lateral_features"
SCENE_COEF_Y_COLUMN = "scene_coef_y"
#: what the `scene` nominal's lateral part reads: where in its lane a window starts. A driver
#: keeps to a lane centre or changes to the next one, so the y displacement ends near minus
#: the start's offset from its lane centre (on the default dataset's training windows, slope
#: -0.99 for lane changes, -0.88 for lane keeping at 5 s). No intercept, so the part turns
#: with a mirrored window (offset and y change sign together): one lateral nominal for every
#: mode, and the tubes stay boxes (docs/benchmarks-conditioning.md, "Session 15").
SCENE_LATERAL_FEATURES = ("f_lane_offset",)
#: what the `scene` nominal reads at the window start (all causal, pipelines/features.py): the
#: ego's acceleration and its lead vehicle, which is what any driver answers. The ego's own
#: speed shrank the subjects' tubes further, but its slope encodes the fitted drivers' desired
#: speeds, and other vehicles' futures then fell outside (`ers predict --check` on the default
#: dataset's background traffic); the time to collision added nothing, nor did the lanes'
#: speeds (docs/benchmarks-conditioning.md, "The scene condition" and "Session 11").
SCENE_FEATURES = ("f_accel", "f_lead_present", "f_lead_gap", "f_lead_rel_speed")
#: ridge penalty of the nominal, on standardized features (thousands of windows make it a
#: guard against collinear columns rather than a prior)
SCENE_RIDGE = 1.0
#: `auto` takes `scene` only where the nominal, fitted without some training drivers, narrows
#: those drivers' spread by at least this share (`scene_spread_ratio`): a nominal is a model,
#: and must earn its place. On the simulator's subjects it narrows by 22-26%; on the traffic
#: bed it widens the spread by 2-5% (docs/benchmarks-conditioning.md, "Session 11").
SCENE_MIN_GAIN = 0.05
#: the central shares of a mode's windows whose per-step ranges `scene_spread_ratio` compares:
#: the tubes that alphas of the default grid keep, read without a solver
SCENE_CHECK_LEVELS = (0.5, 0.7, 0.9, 1.0)
SCENE_CHECK_FOLDS = 5
#: a mode with fewer training windows says too little to weigh in the check
SCENE_CHECK_MIN_WINDOWS = 20


@dataclass(frozen=True)
class Nominal:
    """The displacement the scene at a window's start predicts, per step: along x beyond v0
    t, `coef` (steps, 1 + features) on the raw feature values, the intercept first; along y,
    `coef_y` (steps, lateral features), no intercept. One nominal serves every mode, so a
    window has one place in every tube and hulls of several modes' tubes stay boxes in tube
    coordinates."""

    features: tuple[str, ...]
    coef: np.ndarray = field(compare=False, repr=False)
    lateral: tuple[str, ...] = ()
    coef_y: np.ndarray | None = field(default=None, compare=False, repr=False)

    @property
    def steps(self) -> int:
        return int(self.coef.shape[0])

    @property
    def reads(self) -> tuple[str, ...]:
        """Every feature column the nominal reads."""
        return tuple(dict.fromkeys(self.features + self.lateral))

    def _check(self, steps: int, source: str) -> None:
        if steps != self.steps:
            raise InputError(f"the scene nominal has {self.steps} steps, the windows "
                             f"{steps}: sets and windows were cut with different horizons",
                             file=source, column="x")

    def predict(self, scene: pl.DataFrame, steps: int, source: str = "<windows>"
                ) -> np.ndarray:
        """(n, steps) predicted x displacement beyond v0 t of each row of `scene` (which
        carries the features)."""
        self._check(steps, source)
        F = _features(scene, self.features, source)
        return self.coef[:, 0][None, :] + F @ self.coef[:, 1:].T

    def predict_y(self, scene: pl.DataFrame, steps: int, source: str = "<windows>"
                  ) -> np.ndarray:
        """(n, steps) predicted y displacement of each row of `scene` (0 without a lateral
        part)."""
        self._check(steps, source)
        if not self.lateral:
            return np.zeros((scene.height, steps))
        return _features(scene, self.lateral, source) @ self.coef_y.T

    def columns(self) -> dict[str, list]:
        out = {SCENE_FEATURES_COLUMN: list(self.features),
               SCENE_COEF_COLUMN: self.coef.ravel().tolist()}
        if self.lateral:
            out.update({SCENE_LATERAL_COLUMN: list(self.lateral),
                        SCENE_COEF_Y_COLUMN: self.coef_y.ravel().tolist()})
        return out


def fit_nominal(windows: pl.DataFrame, source: str = "<windows>",
                features: tuple[str, ...] = SCENE_FEATURES,
                lateral: tuple[str, ...] = SCENE_LATERAL_FEATURES) -> Nominal:
    """The ridge nominal of `windows` (every mode together): per step, x - v0 t on the
    standardized features, mapped back to coefficients of the raw values; and, where the
    windows carry the `lateral` features, y on them by least squares with an intercept per
    mode and side (a change's own lane width is not the scene's), the slopes kept."""
    if windows.height == 0:
        raise InputError("no training windows to fit the scene nominal on", file=source)
    X = _points(windows, source)
    steps = X.shape[1]
    dt = float(windows["dt"][0])
    R = X - windows["v0"].to_numpy()[:, None] * (np.arange(steps) * dt)[None, :]
    F = _features(windows, features, source)
    mu, sd = F.mean(axis=0), F.std(axis=0)
    sd = np.where(sd > 0, sd, 1.0)
    A = np.c_[np.ones(len(F)), (F - mu) / sd]
    penalty = SCENE_RIDGE * np.eye(A.shape[1])
    penalty[0, 0] = 0.0
    beta = np.linalg.solve(A.T @ A + penalty, A.T @ R)  # (1 + k, steps)
    slopes = beta[1:] / sd[:, None]
    intercept = beta[0] - mu @ slopes
    if not lateral or any(f not in windows.columns for f in lateral):
        return Nominal(tuple(features), np.c_[intercept, slopes.T])
    side = (pl.col(DIRECTION_COLUMN).fill_null("none") if DIRECTION_COLUMN in windows.columns
            else pl.lit("none"))
    group = windows.select(pl.col("mode") + "/" + side).to_series().to_numpy()
    G = (group[:, None] == np.unique(group)[None, :]).astype(np.float64)
    L = _features(windows, lateral, source)
    fit = np.linalg.lstsq(np.c_[G, L], _points(windows, source, "y"), rcond=None)[0]
    return Nominal(tuple(features), np.c_[intercept, slopes.T], tuple(lateral),
                   np.ascontiguousarray(fit[G.shape[1]:].T))


def _features(scene: pl.DataFrame, features: tuple[str, ...], source: str) -> np.ndarray:
    missing = [f for f in features if f not in scene.columns]
    if missing:
        raise InputError(f"condition \"scene\" needs the feature column(s) "
                         f"{', '.join(missing)} (written by `ers segment`); condition "
                         f"\"speed\" does not", file=source, column=missing[0])
    F = scene.select([pl.col(f).cast(pl.Float64) for f in features]).to_numpy()
    bad = ~np.isfinite(F)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise InputError(f"feature {features[col]} is not finite", file=source, row=int(row),
                         column=features[col])
    return F


def _points(windows: pl.DataFrame, source: str, axis: str = "x") -> np.ndarray:
    """(n, steps) x (or y) of every window (list or array column) on one horizon."""
    x = windows[axis]
    if isinstance(x.dtype, pl.List):
        lengths = x.list.len()
        steps = int(lengths[0])
        if (lengths != steps).any():
            row = int(np.flatnonzero((lengths != steps).to_numpy())[0])
            raise InputError(f"window has {int(lengths[row])} points, the first {steps}: "
                             f"the scene nominal needs one horizon", file=source, row=row,
                             column=axis)
        x = x.list.to_array(steps)
    return x.to_numpy().astype(np.float64).reshape(windows.height, -1)


@dataclass(frozen=True)
class Conditioning:
    condition: str = "none"
    directions: str = "pooled"
    #: the `scene` condition's fitted nominal (fit_sets fits it; `of_sets` reads it back)
    nominal: Nominal | None = None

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
        """The set (and metrics) columns that record these choices."""
        return {CONDITION_COLUMN: self.condition, DIRECTIONS_COLUMN: self.directions}

    def set_columns(self) -> dict[str, Any]:
        """`columns`, and a sets table's nominal."""
        return {**self.columns(), **(self.nominal.columns() if self.nominal else {})}

    def with_nominal(self, windows: pl.DataFrame, source: str = "<windows>") -> Conditioning:
        """These choices with the `scene` nominal fitted on `windows` (others: unchanged)."""
        if self.condition != "scene":
            return self
        return replace(self, nominal=fit_nominal(windows, source))

    # -- coordinates -----------------------------------------------------------------------

    def offset(self, v0: np.ndarray, steps: int, dt: float, scene: pl.DataFrame | None = None,
               source: str = "<windows>") -> np.ndarray:
        """(n, steps) x-offset of each window's tube from its window frame: 0, v0 t, or v0 t
        plus the nominal of the window's `scene` (rows aligned with `v0`, carrying the
        nominal's features)."""
        v0 = np.asarray(v0, dtype=np.float64)
        if self.condition == "none":
            return np.zeros((v0.shape[0], steps))
        out = v0[:, None] * (np.arange(steps) * dt)[None, :]
        if self.condition == "scene":
            if self.nominal is None:
                raise InputError("sets of condition \"scene\" carry no scene nominal "
                                 f"({SCENE_COEF_COLUMN})", file=source, column=SCENE_COEF_COLUMN)
            if scene is None:
                raise ValueError("condition scene places windows by their scene")
            out = out + self.nominal.predict(scene, steps, source)
        return out

    @property
    def moves_y(self) -> bool:
        """Whether tubes hold y less a lateral nominal (`scene` sets since session 15)."""
        return self.condition == "scene" and self.nominal is not None \
            and bool(self.nominal.lateral)

    def offset_y(self, n: int, steps: int, scene: pl.DataFrame | None = None,
                 source: str = "<windows>") -> np.ndarray:
        """(n, steps) y-offset of each window's tube from its window frame: the lateral part
        of the `scene` nominal, else 0."""
        if not self.moves_y:
            return np.zeros((n, steps))
        if scene is None:
            raise ValueError("condition scene places windows by their scene")
        return self.nominal.predict_y(scene, steps, source)

    def to_tube(self, X: np.ndarray, v0: np.ndarray, dt: float,
                scene: pl.DataFrame | None = None, source: str = "<windows>") -> np.ndarray:
        """Window-frame trajectories (n, T+1, 2) in the scored tubes' coordinates (a copy)."""
        out = np.array(X, dtype=np.float64, copy=True)
        if self.condition != "none":
            out[:, :, 0] -= self.offset(v0, X.shape[1], dt, scene, source)
            out[:, :, 1] -= self.offset_y(X.shape[0], X.shape[1], scene, source)
        return out

    def fitting(self, windows: pl.DataFrame, source: str = "<windows>") -> pl.DataFrame:
        """`windows` as the solver sees them: `mode` the fitted mode, x (and, for mirrored
        right changes, y) in tube coordinates. Rows keep their order and every other column."""
        intent = intents(windows, directed=self.directed, source=source)
        mode = self.scored_mode(intent)
        mirrored = np.zeros(windows.height, dtype=bool)
        if self.directions == "mirror":
            mirrored = intent == RIGHT
            mode = np.where(intent == LANE_KEEP, LANE_KEEP, LANE_CHANGE)  # one change tube
        out = windows.with_columns(pl.Series("mode", mode.astype(str), dtype=pl.String))
        shift = self.condition != "none"
        if not (shift or mirrored.any()):
            return out
        exprs = []
        if self.condition == "scene":  # one horizon, placed by each window's scene
            X = _points(windows, source)
            off = self.offset(windows["v0"].to_numpy(), X.shape[1], float(windows["dt"][0]),
                              windows, source)
            exprs.append(pl.Series("x", X - off).cast(pl.List(pl.Float64)))
        elif shift:  # x[i] - v0 * i * dt, element-wise over each window's list
            t = pl.int_ranges(0, pl.col("x").list.len()).cast(pl.List(pl.Float64))
            exprs.append((pl.col("x") - pl.col("v0") * pl.col("dt") * t).alias("x"))
        if self.moves_y:  # y less its nominal, then mirrored: the nominal turns with it
            Y = _points(windows, source, "y")
            Y = Y - self.offset_y(windows.height, Y.shape[1], windows, source)
            Y[mirrored] *= -1.0
            exprs.append(pl.Series("y", Y).cast(pl.List(pl.Float64)))
        elif mirrored.any():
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

    def place(self, lower_x: np.ndarray, upper_x: np.ndarray, v0: np.ndarray, dt: float,
              scene: pl.DataFrame | None = None, source: str = "<windows>"
              ) -> tuple[np.ndarray, np.ndarray]:
        """The x bounds (T+1,) of a scored tube in the frames of windows starting at `v0` (in
        the `scene` rows, for condition scene): (n, T+1) each."""
        off = self.offset(v0, np.asarray(lower_x).shape[0], dt, scene, source)
        return np.asarray(lower_x)[None, :] + off, np.asarray(upper_x)[None, :] + off

    def place_y(self, lower_y: np.ndarray, upper_y: np.ndarray, n: int,
                scene: pl.DataFrame | None = None, source: str = "<windows>"
                ) -> tuple[np.ndarray, np.ndarray]:
        """The y bounds (T+1,) of a scored tube in the frames of n windows (of the `scene`
        rows): (n, T+1) each, moved only by a lateral nominal."""
        off = self.offset_y(n, np.asarray(lower_y).shape[0], scene, source)
        return np.asarray(lower_y)[None, :] + off, np.asarray(upper_y)[None, :] + off


@dataclass(frozen=True)
class ConditionChoice:
    """What `condition` a fit uses, and, for `auto`, why (`warn`: a fallback the user should
    hear of, not a measured choice)."""

    condition: str
    why: str | None = None
    warn: bool = False


def resolve_condition(condition: str, windows: pl.DataFrame, source: str = "<windows>"
                      ) -> ConditionChoice:
    """The condition of a requested choice on these training windows; `auto` is `scene` where
    they carry every scene feature and the nominal narrows held-out drivers' spread by at
    least `SCENE_MIN_GAIN`, else `speed` (hand-made windows still fit)."""
    if condition != AUTO:
        return ConditionChoice(condition)
    missing = [f for f in SCENE_FEATURES if f not in windows.columns]
    if missing:
        return ConditionChoice("speed", f"the windows have no {', '.join(missing)}", warn=True)
    ratio = scene_spread_ratio(windows, contracts.driver_units(windows), source)
    if ratio is None:
        return ConditionChoice("speed", "the scene nominal cannot be checked on drivers it "
                                        "was not fitted on: fewer than two training drivers, "
                                        f"or fewer than {SCENE_CHECK_MIN_WINDOWS} windows "
                                        "of each mode", warn=True)
    if ratio <= 1.0 - SCENE_MIN_GAIN:
        return ConditionChoice("scene", f"its nominal narrows held-out drivers' spread along "
                                        f"x by {1.0 - ratio:.0%}")
    said = (f"widens held-out drivers' spread along x by {ratio - 1.0:.0%}" if ratio > 1.0
            else f"narrows held-out drivers' spread along x by {1.0 - ratio:.0%}, less than "
                 f"{SCENE_MIN_GAIN:.0%}")
    return ConditionChoice("speed", f"the scene nominal {said}")


def scene_spread_ratio(windows: pl.DataFrame, groups: np.ndarray, source: str = "<windows>"
                       ) -> float | None:
    """How much the scene nominal narrows what a tube must hold, on drivers it did not see.

    The training drivers are dealt into up to `SCENE_CHECK_FOLDS` folds; each fold's x - v0 t
    is taken less the nominal fitted on the other folds. Per labelled mode and central share q
    of `SCENE_CHECK_LEVELS`, the per-step range of the central q of those residuals, summed
    over steps, is set against the same range of x - v0 t: the tube of a share q, read without
    a solver. The answer is the geometric mean of these ratios (< 1: scene tubes are
    smaller), or None with fewer than two drivers or `SCENE_CHECK_MIN_WINDOWS` windows of
    every mode."""
    names, code = np.unique(np.asarray(groups).astype(str), return_inverse=True)
    if len(names) < 2:
        return None
    fold = np.random.default_rng(0).permutation(len(names))[code] % min(SCENE_CHECK_FOLDS,
                                                                         len(names))
    X = _points(windows, source)
    dt = float(windows["dt"][0])
    speed = X - windows["v0"].to_numpy()[:, None] * (np.arange(X.shape[1]) * dt)[None, :]
    scene = np.empty_like(speed)
    for f in np.unique(fold):
        out = fold == f
        nominal = fit_nominal(windows.filter(pl.Series(~out)), source)
        scene[out] = speed[out] - nominal.predict(windows.filter(pl.Series(out)), X.shape[1],
                                                  source)
    mode = windows.get_column("mode").to_numpy()
    logs = []
    for m in contracts.MODES:
        rows = np.flatnonzero(np.where(mode == LANE_KEEP, LANE_KEEP, LANE_CHANGE) == m)
        if rows.size < SCENE_CHECK_MIN_WINDOWS:
            continue
        for q in SCENE_CHECK_LEVELS:
            lo, hi = (1.0 - q) / 2.0, (1.0 + q) / 2.0
            width = [float(np.sum(np.quantile(r[rows], hi, axis=0)
                                  - np.quantile(r[rows], lo, axis=0))) for r in (scene, speed)]
            if width[1] > 0.0:
                logs.append(np.log(max(width[0], 1e-12) / width[1]))
    return float(np.exp(np.mean(logs))) if logs else None


def resolve_directions(directions: str, windows: pl.DataFrame) -> tuple[str, str | None]:
    """(directions, why) for a requested choice: `auto` is `mirror` when every lane_change
    window has a direction, else `pooled` with the reason (windows from before directions, or
    hand-made ones, still fit). An explicit choice is kept, and refused later if it cannot be
    honoured."""
    if directions != AUTO:
        return directions, None
    change = windows.filter(pl.col("mode") == LANE_CHANGE)
    if change.height == 0:
        return "mirror", None
    if DIRECTION_COLUMN not in windows.columns:
        return "pooled", "the windows have no direction column"
    sided = pl.col(DIRECTION_COLUMN).is_in(["left", "right"]).fill_null(False)
    missing = change.filter(~sided).height
    if missing:
        return "pooled", f"{missing} lane_change window(s) have no direction"
    return "mirror", None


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
        cond = Conditioning(*values)
    except UsageError as e:
        raise InputError(str(e), file=source, column=CONDITION_COLUMN) from None
    if cond.condition != "scene" or SCENE_COEF_COLUMN not in sets.columns:
        return cond  # a metrics table names the choices without the nominal
    return replace(cond, nominal=_nominal_of(sets, source))


def _nominal_of(sets: pl.DataFrame, source: str) -> Nominal:
    """The one nominal every row of a `scene` sets table carries."""
    features, coef = _one_row(sets, SCENE_FEATURES_COLUMN, SCENE_COEF_COLUMN, "scene", source)
    if not features or coef is None or any(f is None for f in features):
        raise InputError("the scene nominal names no features", file=source,
                         column=SCENE_FEATURES_COLUMN)
    coef = _coefficients(coef, len(features) + 1, f"1 + {len(features)} features", source,
                         SCENE_COEF_COLUMN)
    if SCENE_COEF_Y_COLUMN not in sets.columns:
        return Nominal(tuple(features), coef)
    lateral, coef_y = _one_row(sets, SCENE_LATERAL_COLUMN, SCENE_COEF_Y_COLUMN, "lateral",
                               source)
    if not lateral or coef_y is None or any(f is None for f in lateral):
        return Nominal(tuple(features), coef)
    coef_y = _coefficients(coef_y, len(lateral), f"{len(lateral)} lateral features", source,
                           SCENE_COEF_Y_COLUMN)
    if coef_y.shape[0] != coef.shape[0]:
        raise InputError(f"the lateral nominal has {coef_y.shape[0]} steps, the nominal "
                         f"{coef.shape[0]}", file=source, column=SCENE_COEF_Y_COLUMN)
    return Nominal(tuple(features), coef, tuple(lateral), coef_y)


def _one_row(sets: pl.DataFrame, names: str, coef: str, what: str, source: str) -> tuple:
    """(feature names, coefficients) of a nominal part, the same on every row of `sets`."""
    if names not in sets.columns:
        raise InputError(f"sets carry {coef} without {names}", file=source, column=names)
    pairs = sets.select(names, coef).unique(maintain_order=True)
    if pairs.height != 1:
        raise InputError(f"sets rows carry different {what} nominals; fit one per sets table",
                         file=source, column=coef)
    return pairs.row(0)


def _coefficients(values: list, width: int, what: str, source: str, column: str
                  ) -> np.ndarray:
    """A flattened coefficient list as (steps, width), refusing what does not fit."""
    coef = np.asarray([np.nan if c is None else c for c in values], dtype=np.float64)
    if coef.size == 0 or coef.size % width or not np.isfinite(coef).all():
        raise InputError(f"the scene nominal's {coef.size} coefficients are not finite "
                         f"multiples of {what}", file=source, column=column)
    return coef.reshape(-1, width)
