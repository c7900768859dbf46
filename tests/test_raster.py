import math

import numpy as np
import pytest
import trimesh

from difflight._camera import Camera
from difflight._errors import InputError
from difflight._raster import (
    RasterObject,
    load_mesh,
    primitive_mesh,
    rasterize,
    transform_mesh,
)


def _sphere_gbuffer(flat=False, vertex_normals=None, size=96):
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    camera = Camera(eye=(0.0, 0.0, 4.0), width=size, height=size, fov_y_deg=40.0)
    obj = RasterObject(mesh, material=0, flat=flat, vertex_normals=vertex_normals)
    return mesh, camera, rasterize([obj], camera)


def _quad(z=0.0, half=1.0):
    # Counter-clockwise seen from +z, so the face normals are +z.
    vertices = [[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]]
    return trimesh.Trimesh(vertices, [[0, 1, 2], [0, 2, 3]], process=False)


def test_sphere_coverage_matches_analytic_sphere():
    _, camera, g = _sphere_gbuffer()
    origins, directions = camera.rays()
    # Ray-unit-sphere test: |o + t d| = 1 has a real root iff the closest approach is <= 1.
    closest = np.linalg.norm(np.cross(origins, directions), axis=1).reshape(g.shape)
    analytic = closest <= 1.0
    mismatch = analytic != g.mask
    assert g.mask.sum() > 0.2 * g.mask.size
    assert mismatch.sum() < 0.01 * g.mask.size
    # The inscribed mesh is at most ~1.2e-3 inside the sphere: mismatches are silhouette pixels.
    assert (closest[mismatch] > 1.0 - 5e-3).all()
    assert (closest[mismatch] <= 1.0).all()


def test_sphere_geometry():
    mesh, camera, g = _sphere_gbuffer()
    m = g.mask
    radius = np.linalg.norm(g.position[m], axis=1)
    # Faces of the inscribed icosphere(4) lie between 1 - 1.2e-3 and 1 from the centre.
    assert radius.max() <= 1.0 + 1e-12 and radius.min() > 1.0 - 2e-3
    # Every hit lies on the plane of its face, in float64, despite embree's float32.
    offset = np.einsum("nd,nd->n", g.position[m] - g.corner_position[m][:, 0], g.face_normal[m])
    assert np.abs(offset).max() < 1e-12
    np.testing.assert_allclose(g.barycentric[m].sum(axis=1), 1.0, atol=1e-12)
    rebuilt = np.einsum("nc,ncd->nd", g.barycentric[m], g.corner_position[m])
    np.testing.assert_allclose(rebuilt, g.position[m], atol=1e-12)
    np.testing.assert_array_equal(g.corner_position[m], mesh.vertices[mesh.faces[g.face[m]]])
    np.testing.assert_allclose(g.face_normal[m], mesh.face_normals[g.face[m]], atol=1e-12)
    eye = np.asarray(camera.eye)
    expected_view = (eye - g.position[m]) / np.linalg.norm(eye - g.position[m], axis=1)[:, None]
    np.testing.assert_allclose(g.view[m], expected_view, atol=1e-12)
    assert g.front_facing[m].all()
    assert (g.object[m] == 0).all() and (g.material[m] == 0).all()
    assert (g.back_material[m] == 0).all()
    for name in ("position", "normal", "face_normal", "barycentric", "view"):
        assert getattr(g, name).dtype == np.float64 and getattr(g, name).shape == (96, 96, 3)
    assert g.corner_position.shape == g.corner_normal.shape == (96, 96, 3, 3)
    # Misses are zeros / -1 / False, never NaN.
    assert (g.position[~m] == 0).all() and (g.normal[~m] == 0).all()
    assert (g.corner_normal[~m] == 0).all() and (g.view[~m] == 0).all()
    for name in ("face", "object", "material", "back_material"):
        assert (getattr(g, name)[~m] == -1).all()
    assert not g.front_facing[~m].any()


def test_sphere_smooth_normals():
    mesh, _, g = _sphere_gbuffer()
    m = g.mask
    radial = g.position[m] / np.linalg.norm(g.position[m], axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(g.normal[m], axis=1), 1.0, atol=1e-12)
    # trimesh's angle-weighted vertex normals of icosphere(4) are themselves up to 2.3e-3 off
    # radial, which bounds how close the interpolated normal can get to the analytic one: the
    # error is below 1e-3 on average (measured 6.4e-4 at 256x256) and 2.6e-3 at worst.
    error = np.linalg.norm(g.normal[m] - radial, axis=1)
    assert error.mean() < 1e-3 and error.max() < 3e-3
    np.testing.assert_allclose(
        g.corner_normal[m], mesh.vertex_normals[mesh.faces[g.face[m]]], atol=1e-12
    )
    # With exactly radial vertex normals, interpolation reproduces normalize(position) exactly.
    _, _, g = _sphere_gbuffer(vertex_normals=mesh.vertices)
    m = g.mask
    radial = g.position[m] / np.linalg.norm(g.position[m], axis=1, keepdims=True)
    np.testing.assert_allclose(g.normal[m], radial, atol=1e-12)


def test_sphere_flat_normals():
    _, _, g = _sphere_gbuffer(flat=True)
    m = g.mask
    np.testing.assert_array_equal(g.normal[m], g.face_normal[m])
    np.testing.assert_array_equal(g.corner_normal[m], np.repeat(g.face_normal[m][:, None], 3, 1))


def test_depth_order():
    sphere = transform_mesh(
        trimesh.creation.icosphere(subdivisions=3), scale=0.4, translate=(0.0, 0.0, 1.5)
    )
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))  # front face at z = 1
    camera = Camera(eye=(0.0, 0.0, 5.0), width=64, height=64, fov_y_deg=40.0)
    # The box comes first, so the sphere wins by depth, not by order.
    objects = [RasterObject(box, material=5), RasterObject(sphere, material=3, back_material=7)]
    g = rasterize(objects, camera)
    centre = g.object[32, 32], g.material[32, 32], g.back_material[32, 32]
    assert tuple(int(x) for x in centre) == (1, 3, 7)
    on_sphere = g.object == 1
    on_box = g.object == 0
    assert on_sphere.sum() > 50 and on_box.sum() > 50
    assert (g.position[on_sphere][:, 2] > 1.0).all()
    np.testing.assert_allclose(g.position[on_box][:, 2], 1.0, atol=1e-12)
    assert (g.material[on_box] == 5).all() and (g.back_material[on_box] == 5).all()
    assert (g.material[on_sphere] == 3).all()
    # Face indices are local to their object.
    assert g.face[on_sphere].max() < len(sphere.faces)
    np.testing.assert_array_equal(
        g.corner_position[on_sphere], sphere.vertices[sphere.faces[g.face[on_sphere]]]
    )
    # The box behind the sphere is hidden: no box hit lies within the sphere's silhouette.
    assert not (on_box & (np.hypot(*np.indices((64, 64)) - 31.5) < 3)).any()


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_front_facing_open_mesh(side):
    camera = Camera(eye=(0.0, 0.0, 2.5 * side), width=32, height=32, fov_y_deg=40.0)
    g = rasterize([RasterObject(_quad(), material=1, back_material=2)], camera)
    m = g.mask
    assert m.all()  # the quad fills the view at this distance
    assert (g.front_facing[m] == (side > 0)).all()
    np.testing.assert_allclose(g.face_normal[m], np.broadcast_to([0.0, 0.0, 1.0], (m.sum(), 3)))
    assert (g.material[m] == 1).all() and (g.back_material[m] == 2).all()
    assert set(np.unique(g.face[m]).tolist()) == {0, 1}


def test_row_zero_is_top_column_zero_is_left():
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    camera = Camera(eye=(0.0, 0.0, 5.0), width=40, height=30, fov_y_deg=40.0)
    up = rasterize([RasterObject(transform_mesh(ball, translate=(0, 1, 0)), 0)], camera).mask
    left = rasterize([RasterObject(transform_mesh(ball, translate=(-1, 0, 0)), 0)], camera).mask
    rows, cols = np.nonzero(up)
    assert rows.max() < 15 and abs(cols.mean() - 19.5) < 1
    rows, cols = np.nonzero(left)
    assert cols.max() < 20 and abs(rows.mean() - 14.5) < 1


def test_pixel_centres():
    width, height, fov = 8, 6, 50.0
    camera = Camera(eye=(0.0, 0.0, 5.0), width=width, height=height, fov_y_deg=fov)
    g = rasterize([RasterObject(_quad(z=-1.0, half=100.0), 0)], camera)
    assert g.mask.all()
    # Image plane at distance 1: pixels of size 2 tan(fov/2) / H, (0, 0) centred half a pixel in.
    pixel = 2.0 * math.tan(math.radians(fov) / 2.0) / height
    expected = np.array([-(width / 2 - 0.5) * pixel, (height / 2 - 0.5) * pixel, -1.0])
    np.testing.assert_allclose(-g.view[0, 0], expected / np.linalg.norm(expected), atol=1e-12)
    expected[:2] = -expected[:2]
    np.testing.assert_allclose(-g.view[-1, -1], expected / np.linalg.norm(expected), atol=1e-12)


def test_orthographic():
    camera = Camera(
        eye=(0.0, 0.0, 5.0), width=128, height=128, projection="orthographic", ortho_height=4.0
    )
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    g = rasterize([RasterObject(sphere, 0)], camera)
    np.testing.assert_array_equal(
        g.view[g.mask], np.broadcast_to([0.0, 0.0, 1.0], (g.mask.sum(), 3))
    )
    assert abs(g.mask.mean() - math.pi / 16) < 0.01 * math.pi / 16
    origins, directions = camera.rays()
    assert (directions == [0.0, 0.0, -1.0]).all()
    assert np.ptp(origins[:, 1]) == pytest.approx(4.0 * 127 / 128)


def test_transform_order():
    triangle = trimesh.Trimesh([[1.0, 1.0, 1.0], [0, 0, 0], [1, 0, 0]], [[0, 1, 2]], process=False)
    moved = transform_mesh(
        triangle, scale=(1, 2, 3), rotate_deg=(90, 90, 90), translate=(10, 20, 30)
    )
    # (1,1,1) -scale-> (1,2,3) -Rx-> (1,-3,2) -Ry-> (2,-3,-1) -Rz-> (3,2,-1) -translate->.
    np.testing.assert_allclose(moved.vertices[0], [13.0, 22.0, 29.0], atol=1e-12)
    np.testing.assert_array_equal(moved.faces, triangle.faces)
    np.testing.assert_array_equal(triangle.vertices[0], [1.0, 1.0, 1.0])  # input untouched
    uniform = transform_mesh(triangle, scale=2.0)
    np.testing.assert_allclose(uniform.vertices, 2.0 * triangle.vertices)
    with pytest.raises(InputError, match="scale"):
        transform_mesh(triangle, scale=(1.0, 0.0, 1.0))
    with pytest.raises(InputError, match="rotate_deg"):
        transform_mesh(triangle, rotate_deg=(1.0, 2.0))


def test_mirrored_scale_keeps_outward_normals():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    mirrored = transform_mesh(sphere, scale=(-1.0, 2.0, 1.0))
    centroids = mirrored.triangles_center
    assert (np.einsum("nd,nd->n", mirrored.face_normals, centroids) > 0).all()
    assert mirrored.volume > 0
    camera = Camera(eye=(0.0, 0.0, 6.0), width=32, height=32)
    g = rasterize([RasterObject(mirrored, 0)], camera)
    assert g.mask.any() and g.front_facing[g.mask].all()


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "off", "glb"])
def test_load_mesh_round_trip(tmp_path, ext):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    path = tmp_path / f"sphere.{ext}"
    sphere.export(path)
    mesh = load_mesh(path)
    assert isinstance(mesh, trimesh.Trimesh)
    assert len(mesh.faces) == len(sphere.faces)
    if ext == "stl":  # unindexed: three vertices per face
        assert len(mesh.vertices) == 3 * len(sphere.faces)
    else:
        assert len(mesh.vertices) == len(sphere.vertices)
        np.testing.assert_allclose(mesh.vertices, sphere.vertices, atol=1e-6)
        np.testing.assert_array_equal(mesh.faces, sphere.faces)


_BAD_FILES = {
    "empty.obj": "",
    "garbage.ply": "this is not a ply file\x00\x01",
    "garbage.glb": "not a glb",
    "nan.obj": "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n",
    "nofaces.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\n",
    "range.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n",
    "range.ply": (
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"
    ),
    "points.xyz": "0 0 0\n",
}


@pytest.mark.parametrize("name", sorted(_BAD_FILES) + ["missing.obj", "folder.obj"])
def test_load_mesh_errors(tmp_path, name):
    path = tmp_path / name
    if name == "folder.obj":
        path.mkdir()
    elif name in _BAD_FILES:
        path.write_text(_BAD_FILES[name])
    with pytest.raises(InputError, match=name) as info:
        load_mesh(path)
    assert "\n" not in str(info.value)


def test_primitive_mesh():
    torus = primitive_mesh("torus", {"major_radius": 1.0, "minor_radius": 0.3})
    assert len(torus.faces) == 2048
    with pytest.raises(InputError, match="'icosfere'.*did you mean 'icosphere'"):
        primitive_mesh("icosfere", {})
    with pytest.raises(InputError, match="'icosphere'.*'subdivision'.*'subdivisions'"):
        primitive_mesh("icosphere", {"subdivision": 3})
    with pytest.raises(InputError, match="'torus'.*missing.*'major_radius'"):
        primitive_mesh("torus", {"minor_radius": 0.3})


def test_rasterize_validation():
    camera = Camera(width=8, height=8)
    with pytest.raises(ValueError, match="at least one"):
        rasterize([], camera)
    sphere = trimesh.creation.icosphere(subdivisions=1)
    vertices = sphere.vertices.copy()
    vertices[3] = np.nan
    broken = trimesh.Trimesh(vertices, sphere.faces, process=False)
    with pytest.raises(InputError, match="NaN"):
        rasterize([RasterObject(sphere, 0), RasterObject(broken, 1)], camera)
    with pytest.raises(ValueError, match="vertex_normals"):
        rasterize([RasterObject(sphere, 0, vertex_normals=np.zeros((3, 3)))], camera)
