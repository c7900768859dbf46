"""Field converters and type aliases shared by the core modules."""

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


def float_array(x) -> Array:
    """Field converter: an array of a floating dtype (integers become the default float)."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


# A colour given by a user: three numbers or a `(3,)` array.
ColorLike = tuple[float, float, float] | Float[Array, "3"] | Float[np.ndarray, "3"]
