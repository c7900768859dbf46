"""Output transforms, kept apart from the lighting equation: exposure, clamp, sRGB.

All take and return arrays of any shape (`...`), channel-last; shading itself returns linear,
unclamped (HDR) RGB.
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float


def apply_exposure(linear: Float[ArrayLike, "..."], stops: float) -> Float[Array, "..."]:
    """Scale linear radiance by `2**stops` (photographic exposure)."""
    return jnp.asarray(linear) * (2.0**stops)


def clamp_unit(x: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """Clamp to [0, 1], as GL does to lit colors and as an LDR image stores them."""
    return jnp.clip(jnp.asarray(x), 0.0, 1.0)


def srgb_encode(linear: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """The sRGB transfer function (IEC 61966-2-1), linear in [0, 1] -> encoded in [0, 1].

    Input is clamped to [0, 1] first: an sRGB image cannot hold HDR values.
    """
    x = clamp_unit(linear)
    # The inner where keeps the 1/2.4 power away from 0, whose derivative is infinite.
    high = x > 0.0031308
    safe = jnp.where(high, x, 1.0)
    # 1 + 1.055 (x^(1/2.4) - 1) is the standard curve rearranged so that x = 1 maps to exactly 1.
    return jnp.where(high, 1.0 + 1.055 * (safe ** (1.0 / 2.4) - 1.0), 12.92 * x)


def srgb_decode(encoded: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """Inverse of `srgb_encode`: sRGB-encoded values in [0, 1] -> linear."""
    x = clamp_unit(encoded)
    high = x > 0.04045
    safe = jnp.where(high, x, 1.0)
    return jnp.where(high, ((safe + 0.055) / 1.055) ** 2.4, x / 12.92)
