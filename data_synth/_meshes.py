"""Hand-built meshes the presets write as OBJ files (plain numpy; parametric grids)."""

import numpy as np


def _grid_faces(nu: int, nv: int, *, wrap_u: bool, wrap_v: bool) -> np.ndarray:
    """Two triangles per cell of an `nu x nv` vertex grid, counter-clockwise in (u, v)."""
    cu = nu if wrap_u else nu - 1
    cv = nv if wrap_v else nv - 1
    i, j = np.meshgrid(np.arange(cu), np.arange(cv), indexing="ij")
    i1, j1 = (i + 1) % nu, (j + 1) % nv
    a, b, c, d = i * nv + j, i1 * nv + j, i1 * nv + j1, i * nv + j1
    return np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _outward(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flip the winding of a closed mesh whose faces point inward (negative signed volume)."""
    if _signed_volume(vertices, faces) < 0:
        faces = faces[:, ::-1]
    return vertices, np.ascontiguousarray(faces)


def open_cylinder(
    *, radius: float, height: float, sections: int = 96, rings: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """A tube along y without caps, faces wound so the outside is the front.

    **Returns:** `(vertices, faces)`, `(V, 3)` float64 and `(F, 3)` int64.
    """
    theta = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    y = np.linspace(-height / 2, height / 2, rings + 1)
    t, yy = np.meshgrid(theta, y, indexing="ij")
    vertices = np.stack([radius * np.sin(t), yy, radius * np.cos(t)], -1).reshape(-1, 3)
    faces = _grid_faces(sections, rings + 1, wrap_u=True, wrap_v=False)
    # An open surface has no volume to orient by: make face normals point away from the axis.
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    radial = (a + b + c) / 3.0
    radial[:, 1] = 0.0
    if np.einsum("ij,ij->i", normal, radial).mean() < 0:
        faces = faces[:, ::-1]
    return vertices, np.ascontiguousarray(faces)


def torus_knot(
    *, p: int = 2, q: int = 3, tube: float = 0.22, sections: int = 384, sides: int = 24
) -> tuple[np.ndarray, np.ndarray]:
    """A closed tube of radius `tube` around the `(p, q)` torus knot (a trefoil by default).

    **Returns:** `(vertices, faces)`, outward-wound.
    """
    t = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)

    def curve(t):
        r = 2.0 + np.cos(q * t)
        return np.stack([r * np.cos(p * t), r * np.sin(p * t), -np.sin(q * t)], -1) / 3.0

    centre = curve(t)
    tangent = curve(t + 1e-4) - curve(t - 1e-4)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    # A frame from the curve's acceleration (never parallel to the tangent for a torus knot).
    accel = curve(t + 1e-3) - 2 * centre + curve(t - 1e-3)
    normal = accel - np.einsum("ij,ij->i", accel, tangent)[:, None] * tangent
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    binormal = np.cross(tangent, normal)
    phi = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    ring = np.cos(phi)[None, :, None] * normal[:, None] + np.sin(phi)[None, :, None] * binormal[
        :, None
    ]
    vertices = (centre[:, None] + tube * ring).reshape(-1, 3)
    return _outward(vertices, _grid_faces(sections, sides, wrap_u=True, wrap_v=True))


def blob(
    *, radius: float = 1.0, bumps: float = 0.12, lobes: int = 3, segments: int = 128
) -> tuple[np.ndarray, np.ndarray]:
    """A closed, smoothly bumpy sphere `r = radius * (1 + bumps * Y(theta, phi))`.

    **Returns:** `(vertices, faces)`, outward-wound; one vertex at each pole.
    """
    rings = segments // 2
    phi = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    theta = np.linspace(0.0, np.pi, rings + 1)[1:-1]  # without the poles
    f, t = np.meshgrid(phi, theta, indexing="ij")
    r = radius * (1.0 + bumps * np.sin(lobes * f) * np.sin(t) ** 2 * np.cos(2 * t))
    body = np.stack([r * np.sin(t) * np.cos(f), r * np.cos(t), r * np.sin(t) * np.sin(f)], -1)
    vertices = np.concatenate([body.reshape(-1, 3), [[0, radius, 0], [0, -radius, 0]]])
    nv = rings - 1
    faces = [_grid_faces(segments, nv, wrap_u=True, wrap_v=False)]
    top, bottom = len(vertices) - 2, len(vertices) - 1
    i = np.arange(segments)
    i1 = (i + 1) % segments
    faces.append(np.stack([np.full(segments, top), i1 * nv, i * nv], -1))
    faces.append(np.stack([np.full(segments, bottom), i * nv + nv - 1, i1 * nv + nv - 1], -1))
    # Both fans are outward as written (checked against the grid's winding in the tests).
    return _outward(vertices, np.concatenate(faces))


def curved_sheet(*, width: float = 2.0, height: float = 2.0, radius: float = 2.5,
                 segments: int = 96) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sheet bent about the vertical axis (a cylindrical patch of `radius`), facing +z,
    centred at the origin, with a uniform UV map: `u` across (0 left, 1 right), `v` up.

    **Returns:** `(vertices, faces, uv)`, the front facing +z.
    """
    u = np.linspace(0.0, 1.0, segments + 1)
    v = np.linspace(0.0, 1.0, segments + 1)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    angle = (uu - 0.5) * width / radius
    vertices = np.stack([radius * np.sin(angle), (vv - 0.5) * height,
                         radius * (np.cos(angle) - 1.0)], -1).reshape(-1, 3)
    faces = _grid_faces(segments + 1, segments + 1, wrap_u=False, wrap_v=False)
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    if np.cross(b - a, c - a)[:, 2].mean() < 0:
        faces = faces[:, ::-1]
    return vertices, np.ascontiguousarray(faces), np.stack([uu, vv], -1).reshape(-1, 2)


def uv_sphere(*, rings: int = 32, segments: int = 64
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A unit sphere with the equirectangular UV map (`u` once around the vertical axis, `v`
    from the south pole 0 to the north pole 1): a `(segments + 1) x (rings + 1)` vertex grid,
    the seam and pole vertices repeated with their own UVs (no degenerate faces at the
    poles).

    **Returns:** `(vertices, faces, uv)`, outward-wound.
    """
    u = np.linspace(0.0, 1.0, segments + 1)
    v = np.linspace(1.0, 0.0, rings + 1)  # row 0 is the north pole
    uu, vv = np.meshgrid(u, v, indexing="ij")
    theta, phi = np.pi * (1.0 - vv), 2.0 * np.pi * uu
    vertices = np.stack([np.sin(theta) * np.cos(phi), np.cos(theta),
                         -np.sin(theta) * np.sin(phi)], -1).reshape(-1, 3)
    nv = rings + 1
    i, j = np.meshgrid(np.arange(segments), np.arange(rings), indexing="ij")
    a, b, c, d = i * nv + j, (i + 1) * nv + j, (i + 1) * nv + j + 1, i * nv + j + 1
    # Away from the poles two triangles per cell; at a pole the one with an area.
    first = np.stack([a, c, d], -1)[:, :rings - 1].reshape(-1, 3)
    second = np.stack([a, b, c], -1)[:, 1:].reshape(-1, 3)
    vertices, faces = _outward(vertices, np.concatenate([first, second]))
    return vertices, faces, np.stack([uu, vv], -1).reshape(-1, 2)


def random_texture(rng: np.random.Generator, size: tuple[int, int], *,
                   low: float = 0.05, high: float = 0.9) -> np.ndarray:
    """A procedural colour texture `(H, W, 3)`, linear: checks of three random colours in
    `[low, high]` (3 to 8 across, 2 to 5 down) over a smooth gradient."""
    h, w = size
    y, x = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    across, down = int(rng.integers(3, 9)), int(rng.integers(2, 6))
    checks = (np.floor(x * across) + np.floor(y * down)).astype(int) % 3
    palette = rng.uniform(low, high, (3, 3))
    shade = 0.8 + 0.2 * np.sin(2 * np.pi * (x + rng.uniform())) [..., None]
    return np.clip(palette[checks] * shade, low * 0.8, high)


def obj_text(vertices: np.ndarray, faces: np.ndarray, *, comment: str = "",
             uv: np.ndarray | None = None) -> str:
    """A Wavefront OBJ file's text: `v` and `f` lines (normals are computed on load), with
    `vt` lines and `f a/a b/b c/c` when `uv` gives one per vertex."""
    lines = [f"# {line}" for line in comment.splitlines()]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in np.asarray(vertices, np.float64)]
    if uv is None:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(faces, np.int64)]
    else:
        lines += [f"vt {s:.9g} {t:.9g}" for s, t in np.asarray(uv, np.float64)]
        lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}"
                  for a, b, c in np.asarray(faces, np.int64)]
    return "\n".join(lines) + "\n"


def albedo_texture(size: tuple[int, int]) -> np.ndarray:
    """A procedural colour texture `(H, W, 3)`, linear: checks of three hues over a smooth
    gradient, so neighbouring texels differ (a fit must resolve them one by one)."""
    h, w = size
    y, x = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    checks = (np.floor(x * 16) + np.floor(y * 8)) % 3
    hues = np.array([[0.75, 0.25, 0.15], [0.2, 0.55, 0.3], [0.25, 0.3, 0.7]])
    ripple = 0.1 * np.sin(2 * np.pi * (5 * x + 3 * y))[..., None]
    return np.clip(hues[checks.astype(int)] * (0.7 + 0.3 * y[..., None]) + ripple, 0.05, 1.0)


def specular_texture(size: tuple[int, int]) -> np.ndarray:
    """A procedural specular texture `(H, W, 3)`: glossy and dull bands across the texture,
    gray with a warm tint (a different pattern from `albedo_texture`'s)."""
    h, w = size
    y, x = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    band = 0.35 + 0.3 * np.sin(2 * np.pi * (2 * x - y)) ** 2
    return np.stack([band, 0.9 * band, 0.8 * band], -1)
