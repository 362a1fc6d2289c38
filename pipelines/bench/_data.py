"""Scalar test distributions shaped as the solver's input.

The paper fits sets to scalar samples. The solver takes trajectories, so each sample becomes a
one-step trajectory: the origin, then the point (0, value). With dt = 1 the size of a tube is the
length of the interval [lower_y, upper_y], and the x coordinate, constant, adds nothing.
"""

from __future__ import annotations

import functools

import numpy as np

#: the distributions drawn, each with its standard parameters (`frozen`)
DISTRIBUTIONS = ("uniform", "normal", "gumbel", "lognormal")


@functools.cache
def frozen(name: str):
    """The frozen scipy distribution `name` (sampler and density). scipy.stats is imported
    here, not with the module: it costs 1.5 s of CPU that `ers bench --help`, a refused
    request and the sub-benchmarks without these distributions never need."""
    from scipy import stats

    return {"uniform": lambda: stats.uniform(loc=0.0, scale=1.0),
            "normal": lambda: stats.norm(loc=0.0, scale=1.0),
            "gumbel": lambda: stats.gumbel_r(loc=0.0, scale=1.0),
            "lognormal": lambda: stats.lognorm(s=1.0)}[name]()


def draw(name: str, n: int, rng: np.random.Generator) -> np.ndarray:
    return np.asarray(frozen(name).rvs(size=n, random_state=rng), dtype=np.float64)


def as_trajectories(values: np.ndarray) -> np.ndarray:
    X = np.zeros((values.size, 2, 2))
    X[:, 1, 1] = values
    return X


def shortest_window(values: np.ndarray, keep: int) -> float:
    """Length of the shortest interval holding `keep` of the values: the scalar optimum."""
    v = np.sort(values)
    return float((v[keep - 1:] - v[: v.size - keep + 1]).min())
