"""Surface normals (`difflight._normals`): winding, the three vertex weightings, trimesh
agreement, implicit surfaces."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import difflight as dl


# One compiled program per mesh is much faster than op-by-op dispatch on meshes of many shapes.
vertex_normals = jax.jit(dl.vertex_normals, static_argnames="weighting")


def _close(actual, expected, rtol=1e-14, atol=1e-14):
    np.testing.assert_allclose(np.asarray(actual), expected, rtol=rtol, atol=atol)


# --------------------------------------------------------------------------------------------
# Face normals
# --------------------------------------------------------------------------------------------

TRIANGLE = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 3.0, 0.0]])


def test_ccw_triangle_gives_plus_z():
    """Corners counter-clockwise seen from +z: (b - a) x (c - a) points to +z, unit length."""
    _close(dl.face_normals(TRIANGLE, np.array([[0, 1, 2]])), [[0.0, 0.0, 1.0]])


def test_reversed_winding_gives_minus_z():
    """The same triangle wound clockwise has the opposite normal."""
    _close(dl.face_normals(TRIANGLE, np.array([[0, 2, 1]])), [[0.0, 0.0, -1.0]])


def test_cyclic_rotation_of_corners_keeps_the_normal():
    """(a, b, c), (b, c, a) and (c, a, b) are the same orientation."""
    faces = np.array([[0, 1, 2], [1, 2, 0], [2, 0, 1]])
    _close(dl.face_normals(TRIANGLE, faces), np.tile([0.0, 0.0, 1.0], (3, 1)))


def test_tilted_face_normal_by_hand():
    """(1,0,0), (0,1,0), (0,0,1): normal (1,1,1)/sqrt 3."""
    vertices = np.eye(3)
    _close(dl.face_normals(vertices, np.array([[0, 1, 2]])), np.full((1, 3), 1 / math.sqrt(3)))


def test_degenerate_face_gets_zero_normal():
    """A zero-area face (collinear corners) gets the zero vector, not NaN."""
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    _close(dl.face_normals(vertices, np.array([[0, 1, 2]])), [[0.0, 0.0, 0.0]], atol=0.0)


# --------------------------------------------------------------------------------------------
# Vertex normals: the three weightings by hand
# --------------------------------------------------------------------------------------------

# Vertex 0 at the origin is shared by three faces of different areas, corner angles and
# normals:
#   A = (0, 1, 2): (1,0,0) x (1,1,0) = (0,0,1),  area 1/2,      angle at v0 = 45 deg
#   B = (0, 2, 3): (1,1,0) x (0,0,2) = (2,-2,0), area sqrt(2),  angle at v0 = 90 deg
#   C = (0, 3, 1): (0,0,2) x (1,0,0) = (0,2,0),  area 1,        angle at v0 = 90 deg
FAN_VERTICES = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 2.0]])
FAN_FACES = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1]])
R2 = math.sqrt(2.0)
FAN_FACE_NORMALS = np.array([[0.0, 0.0, 1.0], [1 / R2, -1 / R2, 0.0], [0.0, 1.0, 0.0]])


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


FAN_VERTEX0 = {
    # sum of angle * unit normal: (pi/4) A + (pi/2) B + (pi/2) C
    "angle": _unit([math.pi / 2 / R2, math.pi / 2 - math.pi / 2 / R2, math.pi / 4]),
    # sum of the raw cross products (2 * area * unit normal): (0,0,1) + (2,-2,0) + (0,2,0)
    "area": _unit([2.0, 0.0, 1.0]),
    # sum of unit normals
    "unweighted": _unit([1 / R2, 1 - 1 / R2, 1.0]),
}


def test_fan_face_normals_by_hand():
    """The hand-worked face normals of the fan used below."""
    _close(dl.face_normals(FAN_VERTICES, FAN_FACES), FAN_FACE_NORMALS)


@pytest.mark.parametrize("weighting", ["angle", "area", "unweighted"])
def test_vertex_normal_weightings_by_hand(weighting):
    """Vertex 0's normal under each weighting equals the hand computation."""
    normals = dl.vertex_normals(FAN_VERTICES, FAN_FACES, weighting=weighting)
    _close(normals[0], FAN_VERTEX0[weighting])


def test_the_three_weightings_differ_on_the_fan():
    """The fan separates the rules (pairwise angle between them > 1 degree)."""
    results = [np.asarray(dl.vertex_normals(FAN_VERTICES, FAN_FACES, weighting=w))[0]
               for w in ("angle", "area", "unweighted")]
    for i in range(3):
        for j in range(i + 1, 3):
            assert results[i] @ results[j] < math.cos(math.radians(1.0))


def test_angle_weighting_at_a_second_vertex_by_hand():
    """Vertex 2 of the fan lies on faces A and B only, with corner angles computed by hand."""
    # Vertex 2 = (1,1,0): in A its corner angle is between (0,0,0)-(1,1,0) and (1,0,0)-(1,1,0):
    # 45 deg; in B between (0,0,0)-(1,1,0) = (-1,-1,0) and (0,0,2)-(1,1,0) = (-1,-1,2):
    # cos = 2 / (sqrt 2 sqrt 6) = 1/sqrt 3.
    angle_b = math.acos(1 / math.sqrt(3.0))
    expected = _unit(math.pi / 4 * FAN_FACE_NORMALS[0] + angle_b * FAN_FACE_NORMALS[1])
    _close(dl.vertex_normals(FAN_VERTICES, FAN_FACES)[2], expected)


def test_default_weighting_is_angle():
    """`vertex_normals` without `weighting` is angle weighting."""
    _close(dl.vertex_normals(FAN_VERTICES, FAN_FACES),
           dl.vertex_normals(FAN_VERTICES, FAN_FACES, weighting="angle"), rtol=0, atol=0)


def test_unused_vertex_gets_zero_normal():
    """A vertex no face references gets the zero vector."""
    vertices = np.vstack([FAN_VERTICES, [[5.0, 5.0, 5.0]]])
    for weighting in ("angle", "area", "unweighted"):
        normals = np.asarray(dl.vertex_normals(vertices, FAN_FACES, weighting=weighting))
        assert np.all(normals[4] == 0.0) and np.all(np.isfinite(normals))


def test_unknown_weighting_raises():
    with pytest.raises(ValueError, match="weighting"):
        dl.vertex_normals(FAN_VERTICES, FAN_FACES, weighting="mean")


def test_angle_weighting_is_invariant_to_splitting_a_face():
    """Splitting face A at its edge midpoint leaves the angle-weighted normal at vertex 0
    unchanged, but tilts the area-free unweighted sum (the reason angle is the default)."""
    midpoint = 0.5 * (FAN_VERTICES[1] + FAN_VERTICES[2])
    vertices = np.vstack([FAN_VERTICES, midpoint])
    faces = np.array([[0, 1, 4], [0, 4, 2], [0, 2, 3], [0, 3, 1]])
    split_angle = dl.vertex_normals(vertices, faces, weighting="angle")[0]
    split_plain = dl.vertex_normals(vertices, faces, weighting="unweighted")[0]
    _close(split_angle, FAN_VERTEX0["angle"], rtol=1e-13)
    assert np.abs(np.asarray(split_plain) - FAN_VERTEX0["unweighted"]).max() > 1e-3


# --------------------------------------------------------------------------------------------
# Agreement with trimesh (angle weighting)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, mesh",
    [
        ("icosphere", trimesh.creation.icosphere(subdivisions=2, radius=1.3)),
        ("torus", trimesh.creation.torus(major_radius=1.0, minor_radius=0.3,
                                         major_sections=24, minor_sections=12)),
    ],
)
def test_angle_weighting_matches_trimesh(name, mesh):
    """Angle-weighted vertex normals equal trimesh's `mesh.vertex_normals` to 1e-10."""
    ours = vertex_normals(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    np.testing.assert_allclose(np.asarray(ours), mesh.vertex_normals, rtol=0, atol=1e-10)


def test_face_normals_match_trimesh():
    """Face normals equal trimesh's on a torus."""
    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=16,
                                  minor_sections=8)
    ours = dl.face_normals(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    np.testing.assert_allclose(np.asarray(ours), mesh.face_normals, rtol=0, atol=1e-12)


def test_icosphere_vertex_normals_point_outward():
    """On a sphere every weighting gives nearly the radial direction."""
    mesh = trimesh.creation.icosphere(subdivisions=2)
    radial = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    for weighting in ("angle", "area", "unweighted"):
        normals = np.asarray(vertex_normals(mesh.vertices, mesh.faces, weighting=weighting))
        assert np.min(np.sum(normals * radial, axis=1)) > 0.999


def test_vertex_normals_have_finite_jacobian():
    """jax.jacfwd of vertex normals w.r.t. vertices is finite (differentiable geometry)."""
    # A collinear (zero-area) face and an unused vertex are included: still finite.
    vertices = jnp.asarray(np.vstack([FAN_VERTICES, [[2.0, 0.0, 0.0], [9.0, 9.0, 9.0]]]))
    faces = np.vstack([FAN_FACES, [[0, 1, 4]]])
    f = lambda v: [dl.vertex_normals(v, faces, weighting=w) for w in ("angle", "area",
                                                                       "unweighted")]
    for jac in jax.jit(jax.jacfwd(f))(vertices):
        assert np.all(np.isfinite(np.asarray(jac)))


# --------------------------------------------------------------------------------------------
# Implicit surfaces
# --------------------------------------------------------------------------------------------


def _sphere_points(rng, n):
    points = rng.normal(size=(n, 3))
    return points / np.linalg.norm(points, axis=1, keepdims=True)


def test_implicit_normal_of_the_unit_sphere_is_the_point():
    """f(x) = |x|^2 - 1: normalize(grad f) = x on the sphere."""
    points = _sphere_points(np.random.default_rng(0), 50)
    f = lambda x: jnp.sum(x * x) - 1.0
    _close(dl.implicit_normal(f, points), points, rtol=0, atol=1e-15)


def test_implicit_normal_of_an_ellipsoid():
    """f = (x/a)^2 + (y/b)^2 + (z/c)^2 - 1: grad f = 2 (x/a^2, y/b^2, z/c^2), normalised."""
    axes = np.array([2.0, 1.0, 0.5])
    points = _sphere_points(np.random.default_rng(1), 50) * axes  # on the ellipsoid
    f = lambda x: jnp.sum((x / jnp.asarray(axes)) ** 2) - 1.0
    gradient = 2.0 * points / axes**2
    expected = gradient / np.linalg.norm(gradient, axis=1, keepdims=True)
    _close(dl.implicit_normal(f, points), expected, rtol=0, atol=1e-15)
    # Off the surface too: the normal is that of the level set through the point.
    inside = points * 0.5
    _close(dl.implicit_normal(f, inside), expected, rtol=0, atol=1e-15)


def test_implicit_normal_at_a_critical_point_is_zero():
    """At the sphere's centre grad f = 0: the normal is the zero vector, not NaN."""
    f = lambda x: jnp.sum(x * x) - 1.0
    _close(dl.implicit_normal(f, np.zeros((1, 3))), [[0.0, 0.0, 0.0]], atol=0.0)
