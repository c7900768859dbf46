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
    - `separate_specular`: GL's `GL_SEPARATE_SPECULAR_COLOR`: the specular sum is kept apart
      as a secondary colour (`shade_components` returns it apart). With vertex colours clamped
      (below) the primary and secondary colours are clamped apart at each vertex, interpolated
      apart and then summed; otherwise the two ways give the same image (no textures yet,
      which would modulate the primary alone).
    - `clamp_vertex_color`: GL's `GL_CLAMP_VERTEX_COLOR` (default True, GL's default): with
      Gouraud and flat shading each vertex colour is clamped to [0, 1] before it is
      interpolated (a clamped vertex passes no gradient). Per-pixel (`"phong"`) shading has no
      vertex colours: its HDR renders are unclamped, and LDR files clamp each pixel once.
    - `shading`: `"phong"` (per pixel on interpolated normals), `"gouraud"` (the equation at the
      vertices, colours interpolated) or `"flat"` (GL's `GL_FLAT`: each triangle takes the
      colour of its provoking vertex, the last of its three, lit with that vertex's position
      and normal).
    """

    global_ambient: Float[Array, "3"] = eqx.field(converter=float_array, default=(0.2, 0.2, 0.2))
    local_viewer: bool = eqx.field(static=True, default=False)
    two_sided: bool = eqx.field(static=True, default=False)
    specular_model: str = eqx.field(static=True, default="blinn")
    separate_specular: bool = eqx.field(static=True, default=False)
    shading: str = eqx.field(static=True, default="phong")
    clamp_vertex_color: bool = eqx.field(static=True, default=True)

    @property
    def clamps_vertices(self) -> bool:
        """Whether vertex colours are clamped before interpolation: GL's clamp is on and the
        shading has vertex colours (Gouraud, flat)."""
        return self.clamp_vertex_color and self.shading != "phong"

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
