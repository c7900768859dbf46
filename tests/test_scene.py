"""Scene files: every field of the example, transforms, paths, views, errors, and a full render
checked against an independent float64 evaluation of the GL lighting equation."""

import copy
import json
import math
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest
import trimesh

import difflight as dl


EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
EXAMPLE_SCENE = EXAMPLES / "scene.json"
WAVE = EXAMPLES / "meshes" / "wave.obj"

# The example scene of the issue, verbatim.
EXAMPLE = {
    "camera": {
        "eye": [0, 0, 6], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov_y_deg": 40,
        "width": 256, "height": 256,
    },
    "objects": [
        {
            "mesh": {"primitive": "icosphere", "subdivisions": 4, "radius": 1.0},
            "translate": [-1.2, 0, 0], "material": "red",
        },
        {
            "mesh": {"primitive": "torus", "major_radius": 0.7, "minor_radius": 0.25},
            "rotate_deg": [60, 0, 0], "translate": [1.2, 0, 0], "material": "green",
            "back_material": "inside", "normals": "smooth",
        },
        {
            "mesh": {"file": "meshes/wave.obj"}, "scale": 0.5, "translate": [0, -1.2, 0],
            "material": "red",
        },
    ],
    "materials": {
        "red": {
            "ambient": [0.1, 0.05, 0.05], "diffuse": [0.7, 0.2, 0.2],
            "specular": [0.5, 0.5, 0.5], "emission": [0, 0, 0], "shininess": 40,
        },
        "green": {"diffuse": [0.1, 0.6, 0.3], "specular": [0.9, 0.9, 0.8], "shininess": 200},
        "inside": {"diffuse": [0.3, 0.3, 0.8]},
    },
    "lights": [
        {
            "type": "directional", "direction": [-1, -1, -1], "ambient": [0.05, 0.05, 0.05],
            "diffuse": [1, 1, 1], "specular": [1, 1, 1],
        },
        {
            "type": "point", "position": [3, 3, 3], "attenuation": [1, 0, 0.02],
            "diffuse": [1, 0.9, 0.8],
        },
        {
            "type": "spot", "position": [0, 4, 2], "direction": [0, -1, -0.5],
            "cutoff_deg": 30, "exponent": 8, "specular": [1, 1, 1],
        },
    ],
    "global_ambient": [0.2, 0.2, 0.2], "local_viewer": True, "two_sided": False,
    "specular_model": "blinn", "shading": "phong", "background": [0, 0, 0],
}


def _np(x):
    return np.asarray(x, np.float64)


def _write(folder: Path, data, name="scene.json") -> Path:
    path = folder / name
    path.write_text(json.dumps(data))
    return path


def _small(**camera):
    """The example with small meshes and the wave mesh by absolute path: fast to load anywhere."""
    data = copy.deepcopy(EXAMPLE)
    data["camera"].update(width=24, height=24, **camera)
    data["objects"][0]["mesh"]["subdivisions"] = 1
    data["objects"][1]["mesh"].update(major_sections=8, minor_sections=6)
    data["objects"][2]["mesh"]["file"] = str(WAVE)
    return data


def _load_error(folder: Path, data) -> str:
    """Load `data` as a scene file; the one-line `InputError` message, checked to name the file."""
    path = _write(folder, data)
    with pytest.raises(dl.InputError) as info:
        dl.load_scene(path)
    message = str(info.value)
    assert "\n" not in message and "\r" not in message, message
    assert message.startswith(f"{path}: "), message
    return message


def _obj(path: Path, vertices, faces) -> Path:
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices]
    lines += ["f " + " ".join(str(i + 1) for i in face) for face in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def _obj_vertices(path: Path) -> np.ndarray:
    rows = [line.split()[1:] for line in path.read_text().splitlines() if line.startswith("v ")]
    return np.array(rows, np.float64)


def _obj_faces(path: Path) -> np.ndarray:
    rows = [line.split()[1:] for line in path.read_text().splitlines() if line.startswith("f ")]
    return np.array(rows, np.int64) - 1


# ---------------------------------------------------------------- the example, field by field


def test_example_file_is_the_issue_example():
    assert json.loads(EXAMPLE_SCENE.read_text()) == EXAMPLE


def test_wave_mesh_is_a_small_plain_obj_sheet():
    assert WAVE.stat().st_size < 50_000
    vertices, faces = _obj_vertices(WAVE), _obj_faces(WAVE)
    assert vertices.shape == (21 * 21, 3) and faces.shape == (2 * 20 * 20, 3)
    assert np.allclose(vertices[:, 0].min(), -2.0) and np.allclose(vertices[:, 0].max(), 2.0)
    assert np.allclose(vertices[:, 2].min(), -1.0) and np.allclose(vertices[:, 2].max(), 1.0)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    # Faces toward +y, tilted toward the camera (+z), and it is wavy (not a plane).
    normals = mesh.face_normals
    assert (normals[:, 1] > 0.5).all() and normals[:, 2].mean() > 0.1
    assert np.ptp(normals[:, 0]) > 0.2


@pytest.fixture(scope="module")
def example():
    return dl.load_scene(EXAMPLE_SCENE)


def test_example_camera(example):
    (view,) = example.views
    assert example.path == EXAMPLE_SCENE
    assert view.target is None
    assert view.camera == dl.Camera(
        eye=(0.0, 0.0, 6.0), look_at=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_y_deg=40.0,
        width=256, height=256, projection="perspective",
    )
    assert isinstance(view.camera.width, int) and isinstance(view.camera.height, int)


def test_example_objects(example):
    assert [type(o) for o in example.objects] == [dl.SceneObject] * 3
    sphere, torus, wave = example.objects
    assert [o.material for o in example.objects] == ["red", "green", "red"]
    assert [o.back_material for o in example.objects] == [None, "inside", None]
    assert [o.normals for o in example.objects] == ["file", "smooth", "file"]
    assert len({o.name for o in example.objects}) == 3

    ico = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    assert np.array_equal(sphere.mesh.faces, ico.faces)
    assert np.allclose(sphere.mesh.vertices, ico.vertices + [-1.2, 0.0, 0.0], atol=1e-15)

    ring = trimesh.creation.torus(major_radius=0.7, minor_radius=0.25)
    c, s = math.cos(math.radians(60)), math.sin(math.radians(60))
    rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    assert np.array_equal(torus.mesh.faces, ring.faces)
    assert np.allclose(torus.mesh.vertices, ring.vertices @ rx.T + [1.2, 0, 0], atol=1e-14)

    # The OBJ file as given: same vertex order and count, same faces (no merging).
    assert np.array_equal(wave.mesh.faces, _obj_faces(WAVE))
    expected = 0.5 * _obj_vertices(WAVE) + [0.0, -1.2, 0.0]
    assert np.allclose(wave.mesh.vertices, expected, atol=1e-15)

    raster = example.raster_objects()
    assert [r.material for r in raster] == [0, 1, 0]
    assert [r.back_material for r in raster] == [None, 2, None]
    assert [r.flat for r in raster] == [False] * 3  # flat shading keeps vertex normals


def test_example_materials_with_gl_defaults(example):
    assert example.material_names == ("red", "green", "inside")
    assert [example.material_index(n) for n in ("red", "green", "inside")] == [0, 1, 2]
    m = example.materials
    assert isinstance(m, dl.Material) and m.count == 3
    expected = {
        "ambient": [[0.1, 0.05, 0.05], [0.2, 0.2, 0.2], [0.2, 0.2, 0.2]],
        "diffuse": [[0.7, 0.2, 0.2], [0.1, 0.6, 0.3], [0.3, 0.3, 0.8]],
        "specular": [[0.5, 0.5, 0.5], [0.9, 0.9, 0.8], [0.0, 0.0, 0.0]],
        "emission": [[0.0, 0.0, 0.0]] * 3,
        "shininess": [40.0, 200.0, 0.0],
    }
    for name, value in expected.items():
        assert _np(getattr(m, name)).dtype == np.float64
        assert np.array_equal(_np(getattr(m, name)), value), name
    singles = dl.unstack_materials(m)
    assert dl.material_to_dict(singles[2]) == {
        "ambient": [0.2] * 3, "diffuse": [0.3, 0.3, 0.8], "specular": [0.0] * 3,
        "emission": [0.0] * 3, "shininess": 0.0,
    }


def test_example_lights_with_gl_per_index_defaults(example):
    directional, point, spot = example.views[0].lights
    assert type(directional) is dl.DirectionalLight
    assert type(point) is dl.PointLight
    assert type(spot) is dl.SpotLight
    assert np.array_equal(_np(directional.direction), [-1, -1, -1])
    assert np.array_equal(_np(directional.ambient), [0.05] * 3)
    assert np.array_equal(_np(directional.diffuse), [1, 1, 1])
    assert np.array_equal(_np(directional.specular), [1, 1, 1])

    assert np.array_equal(_np(point.position), [3, 3, 3])
    assert np.array_equal(_np(point.attenuation), [1, 0, 0.02])
    assert np.array_equal(_np(point.diffuse), [1, 0.9, 0.8])
    # Light 1: GL's default specular for every light but 0 is black; ambient is black always.
    assert np.array_equal(_np(point.specular), [0, 0, 0])
    assert np.array_equal(_np(point.ambient), [0, 0, 0])

    assert np.array_equal(_np(spot.position), [0, 4, 2])
    assert np.array_equal(_np(spot.direction), [0, -1, -0.5])
    assert float(spot.cutoff_deg) == 30.0 and float(spot.exponent) == 8.0
    assert np.array_equal(_np(spot.attenuation), [1, 0, 0])  # the default
    assert np.array_equal(_np(spot.specular), [1, 1, 1])
    assert np.array_equal(_np(spot.diffuse), [0, 0, 0])  # light 2: black by default
    assert np.array_equal(_np(spot.ambient), [0, 0, 0])


def test_example_shows_every_object(example):
    (g,) = example.gbuffers()
    assert g.shape == (256, 256)
    counts = [int((g.object == k).sum()) for k in range(3)]
    assert min(counts) > 2000, counts  # the wave sheet too, not just a sliver of it
    assert g.front_facing[g.object == 2].all()


def test_example_model_switches_and_background(example):
    model = example.views[0].model
    assert isinstance(model, dl.LightingModel)
    assert np.array_equal(_np(model.global_ambient), [0.2, 0.2, 0.2])
    assert model.local_viewer is True and model.two_sided is False
    assert model.specular_model == "blinn" and model.shading == "phong"
    assert model.separate_specular is False
    assert example.background == (0.0, 0.0, 0.0)


def test_missing_fields_take_gl_defaults(tmp_path):
    data = {
        "camera": {"eye": [0, 0, 5], "look_at": [0, 0, 0], "width": 4, "height": 3},
        "objects": [{"mesh": {"primitive": "box"}, "material": "plain"}],
        "materials": {"plain": {}},
        "lights": [
            {"type": "point", "position": [1, 2, 3]},
            {"type": "spot", "position": [0, 0, 4], "direction": [0, 0, -1]},
            {"type": "directional", "direction": [0, 0, -1]},
        ],
    }
    scene = dl.load_scene(_write(tmp_path, data))
    (view,) = scene.views
    assert view.camera.up == (0.0, 1.0, 0.0)
    m = dl.unstack_materials(scene.materials)[0]
    assert dl.material_to_dict(m) == {
        "ambient": [0.2] * 3, "diffuse": [0.8] * 3, "specular": [0.0] * 3,
        "emission": [0.0] * 3, "shininess": 0.0,
    }
    light0, light1, light2 = view.lights
    assert np.array_equal(_np(light0.diffuse), [1, 1, 1])
    assert np.array_equal(_np(light0.specular), [1, 1, 1])
    for light in (light0, light1, light2):
        assert np.array_equal(_np(light.ambient), [0, 0, 0])
    for light in (light1, light2):
        assert np.array_equal(_np(light.diffuse), [0, 0, 0])
        assert np.array_equal(_np(light.specular), [0, 0, 0])
    for light in (light0, light1):
        assert np.array_equal(_np(light.attenuation), [1, 0, 0])
    assert float(light1.cutoff_deg) == 180.0 and float(light1.exponent) == 0.0
    assert np.array_equal(_np(view.model.global_ambient), [0.2, 0.2, 0.2])
    assert (view.model.local_viewer, view.model.two_sided) == (False, False)
    assert (view.model.specular_model, view.model.shading) == ("blinn", "phong")
    assert scene.background == (0.0, 0.0, 0.0)
    assert scene.objects[0].normals == "file" and scene.objects[0].back_material is None


def test_no_lights_is_allowed(tmp_path):
    data = _small()
    del data["lights"]
    (view,) = dl.load_scene(_write(tmp_path, data)).views
    assert view.lights == ()


def test_parse_materials_fills_defaults_and_names_the_field():
    out = dl.parse_materials({"a": {"diffuse": [0.1, 0.2, 0.3]}, "b": {"shininess": 7}})
    assert list(out) == ["a", "b"]
    assert np.array_equal(_np(out["a"].diffuse), [0.1, 0.2, 0.3])
    assert np.array_equal(_np(out["a"].ambient), [0.2] * 3)
    assert float(out["b"].shininess) == 7.0
    with pytest.raises(dl.InputError, match=r"^fit\.json: materials\.b\.shininess: "):
        dl.parse_materials({"b": {"shininess": -1}}, file="fit.json")


# ---------------------------------------------------------------- transforms


def _one_object_scene(obj: dict) -> dict:
    return {
        "camera": {"eye": [0, 0, 5], "look_at": [0, 0, 0], "width": 4, "height": 4},
        "objects": [{"material": "m", **obj}],
        "materials": {"m": {}},
    }


_TRIANGLE = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]]


@pytest.mark.parametrize(
    "transform, expected",
    [
        # scale first, then x (Rx: y -> z), then y (Ry: z -> x), then translate.
        (
            {"scale": 2, "rotate_deg": [90, 90, 0], "translate": [1, 2, 3]},
            [[1, 2, 1], [3, 2, 3], [1, 0, 3], [3, 0, 1]],
        ),
        # y (Ry: x -> -z, z -> x) before z (Rz: x -> y).
        ({"rotate_deg": [0, 90, 90]}, [[0, 0, -1], [-1, 0, 0], [0, 1, 0], [-1, 1, -1]]),
        # x before z: Rx (y -> z), then Rz (x -> y, y -> -x).
        ({"rotate_deg": [90, 0, 90]}, [[0, 1, 0], [0, 0, 1], [1, 0, 0], [1, 1, 1]]),
        # A per-axis scale before the rotation: (2, 3, 0.5) then Rz (x -> y, y -> -x).
        (
            {"scale": [2, 3, 0.5], "rotate_deg": [0, 0, 90]},
            [[0, 2, 0], [-3, 0, 0], [0, 0, 0.5], [-3, 2, 0.5]],
        ),
    ],
)
def test_transform_order_by_hand(tmp_path, transform, expected):
    mesh = _obj(tmp_path / "tet.obj", _TRIANGLE, [[0, 1, 2], [0, 3, 1], [1, 3, 2], [0, 2, 3]])
    data = _one_object_scene({"mesh": {"file": mesh.name}, **transform})
    (obj,) = dl.load_scene(_write(tmp_path, data)).objects
    assert np.allclose(obj.mesh.vertices, expected, atol=1e-14)


def test_transform_general_angles(tmp_path):
    rng = np.random.default_rng(3)
    vertices = rng.normal(size=(6, 3))
    faces = [[0, 1, 2], [3, 4, 5]]  # two separate triangles: 6 vertices, none shared
    mesh = _obj(tmp_path / "two.obj", vertices.tolist(), faces)
    scale, angles, shift = [2.0, -3.0, 0.5], [30.0, -45.0, 110.0], [1.0, -2.0, 3.0]
    data = _one_object_scene(
        {"mesh": {"file": mesh.name}, "scale": scale, "rotate_deg": angles, "translate": shift}
    )
    (obj,) = dl.load_scene(_write(tmp_path, data)).objects

    ax, ay, az = np.radians(angles)
    expected = []
    for x, y, z in vertices * scale:
        # Rx, then Ry, then Rz, each written out as its rotation of the coordinates.
        y, z = y * math.cos(ax) - z * math.sin(ax), y * math.sin(ax) + z * math.cos(ax)
        x, z = x * math.cos(ay) + z * math.sin(ay), -x * math.sin(ay) + z * math.cos(ay)
        x, y = x * math.cos(az) - y * math.sin(az), x * math.sin(az) + y * math.cos(az)
        expected.append([x + shift[0], y + shift[1], z + shift[2]])
    assert obj.mesh.vertices.shape == (6, 3)
    assert np.allclose(obj.mesh.vertices, expected, atol=1e-13)


def test_coincident_vertices_are_not_merged(tmp_path):
    vertices = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    mesh = _obj(tmp_path / "quad.obj", vertices, [[0, 1, 2], [3, 4, 5]])
    data = _one_object_scene({"mesh": {"file": mesh.name}, "normals": "flat"})
    (obj,) = dl.load_scene(_write(tmp_path, data)).objects
    assert obj.mesh.vertices.shape == (6, 3)
    assert np.array_equal(obj.mesh.faces, [[0, 1, 2], [3, 4, 5]])
    assert obj.normals == "flat"


# ---------------------------------------------------------------- paths and views


def test_relative_mesh_paths_resolve_against_the_scene_folder(tmp_path, monkeypatch):
    scenes = tmp_path / "scenes"
    (scenes / "meshes").mkdir(parents=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    tri = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    _obj(scenes / "meshes" / "tri.obj", tri, [[0, 1, 2]])
    # A decoy next to the cwd: it must not be the one loaded.
    (elsewhere / "meshes").mkdir()
    _obj(elsewhere / "meshes" / "tri.obj", [[5.0, 5.0, 5.0], [6, 5, 5], [5, 6, 5]], [[0, 1, 2]])
    data = _one_object_scene({"mesh": {"file": "meshes/tri.obj"}})
    path = _write(scenes, data)
    monkeypatch.chdir(elsewhere)
    for given in (path, Path("../scenes/scene.json")):
        (obj,) = dl.load_scene(given).objects
        assert np.array_equal(obj.mesh.vertices, tri)
    # An absolute mesh path is used as is.
    data["objects"][0]["mesh"]["file"] = str(elsewhere / "meshes" / "tri.obj")
    (obj,) = dl.load_scene(_write(scenes, data)).objects
    assert np.array_equal(obj.mesh.vertices[0], [5.0, 5.0, 5.0])


def test_views_override_camera_lights_and_ambient(tmp_path, monkeypatch):
    data = _small()
    data["views"] = [
        {"camera": {"eye": [0, 3, 6], "look_at": [0, 0, 0], "width": 10, "height": 8},
         "target": "captures/view0.exr"},
        {"lights": [{"type": "point", "position": [0, 0, 9]},
                    {"type": "directional", "direction": [0, 0, -1]}],
         "global_ambient": [0.0, 0.1, 0.3], "target": str(tmp_path / "abs" / "view1.png")},
        {},
    ]
    path = _write(tmp_path, data)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    scene = dl.load_scene(path)
    top = dl.load_scene(_write(tmp_path, _small(), "top.json")).views[0]
    v0, v1, v2 = scene.views
    assert v0.camera == dl.Camera(eye=(0.0, 3.0, 6.0), look_at=(0.0, 0.0, 0.0), width=10, height=8)
    assert v0.camera.fov_y_deg == 40.0  # the Camera default, not the top level's field
    assert v1.camera == v2.camera == top.camera
    assert len(v0.lights) == 3 and v0.lights == top.lights == v2.lights
    assert [type(x) for x in v1.lights] == [dl.PointLight, dl.DirectionalLight]
    # GL's per-index defaults count within the view's own list.
    assert np.array_equal(_np(v1.lights[0].diffuse), [1, 1, 1])
    assert np.array_equal(_np(v1.lights[1].diffuse), [0, 0, 0])
    assert np.array_equal(_np(v0.model.global_ambient), [0.2, 0.2, 0.2])
    assert np.array_equal(_np(v1.model.global_ambient), [0.0, 0.1, 0.3])
    for view in scene.views:
        assert view.model.local_viewer is True and view.model.specular_model == "blinn"
    assert v0.target.resolve() == (tmp_path / "captures" / "view0.exr").resolve()
    assert v1.target == tmp_path / "abs" / "view1.png"
    assert v2.target is None
    images = scene.render()
    assert [im.shape for im in images] == [(8, 10, 3), (24, 24, 3), (24, 24, 3)]
    assert not np.allclose(images[1], images[2])  # other lights, other ambient


# ---------------------------------------------------------------- errors


def test_bad_json_names_the_file_and_position(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"camera": {"eye": [0, 0, 6],\n "width": }')
    with pytest.raises(dl.InputError) as info:
        dl.load_scene(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}: ")
    assert "invalid JSON" in message and "line 2" in message


def test_missing_scene_file(tmp_path):
    path = tmp_path / "nope.json"
    with pytest.raises(dl.InputError) as info:
        dl.load_scene(path)
    assert str(info.value) == f"{path}: no such scene file"


def _set(*keys_value):
    *keys, value = keys_value

    def apply(data):
        target = data
        for key in keys[:-1]:
            target = target[key]
        target[keys[-1]] = value

    return apply


def _drop(*keys):
    def apply(data):
        target = data
        for key in keys[:-1]:
            target = target[key]
        del target[keys[-1]]

    return apply


_CAM = {"eye": [0, 0, 6], "look_at": [0, 0, 0], "width": 8, "height": 8}
_ERRORS = {
    "top-level typo": (_set("lihgts", []), ["scene: unknown field 'lihgts'", "'lights'?"]),
    "top-level unknown": (_set("colour", 1), ["scene: unknown field 'colour'"]),
    "camera field": (
        _set("camera", "fov_y_dg", 30), ["camera: unknown field 'fov_y_dg'", "'fov_y_deg'?"]
    ),
    "object field": (
        _set("objects", 1, "rotate", [1, 2, 3]),
        ["objects[1]: unknown field 'rotate'", "'rotate_deg'?"],
    ),
    "material field": (
        _set("materials", "green", "shinyness", 3),
        ["materials.green: unknown field 'shinyness'", "'shininess'?"],
    ),
    "light field": (
        _set("lights", 1, "positon", [1, 2, 3]),
        ["lights[1]: unknown field 'positon'", "'position'?"],
    ),
    "cutoff on a point light": (
        _set("lights", 1, "cutoff_deg", 30), ["lights[1]: unknown field 'cutoff_deg'"]
    ),
    "view field": (
        _set("views", [{"camrea": _CAM}]), ["views[0]: unknown field 'camrea'", "'camera'?"]
    ),
    "view camera field": (
        _set("views", [{"camera": {**_CAM, "zoom": 2}}]), ["views[0].camera: unknown field 'zoom'"]
    ),
    "mesh file field": (
        _set("objects", 2, "mesh", "scale", 2), ["objects[2].mesh: unknown field 'scale'"]
    ),
    "light type": (_set("lights", 0, "type", "sun"), ["lights[0].type", '"sun"']),
    "light type typo": (_set("lights", 2, "type", "spott"), ["lights[2].type", "'spot'?"]),
    "light type missing": (_drop("lights", 0, "type"), ["lights[0].type"]),
    "primitive": (
        _set("objects", 0, "mesh", "primitive", "icosahedron"),
        ["objects[0].mesh", "'icosahedron'", "'icosphere'"],
    ),
    "primitive keyword": (
        _set("objects", 0, "mesh", "subdivision", 2),
        ["objects[0].mesh", "'subdivision'", "'subdivisions'"],
    ),
    "primitive missing keyword": (
        _drop("objects", 1, "mesh", "minor_radius"), ["objects[1].mesh", "'minor_radius'"]
    ),
    "primitive and file": (
        _set("objects", 0, "mesh", "file", "meshes/wave.obj"), ["objects[0].mesh", "exactly one"]
    ),
    "missing mesh file": (
        _set("objects", 2, "mesh", "file", "meshes/nope.obj"),
        ["objects[2].mesh.file", "nope.obj", "no such mesh file"],
    ),
    "negative shininess": (
        _set("materials", "red", "shininess", -3),
        ["materials.red.shininess: must be >= 0", "-3"],
    ),
    "nan shininess": (_set("materials", "red", "shininess", math.nan), ["materials.red.shininess"]),
    "negative color": (
        _set("materials", "green", "diffuse", [0.1, -0.6, 0.3]),
        ["materials.green.diffuse[1]: must be >= 0"],
    ),
    "color of 2": (_set("materials", "green", "diffuse", [0.1, 0.6]), ["materials.green.diffuse"]),
    "negative light color": (
        _set("lights", 1, "diffuse", [-1, 0, 0]), ["lights[1].diffuse[0]: must be >= 0"]
    ),
    "negative global ambient": (
        _set("global_ambient", [0.2, 0.2, -0.2]), ["global_ambient[2]: must be >= 0"]
    ),
    "cutoff 120": (_set("lights", 2, "cutoff_deg", 120), ["lights[2].cutoff_deg", "120"]),
    "cutoff 90.5": (_set("lights", 2, "cutoff_deg", 90.5), ["lights[2].cutoff_deg"]),
    "negative cutoff": (_set("lights", 2, "cutoff_deg", -1), ["lights[2].cutoff_deg"]),
    "negative exponent": (_set("lights", 2, "exponent", -2), ["lights[2].exponent"]),
    "negative attenuation": (
        _set("lights", 1, "attenuation", [1, 0, -0.02]), ["lights[1].attenuation[2]: must be >= 0"]
    ),
    "zero attenuation": (
        _set("lights", 1, "attenuation", [0, 0, 0]), ["lights[1].attenuation", "all zero"]
    ),
    "zero direction": (
        _set("lights", 0, "direction", [0, 0, 0]), ["lights[0].direction", "non-zero"]
    ),
    "zero spot direction": (_set("lights", 2, "direction", [0, 0, 0]), ["lights[2].direction"]),
    "spot without direction": (_drop("lights", 2, "direction"), ["lights[2]", "'direction'"]),
    "point without position": (_drop("lights", 1, "position"), ["lights[1]", "'position'"]),
    "up parallel to view": (_set("camera", "up", [0, 0, -2]), ["camera", "parallel"]),
    "zero up": (_set("camera", "up", [0, 0, 0]), ["camera.up"]),
    "eye at look_at": (_set("camera", "eye", [0, 0, 0]), ["camera"]),
    "fractional width": (_set("camera", "width", 256.5), ["camera.width", "integer"]),
    "float width": (_set("camera", "width", 256.0), ["camera.width", "integer"]),
    "string width": (_set("camera", "width", "256"), ["camera.width", "integer"]),
    "zero height": (_set("camera", "height", 0), ["camera.height"]),
    "bool height": (_set("camera", "height", True), ["camera.height"]),
    "fov 180": (_set("camera", "fov_y_deg", 180), ["camera.fov_y_deg"]),
    "bool fov": (_set("camera", "fov_y_deg", True), ["camera.fov_y_deg", "number"]),
    "eye of 2": (_set("camera", "eye", [0, 6]), ["camera.eye"]),
    "missing camera": (_drop("camera"), ["scene", "'camera'"]),
    "missing width": (_drop("camera", "width"), ["camera", "'width'"]),
    "unknown material": (
        _set("objects", 0, "material", "rde"),
        ["objects[0].material", "unknown material 'rde'", "'red'?"],
    ),
    "unknown back material": (
        _set("objects", 1, "back_material", "insid"),
        ["objects[1].back_material", "'inside'?"],
    ),
    "object without material": (_drop("objects", 0, "material"), ["objects[0]", "'material'"]),
    "string shininess": (
        _set("materials", "red", "shininess", "40"), ["materials.red.shininess", "number"]
    ),
    "bool shininess": (
        _set("materials", "red", "shininess", True), ["materials.red.shininess", "number"]
    ),
    "bool translate": (
        _set("objects", 0, "translate", [True, 0, 0]), ["objects[0].translate[0]", "number"]
    ),
    "string scale": (_set("objects", 2, "scale", "0.5"), ["objects[2].scale", "number"]),
    "zero scale": (_set("objects", 2, "scale", 0), ["objects[2].scale"]),
    "zero scale axis": (_set("objects", 2, "scale", [1, 0, 1]), ["objects[2].scale"]),
    "string rotate": (_set("objects", 1, "rotate_deg", "60"), ["objects[1].rotate_deg"]),
    "string local_viewer": (_set("local_viewer", "yes"), ["local_viewer", "true or false"]),
    "number two_sided": (_set("two_sided", 1), ["two_sided", "true or false"]),
    "specular model typo": (_set("specular_model", "blin"), ["specular_model", "'blinn'?"]),
    "shading mode": (_set("shading", "gourad"), ["shading", "'gouraud'?"]),
    "normals mode": (_set("objects", 1, "normals", "smoth"), ["objects[1].normals", "'smooth'?"]),
    "background of 2": (_set("background", [0, 0]), ["background"]),
    "no objects": (_set("objects", []), ["objects"]),
    "no materials": (_set("materials", {}), ["materials"]),
    "lights not a list": (_set("lights", {"type": "point"}), ["lights"]),
    "views empty": (_set("views", []), ["views"]),
    "view not an object": (_set("views", ["view0.exr"]), ["views[0]"]),
    "view camera value": (
        _set("views", [{"camera": {**_CAM, "width": -1}}]), ["views[0].camera.width"]
    ),
    "view light value": (
        _set("views", [{}, {"lights": [{"type": "point", "position": [0, 0, 1],
                                        "attenuation": [0, 0, 0]}]}]),
        ["views[1].lights[0].attenuation"],
    ),
    "view ambient": (
        _set("views", [{"global_ambient": [-1, 0, 0]}]), ["views[0].global_ambient[0]"]
    ),
    "view target": (_set("views", [{"target": 3}]), ["views[0].target"]),
    "version": (_set("version", 2), ["version"]),
}


@pytest.mark.parametrize("case", list(_ERRORS))
def test_errors_name_file_and_field_in_one_line(tmp_path, case):
    mutate, fragments = _ERRORS[case]
    data = _small()
    mutate(data)
    message = _load_error(tmp_path, data)
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def test_scene_not_an_object(tmp_path):
    assert "must be an object" in _load_error(tmp_path, [EXAMPLE])


def test_unreadable_mesh_file(tmp_path):
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat nonsense\n\x00\x01")
    data = _small()
    data["objects"][2]["mesh"]["file"] = "junk.ply"
    assert "objects[2].mesh.file" in _load_error(tmp_path, data)


@pytest.mark.parametrize("cutoff", [0, 30, 90, 180])
def test_spot_cutoffs_allowed(tmp_path, cutoff):
    data = _small()
    data["lights"][2]["cutoff_deg"] = cutoff
    spot = dl.load_scene(_write(tmp_path, data)).views[0].lights[2]
    assert type(spot) is dl.SpotLight and float(spot.cutoff_deg) == cutoff


def test_shininess_above_gl_range_allowed(tmp_path):
    data = _small()
    data["materials"]["green"]["shininess"] = 5000
    scene = dl.load_scene(_write(tmp_path, data))
    assert float(scene.materials.shininess[1]) == 5000.0


# Library bugs: each of these inputs escapes as a non-InputError exception (a traceback from the
# CLI) or is accepted, instead of a one-line InputError naming the field.


def test_material_color_given_as_a_number_is_an_input_error(tmp_path):
    # BUG: _scene.py `_material` calls `list(value.get(name, default))`: a number raises
    # TypeError ('float' object is not iterable), and a string is split into characters.
    data = _small()
    data["materials"]["green"]["diffuse"] = 0.5
    assert "materials.green.diffuse" in _load_error(tmp_path, data)


def test_integer_too_large_for_a_float_is_an_input_error(tmp_path):
    # BUG: _scene.py `_Reader.number` calls math.isfinite on a JSON integer such as 1e400
    # written out in digits, which raises OverflowError.
    data = _small()
    data["materials"]["red"]["shininess"] = 10**400
    assert "materials.red.shininess" in _load_error(tmp_path, data)


def test_unknown_field_with_a_newline_stays_one_line(tmp_path):
    # BUG: `_Reader.fields` and `choice` put the raw key / value in the message (f"'{key}'"), so
    # a JSON key holding "\n" gives a two-line message; json.dumps(key) would keep it on one.
    data = _small()
    data["camera"]["fov\ny"] = 1
    assert "camera" in _load_error(tmp_path, data)


@pytest.mark.parametrize(
    "keyword, value", [("subdivisions", "2"), ("subdivisions", 1.5), ("radius", True)]
)
def test_primitive_keyword_of_the_wrong_type_is_an_input_error(tmp_path, keyword, value):
    # BUG: primitive keywords go to trimesh unchecked, and trimesh coerces them with int() and
    # float(): "2" -> 2, 1.5 -> 1 and true -> 1.0 are silently accepted.
    data = _small()
    data["objects"][0]["mesh"][keyword] = value
    assert "objects[0].mesh" in _load_error(tmp_path, data)


# ---------------------------------------------------------------- render vs independent reference


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _dot(a, b):
    return np.sum(a * b, axis=-1)


def _material_table(data):
    """Name -> dict of float64 arrays, GL's defaults filled in (written out here)."""
    defaults = {"ambient": [0.2] * 3, "diffuse": [0.8] * 3, "specular": [0.0] * 3,
                "emission": [0.0] * 3, "shininess": 0.0}
    return {
        name: {k: _np(fields.get(k, d)) for k, d in defaults.items()}
        for name, fields in data["materials"].items()
    }


def _gl_color(p, n, v, m, lights, global_ambient, specular_model):
    """The OpenGL 2.1 lighting equation (section 2.14.1) at points `p` (N, 3), unit normals `n`,
    unit view vectors `v`, materials `m` (dict of (N, 3) / (N,) arrays); float64 NumPy."""
    color = m["emission"] + m["ambient"] * _np(global_ambient)
    for index, light in enumerate(lights):
        white = [1.0] * 3 if index == 0 else [0.0] * 3
        l_amb = _np(light.get("ambient", [0.0] * 3))
        l_dif = _np(light.get("diffuse", white))
        l_spe = _np(light.get("specular", white))
        if light["type"] == "directional":
            to_light = np.broadcast_to(-_unit(_np(light["direction"])), p.shape)
            factor = np.ones(len(p))
        else:
            offset = _np(light["position"]) - p
            d = np.linalg.norm(offset, axis=-1)
            to_light = offset / d[:, None]
            k0, k1, k2 = light.get("attenuation", [1.0, 0.0, 0.0])
            factor = 1.0 / (k0 + k1 * d + k2 * d * d)
            if light["type"] == "spot" and light.get("cutoff_deg", 180.0) != 180.0:
                cos_angle = _dot(-to_light, _unit(_np(light["direction"])))
                inside = cos_angle >= math.cos(math.radians(light["cutoff_deg"]))
                spot = np.maximum(cos_angle, 0.0) ** light.get("exponent", 0.0)
                factor = factor * np.where(inside, spot, 0.0)
        n_dot_l = _dot(n, to_light)
        gate = (n_dot_l > 0).astype(np.float64)
        if specular_model == "blinn":
            cos = _dot(n, _unit(to_light + v))
        else:
            cos = _dot(2.0 * n_dot_l[:, None] * n - to_light, v)
        s = m["shininess"]
        lobe = np.where(s == 0.0, 1.0, np.maximum(cos, 0.0) ** s)
        color = color + factor[:, None] * (
            m["ambient"] * l_amb
            + np.maximum(n_dot_l, 0.0)[:, None] * m["diffuse"] * l_dif
            + (gate * lobe)[:, None] * m["specular"] * l_spe
        )
    return color


def _reference_image(data, view_data, g, shading):
    """Shade the G-buffer `g` of one view by the GL equation, independently of difflight."""
    camera = view_data.get("camera", data["camera"])
    lights = view_data.get("lights", data.get("lights", []))
    global_ambient = view_data.get("global_ambient", data.get("global_ambient", [0.2] * 3))
    table = _material_table(data)
    eye = _np(camera["eye"])
    axis = _unit(eye - _np(camera["look_at"]))
    h, w = g.mask.shape
    image = np.broadcast_to(_np(data.get("background", [0.0] * 3)), (h, w, 3)).copy()
    covered = np.flatnonzero(g.mask)
    rows = lambda a: a.reshape(h * w, *a.shape[2:])[covered]
    obj = rows(g.object)
    back = ~rows(g.front_facing) if data.get("two_sided", False) else np.zeros(len(obj), bool)
    names = []
    for k, is_back in zip(obj, back):
        spec = data["objects"][k]
        names.append(spec.get("back_material", spec["material"]) if is_back else spec["material"])
    m = {key: np.stack([table[name][key] for name in names]) for key in table[names[0]]}
    if shading == "gouraud":
        points = rows(g.corner_position)  # (N, 3 corners, 3)
        normals = rows(g.corner_normal)
        weights = rows(g.barycentric)
    elif shading == "flat":  # GL_FLAT: the provoking vertex, the face's last corner
        points = rows(g.corner_position)[:, 2:]
        normals = rows(g.corner_normal)[:, 2:]
        weights = np.ones((len(obj), 1))
    else:
        points = rows(g.position)[:, None, :]
        normals = rows(g.normal)[:, None, :]
        weights = np.ones((len(obj), 1))
    color = np.zeros((len(obj), 3))
    for c in range(points.shape[1]):
        p, n = points[:, c], _unit(normals[:, c])
        n = np.where(back[:, None], -n, n)
        if data.get("local_viewer", False):
            v = _unit(eye - p)
        else:
            v = np.broadcast_to(axis, p.shape)
        rgb = _gl_color(p, n, v, m, lights, global_ambient, data.get("specular_model", "blinn"))
        if shading != "phong" and data.get("clamp_vertex_color", True):
            rgb = np.clip(rgb, 0.0, 1.0)  # GL_CLAMP_VERTEX_COLOR, before interpolation
        color += weights[:, c, None] * rgb
    image.reshape(h * w, 3)[covered] = color
    return image


def _reference_scene():
    data = copy.deepcopy(EXAMPLE)
    data["camera"].update(width=40, height=40)
    data["objects"][0]["mesh"]["subdivisions"] = 2
    data["objects"][2]["mesh"]["file"] = str(WAVE)
    data["objects"][2]["back_material"] = "inside"  # the open sheet shows both sides
    data["objects"][2]["scale"] = [0.6, 0.9, 0.6]
    data["materials"]["inside"]["emission"] = [0.05, 0.0, 0.02]
    data["lights"][1]["specular"] = [0.6, 0.7, 0.8]
    data["lights"][2]["cutoff_deg"] = 15  # a cone edge inside the picture
    data.update(two_sided=True, background=[0.1, 0.2, 0.3])
    data["views"] = [
        {},
        {
            # From below: the sheet's underside faces this camera.
            "camera": {"eye": [0.5, -5, 3], "look_at": [0, -1, 0], "up": [0, 1, 0],
                       "fov_y_deg": 30, "width": 32, "height": 28},
            "lights": [
                {"type": "spot", "position": [0.3, -4, 1], "direction": [0, 1, -0.1],
                 "cutoff_deg": 50, "exponent": 3, "attenuation": [0.5, 0.1, 0.05],
                 "ambient": [0.1, 0.1, 0.1]},
                {"type": "point", "position": [-2, -3, 2], "attenuation": [0.2, 0.3, 0.0],
                 "diffuse": [0.5, 0.6, 0.7], "specular": [1, 1, 1], "ambient": [0.05, 0, 0]},
                {"type": "spot", "position": [2, -3, 3], "direction": [-1, 1, -1],
                 "cutoff_deg": 180, "diffuse": [0.2, 0.2, 0.2]},
            ],
            "global_ambient": [0.05, 0.1, 0.15],
        },
    ]
    return data


@pytest.mark.parametrize(
    "shading, local_viewer, specular_model",
    [
        ("phong", True, "blinn"),
        ("phong", False, "blinn"),
        ("phong", True, "phong"),
        ("gouraud", True, "blinn"),
        ("flat", False, "blinn"),
    ],
)
def test_render_matches_independent_gl_reference(tmp_path, shading, local_viewer, specular_model):
    data = _reference_scene()
    data.update(shading=shading, local_viewer=local_viewer, specular_model=specular_model)
    with jax.enable_x64(True):
        scene = dl.load_scene(_write(tmp_path, data))
        gbuffers = scene.gbuffers()
        images = scene.render()
    assert len(images) == 2
    wave_back = 0
    for view_data, g, image in zip(data["views"], gbuffers, images):
        assert image.dtype == np.float64
        expected = _reference_image(data, view_data, g, shading)
        assert image.shape == expected.shape
        assert np.abs(image - expected).max() < 1e-10
        # Everything the test means to cover is in the picture.
        assert set(np.unique(g.object[g.mask])) == {0, 1, 2}
        assert np.all(image[~g.mask] == [0.1, 0.2, 0.3])
        wave_back += int(((g.object == 2) & ~g.front_facing).sum())
    assert wave_back > 20
    # The spot's cone edge cuts through the first view: some pixels lit by it, some not.
    g = gbuffers[0]
    spot = data["lights"][2]
    to_spot = _unit(_np(spot["position"]) - g.position[g.mask])
    cos_angle = _dot(-to_spot, _unit(_np(spot["direction"])))
    inside = cos_angle >= math.cos(math.radians(spot["cutoff_deg"]))
    assert 10 < inside.sum() < inside.size - 10


def test_restacked_materials_stay_float64_with_x64_off(tmp_path, float32):
    """A scene's materials hold float64 whatever the x64 mode; unstacked and stacked again
    with x64 off (as `difflight fit --init` rebuilds the start materials) they stay float64
    and exact, with no dtype warning (they were truncated to float32, with one)."""
    data = _reference_scene()
    for k, material in enumerate(data["materials"].values()):
        material["diffuse"] = [0.1234567891234 + k, 0.5, 0.25]
    scene = dl.load_scene(_write(tmp_path, data))
    assert len(scene.material_names) > 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = dl.stack_materials(dl.unstack_materials(scene.materials))
    for a, b in zip(jax.tree.leaves(scene.materials), jax.tree.leaves(again)):
        assert b.dtype == np.float64
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.asarray(again.diffuse)[0, 0] == 0.1234567891234
