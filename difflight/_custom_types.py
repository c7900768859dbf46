"""Field converters, type aliases and the value repr shared by the core modules."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


def float_array(x) -> Array:
    """Field converter: an array of a floating dtype (integers become the default float)."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


# A colour given by a user: three numbers or a `(3,)` array.
ColorLike = tuple[float, float, float] | Float[Array, "3"] | Float[np.ndarray, "3"]


def values_repr(module) -> str:
    """`Name(field=value, ...)` with the numbers themselves (equinox's repr shows only shapes,
    `f32[3]`), for a Module of a few small arrays: a material, a light. Large or traced
    fields keep their shape."""
    parts = []
    for field in dataclasses.fields(module):
        value = getattr(module, field.name)
        if isinstance(value, jax.core.Tracer) or np.size(value) > 12:
            text = f"{jnp.dtype(value.dtype).name}{list(np.shape(value))}"
        else:
            array = np.asarray(value)
            text = np.array2string(array, precision=6, separator=", ", max_line_width=10**6
                                   ).replace("\n", "") if array.ndim else f"{array.item():.6g}"
        parts.append(f"{field.name}={text}")
    return f"{type(module).__name__}({', '.join(parts)})"
