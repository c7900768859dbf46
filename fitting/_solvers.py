"""Solvers by name (all optimistix), their defaults, and the per-step record of a solve."""

import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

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


def solver_name(solver: Solver) -> str:
    """The one name every message gives a solver: its `SOLVERS` name for an instance of the
    class `make_solver` builds for that name (Adam's `OptaxMinimiser` excepted: it may wrap
    any optax optimiser), else its class's name."""
    names = {optx.LevenbergMarquardt: "lm", optx.GaussNewton: "gauss_newton",
             optx.Dogleg: "dogleg", optx.BFGS: "bfgs", optx.LBFGS: "lbfgs",
             optx.NonlinearCG: "ncg"}
    return names.get(type(solver), type(solver).__name__)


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
            f"history: {solver_name(solver)} reports no steps (it has no `verbose` field)")
    return eqx.tree_at(lambda s: s.verbose, solver, history)


class _BlockNormalState(eqx.Module):
    inverse: Float[Array, "G K K"]  # the pseudo-inverse of each block of A^T A
    apply: lx.AbstractLinearOperator  # A^T, or A once transposed
    transposed: bool = eqx.field(static=True)


class BlockNormal(lx.AbstractLinearSolver):
    """Least squares `min |A x - b|` for an operator whose normal matrix `A^T A` is block
    diagonal, without materialising `A`: unknown `j` is entry `kinds[j]` of block
    `groups[j]` (a block holds at most one unknown of each kind; `A`'s columns in different
    blocks have disjoint supports). With `K` kinds, the `K` products `A^T A t_k` (`t_k` the
    indicator of kind `k`) hold every block (the rest of `A^T A t_k` is zero), so a step
    costs `K` passes through `A` and `A^T` whatever the number of blocks, where a QR of `A`
    costs `rows x P^2`. Each block is inverted by its eigenvalues, dropping those below
    `eps * K` of its largest (a pseudo-inverse, as lineax's QR gives for a singular `A`)."""

    groups: tuple[int, ...] = eqx.field(static=True)
    kinds: tuple[int, ...] = eqx.field(static=True)

    def _shape(self):
        return max(self.groups, default=-1) + 1, max(self.kinds, default=-1) + 1

    def init(self, operator, options):
        del options
        operator = lx.linearise(operator)
        count, kinds = self._shape()
        groups, kind = np.asarray(self.groups, int), np.asarray(self.kinds, int)
        dtype = operator.in_structure().dtype
        indicators = jnp.asarray(np.arange(kinds)[:, None] == kind[None, :], dtype)
        transpose = operator.transpose()
        columns = jax.vmap(lambda t: transpose.mv(operator.mv(t)))(indicators)  # (K, P)
        present = np.zeros((count, kinds), bool)
        present[groups, kind] = True
        # Kinds a block lacks get a unit diagonal, which the solve never touches.
        blocks = jnp.zeros((count, kinds, kinds), dtype).at[groups, kind].set(columns.T)
        blocks = blocks + jnp.asarray(np.eye(kinds)[None] * ~present[:, None, :], dtype)
        values, vectors = jnp.linalg.eigh(blocks)
        cutoff = jnp.finfo(dtype).eps * kinds * jnp.max(jnp.abs(values), axis=-1, keepdims=True)
        kept = values > cutoff
        scaled = vectors * jnp.where(kept, 1 / jnp.where(kept, values, 1), 0)[..., None, :]
        inverse = jnp.einsum("gik,gjk->gij", scaled, vectors)
        return _BlockNormalState(inverse, transpose, False)

    def _solve_blocks(self, inverse, vector):
        count, kinds = self._shape()
        groups, kind = np.asarray(self.groups, int), np.asarray(self.kinds, int)
        stacked = jnp.zeros((count, kinds), vector.dtype).at[groups, kind].set(vector)
        return jnp.einsum("gij,gj->gi", inverse, stacked)[groups, kind]

    def compute(self, state, vector, options):
        del options
        # A^+ = (A^T A)^+ A^T, and its transpose A (A^T A)^+.
        if state.transposed:
            solution = state.apply.mv(self._solve_blocks(state.inverse, vector))
        else:
            solution = self._solve_blocks(state.inverse, state.apply.mv(vector))
        return solution, lx.RESULTS.successful, {}

    def transpose(self, state, options):
        return _BlockNormalState(state.inverse, state.apply.transpose(),
                                 not state.transposed), options

    def conj(self, state, options):  # real operators only
        return state, options

    def assume_full_rank(self):
        return False


def use_block_normal(solver: Solver, groups, kinds=None) -> Solver:
    """`solver` with `BlockNormal(groups, kinds)` (default: one kind) in place of
    Levenberg-Marquardt's default QR; other solvers as they are."""
    if isinstance(solver, optx.LevenbergMarquardt) and isinstance(
            solver.descent.linear_solver, lx.QR):
        kinds = [0] * len(groups) if kinds is None else kinds
        return eqx.tree_at(lambda s: s.descent.linear_solver, solver,
                           BlockNormal(tuple(int(g) for g in groups),
                                       tuple(int(k) for k in kinds)))
    return solver
