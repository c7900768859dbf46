"""The inner solve: the least-squares unknowns at a shininess by conjugate gradients on the
normal equations, the factored textures eliminated exactly (`solve`), and the projection's
Jacobians by the log-shininess with the JVP the outer solver differentiates (`linearized`).
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._cg import conjugate_gradient
from .factor import _solve_factored
from .normal import determined, normal_entries, normal_product
from .operator import (
    TexturedProblem,
    _joined,
    _moves,
    _pulled,
    apply,
    apply_transpose,
    light_bases,
    shininess_at,
)
from .precondition import _precondition, _tile_inverses
from .prior import laplacian, prior_diagonal, prior_rows


__all__ = ["DISTANCE_TOLERANCE", "CGSettings", "linearized", "project", "pull_and_residual",
    "solve"]


# The outer solve's projections: a point `d` (log shininess) from the warm start's is solved
# to `DISTANCE_TOLERANCE * d^2` (relative), within `CGSettings`' bounds; a cold start counts
# as COLD_DISTANCE away.
DISTANCE_TOLERANCE = 1e-4


@dataclasses.dataclass(frozen=True)
class CGSettings:
    """The conjugate-gradient solves' tolerance (relative, against the right-hand side's
    largest entry) and step limit; the derivative's solves (`_jacobians`) stop at
    `derivative_tolerance`: they only steer the outer solve and its standard errors (at an
    exact projection the gradient `J^T r` does not depend on their error, as `A^T r = 0`;
    `J^T J` is off by about `(75 t)^2` relative at a tolerance `t`). With
    `loosest` above `tolerance`, a point far from the one its solves start from is solved
    more roughly (`tolerances`)."""

    tolerance: float = 1e-12
    max_steps: int = 4000
    derivative_tolerance: float = 1e-8
    loosest: float = 0.0

    def tolerances(self, distance: Float[Array, ""]) -> tuple[Float[Array, ""], Float[Array, ""]]:
        """The projection's and the derivatives' tolerances at a point `distance` (the
        largest change of a log-shininess) from the warm start's: `DISTANCE_TOLERANCE *
        distance^2` within `[tolerance, loosest]`. An outer Gauss-Newton step leaves an
        error of about the square of the one before it, so a point `distance` from the last
        accepted one is no nearer the answer than that: solving it finer buys nothing, and
        the last points (steps of 1e-4 and less) are solved at `tolerance`."""
        tolerance = jnp.clip(DISTANCE_TOLERANCE * distance ** 2, self.tolerance,
                             max(self.loosest, self.tolerance))
        return tolerance, jnp.maximum(tolerance, self.derivative_tolerance)


def solve(problem: TexturedProblem, normal, rhs, tolerance, max_steps: int, warm=None):
    """`(A^T A + lambda L)^+ rhs` over the free, observed unknowns (zero elsewhere): the
    factored textures `F` (`factor_problem`) eliminated exactly, the others `M` (the moving
    ones, constants) by conjugate gradients on the Schur complement
    `S = N_MM - N_MF N_FF^-1 N_FM` (a product: two coupling products and a factored solve),
    block-Jacobi preconditioned (texel tiles of `N_MM`, `_precondition`), from `warm` (zero
    by default), to `tolerance` (a number or a traced scalar) against `rhs` wherever the
    solve starts, so a start near the solution saves the steps it is nearer by; then
    `x_F = N_FF^-1 (rhs_F - N_FM x_M)`. **Returns:** `(solution, steps)`."""
    dtype = problem.start.dtype
    diagonal = prior_diagonal(problem, normal)
    seen = determined(problem, diagonal)
    rhs = jnp.where(seen, rhs, 0.0)
    factored = set(problem.factored)
    iterated = seen & (_joined(problem, {k: jnp.zeros((1, problem.blocks[k].size), dtype)
                                         for k in factored},
                               lambda b: jnp.ones((1, b.size), dtype)) > 0)
    solve_factored = ((lambda v: _solve_factored(problem, v)) if factored
                      else jnp.zeros_like)
    base = solve_factored(rhs)  # N_FF^-1 rhs_F
    if not any(b.free and k not in factored for k, b in enumerate(problem.blocks)):
        return jnp.where(seen, base, 0.0), jnp.array(0)
    into_iterated = lambda row, column: column not in factored  # N_FM and N_MM
    from_factored = lambda row, column: row not in factored and column in factored  # N_MF

    def schur(v):
        v = jnp.where(iterated, v, 0.0)
        out = normal_product(problem, normal, v, into_iterated)
        if factored:
            out = out - normal_product(problem, normal, solve_factored(out), from_factored)
        if problem.smoothness:  # the prior couples texels of one texture only
            out = out + problem.smoothness * laplacian(problem, v)
        return jnp.where(iterated, out, 0.0)

    # The preconditioner, the start and the tolerance only steer the iteration: no
    # derivative flows through them (nor through the iteration: `_jacobians` solves for it).
    inverse = jnp.where(iterated, 1.0 / jnp.where(iterated, diagonal, 1.0), 0.0)
    steer = jax.lax.stop_gradient((_tile_inverses(problem, normal), inverse))
    precondition = lambda v: jnp.where(iterated, _precondition(problem, *steer, v), 0.0)
    start = (jnp.zeros((3, problem.size), dtype) if warm is None
             else jax.lax.stop_gradient(jnp.where(iterated, warm, 0.0)))
    reduced = jnp.where(iterated, rhs - normal_product(problem, normal, base, from_factored)
                        if factored else rhs, 0.0)
    scale = jax.lax.stop_gradient(jnp.maximum(jnp.max(jnp.abs(rhs)), jnp.finfo(dtype).tiny))
    # The CG stops when every entry of the residual is below `atol + rtol |b_i|`: an
    # absolute floor relative to the largest entry, as entries of b near zero would
    # otherwise never pass. The residual of `S` is the whole system's: its factored rows
    # are solved exactly.
    tolerance = jax.lax.stop_gradient(tolerance)
    solution, steps = conjugate_gradient(schur, reduced, precondition, start, rtol=tolerance,
                                         atol=tolerance * scale, max_steps=max_steps)
    moving = jnp.where(iterated, solution, 0.0)
    if factored:
        base = base - solve_factored(normal_product(problem, normal, moving, into_iterated))
    return jnp.where(seen, base + moving, 0.0), steps


def _solve_unknowns(problem: TexturedProblem, bases, normal, tolerance, max_steps: int,
                    warm=None, pulled=None):
    """The least-squares unknowns `(3, U)` at these bases, from `warm` (the start values by
    default), to `tolerance` (`solve`), and the CG steps taken (`pulled`: `_pulled`'s
    second, where known)."""
    start = problem.start
    # `A^T (b - A start)` as `A^T (b - A_fixed start) - N start`: the free blocks' share of
    # `A start` through the assembled normal matrix (a pixel reads only its own material's
    # blocks, all of whose free pairs are couplings) instead of a pass over the pixels.
    pulled = _pulled(problem, bases)[1] if pulled is None else pulled
    rhs = pulled - normal_product(problem, normal, start * problem.free_mask)
    if problem.smoothness:
        rhs = rhs - problem.smoothness * laplacian(problem, start * problem.free_mask)
    delta, steps = solve(problem, normal, rhs * problem.free_mask, tolerance, max_steps,
                          None if warm is None else warm - start)
    return start + delta, steps


def _residual_at(problem: TexturedProblem, bases, x, images=None) -> Float[Array, " R"]:
    """The weighted residual at the unknowns `x` (`A x - b` per view and the prior's rows;
    `images`: `A x` where known)."""
    images = apply(problem, bases, x) if images is None else images
    residual = [(a - v.target).reshape(-1) for v, a in zip(problem.views, images)]
    if problem.smoothness:  # the prior's rows, so LM minimises the same objective
        residual.append(prior_rows(problem, x))
    return jnp.concatenate(residual)


def pull_and_residual(problem: TexturedProblem, log_shininess, x):
    """At these shininess values and unknowns, the normal equations' residual formed from
    the pixels' own, `A^T (b - A x) - lambda L x` over the free unknowns `(3, U)` (zero
    elsewhere), and the weighted residual (`_residual_at`)."""
    bases = light_bases(problem, shininess_at(problem, log_shininess))
    images = apply(problem, bases, x)
    pull = apply_transpose(problem, bases, [v.target - a for v, a in zip(problem.views, images)])
    if problem.smoothness:
        pull = pull - problem.smoothness * laplacian(problem, x * problem.free_mask)
    return pull * problem.free_mask, _residual_at(problem, bases, x, images)


def project(log_shininess, problem: TexturedProblem, settings: CGSettings = CGSettings()):
    """The least-squares unknowns `(3, U)` at these shininess values, the weighted residual
    they leave (and the prior's rows, with a smoothness prior), and the CG steps taken."""
    bases = light_bases(problem, shininess_at(problem, log_shininess))
    x, steps = _solve_unknowns(problem, bases, normal_entries(problem, bases), settings.tolerance,
                               settings.max_steps)
    return x, _residual_at(problem, bases, x), steps


def _jacobians(problem: TexturedProblem, log_shininess, bases, normal, x, images, tolerance,
               max_steps: int, warm):
    """The projection's Jacobians by every free log-shininess, the unknowns' `(S, 3, U)` and
    the residual's `(S, R)` (Golub and Pereyra's): with `N = A^T A (+ lambda L)` and `x`
    optimal, `N dx = dA^T (b - A x) - A^T dA x`, and `dr = dA x + A dx`; one CG solve per
    column, from `warm` (`(S, 3, U)`), to `tolerance`; `images` is `A x`."""
    left = [v.target - a for v, a in zip(problem.views, images)]
    # Only the specular light moves with the shininess, and `A` is linear in the light.
    moves = lambda b: _moves(problem.views, b)

    def column(unit, start):
        _, moving = jax.jvp(lambda t: light_bases(problem, shininess_at(problem, t)),
                            (log_shininess,), (unit,))
        moved = apply(problem, moving, x, moves)  # dA x
        pulled = apply_transpose(problem, moving, left, moves)  # dA^T (b - A x)
        rhs = (pulled - apply_transpose(problem, bases, moved)) * problem.free_mask
        dx, _ = solve(problem, normal, rhs, tolerance, max_steps, start)
        image = apply(problem, bases, dx)
        dr = [(m + a).reshape(-1) for m, a in zip(moved, image)]
        if problem.smoothness:
            dr.append(prior_rows(problem, dx))
        return dx, jnp.concatenate(dr)

    units = jnp.eye(log_shininess.shape[0], dtype=log_shininess.dtype)
    return jax.vmap(column)(units, warm)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def linearized(log_shininess, problem: TexturedProblem, warm, settings: CGSettings):
    """The projection at these shininess values and its Jacobians (`_jacobians`): `(x,
    residual, jac_x, jac_r, cg_steps)`, its solves started from `warm = (y, x, jac_x)`,
    another point's projection moved to this one along its Jacobian (to first order; `(y,
    start, 0)` for none), to `settings.tolerances` at the distance between the two.
    Differentiable once in the shininess: the tangents of
    `x` and the residual are the Jacobians' products (a dense product, which the outer
    solver applies and transposes at no further solve; Levenberg-Marquardt builds `J^T J`
    from it); the Jacobians' own tangents are zero (they are read, as the next point's warm
    start and for the standard errors, never differentiated). A CG solve's failure to
    converge is reported in the result (its steps), not raised."""
    bases = light_bases(problem, shininess_at(problem, log_shininess))
    normal = normal_entries(problem, bases)
    warm_y, warm_x, warm_jac = warm
    shift = log_shininess - warm_y
    tolerance, derivative_tolerance = settings.tolerances(jnp.max(jnp.abs(shift), initial=0.0))
    x, steps = _solve_unknowns(problem, bases, normal, tolerance, settings.max_steps,
                               warm_x + jnp.tensordot(shift, warm_jac, axes=1))
    images = apply(problem, bases, x)
    jac_x, jac_r = _jacobians(problem, log_shininess, bases, normal, x, images,
                              derivative_tolerance, settings.max_steps, warm_jac)
    return x, _residual_at(problem, bases, x, images), jac_x, jac_r, steps


@linearized.defjvp
def _linearized_jvp(settings, primals, tangents):
    out = linearized(*primals, settings)
    _, _, jac_x, jac_r, steps = out
    direction = tangents[0]
    zero_steps = np.zeros(np.shape(steps), jax.dtypes.float0)
    return out, (jnp.tensordot(direction, jac_x, axes=1), direction @ jac_r,
                 jnp.zeros_like(jac_x), jnp.zeros_like(jac_r), zero_steps)
