"""The outer solve over the free log-shininess values: the start grid (`best_start`), the
strategy `fitting._solve.solve` runs (`TexelProjection`), the Gauss-Newton-family solver it
makes warm-start each projection (`ProjectedGaussNewton`) and its stopping test
(`newton_finished`), and the Jacobians at the solution (`solve_textured`).
"""

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from .._cache import Program
from .._params import LOG_SHININESS_LIMIT
from .._solve import AbstractStrategy, solve
from .._solvers import History, use_block_normal
from .normal import normal_entries, normal_product
from .operator import TexturedProblem, _moves, _pulled, apply, light_bases, shininess_at
from .precondition import _spd_inverse
from .projection import CGSettings, _jacobians, _solve_unknowns, linearized, project


__all__ = ["COLD_DISTANCE", "JACOBIAN_ERROR", "NEWTON_FINISH", "START_STEPS", "START_TOLERANCE",
    "ProjectedGaussNewton", "TexelProjection", "TexelSolve", "best_start", "material_losses",
    "newton_finished", "solve_textured", "textured_start"]


# A cold start counts as this far (log shininess) from a warm one: its first projection is
# solved roughly (`CGSettings.tolerances`).
COLD_DISTANCE = 1.0
# The start grid's rough solves: to this tolerance, in at most this many CG steps (a limit the
# solves stop at ranks the candidates by unconverged losses, and can pick a local minimum).
START_TOLERANCE = 1e-3
START_STEPS = 200

# The outer solve stops at an accepted point whose Gauss-Newton step `d` is within
# `max(t, NEWTON_FINISH sqrt(t))`, `t = atol + rtol |y|`, and takes that step to first
# order (the point, its unknowns and residual along their Jacobians), at no further
# projection: what that neglects is the next step, about `C d^2 <= C NEWTON_FINISH^2 t`,
# within the tolerance for a curvature `C` below 1e4.
NEWTON_FINISH = 1e-2
# The multi-start grid of shininess values (as `fitting._varpro.START_GRID`).
_START_GRID = (1.0, 4.0, 16.0, 64.0, 256.0, 1024.0, 4096.0)


def material_losses(problem: TexturedProblem, log_shininess, warm: Float[Array, "3 U"]
                    ) -> tuple[Float[Array, " M"], Float[Array, "3 U"]]:
    """Each material's share of the projected loss (materials own disjoint pixels), from a
    rougher solve started at `warm` (it only ranks the start candidates), and the unknowns
    it found."""
    bases = light_bases(problem, shininess_at(problem, log_shininess))
    normal = normal_entries(problem, bases)
    left, pulled = _pulled(problem, bases)
    x, _ = _solve_unknowns(problem, bases, normal, START_TOLERANCE, START_STEPS, warm, pulled)
    # `|A_free x - left|^2 = x^T N x - 2 x^T A^T left + |left|^2` per material, through the
    # normal matrix (a product, cheaper than a pass over the pixels); the unknowns of a
    # block are its material's.
    free = x * problem.free_mask
    share = jnp.sum(free * (normal_product(problem, normal, free) - 2.0 * pulled), axis=0)
    losses = jnp.zeros(problem.shininess.shape, x.dtype)
    for b in problem.blocks:
        losses = losses.at[b.material].add(jnp.sum(share[b.offset:b.offset + b.size]))
    for view, rest in zip(problem.views, left):
        material = view.terms.material.reshape(view.blend.shape)[:, 0]
        losses = losses + jax.ops.segment_sum(jnp.sum(rest ** 2, axis=0), material,
                                              num_segments=losses.shape[0])
    return losses, x


@Program
def best_start(problem: TexturedProblem) -> Float[Array, " S"]:
    """Per material with a free shininess, the start (its given value or one of a log grid)
    whose projected loss is least: a lobe that starts on no pixel would not move."""
    given = jnp.log(jnp.maximum(problem.shininess[jnp.asarray(problem.shininess_free)], 1e-3))
    grid = jnp.log(jnp.asarray(_START_GRID, given.dtype))
    candidates = jnp.concatenate([given[None], jnp.broadcast_to(
        grid[:, None], (grid.size, given.size))])
    # Each candidate's solve starts from the one before's unknowns (the colour texture
    # hardly moves with the shininess).
    _, losses = jax.lax.scan(lambda x, c: material_losses(problem, c, x)[::-1],
                             problem.start, candidates)
    losses = losses[:, jnp.asarray(problem.shininess_free)]
    best = jnp.argmin(losses, axis=0)
    start = candidates[best, jnp.arange(given.size)]
    # A grid point between two others moves to the vertex of the parabola through the three
    # losses (in log shininess), within half a grid step: Levenberg-Marquardt starts closer.
    k = jnp.clip(best, 2, grid.size - 1)  # rows 1..grid.size of `losses` are the grid
    low, mid, high = (losses[k + d, jnp.arange(given.size)] for d in (-1, 0, 1))
    curvature = low - 2.0 * mid + high
    step = grid[1] - grid[0]
    offset = jnp.clip(0.5 * (low - high) / jnp.where(curvature > 0, curvature, 1.0), -0.5, 0.5)
    inner = (best >= 2) & (best <= grid.size - 1) & (curvature > 0)
    return jnp.where(inner, start + offset * step, start)


class ProjectedGaussNewton(optx.AbstractGaussNewton):
    """A Gauss-Newton-family solver (the descent and search of the one it is made from:
    Levenberg-Marquardt's, Gauss-Newton's, Dogleg's) for a projected residual whose solves
    start warm: `fn(y, (data, warm))` returns `(residual, aux)`, `aux = (y, x, jac_x, jac_r,
    residual, cg_steps)`, and this solver fills `warm = (y, x, jac_x)` from the last
    accepted point's aux, so that near convergence each projection takes a few CG steps
    instead of a hundred. The first point starts cold, as if `COLD_DISTANCE` from a warm
    start (solved roughly: `CGSettings.tolerances`).

    It stops where the Gauss-Newton step from the last accepted point is within tolerance
    (`newton_finished`: optimistix's own test also wants every residual entry to settle,
    which the projections' noise can keep from happening), or where a projection ran out
    of CG steps (its noise no further point removes); and returns that point with its
    step taken to first order (the point, its unknowns and residual along their
    Jacobians), at no further projection."""

    rtol: float
    atol: float
    norm: Callable
    descent: optx.AbstractDescent
    search: optx.AbstractSearch
    verbose: Callable
    cg_max_steps: int = eqx.field(static=True)

    def __init__(self, solver: optx.AbstractGaussNewton, cg_max_steps: int):
        self.rtol, self.atol, self.norm = solver.rtol, solver.atol, solver.norm
        self.descent, self.search, self.verbose = solver.descent, solver.search, solver.verbose
        self.cg_max_steps = cg_max_steps

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        state = super().init(fn, y, args, options, f_struct, aux_struct, tags)
        data, _ = args
        cold = (y - COLD_DISTANCE, data.start,
                jnp.zeros((y.shape[0], *data.start.shape), y.dtype))
        aux = (*cold, *state.aux[3:])
        return eqx.tree_at(lambda s: s.aux, state, aux)

    def step(self, fn, y, args, options, state, tags):
        data, _ = args
        return super().step(fn, y, (data, state.aux[:3]), options, state, tags)

    def terminate(self, fn, y, args, options, state, tags):
        terminate, result = super().terminate(fn, y, args, options, state, tags)
        # From the first step on, `state.aux` is the last accepted point's.
        accepted = ~state.first_step
        terminate = terminate | (accepted & (newton_finished(self, state.aux)[0]
                                             | (state.aux[5] >= self.cg_max_steps)))
        return terminate, optx.RESULTS.where(jnp.all(jnp.isfinite(y)), result,
                                             optx.RESULTS.nonfinite)

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        aux = state.aux
        finished, step = newton_finished(self, aux)
        step = jnp.where(finished & (aux[5] < self.cg_max_steps) & ~state.first_step,
                         step, 0.0)
        y = jnp.where(state.first_step, y, aux[0] + step)
        aux = (y, aux[1] + jnp.tensordot(step, aux[2], axes=1), aux[2], aux[3],
               aux[4] + step @ aux[3], aux[5])
        return y, aux, {}


def newton_finished(solver, aux) -> tuple[Bool[Array, ""], Float[Array, " S"]]:
    """Whether the Gauss-Newton step from the last accepted point (`aux`: its log-shininess,
    Jacobian and residual) is small enough to take to first order and stop
    (`NEWTON_FINISH`, each component), and the step. Under variable projection the
    residual is a function of the shininess alone, so a point the step would hardly move
    has converged, whatever noise the projections leave in the residual; optimistix's own
    test also wants every entry of the residual to change by less than `atol`, which that
    noise can exceed at every point, so that the outer solve would not stop."""
    y, jac_r, residual = aux[0], aux[3], aux[4]
    normal = jac_r @ jac_r.T
    ridge = 1e-12 * jnp.trace(normal) + jnp.finfo(normal.dtype).tiny
    step = -_spd_inverse(normal + ridge * jnp.eye(normal.shape[0], dtype=normal.dtype)) @ (
        jac_r @ residual)
    tolerance = solver.atol + solver.rtol * jnp.abs(y)
    bound = jnp.maximum(tolerance, NEWTON_FINISH * jnp.sqrt(tolerance))
    return jnp.all(jnp.abs(step) <= bound), step


class TexelProjection(AbstractStrategy):
    """The solver's unknowns are the free log-shininess values; every texel and constant
    colour is projected in closed form at each of them (`linearized`), its solves started
    warm where the solver is a `ProjectedGaussNewton` (which `adapt` makes of a
    Gauss-Newton-family one) and solved alone, to `settings.tolerance`, otherwise."""

    name = "varpro"
    has_aux = True
    settings: CGSettings = eqx.field(static=True)

    def prepare(self, problem: TexturedProblem):
        """`(problem, warm)`: no warm start (its point at infinity; `ProjectedGaussNewton`
        fills one in)."""
        count = len(problem.shininess_free)
        dtype = problem.start.dtype
        return problem, (jnp.full((count,), jnp.inf, dtype), problem.start,
                         jnp.zeros((count, *problem.start.shape), dtype))

    def residual(self, y, args):
        problem, (warm_y, warm_x, warm_jac) = args
        if y.shape[0] == 0:  # no free shininess: the projection alone, nothing to derive
            x, r, steps = project(y, problem, self.settings)
            return r, (y, x, warm_jac, jnp.zeros((0, r.shape[0]), r.dtype), r, steps)
        # No warm start: the point is solved on its own, from the start values, at the
        # tolerance (as at no distance).
        warm_y = jnp.where(jnp.isfinite(warm_y), warm_y, y)
        x, r, jac_x, jac_r, steps = linearized(y, problem, (warm_y, warm_x, warm_jac),
                                               self.settings)
        return r, (y, x, jac_x, jac_r, r, steps)

    def theta(self, y, args):
        return jnp.exp(y)

    def start(self, problem, y):
        return y

    def adapt(self, solver, problem):
        """Levenberg-Marquardt's steps solve its normal equations as a diagonal: materials
        own disjoint pixels and unknowns, so each shininess's column of the projected
        residual's Jacobian has its own rows and `J^T J` is diagonal. optimistix's default
        QR of the whole `(R + S) x S` damped Jacobian costs `R x S^2`, and on a CPU it gave
        different steps for the same Jacobian from run to run (some far too long)."""
        solver = use_block_normal(solver, range(len(problem.shininess_free)))
        if isinstance(solver, optx.AbstractGaussNewton):
            return ProjectedGaussNewton(solver, self.settings.max_steps)
        return solver


# A derivative solve to a tolerance `t` leaves each column of the projected residual's
# Jacobian off by up to about `JACOBIAN_ERROR * t` of the lobe's own motion `|dA x|`
# (a bound with room: `CGSettings`' `J^T J` is within `(75 t)^2`).
JACOBIAN_ERROR = 75.0


@Program
def _unsure(problem: TexturedProblem, y, x, jac_r, settings: CGSettings) -> Bool[Array, " S"]:
    """Per free shininess, whether its column of the projected residual's Jacobian (solved
    to `settings.derivative_tolerance`) is within its solves' error of zero
    (`JACOBIAN_ERROR` times its lobe's own motion `|dA x|`)."""
    moves = lambda b: _moves(problem.views, b)

    def motion(unit):
        _, moving = jax.jvp(lambda t: light_bases(problem, shininess_at(problem, t)), (y,), (unit,))
        return sum(jnp.sum(m ** 2) for m in apply(problem, moving, x, moves))

    units = jnp.eye(y.shape[0], dtype=y.dtype)
    error = (JACOBIAN_ERROR * max(settings.derivative_tolerance, settings.tolerance)) ** 2
    return jnp.sum(jac_r ** 2, axis=1) <= error * jax.vmap(motion)(units)


@Program
def _jacobians_at(problem: TexturedProblem, y, x, warm, settings: CGSettings):
    """`_jacobians` at the solution `(y, x)`, to `settings.tolerance`, from `warm`."""
    bases = light_bases(problem, shininess_at(problem, y))
    return _jacobians(problem, y, bases, normal_entries(problem, bases), x,
                      apply(problem, bases, x), settings.tolerance, settings.max_steps, warm)


def _settled(problem: TexturedProblem, y, x, jacobians, settings: CGSettings):
    """The Jacobians at the solution (`_jacobians`' `(jac_x, jac_r)`, solved to
    `settings.derivative_tolerance`), solved again to `settings.tolerance` where some
    shininess's column is within that error of zero (`_unsure`): a shininess the targets do
    not determine (its lobe's motion made up for exactly by the unknowns) would otherwise
    show the solves' error as its curvature `|J_k|^2`, and be reported determined. The test
    is a program of its own, and the solves again another, compiled only where some column
    is unsure."""
    jac_x, jac_r = jacobians
    if not np.any(np.asarray(_unsure(problem, y, x, jac_r, settings))):
        return jacobians
    return _jacobians_at(problem, y, x, jac_x, settings)


class TexelSolve(NamedTuple):
    """`solve_textured`'s outcome: the unknowns `x` `(3, U)` and free log-shininess `y` at
    the solution, optimistix's `result`, the outer steps, the last projection's CG steps,
    the weighted residual there, the Jacobians of the unknowns and the residual by `y`
    (`None` with no free shininess), and the solve's run and compile seconds."""

    x: Float[Array, "3 U"]
    y: Float[Array, " S"]
    result: optx.RESULTS
    steps: int
    cg_steps: int
    residual: Float[Array, " R"]
    jacobians: tuple | None
    seconds: float
    compile_seconds: float


def textured_start(problem: TexturedProblem, multistart: bool = True) -> Float[Array, " S"]:
    """The outer solve's start: the free log-shininess values given, or (`multistart`) the
    best of them and a grid (`best_start`), within `LOG_SHININESS_LIMIT`."""
    if not problem.shininess_free:
        return jnp.zeros((0,), problem.start.dtype)
    y0 = (best_start(problem) if multistart else jnp.log(jnp.maximum(
        problem.shininess[jnp.asarray(problem.shininess_free)], 1e-3)))
    return jnp.clip(y0, -LOG_SHININESS_LIMIT, LOG_SHININESS_LIMIT)


def solve_textured(problem: TexturedProblem, solver, *, max_steps: int,
                   multistart: bool = True, y0: Float[Array, " S"] | None = None,
                   settings: CGSettings = CGSettings(loosest=1e-6, derivative_tolerance=1e-4),
                   history: History | None = None) -> TexelSolve:
    """The outer solve over the free log-shininess (`solver`, Levenberg-Marquardt by default,
    on the projected residual: `TexelProjection` through `fitting._solve.solve`, the one
    driver) from `y0` (default: `textured_start`), then the closed-form unknowns there; the
    projections' CG solves as `settings` says (by default the points far from the last
    accepted one to as little as 1e-6: `CGSettings.tolerances`; the derivatives to 1e-4,
    where `J^T J` is within 6e-5: fewer CG steps for as many points)."""
    if y0 is None:
        y0 = textured_start(problem, multistart)
    solved = solve(TexelProjection(settings), solver, y0, problem, max_steps=max_steps,
                   history=history)
    y, x, jac_x, jac_r, residual, cg_steps = solved.aux
    jacobians = (_settled(problem, y, x, (jac_x, jac_r), settings)
                 if problem.shininess_free else None)
    return TexelSolve(x, y, solved.result, solved.steps, int(cg_steps), residual, jacobians,
                      solved.seconds, solved.compile_seconds)
