"""fitting: recover materials from images with optimistix."""

import importlib.metadata

from ._batch import (
    BatchTiming as BatchTiming,
    batch_mesh as batch_mesh,
    fit_many as fit_many,
    pixel_mesh as pixel_mesh,
    shard_problem as shard_problem,
)
from ._demo import neutral_scene as neutral_scene
from ._fit import FitResult as FitResult, fit as fit, relative_errors as relative_errors
from ._problem import (
    DEFAULT_FREE as DEFAULT_FREE,
    Problem as Problem,
    bucket as bucket,
    build_problem as build_problem,
    residuals as residuals,
)
from ._report import (
    comparison_image as comparison_image,
    load_truth as load_truth,
    parameter_table as parameter_table,
)
from ._solvers import SOLVERS as SOLVERS, make_solver as make_solver


__version__ = importlib.metadata.version("difflight")
