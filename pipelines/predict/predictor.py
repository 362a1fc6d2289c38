"""The fitted sets and the intent classifier at work: where may each vehicle be next.

A `Predictor` holds the sets of every scored mode at the requested alphas and the intent
model. Given agents' states (pose, speed and the classifier's features at one moment), it
asks the classifier for each agent's mode, takes that mode's tube at every alpha, places its x
bounds for the agent's speed (`Conditioning.place`) and turns each step's box into the world
frame from the agent's pose (`window_frame.to_world`), all vectorised over agents.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from pipelines import conditioning, contracts, fingerprint, window_frame
from pipelines.config import defaults
from pipelines.errors import InputError, UsageError
from pipelines.predict.scene import SCENE_KEYS, frame_angle, scene_steps

#: sets metadata key naming the window frame the sets were fitted in (written by `ers fit`
#: through `fingerprint.sets_metadata`; sets without it are checked against `--windows`)
FRAME_KEY = "ers.frame"
_ALPHA_TOL = 1e-9


@dataclass(frozen=True)
class Tubes:
    """Predicted sets of n agents at A alphas over the T future steps 1..T.

    `x`, `y`: box centres (n, A, T), world frame; `half_length` along `yaw` (n,) and
    `half_width` across it (n, A, T); `mode` (n,) the scored mode whose tube was taken and
    `mode_score` (n,) the classifier's decision score (larger = lane change)."""

    mode: np.ndarray
    mode_score: np.ndarray
    alphas: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    half_length: np.ndarray
    half_width: np.ndarray

    @property
    def steps(self) -> int:
        return self.x.shape[2]

    def corners(self) -> np.ndarray:
        """(n, A, T, 4, 2) world corners of every box, counter-clockwise from rear right."""
        return corners(self.x, self.y, self.yaw[:, None, None], self.half_length,
                       self.half_width)


def by_step(predictions: pl.DataFrame) -> pl.DataFrame:
    """A `predictions` table with one row per future step: the lists exploded, `step` 1..T."""
    lists = [c for c in ("x", "y", "half_length", "half_width", "step_inside")
             if c in predictions.columns]
    return predictions.with_columns(
        step=pl.int_ranges(1, pl.col("x").list.len() + 1, dtype=pl.Int32)).explode(
        [*lists, "step"])


def corners(x, y, yaw, half_length, half_width) -> np.ndarray:
    """World corners (..., 4, 2) of oriented boxes (any broadcastable shapes): rear right,
    front right, front left, rear left."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = []
    for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        u, v = a * np.asarray(half_length), b * np.asarray(half_width)
        out.append(np.stack([x + c * u - s * v, y + s * u + c * v], axis=-1))
    return np.stack(out, axis=-2)


class Predictor:
    """Sets + intent model, ready to predict (see the module docstring and docs/predict.md).

    `sets`: a sets table (one calibration group); `model`: an `IntentModel`; `settings`: the
    `[segment]` settings the windows were cut with (the lattice and the features depend on
    them); `frame`: the window frame the sets were fitted in, `road` or `heading`, or `auto`
    (road where the log has lanes, as `ers segment` decides) when that is not recorded.
    """

    def __init__(self, sets: pl.DataFrame, model: Any, *, settings: dict,
                 alphas: list[float] | None = None, frame: str = "auto",
                 sets_source: str = "<sets>"):
        if sets.height == 0:
            raise InputError("sets table holds no rows", file=sets_source)
        self.conditioning = conditioning.of_sets(sets, sets_source)
        scoring = self.conditioning.scoring_sets(sets)
        dts = sorted(set(scoring["dt"].to_list()))
        if len(dts) != 1:
            raise InputError(f"sets mix step lengths {dts}", file=sets_source, column="dt")
        self.dt = float(dts[0])
        if not math.isclose(float(settings["dt"]), self.dt, rel_tol=1e-9):
            raise InputError(f"sets were fitted on windows of dt {self.dt:g} s, the segment "
                             f"settings say {settings['dt']:g} s", file=sets_source,
                             column="dt")
        model_dt = float(getattr(model, "dt", self.dt))
        if not math.isclose(model_dt, self.dt, rel_tol=1e-9):
            raise InputError(f"sets and intent model were fitted on different windows: the "
                             f"sets' dt is {self.dt:g} s, the model's {model_dt:g} s",
                             file=sets_source, column="dt")
        present = sorted(set(scoring["alpha"].to_list()))
        want = present if not alphas else [float(a) for a in alphas]
        self.alphas = np.asarray(want, dtype=np.float64)
        modes = self.conditioning.scored_modes
        lo_x, hi_x, lo_y, hi_y = [], [], [], []
        for mode in modes:
            rows = []
            for a in self.alphas:
                hit = scoring.filter((pl.col("mode") == mode)
                                     & ((pl.col("alpha") - a).abs() <= _ALPHA_TOL))
                if hit.height != 1:
                    have = sorted(set(scoring.filter(pl.col("mode") == mode)["alpha"]
                                      .to_list()))
                    what = "no set" if hit.height == 0 else f"{hit.height} sets"
                    raise UsageError(f"{sets_source}: {what} for mode {mode} at alpha {a:g} "
                                     f"(its sets are at alpha "
                                     f"{', '.join(f'{h:g}' for h in have) or 'none'})")
                rows.append(hit.row(0, named=True))
            lengths = {len(r["lower_x"]) for r in rows}
            if len(lengths) != 1 or (lo_x and lengths != {lo_x[0].shape[1]}):
                raise InputError("sets' tubes differ in length", file=sets_source,
                                 column="lower_x")
            for store, key in ((lo_x, "lower_x"), (hi_x, "upper_x"), (lo_y, "lower_y"),
                               (hi_y, "upper_y")):
                store.append(np.asarray([r[key] for r in rows], dtype=np.float64))
        #: (modes, A, T+1) tube bounds in tube coordinates
        self.modes = tuple(modes)
        self.lower_x, self.upper_x = np.stack(lo_x), np.stack(hi_x)
        self.lower_y, self.upper_y = np.stack(lo_y), np.stack(hi_y)
        self.model = model
        self.settings = {k: settings[k] for k in SCENE_KEYS}
        #: windows' `[segment] smooth` span (s): `--check` smooths the futures the same way
        self.smooth = float(settings.get("smooth") or 0.0)
        if frame not in ("auto", *window_frame.FRAMES):
            raise UsageError(f"frame must be auto, road or heading, got {frame!r}")
        self.frame = frame
        self.sets_source = sets_source

    # -- loading ------------------------------------------------------------------------------

    @classmethod
    def load(cls, sets: str | Path, model: str | Path, *, windows: str | Path | None = None,
             alphas: list[float] | None = None, calibration: str | None = None,
             settings: dict | None = None, accept_mismatch: bool = False,
             read: Any = None) -> "Predictor":
        """From a SETS folder or file of `ers fit` and an INTENT folder of `ers train`.

        `windows` (optional): the windows the sets were fitted on; they give the segment
        settings (their Parquet metadata) and the frame, and the sets must have been fitted on
        their training windows (`fingerprint.check_fitted_on`). Without them the settings are
        `settings` or the `[segment]` config. `calibration` picks a group of sets written by
        `ers fit --calibrate both` (default: the plain sets, `none`). `read`: the model's
        estimator loader (`pipelines.intent.load_model`; default skops).
        """
        from pipelines.intent import load_model

        table, meta = contracts.read_table_and_metadata(sets, contracts.SETS)
        source = str(contracts.resolve_parquet(sets, contracts.SETS)[0])
        table = _calibration_group(table, calibration, source)
        intent = load_model(model, read=read)
        if not accept_mismatch:
            _check_model_windows(meta, model, source)
        seg = dict(defaults()["segment"])
        seg.update(settings or {})
        fitted = meta.get(FRAME_KEY) or None
        if windows is not None:
            win, wmeta = contracts.read_table_and_metadata(windows, contracts.WINDOWS)
            fingerprint.check_fitted_on(win, meta, windows_source=str(windows),
                                        sets_source=source, accept=accept_mismatch)
            cut = json.loads(wmeta.get("ers.segment", "{}"))
            seg.update({"smooth": 0.0, **cut})  # windows cut before smoothing existed
            found = _windows_frame(win)
            if fitted and found and fitted != found:
                raise InputError(f"sets record frame {fitted!r}, their windows {found!r}",
                                 file=source)
            fitted = fitted or found
        if fitted == "mixed":
            raise InputError("sets were fitted on windows in both the road and the heading "
                             "frame; predict needs one (segment with [segment] frame = road "
                             "or heading)", file=source)
        asked = seg.get("frame", "auto")
        if fitted and asked != "auto" and asked != fitted:
            raise UsageError(f"frame mismatch: the sets were fitted in the {fitted} frame, "
                             f"prediction was asked for the {asked} frame")
        return cls(table, intent, settings=seg, alphas=alphas, frame=fitted or asked,
                   sets_source=source)

    # -- predicting ---------------------------------------------------------------------------

    def intents(self, rows: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        """(intent, decision score) of each row: `lane_keep`, `lane_change_left`,
        `lane_change_right` (pooled sets do not need the direction)."""
        score = np.asarray(self.model.decision(rows), dtype=np.float64)
        if self.conditioning.directed:  # the direction matters: the model's side classifier
            return np.asarray(self.model.predict_intent(rows)).astype(object), score
        change = score > self.model.decision_threshold  # `IntentModel.predict`'s rule
        return np.where(change, conditioning.LEFT, conditioning.LANE_KEEP).astype(object), score

    def angles(self, rows: pl.DataFrame, source: str = "<states>") -> np.ndarray:
        """The world angle of each row's window frame."""
        if self.frame != "auto":
            return frame_angle(rows, self.frame, source)
        if "lane_source" not in rows.columns or "lane_dir" not in rows.columns:
            return frame_angle(rows, "heading", source)
        road = (rows["lane_source"] != "none").to_numpy()
        return np.where(road, rows["lane_dir"].to_numpy(), rows["heading"].to_numpy())

    def predict(self, states: pl.DataFrame, neighbours: pl.DataFrame | None = None, *,
                source: str = "<states>") -> Tubes:
        """The predicted sets of every agent in `states`, one row each.

        Without `neighbours`, each row of `states` is an agent at the moment of prediction:
        `x, y, heading, speed` (world frame, m, rad, m/s), the model's `f_*` features, and
        `lane_dir` (the lane direction, rad) when the sets are in the road frame; `driver_id`
        picks a driver's own model. With `neighbours`, `states` and `neighbours` are frames
        tables (contract `FRAMES`) holding the recent past of the agents to predict and of the
        traffic around them; the features are computed as `ers segment` does and each agent
        is predicted at its last lattice step.
        """
        if neighbours is not None:
            states = latest_steps(states, neighbours, self.settings)
        rows = states
        n = rows.height
        A, T = len(self.alphas), self.lower_x.shape[2] - 1
        if n == 0:
            empty = np.zeros((0, A, T))
            return Tubes(np.zeros(0, dtype=str), np.zeros(0), self.alphas, empty, empty,
                         np.zeros(0), empty, empty)
        theta = self.angles(rows, source)
        intent, score = self.intents(rows)
        mode = self.conditioning.scored_mode(intent)
        unknown = sorted(set(mode.tolist()) - set(self.modes))
        if unknown:
            raise UsageError(f"the intent model predicts mode(s) {unknown}, which the sets "
                             f"{self.sets_source} do not hold")
        v0 = rows["speed"].to_numpy().astype(np.float64)
        x0 = rows["x"].to_numpy().astype(np.float64)
        y0 = rows["y"].to_numpy().astype(np.float64)
        cx = np.empty((n, A, T))
        cy = np.empty((n, A, T))
        hl = np.empty((n, A, T))
        hw = np.empty((n, A, T))
        for m, name in enumerate(self.modes):
            sel = np.flatnonzero(mode == name)
            if not len(sel):
                continue
            for a in range(A):
                lo, hi = self.conditioning.place(self.lower_x[m, a], self.upper_x[m, a],
                                                 v0[sel], self.dt, rows[sel], source)
                u = 0.5 * (lo + hi)[:, 1:]
                ly, uy = self.conditioning.place_y(self.lower_y[m, a], self.upper_y[m, a],
                                                   len(sel), rows[sel], source)
                v = 0.5 * (ly + uy)[:, 1:]
                wx, wy = window_frame.to_world(u, v, x0[sel, None], y0[sel, None],
                                               theta[sel, None])
                cx[sel, a], cy[sel, a] = wx, wy
                hl[sel, a] = 0.5 * (hi - lo)[:, 1:]
                hw[sel, a] = 0.5 * (self.upper_y[m, a] - self.lower_y[m, a])[1:]
        return Tubes(mode.astype(str), score, self.alphas, cx, cy, theta, hl, hw)

    def tube_coordinates(self, rows: pl.DataFrame, mode: np.ndarray, fx: np.ndarray,
                         fy: np.ndarray, theta: np.ndarray, held: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
        """World points (n, T) after each row into its tube's coordinates (`Conditioning
        .to_tube` of the window-frame points), for containment against the unplaced tube.
        Smoothed as segment smooths a window's points where all T are `held` (a future cut
        short by the log's end is compared as logged)."""
        u, v = window_frame.to_window(fx, fy, rows["x"].to_numpy()[:, None],
                                      rows["y"].to_numpy()[:, None], theta[:, None])
        u, v = np.c_[np.zeros(len(u)), u], np.c_[np.zeros(len(v)), v]
        whole = np.ones(len(u), dtype=bool) if held is None else held.all(axis=1)
        points = window_frame.smoothing_points(self.smooth, self.dt, u.shape[1])
        if points >= 3 and whole.any():
            u[whole], v[whole] = window_frame.smooth(u[whole], v[whole], points)
        X = np.stack([u, v], axis=-1)
        X = self.conditioning.to_tube(X, rows["speed"].to_numpy(), self.dt, rows)
        return X[:, 1:, 0], X[:, 1:, 1]

    def describe(self) -> dict[str, Any]:
        """What the predictions were made with (Parquet metadata `ers.predict`)."""
        return {"sets": self.sets_source, "frame": self.frame, "dt": self.dt,
                "modes": list(self.modes), "alphas": self.alphas.tolist(),
                **self.conditioning.columns(), "segment": self.settings}


def latest_steps(states: pl.DataFrame, neighbours: pl.DataFrame, settings: dict
                 ) -> pl.DataFrame:
    """Each agent of `states` (frames) at its last lattice step, with its features computed
    over `states` and `neighbours` together (one log at a time)."""
    frames = pl.concat([states, neighbours.select(states.columns)], how="vertical_relaxed") \
        .unique(subset=["log_id", "agent_id", "t"], keep="first", maintain_order=True)
    ids = states["agent_id"].unique().to_list()
    parts = []
    for log in frames.partition_by("log_id", maintain_order=True):
        rows = scene_steps(log, settings, agents=ids)
        parts.append(rows.filter(pl.col("k") == pl.col("k").max().over("agent_id")))
    return pl.concat(parts, how="vertical_relaxed")


def _calibration_group(sets: pl.DataFrame, calibration: str | None, source: str
                       ) -> pl.DataFrame:
    col = contracts.CALIBRATION_COLUMN
    if col not in sets.columns:
        if calibration not in (None, "none"):
            raise UsageError(f"{source}: holds only plain sets (no {col!r} column), not "
                             f"{calibration!r} ones")
        return sets
    groups = sorted(set(sets[col].fill_null("none").to_list()))
    pick = calibration or ("none" if "none" in groups else groups[0])
    if pick not in groups:
        raise UsageError(f"{source}: no {pick!r} sets (calibrations: {', '.join(groups)})")
    return sets.filter(pl.col(col).fill_null("none") == pick)


def _windows_frame(windows: pl.DataFrame) -> str | None:
    if window_frame.FRAME_COLUMN not in windows.columns:
        return "heading" if windows.height else None
    found = sorted(set(contracts.modelled(windows)[window_frame.FRAME_COLUMN]
                       .drop_nulls().to_list()))
    return found[0] if len(found) == 1 else ("mixed" if found else None)


def _check_model_windows(sets_meta: dict[str, str], model: str | Path, sets_source: str
                         ) -> None:
    """Sets and model from different training windows are refused where both record them.

    `model.json` may record the training fingerprint under the sets' key (see
    `pipelines.fingerprint`); every mode recorded by both must agree."""
    path = Path(model)
    meta_path = path / "model.json" if path.is_dir() else path
    try:
        doc = json.loads(meta_path.read_text())
        theirs = doc.get(fingerprint.METADATA_KEY)
        ours = json.loads(sets_meta[fingerprint.METADATA_KEY])
    except (KeyError, OSError, ValueError, TypeError, AttributeError):
        return
    if not isinstance(theirs, dict) or not isinstance(ours, dict):
        return
    for mode in sorted(set(theirs) & set(ours)):
        if theirs[mode] != ours[mode]:
            raise InputError(f"sets and intent model {model} were fitted on different "
                             f"windows (mode {mode}: {ours[mode].get('n')} training windows "
                             f"for the sets, {theirs[mode].get('n')} for the model)",
                             file=sets_source)
