"""Solvers by name (all optimistix), their defaults, and the per-step record of a solve."""

import math
import time

import equinox as eqx
import jax
import numpy as np
import optimistix as optx

import difflight as dl


SOLVERS = ("lm", "gauss_newton", "dogleg", "bfgs", "lbfgs", "ncg", "adam")
# Least-squares solvers build (J^T J)-like steps from the Jacobian; minimisers only see the
# gradient of 0.5 |r|^2 and need many more, cheaper, steps.
DEFAULT_MAX_STEPS = {
    "lm": 256, "gauss_newton": 256, "dogleg": 256,
    "bfgs": 2000, "lbfgs": 2000, "ncg": 20000, "adam": 3000,
}
# The step limit for a solver instance, whose kind `fit` does not guess at.
INSTANCE_MAX_STEPS = 1000
Solver = optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser


def default_tolerance(dtype: str) -> float:
    """The default `rtol` and `atol` of a solve in `dtype`: near its rounding level."""
    return 1e-10 if dtype == "float64" else 1e-6


def make_solver(name: str, *, dtype: str = "float64", rtol: float | None = None,
                atol: float | None = None, learning_rate: float | None = None,
                max_steps: int | None = None) -> Solver:
    """The optimistix solver for a `SOLVERS` name.

    **Arguments:**

    - `name`: one of `SOLVERS`: `lm` (Levenberg-Marquardt), `gauss_newton`, `dogleg`, `bfgs`,
      `lbfgs`, `ncg` (nonlinear CG), `adam` (optax through `optimistix.OptaxMinimiser`).
    - `dtype`: keyword only; sets the default tolerances (`default_tolerance`).
    - `rtol`, `atol`: keyword only; optimistix's stopping rule. `atol` must be > 0: on
      noise-free data the residual reaches 0, and a relative test alone never passes.
    - `learning_rate`, `max_steps`: keyword only; Adam only: it runs `optax.adam` under a
      cosine decay of `learning_rate` (default 0.05) over `max_steps` (default: its
      `DEFAULT_MAX_STEPS`), the schedule users tune by hand.

    **Returns:** the solver instance, for `fit(..., solver=...)`.
    """
    if name not in SOLVERS:
        raise dl.InputError(f"solver: unknown solver '{name}' (choose from {', '.join(SOLVERS)})")
    rtol = default_tolerance(dtype) if rtol is None else rtol
    atol = default_tolerance(dtype) if atol is None else atol
    check_options(rtol=rtol, atol=atol)
    if atol <= 0:
        raise dl.InputError(f"atol: must be > 0 (the residual of exact data reaches 0), got {atol}")
    if name != "adam" and (learning_rate is not None or max_steps is not None):
        raise dl.InputError(f"solver: learning_rate and max_steps shape Adam's schedule; "
                            f"'{name}' has none")
    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if name == "gauss_newton":
        return optx.GaussNewton(rtol=rtol, atol=atol)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    if name == "lbfgs":
        return optx.LBFGS(rtol=rtol, atol=atol)
    if name == "ncg":
        return optx.NonlinearCG(rtol=rtol, atol=atol)
    check_options(learning_rate=learning_rate, max_steps=max_steps)
    import optax  # only Adam needs it: 60 ms of every other fit's start-up

    schedule = optax.cosine_decay_schedule(0.05 if learning_rate is None else learning_rate,
                                           max_steps or DEFAULT_MAX_STEPS["adam"])
    return optx.OptaxMinimiser(optax.adam(schedule), rtol=rtol, atol=atol)


def check_options(**options) -> None:
    """One-line errors for the options `fit` and `fit_many` share (`dtype`, `max_steps`, and
    any number >= 0 such as `rtol`, `atol`, `noise_sigma`); `None` means the default."""
    for name, value in options.items():
        if value is None:
            continue
        if name == "dtype":
            if value not in ("float64", "float32"):
                raise dl.InputError(f"dtype: must be 'float64' or 'float32', got {value!r}")
        elif name == "max_steps":
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise dl.InputError(f"max_steps: must be an integer >= 1, got {value}")
        elif isinstance(value, bool) or not (math.isfinite(value) and value >= 0):
            raise dl.InputError(f"{name}: must be a finite number >= 0, got {value}")


class Stopwatch:
    """Seconds per named stage, in the order the stages ran (a stage timed twice adds up)."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    def add(self, **seconds: float) -> None:
        for name, value in seconds.items():
            self.seconds[name] = self.seconds.get(name, 0.0) + value

    def time(self, name: str, fn):
        """`fn()`, timed as stage `name`."""
        start = time.perf_counter()
        out = fn()
        self.add(**{name: time.perf_counter() - start})
        return out


class History:
    """Host-side record of a solve's steps, `(step, seconds, loss)` and the iterate `y`, fed by
    optimistix's `verbose` callback; `on_step(step, seconds, loss)` sees each row as it
    comes (to print progress)."""

    def __init__(self, on_step=None):
        self.rows: list[tuple[int, float, float]] = []
        self.iterates: list[np.ndarray] = []
        self.on_step = on_step
        self.start = time.perf_counter()

    def _record(self, loss, y):
        row = (len(self.rows), time.perf_counter() - self.start, float(loss))
        self.rows.append(row)
        self.iterates.append(np.asarray(y))
        if self.on_step is not None:
            self.on_step(*row)

    def __call__(self, **kwargs):
        # optimistix passes (name, value) pairs; the record runs on the host as steps happen.
        jax.debug.callback(self._record, kwargs["loss_this_step"][1], kwargs["y"][1])


def with_history(solver: Solver, history: History) -> Solver:
    """`solver` reporting each step to `history`, through its `verbose` field; a one-line
    error for a solver that has none (optimistix's `NonlinearCG`, or one of the user's)."""
    if not hasattr(solver, "verbose"):
        raise dl.InputError(
            f"history: {type(solver).__name__} reports no steps (it has no `verbose` field)")
    return eqx.tree_at(lambda s: s.verbose, solver, history)
