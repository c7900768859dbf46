"""Variable projection (Golub-Pereyra): colours in closed form, the solver over shininess only.

Given the shininess values every colour enters the image linearly, `r = A(s) c + r0(s)`, so
`c*(s) = argmin |A c + r0|` is one small linear least-squares solve (normal equations with a
Cholesky factor: `A^T A` is only `P_c x P_c`). Levenberg-Marquardt then works on
the projected residual `r(s) = A c*(s) + r0` over log-shininess alone, differentiating through
the linear solve. With light colours and material colours both free the model is bilinear, not
linear, and variable projection does not apply.
"""

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jax.flatten_util import ravel_pytree

import difflight as dl

from ._problem import Problem, initial_params, natural, residuals_natural


def _linear_params(problem: Problem) -> dict:
    y0 = initial_params(problem, [v.light_colors for v in problem.views])
    return {k: jnp.zeros_like(v) for k, v in y0.items() if k != "shininess"}


def project(log_shininess, problem: Problem):
    """The best colours at these shininess values and the residual they leave.

    **Returns:** `(colours, residual)`: a dict of physical colour values and `(R,)`.
    """
    zero = _linear_params(problem)
    flat0, unravel = ravel_pytree(zero)

    def affine(flat):
        theta = unravel(flat)
        if log_shininess is not None:
            theta = dict(theta, **natural({"shininess": log_shininess}))
        return residuals_natural(theta, problem)

    r0, linear = jax.linearize(affine, flat0)
    a = jax.vmap(linear, out_axes=1)(jnp.eye(flat0.size, dtype=flat0.dtype))
    gram = a.T @ a
    # A whisker of ridge keeps the factorisation alive when a trial step of the outer solver
    # makes a column vanish (a huge shininess leaves no highlight); it biases the colours by
    # ~eps relative, far below the accuracy asked for.
    ridge = jnp.finfo(gram.dtype).eps * jnp.max(jnp.diag(gram)) * gram.shape[0]
    factor = jax.scipy.linalg.cho_factor(gram + ridge * jnp.eye(gram.shape[0], dtype=gram.dtype))
    colors = -jax.scipy.linalg.cho_solve(factor, a.T @ r0)
    return unravel(colors), r0 + a @ colors


def _outer_residual(y, problem):
    return project(y["shininess"], problem)[1]


def _solve(y0, problem, solver, max_steps):
    if not y0:
        return y0, jnp.array(0), jnp.array(0)
    sol = optx.least_squares(
        _outer_residual, solver, y0, args=problem, max_steps=max_steps, throw=False
    )
    return sol.value, sol.result, sol.stats["num_steps"]


_solve_jit = eqx.filter_jit(_solve)


def fit_varpro(scene, problem: Problem, *, rtol, atol, max_steps, dtype, noise_sigma, targets):
    """`fit(..., solver="varpro")`: see the module docstring."""
    from ._fit import _default_tolerance, _fit_problem, finish

    if problem.free.lights and any(f != "shininess" for f, _ in problem.free.materials):
        raise dl.InputError(
            "solver: varpro needs the free parameters to be linear given the shininess; "
            "free light colours and free material colours together are bilinear (use lm)"
        )
    rtol = _default_tolerance(dtype) if rtol is None else rtol
    atol = _default_tolerance(dtype) if atol is None else atol
    max_steps = 256 if max_steps is None else max_steps
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    y0 = {k: v for k, v in initial_params(problem, [v.light_colors for v in problem.views]).items()
          if k == "shininess"}
    start = time.perf_counter()
    compiled = _solve_jit.lower(y0, problem, solver, max_steps).compile()
    project_jit = jax.jit(project).lower(y0.get("shininess"), problem).compile()
    compile_seconds = time.perf_counter() - start
    start = time.perf_counter()
    y, result, steps = compiled(y0, problem, solver, max_steps)
    colors, _ = project_jit(y.get("shininess"), problem)
    jax.block_until_ready(colors)
    seconds = time.perf_counter() - start
    theta = dict(colors, **natural(y))
    if any(bool(jnp.any(v < 0)) for k, v in colors.items()):
        # The unconstrained projection left a colour below zero (noise on a near-zero truth):
        # polish with the constrained LM from the projected point.
        values = [
            getattr(problem.fixed, f).at[jnp.asarray(ix)].set(jnp.abs(theta[f]))
            for f, ix in problem.free.materials
        ]
        fields = [f for f, _ in problem.free.materials]
        polished = eqx.tree_at(lambda m: [getattr(m, f) for f in fields], problem.fixed, values)
        out = _fit_problem(
            scene, eqx.tree_at(lambda p: p.fixed, problem, polished), "lm", "varpro+lm",
            rtol=rtol, atol=atol, max_steps=max_steps, learning_rate=0.0, dtype=dtype,
            noise_sigma=noise_sigma, history=False, progress=False, targets=targets,
        )
        return out
    return finish(
        scene, problem, theta, result=optx.RESULTS[result], iterations=int(steps),
        solver_name="varpro", seconds=seconds, compile_seconds=compile_seconds, dtype=dtype,
        noise_sigma=noise_sigma, history=[], targets=targets,
    )
