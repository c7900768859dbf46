"""glTF files: node transforms, normals, UVs, materials, cameras and KHR_lights_punctual lights
read from files written here byte by byte (NumPy + json, from the specification), checked
against matrices, lights and cameras built independently; the scene's `gltf` field; GLB as a
mesh file; one-line errors."""

import base64
import json
import math
import struct
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest
import trimesh

import difflight as dl
from difflight._gltf import read_gltf, spot_exponent


class Gltf:
    """A glTF document built up by hand: one buffer, accessors over views of it."""

    def __init__(self):
        self.doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": []}],
                    "nodes": [], "meshes": [], "accessors": [], "bufferViews": [],
                    "buffers": [{}]}
        self.data = bytearray()

    def view(self, raw: bytes) -> int:
        self.data += b"\0" * (-len(self.data) % 4)
        self.doc["bufferViews"].append({"buffer": 0, "byteOffset": len(self.data),
                                        "byteLength": len(raw)})
        self.data += raw
        return len(self.doc["bufferViews"]) - 1

    def accessor(self, array, kind: str, component: int, **extra) -> int:
        dtype = {5126: "<f4", 5125: "<u4", 5123: "<u2", 5121: "u1"}[component]
        array = np.asarray(array, dtype)
        self.doc["accessors"].append({"bufferView": self.view(array.tobytes()),
                                      "componentType": component, "type": kind,
                                      "count": len(array), **extra})
        return len(self.doc["accessors"]) - 1

    def mesh(self, positions, faces=None, *, normals=None, uv=None, material=None,
             mode=None, name=None) -> int:
        positions = np.asarray(positions, np.float64)
        attributes = {"POSITION": self.accessor(positions, "VEC3", 5126,
                                                min=positions.min(0).tolist(),
                                                max=positions.max(0).tolist())}
        if normals is not None:
            attributes["NORMAL"] = self.accessor(normals, "VEC3", 5126)
        if uv is not None:
            attributes["TEXCOORD_0"] = self.accessor(uv, "VEC2", 5126)
        primitive = {"attributes": attributes}
        if faces is not None:
            primitive["indices"] = self.accessor(np.ravel(faces), "SCALAR", 5125)
        if material is not None:
            primitive["material"] = material
        if mode is not None:
            primitive["mode"] = mode
        self.doc["meshes"].append({"primitives": [primitive], **({"name": name} if name else {})})
        return len(self.doc["meshes"]) - 1

    def node(self, *, root=True, **fields) -> int:
        self.doc["nodes"].append(fields)
        index = len(self.doc["nodes"]) - 1
        if root:
            self.doc["scenes"][0]["nodes"].append(index)
        return index

    def material(self, name=None, color=(1, 1, 1), texture=None) -> int:
        pbr = {"baseColorFactor": [*color, 1.0]}
        if texture is not None:
            pbr["baseColorTexture"] = {"index": texture}
        self.doc.setdefault("materials", []).append(
            {"pbrMetallicRoughness": pbr, **({"name": name} if name else {})})
        return len(self.doc["materials"]) - 1

    def texture(self, png: bytes) -> int:
        self.doc.setdefault("images", []).append({"bufferView": self.view(png),
                                                  "mimeType": "image/png"})
        self.doc.setdefault("textures", []).append({"source": len(self.doc["images"]) - 1})
        return len(self.doc["textures"]) - 1

    def light(self, **light) -> int:
        lights = self.doc.setdefault("extensions", {}).setdefault(
            "KHR_lights_punctual", {"lights": []})["lights"]
        lights.append(light)
        self.doc.setdefault("extensionsUsed", ["KHR_lights_punctual"])
        return len(lights) - 1

    def camera(self, **camera) -> int:
        self.doc.setdefault("cameras", []).append(camera)
        return len(self.doc["cameras"]) - 1

    def write_glb(self, path: Path) -> Path:
        self.doc["buffers"][0] = {"byteLength": len(self.data)}
        return write_glb(path, self.doc, bytes(self.data))

    def write_gltf(self, path: Path, *, data_uri=False) -> Path:
        if data_uri:
            uri = "data:application/octet-stream;base64," + base64.b64encode(self.data).decode()
        else:
            uri = path.stem + ".bin"
            (path.parent / uri).write_bytes(bytes(self.data))
        self.doc["buffers"][0] = {"byteLength": len(self.data), "uri": uri}
        path.write_text(json.dumps(self.doc))
        return path


def write_glb(path: Path, doc: dict, data: bytes) -> Path:
    """A GLB file: the 12-byte header, the JSON chunk and the BIN chunk, each padded to 4."""
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    body = data + b"\0" * (-len(data) % 4)
    chunks = (struct.pack("<II", len(text), 0x4E4F534A) + text
              + struct.pack("<II", len(body), 0x004E4942) + body)
    path.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks)
    return path


def quaternion(axis, degrees):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    half = math.radians(degrees) / 2
    return [*(axis * math.sin(half)), math.cos(half)]


def rotation_matrix(axis, degrees):
    """Rodrigues' formula, independent of the quaternion conversion under test."""
    k = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = math.radians(degrees)
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def trs(t, axis, degrees, s):
    m = np.eye(4)
    m[:3, :3] = rotation_matrix(axis, degrees) @ np.diag(s)
    m[:3, 3] = t
    return m


QUAD = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)
QUAD_FACES = np.array([[0, 1, 2], [0, 2, 3]])
# glTF's UVs: (0, 0) the top-left of the image, so the quad's top edge (y = 1) has v = 0.
QUAD_UV = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float64)


def png(path: Path, pixels) -> bytes:
    dl.write_image(path, np.asarray(pixels, np.float32))
    return path.read_bytes()


def test_nested_trs_hierarchy_against_matrices(tmp_path):
    g = Gltf()
    box = trimesh.creation.box(extents=(1, 2, 3))
    mesh = g.mesh(box.vertices, box.faces)
    leaf = g.node(root=False, mesh=mesh, translation=[0.5, -2, 1],
                  rotation=quaternion([1, 0, 1], 70), scale=[2, 1, 3])
    mid = g.node(root=False, children=[leaf], translation=[-1, 0, 2],
                 rotation=quaternion([1, 1, 0], 30), scale=[1, 2, 0.5])
    m_top = trs([1, 2, 3], [0, 1, 0], 40, [1, 1, 1])
    g.node(children=[mid], matrix=m_top.T.ravel().tolist())  # column-major
    world = m_top @ trs([-1, 0, 2], [1, 1, 0], 30, [1, 2, 0.5]) @ trs(
        [0.5, -2, 1], [1, 0, 1], 70, [2, 1, 3])
    scene = read_gltf(g.write_glb(tmp_path / "tree.glb"))
    (p,) = scene.primitives
    expected = box.vertices @ world[:3, :3].T + world[:3, 3]
    np.testing.assert_allclose(p.vertices, expected, atol=1e-5)  # float32 in the file
    np.testing.assert_array_equal(p.faces, box.faces)


def test_normals_under_nonuniform_scale_and_mirror(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    g = Gltf()
    mesh = g.mesh(sphere.vertices, sphere.faces, normals=sphere.vertex_normals)
    g.node(mesh=mesh, scale=[3, 1, 0.5])
    g.node(mesh=mesh, scale=[-1, 1, 1], translation=[5, 0, 0])
    stretched, mirrored = read_gltf(g.write_glb(tmp_path / "s.glb")).primitives
    # The ellipsoid x^2/9 + y^2 + z^2/0.25 = 1: its normal at p is along (x/9, y, z/0.25).
    p = stretched.vertices
    analytic = p / np.array([9.0, 1.0, 0.25])
    analytic /= np.linalg.norm(analytic, axis=1, keepdims=True)
    # Vertex normals of the sphere are not exactly radial (trimesh's angle weighting).
    assert np.einsum("nd,nd->n", stretched.normals, analytic).min() > 0.99
    np.testing.assert_allclose(np.linalg.norm(stretched.normals, axis=1), 1, atol=1e-6)
    # Mirrored: normals still point out and faces wind outward.
    centre = mirrored.vertices - (5, 0, 0)
    assert (np.einsum("nd,nd->n", mirrored.normals, centre) > 0).all()
    mesh = trimesh.Trimesh(mirrored.vertices, mirrored.faces, process=False)
    assert mesh.volume > 0
    # As a mesh file: the same normals, joined.
    np.testing.assert_array_equal(dl.load_mesh_groups(tmp_path / "s.glb").normals,
                                  np.concatenate([stretched.normals, mirrored.normals]))


def test_strip_and_fan_become_triangles(tmp_path):
    g = Gltf()
    strip = g.mesh(QUAD[[0, 1, 3, 2]], mode=5)  # a strip: (0 1 3) then (1 2 3) in QUAD's terms
    fan = g.mesh(QUAD, mode=6)
    g.node(mesh=strip)
    g.node(mesh=fan)
    a, b = read_gltf(g.write_glb(tmp_path / "sf.glb")).primitives
    for p in (a, b):
        mesh = trimesh.Trimesh(p.vertices, p.faces, process=False)
        assert len(p.faces) == 2
        np.testing.assert_allclose(mesh.face_normals, [[0, 0, 1]] * 2, atol=1e-7)
        assert mesh.area == pytest.approx(4)


def load(data, **options):
    """`dl.parse_scene` in float64, and the notes it warns (`InputNote`; any other warning
    fails as the test configuration says)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", dl.InputNote)
        with jax.enable_x64(True):
            scene = dl.parse_scene(data, file="s.json", **options)
    return scene, [str(w.message) for w in caught]


def _render(path, size=32, **scene):
    """The first view of the file, `size` square, and the notes loading it warned."""
    loaded, notes = load({"gltf": str(path), "camera": {"width": size, "height": size}, **scene})
    with jax.enable_x64(True):
        return loaded, loaded.render()[0], notes


def _textured_quad(tmp_path, uv=QUAD_UV):
    g = Gltf()
    # Left half red, right half blue, as the image's columns are.
    image = np.zeros((4, 4, 3))
    image[:, :2] = (1, 0, 0)
    image[:, 2:] = (0, 0, 1)
    # Top half of the image brighter, to tell v apart too.
    image[:2] *= 0.5
    texture = g.texture(png(tmp_path / "t.png", image))
    material = g.material("paint", color=(1, 1, 1), texture=texture)
    g.node(mesh=g.mesh(QUAD, QUAD_FACES, uv=uv, material=material))
    g.node(camera=g.camera(type="perspective", perspective={"yfov": math.radians(40)}),
           translation=[0, 0, 4])
    return g


def test_texture_lands_where_the_uvs_put_it(tmp_path):
    path = _textured_quad(tmp_path).write_glb(tmp_path / "quad.glb")
    _, image, _ = _render(path, 64, global_ambient=[0, 0, 0],
                           lights=[{"type": "directional", "direction": [0, 0, -1]}],
                           materials={"paint": {"ambient": [0, 0, 0]}})
    centre = image[16:48, 16:48]
    # Left of the quad red, right blue; the image's top rows (v = 0 at the quad's top, the
    # half scaled by 0.5) at the top of the render.
    assert centre[:, :8, 0].min() > 0.2 and centre[:, :8, 2].max() < 1e-6
    assert centre[:, -8:, 2].min() > 0.2 and centre[:, -8:, 0].max() < 1e-6
    top, bottom = centre[:8, :8, 0].mean(), centre[-8:, :8, 0].mean()
    assert top == pytest.approx(0.5 * bottom, rel=0.02)


def test_camera_from_the_file_sees_a_point_at_the_centre(tmp_path):
    g = Gltf()
    tri = np.array([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0, 0.1, 0]]) + (2, 1, -3)
    g.node(mesh=g.mesh(tri, [[0, 1, 2]]))
    eye = np.array([2.0, 1.0, 5.0])
    # The camera node looks down its -Z: from eye toward (2, 1, -3) is -Z; rotated about
    # the view axis (roll) by 90 degrees.
    g.node(camera=g.camera(type="perspective", name="cam",
                           perspective={"yfov": 0.3, "aspectRatio": 2.0}),
           translation=eye.tolist(), rotation=quaternion([0, 0, 1], 90))
    scene, image, _ = _render(g.write_glb(tmp_path / "c.glb"), 33,
                           lights=[{"type": "directional", "direction": [0, 0, -1]}])
    camera = scene.views[0].camera
    np.testing.assert_allclose(camera.eye, eye)
    np.testing.assert_allclose(np.subtract(camera.look_at, camera.eye), [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(camera.up, [-1, 0, 0], atol=1e-12)  # local +Y rolled by 90
    assert camera.fov_y_deg == pytest.approx(math.degrees(0.3))
    g_buffer = scene.gbuffers()[0]
    assert g_buffer.mask[16, 16]
    np.testing.assert_allclose(g_buffer.position[16, 16], [2, 1, -3], atol=1e-3)
    # Sizes: 640 wide at the file's aspect ratio unless the scene says.
    wide, _ = load({"gltf": str(tmp_path / "c.glb")})
    tall, _ = load({"gltf": str(tmp_path / "c.glb"), "camera": {"height": 50}})
    assert (wide.views[0].camera.width, wide.views[0].camera.height) == (640, 320)
    assert (tall.views[0].camera.width, tall.views[0].camera.height) == (100, 50)


def test_orthographic_camera_and_camera_by_name(tmp_path):
    g = Gltf()
    g.node(mesh=g.mesh(QUAD, QUAD_FACES))
    g.node(camera=g.camera(type="perspective", perspective={"yfov": 0.5}), name="first",
           translation=[0, 0, 3])
    g.node(camera=g.camera(type="orthographic", orthographic={
        "xmag": 2.0, "ymag": 1.5, "znear": 0.1, "zfar": 10}), name="top",
        translation=[0, 0, 6])
    path = g.write_glb(tmp_path / "o.glb")
    first = load({"gltf": str(path)})[0].views[0].camera
    top = load({"gltf": {"file": str(path), "camera": "top"}})[0].views[0].camera
    assert first.projection == "perspective" and first.eye == (0, 0, 3)
    assert top.projection == "orthographic" and top.ortho_height == 3.0
    assert (top.width, top.height) == (640, 480)  # xmag / ymag = 4:3


def _lit(tmp_path, light, node):
    """A GLB of a sphere under one light (`light`, on a node with `node`'s fields)."""
    g = Gltf()
    sphere = trimesh.creation.icosphere(subdivisions=3)
    g.node(mesh=g.mesh(sphere.vertices, sphere.faces, normals=sphere.vertex_normals,
                       material=g.material("clay", color=(0.6, 0.5, 0.4))))
    g.node(camera=g.camera(type="perspective", perspective={"yfov": 0.8}),
           translation=[0, 0, 4])
    g.node(extensions={"KHR_lights_punctual": {"light": g.light(**light)}}, **node)
    return g.write_glb(tmp_path / "lit.glb")


def _same_as(path, light_json):
    """The file rendered under its own light equals it under `light_json`, a scene light;
    the notes loading it warned."""
    _, image, notes = _render(path, 32)
    _, expected, _ = _render(path, 32, lights=[light_json])
    np.testing.assert_allclose(image, expected, rtol=1e-12, atol=1e-12)
    return notes


def test_directional_light(tmp_path):
    # The light travels along its node's rotated -Z, rotated here by Rodrigues' formula.
    rotation = rotation_matrix([1, 2, 0.5], 50)
    direction = rotation @ [0, 0, -1]
    path = _lit(tmp_path, {"type": "directional", "color": [1, 0.5, 0.25], "intensity": 2},
                {"rotation": quaternion([1, 2, 0.5], 50), "translation": [9, 9, 9]})
    notes = _same_as(path, {"type": "directional", "direction": direction.tolist(),
                            "diffuse": [2, 1, 0.5], "specular": [2, 1, 0.5]})
    assert notes == []


def test_point_light_falls_off_as_inverse_square(tmp_path):
    path = _lit(tmp_path, {"type": "point", "intensity": 20, "range": 100},
                {"translation": [1, 2, 3]})
    notes = _same_as(path, {"type": "point", "position": [1, 2, 3], "attenuation": [0, 0, 1],
                            "diffuse": [20, 20, 20], "specular": [20, 20, 20]})
    assert any("range ignored" in n for n in notes)


def test_spot_light_cone_and_exponent(tmp_path):
    inner, outer = math.radians(10), math.radians(25)
    path = _lit(tmp_path, {"type": "spot", "intensity": 30,
                           "spot": {"innerConeAngle": inner, "outerConeAngle": outer}},
                {"translation": [0, 0, 3]})
    exponent, error = spot_exponent(inner, outer)
    (note,) = _same_as(path, {"type": "spot", "position": [0, 0, 3], "direction": [0, 0, -1],
                              "cutoff_deg": 25.0, "exponent": exponent,
                              "attenuation": [0, 0, 1], "diffuse": [30, 30, 30],
                              "specular": [30, 30, 30]})
    assert "cos^" in note and "25 deg cutoff" in note
    assert 0 < error < 0.2  # the cone falloff GL cannot follow (README)


def test_spot_exponent_fit_is_the_least_squares_one():
    inner, outer = math.radians(15), math.radians(30)
    e, error = spot_exponent(inner, outer)
    c = np.linspace(math.cos(outer), 1, 4001)
    target = np.clip((c - math.cos(outer)) / (math.cos(inner) - math.cos(outer)), 0, 1) ** 2
    errors = [np.sqrt(np.mean((c ** x - target) ** 2)) for x in (0.99 * e, e, 1.01 * e)]
    assert errors[1] < errors[0] and errors[1] < errors[2]
    assert error == pytest.approx(errors[1], rel=1e-3)
    # A hard-edged cone (inner almost outer) needs no falloff.
    assert spot_exponent(math.radians(29.99), outer)[0] < 1.0


def test_photometric_intensities_are_noted_and_scaled(tmp_path):
    path = _lit(tmp_path, {"type": "directional", "intensity": 2049.0}, {})
    _, raw = load({"gltf": str(path)})
    scaled, notes = load({"gltf": {"file": str(path), "light_scale": 1 / 683}})
    assert any("photometric" in n for n in raw)
    assert not any("photometric" in n for n in notes)
    np.testing.assert_allclose(np.asarray(scaled.views[0].lights[0].diffuse), 2049 / 683)


def test_multi_mesh_keeps_materials_and_uvs(tmp_path):
    g = Gltf()
    red = g.material("red", color=(0.8, 0.1, 0.1))
    blue = g.material("blue", color=(0.1, 0.1, 0.8))
    nameless = g.material(None, color=(0.3, 0.3, 0.3))
    duplicate = g.material("red", color=(0.2, 0.9, 0.2))
    for k, m in enumerate((red, blue, nameless, duplicate)):
        uv = QUAD_UV * (k + 1) / 4
        g.node(mesh=g.mesh(QUAD + (3 * k, 0, 0), QUAD_FACES, uv=uv, material=m))
    path = g.write_glb(tmp_path / "many.glb")
    scene = read_gltf(path)
    assert [p.material for p in scene.primitives] == ["red", "blue", "material_2", "red_3"]
    for k, p in enumerate(scene.primitives):
        expected = np.stack([QUAD_UV[:, 0], -QUAD_UV[:, 1]], 1) * (k + 1) / 4 + (0, 1)
        np.testing.assert_allclose(p.uv, expected, atol=1e-7)
    assert scene.materials["red_3"]["diffuse"] == pytest.approx((0.2, 0.9, 0.2))
    # Through the scene: one object each, with its own material.
    loaded, _ = load({"gltf": str(path), "camera": {"eye": [4, 0, 10], "look_at": [4, 0, 0]}})
    assert [o.material for o in loaded.objects] == ["red", "blue", "material_2", "red_3"]
    np.testing.assert_allclose(np.asarray(loaded.materials.diffuse[loaded.material_index(
        "blue")]), [0.1, 0.1, 0.8], rtol=1e-6)
    # As a plain mesh file: one mesh, the UVs as above, the parts' materials as groups.
    mesh, groups, normals = dl.load_mesh_groups(path)
    assert normals is None  # the file gives none
    np.testing.assert_allclose(dl.mesh_uv(mesh), np.concatenate(
        [p.uv for p in scene.primitives]))
    assert groups.names == ("", "red", "blue", "material_2", "red_3")
    np.testing.assert_array_equal(groups.face, np.repeat([1, 2, 3, 4], 2))
    plain, _ = load({
        "camera": {"eye": [4, 0, 10], "look_at": [4, 0, 0], "width": 16, "height": 16},
        "objects": [{"mesh": {"file": str(path)}}], "materials": {"blue": {"diffuse": [0, 1, 0]}}})
    diffuse = {n: np.asarray(plain.materials.diffuse[plain.material_index(n)]).tolist()
               for n in plain.material_names}
    assert diffuse["blue"] == [0, 1, 0]
    assert diffuse["red"] == pytest.approx([0.8, 0.1, 0.1])


def test_scene_materials_override_field_by_field(tmp_path):
    path = _textured_quad(tmp_path).write_glb(tmp_path / "quad.glb")
    scene, _ = load({
        "gltf": str(path), "camera": {"width": 8, "height": 8},
        "materials": {"paint": {"specular": [0.5, 0.5, 0.5], "shininess": 20},
                      "extra": {"diffuse": [0, 1, 0]}},
        "objects": [{"mesh": {"primitive": "box"}, "material": "extra", "translate": [0, 0, -5]}]})
    index = scene.material_index("paint")
    texture = scene.textures.get(index, "diffuse")
    assert texture is not None and texture.shape == (4, 4)  # the file's, kept
    np.testing.assert_allclose(np.asarray(scene.materials.specular[index]), 0.5)
    assert float(scene.materials.shininess[index]) == 20
    np.testing.assert_allclose(np.asarray(scene.materials.ambient[index]), 0.2)  # GL's
    assert [o.material for o in scene.objects] == ["paint", "extra"]
    # A colour in the scene replaces the file's texture.
    flat, _ = load({"gltf": str(path), "camera": {"width": 8, "height": 8},
                    "materials": {"paint": {"diffuse": [0, 1, 0]}}})
    assert len(flat.textures) == 0


def test_gltf_with_bin_file_and_data_uri_agree_with_glb(tmp_path):
    g = _textured_quad(tmp_path)
    glb = read_gltf(g.write_glb(tmp_path / "a.glb"))
    separate = read_gltf(g.write_gltf(tmp_path / "b.gltf"))
    inline = read_gltf(g.write_gltf(tmp_path / "c.gltf", data_uri=True))
    for other in (separate, inline):
        np.testing.assert_array_equal(other.primitives[0].vertices, glb.primitives[0].vertices)
        np.testing.assert_array_equal(other.materials["paint"]["diffuse"].texels,
                                      glb.materials["paint"]["diffuse"].texels)


def test_a_glb_trimesh_writes_agrees(tmp_path):
    box = trimesh.creation.box(extents=(1, 2, 3))
    sphere = trimesh.creation.icosphere(subdivisions=2)
    placed = trimesh.Scene()
    placed.add_geometry(box, node_name="box", transform=trs([1, 0, 0], [0, 1, 1], 35, [1, 1, 1]))
    placed.add_geometry(sphere, node_name="ball", transform=trs([0, 3, 0], [1, 0, 0], 0,
                                                                 [2, 2, 2]))
    path = tmp_path / "t.glb"
    path.write_bytes(placed.export(file_type="glb"))
    primitives = read_gltf(path).primitives
    assert len(primitives) == 2
    expected = placed.to_geometry()
    got = np.concatenate([p.vertices for p in primitives])
    # Same points (trimesh may order the nodes either way).
    np.testing.assert_allclose(np.sort(got, axis=0), np.sort(expected.vertices, axis=0),
                               atol=1e-5)
    assert sum(len(p.faces) for p in primitives) == len(expected.faces)


def _bad(tmp_path, edit):
    g = _textured_quad(tmp_path)
    edit(g)
    return g.write_glb(tmp_path / "bad.glb")


@pytest.mark.parametrize("edit, field, message", [
    (lambda g: g.doc["nodes"][0].update(mesh=7), "nodes[0].mesh", "meshes[7]"),
    (lambda g: g.doc["meshes"][0]["primitives"][0].update(mode=1), "mode", "LINES"),
    (lambda g: g.doc["nodes"].append({"extensions": {"KHR_lights_punctual": {"light": 3}}})
     or g.doc["scenes"][0]["nodes"].append(2), "nodes[2].extensions.KHR_lights_punctual.light",
     "refers to light 3"),
    (lambda g: g.doc.update(extensionsRequired=["KHR_draco_mesh_compression"]),
     "extensionsRequired", "KHR_draco_mesh_compression"),
    (lambda g: g.doc["accessors"][0].update(count=1000), "accessors[0]", "bufferView has"),
    (lambda g: g.doc["nodes"][0].update(children=[0]), "nodes[0]", "reached twice"),
    (lambda g: g.doc["asset"].update(version="1.0"), "asset.version", "2.x"),
    (lambda g: g.doc["images"][0].update(mimeType="image/webp"), "images[0]", "image/webp"),
])
def test_bad_files_name_the_file_and_field(tmp_path, edit, field, message):
    path = _bad(tmp_path, edit)
    with pytest.raises(dl.InputError) as info:
        dl.parse_scene({"gltf": str(path)}, file="s.json")
    text = str(info.value)
    assert "\n" not in text and text.startswith("s.json: gltf.file: ")
    assert str(path) in text and field in text and message in text


def test_file_level_errors(tmp_path):
    def error(data):
        with pytest.raises(dl.InputError) as info:
            dl.parse_scene(data, file="s.json")
        assert "\n" not in str(info.value)
        return str(info.value)

    assert "no such glTF file" in error({"gltf": str(tmp_path / "missing.glb")})
    (tmp_path / "junk.glb").write_bytes(b"glTF" + b"\x05" * 30)
    assert "GLB version" in error({"gltf": str(tmp_path / "junk.glb")})
    (tmp_path / "short.glb").write_bytes(b"xx")
    assert "not a GLB file" in error({"gltf": str(tmp_path / "short.glb")})
    (tmp_path / "deep.gltf").write_text("[" * 100000 + "]" * 100000)
    assert "nested deeper than 64" in error({"gltf": str(tmp_path / "deep.gltf")})
    g = Gltf()
    g.node(mesh=g.mesh(QUAD, QUAD_FACES))
    g.write_gltf(tmp_path / "sep.gltf")
    (tmp_path / "sep.bin").unlink()
    assert "buffers[0].uri: cannot read" in error({"gltf": str(tmp_path / "sep.gltf")})
    g = Gltf()
    g.node(mesh=g.mesh(QUAD, QUAD_FACES))
    path = g.write_glb(tmp_path / "nocam.glb")
    assert "camera: " in error({"gltf": str(path)}) and "has no camera" in error(
        {"gltf": str(path)})
    assert "gltf.camera" in error({"gltf": {"file": str(path), "camera": "x"}})
    assert "gltf.light_scale" in error({"gltf": {"file": str(path), "light_scale": -1}})
    assert "unknown field 'scale'" in error({"gltf": {"file": str(path), "scale": 2}})
    # With the scene's camera it loads; no lights are noted.
    _, notes = load({"gltf": str(path), "camera": {
        "eye": [0, 0, 3], "look_at": [0, 0, 0], "width": 4, "height": 4}})
    assert any("no KHR_lights_punctual lights" in n for n in notes)
    # A texture without UVs.
    g = _textured_quad(tmp_path, uv=None)
    g.doc["meshes"][0]["primitives"][0]["attributes"].pop("TEXCOORD_0", None)
    text = error({"gltf": str(g.write_glb(tmp_path / "nouv.glb"))})
    assert "gltf.file" in text and "no texture coordinates" in text


def test_memory_is_counted_per_instance(tmp_path):
    g = Gltf()
    sphere = trimesh.creation.icosphere(subdivisions=3)
    mesh = g.mesh(sphere.vertices, sphere.faces)
    for k in range(2000):
        g.node(mesh=mesh, translation=[k, 0, 0])
    path = g.write_glb(tmp_path / "many.glb")
    with pytest.raises(dl.InputError, match="gltf.file: .*meshes: .*over the memory limit"):
        dl.parse_scene({"gltf": str(path)}, file="s.json", max_memory="200M")


# `tests/data/blender_scene.glb`: Blender 5.0.1's export (`bpy.ops.export_scene.gltf(...,
# export_cameras=True, export_lights=True)`, photometric units by default) of a UV sphere
# "Globe" (16 x 8, smooth, an 8 x 8 image texture: left half red, right half blue, its top
# half at 0.5), a "Cube" rotated 30 degrees about z and scaled (1, 2, 1), a 10 x 10 "Floor",
# a camera "Cam" at (0, -8, 3) rotated 75 degrees about x (yfov 40 degrees, 640 x 480), a 3 W
# sun, a 200 W point light at (3, -3, 4) and a 500 W spot (50 degrees, blend 0.3). The
# values below are Blender's own (`matrix_world`, in glTF's Y-up axes: (x, z, -y)).
BLENDER = Path(__file__).parent / "data" / "blender_scene.glb"


def test_a_glb_blender_writes():
    scene = read_gltf(BLENDER)
    assert [p.name for p in scene.primitives] == ["Globe/Sphere", "Cube/Cube", "Floor/Plane"]
    assert [p.material for p in scene.primitives] == ["globe_paint", "cube_red", "floor_grey"]
    assert [len(p.faces) for p in scene.primitives] == [224, 12, 2]
    floor = scene.primitives[2]
    corners = {(-5, 0, 5): (0, 0), (5, 0, 5): (1, 0), (5, 0, -5): (1, 1), (-5, 0, -5): (0, 1)}
    for position, uv in zip(floor.vertices, floor.uv):
        assert tuple(uv) == corners[tuple(np.round(position, 6) + 0.0)]  # Blender's UVs
    texels = scene.materials["globe_paint"]["diffuse"].texels
    assert texels.shape == (8, 8, 3)
    np.testing.assert_allclose(texels[4:, :4], np.broadcast_to([1, 0, 0], (4, 4, 3)))
    np.testing.assert_allclose(texels[4:, 4:], np.broadcast_to([0, 0, 1], (4, 4, 3)))
    # Blender stores a byte image's pixels sRGB-encoded: the top half's 0.5 is a code.
    top = float(dl.srgb_decode(np.round(0.5 * 255) / 255))
    np.testing.assert_allclose(texels[:4], texels[4:] * top, atol=1e-6)
    camera = scene.camera("Cam")
    np.testing.assert_allclose(camera.eye, [0, 3, 8], atol=1e-6)
    np.testing.assert_allclose(np.subtract(camera.look_at, camera.eye),
                               [0, -0.258819, -0.965926], atol=1e-6)
    np.testing.assert_allclose(camera.up, [0, 0.965926, -0.258819], atol=1e-6)
    assert camera.fov_y_deg == pytest.approx(40, abs=1e-5) and camera.aspect == pytest.approx(4 / 3)
    sun, bulb, spot = scene.lights
    np.testing.assert_allclose(sun.direction, [-0.296198, -0.813798, -0.5], atol=1e-6)
    np.testing.assert_allclose(bulb.position, [3, 4, 3], atol=1e-6)
    np.testing.assert_allclose(spot.position, [-3, 5, 3], atol=1e-6)
    np.testing.assert_allclose(spot.direction, [0.454519, -0.766044, -0.454519], atol=1e-6)
    assert float(spot.cutoff_deg) == pytest.approx(25, abs=1e-5)
    # Photometric: 3 W/m^2 as 683 lm/W, 200 W as 683 / (4 pi) cd per W.
    assert float(sun.diffuse[0]) == pytest.approx(3 * 683, rel=1e-3)
    assert float(bulb.diffuse[0]) == pytest.approx(200 * 683 / (4 * math.pi), rel=1e-3)
    assert sum("photometric" in n for n in scene.notes) == 3
    scaled = read_gltf(BLENDER, light_scale=1 / 683).lights
    assert float(scaled[0].diffuse[0]) == pytest.approx(3, rel=1e-3)
    assert float(scaled[1].diffuse[0]) == pytest.approx(200 / (4 * math.pi), rel=1e-3)


def _paths(value, prefix=()):
    yield prefix
    children = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(
        value, list) else ()
    for key, child in children:
        yield from _paths(child, (*prefix, key))


@pytest.mark.parametrize("bad", [None, -1, 10**9, 0.5, "x", [], {}, [0] * 16])
def test_every_field_bad_is_one_input_error(tmp_path, bad):
    """Each field of a file replaced by a wrong value: the file reads, or one InputError."""
    g = _textured_quad(tmp_path)
    g.node(extensions={"KHR_lights_punctual": {"light": g.light(type="spot", spot={})}})
    g.doc["samplers"] = [{"wrapS": 33071, "wrapT": 33071, "magFilter": 9728}]
    g.doc["textures"][0]["sampler"] = 0
    path = g.write_glb(tmp_path / "ok.glb")
    doc, data = json.loads(json.dumps(g.doc)), bytes(g.data)
    failures = []
    for where in list(_paths(doc))[1:]:
        mutated = json.loads(json.dumps(doc))
        parent = mutated
        for key in where[:-1]:
            parent = parent[key]
        parent[where[-1]] = bad
        write_glb(path, mutated, data)
        try:
            load({"gltf": str(path)})
        except dl.InputError as e:
            if "\n" in str(e) or not str(e).startswith("s.json: "):
                failures.append((where, str(e)))
        except Exception as e:  # any other exception is what this test finds
            failures.append((where, f"{type(e).__name__}: {str(e).splitlines()[0]}"))
    assert not failures, failures


def test_views_override_and_a_fit_recovers_the_file_materials(tmp_path):
    import fitting

    g = Gltf()
    sphere = trimesh.creation.icosphere(subdivisions=3)
    g.node(mesh=g.mesh(sphere.vertices, sphere.faces, normals=sphere.vertex_normals,
                       material=g.material("clay", color=(0.6, 0.3, 0.2))))
    g.node(mesh=g.mesh(QUAD * 3, QUAD_FACES, material=g.material("wall", color=(0.2, 0.4, 0.5))),
           translation=[0, 0, -1.5])
    g.node(camera=g.camera(type="perspective", perspective={"yfov": 0.9}), translation=[0, 0, 4])
    g.node(extensions={"KHR_lights_punctual": {"light": g.light(type="point", intensity=12)}},
           translation=[2, 2, 3])
    path = g.write_glb(tmp_path / "fit.glb")
    truth = {"clay": {"specular": [0.4, 0.4, 0.4], "shininess": 30}}
    other = [{"type": "directional", "direction": [-1, -0.5, -1]}]
    data = {"gltf": str(path), "camera": {"width": 24, "height": 24}, "materials": truth,
            "views": [{}, {"lights": other, "camera": {"eye": [1, 1, 4], "look_at": [0, 0, 0],
                                                      "width": 24, "height": 24}}]}
    scene, _ = load(data)
    with jax.enable_x64(True):
        targets = scene.render()
    assert isinstance(scene.views[0].lights[0], dl.PointLight)
    assert isinstance(scene.views[1].lights[0], dl.DirectionalLight)
    assert scene.views[1].camera.eye == (1, 1, 4)
    # The scene's diffuse over the file's, the rest as in the truth.
    start = {"clay": {**truth["clay"], "diffuse": [0.5, 0.5, 0.5]},
             "wall": {"diffuse": [0.5, 0.5, 0.5]}}
    guess, _ = load({**data, "materials": start})
    result = fitting.fit(guess, targets, free=("diffuse",))
    assert result.converged
    np.testing.assert_allclose(np.asarray(result.materials["clay"].diffuse), [0.6, 0.3, 0.2],
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(result.materials["wall"].diffuse), [0.2, 0.4, 0.5],
                               rtol=1e-6)
