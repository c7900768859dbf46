"""fitting: recover materials from images with optimistix."""

import importlib.metadata

from ._fit import FitResult as FitResult, fit as fit, relative_errors as relative_errors
from ._problem import (
    DEFAULT_FREE as DEFAULT_FREE,
    Problem as Problem,
    build_problem as build_problem,
    residuals as residuals,
)
from ._solvers import SOLVERS as SOLVERS, make_solver as make_solver


__version__ = importlib.metadata.version("difflight")
