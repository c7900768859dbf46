"""Shading a G-buffer: Phong, Gouraud and flat shading over the covered pixels only."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._camera import Camera
from ._custom_types import ColorLike
from ._gbuffer import GBuffer
from ._light import AbstractLight
from ._material import Material
from ._model import LightingModel
from ._phong import (
    Samples,
    as_stack,
    combine,
    incoming_light,
    incoming_specular,
    light_colors,
    shade_components,
    stage,
)
from ._texture import MaterialTextures, sample_texture


class Fragments(eqx.Module):
    """The covered pixels of a G-buffer, compacted, as the samples the equation runs on.

    Phong shading has one sample per pixel, the hit point (`K = 1`); flat shading one, the hit
    face's provoking vertex (its last corner, GL's `GL_FLAT`); Gouraud shading has the hit
    face's three corners (`K = 3`), whose colours are blended with the barycentric `weights`.

    - `samples`: `N * K` samples, pixel-major.
    - `weights`: `(N, K)` blend weights.
    - `pixel_index`: `(N,)` flat row-major pixel indices.
    - `shape`: `(H, W)` of the image.
    - `uv`: `(N, 2)` texture coordinates per pixel (`GBuffer.uv`), or `None`.
    """

    samples: Samples
    weights: Float[Array, "N K"]
    pixel_index: Int[Array, " N"]
    shape: tuple[int, int] = eqx.field(static=True)
    uv: Float[Array, "N 2"] | None = None

    @property
    def corners(self) -> int:
        return self.weights.shape[1]


def _unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def fragments(gbuffer: GBuffer, camera: Camera, model: LightingModel) -> Fragments:
    """Compact a G-buffer's covered pixels into the samples `model.shading` needs.

    The view vector is toward the camera's eye from each sample for a local viewer (GL's
    eye-space origin, for an orthographic camera too), and GL's fixed infinite-viewer
    direction (the camera axis, toward the eye) otherwise.
    """
    index = gbuffer.pixel_index
    flat = lambda a: a.reshape(-1, *a.shape[2:])[index]
    n = index.size
    if model.shading in ("gouraud", "flat"):
        # The equation at the face's vertices: all three, or GL_FLAT's provoking vertex, the
        # last of the face's corners (`c` of trimesh's `(a, b, c)`, as GL_TRIANGLES takes it).
        k = 3 if model.shading == "gouraud" else 1
        corners = slice(3 - k, 3)
        position = flat(gbuffer.corner_position)[:, corners].reshape(-1, 3)
        normal = flat(gbuffer.corner_normal)[:, corners].reshape(-1, 3)
        weights = flat(gbuffer.barycentric) if model.shading == "gouraud" else np.ones((n, 1))
    else:
        k = 1
        position = flat(gbuffer.position)
        normal = flat(gbuffer.normal)
        weights = np.ones((n, 1))
    # GL's local viewer sits at the eye-space origin, the camera's eye, whatever the
    # projection (an orthographic camera's too); the infinite one looks along the axis.
    if model.local_viewer:
        view = _unit_rows(np.asarray(camera.eye, np.float64)[None, :] - position)
    else:
        view = np.broadcast_to(camera.view_axis, (n * k, 3))
    repeat = lambda a: np.repeat(flat(a), k, axis=0)
    samples = Samples(
        position=jnp.asarray(position),
        normal=jnp.asarray(normal),
        view=jnp.asarray(view),
        front_facing=jnp.asarray(repeat(gbuffer.front_facing)),
        material=jnp.asarray(repeat(gbuffer.material), jnp.int32),
        back_material=jnp.asarray(repeat(gbuffer.back_material), jnp.int32),
    )
    uv = None if gbuffer.uv is None else jnp.asarray(flat(gbuffer.uv))
    return Fragments(samples, jnp.asarray(weights), jnp.asarray(index, jnp.int32), gbuffer.shape,
                     uv)


def blend(fragments: Fragments, colors: Float[Array, "NK C"]) -> Float[Array, "N C"]:
    """Blend per-sample colours into per-pixel colours with the fragments' weights."""
    return blend_weights(fragments.weights, colors)


def blend_weights(weights: Float[Array, "N K"],
                  colors: Float[Array, "NK *C"]) -> Float[Array, "N *C"]:  # noqa: F821
    """Blend per-sample values (colours, or anything with trailing axes) into per-pixel
    values with per-pixel sample weights: the one blend of every shading and fitting path."""
    n, k = weights.shape
    trailing = colors.shape[1:]
    return jnp.sum(colors.reshape(n, k, *trailing)
                   * weights.reshape(n, k, *([1] * len(trailing))), axis=1)


def vertex_colors(weights: Float[Array, "N K"], primary: Float[Array, "NK 3"],
                  secondary: Float[Array, "NK 3"], *, clamp: bool, separate: bool
                  ) -> Float[Array, "N 3"]:
    """GL's colour path from the samples' primary and secondary colours to the pixels'.

    Without `clamp`, the blend of their sum. With `clamp` (`LightingModel.clamps_vertices`),
    each vertex colour is clamped to [0, 1] before it is blended: the sum's, or with
    `separate` (`GL_SEPARATE_SPECULAR_COLOR`) the primary's and the secondary's apart, summed
    after blending (their sum can exceed 1: a fixed-point framebuffer clamps it on writing,
    an LDR file here)."""
    if not clamp:
        return blend_weights(weights, primary + secondary)
    if separate:
        return (blend_weights(weights, jnp.clip(primary, 0.0, 1.0))
                + blend_weights(weights, jnp.clip(secondary, 0.0, 1.0)))
    return blend_weights(weights, jnp.clip(primary + secondary, 0.0, 1.0))


def to_image(
    fragments: Fragments,
    colors: Float[Array, "N 3"],
    *,
    background: ColorLike = (0.0, 0.0, 0.0),
) -> Float[Array, "H W 3"]:
    """Scatter per-pixel colours into a full frame; uncovered pixels get `background`."""
    h, w = fragments.shape
    frame = jnp.broadcast_to(jnp.asarray(background, colors.dtype)[None, :], (h * w, 3))
    return frame.at[fragments.pixel_index].set(colors).reshape(h, w, 3)


def incoming_by_field(fragments: Fragments, terms, colors, model: LightingModel,
                      shininess: Float[Array, " NK"]) -> dict[str, Float[Array, "N 3"]]:
    """The light each colour field multiplies, per pixel (blended over the fragments'
    samples): 1 for `emission`, the incoming ambient, diffuse and specular light (the last
    through the lobe of `shininess`, per sample). A textured field multiplies it per pixel."""
    ambient_in, diffuse_in = incoming_light(terms, colors, model.global_ambient)
    specular_in = incoming_specular(terms, shininess, colors[2])
    return {
        "emission": jnp.ones_like(blend(fragments, ambient_in)),
        "ambient": blend(fragments, ambient_in),
        "diffuse": blend(fragments, diffuse_in),
        "specular": blend(fragments, specular_in),
    }


def shade_fragments(
    fragments: Fragments,
    materials: Material,
    lights: tuple[AbstractLight, ...],
    model: LightingModel,
    *,
    textures: MaterialTextures = MaterialTextures(),
) -> Float[Array, "N 3"]:
    """The lighting equation on compacted fragments: `(N, 3)` linear RGB per covered pixel
    (vertex colours clamped where `model.clamps_vertices`).

    A textured field (`textures`) replaces its material's colour by the texture looked up
    at each pixel's UV, multiplying the light that field receives, interpolated per pixel
    (`incoming_by_field`): with Gouraud shading the light is computed at the vertices and
    the texture applied per pixel. Vertex clamping applies to the untextured fields' vertex
    colours only (a textured field has no colour at the vertices)."""
    if not len(textures):
        primary, secondary = shade_components(fragments.samples, materials, lights, model)
        return vertex_colors(fragments.weights, primary, secondary,
                             clamp=model.clamps_vertices, separate=model.separate_specular)
    if fragments.uv is None:
        raise ValueError("`shade_fragments(textures=...)` needs fragments with UVs")
    lights = tuple(lights)
    terms = stage(fragments.samples, lights, model)
    colors = light_colors(lights, terms.factor.dtype)
    stack = as_stack(materials)
    plain = stack
    for material, field in zip(textures.materials, textures.fields):
        plain = eqx.tree_at(lambda m, f=field: getattr(m, f), plain,
                            getattr(plain, field).at[material].set(0.0))
    primary, secondary = combine(terms, plain, colors, model.global_ambient)
    out = vertex_colors(fragments.weights, primary, secondary, clamp=model.clamps_vertices,
                        separate=model.separate_specular)
    incoming = incoming_by_field(fragments, terms, colors, model,
                                 stack.shininess[terms.material])
    pixel_material = terms.material.reshape(-1, fragments.corners)[:, 0]
    for texture, material, field in zip(textures.textures, textures.materials, textures.fields):
        value = sample_texture(texture, fragments.uv.astype(out.dtype)).astype(out.dtype)
        out = out + jnp.where((pixel_material == material)[:, None],
                              value * incoming[field], 0.0)
    return out


def shade_gbuffer(
    gbuffer: GBuffer,
    camera: Camera,
    materials: Material,
    lights: tuple[AbstractLight, ...],
    model: LightingModel,
    *,
    background: ColorLike = (0.0, 0.0, 0.0),
    chunk_pixels: int | None = None,
    textures: MaterialTextures = MaterialTextures(),
) -> Float[Array, "H W 3"]:
    """Render a G-buffer: linear HDR RGB `(H, W, 3)`, `background` where nothing was hit.

    **Arguments:**

    - `gbuffer`: from `rasterize` (meshes) or `sphere_gbuffer` (an analytic sphere).
    - `camera`: the camera the G-buffer was made with.
    - `materials`: a stack indexed by the G-buffer's material indices (or a single material).
    - `lights`: any number of lights, mixed types.
    - `model`: lighting switches, including the shading mode.
    - `background`: keyword only; linear RGB of uncovered pixels.
    - `chunk_pixels`: keyword only; shade at most this many covered pixels at a time (bounded
      memory for large frames; the result is the same).
    - `textures`: keyword only; textured colour fields of the materials (`MaterialTextures`;
      the G-buffer must have UVs).
    """
    frags = fragments(gbuffer, camera, model)
    lights = tuple(lights)
    n = frags.pixel_index.shape[0]
    if chunk_pixels is None or n <= chunk_pixels:
        colors = _shade_fragments_jit(frags, materials, lights, model, textures=textures)
        return to_image(frags, colors, background=background)
    # Bounded memory: shade fixed-size chunks of pixels (the last one padded by repeating its
    # final pixel), so one compiled kernel serves every chunk and peak memory is one chunk's.
    k = frags.corners
    pad = -n % chunk_pixels
    index = jnp.concatenate([jnp.arange(n), jnp.full((pad,), n - 1)])
    colors = []
    for start in range(0, n + pad, chunk_pixels):
        rows = index[start:start + chunk_pixels]
        corner_rows = (rows[:, None] * k + jnp.arange(k)[None, :]).reshape(-1)
        chunk = Fragments(
            jax.tree.map(lambda x: x[corner_rows], frags.samples),
            frags.weights[rows],
            frags.pixel_index[rows],
            frags.shape,
            None if frags.uv is None else frags.uv[rows],
        )
        colors.append(_shade_fragments_jit(chunk, materials, lights, model, textures=textures))
    return to_image(frags, jnp.concatenate(colors)[:n], background=background)


# One compiled kernel per (pixel count, light types, switches) instead of ~70 eager ops.
_shade_fragments_jit = eqx.filter_jit(shade_fragments)
