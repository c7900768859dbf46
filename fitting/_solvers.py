"""Solvers by name, all optimistix. `fit` also takes any optimistix solver instance."""

import optax
import optimistix as optx

import difflight as dl


SOLVERS = ("lm", "gauss_newton", "dogleg", "bfgs", "lbfgs", "ncg", "adam", "varpro")
# Least-squares solvers build (J^T J)-like steps from the Jacobian; minimisers only see the
# gradient of 0.5 |r|^2 and need many more, cheaper, steps.
DEFAULT_MAX_STEPS = {
    "lm": 256, "gauss_newton": 256, "dogleg": 256, "varpro": 256,
    "bfgs": 2000, "lbfgs": 2000, "ncg": 20000, "adam": 3000,
}


def make_solver(name: str, *, rtol: float, atol: float, learning_rate: float = 0.05,
                max_steps: int = 3000, verbose=False):
    """An optimistix solver for a `SOLVERS` name.

    `atol` must be > 0: on noise-free data the residual reaches 0 and the relative test alone
    never passes (LIBRARY_FACTS 1.2). Adam runs `optax.adam` under a cosine decay of
    `learning_rate` over `max_steps`, the schedule users tune by hand.
    """
    if atol <= 0 or rtol < 0:
        raise dl.InputError(f"tolerances: atol must be > 0 and rtol >= 0, got {atol}, {rtol}")
    if name in ("lm", "varpro"):
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol, verbose=verbose)
    if name == "gauss_newton":
        return optx.GaussNewton(rtol=rtol, atol=atol, verbose=verbose)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol, verbose=verbose)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol, verbose=verbose)
    if name == "lbfgs":
        return optx.LBFGS(rtol=rtol, atol=atol, verbose=verbose)
    if name == "ncg":
        return optx.NonlinearCG(rtol=rtol, atol=atol)
    if name == "adam":
        schedule = optax.cosine_decay_schedule(learning_rate, max_steps)
        return optx.OptaxMinimiser(optax.adam(schedule), rtol=rtol, atol=atol, verbose=verbose)
    raise dl.InputError(f"solver: unknown solver '{name}' (choose from {', '.join(SOLVERS)})")
