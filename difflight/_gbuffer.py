"""The G-buffer: the contract between geometry (rasterizer) and shading."""

import equinox as eqx
import numpy as np
from jaxtyping import Bool, Float, Int


class GBuffer(eqx.Module):
    """Per-pixel geometry of one view, `(H, W, ...)` float64/int/bool NumPy arrays.

    Pixels that no ray hits have `mask=False`, zeros in every float field and `-1` in `face`,
    `object`, `material` and `back_material`: never NaN, so a masked residual stays finite.

    - `position`: world-space hit point.
    - `normal`: shading normal, unit length (interpolated vertex normals, or the face normal
      for flat-shaded objects).
    - `face_normal`: geometric normal of the hit face, unit length, outward by winding order.
    - `barycentric`: weights of the hit face's three corners, summing to 1.
    - `corner_position`, `corner_normal`: `(H, W, 3, 3)`, the hit face's corners and their vertex
      normals (Gouraud shading evaluates the equation there).
    - `face`, `object`: index of the hit face within its object, and of the object.
    - `material`, `back_material`: material indices for the front and the back side.
    - `front_facing`: the face normal points toward the viewer.
    - `mask`: the pixel is covered.
    - `view`: unit vector from the hit point toward the viewer (local viewer).
    - `uv`: texture coordinates at the hit (the corners' UVs blended by `barycentric`, which
      are the hit point's own, so the interpolation is perspective-correct as GL's), or `None`
      when no object has UVs; zeros on objects without them.
    """

    position: Float[np.ndarray, "H W 3"]
    normal: Float[np.ndarray, "H W 3"]
    face_normal: Float[np.ndarray, "H W 3"]
    barycentric: Float[np.ndarray, "H W 3"]
    corner_position: Float[np.ndarray, "H W 3 3"]
    corner_normal: Float[np.ndarray, "H W 3 3"]
    face: Int[np.ndarray, "H W"]
    object: Int[np.ndarray, "H W"]
    material: Int[np.ndarray, "H W"]
    back_material: Int[np.ndarray, "H W"]
    front_facing: Bool[np.ndarray, "H W"]
    mask: Bool[np.ndarray, "H W"]
    view: Float[np.ndarray, "H W 3"]
    uv: Float[np.ndarray, "H W 2"] | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.mask.shape

    @property
    def pixel_index(self) -> Int[np.ndarray, " N"]:
        """Flat (row-major) indices of the covered pixels, ascending."""
        return np.flatnonzero(self.mask)
