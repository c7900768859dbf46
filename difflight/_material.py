"""Material: the Phong reflectance of one surface (or a stack of them)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._custom_types import float_array, values_repr
from ._errors import InputError


# A material's colour fields, in the order GL sums their terms (and the fits stack them).
COLOR_FIELDS = ("emission", "ambient", "diffuse", "specular")


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


class Material(eqx.Module):
    """GL material: linear RGB colours and a specular exponent.

    Fields may carry leading batch axes `*M` (a stack of materials, see `stack_materials`); a
    single material has colours of shape `(3,)` and a `()` shininess.

    **Arguments:**

    - `ambient`: reflects global and per-light ambient light. GL default 0.2.
    - `diffuse`: Lambertian reflectance. GL default 0.8.
    - `specular`: Blinn-Phong (or Phong) lobe colour. GL default 0.
    - `emission`: light emitted regardless of lighting. GL default 0.
    - `shininess`: specular exponent `s >= 0`; GL caps it at 128, difflight allows far more
      (tested to 1e5). `s = 0` makes the lobe the step `[n.l > 0]` (GL's `0^0 = 1`).
    """

    ambient: Float[Array, "*M 3"] = eqx.field(
        converter=float_array, default=(0.2, 0.2, 0.2)
    )
    diffuse: Float[Array, "*M 3"] = eqx.field(converter=float_array, default=(0.8, 0.8, 0.8))
    specular: Float[Array, "*M 3"] = eqx.field(converter=float_array, default=(0.0, 0.0, 0.0))
    emission: Float[Array, "*M 3"] = eqx.field(converter=float_array, default=(0.0, 0.0, 0.0))
    shininess: Float[Array, "*M"] = eqx.field(converter=float_array, default=0.0)

    def __repr__(self) -> str:
        return values_repr(self)

    def __check_init__(self):
        batch = jnp.shape(self.shininess)
        for name in COLOR_FIELDS:
            shape = jnp.shape(getattr(self, name))
            if shape != (*batch, 3):
                raise ValueError(
                    f"`Material({name}=...)` must have shape {(*batch, 3)}, got {shape}."
                )
        # Value checks only on concrete inputs: under jit the fields are tracers.
        if all(_is_concrete(getattr(self, n)) for n in ("shininess", "diffuse")):
            s = np.asarray(self.shininess)
            if not np.all(np.isfinite(s)) or np.any(s < 0):
                raise InputError(f"material shininess must be finite and >= 0, got {s.tolist()}")
            for name in COLOR_FIELDS:
                value = np.asarray(getattr(self, name))
                if not np.all(np.isfinite(value)) or np.any(value < 0):
                    raise InputError(
                        f"material {name} must be finite and >= 0, got {value.tolist()}"
                    )

    @property
    def count(self) -> int:
        """Number of materials in a stack (1 for a single material)."""
        return int(np.prod(jnp.shape(self.shininess), dtype=int))


def stack_materials(materials) -> Material:
    """Stack single materials into one `Material` with a leading axis `M` (index = position).
    Values keep their dtype whatever the caller's x64 mode: a scene's materials hold float64
    (`parse_scene`), which a stack made with x64 off would truncate to float32."""
    materials = list(materials)
    if not materials:
        raise ValueError("`stack_materials` needs at least one material.")
    stack = lambda *xs: jnp.stack(xs)
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(materials)):
        return jax.tree.map(stack, *materials)  # inside a trace: its own mode
    with jax.enable_x64(True):
        return jax.tree.map(stack, *materials)


def unstack_materials(materials: Material) -> list[Material]:
    """The materials of a stack, one by one: the inverse of `stack_materials`."""
    return [jax.tree.map(lambda x: x[i], materials) for i in range(materials.shininess.shape[0])]
