"""The solvers a benchmark compares, behind one calling convention.

`exact` is the product's solver (`pipelines.ers.fit_tube` / `fit_grid`). If it cannot be imported,
the timing table leaves its rows out, and the other sub-benchmarks fall back to the paper's MILP;
every table carries the `method` that actually ran, so nothing is timed under another's name.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from functools import lru_cache

import numpy as np

from pipelines.ers.baselines import leave_k_out, paper_milp
from pipelines.ers.problem import Tube

log = logging.getLogger("ers")

Fit = Callable[..., Tube]


@lru_cache(maxsize=1)
def _entry_points() -> tuple[Fit, Callable[..., list[Tube]]] | None:
    try:
        from pipelines.ers import fit_grid, fit_tube
    except ImportError:
        try:  # the package's __init__ may not re-export them yet
            from pipelines.ers.solve import fit_grid, fit_tube
        except ImportError as exc:
            log.warning("exact solver unavailable (%s); benchmarks run without it", exc)
            return None
    return fit_tube, fit_grid


def exact_fit() -> Fit | None:
    found = _entry_points()
    return None if found is None else found[0]


def single_fit() -> Fit:
    """The exact solver for one alpha, or the paper's MILP when it is not installed."""
    return exact_fit() or paper_milp


def fit_one(method: str, X: np.ndarray, alpha: float, *, dt: float, time_limit: float,
            mip_gap: float, max_combinations: int) -> Tube:
    weights = (1.0, 1.0)
    if method == "paper-milp":
        return paper_milp(X, alpha, dt=dt, weights=weights, time_limit=time_limit,
                          mip_gap=mip_gap)
    if method == "leave-k-out":
        return leave_k_out(X, alpha, dt=dt, weights=weights, max_combinations=max_combinations)
    if method == "exact":
        fit = exact_fit()
        if fit is None:
            raise LookupError("exact solver unavailable")
        return fit(X, alpha, dt=dt, weights=weights, time_limit=time_limit, mip_gap=mip_gap)
    raise ValueError(method)


def fit_alpha_grid(X: np.ndarray, alphas: Sequence[float], *, dt: float, time_limit: float,
                   mip_gap: float, method: str = "exact") -> list[Tube] | None:
    """The solver's whole-grid entry point, results in the order of `alphas`.

    Without the exact solver, `exact` falls back to the paper's MILP alpha by alpha; any other
    method is then unavailable (None).
    """
    found = _entry_points()
    if found is None:
        if method != "exact":
            return None
        return [paper_milp(X, a, dt=dt, time_limit=time_limit, mip_gap=mip_gap) for a in alphas]
    out = found[1](X, list(alphas), dt=dt, weights=(1.0, 1.0), method=method,
                   time_limit=time_limit, mip_gap=mip_gap)
    if isinstance(out, Mapping):
        return [out[a] for a in alphas]
    return list(out)
