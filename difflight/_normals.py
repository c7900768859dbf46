"""Surface normals: faces, vertices (three weightings) and implicit surfaces."""

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ._safe import safe_norm, safe_normalize


VERTEX_WEIGHTINGS = ("angle", "area", "unweighted")


def _face_cross(vertices, faces):
    corners = vertices[faces]  # (F, 3 corners, 3)
    return jnp.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])


def face_normals(
    vertices: Float[ArrayLike, "V 3"], faces: Int[ArrayLike, "F 3"]
) -> Float[Array, "F 3"]:
    """Unit face normals by the right-hand rule: corners `(a, b, c)` counter-clockwise seen from
    the front give `normalize((b - a) x (c - a))`. A zero-area face gets the zero vector."""
    return safe_normalize(_face_cross(jnp.asarray(vertices), jnp.asarray(faces)))


def _corner_angles(corners: Float[Array, "F 3 3"]) -> Float[Array, "F 3"]:
    angles = []
    for k in range(3):
        a = corners[:, (k + 1) % 3] - corners[:, k]
        b = corners[:, (k + 2) % 3] - corners[:, k]
        # atan2(|a x b|, a.b) is accurate at all angles, unlike acos of a normalised dot; the
        # double where keeps atan2(0, 0) (a zero-length edge) out of the gradient.
        sin, cos = safe_norm(jnp.cross(a, b)), jnp.sum(a * b, axis=-1)
        ok = (sin != 0) | (cos != 0)
        angle = jnp.arctan2(jnp.where(ok, sin, 1.0), jnp.where(ok, cos, 1.0))
        angles.append(jnp.where(ok, angle, 0.0))
    return jnp.stack(angles, axis=1)


def vertex_normals(
    vertices: Float[ArrayLike, "V 3"],
    faces: Int[ArrayLike, "F 3"],
    *,
    weighting: str = "angle",
) -> Float[Array, "V 3"]:
    """Unit vertex normals: the normalised sum of the incident faces' normals.

    **Arguments:**

    - `vertices`, `faces`: the mesh (faces wound counter-clockwise seen from outside).
    - `weighting`: keyword only. `"angle"` (default) weights each face by its corner angle at
      the vertex (Thurrner and Wuthrich 1998; what trimesh computes); `"area"` by face area
      (PyTorch3D, TF Graphics); `"unweighted"` sums unit face normals (the textbook rule).
      Angle weighting is the default because it depends on the surface, not on how it was
      triangulated: splitting a face into several leaves the normals unchanged, whereas area
      and plain sums tilt toward wherever triangles happen to be small or many.

    **Returns:** `(V, 3)`; a vertex no face uses gets the zero vector.
    """
    if weighting not in VERTEX_WEIGHTINGS:
        raise ValueError(f"`weighting` must be one of {VERTEX_WEIGHTINGS}, got {weighting!r}.")
    vertices, faces = jnp.asarray(vertices), jnp.asarray(faces)
    cross = _face_cross(vertices, faces)
    unit = safe_normalize(cross)
    if weighting == "area":
        contributions = jnp.broadcast_to(cross[:, None, :], (*faces.shape, 3))  # |cross| = 2 area
    elif weighting == "unweighted":
        contributions = jnp.broadcast_to(unit[:, None, :], (*faces.shape, 3))
    else:
        contributions = _corner_angles(vertices[faces])[..., None] * unit[:, None, :]
    summed = jax.ops.segment_sum(
        contributions.reshape(-1, 3), faces.reshape(-1), num_segments=vertices.shape[0]
    )
    return safe_normalize(summed)


def implicit_normal(
    f: Callable[[Float[Array, "3"]], Float[Array, ""]], points: Float[ArrayLike, "N 3"]
) -> Float[Array, "N 3"]:
    """Normals of the implicit surface `f(x) = 0`: `normalize(grad f(x))` at each point.

    For the unit sphere `f(x) = |x|^2 - 1` this is `x` itself.
    """
    return safe_normalize(jax.vmap(jax.grad(f))(jnp.asarray(points)))
