"""The ERS solver: smallest tubes holding a fraction alpha of trajectories, with certificates.

Entry points: `fit_tube` (one alpha), `fit_grid` (an alpha grid, largest first), `fit_sets`
(a windows table, per mode and alpha) and the estimator `EmpiricalReachableSet`. The method
and its guarantees are described in docs/solver.md.
"""

from pipelines.ers.estimator import EmpiricalReachableSet
from pipelines.ers.problem import Tube, n_keep, tube_of, tube_size
from pipelines.ers.sets import fit_sets
from pipelines.ers.solve import METHODS, fit_grid, fit_tube

__all__ = ["METHODS", "EmpiricalReachableSet", "Tube", "fit_grid", "fit_sets", "fit_tube",
           "n_keep", "tube_of", "tube_size"]
