"""The intent classifier theta(e_k, E): which mode a driver is in, from the environment alone.

Trained on the `f_*` features of the windows' train split, with hyper-parameters (and, for
`auto`, the model family) chosen by cross-validation grouped by driver, so a score never comes
from a driver the model has seen. Evaluated on the held-out split twice: per window (accuracy,
balanced accuracy, F1, ROC AUC, confusion matrix) and, given the frames, per time step (how long
before the lane crossing it first says `lane_change`, and how often it says so during lane
keeping). The rules of the time-step evaluation are in docs/intent.md.

Models persist without pickle: skops files loaded with an explicit trusted-type list, beside a
`model.json` whose `format_version` `load_model` checks before anything else.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from pipelines import __version__, contracts, fingerprint, outputs
from pipelines.config import BOUNDARIES, defaults
from pipelines.errors import InputError, UsageError
from pipelines.segment import segment_options, split_groups

log = logging.getLogger("ers")

FORMAT_VERSION = 1
MODEL_FILE = "model.json"
CLASSIFIERS = ("svm", "logreg", "gbm")
CLASSES = ("lane_keep", "lane_change")
#: the columns of a directed mode set (`IntentModel.predict_mode_set`)
MODE_SET_INTENTS = ("lane_keep", "lane_change_left", "lane_change_right")
#: the only non-default types a model file may hold (skops refuses everything else)
TRUSTED_TYPES = ["sklearn.tree._tree.Tree"]
#: a per-driver model needs at least this many train windows of each mode
MIN_PER_DRIVER = 5


#: `MODEL/metrics.parquet`: one row per predictor (see docs/intent.md)
METRICS_SCHEMA = {
    "predictor": pl.String(), "classifier": pl.String(), "n_train": pl.Int64(),
    "n_test": pl.Int64(), "cv_balanced_accuracy": pl.Float64(), "accuracy": pl.Float64(),
    "balanced_accuracy": pl.Float64(), "f1": pl.Float64(), "roc_auc": pl.Float64(),
    "tn": pl.Int64(), "fp": pl.Int64(), "fn": pl.Int64(), "tp": pl.Int64(),
    "lane_changes": pl.Int64(), "detected": pl.Int64(), "lead_time_median": pl.Float64(),
    "lead_time_p10": pl.Float64(), "lead_time_p90": pl.Float64(), "false_alarms": pl.Int64(),
    "lane_keep_minutes": pl.Float64(), "false_alarms_per_minute": pl.Float64(),
    "lane_keep_alarm_fraction": pl.Float64(), "raw_lead_time_median": pl.Float64(),
    "raw_false_alarms_per_minute": pl.Float64(), "alarm_threshold": pl.Float64(),
    "alarm_hold_s": pl.Float64(), "alarm_release_s": pl.Float64(),
    "direction_accuracy": pl.Float64(),
    "recall_lane_keep": pl.Float64(), "recall_lane_change": pl.Float64(),
    "detection_accuracy": pl.Float64(), "detection_balanced_accuracy": pl.Float64(),
    "detection_recall_lane_keep": pl.Float64(), "detection_recall_lane_change": pl.Float64(),
}
#: the detector's per-window figures (docs/intent.md, "Detection accuracy")
DETECTION_KEYS = ("detection_accuracy", "detection_balanced_accuracy",
                  "detection_recall_lane_keep", "detection_recall_lane_change")


def _families(seed: int) -> dict[str, tuple[Any, list[dict[str, list]]]]:
    """Each classifier family: an estimator and the (small, capped) grid its CV searches."""
    from sklearn.ensemble import GradientBoostingClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    svm = Pipeline([("scale", StandardScaler()),
                    ("clf", SVC(kernel="rbf", class_weight="balanced", random_state=seed))])
    logreg = Pipeline([("scale", StandardScaler()),
                       ("clf", LogisticRegression(class_weight="balanced", max_iter=2000))])
    # The classic (single-threaded) implementation: the histogram one is OpenMP-parallel and
    # was up to 50 times slower on a shared 2-core machine; its class weights come from
    # `fit_model` as sample weights.
    gbm = GradientBoostingClassifier(n_estimators=40, max_depth=3, subsample=0.7,
                                     random_state=seed)
    return {
        "svm": (svm, [{"clf__kernel": ["rbf"], "clf__C": [1.0, 10.0],
                       "clf__gamma": ["scale"]},
                      {"clf__kernel": ["linear"], "clf__C": [1.0]}]),
        "logreg": (logreg, [{"clf__C": [0.1, 1.0, 10.0]}]),
        "gbm": (gbm, [{"learning_rate": [0.1, 0.3]}]),
    }


class IntentModel:
    """A fitted mode classifier: a pooled model and optional per-driver models.

    `predict` uses a row's driver model when there is one for its `driver_id`, else the pooled
    model; both read the `f_*` columns named in `features`, in that order.
    """

    def __init__(self, *, classifier: str, params: dict[str, Any], features: list[str],
                 pooled: Any, drivers: dict[str, Any] | None = None, dt: float = 0.1,
                 alarm_threshold: float = 0.0, alarm_hold: int = 1, alarm_release: int = 0,
                 alarm_refractory: int = 0,
                 decision_threshold: float = 0.0, detector: Any = None,
                 direction: Any = None, fitted_on: dict[str, Any] | None = None,
                 mode_set: dict[str, Any] | None = None):
        self.classifier = classifier
        self.params = params
        self.features = list(features)
        self.pooled = pooled
        self.drivers = dict(drivers or {})
        self.dt = dt
        self.alarm_threshold = alarm_threshold
        self.alarm_hold = alarm_hold
        self.alarm_release = alarm_release
        #: steps after a lane crossing in which no alarm is on (0: none; models before it)
        self.alarm_refractory = alarm_refractory
        #: a window is `lane_change` when its score exceeds this (tuned out-of-fold on train)
        self.decision_threshold = decision_threshold
        #: the step classifier of the online detector (None: the window classifier)
        self.detector = detector
        #: which way a lane change goes (`left` / `right`), fitted on the train split's
        #: lane_change windows; None for windows without directions (or models before it)
        self.direction = direction
        #: the training windows' fingerprint (`pipelines.fingerprint`, as the sets record
        #: theirs), so that sets and a model of different windows are told apart
        self.fitted_on = fitted_on
        #: the conformal mode-set thresholds (`conformal_mode_set`): `{"miss", "lane_keep_max",
        #: "lane_change_min"}`, a bound None where the mode is always in; None: no mode sets
        #: (models before them)
        self.mode_set = mode_set

    def _matrix(self, df: pl.DataFrame, source: str = "<windows>") -> np.ndarray:
        have = set(df.columns)
        missing = [c for c in self.features if c not in have]
        if missing:
            raise InputError(f"the model needs feature column(s) {', '.join(missing)}",
                             file=source, column=missing[0])
        # column by column: a query per call cost ~0.5 ms, the whole budget of a one-agent
        # prediction (`ers predict`, docs/benchmarks-predict.md)
        cols = [df.get_column(c) for c in self.features]
        X = np.column_stack([s.to_numpy() if s.dtype == pl.Float64 else
                             s.cast(pl.Float64).to_numpy() for s in cols]) if df.height else \
            np.zeros((0, len(self.features)))
        bad = ~np.isfinite(X)
        if bad.any():
            row, col = np.argwhere(bad)[0]
            raise InputError("feature value is null, NaN or infinite", file=source,
                             row=int(row), column=self.features[col])
        return X

    def decision(self, df: pl.DataFrame, *, per_driver: bool = True) -> np.ndarray:
        """A score per row, larger meaning `lane_change`; above `decision_threshold` it is
        predicted `lane_change`."""
        return self._apply(_score, df, per_driver)

    def predict(self, windows: pl.DataFrame, *, per_driver: bool = True) -> np.ndarray:
        """The predicted mode (`lane_keep` / `lane_change`) of each row of `windows`."""
        pred = self.decision(windows, per_driver=per_driver) > self.decision_threshold
        return np.asarray(CLASSES, dtype=object)[pred.astype(int)].astype(str)

    def predict_intent(self, windows: pl.DataFrame, *, per_driver: bool = True) -> np.ndarray:
        """The predicted intent (`lane_keep`, `lane_change_left`, `lane_change_right`) of each
        row: the mode, and for a change its direction (pipelines/conditioning.py)."""
        mode = self.predict(windows, per_driver=per_driver).astype(object)
        change = mode == "lane_change"
        if change.any():
            mode[change] = self._sides(windows, change)
        return mode.astype(str)

    def _sides(self, windows: pl.DataFrame, rows: np.ndarray) -> np.ndarray:
        """`lane_change_left` / `lane_change_right` for the `rows` (a mask) of `windows`, by
        the direction model."""
        if self.direction is None:
            raise UsageError("this intent model predicts no lane-change direction (its "
                             "windows had none, or it predates directions): retrain it with "
                             "`ers train` on windows from `ers segment`")
        side = np.asarray(self.direction.predict(self._matrix(windows.filter(
            pl.Series(rows)))), dtype=object)
        return np.where(side == "left", "lane_change_left", "lane_change_right")

    def predict_mode_set(self, windows: pl.DataFrame, *, per_driver: bool = True,
                         directed: bool = False) -> tuple[tuple[str, ...], np.ndarray]:
        """Each row's conformal mode set (docs/intent.md, "The mode set"): `(modes, member)`
        with `member[i, j]` true when `modes[j]` is in row i's set.

        `lane_change` is in when the score reaches `mode_set["lane_change_min"]`, `lane_keep`
        when it is at most `mode_set["lane_keep_max"]`, and the boundary's mode (`predict`)
        always (`mode_set_members`). Each bound misses at most a share `miss` of its mode's windows
        (class-conditional split conformal over the train split's out-of-fold scores).
        `directed`: modes are `MODE_SET_INTENTS`, the change column on the side the direction
        model gives (as `predict_intent`; the promise covers the mode, not the side); else
        `CLASSES`."""
        if self.mode_set is None:
            raise UsageError("this intent model has no mode sets (trained before them): "
                             "retrain it with `ers train`")
        score = self.decision(windows, per_driver=per_driver)
        member = mode_set_members(score, self.decision_threshold, self.mode_set)
        if not directed:
            return CLASSES, member
        out = np.zeros((len(score), len(MODE_SET_INTENTS)), dtype=bool)
        out[:, 0] = member[:, 0]
        change = member[:, 1]
        if change.any():
            left = self._sides(windows, change) == "lane_change_left"
            out[np.flatnonzero(change), np.where(left, 1, 2)] = True
        return MODE_SET_INTENTS, out

    def _apply(self, fn, df: pl.DataFrame, per_driver: bool) -> np.ndarray:
        """`fn(estimator, X)` by the pooled model, then by each known driver's own model."""
        X = self._matrix(df)
        out = fn(self.pooled, X)
        if per_driver and self.drivers and "driver_id" in df.columns:
            drivers = np.asarray(df["driver_id"].to_list(), dtype=object)
            for driver, est in self.drivers.items():
                rows = np.flatnonzero(drivers == driver)
                if len(rows):
                    out[rows] = fn(est, X[rows])
        return out

    def alarms(self, steps: pl.DataFrame, score: np.ndarray | None = None) -> np.ndarray:
        """The online detector over consecutive time steps (rows sorted by `seg`, `k`).

        An alarm rises once the decision score has stayed above `alarm_threshold` for
        `alarm_hold` steps and falls `alarm_release` steps after it drops; the three values are
        tuned out-of-fold on the train split (docs/intent.md).
        """
        if score is None:
            score = self.step_scores(steps)
        lane = steps["lane"].fill_null(-1).to_numpy() \
            if self.alarm_refractory and "lane" in steps.columns else None
        return detector_alarms(score, steps["seg"].to_numpy(), self.alarm_threshold,
                               self.alarm_hold, self.alarm_release, lane=lane,
                               refractory=self.alarm_refractory)

    def step_scores(self, steps: pl.DataFrame) -> np.ndarray:
        """The detector's score of each time step: its step classifier when it has one."""
        if self.detector is None:
            return self.decision(steps)
        return _score(self.detector, self._matrix(steps, "<steps>"))

    # -- persistence ------------------------------------------------------------------------

    def save(self, out_dir: str | Path | outputs.Output, *, metrics: pl.DataFrame | None = None,
             summary: dict[str, Any] | None = None, force: bool = False) -> Path:
        """Write the model (skops files + `model.json`) and, when given, the metrics beside it.

        The files are staged together and swapped in as one (`pipelines.outputs`), so a reader
        never sees the model.json of one training beside the skops files of another.
        """
        dest = out_dir.dest if isinstance(out_dir, outputs.Output) else Path(out_dir)
        with outputs.target(out_dir, "train", force=force) as target, \
                target.update() as stage:
            self._write(stage, metrics, summary)
        return dest / MODEL_FILE

    def _write(self, out: Path, metrics: pl.DataFrame | None, summary: dict[str, Any] | None
               ) -> None:
        import skops.io as sio

        files = {"pooled": "pooled.skops"}
        contracts.write_bytes_atomic(sio.dumps(self.pooled), out / files["pooled"])
        driver_files = {}
        for i, (driver, est) in enumerate(sorted(self.drivers.items())):
            name = f"driver-{i:03d}.skops"
            contracts.write_bytes_atomic(sio.dumps(est), out / name)
            driver_files[driver] = name
        detector = {"threshold": self.alarm_threshold, "hold_steps": self.alarm_hold,
                    "release_steps": self.alarm_release,
                    "refractory_steps": self.alarm_refractory}
        if self.detector is not None:
            detector["estimator"] = "detector.skops"
            contracts.write_bytes_atomic(sio.dumps(self.detector), out / "detector.skops")
        if self.direction is not None:
            files["direction"] = "direction.skops"
            contracts.write_bytes_atomic(sio.dumps(self.direction), out / files["direction"])
        if metrics is not None:
            contracts.write_parquet_atomic(metrics, out / "metrics.parquet")
        if summary is not None:
            contracts.write_bytes_atomic(
                (json.dumps(summary, indent=2, default=_jsonable) + "\n").encode(),
                out / "metrics.json")
        doc = {
            "format": "ers-intent-model",
            "format_version": FORMAT_VERSION,
            "ers_version": __version__,
            "classifier": self.classifier,
            "params": self.params,
            "features": self.features,
            "classes": list(CLASSES),
            "dt": self.dt,
            "decision_threshold": self.decision_threshold,
            "detector": detector,
            "pooled": files["pooled"],
            "drivers": driver_files,
            "direction": files.get("direction"),
            "trusted_types": TRUSTED_TYPES,
            **({"mode_set": self.mode_set} if self.mode_set is not None else {}),
            **({fingerprint.METADATA_KEY: self.fitted_on} if self.fitted_on else {}),
        }
        contracts.write_bytes_atomic((json.dumps(doc, indent=2, default=_jsonable) + "\n")
                                     .encode(), out / MODEL_FILE)


def load_model(model_dir: str | Path, *, read: Any = None) -> IntentModel:
    """Read a model saved by `IntentModel.save`, refusing other format versions.

    Loading never executes code from the files: skops reconstructs only default-trusted
    scikit-learn/numpy types plus `TRUSTED_TYPES`, and refuses anything else. `read(file)`
    replaces skops' loader for each estimator file (the report's numpy one,
    pipelines/report/numpy_classifiers.py).
    """
    import zipfile

    untrusted: list[type] = []
    if read is None:
        def read(file: Path) -> Any:
            # imported at the first estimator file, after model.json passed its checks: skops
            # brings every scikit-learn estimator (2-3 s of CPU) that a bad model.json never needs
            import skops.io as sio
            from skops.io.exceptions import UntrustedTypesFoundException

            untrusted[:] = [UntrustedTypesFoundException]
            return sio.load(file, trusted=TRUSTED_TYPES)

    path = Path(model_dir)
    meta_path = path / MODEL_FILE if path.is_dir() or not path.suffix else path
    try:
        doc = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise InputError("no intent model here (model.json missing)", file=meta_path) from None
    except UnicodeDecodeError as exc:
        raise InputError("model.json is not UTF-8 text", file=meta_path,
                         offset=exc.start) from None
    except (json.JSONDecodeError, RecursionError) as exc:
        raise InputError(f"model.json is not valid JSON ({str(exc)[:200]})",
                         file=meta_path) from None
    if not isinstance(doc, dict) or doc.get("format") != "ers-intent-model":
        raise InputError("not an ers intent model file (its key 'format' is not "
                         "'ers-intent-model')", file=meta_path, column="format")
    version = doc.get("format_version")
    if version != FORMAT_VERSION:
        raise InputError(f"model format version {version!r} is not supported; this ers reads "
                         f"version {FORMAT_VERSION} (retrain with `ers train`)", file=meta_path,
                         column="format_version")
    base = meta_path.parent
    manifest = outputs.verify(base)

    def one(name: Any) -> Any:
        if not isinstance(name, str) or not name or Path(name).name != name \
                or name.startswith(".") or (manifest is not None and name not in manifest["files"]):
            raise InputError(f"model.json names {str(name)[:80]!r}, not a file of this model "
                             f"folder", file=meta_path)
        file = base / name
        try:
            return read(file)
        except FileNotFoundError:
            raise InputError("model file missing", file=file) from None
        except (*untrusted, zipfile.BadZipFile, ValueError, KeyError, TypeError,
                AttributeError, OSError) as exc:
            raise InputError(f"refusing to load model file ({type(exc).__name__}: {exc})",
                             file=file) from None

    def field(key: str, kind: type | tuple, default: Any = None) -> Any:
        value = doc.get(key, default)
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
            raise InputError(f"model.json field {key!r} is {type(value).__name__}, expected "
                             f"{' or '.join(k.__name__ for k in kinds)}", file=meta_path,
                             column=key)
        return value

    for key in ("classifier", "features", "pooled"):
        if key not in doc:
            raise InputError(f"model.json lacks key {key!r}", file=meta_path)
    features = field("features", list)
    if not features or not all(isinstance(f, str) and f.isprintable() and 0 < len(f) <= 256
                               for f in features):
        raise InputError("model.json field 'features' must be a non-empty list of column "
                         "names", file=meta_path, column="features")
    detector, drivers = field("detector", dict, {}), field("drivers", dict, {})
    try:
        dt = float(field("dt", (int, float), 0.1))
        threshold = float(detector.get("threshold", 0.0))
        hold, release = int(detector.get("hold_steps", 1)), int(detector.get("release_steps", 0))
        refractory = int(detector.get("refractory_steps", 0))
        decision_threshold = float(doc.get("decision_threshold", 0.0))
    except (TypeError, ValueError):
        raise InputError("model.json field 'detector' holds a value that is not a number",
                         file=meta_path, column="detector") from None
    for key, fine in (("dt", 0 < dt <= 1e3), ("detector", math.isfinite(threshold)
                                               and hold >= 1 and release >= 0
                                               and refractory >= 0),
                      ("decision_threshold", math.isfinite(decision_threshold))):
        if not fine:
            raise InputError(f"model.json field {key!r} holds an impossible {key} value",
                             file=meta_path, column=key)
    mode_set = _mode_set_field(doc.get("mode_set"), meta_path)
    if field("classifier", str) not in CLASSIFIERS:
        raise InputError(f"model.json field 'classifier' is {doc['classifier'][:40]!r}, not "
                         f"one of {', '.join(CLASSIFIERS)}", file=meta_path, column="classifier")
    model = IntentModel(classifier=field("classifier", str), params=field("params", dict, {}),
                        features=features, pooled=one(doc["pooled"]),
                        drivers={str(d): one(n) for d, n in drivers.items()}, dt=dt,
                        alarm_threshold=threshold, alarm_hold=hold, alarm_release=release,
                        alarm_refractory=refractory,
                        decision_threshold=decision_threshold,
                        detector=one(detector["estimator"]) if detector.get("estimator")
                        else None,
                        direction=one(doc["direction"]) if doc.get("direction") else None,
                        fitted_on=doc.get(fingerprint.METADATA_KEY)
                        if isinstance(doc.get(fingerprint.METADATA_KEY), dict) else None,
                        mode_set=mode_set)
    if model.direction is not None and not (
            hasattr(model.direction, "predict")
            and set(getattr(model.direction, "classes_", ())) <= {"left", "right"}
            and getattr(model.direction, "n_features_in_", len(features)) == len(features)):
        raise InputError("the direction model is not a left/right classifier of the model's "
                         f"{len(features)} features", file=base / str(doc["direction"]))
    for name, est in [(doc["pooled"], model.pooled), *zip(drivers.values(),
                                                          model.drivers.values())]:
        scores = hasattr(est, "decision_function") or hasattr(est, "predict_proba")
        n_in = getattr(est, "n_features_in_", len(features))
        if not (hasattr(est, "predict") and scores) or n_in != len(features):
            raise InputError(f"{type(est).__name__} is not a classifier of the model's "
                             f"{len(features)} features", file=base / name)
    return model


def _mode_set_field(value: Any, meta_path: Path) -> dict[str, Any] | None:
    """model.json's `mode_set` checked: absent (models before mode sets) or a miss rate in
    (0, 0.5) and two bounds, each a finite number or null."""
    if value is None:
        return None
    ok = isinstance(value, dict) and isinstance(value.get("miss"), (int, float)) \
        and not isinstance(value.get("miss"), bool) and 0 < value["miss"] < 0.5
    for key in ("lane_keep_max", "lane_change_min"):
        b = value.get(key) if isinstance(value, dict) else None
        ok = ok and key in value and (b is None or isinstance(b, (int, float))
                                      and not isinstance(b, bool) and math.isfinite(b))
    if not ok:
        raise InputError("model.json field 'mode_set' must hold 'miss' in (0, 0.5) and "
                         "'lane_keep_max', 'lane_change_min' (numbers or null)",
                         file=meta_path, column="mode_set")
    return dict(value)


def _score(est: Any, X: np.ndarray) -> np.ndarray:
    if hasattr(est, "decision_function"):
        return np.asarray(est.decision_function(X), dtype=float)
    return np.asarray(est.predict_proba(X)[:, 1], dtype=float) - 0.5


def conformal_mode_set(score: np.ndarray, y: np.ndarray, miss: float) -> dict[str, Any]:
    """Class-conditional split-conformal thresholds over out-of-fold scores `score` of windows
    labelled `y` (1: lane_change), so that a new window of either mode misses its mode's set
    with probability at most `miss` (exchangeable with these windows).

    With n windows of a mode and k = floor(miss (n + 1)): `lane_change_min` is the k-th
    smallest lane_change score, `lane_keep_max` the k-th largest lane_keep score; None (the
    mode always in) when k = 0. Every window of a mode weighs the same (the lane_keep windows
    are a uniform subsample, whose one weight leaves a quantile within the mode unchanged).
    """
    if not 0.0 < miss < 0.5:
        raise UsageError(f"[train] mode_set_miss must lie in (0, 0.5), got {miss}")
    y = np.asarray(y) == 1
    score = np.asarray(score, dtype=float)

    def kth(values: np.ndarray) -> float | None:
        k = math.floor(miss * (len(values) + 1) + 1e-9)
        return float(np.sort(values)[k - 1]) if k >= 1 else None

    change_min = kth(score[y])
    keep_max = kth(-score[~y])
    return {"miss": float(miss), "lane_keep_max": None if keep_max is None else -keep_max,
            "lane_change_min": change_min,
            "n_lane_keep": int((~y).sum()), "n_lane_change": int(y.sum())}


def mode_set_members(score: np.ndarray, threshold: float, mode_set: dict[str, Any]
                     ) -> np.ndarray:
    """(n, 2) membership of `CLASSES` in each score's mode set: the modes within
    `conformal_mode_set`'s bounds, and always the boundary's mode (`score > threshold`), so
    that a score in neither bound gets that one mode and a set never scores worse than the
    boundary's single mode (its hull holds that mode's tube)."""
    score = np.asarray(score, dtype=float)
    keep_max, change_min = mode_set.get("lane_keep_max"), mode_set.get("lane_change_min")
    point = score > threshold
    keep = np.ones(score.shape, bool) if keep_max is None else ~point | (score <= keep_max)
    change = np.ones(score.shape, bool) if change_min is None else point | (score >= change_min)
    return np.stack([keep, change], axis=1)


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if hasattr(value, "item"):
        return value.item()
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


# ---------------------------------------------------------------------------------------------
# training


def train_intent(windows: pl.DataFrame | str | Path, *,
                 frames: pl.DataFrame | str | Path | None = None,
                 classifier: str = "auto", cv_folds: int = 5, seed: int = 0,
                 per_driver: bool = False, max_train_samples: int | None = None,
                 early_tolerance: float | None = None, detector_min_lead: float | None = None,
                 max_tuning_steps: int | None = None,
                 segment_settings: dict[str, Any] | None = None,
                 boundary: str | None = None, detector: str | None = None,
                 detector_classifier: str | None = None,
                 detector_motion_lead: float | None = None,
                 detector_false_alarm_budget: float | None = None,
                 detector_max_samples: int | None = None,
                 detector_refractory: float | None = None,
                 mode_set_miss: float | None = None,
                 fitted_on: dict[str, Any] | None = None
                 ) -> tuple[IntentModel, pl.DataFrame, dict[str, Any]]:
    """Fit theta on the train split, score it on the test split; see the module docstring.

    Returns the model, a metrics table (one row per predictor: `pooled`, and `per_driver` when
    asked) and a JSON-able summary including the CV scores of every candidate. The lead-time
    evaluation (needs `frames`) rebuilds the per-step timeline with `segment_settings` (default:
    the `[segment]` config with the windows' `dt`). `frames` may be a frames file or folder,
    read one log at a time. `fitted_on`: the windows' training fingerprint when the caller
    took it (`read_windows`, whose windows carry no x, y); else it is taken from `windows`.
    `windows` may also be a windows file or folder: read here with `read_windows` (and its
    fingerprint), so that no caller holds the table and it is freed as it is split.
    """
    import tempfile

    from threadpoolctl import threadpool_limits

    # One BLAS/OpenMP thread: scikit-learn's OpenMP models (gradient boosting) slow down by an
    # order of magnitude when their threads compete with other processes for a few cores.
    # The spill folder holds the per-log step tables until they are scored (`_step_tables`).
    with threadpool_limits(limits=1), tempfile.TemporaryDirectory(prefix="ers-steps-") as spill:
        return _train(windows, spill=Path(spill), frames=frames, classifier=classifier,
                      cv_folds=cv_folds, seed=seed, per_driver=per_driver,
                      max_train_samples=max_train_samples,
                      early_tolerance=early_tolerance, detector_min_lead=detector_min_lead,
                      max_tuning_steps=max_tuning_steps, segment_settings=segment_settings,
                      boundary=boundary, detector=detector,
                      detector_classifier=detector_classifier,
                      detector_motion_lead=detector_motion_lead,
                      detector_false_alarm_budget=detector_false_alarm_budget,
                      detector_max_samples=detector_max_samples,
                      detector_refractory=detector_refractory, mode_set_miss=mode_set_miss,
                      fitted_on=fitted_on)


#: window columns `train_intent` reads beside the features (and `window_id`, x, y for the
#: training fingerprint)
TRAIN_COLUMNS = ("log_id", "agent_id", "driver_id", "t0", "mode", "split", "dt", "direction",
                 contracts.EXCLUDED_COLUMN)

#: rows scored at a time (test windows, test steps): one float64 matrix of this many rows and
#: the pipeline's scaled copy, not of the whole table (the 10 M-row figures,
#: docs/benchmarks-segment.md). Every model scores a row alone, and the chunks start at
#: multiples of 64 rows, so each row meets the same BLAS kernel as in one pass over the
#: table (a linear model's X @ w differs in the last bit when rows are grouped otherwise):
#: the scores are bit for bit those of the whole table.
SCORE_CHUNK = 200_000


def read_windows(source: str | Path) -> tuple[pl.DataFrame, dict[str, Any] | None]:
    """The windows `train_intent` models, and their training fingerprint read from the files.

    The fingerprint is taken over every window (`excluded` ones too) with the positions read
    a row group at a time; the table returned holds only `TRAIN_COLUMNS` and the features,
    so training holds no positions (two thirds of the bytes), and its `excluded` rows stay
    (`train_intent` leaves them out as it splits the table, with no second copy of it:
    `contracts.modelled` would make one). For stdin, files of
    different columns, or files whose train windows are not in id order: the whole table and
    None (`train_intent` then takes the fingerprint from the table)."""
    import pyarrow.parquet as pq

    if str(source) == contracts.STDIO:
        return contracts.read_table(source, contracts.WINDOWS), None
    files = contracts.resolve_parquet(source, contracts.WINDOWS)
    try:
        schemas = {tuple(pq.read_schema(f).names) for f in files}
    except (OSError, ValueError):  # not Parquet, cut short: `read_table` names the damage
        schemas = set()
    if len(schemas) != 1:  # files of other layouts: read whole, as `read_table` joins them
        return contracts.read_table(source, contracts.WINDOWS), None
    names = [n for n in schemas.pop()
             if n in (*TRAIN_COLUMNS, "window_id") or n.startswith(contracts.FEATURE_PREFIX)]
    windows = contracts.read_table(source, contracts.WINDOWS, columns=names)
    modes = sorted(set(windows.filter(pl.col("split") == "train")["mode"].to_list()))
    fitted_on = fingerprint.train_fingerprint_from_files(files, windows, modes)
    if fitted_on is None:
        del windows
        return contracts.read_table(source, contracts.WINDOWS), None
    return windows.drop("window_id"), fitted_on


def _train(windows, *, spill, frames, classifier, cv_folds, seed, per_driver, max_train_samples,
           early_tolerance, detector_min_lead, max_tuning_steps, segment_settings, boundary,
           detector, detector_classifier, detector_motion_lead, detector_false_alarm_budget,
           detector_max_samples, detector_refractory, mode_set_miss=None, fitted_on=None):
    conf = {**defaults()["train"], **{k: v for k, v in dict(
        boundary=boundary, detector=detector, detector_classifier=detector_classifier,
        detector_motion_lead=detector_motion_lead,
        detector_false_alarm_budget=detector_false_alarm_budget,
        detector_max_samples=detector_max_samples,
        detector_refractory=detector_refractory,
        mode_set_miss=mode_set_miss).items() if v is not None}}
    detector_motion_lead = conf["detector_motion_lead"]

    started = time.perf_counter()
    if max_train_samples is None:
        max_train_samples = conf["max_train_samples"]
    early_tolerance = conf["early_tolerance"] if early_tolerance is None else early_tolerance
    if detector_min_lead is None:
        detector_min_lead = conf["detector_min_lead"]
    if max_tuning_steps is None:
        max_tuning_steps = conf["max_tuning_steps"]
    if classifier not in (*CLASSIFIERS, "auto"):
        raise UsageError(f"unknown classifier {classifier!r}; expected one of "
                         f"{', '.join(CLASSIFIERS)}, auto")
    if cv_folds < 2:
        raise UsageError(f"cv_folds must be at least 2, got {cv_folds}")
    if isinstance(windows, (str, Path)):
        windows, read_on = read_windows(windows)
        fitted_on = read_on if fitted_on is None else fitted_on
    # as `ers fit` records its sets' windows: over the table as given, excluded rows included
    if fitted_on is None:
        fitted_on = fingerprint.train_fingerprint(windows, sorted(set(
            windows.filter(pl.col("split") == "train")["mode"].to_list())))
    features = contracts.feature_columns(windows)
    if not features:
        raise InputError("windows carry no f_* feature columns; run `ers segment`",
                         file="<windows>")
    # `contracts.modelled` (the excluded rows left out) as the table is split, not as a copy
    modelled = ~windows.get_column(contracts.EXCLUDED_COLUMN).fill_null(False) \
        if contracts.EXCLUDED_COLUMN in windows.columns else None
    dt = float(windows["dt"][0] if modelled is None else windows["dt"].filter(modelled)[0]) \
        if (windows.height if modelled is None else modelled.any()) else 0.1
    split_of = windows.select("log_id", "agent_id", "split")
    split_of = (split_of if modelled is None else split_of.filter(modelled)).unique(
        ["log_id", "agent_id"])
    # Of the train split only the sampled windows' features are modelled (every lane_change
    # among them, `_subsample`): its other columns are copied, its features only when the
    # per-driver models need them. Copies of the whole table and its halves would hold twice
    # its memory (the allocator keeps freed pages for seconds).
    split = windows.get_column("split")
    in_train, in_test = ((split == name).fill_null(False) for name in ("train", "test"))
    del split
    if modelled is not None:
        in_train, in_test = in_train & modelled, in_test & modelled
    columns = [c for c in windows.columns if c != contracts.EXCLUDED_COLUMN]
    train = windows.select(columns if per_driver else
                           [c for c in columns if c not in features]).filter(in_train)
    test = windows.select(columns).filter(in_test)
    train_index = np.flatnonzero(in_train.to_numpy())
    del in_train, in_test
    horizon = int(test["x"].list.len().max()) - 1 if "x" in test.columns and test.height \
        else None
    y_train = (train["mode"] == "lane_change").to_numpy().astype(int)
    if y_train.sum() == 0 or y_train.sum() == len(y_train):
        raise InputError("the train split needs windows of both modes (lane_keep and "
                         "lane_change)", file="<windows>", column="mode")
    _check_features(windows, features, rows=train_index)
    probe = IntentModel(classifier="", params={}, features=features, pooled=None)
    groups = np.asarray(split_groups(train, "driver").to_list(), dtype=object)
    fit_rows = _subsample(y_train, max_train_samples, seed)
    train_fit = windows.select(columns)[train_index[fit_rows]]
    del windows, train_index
    X_fit = probe._matrix(train_fit)
    n_train = train.height
    if not per_driver:
        del train

    # The per-step timeline next, before the classifiers fill the heap: its tables are the
    # largest this stage builds, and only the two step tables are kept (the test one spilled).
    timings: dict[str, float] = {}
    steps = None
    tick = time.perf_counter()
    if frames is not None and test.height:
        opts = dict(segment_settings or segment_options())
        opts["dt"] = dt
        if horizon is None:     # windows read without positions: the steps they were cut to
            horizon = round(float(opts["horizon"]) / dt)
        steps = _step_tables(frames, opts, split_of, early_tolerance, max_tuning_steps, seed,
                             spill=spill, features=features)
    del split_of
    timings["timeline"] = round(time.perf_counter() - tick, 3)
    families = _families(seed)
    names = list(CLASSIFIERS) if classifier == "auto" else [classifier]
    cv_results, best = [], None
    for name in names:
        tick = time.perf_counter()
        est, grid = families[name]
        score, params, table = _grid_search(est, grid, X_fit,
                                            y_train[fit_rows], groups[fit_rows], cv_folds, seed)
        cv_results.extend({"classifier": name, **row} for row in table)
        timings[f"cv_{name}"] = round(time.perf_counter() - tick, 3)
        log.info("intent: %s best CV balanced accuracy %.3f with %s (%.1f s)", name, score,
                 params, timings[f"cv_{name}"])
        if best is None or score > best[0] + 1e-12:
            best = (score, name, params)
    cv_score, chosen, params = best
    pooled = fit_model(families[chosen][0], params, X_fit, y_train[fit_rows])

    drivers = {}
    if per_driver:
        train_drivers = np.asarray(train["driver_id"].to_list(), dtype=object)
        for driver in sorted({d for d in train_drivers if d is not None}):
            rows = np.flatnonzero(train_drivers == driver)
            counts = np.bincount(y_train[rows], minlength=2)
            if counts.min() < MIN_PER_DRIVER:
                log.info("intent: driver %s has too few windows of one mode (%d/%d); uses the "
                         "pooled model", driver, counts[0], counts[1])
                continue
            drivers[driver] = fit_model(families[chosen][0], params,
                                        probe._matrix(train[rows]), y_train[rows])
        del train
    # every lane_change window is in `fit_rows` (`_subsample`): the direction model's rows
    model = IntentModel(classifier=chosen, params=params, features=features, pooled=pooled,
                        drivers=drivers, dt=dt,
                        direction=_direction_model(train_fit, X_fit, seed), fitted_on=fitted_on)

    # the window boundary: the threshold with the best out-of-fold accuracy on the train
    # split at its own class prior (the subsampled lane_keep windows weigh for all of them)
    tick = time.perf_counter()
    boundary = conf["boundary"]
    if boundary not in BOUNDARIES:
        raise UsageError(f"[train] boundary must be one of {', '.join(BOUNDARIES)}; got "
                         f"{boundary!r}")
    mode = conf["detector"]
    if mode not in ("auto", "window", "steps"):
        raise UsageError(f"[train] detector must be auto, window or steps; got {mode!r}")
    oof_w, oof_window_steps = _out_of_fold_windows(
        families[chosen][0], params, X_fit, y_train[fit_rows], groups[fit_rows],
        cv_folds, seed, steps=steps[0] if steps is not None else None, features=features)
    threshold, window_tuning = _tune_boundary(
        oof_w, y_train[fit_rows], weight_keep=(y_train == 0).sum()
        / max(1, (y_train[fit_rows] == 0).sum()),
        fixed=0.0 if boundary == "balanced" else None, rule=boundary)
    model.decision_threshold = threshold
    window_tuning["boundary"] = boundary
    # the conformal mode sets over the same out-of-fold scores (every subsampled lane_keep
    # window weighs alike, so the boundary's weight leaves their quantile as it is)
    model.mode_set = conformal_mode_set(oof_w, y_train[fit_rows], float(conf["mode_set_miss"]))
    timings["boundary_tuning"] = round(time.perf_counter() - tick, 3)
    log.info("intent: window boundary %.3f (train out-of-fold: %s)", model.decision_threshold,
             window_tuning)
    # the window metrics now, so that the detector phase holds only what the test windows'
    # detection verdict reads of them
    predictors = [("pooled", False)] + ([("per_driver", True)] if per_driver else [])
    window_rows = {label: _window_metrics(model, test, use_drivers)
                   for label, use_drivers in predictors}
    n_test = test.height
    test = test.select("log_id", "agent_id", "t0", "mode")

    steps_test = None
    tick = time.perf_counter()
    if steps is not None:
        steps_train, steps_test = steps
        # the detector's own classifier, fitted on time steps (a change from shortly before
        # its crossing to its end vs lane keeping), so it reads the motion of a change under
        # way and not only the scene at its start
        det_family = conf["detector_classifier"]
        budget = float(conf["detector_false_alarm_budget"])
        model.alarm_refractory = refractory = max(0, round(float(
            conf["detector_refractory"]) / model.dt))
        if det_family == "same":
            det_est, det_params = families[chosen][0], params
        elif det_family in CLASSIFIERS:
            det_est = families[det_family][0]
            det_params = {k: v[0] for k, v in families[det_family][1][0].items()}
        else:
            raise UsageError(f"[train] detector_classifier must be one of "
                             f"{', '.join(CLASSIFIERS)}, same; got {det_family!r}")
        candidates = {}
        if mode in ("auto", "window"):
            candidates["window"] = (None, _tune_detector(
                oof_window_steps, steps_train, detector_min_lead, budget, refractory))
        sample, ys = _step_sample(steps_train, int(conf["detector_max_samples"]), seed,
                                  detector_motion_lead)
        if mode in ("auto", "steps") and 0 < ys.sum() < len(ys):
            Xs = steps_train.rows[sample].select(features).to_numpy()
            gs = np.asarray(split_groups(steps_train.rows[sample], "driver").to_list(),
                            dtype=object)
            oof = _out_of_fold_scores(det_est, det_params, features, Xs, ys, gs,
                                      steps_train, cv_folds, seed)
            candidates["steps"] = ((det_est, det_params, Xs, ys),
                                   _tune_detector(oof, steps_train, detector_min_lead, budget,
                                                  refractory))
        if not candidates:      # steps asked for, but the train steps lack one class
            candidates["window"] = (None, _tune_detector(
                oof_window_steps, steps_train, detector_min_lead, budget, refractory))

        def rank(item):
            return (*_detector_key(item[1][1][3], detector_min_lead, budget),
                    item[0] == "window")

        source, (fit_args, tuned) = max(candidates.items(), key=rank)
        if fit_args is not None:
            model.detector = fit_model(*fit_args)
        model.alarm_threshold, model.alarm_hold, model.alarm_release, tuning = tuned
        tuning = {**tuning, "source": source,
                  "candidates": {k: v[1][3] for k, v in candidates.items()}}
        timings["detector_tuning"] = round(time.perf_counter() - tick, 3)
        log.info("intent: detector threshold %.3f, hold %d, release %d step(s) (train "
                 "out-of-fold: %s; %.1f s)", model.alarm_threshold, model.alarm_hold,
                 model.alarm_release, tuning, timings["detector_tuning"])
    else:
        tuning = None
    rows = []
    for label, use_drivers in predictors:
        row = {"predictor": label, "classifier": chosen, "n_train": n_train,
               "n_test": n_test, "cv_balanced_accuracy": cv_score}
        row.update(window_rows[label])
        if steps_test is None:
            row.update(_Steps.empty())
        else:
            score = steps_test.scores(
                model.step_scores if model.detector is not None
                else lambda part, d=use_drivers: model.decision(part, per_driver=d),
                chunk=_chunk(model, use_drivers and model.detector is None))
            alarm = model.alarms(steps_test.rows, score)
            row.update(steps_test.evaluate(alarm))
            row.update(steps_test.window_detection(alarm, test, horizon))
            raw = steps_test.evaluate(score > 0)
            row.update({"raw_" + k: raw[k] for k in ("lead_time_median",
                                                     "false_alarms_per_minute")})
        row.update(alarm_threshold=model.alarm_threshold,
                   alarm_hold_s=model.alarm_hold * model.dt,
                   alarm_release_s=model.alarm_release * model.dt)
        rows.append(row)
    metrics = pl.DataFrame(rows, schema=METRICS_SCHEMA)
    summary = {
        "classifier": chosen, "params": params, "features": features,
        "per_driver_models": sorted(drivers), "cv_folds": cv_folds,
        "cv_samples": len(fit_rows), "cv": cv_results, "window_boundary": window_tuning,
        "detector_tuning": tuning, "mode_set": model.mode_set,
        "metrics": {r["predictor"]: {k: v for k, v in r.items() if k != "predictor"}
                    for r in rows},
        "timings": timings,
        "seconds": round(time.perf_counter() - started, 3),
    }
    return model, metrics, summary


def _chunk(model: IntentModel, per_driver: bool) -> int | None:
    """`SCORE_CHUNK`, or one pass when per-driver models score: each scores its driver's
    rows gathered from the whole table, as it did before chunks."""
    return None if per_driver and model.drivers else SCORE_CHUNK


def _check_features(df: pl.DataFrame, features: list[str], source: str = "<windows>",
                    rows: np.ndarray | None = None) -> None:
    """The error `IntentModel._matrix` of the table (of its `rows`: the row numbers then count
    those) raises at its first non-finite value in row-major order, found a column at a time
    so that no matrix of the table is built."""
    first = None
    for j, name in enumerate(features):
        s = df.get_column(name)
        values = (s if s.dtype == pl.Float64 else s.cast(pl.Float64)).to_numpy()
        bad = np.flatnonzero(~np.isfinite(values if rows is None else values[rows]))
        del values
        if len(bad) and (first is None or bad[0] < first[0]):
            first = (int(bad[0]), j)
    if first is not None:
        raise InputError("feature value is null, NaN or infinite", file=source,
                         row=first[0], column=features[first[1]])


def scores_in_chunks(fn, df: pl.DataFrame, chunk: int | None = SCORE_CHUNK) -> np.ndarray:
    """`fn(rows)` (a score per row) over `df` a slice of `chunk` rows at a time (None: one
    pass): the scores of `fn(df)` (`SCORE_CHUNK`) with one chunk's matrices held."""
    return _chunked_scores(fn, [df], chunk)


def _chunked_scores(fn, tables, chunk: int | None) -> np.ndarray:
    """`scores_in_chunks` over the rows of `tables` (an iterable, one table at a time) taken
    as one table: chunks of `chunk` rows from its first row, across the tables' bounds."""
    if chunk is not None and chunk % 64:
        raise ValueError(f"score chunks must be a multiple of 64 rows, got {chunk}")
    out, held, n_held = [], [], 0
    for df in tables:
        held.append(df)
        n_held += df.height
        while chunk is not None and n_held >= chunk:
            block = pl.concat(held, how="vertical_relaxed") if len(held) > 1 else held[0]
            out.append(np.asarray(fn(block.slice(0, chunk)), dtype=float))
            rest = block.slice(chunk)
            held, n_held = [rest], rest.height
            del block
    if held and (n_held or not out):     # the last rows (or an empty table's one call)
        rest = pl.concat(held, how="vertical_relaxed") if len(held) > 1 else held[0]
        out.append(np.asarray(fn(rest), dtype=float))
    return np.concatenate(out) if len(out) > 1 else out[0] if out else np.zeros(0)


def _direction_model(train: pl.DataFrame, X: np.ndarray, seed: int) -> Any:
    """Left or right, given a lane change: a logistic regression on the window features of the
    train split's lane_change windows (lateral motion and lane gains tell the side well; one
    side only gives a constant classifier). None when the windows carry no direction."""
    from sklearn.dummy import DummyClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    if "direction" not in train.columns:
        return None
    side = train["direction"].to_numpy().astype(object)
    rows = np.flatnonzero((train["mode"] == "lane_change").to_numpy()
                          & np.isin(side, ["left", "right"]))
    if rows.size == 0:
        return None
    y = side[rows].astype(str)
    if np.unique(y).size == 1:
        return DummyClassifier(strategy="most_frequent").fit(X[rows], y)
    est = make_pipeline(StandardScaler(), LogisticRegression(max_iter=1000, random_state=seed))
    return est.fit(X[rows], y)


def _subsample(y: np.ndarray, cap: int, seed: int) -> np.ndarray:
    """All lane_change rows and a seeded sample of lane_keep rows, at most `cap` in total."""
    change = np.flatnonzero(y == 1)
    keep = np.flatnonzero(y == 0)
    room = max(cap - len(change), len(change))
    if len(keep) > room:
        keep = np.sort(np.random.default_rng(seed).choice(keep, size=room, replace=False))
    return np.sort(np.concatenate([change, keep]))


def _step_sample(steps: "_Steps", cap: int, seed: int, motion_lead: float) -> tuple[
        np.ndarray, np.ndarray]:
    """Seeded rows of the train steps to fit the detector on, and their labels.

    Positives are the steps of each signalled change from `motion_lead` seconds before its
    crossing to its end (what a detector can see: the car moving towards the line), negatives
    the `lane_keep` steps; the earlier steps after the blinker onset (the scene alone) and the
    excluded ones are left out. Up to `cap` of each, drawn by `seed`."""
    rng = np.random.default_rng(seed)
    mark = np.zeros(steps.n + 1, dtype=np.int64)
    ok = ~(np.isnan(steps.cross.astype(float)) | np.isnan(steps.hi.astype(float)))
    back = round(motion_lead / steps.dt)
    for c, h in zip(steps.cross[ok].astype(np.int64), steps.hi[ok].astype(np.int64)):
        lo = c
        while lo > 0 and c - lo < back and steps.seg[lo - 1] == steps.seg[c]:
            lo -= 1
        mark[lo] += 1
        mark[h + 1] -= 1
    pos = (np.cumsum(mark)[:-1] > 0) & (steps.state == "lane_change")
    out = []
    for rows in (np.flatnonzero(pos), np.flatnonzero(steps.state == "lane_keep")):
        if len(rows) > cap:
            rows = rng.choice(rows, size=cap, replace=False)
        out.append(rows)
    rows = np.sort(np.concatenate(out))
    return rows, pos[rows].astype(int)


def _out_of_fold_windows(est, params, X, y, groups, folds, seed, steps: "_Steps | None" = None,
                         features: list[str] | None = None
                         ) -> tuple[np.ndarray, np.ndarray | None]:
    """Decision scores of the train windows, each from a model that never saw its driver.

    With `steps`, the same fold models also score the train steps of the drivers they held
    out (the window detector's out-of-fold step scores, `_out_of_fold_scores` with the same
    folds), so no fold model is fitted twice."""
    from sklearn.model_selection import StratifiedGroupKFold

    scores = np.zeros(len(y))
    step_scores, Xs, step_groups = None, None, None
    if steps is not None:
        step_groups = np.asarray(split_groups(steps.rows, "driver").to_list(), dtype=object)
        Xs = steps.rows.select(features).to_numpy()
        step_scores = np.zeros(steps.n)
    if len(set(groups.tolist())) < 2:
        fitted = fit_model(est, params, X, y)
        if steps is not None:
            log.warning("intent: one train driver; the detector is tuned in-sample")
            step_scores = _score(fitted, Xs)
        return _score(fitted, X), step_scores
    cv = StratifiedGroupKFold(n_splits=max(2, min(folds, len(set(groups.tolist())))),
                              shuffle=True, random_state=seed)
    for fit_idx, held_idx in cv.split(X, y, groups):
        if len(set(y[fit_idx].tolist())) < 2:
            continue
        fitted = fit_model(est, params, X[fit_idx], y[fit_idx])
        scores[held_idx] = _score(fitted, X[held_idx])
        if steps is not None:
            rows = np.flatnonzero(np.isin(step_groups, list(set(groups[held_idx].tolist()))))
            if len(rows):
                step_scores[rows] = _score(fitted, Xs[rows])
    return scores, step_scores


def _tune_boundary(score: np.ndarray, y: np.ndarray, weight_keep: float,
                   fixed: float | None = None, rule: str = "accuracy"
                   ) -> tuple[float, dict[str, Any]]:
    """The threshold a `rule` picks over out-of-fold scores, by an exact sweep over every cut
    between distinct scores, ties to the threshold nearest 0: `accuracy`, the best weighted
    accuracy (lane_keep rows weigh `weight_keep`, undoing their subsampling); `equal_error`,
    the smallest larger of the two classes' error rates, where they meet on the ROC curve.
    With `fixed`, that threshold and its out-of-fold figures."""
    y = np.asarray(y) == 1
    w = np.where(y, 1.0, float(weight_keep))
    cuts = np.unique(score)                      # `score > cut` is one candidate rule each
    cuts = np.concatenate([[cuts[0] - 1.0], cuts]) if len(cuts) else np.array([0.0])
    if fixed is not None:
        cuts = np.array([fixed], dtype=np.float64)
    order = np.argsort(score, kind="stable")
    s_sorted = score[order]
    # weight of positives / negatives at or below each cut
    below = np.searchsorted(s_sorted, cuts, side="right")
    cum_pos = np.concatenate([[0.0], np.cumsum(np.where(y[order], w[order], 0.0))])
    cum_neg = np.concatenate([[0.0], np.cumsum(np.where(y[order], 0.0, w[order]))])
    pos, neg = cum_pos[-1], cum_neg[-1]
    acc = ((pos - cum_pos[below]) + cum_neg[below]) / w.sum()
    tpr = (pos - cum_pos[below]) / pos if pos else np.zeros(len(cuts))
    tnr = cum_neg[below] / neg if neg else np.zeros(len(cuts))
    # a class the scores lack has no error rate to weigh
    merit = acc if rule == "accuracy" else -np.maximum(1.0 - tpr if pos else 0.0,
                                                       1.0 - tnr if neg else 0.0)
    best = np.flatnonzero(merit >= merit.max() - 1e-12)
    i = int(best[np.argmin(np.abs(cuts[best]))])
    return float(cuts[i]), {"accuracy": round(float(acc[i]), 4),
                            "balanced_accuracy": round(float(0.5 * (tpr[i] + tnr[i])), 4),
                            "recall_lane_keep": round(float(tnr[i]), 4),
                            "recall_lane_change": round(float(tpr[i]), 4)}


def _weights(est, y: np.ndarray) -> dict[str, np.ndarray]:
    """Balanced sample weights for estimators without a `class_weight` parameter."""
    if "class_weight" in est.get_params() or any(
            k.endswith("__class_weight") for k in est.get_params()):
        return {}
    from sklearn.utils.class_weight import compute_sample_weight

    return {"sample_weight": compute_sample_weight("balanced", y)}


def fit_model(est, params: dict[str, Any], X: np.ndarray, y: np.ndarray):
    """A fresh copy of `est` with `params`, fitted with balanced classes."""
    from sklearn.base import clone

    return clone(est).set_params(**params).fit(X, y, **_weights(est, y))


def _grid_search(est, grid, X, y, groups, folds, seed):
    """Grouped, stratified CV over `grid`; returns (best score, best params, all rows)."""
    from sklearn.model_selection import GridSearchCV, StratifiedGroupKFold, StratifiedKFold

    n_groups = len(set(groups.tolist()))
    minority = int(min(np.bincount(y, minlength=2)))
    if n_groups >= 2:
        n_splits = max(2, min(folds, n_groups))
        cv = StratifiedGroupKFold(n_splits=n_splits, shuffle=True, random_state=seed)
    else:
        log.warning("intent: one driver in the train split; CV is not grouped")
        cv = StratifiedKFold(n_splits=max(2, min(folds, minority)), shuffle=True,
                             random_state=seed)
    search = GridSearchCV(est, grid, scoring="balanced_accuracy", cv=cv, refit=False,
                          error_score=0.0)
    search.fit(X, y, groups=groups, **_weights(est, y))
    res = search.cv_results_
    table = [{"params": p, "balanced_accuracy": float(s)}
             for p, s in zip(res["params"], res["mean_test_score"])]
    i = int(np.nanargmax(res["mean_test_score"]))
    return float(res["mean_test_score"][i]), dict(res["params"][i]), table


def _window_metrics(model: IntentModel, test: pl.DataFrame, per_driver: bool) -> dict:
    from sklearn.metrics import (
        accuracy_score,
        balanced_accuracy_score,
        confusion_matrix,
        f1_score,
        roc_auc_score,
    )

    keys = ("accuracy", "balanced_accuracy", "f1", "roc_auc", "direction_accuracy",
            "recall_lane_keep", "recall_lane_change")
    if test.height == 0:
        return {**{k: None for k in keys}, "tn": None, "fp": None, "fn": None, "tp": None}
    y = (test["mode"] == "lane_change").to_numpy().astype(int)
    # one decision pass, a chunk of rows at a time (`predict` is this score above the boundary)
    score = scores_in_chunks(lambda part: model.decision(part, per_driver=per_driver), test,
                             _chunk(model, per_driver))
    pred = (score > model.decision_threshold).astype(int)
    tn, fp, fn, tp = confusion_matrix(y, pred, labels=[0, 1]).ravel().tolist()
    both = 0 < y.sum() < len(y)
    return {
        "accuracy": float(accuracy_score(y, pred)),
        "balanced_accuracy": float(balanced_accuracy_score(y, pred)) if both else None,
        "f1": float(f1_score(y, pred, zero_division=0.0)),
        "roc_auc": float(roc_auc_score(y, score)) if both else None,
        "tn": tn, "fp": fp, "fn": fn, "tp": tp,
        "recall_lane_keep": tn / (tn + fp) if tn + fp else None,
        "recall_lane_change": tp / (tp + fn) if tp + fn else None,
        "direction_accuracy": _direction_accuracy(model, test),
    }


def _direction_accuracy(model: IntentModel, test: pl.DataFrame) -> float | None:
    """Share of the test lane changes whose side the direction classifier names (given that
    it is a change; None without a direction classifier or directions)."""
    if model.direction is None or "direction" not in test.columns:
        return None
    changes = test.filter((pl.col("mode") == "lane_change")
                          & pl.col("direction").is_in(["left", "right"]))
    if changes.height == 0:
        return None
    side = np.asarray(model.direction.predict(model._matrix(changes)), dtype=object)
    return float((side == changes["direction"].to_numpy()).mean())


def detector_alarms(score: np.ndarray, seg: np.ndarray, threshold: float, hold: int,
                    release: int, lane: np.ndarray | None = None, refractory: int = 0
                    ) -> np.ndarray:
    """The online detector over consecutive steps (grouped by `seg`): see `_Steps.alarms`.
    With `lane` and `refractory`, no alarm is on from a lane crossing for `refractory` steps."""
    quiet = _after_crossing(lane, seg, refractory)
    above = score > threshold
    if quiet is None:
        return _release(_hold(above, seg, hold), seg, release)
    runs = _runs(seg, lane)         # a release never carries an alarm over a crossing
    return _release(_hold(above & ~quiet, runs, hold), runs, release) & ~quiet


def _runs(seg: np.ndarray, lane: np.ndarray) -> np.ndarray:
    """A number per step that changes at every segment start and every lane crossing."""
    same_prev = np.concatenate([[False], seg[1:] == seg[:-1]])
    crossed = same_prev & np.concatenate([[False], lane[1:] != lane[:-1]])
    return np.cumsum(~same_prev | crossed)


def _after_crossing(lane: np.ndarray | None, seg: np.ndarray, refractory: int
                    ) -> np.ndarray | None:
    """Steps from a change of the lane index (within a segment) to `refractory` steps after
    it: the change an alarm announced has happened, so the alarm falls and stays down while
    the vehicle settles (its wander there is no new intent). Causal: the lane of each step
    is known at that step. None when there is nothing to apply."""
    if lane is None or refractory <= 0 or not len(seg):
        return None
    n = len(seg)
    idx = np.arange(n)
    same_prev = np.concatenate([[False], seg[1:] == seg[:-1]])
    crossed = same_prev & np.concatenate([[False], lane[1:] != lane[:-1]])
    last = np.maximum.accumulate(np.where(crossed, idx, -1))
    lastc = np.maximum(last, 0)
    return (last >= 0) & (seg[lastc] == seg) & (idx - lastc < refractory)


def _hold(above: np.ndarray, seg: np.ndarray, hold: int) -> np.ndarray:
    """Steps that end a run of at least `hold` consecutive `above` steps of one segment."""
    n = len(above)
    if hold <= 1 or not n:
        return above
    idx = np.arange(n)
    same_prev = np.concatenate([[False], seg[1:] == seg[:-1]])
    start = above & ~(same_prev & np.roll(above, 1))
    since = idx - np.maximum.accumulate(np.where(start, idx, 0))
    return above & (since >= hold - 1)


def _release(on: np.ndarray, seg: np.ndarray, release: int) -> np.ndarray:
    """`on`, kept on for `release` steps after each on step, within its segment."""
    n = len(on)
    if release <= 0 or not n:
        return on
    idx = np.arange(n)
    last = np.maximum.accumulate(np.where(on, idx, -1))
    lastc = np.maximum(last, 0)
    return (last >= 0) & (seg[lastc] == seg) & (idx - lastc <= release)


def _sampled_segments(sizes: pl.DataFrame, max_steps: int, seed: int) -> np.ndarray:
    """Whole segments drawn by `seed` while their rows stay under `max_steps` (at least one);
    `sizes`: `seg`, `len` sorted by `seg`."""
    order = np.random.default_rng(seed).permutation(sizes.height)
    total = np.cumsum(sizes["len"].to_numpy()[order])
    return sizes["seg"].to_numpy()[order[: max(1, np.searchsorted(total, max_steps))]]


def _step_tables(frames, opts: dict, split_of: pl.DataFrame, early_tolerance: float,
                 max_steps: int | None, seed: int, *, spill: Path | None = None,
                 features: list[str] | None = None) -> tuple["_Steps", "_Steps"]:
    """The train and test `_Steps`, their timeline built one log at a time (`frames`: a table
    or frames files): each log's rows of train agents go to a spill file (Arrow IPC, in
    `spill`, else a temporary folder) and only the `max_steps` rows of the segments `_Steps`
    would draw are read back. With `spill`, of the test agents' rows only the `_Steps.COLUMNS`
    stay and their `features` (default: every feature column) wait in per-log spill files
    until `_Steps.scores` reads them back; without, the test rows stay whole. The same tables
    as from the whole timeline."""
    import tempfile

    if spill is None:
        with tempfile.TemporaryDirectory(prefix="ers-steps-") as tmp:
            return _spilled_step_tables(frames, opts, split_of, early_tolerance, max_steps,
                                        seed, Path(tmp), features, spill_test=False)
    return _spilled_step_tables(frames, opts, split_of, early_tolerance, max_steps, seed,
                                spill, features, spill_test=True)


def _spilled_step_tables(frames, opts, split_of, early_tolerance, max_steps, seed, spill,
                         features, spill_test: bool):
    from pipelines.segment import Timeline, timelines_by_log

    egos = {sp: split_of.filter(pl.col("split") == sp).select("log_id", "agent_id")
            for sp in ("train", "test")}
    test_rows, test_files, episodes, files, sizes, empty, dt = [], [], [], [], [], None, None
    for i, tl in enumerate(timelines_by_log(frames, **opts, keep=list(_Steps.COLUMNS),
                                            egos=split_of.select("log_id", "agent_id"))):
        dt, empty = tl.dt, tl.rows.clear() if empty is None else empty
        episodes.append(tl.episodes)
        train = tl.rows.join(egos["train"], on=["log_id", "agent_id"], how="semi")
        if train.height:
            files.append(spill / f"train-{i:06d}.arrow")
            train.write_ipc(files[-1], compression="lz4")
            sizes.append(train.group_by("seg").len())
        del train
        test = tl.rows.join(egos["test"], on=["log_id", "agent_id"], how="semi")
        del tl
        if spill_test and test.height:
            test_files.append(spill / f"test-{i:06d}.arrow")
            test.select(*_Steps.SCORE_KEYS, *(features or contracts.feature_columns(test))) \
                .write_ipc(test_files[-1], compression="lz4")
        test_rows.append(test.select(*_Steps.COLUMNS) if spill_test else test)
        del test
    eps = pl.concat(episodes, how="vertical_relaxed")
    sizes = pl.concat(sizes).sort("seg") if sizes else None
    chosen = None
    if max_steps is not None and sizes is not None and sizes["len"].sum() > max_steps:
        chosen = _sampled_segments(sizes, max_steps, seed).tolist()
    train = pl.concat([pl.read_ipc(f) if chosen is None else
                       pl.read_ipc(f).filter(pl.col("seg").is_in(chosen))
                       for f in files] or [empty], how="vertical_relaxed")
    for f in files:
        f.unlink()
    steps_train = _Steps(Timeline(train, eps, dt), split_of, "train", early_tolerance,
                         max_steps=max_steps, seed=seed)
    del train
    test = Timeline(pl.concat(test_rows, how="vertical_relaxed"), eps, dt)
    del test_rows
    del eps
    steps_test = _Steps(test, split_of, "test", early_tolerance, of_split=True)
    del test
    steps_test.spilled = test_files if spill_test else None
    return steps_train, steps_test


def _sorted_steps(rows: pl.DataFrame) -> bool:
    """Whether `rows` are in (`seg`, `k`) order, each step once."""
    seg, k = rows["seg"].to_numpy(), rows["k"].to_numpy()
    return bool(np.all((seg[1:] > seg[:-1]) | ((seg[1:] == seg[:-1]) & (k[1:] > k[:-1]))))


def _strings(col: pl.Series) -> np.ndarray:
    """`col.to_numpy()` of a string column with few distinct values (the step states): the
    same object array, whose items share one Python string per value."""
    if col.null_count():
        return col.to_numpy()
    values = col.unique().sort()
    codes = col.replace_strict(values, pl.Series(range(len(values)), dtype=pl.UInt32))
    return np.asarray(values.to_list(), dtype=object)[codes.to_numpy()]


class _Steps:
    """The per-step truth of some ego agents, and the lead-time / false-alarm rules on it."""

    #: the timeline columns it uses, beside the features
    COLUMNS = ("log_id", "agent_id", "driver_id", "seg", "k", "t", "state", "lane")
    #: what a spilled feature row carries beside the features: its step and (for the
    #: per-driver models) its driver
    SCORE_KEYS = ("seg", "k", "driver_id")
    #: files holding these steps' features when `rows` does not (`_step_tables`)
    spilled: list[Path] | None = None

    def __init__(self, tl, split_of: pl.DataFrame, split: str, early_tolerance: float,
                 max_steps: int | None = None, seed: int = 0, of_split: bool = False):
        keep = [*self.COLUMNS, *contracts.feature_columns(tl.rows)]
        rows = tl.rows.select(keep)
        if not of_split:    # `of_split`: the rows are those of the split's agents already
            egos = split_of.filter(pl.col("split") == split).select("log_id", "agent_id")
            rows = rows.join(egos, on=["log_id", "agent_id"], how="semi")
        # sorted once (the logs' timelines come sorted: no copy then); (seg, k) is unique
        self.rows = rows if _sorted_steps(rows) else rows.sort("seg", "k")
        del rows
        if max_steps is not None and self.rows.height > max_steps:
            # whole segments, drawn by seed, so runs and lane changes stay intact
            chosen = _sampled_segments(self.rows.group_by("seg").len().sort("seg"),
                                       max_steps, seed)
            self.rows = self.rows.filter(pl.col("seg").is_in(chosen.tolist()))
        self.dt = tl.dt
        rows = self.rows
        n = self.n = rows.height
        self.seg = rows["seg"].to_numpy()
        self.t = rows["t"].to_numpy()
        k = rows["k"].to_numpy()
        self.state = _strings(rows["state"])
        self.lane = rows["lane"].fill_null(-1).to_numpy()
        self.same_prev = np.concatenate([[False], self.seg[1:] == self.seg[:-1]])
        self.k = k
        early = round(early_tolerance / tl.dt)
        idx = np.arange(n)
        changing = self.state == "lane_change"
        nxt = np.minimum.accumulate(np.where(changing, idx, n)[::-1])[::-1]
        nxt_c = np.minimum(nxt, max(n - 1, 0))
        soon = (nxt < n) & (self.seg[nxt_c] == self.seg) & (k[nxt_c] - k <= early)
        self.may_start_false = (self.state == "lane_keep") & ~soon
        self.keep_minutes = float((self.state == "lane_keep").sum() * tl.dt / 60.0)

        eps = tl.episodes.filter((pl.col("kind") == "signalled")
                                 & pl.col("k_cross").is_not_null()
                                 & pl.col("seg").is_in(rows["seg"].unique().to_list()))
        key = rows.select("seg", "k").with_row_index("_r")
        lo = eps.select("seg", k=pl.max_horizontal(pl.col("k_onset") - early, 0),
                        _ko=pl.col("k_onset"))
        # the search starts `early` steps before the onset, or at the segment start
        seg_first = key.group_by("seg").agg(pl.col("k").min().alias("_k0"))
        lo = lo.join(seg_first, on="seg", how="left", maintain_order="left").with_columns(
            k=pl.max_horizontal("k", "_k0"))

        def row_of(steps: pl.DataFrame) -> np.ndarray:
            return steps.join(key, on=["seg", "k"], how="left",
                              maintain_order="left")["_r"].to_numpy()

        self.lo = row_of(lo.select("seg", "k"))
        self.hi = row_of(eps.select("seg", k=pl.col("k_end")))
        self.cross = row_of(eps.select("seg", k=pl.col("k_cross")))
        # the arrays `evaluate` reads at every one of the tuning's few hundred candidates
        ok = ~(np.isnan(self.lo.astype(float)) | np.isnan(self.hi.astype(float)))
        self._lo, self._hi, self._cross = (a[ok].astype(np.int64)
                                           for a in (self.lo, self.hi, self.cross))
        self.keep = self.state == "lane_keep"
        self.n_keep = int(self.keep.sum())

    def scores(self, fn, chunk: int | None = SCORE_CHUNK) -> np.ndarray:
        """`fn(rows)` (a score per row of a table with the features and `SCORE_KEYS`) for every
        step, in `rows` order: over `rows` a chunk at a time, or over the spilled feature rows
        read back a file at a time (in `rows` order: the logs' steps by `seg`), scored in
        chunks across the files' bounds as one table would be; None: one pass."""
        if self.spilled is None:
            return scores_in_chunks(fn, self.rows, chunk)
        keys = []

        def parts():
            for f in self.spilled:
                part = pl.read_ipc(f)
                keys.append(part.select("seg", "k"))
                yield part
                del part

        score = _chunked_scores(fn, parts(), chunk)
        if not keys:
            return np.zeros(self.n)
        got = pl.concat(keys)
        if np.array_equal(got["seg"].to_numpy(), self.seg) \
                and np.array_equal(got["k"].to_numpy(), self.k):
            return score        # the files hold the steps in `rows` order (they do)
        got = self.rows.select("seg", "k").join(
            got.with_columns(_score=pl.Series(score, dtype=pl.Float64)), on=["seg", "k"],
            how="left", maintain_order="left")
        return got["_score"].to_numpy()

    @staticmethod
    def empty() -> dict:
        keys = ("lane_changes", "detected", "lead_time_median", "lead_time_p10",
                "lead_time_p90", "false_alarms", "lane_keep_minutes", "false_alarms_per_minute",
                "lane_keep_alarm_fraction", "raw_lead_time_median",
                "raw_false_alarms_per_minute", *DETECTION_KEYS)
        return dict.fromkeys(keys)

    def alarms(self, score: np.ndarray, threshold: float, hold: int, release: int = 0,
               refractory: int = 0) -> np.ndarray:
        """Causal alarms: on once the score has been above `threshold` for `hold` consecutive
        steps, and kept on for `release` steps after that stops (so one flickering episode is
        one alarm); off for `refractory` steps from a lane crossing."""
        return detector_alarms(score, self.seg, threshold, hold, release, lane=self.lane,
                               refractory=refractory)

    def _first_alarms(self, alarm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per signalled change with a crossing: its crossing row, whether an alarm came in
        `[onset - early_tolerance, completion]`, and the lead time (-inf when none did)."""
        n = self.n
        lo, hi, cross = self._lo, self._hi, self._cross
        on = np.flatnonzero(alarm)
        at = np.searchsorted(on, lo)            # the first alarm at or after each `lo`
        first = np.where(at < len(on), on[np.minimum(at, max(len(on) - 1, 0))], n) \
            if len(on) else np.full(len(lo), n, dtype=np.int64)
        hit = first <= hi
        leads = np.where(hit, self.t[cross] - self.t[np.minimum(first, n - 1)], -math.inf)
        return cross, hit, leads

    def window_detection(self, alarm: np.ndarray, windows: pl.DataFrame, horizon: int) -> dict:
        """The detector's verdict on each window of these agents (docs/intent.md, "Detection
        accuracy"): a `lane_change` window is called right when a change crossing inside it
        [t0, t0 + horizon] was alarmed at or before its crossing (lead >= 0; a window holding
        no crossing: when any alarm is on in it); a `lane_keep` window when no step of it
        carries an alarm that counts as false (a `lane_keep` step not within `early_tolerance`
        before a change, the false-alarm rule applied to every alarm step, not only onsets)."""
        if not windows.height or not self.n:
            return dict.fromkeys(DETECTION_KEYS)
        r0, is_lc = self._window_starts(windows)
        idx = np.arange(self.n)
        seg_end = np.minimum.accumulate(np.where(np.r_[self.seg[1:] != self.seg[:-1], True],
                                                 idx, self.n)[::-1])[::-1]
        r1 = np.minimum(r0 + horizon, seg_end[r0])

        def count(mask: np.ndarray) -> np.ndarray:
            c = np.concatenate([[0], np.cumsum(mask.astype(np.int64))])
            return c[r1 + 1] - c[r0]

        cross, hit, leads = self._first_alarms(alarm)
        crossing = np.zeros(self.n, dtype=bool)
        in_time = np.zeros(self.n, dtype=bool)
        crossing[cross] = True
        in_time[cross[hit & (leads >= 0)]] = True
        lc_right = np.where(count(crossing) > 0, count(in_time) > 0, count(alarm) > 0)
        lk_right = count(alarm & self.may_start_false) == 0
        right = np.where(is_lc, lc_right, lk_right)
        rec_lc = float(right[is_lc].mean()) if is_lc.any() else None
        rec_lk = float(right[~is_lc].mean()) if (~is_lc).any() else None
        return {"detection_accuracy": float(right.mean()),
                "detection_balanced_accuracy": 0.5 * (rec_lc + rec_lk)
                if rec_lc is not None and rec_lk is not None else None,
                "detection_recall_lane_keep": rec_lk, "detection_recall_lane_change": rec_lc}

    def _window_starts(self, windows: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        """The row of each window's start step (its log, agent and the step of its t0) and
        whether it is a lane_change window, in window order, for the windows that start at a
        step here. Each agent's steps are one run of rows in `k` order (the timeline's), so a
        window is found by a search within its agent's run; the join on (log, agent, step)
        otherwise (it held ~350 MB more at 10 M rows, docs/benchmarks-segment.md)."""
        starts = windows.select(
            "log_id", "agent_id", k=(pl.col("t0") / self.dt).round().cast(pl.Int64),
            _lc=pl.col("mode") == "lane_change")
        ids = self.rows.select("log_id", "agent_id")
        first = ids.select(pl.col("log_id").ne_missing(pl.col("log_id").shift())
                           | pl.col("agent_id").ne_missing(pl.col("agent_id").shift())
                           ).to_series().to_numpy().copy()
        first[0] = True
        run = np.cumsum(first) - 1
        agents = ids.filter(pl.Series(first)).with_columns(_b=pl.int_range(pl.len()))
        k = self.k.astype(np.int64)
        k_lo, span = int(k.min()), int(k.max() - k.min()) + 1
        key = run * span + (k - k_lo)
        if agents.select("log_id", "agent_id").is_duplicated().any() \
                or not np.all(key[1:] > key[:-1]):
            rows = self.rows.select("log_id", "agent_id", "k").with_row_index("_r")
            got = starts.join(rows, on=["log_id", "agent_id", "k"], how="left",
                              maintain_order="left").filter(pl.col("_r").is_not_null())
            return got["_r"].to_numpy().astype(np.int64), got["_lc"].to_numpy()
        got = starts.join(agents, on=["log_id", "agent_id"], how="left",
                          maintain_order="left")
        b = got["_b"].fill_null(-1).to_numpy()
        wk = got["k"].fill_null(k_lo - 1).to_numpy().astype(np.int64)
        ok = (b >= 0) & (wk >= k_lo) & (wk < k_lo + span)
        want = np.where(ok, b * span + (wk - k_lo), -1)
        pos = np.minimum(np.searchsorted(key, want), len(key) - 1)
        ok &= key[pos] == want
        return pos[ok].astype(np.int64), got["_lc"].to_numpy()[ok]

    def evaluate(self, alarm: np.ndarray) -> dict:
        run_start = alarm & ~(self.same_prev & np.roll(alarm, 1))
        false = int((run_start & self.may_start_false).sum())
        cross, hit, leads = self._first_alarms(alarm)

        def pct(q: float) -> float | None:
            if not len(leads):
                return None
            v = float(np.percentile(leads, q, method="inverted_cdf"))
            return round(v, 6) if math.isfinite(v) else None

        return {
            "lane_changes": len(leads), "detected": int(hit.sum()),
            "lead_time_median": pct(50), "lead_time_p10": pct(10), "lead_time_p90": pct(90),
            "false_alarms": false, "lane_keep_minutes": self.keep_minutes,
            "false_alarms_per_minute": false / self.keep_minutes if self.keep_minutes else None,
            "lane_keep_alarm_fraction": np.count_nonzero(alarm & self.keep) / self.n_keep
            if self.n_keep else None,
        }


def _out_of_fold_scores(est, params, features, X, y, groups, steps: _Steps, folds: int,
                        seed: int) -> np.ndarray:
    """Decision scores of the train split's steps from models that never saw their driver."""
    from sklearn.model_selection import StratifiedGroupKFold

    step_groups = np.asarray(split_groups(steps.rows, "driver").to_list(), dtype=object)
    names = sorted(set(groups.tolist()))
    Xs = steps.rows.select(features).to_numpy()
    scores = np.zeros(steps.n)
    if len(names) < 2:
        log.warning("intent: one train driver; the detector is tuned in-sample")
        return _score(fit_model(est, params, X, y), Xs)
    cv = StratifiedGroupKFold(n_splits=max(2, min(folds, len(names))), shuffle=True,
                              random_state=seed)
    for fit_idx, held_idx in cv.split(X, y, groups):
        held = set(groups[held_idx].tolist())
        rows = np.flatnonzero(np.isin(step_groups, list(held)))
        if not len(rows) or len(set(y[fit_idx].tolist())) < 2:
            continue
        fitted = fit_model(est, params, X[fit_idx], y[fit_idx])
        scores[rows] = _score(fitted, Xs[rows])
    return scores


#: the detector's candidate holds and releases (lattice steps)
HOLDS = (1, 2, 3, 5, 8, 12)
RELEASES = (0, 5, 10, 20, 30, 50)


def _detector_key(res: dict, min_lead: float, budget: float) -> tuple:
    """How good a detector setting is, as a sort key (larger is better): a median lead of at
    least `min_lead` first; then false alarms within `budget` (per minute); within it, the
    smaller share of lane-keeping steps with the alarm on (an alarm held long after a change
    spoils lane-keeping windows; docs/intent.md, "Detection accuracy"), beyond it fewer false
    alarms. Without the lead, the longer lead."""
    fa = res.get("false_alarms_per_minute") or 0.0
    lead = res.get("lead_time_median")
    lead = -math.inf if lead is None else lead
    frac = res.get("lane_keep_alarm_fraction") or 0.0
    if lead < min_lead:
        return (False, False, lead, -fa)
    within = fa <= budget
    return (True, within, -frac if within else -fa, -fa)


def _tune_detector(score: np.ndarray, steps: _Steps, min_lead: float, budget: float = 0.0,
                   refractory: int = 0) -> tuple[float, int, int, dict[str, Any]]:
    """Threshold, hold and release of the best `_detector_key` over out-of-fold scores.

    Candidates: thresholds at high quantiles of the lane-keeping scores (and 0, the
    classifier's own boundary), holds `HOLDS`, releases `RELEASES`. When no candidate
    reaches `min_lead` the one with the longest median lead wins (fewest false alarms among
    equals); ties go to the shorter release.
    """
    keep = score[steps.state == "lane_keep"]
    if not len(keep) or steps.keep_minutes == 0:
        return 0.0, 1, 0, {"reason": "no lane keeping steps to tune on"}
    qs = (0.9, 0.95, 0.98, 0.99, 0.995, 0.998, 0.999, 0.9995, 0.9998, 0.9999)
    thresholds = sorted({0.0, *(float(np.quantile(keep, q)) for q in qs)})
    best = None
    quiet = _after_crossing(steps.lane, steps.seg, refractory)
    loud = np.ones(steps.n, dtype=bool) if quiet is None else ~quiet
    runs = steps.seg if quiet is None else _runs(steps.seg, steps.lane)
    for th, hold in itertools.product(thresholds, HOLDS):
        held = _hold((score > th) & loud, runs, hold)      # shared by every release
        for release in RELEASES:
            res = steps.evaluate(_release(held, runs, release) & loud)
            key = (*_detector_key(res, min_lead, budget), -release)
            if best is None or key > best[0]:
                best = (key, th, hold, release, res)
    _, th, hold, release, res = best
    info = {"min_lead_time": min_lead, "false_alarm_budget": budget,
            "false_alarms_per_minute": res["false_alarms_per_minute"],
            "lead_time_median": res["lead_time_median"],
            "lane_keep_alarm_fraction": res["lane_keep_alarm_fraction"]}
    return round(th, 6), hold, release, info
