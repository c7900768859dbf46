"""The one driver of every fit: a strategy's residual handed to optimistix, compiled, timed.

A strategy says what the solver's unknowns are. `Joint` hands it every free parameter;
variable projection (`fitting._varpro.VariableProjection`) only the shininess values, the
colours being solved in closed form inside its residual; for a scene with textures
`fitting._texels.TexelProjection` likewise, every texel in closed form. The driver returns
the physical values `theta` of the solver's free parameters (see `FreeSet`) and, for a
strategy whose residual has aux (`has_aux`), that aux at the solution.
"""

import abc
import dataclasses
import time
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Float

from ._cache import Program
from ._problem import Problem, residuals
from ._solvers import History, Solver, use_block_normal, with_history


class AbstractStrategy(eqx.Module):
    """What the solver's unknowns `y` are, and how they give the free parameters."""

    name: eqx.AbstractClassVar[str]
    # Whether `residual` returns `(residual, aux)`; the aux at the solution is `Solved.aux`.
    has_aux: ClassVar[bool] = False

    @abc.abstractmethod
    def prepare(self, problem: Problem):
        """**Returns:** the residual's `args`, computed once per solve."""

    @abc.abstractmethod
    def residual(self, y, args) -> Float[Array, " R"]:
        """The optimistix residual `fn(y, args)` (with `has_aux`, `(residual, aux)`)."""

    @abc.abstractmethod
    def theta(self, y, args) -> Float[Array, " P"]:
        """The physical values of every free parameter at the solver's `y`."""

    @abc.abstractmethod
    def start(self, problem: Problem, y: Float[Array, " P"]):
        """The solver's start, from an unconstrained start `y` of every free parameter."""

    @abc.abstractmethod
    def adapt(self, solver: Solver, problem: Problem) -> Solver:
        """`solver`, with linear algebra suited to this strategy's Jacobian."""


class Joint(AbstractStrategy):
    """Every free parameter is the solver's, unconstrained (`FreeSet.physical`)."""

    name = "joint"

    def prepare(self, problem):
        return problem

    def residual(self, y, args):
        return residuals(y, args)

    def theta(self, y, args):
        return args.free.physical(y)

    def start(self, problem, y):
        return y

    def adapt(self, solver, problem):
        """With the light colours fixed each material's parameters move only its own pixels,
        so `J^T J` is block diagonal, a block per material (`BlockNormal`): in float64,
        Levenberg-Marquardt solves its normal equations by blocks, whatever the number of
        materials. In float32 it keeps its QR (normal equations square the condition number,
        and float32 has none to spare)."""
        if problem.free.lights or problem.fixed.shininess.dtype != jnp.float64:
            return solver
        _, kind_of_slot = problem.free.kinds()
        return use_block_normal(solver, [owner for _, owner, _ in problem.free.slots()],
                                kind_of_slot)


def solve_problem(strategy: AbstractStrategy, solver: Solver, y0, problem: eqx.Module,
                  max_steps: int):
    """`(theta, result, steps, aux)` of one solve (`aux`: `None` for a strategy without),
    traced inside the caller's program (`fit_many` maps it over a batch); `solve` compiles
    and times it alone."""
    args = strategy.prepare(problem)
    solver = strategy.adapt(solver, problem)
    if jnp.size(y0) == 0:  # nothing for the solver: the strategy's closed form is the fit
        aux = strategy.residual(y0, args)[1] if strategy.has_aux else None
        return strategy.theta(y0, args), optx.RESULTS.successful, jnp.array(0, jnp.int32), aux
    solution = optx.least_squares(strategy.residual, solver, y0, args=args,
                                  has_aux=strategy.has_aux, max_steps=max_steps, throw=False)
    return (strategy.theta(solution.value, args), solution.result,
            solution.stats["num_steps"], solution.aux if strategy.has_aux else None)


_solve_jit = Program(solve_problem)


def compile_and_run(jitted, *args, before_run=None):
    """Lower and compile `jitted` for `args`, then run it once.

    **Returns:** `(outputs, compile_seconds, seconds)`; `seconds` spans the run and any
    host callbacks it made (`before_run` is called just before it starts).
    """
    start = time.perf_counter()
    compiled = jitted.compile(*args)
    compile_seconds = time.perf_counter() - start
    if before_run is not None:
        before_run()
    start = time.perf_counter()
    outputs = jax.block_until_ready(compiled(*args))
    jax.effects_barrier()
    return outputs, compile_seconds, time.perf_counter() - start


@dataclasses.dataclass(frozen=True)
class Solved:
    """One solve's outcome: physical `theta` of every free parameter, optimistix's `result`,
    the solver's step count, its run and compile seconds, and the strategy's aux at the
    solution (`None` for a strategy without)."""

    theta: Float[Array, " P"]
    result: optx.RESULTS
    steps: int
    seconds: float
    compile_seconds: float
    aux: Any = None


def solve(strategy: AbstractStrategy, solver: Solver, y0: Float[Array, " P"],
          problem: eqx.Module, *, max_steps: int, history: History | None = None) -> Solved:
    """Solve `problem` (a `Problem`, or the staged problem of the strategy's own kind) from
    the unconstrained start `y0` of every free parameter.

    With `history`, the solver reports every step to it (see `with_history`)."""
    if history is not None:
        solver = with_history(solver, history)

    def restart_clock():
        if history is not None:
            history.start = time.perf_counter()

    (theta, result, steps, aux), compile_seconds, seconds = compile_and_run(
        _solve_jit, strategy, solver, strategy.start(problem, y0), problem, max_steps,
        before_run=restart_clock)
    return Solved(theta, result, int(steps), seconds, compile_seconds, aux)
