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
from ._phong import Samples, shade_samples


class Fragments(eqx.Module):
    """The covered pixels of a G-buffer, compacted, as the samples the equation runs on.

    Phong and flat shading have one sample per pixel (`K = 1`); Gouraud shading has the hit
    face's three corners (`K = 3`), whose colours are blended with the barycentric `weights`.

    - `samples`: `N * K` samples, pixel-major.
    - `weights`: `(N, K)` blend weights.
    - `pixel_index`: `(N,)` flat row-major pixel indices.
    - `shape`: `(H, W)` of the image.
    """

    samples: Samples
    weights: Float[Array, "N K"]
    pixel_index: Int[Array, " N"]
    shape: tuple[int, int] = eqx.field(static=True)

    @property
    def corners(self) -> int:
        return self.weights.shape[1]


def _unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def fragments(gbuffer: GBuffer, camera: Camera, model: LightingModel) -> Fragments:
    """Compact a G-buffer's covered pixels into the samples `model.shading` needs.

    The view vector is the G-buffer's per-point one for a local viewer, and GL's fixed
    infinite-viewer direction (the camera axis, toward the eye) otherwise.
    """
    index = gbuffer.pixel_index
    flat = lambda a: a.reshape(-1, *a.shape[2:])[index]
    n = index.size
    axis = np.broadcast_to(camera.view_axis, (n, 3))
    if model.shading == "gouraud":
        k = 3
        position = flat(gbuffer.corner_position).reshape(-1, 3)
        normal = flat(gbuffer.corner_normal).reshape(-1, 3)
        if not model.local_viewer or camera.projection == "orthographic":
            view = np.repeat(axis, k, axis=0)
        else:
            view = _unit_rows(np.asarray(camera.eye)[None, :] - position)
        weights = flat(gbuffer.barycentric)
    else:
        k = 1
        position = flat(gbuffer.position)
        normal = flat(gbuffer.face_normal if model.shading == "flat" else gbuffer.normal)
        view = flat(gbuffer.view) if model.local_viewer else axis
        weights = np.ones((n, 1))
    repeat = lambda a: np.repeat(flat(a), k, axis=0)
    samples = Samples(
        position=jnp.asarray(position),
        normal=jnp.asarray(normal),
        view=jnp.asarray(view),
        front_facing=jnp.asarray(repeat(gbuffer.front_facing)),
        material=jnp.asarray(repeat(gbuffer.material), jnp.int32),
        back_material=jnp.asarray(repeat(gbuffer.back_material), jnp.int32),
    )
    return Fragments(samples, jnp.asarray(weights), jnp.asarray(index, jnp.int32), gbuffer.shape)


def blend(fragments: Fragments, colors: Float[Array, "NK C"]) -> Float[Array, "N C"]:
    """Blend per-sample colours into per-pixel colours with the fragments' weights."""
    n, k = fragments.weights.shape
    return jnp.sum(colors.reshape(n, k, colors.shape[-1]) * fragments.weights[:, :, None], axis=1)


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


def shade_fragments(
    fragments: Fragments,
    materials: Material,
    lights: tuple[AbstractLight, ...],
    model: LightingModel,
) -> Float[Array, "N 3"]:
    """The lighting equation on compacted fragments: `(N, 3)` linear RGB per covered pixel."""
    return blend(fragments, shade_samples(fragments.samples, materials, lights, model))


def shade_gbuffer(
    gbuffer: GBuffer,
    camera: Camera,
    materials: Material,
    lights: tuple[AbstractLight, ...],
    model: LightingModel,
    *,
    background: ColorLike = (0.0, 0.0, 0.0),
    chunk_pixels: int | None = None,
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
    """
    frags = fragments(gbuffer, camera, model)
    lights = tuple(lights)
    n = frags.pixel_index.shape[0]
    if chunk_pixels is None or n <= chunk_pixels:
        return to_image(frags, _shade_fragments_jit(frags, materials, lights, model),
                        background=background)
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
        )
        colors.append(_shade_fragments_jit(chunk, materials, lights, model))
    return to_image(frags, jnp.concatenate(colors)[:n], background=background)


# One compiled kernel per (pixel count, light types, switches) instead of ~70 eager ops.
_shade_fragments_jit = eqx.filter_jit(shade_fragments)
