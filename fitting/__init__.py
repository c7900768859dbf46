"""fitting: recover materials from images with optimistix."""

import importlib.metadata

from ._analysis import FitResult as FitResult, TextureFit as TextureFit
from ._batch import BatchTiming as BatchTiming, fit_many as fit_many
from ._fit import METHODS as METHODS, fit as fit
from ._params import DEFAULT_FREE as DEFAULT_FREE, FreeSet as FreeSet
from ._problem import (
    SKIPS as SKIPS,
    Problem as Problem,
    bucket as bucket,
    build_problem as build_problem,
    residuals as residuals,
)
from ._report import (
    comparison_plot as comparison_plot,
    convergence_plot as convergence_plot,
    parameter_table as parameter_table,
    relative_errors as relative_errors,
    texture_errors as texture_errors,
)
from ._shard import device_mesh as device_mesh, shard_problem as shard_problem
from ._solve import (
    AbstractStrategy as AbstractStrategy,
    Joint as Joint,
    Solved as Solved,
    solve as solve,
    solve_problem as solve_problem,
)
from ._solvers import (
    DEFAULT_MAX_STEPS as DEFAULT_MAX_STEPS,
    SOLVERS as SOLVERS,
    History as History,
    make_solver as make_solver,
)
from ._varpro import VariableProjection as VariableProjection, multistart as multistart


__version__ = importlib.metadata.version("difflight")
