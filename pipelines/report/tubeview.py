"""What a tube panel draws, prepared once for the static and the interactive figure.

A panel shows one scored mode's tubes (`Conditioning.scoring_sets`: per direction when lane
changes are split or mirrored) in the coordinates the tube holds (x - v0 t under `speed`),
over the windows of that mode put into the same coordinates (`Conditioning.to_tube`), so a
window is drawn exactly where evaluate tests it. Training windows are coloured by whether the
set keeps them; held-out windows by whether they leave it, with their first exit.

Large modes are down-sampled, but the drawn training sample always holds the windows that
define the tubes' edges (the extreme kept window at some step, on some side), so the outermost
drawn trajectory touches the edge; the rest is a seeded random draw and the panel says how
many of how many it draws.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from pipelines import contracts, window_frame
from pipelines.conditioning import LANE_CHANGE, LANE_KEEP, LEFT, RIGHT, Conditioning, intents
from pipelines.evaluate import containment_many


@dataclass
class TubeView:
    mode: str  # the scored mode of the panel (lane_keep, lane_change, lane_change_left, ...)
    fitted: str  # its mode in the sets and membership tables
    base: str  # its labelled mode, as the metrics name it
    part: pl.DataFrame  # its sets, alpha descending, bounds in tube coordinates
    dt: float
    steps: int
    x_label: str
    y_label: str = "y (m, to the left)"
    train: pl.DataFrame | None = None  # the drawn windows, x (and y) in tube coordinates
    test: pl.DataFrame | None = None
    n_train: int = 0  # windows of the mode in the run
    n_test: int = 0
    n_edge: int = 0  # drawn training windows that define some tube edge
    edge: np.ndarray | None = None  # per drawn training window: defines some tube edge
    kept: list | None = None  # per alpha, per drawn training window: 1 kept, 0 rejected
    first: list | None = None  # per alpha, per drawn test window: first exit step, -1 inside
    cum: list | None = None  # per alpha, per drawn test window: cumulative error (m)
    note: str = ""

    @property
    def alphas(self) -> list[float]:
        return self.part["alpha"].to_list()

    def bounds(self, i: int) -> tuple[np.ndarray, ...]:
        row = self.part.row(i, named=True)
        return tuple(np.asarray(row[k], dtype=float) for k in ("lower_x", "upper_x", "lower_y",
                                                              "upper_y"))

    def drawn(self, n_train: int | None = None, n_test: int | None = None) -> str:
        """The sample size, said on the figure (of `subset`'s sizes when given)."""
        if self.train is None:
            return "No windows table in the run folder: tubes only."
        n_train = self.train.height if n_train is None else n_train
        n_test = (0 if self.test is None else self.test.height) if n_test is None else n_test
        edge = (f", including the {self.n_edge} that define the tube edges"
                if self.n_edge and n_train < self.n_train else "")
        return (f"Drawn: {n_train} of {self.n_train} training windows{edge}, "
                f"{n_test} of {self.n_test} held-out (the rest a seeded random sample).")

    def subset(self, cap: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Rows of the drawn training and test windows for a smaller figure: every edge
        window and a seeded draw of the rest, up to `cap` each (sorted)."""
        n_tr = 0 if self.train is None else self.train.height
        n_te = 0 if self.test is None else self.test.height
        must = np.flatnonzero(self.edge) if self.edge is not None else np.zeros(0, dtype=int)
        return (_pick(n_tr, max(cap, must.size), must, seed),
                _pick(n_te, cap, np.zeros(0, dtype=int), seed))


def x_label(cond: Conditioning, windows: pl.DataFrame | None) -> str:
    """The bird's-eye x axis in the tubes' coordinates."""
    label = window_frame.x_label(windows)
    if cond.condition == "speed":
        return label.replace("x (m", "x - v0 t (m", 1)
    if cond.condition == "scene":
        return label.replace("x (m", "x - v0 t - scene nominal (m", 1)
    return label


def y_label(cond: Conditioning) -> str:
    """The y axis in the tubes' coordinates."""
    if cond.moves_y:
        return "y - lateral nominal (m, to the left)"
    return "y (m, to the left)"


def fitted_mode(cond: Conditioning, mode: str) -> str:
    return LANE_CHANGE if cond.directions == "mirror" and mode in (LEFT, RIGHT) else mode


def base_mode(mode: str) -> str:
    return LANE_KEEP if mode == LANE_KEEP else LANE_CHANGE


def views(sets: pl.DataFrame, cond: Conditioning, windows: pl.DataFrame | None,
          membership: pl.DataFrame | None, window_metrics: pl.DataFrame | None,
          max_trajectories: int, tolerance: float, seed: int = 0) -> list[TubeView]:
    """One view per scored mode of `sets` (sorted by mode)."""
    scoring = cond.scoring_sets(sets)
    tagged = None
    if windows is not None:
        w = contracts.modelled(windows)
        tagged = w.with_columns(pl.Series("_intent", cond.scored_mode(
            intents(w, directed=cond.directed)).astype(str)))
    out = []
    xl = x_label(cond, windows)
    for mode in sorted(scoring["mode"].unique().to_list()):
        part = scoring.filter(pl.col("mode") == mode).sort("alpha", descending=True)
        view = TubeView(mode, fitted_mode(cond, mode), base_mode(mode), part,
                        float(part["dt"][0]), len(part["lower_x"][0]), xl, y_label(cond))
        if cond.directions == "mirror" and mode in (LEFT, RIGHT):
            view.note = ("One tube for both directions: right changes are reflected onto left "
                         "ones to fit it, and it is reflected back for them, so its edges may "
                         "come from changes to the other side.")
        if tagged is not None:
            mine = tagged.filter(pl.col("_intent") == mode).sort("window_id")
            _fill(view, cond, mine, membership, window_metrics, max_trajectories, tolerance,
                  seed)
        out.append(view)
    return out


def _in_tube(cond: Conditioning, df: pl.DataFrame, steps: int, dt: float) -> pl.DataFrame:
    """`df` with x and y in the tube's coordinates (mirrored tubes are reflected back, not
    the windows)."""
    if df.height == 0 or cond.condition == "none":
        return df
    X = np.stack([np.array(df["x"].to_list(), dtype=float),
                  np.array(df["y"].to_list(), dtype=float)], axis=2)
    T = cond.to_tube(X, df["v0"].to_numpy(), dt, df)
    return df.with_columns(pl.Series("x", T[:, :, 0].tolist(), dtype=pl.List(pl.Float64)),
                           pl.Series("y", T[:, :, 1].tolist(), dtype=pl.List(pl.Float64)))


def _fill(view: TubeView, cond: Conditioning, mine: pl.DataFrame,
          membership: pl.DataFrame | None, window_metrics: pl.DataFrame | None, cap: int,
          tolerance: float, seed: int) -> None:
    alphas = view.alphas
    tr = _in_tube(cond, mine.filter(pl.col("split") == "train"), view.steps, view.dt)
    te = _in_tube(cond, mine.filter(pl.col("split") == "test"), view.steps, view.dt)
    view.n_train, view.n_test = tr.height, te.height
    ids = tr["window_id"].to_list()
    kept = np.ones((len(alphas), tr.height), dtype=bool)
    if membership is not None and tr.height:
        mem = membership.filter(pl.col("mode") == view.fitted)
        for i, a in enumerate(alphas):
            sub = mem.filter(pl.col("alpha") == a)
            look = dict(zip(sub["window_id"].to_list(), sub["kept"].to_list()))
            kept[i] = [bool(look.get(w, True)) for w in ids]
    edge = _edges(tr, kept, cap)
    pick = _pick(tr.height, cap, edge, seed)
    view.train = tr[pick]
    view.edge = np.isin(pick, edge)
    view.n_edge = int(view.edge.sum())
    view.kept = kept[:, pick].astype(int).tolist()
    view.test = te[_pick(te.height, cap, np.zeros(0, dtype=int), seed)]
    view.first, view.cum = exits(view.test, view.base, view.part, window_metrics, tolerance)


def _edges(train: pl.DataFrame, kept: np.ndarray, cap: int) -> np.ndarray:
    """Rows of `train` that are a kept extreme at some step and side of some alpha's set,
    the largest alpha's first (at most `cap`)."""
    if train.height == 0:
        return np.zeros(0, dtype=int)
    X = np.stack([np.array(train["x"].to_list(), dtype=float),
                  np.array(train["y"].to_list(), dtype=float)], axis=2)  # (n, T, 2)
    found: list[int] = []
    seen: set[int] = set()
    for mask in kept:
        if not mask.any():
            continue
        rows = np.flatnonzero(mask)
        sub = X[rows]
        for idx in (sub.argmin(axis=0), sub.argmax(axis=0)):  # (T, 2)
            for r in rows[np.unique(idx)]:
                if int(r) not in seen:
                    seen.add(int(r))
                    found.append(int(r))
    return np.array(found[:cap], dtype=int)


def _pick(n: int, cap: int, must: np.ndarray, seed: int) -> np.ndarray:
    """Sorted rows to draw: all of `must`, then a seeded random draw up to `cap`."""
    if n <= cap:
        return np.arange(n)
    rest = np.setdiff1d(np.arange(n), must)
    rng = np.random.default_rng(seed)
    extra = rng.choice(rest, max(0, cap - must.size), replace=False)
    return np.sort(np.concatenate([must, extra]).astype(int))


def exits(test: pl.DataFrame | None, base: str, part: pl.DataFrame,
          window_metrics: pl.DataFrame | None, tolerance: float
          ) -> tuple[list[list[int]], list[list[float]]]:
    """First exit step (-1: inside) and cumulative error of each test window per alpha of
    `part` (x already in tube coordinates). From the per-window metrics (oracle rows of the
    labelled mode) when they cover the windows, else by the evaluation's own containment."""
    alphas = part["alpha"].to_list()
    if test is None or test.height == 0:
        return [[] for _ in alphas], [[] for _ in alphas]
    ids = test["window_id"].to_list()
    if window_metrics is not None:
        wm = window_metrics.filter((pl.col("mode_source") == "oracle") & (pl.col("mode") == base)
                                   & pl.col("window_id").is_in(ids))
        first, cum = [], []
        for a in alphas:
            sub = wm.filter(pl.col("alpha") == a)
            look = dict(zip(sub["window_id"].to_list(),
                            zip(sub["first_exit_step"].to_list(),
                                sub["cumulative_error"].to_list())))
            if len(look) < len(ids):
                break
            first.append([-1 if look[w][0] is None else int(look[w][0]) for w in ids])
            cum.append([float(look[w][1]) for w in ids])
        else:
            return first, cum
    Xx = np.array(test["x"].to_list(), dtype=float)
    Xy = np.array(test["y"].to_list(), dtype=float)
    lower = np.stack([np.stack([np.asarray(r, float) for r in part["lower_x"]]),
                      np.stack([np.asarray(r, float) for r in part["lower_y"]])], axis=2)
    upper = np.stack([np.stack([np.asarray(r, float) for r in part["upper_x"]]),
                      np.stack([np.asarray(r, float) for r in part["upper_y"]])], axis=2)
    _, first_a, cum_a = containment_many(Xx, Xy, lower, upper, tolerance)
    return first_a.tolist(), cum_a.tolist()
