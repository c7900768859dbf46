"""jaxtyping aliases shared by the core modules."""

import jax.numpy as jnp
from jaxtyping import Array, Float


RGB = Float[Array, "3"]
Vec3 = Float[Array, "3"]
Scalar = Float[Array, ""]


def float_array(x) -> Array:
    """Field converter: an array of a floating dtype (integers become the default float)."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))
