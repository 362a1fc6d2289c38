"""`EmpiricalReachableSet`: the solver in scikit-learn's estimator shape."""

from __future__ import annotations

import numpy as np

from pipelines.ers.problem import Tube
from pipelines.ers.solve import fit_tube


class EmpiricalReachableSet:
    """Fit the smallest tube holding a fraction `alpha` of trajectories; test containment.

    Learned attributes: `tube_` (the `Tube` with its bound and gap), `lower_`, `upper_`
    ((T+1, 2) arrays) and `kept_` (mask over the fitted trajectories).
    """

    def __init__(self, alpha: float = 0.9, *, method: str = "exact", dt: float = 0.1,
                 weights=(1.0, 1.0), time_limit: float = 60.0, mip_gap: float = 1e-6,
                 seed: int = 0):
        self.alpha = alpha
        self.method = method
        self.dt = dt
        self.weights = weights
        self.time_limit = time_limit
        self.mip_gap = mip_gap
        self.seed = seed

    def get_params(self, deep: bool = True) -> dict:
        return {k: getattr(self, k) for k in
                ("alpha", "method", "dt", "weights", "time_limit", "mip_gap", "seed")}

    def set_params(self, **params) -> EmpiricalReachableSet:
        for k, v in params.items():
            setattr(self, k, v)
        return self

    def fit(self, X, y=None) -> EmpiricalReachableSet:
        tube: Tube = fit_tube(X, self.alpha, dt=self.dt, weights=self.weights,
                              method=self.method, time_limit=self.time_limit,
                              mip_gap=self.mip_gap, seed=self.seed)
        self.tube_ = tube
        self.lower_ = tube.lower
        self.upper_ = tube.upper
        self.kept_ = tube.kept
        return self

    def contains(self, X_new, tol: float = 1e-9) -> np.ndarray:
        """Whether each trajectory lies in the tube at every step."""
        X_new = np.asarray(X_new, dtype=np.float64)
        if X_new.ndim == 2:
            X_new = X_new[None]
        if X_new.shape[1:] != self.lower_.shape:
            raise ValueError(f"trajectories must have shape (N, {self.lower_.shape[0]}, 2), "
                             f"got {X_new.shape}")
        inside = (X_new >= self.lower_ - tol) & (X_new <= self.upper_ + tol)
        return inside.all(axis=(1, 2))
