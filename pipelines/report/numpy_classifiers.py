"""The intent model's classifiers scored with numpy from their skops files, for the report.

The report's test scene predicts a handful of vehicles once with `ers predict`'s Predictor.
Loading the model through `skops.io` imports scikit-learn whole (skops lists every estimator
at import): about 2 s of CPU, a fifth of the report, for one call of a few dot products. `read`
is a loader for `pipelines.intent.load_model(read=...)` that reads the skops archive as data
(its schema.json and `.npy` arrays, `allow_pickle=False`; nothing is executed) and rebuilds
the kinds `ers train` writes for the Predictor's calls: `Pipeline`, `StandardScaler`, a
binary `SVC` (any kernel), a binary `LogisticRegression` and the constant `DummyClassifier`,
with the same arithmetic as scikit-learn's `decision_function` / `predict` (equal to rounding;
tests/test_report_scene.py compares them). A file holding anything else (the gradient-boosted
detector, a per-driver model of another kind) is loaded by skops when first used, so the
result never depends on this module knowing a kind, only the cost does.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

PROTOCOL = 2  # skops' schema version this reader knows (skops 0.9 - 0.16)


class Unsupported(ValueError):
    """The file holds a type or layout this reader does not rebuild."""


def read(file: str | Path) -> Any:
    """The estimator in a skops file: rebuilt with numpy where every part is known, else (an
    unknown type, a damaged file) a stand-in that loads it with skops on first use, so that
    skops accepts or refuses it as `load_model` would."""
    try:
        return _rebuild(Path(file))
    except FileNotFoundError:
        raise
    except Exception:  # noqa: BLE001  anything not rebuilt here: skops has the last word
        return Deferred(Path(file))


class Deferred:
    """A skops file loaded (by `pipelines.intent`'s trusted loader) on first attribute use."""

    def __init__(self, file: Path):
        self._file = file
        self._est = None

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name in ("_file", "_est"):
            raise AttributeError(name)
        if self._est is None:
            import skops.io as sio

            from pipelines.errors import InputError
            from pipelines.intent import TRUSTED_TYPES
            try:
                self._est = sio.load(self._file, trusted=TRUSTED_TYPES)
            except Exception as exc:  # as load_model words a file skops refuses
                raise InputError(f"refusing to load model file ({type(exc).__name__}: {exc})",
                                 file=self._file) from None
        return getattr(self._est, name)


def _rebuild(file: Path) -> Any:
    with zipfile.ZipFile(file) as z:
        schema = json.loads(z.read("schema.json"))
        if schema.get("protocol") != PROTOCOL:
            raise Unsupported(f"skops protocol {schema.get('protocol')!r}")
        return _value(schema, z)


def _value(node: dict, z: zipfile.ZipFile) -> Any:
    kind = node.get("__loader__")
    if kind == "JsonNode":
        return json.loads(node["content"])
    if kind == "NdArrayNode":
        if node.get("type") != "numpy":
            raise Unsupported(f"array stored as {node.get('type')!r}")
        arr = np.load(io.BytesIO(z.read(node["file"])), allow_pickle=False)
        return arr[()] if node.get("__class__") != "ndarray" else arr
    if kind == "DictNode":
        return {str(k): _value(v, z) for k, v in node["content"].items()}
    if kind in ("ListNode", "TupleNode"):
        items = [_value(v, z) for v in node["content"]]
        return items if kind == "ListNode" else tuple(items)
    if kind == "ObjectNode":
        build = _BUILDERS.get((node.get("__module__"), node.get("__class__")))
        if build is None:
            raise Unsupported(f"{node.get('__module__')}.{node.get('__class__')}")
        return build(_value(node["content"], z))
    raise Unsupported(f"skops node {kind!r}")


class _Estimator:
    def __init__(self, state: dict):
        if "n_features_in_" in state:
            self.n_features_in_ = int(state["n_features_in_"])

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Binary: the second class where the decision is positive (scikit-learn's rule)."""
        return self.classes_[(self.decision_function(X) > 0).astype(int)]


class _Pipeline:
    def __init__(self, state: dict):
        self.steps = [est for _, est in state["steps"]]
        if state.get("transform_input") is not None or not self.steps:
            raise Unsupported("pipeline layout")
        self.classes_ = self.steps[-1].classes_
        self.n_features_in_ = self.steps[0].n_features_in_

    def _head(self, X: np.ndarray) -> np.ndarray:
        for step in self.steps[:-1]:
            X = step.transform(X)
        return X

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        return self.steps[-1].decision_function(self._head(X))

    def predict(self, X: np.ndarray) -> np.ndarray:
        return self.steps[-1].predict(self._head(X))


class _Scaler(_Estimator):
    def __init__(self, state: dict):
        super().__init__(state)
        self.mean = state["mean_"] if state["with_mean"] else None
        self.scale = state["scale_"] if state["with_std"] else None

    def transform(self, X: np.ndarray) -> np.ndarray:
        X = np.array(X, dtype=np.float64)
        if self.mean is not None:
            X -= self.mean
        if self.scale is not None:
            X /= self.scale
        return X


class _SVC(_Estimator):
    def __init__(self, state: dict):
        super().__init__(state)
        self.classes_ = state["classes_"]
        if state["_sparse"] or len(self.classes_) != 2 or state["kernel"] not in _KERNELS:
            raise Unsupported("SVC layout")
        self.kernel = _KERNELS[state["kernel"]]
        self.gamma, self.coef0 = float(state["_gamma"]), float(state["coef0"])
        self.degree = int(state["degree"])
        self.sv = state["support_vectors_"]
        # scikit-learn keeps libsvm's signs (`_dual_coef_`, `_intercept_`) and negates the sum
        self.dual, self.intercept = state["_dual_coef_"][0], float(state["_intercept_"][0])

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        return -(self.kernel(self, X) @ self.dual + self.intercept)


def _rbf(m: _SVC, X: np.ndarray) -> np.ndarray:
    """exp(-gamma |x - sv|^2), the squared distance from dot products as libsvm takes it."""
    d2 = (X * X).sum(axis=1)[:, None] + (m.sv * m.sv).sum(axis=1)[None, :] - 2.0 * (X @ m.sv.T)
    return np.exp(-m.gamma * d2)


_KERNELS = {
    "rbf": _rbf,
    "linear": lambda m, X: X @ m.sv.T,
    "poly": lambda m, X: (m.gamma * (X @ m.sv.T) + m.coef0) ** m.degree,
    "sigmoid": lambda m, X: np.tanh(m.gamma * (X @ m.sv.T) + m.coef0),
}


class _LogReg(_Estimator):
    def __init__(self, state: dict):
        super().__init__(state)
        self.classes_ = state["classes_"]
        if len(self.classes_) != 2 or state["coef_"].shape[0] != 1:
            raise Unsupported("LogisticRegression layout")
        self.coef, self.intercept = state["coef_"][0], float(state["intercept_"][0])

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(X, dtype=np.float64) @ self.coef + self.intercept


class _Dummy(_Estimator):
    def __init__(self, state: dict):
        super().__init__(state)
        self.classes_ = state["classes_"]
        if state["strategy"] not in ("most_frequent", "prior") or state["n_outputs_"] != 1:
            raise Unsupported("DummyClassifier layout")
        self.prior = np.asarray(state["class_prior_"], dtype=np.float64)

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        return np.tile(self.prior, (len(X), 1))

    def predict(self, X: np.ndarray) -> np.ndarray:
        return np.full(len(X), self.classes_[int(self.prior.argmax())])


_BUILDERS = {
    ("sklearn.pipeline", "Pipeline"): _Pipeline,
    ("sklearn.preprocessing._data", "StandardScaler"): _Scaler,
    ("sklearn.svm._classes", "SVC"): _SVC,
    ("sklearn.linear_model._logistic", "LogisticRegression"): _LogReg,
    ("sklearn.dummy", "DummyClassifier"): _Dummy,
}
