"""An analytic sphere as a G-buffer: exact geometry with normals from the implicit surface."""

import jax
import jax.numpy as jnp
import numpy as np

from ._camera import Camera
from ._gbuffer import GBuffer
from ._normals import implicit_normal


def sphere_gbuffer(
    camera: Camera,
    *,
    center: tuple[float, float, float] = (0.0, 0.0, 0.0),
    radius: float = 1.0,
    material: int = 0,
) -> GBuffer:
    """Ray-cast the sphere `|x - center| = radius` exactly (float64).

    Normals are `normalize(grad f)` of the implicit `f(x) = |x - center|^2 - radius^2`, taken
    with `jax.grad`. There are no triangles: each pixel's "face" is the pixel itself, its three
    corners all at the hit point, so Gouraud shading equals Phong shading here.
    """
    origins, directions = camera.rays()
    c = np.asarray(center, np.float64)
    oc = origins - c
    b = np.sum(oc * directions, axis=1)
    disc = b * b - (np.sum(oc * oc, axis=1) - radius * radius)
    hit = disc >= 0
    t = -b - np.sqrt(np.where(hit, disc, 0.0))
    hit &= t > 0
    h, w = camera.height, camera.width
    position = np.where(hit[:, None], origins + t[:, None] * directions, 0.0)
    with jax.enable_x64(True):
        f = lambda x: jnp.sum((x - jnp.asarray(c)) ** 2) - radius**2
        normal = np.asarray(implicit_normal(f, position[hit]), np.float64)
    normals = np.zeros_like(position)
    normals[hit] = normal
    view = np.where(hit[:, None], -directions, 0.0)
    index = np.where(hit, 0, -1)
    bary = np.zeros_like(position)
    bary[hit, 0] = 1.0
    img = lambda a: a.reshape(h, w, *a.shape[1:])
    corners = lambda a: img(np.repeat(a[:, None, :], 3, axis=1))
    return GBuffer(
        position=img(position),
        normal=img(normals),
        face_normal=img(normals),
        barycentric=img(bary),
        corner_position=corners(position),
        corner_normal=corners(normals),
        face=img(index),
        object=img(index),
        material=img(np.where(hit, material, -1)),
        back_material=img(np.where(hit, material, -1)),
        front_facing=img(hit),
        mask=img(hit),
        view=img(view),
    )
