"""The lighting model's switches (GL's `glLightModel` and `glShadeModel` state)."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._custom_types import float_array


SPECULAR_MODELS = ("blinn", "phong")
SHADING_MODES = ("phong", "gouraud", "flat")


class LightingModel(eqx.Module):
    """Scene-wide lighting state.

    **Arguments:**

    - `global_ambient`: `(3,)` linear RGB, GL's `GL_LIGHT_MODEL_AMBIENT` (default 0.2).
    - `local_viewer`: view vectors toward the eye from each point (True) or GL's fixed
      infinite-viewer direction, the camera axis (False, GL's default).
    - `two_sided`: back-facing points use the back material and the negated normal.
    - `specular_model`: `"blinn"` (GL's half vector `n.h`, default) or `"phong"` (reflection
      vector `r.v`).
    - `separate_specular`: GL's `GL_SEPARATE_SPECULAR_COLOR`, parsed and kept but with no
      effect yet: GL keeps the specular sum apart (`shade_components` returns it apart) and
      only clamping or texturing tells the two ways apart, and difflight's renders and fits
      are unclamped linear radiance without textures. Vertex colour clamping is not modelled.
    - `shading`: `"phong"` (per pixel on interpolated normals), `"gouraud"` (the equation at the
      vertices, colours interpolated) or `"flat"` (one normal per face).
    """

    global_ambient: Float[Array, "3"] = eqx.field(converter=float_array, default=(0.2, 0.2, 0.2))
    local_viewer: bool = eqx.field(static=True, default=False)
    two_sided: bool = eqx.field(static=True, default=False)
    specular_model: str = eqx.field(static=True, default="blinn")
    separate_specular: bool = eqx.field(static=True, default=False)
    shading: str = eqx.field(static=True, default="phong")

    def __check_init__(self):
        if jnp.shape(self.global_ambient) != (3,):
            raise ValueError("`LightingModel(global_ambient=...)` must have shape (3,).")
        if self.specular_model not in SPECULAR_MODELS:
            raise ValueError(
                f"`LightingModel(specular_model=...)` must be one of {SPECULAR_MODELS}, "
                f"got {self.specular_model!r}."
            )
        if self.shading not in SHADING_MODES:
            raise ValueError(
                f"`LightingModel(shading=...)` must be one of {SHADING_MODES}, "
                f"got {self.shading!r}."
            )
