"""Texture maps: per-texel material colours looked up at interpolated UVs, as GL samples them.

GL's conventions (OpenGL 2.1, section 3.8.8): UV `(0, 0)` is the bottom-left of the image, so
an image file's top row is `v = 1`; the texel in row `i` from the top and column `j` of a
`W x H` texture has its centre at `u = (j + 0.5) / W`, `v = 1 - (i + 0.5) / H`. `GL_LINEAR`
blends the four texels around `(u W - 0.5, v H - 0.5)` bilinearly; `GL_NEAREST` takes the
texel that holds `(u W, v H)`. `GL_REPEAT` wraps texel indices modulo the size,
`GL_CLAMP_TO_EDGE` clamps them to the edge. No mipmaps: a minified texture aliases as GL's
`GL_LINEAR` minification filter does.

A lookup is a fixed linear map from texels to pixels (`texture_taps`: at most four texel
indices and weights per pixel), which is how a fitter solves for texels in closed form.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._material import COLOR_FIELDS


WRAP_MODES = ("repeat", "clamp")
FILTERS = ("linear", "nearest")
# The colour fields a texture can replace (shininess stays one number per material).
TEXTURE_FIELDS = COLOR_FIELDS


class Texture(eqx.Module):
    """A colour texture: linear RGB texels, `(H, W, 3)`, row 0 the top of the image (`v = 1`).

    **Arguments:**

    - `texels`: linear RGB, `>= 0`.
    - `wrap`: `"repeat"` (`GL_REPEAT`, default) or `"clamp"` (`GL_CLAMP_TO_EDGE`).
    - `filter`: `"linear"` (`GL_LINEAR`, bilinear, default) or `"nearest"` (`GL_NEAREST`).
    """

    texels: Float[Array | np.ndarray, "H W 3"]
    wrap: str = eqx.field(static=True, default="repeat")
    filter: str = eqx.field(static=True, default="linear")

    def __check_init__(self):
        if self.wrap not in WRAP_MODES:
            raise ValueError(f"`Texture(wrap=...)` must be one of {WRAP_MODES}, got {self.wrap!r}")
        if self.filter not in FILTERS:
            raise ValueError(
                f"`Texture(filter=...)` must be one of {FILTERS}, got {self.filter!r}")
        shape = np.shape(self.texels)
        if len(shape) != 3 or shape[2] != 3 or shape[0] < 1 or shape[1] < 1:
            raise ValueError(f"`Texture(texels=...)` must have shape (H, W, 3), got {shape}")

    def __repr__(self) -> str:
        h, w, _ = np.shape(self.texels)
        return f"Texture({w}x{h}, wrap={self.wrap!r}, filter={self.filter!r})"

    @property
    def shape(self) -> tuple[int, int]:
        """`(H, W)` in texels."""
        return tuple(np.shape(self.texels)[:2])

    def with_texels(self, texels) -> "Texture":
        """The same sampling state over other texels (a fitted texture)."""
        return Texture(texels, wrap=self.wrap, filter=self.filter)

    def filled(self, color) -> "Texture":
        """The same size and sampling state, every texel at `colour` (RGB; a flat start)."""
        color = np.asarray(color, np.float64)
        return self.with_texels(np.broadcast_to(color, np.shape(self.texels)).copy())


def _wrap_index(index: Array, size: int, wrap: str) -> Array:
    return jnp.mod(index, size) if wrap == "repeat" else jnp.clip(index, 0, size - 1)


def texture_taps(shape: tuple[int, int], uv: Float[Array | np.ndarray, "N 2"], *,
                 wrap: str = "repeat", filter: str = "linear"
                 ) -> tuple[Int[Array, "N 4"], Float[Array, "N 4"]]:
    """The texels a lookup at each `uv` reads, as flat row-major indices into an `(H, W)`
    texture, and their weights (summing to 1; `nearest` puts all of it on the first). A
    fixed linear map from texels to pixels, used both ways by a fitter."""
    height, width = shape
    uv = jnp.asarray(uv)
    if filter == "nearest":
        column = _wrap_index(jnp.floor(uv[:, 0] * width).astype(jnp.int32), width, wrap)
        row_up = _wrap_index(jnp.floor(uv[:, 1] * height).astype(jnp.int32), height, wrap)
        index = (height - 1 - row_up) * width + column
        weights = jnp.zeros((uv.shape[0], 4), uv.dtype).at[:, 0].set(1.0)
        return jnp.repeat(index[:, None], 4, axis=1), weights
    x = uv[:, 0] * width - 0.5
    y = uv[:, 1] * height - 0.5  # rows counted up from the bottom, as v is
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    columns = [_wrap_index(x0.astype(jnp.int32) + d, width, wrap) for d in (0, 1)]
    rows = [height - 1 - _wrap_index(y0.astype(jnp.int32) + d, height, wrap) for d in (0, 1)]
    index = jnp.stack([rows[0] * width + columns[0], rows[0] * width + columns[1],
                       rows[1] * width + columns[0], rows[1] * width + columns[1]], axis=1)
    weights = jnp.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    return index, weights


def texture_lookup(texels: Float[Array, "T 3"], index: Int[Array, "N 4"],
                   weights: Float[Array, "N 4"]) -> Float[Array, "N 3"]:
    """Apply `texture_taps`: the filtered colour at each pixel from flat `(H * W, 3)` texels."""
    return jnp.sum(texels[index] * weights[:, :, None], axis=1)


def sample_texture(texture: Texture, uv: Float[Array | np.ndarray, "N 2"]) -> Float[Array, "N 3"]:
    """`texture` looked up at each `uv` (GL's filtering and wrapping; see the module)."""
    texels = jnp.asarray(texture.texels)
    index, weights = texture_taps(texture.shape, jnp.asarray(uv, texels.dtype),
                                  wrap=texture.wrap, filter=texture.filter)
    return texture_lookup(texels.reshape(-1, 3), index, weights)


class MaterialTextures(eqx.Module):
    """The textured colour fields of a material stack: `textures[k]` replaces field
    `fields[k]` of material `materials[k]` (at most one texture per material and field)."""

    textures: tuple[Texture, ...] = ()
    materials: tuple[int, ...] = eqx.field(static=True, default=())
    fields: tuple[str, ...] = eqx.field(static=True, default=())

    def __repr__(self) -> str:
        inner = ", ".join(f"materials[{m}].{f}: {t!r}"
                          for t, m, f in zip(self.textures, self.materials, self.fields))
        return f"MaterialTextures({inner})"

    def __check_init__(self):
        keys = list(zip(self.materials, self.fields))
        if not len(self.textures) == len(self.materials) == len(self.fields):
            raise ValueError("`MaterialTextures`: textures, materials and fields must pair up")
        if len(set(keys)) != len(keys):
            raise ValueError("`MaterialTextures`: one texture per material and field")
        for field in self.fields:
            if field not in TEXTURE_FIELDS:
                raise ValueError(f"`MaterialTextures`: {field!r} is not a colour field "
                                 f"({', '.join(TEXTURE_FIELDS)})")

    def __len__(self) -> int:
        return len(self.textures)

    def get(self, material: int, field: str) -> Texture | None:
        for texture, m, f in zip(self.textures, self.materials, self.fields):
            if (m, f) == (material, field):
                return texture
        return None

    def replace(self, textures) -> "MaterialTextures":
        """The same slots over other textures (in order)."""
        return MaterialTextures(tuple(textures), self.materials, self.fields)
