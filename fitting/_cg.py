"""Preconditioned conjugate gradients that stop on the residual alone: the textured fit's
texel solves (`fitting._texels`).

lineax's `CG` (0.1) also goes on until every step `dy_i` is within `atol + rtol |y_i|`,
with one `atol` for both spaces, the right-hand side's units. Where `b` is small against
the unknowns (a random textured scene: a 32 x 32 view, `max |b|` 7e-3, texels up to 36), a
tolerance of 1e-12 asked for steps below 7e-15, which the unknowns' own rounding exceeds:
every solve at 1e-12 ran its 4000 steps with its residual long converged, and the outer
solve stopped there, not converged, its shininess 1265 against a true 728. By the residual
alone (as SciPy's `cg` stops) the same fit converges in 14 outer steps to 1e-12 RMSE. The
arithmetic is lineax's otherwise: the same products in the same order, the residual
recomputed from `b - A y` every `stabilise_every` steps against drift.
"""

from collections.abc import Callable

import equinox.internal as eqxi
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int


def _dot(a: Array, b: Array) -> Float[Array, ""]:
    return jnp.dot(a.reshape(-1), b.reshape(-1), precision=jax.lax.Precision.HIGHEST)


def conjugate_gradient(
    matvec: Callable[[Array], Array],
    b: Float[Array, "*shape"],
    precondition: Callable[[Array], Array],
    y0: Float[Array, "*shape"],
    *,
    rtol: float | Float[Array, ""],
    atol: float | Float[Array, ""],
    max_steps: int,
    stabilise_every: int = 10,
) -> tuple[Float[Array, "*shape"], Int[Array, ""]]:
    """Solve `A y = b` for a symmetric positive (semi)definite `A` (`matvec`), with a
    symmetric positive definite preconditioner `M ~ A^-1` (`precondition`), from `y0`,
    until every entry of the residual is within `atol + rtol |b_i|` or `max_steps` steps
    (a breakdown, `p^T A p` at rounding level, stops it too). Not differentiated: callers
    take their derivatives by their own solves.

    **Returns:** `(y, steps)`; `steps == max_steps` where it did not converge.
    """
    scale = atol + rtol * jnp.abs(b)
    r = b - matvec(y0)
    p = precondition(r)
    gamma = _dot(p, r)
    # lineax's breakdown threshold, `2 eps n` relative.
    rcond = 2 * jnp.finfo(b.dtype).eps * b.size

    def cond(carry):
        _, r, _, gamma, step, broken = carry
        return (gamma > 0) & (step < max_steps) & ~broken & (jnp.max(jnp.abs(r) / scale) > 1)

    def body(carry):
        y, r, p, gamma, step, _ = carry
        mat_p = matvec(p)
        inner = _dot(mat_p, p)
        broken = jnp.abs(inner) <= 100 * rcond * jnp.abs(gamma)
        alpha = jnp.where(broken, 0.0, gamma / jnp.where(broken, 1.0, inner))
        y = y + alpha * p
        step = step + 1
        # One branch for every column of a batch (under `vmap` a batched predicate would
        # run both): recomputed when any column's step is due, as lineax does.
        stable = eqxi.nonbatchable(eqxi.unvmap_max(step) % stabilise_every == 0)
        r = jax.lax.cond(stable, lambda: b - matvec(y), lambda: r - alpha * mat_p)
        z = precondition(r)
        gamma, gamma_before = _dot(z, r), gamma
        p = z + (gamma / jnp.where(broken, 1.0, gamma_before)) * p
        return y, r, p, gamma, step, broken

    carry = (y0, r, p, gamma, jnp.array(0), jnp.array(False))
    y, _, _, _, steps, _ = jax.lax.while_loop(cond, body, carry)
    return y, steps
