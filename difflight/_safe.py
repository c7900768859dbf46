"""Gradient-safe elementary operations (the double-`where` pattern).

A single `jnp.where(ok, f(x), 0)` still differentiates `f` at the excluded points, and
`0 * inf = nan` then leaks into the gradient. Every function here first replaces the excluded
inputs by a harmless value, so value, gradient and Jacobian stay finite everywhere.
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float


def _tiny(x: Array) -> float:
    return float(jnp.finfo(x.dtype).tiny)


def _scaled(v: Array, min_length: float | None = None):
    # Dividing by the largest component first keeps |v|^2 from overflowing (|v| > 1e154 in
    # float64, 1.8e19 in float32) or underflowing, and the derivative 1/|v| finite.
    scale = jnp.max(jnp.abs(v), axis=-1, keepdims=True)
    ok = scale > (_tiny(v) if min_length is None else min_length)
    unit_ish = v / jnp.where(ok, scale, 1.0)
    n2 = jnp.where(ok, jnp.sum(unit_ish * unit_ish, axis=-1, keepdims=True), 1.0)
    return scale, ok, n2, unit_ish


def safe_norm(v: Float[ArrayLike, "*B 3"]) -> Float[Array, "*B"]:
    """Euclidean length over the last axis; 0 with a zero (not NaN) gradient at `v = 0`."""
    scale, ok, n2, _ = _scaled(jnp.asarray(v))
    return jnp.where(ok, scale * jnp.sqrt(n2), 0.0)[..., 0]


def safe_normalize(
    v: Float[ArrayLike, "*B 3"], *, min_length: float | None = None
) -> Float[Array, "*B 3"]:
    """`v / |v|` over the last axis; exactly 0, with a finite Jacobian, for a zero vector.

    Vectors whose largest component is at most `min_length` (by default the dtype's smallest
    normal: their direction is not representable anyway) count as zero. The Jacobian is bounded
    by `1 / min_length`. Huge vectors normalise without overflow.
    """
    _, ok, n2, unit_ish = _scaled(jnp.asarray(v), min_length)
    return jnp.where(ok, unit_ish / jnp.sqrt(n2), 0.0)


def safe_pow(
    x: Float[ArrayLike, "*#B"], exponent: Float[ArrayLike, "*#B"]
) -> Float[Array, "*#B"]:
    """`max(x, 0) ** exponent` with GL's `0 ** 0 = 1`, finite gradients in `x` and `exponent`.

    For `x <= 0` the value is 1 where `exponent == 0` and 0 elsewhere, with zero gradient.
    """
    x = jnp.asarray(x)
    positive = x > 0
    safe_x = jnp.where(positive, x, 1.0)
    return jnp.where(positive, safe_x**exponent, jnp.where(exponent == 0, 1.0, 0.0))


def safe_reciprocal(x: Float[ArrayLike, "*B"]) -> Float[Array, "*B"]:
    """`1 / x` for `x > 0`, floored at `sqrt(tiny)` so value and derivative stay finite.

    The floor is `sqrt` of the smallest normal: `1 / floor^2` (the derivative there) must
    itself be finite, and the double `where` keeps the excluded branch out of the gradient.
    """
    x = jnp.asarray(x)
    floor = _tiny(x) ** 0.5
    ok = x > floor
    return jnp.where(ok, 1.0 / jnp.where(ok, x, 1.0), 1.0 / floor)
