"""Round trips through real Blender: its OBJ/MTL and glTF exports read by difflight, and
difflight's `--mtl` output read back by Blender's OBJ importer.

Blender runs as the `bpy` module in an environment of its own (it pins numpy below 2):
`$DIFFLIGHT_BLENDER_PYTHON`, else `.venv-blender/bin/python` at the repository's root, which
`.ci/run` makes. Elsewhere these tests skip, saying so.
"""

import dataclasses
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

import difflight as dl
from fitting._cli import main


ROOT = Path(__file__).resolve().parent.parent
ASSETS = Path(__file__).resolve().parent / "blender_assets.py"
QUADRANTS = {"top_left": (1, 0, 0), "top_right": (0, 1, 0),
             "bottom_left": (0, 0, 1), "bottom_right": (1, 1, 1)}  # as blender_assets.py


def _blender_python() -> Path | None:
    given = os.environ.get("DIFFLIGHT_BLENDER_PYTHON")
    path = Path(given) if given else ROOT / ".venv-blender" / "bin" / "python"
    return path if path.is_file() else None


pytestmark = [
    pytest.mark.skipif(
        _blender_python() is None,
        reason="no Blender (bpy): .ci/run installs it into .venv-blender, or set "
               "DIFFLIGHT_BLENDER_PYTHON to a Python with bpy 5"),
    # Blender's MTL says Ka 1 1 1 for every material; the note on it is tested once below.
    pytest.mark.filterwarnings("ignore:.*Ka 1 1 1:difflight.InputNote"),
]


def _blender(command: str, where: Path) -> str:
    run = subprocess.run([str(_blender_python()), str(ASSETS), command, str(where)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    return run.stdout


@pytest.fixture(scope="module")
def blender_obj(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("blender_obj")
    _blender("obj", folder)
    return folder


TOP = {"eye": [0, 6, 0], "look_at": [0, -1, 0], "up": [0, 0, -1], "width": 80, "height": 80,
       "fov_y_deg": 30}  # straight down on Blender's floor, its +y up in the image


def _obj_scene(folder: Path, assets: Path, shading: str = "phong", **extra) -> Path:
    """A scene in `folder` over Blender's OBJ in `assets` as exported: every object and
    material from the file."""
    data = {
        "camera": {"eye": [4, 3, 3], "look_at": [0, -0.3, 0], "width": 96, "height": 72,
                   "fov_y_deg": 45},
        "objects": [{"mesh": {"file": str(assets / "scene.obj")}}],
        "lights": [{"type": "directional", "direction": [-0.3, -1.0, -0.45]}],
        "global_ambient": [0, 0, 0],
        "shading": shading,
        **extra,
    }
    path = folder / "scene.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.filterwarnings("error:.*Ka 1 1 1:difflight.InputNote")
def test_blenders_ka_1_1_1_is_noted_once_a_material(blender_obj, tmp_path):
    with pytest.warns(dl.InputNote) as notes:
        dl.load_scene(_obj_scene(tmp_path, blender_obj))
    assert sorted(str(n.message).split("(newmtl ")[1].split(")")[0] for n in notes) == [
        "clay", "jade", "tiles"]


@pytest.mark.parametrize("shading", ["phong", "gouraud", "flat"])
def test_a_blender_cube_with_hard_edges_renders_with_hard_edges(blender_obj, tmp_path,
                                                                shading):
    scene = dl.load_scene(_obj_scene(tmp_path, blender_obj, shading))
    image = scene.render()[0]
    gbuffer = scene.gbuffers()[0]
    cube = gbuffer.mask & (gbuffer.material == scene.material_index("jade"))
    faces = np.round(gbuffer.face_normal[cube], 6)
    sides = np.unique(faces, axis=0)
    assert len(sides) == 3  # the camera sees three of the cube's faces
    for side in sides:
        colors = image[cube][(faces == side).all(axis=1)]
        assert len(colors) > 50
        # one colour over the whole face: the file's normals, not normals welded at the edges
        assert np.ptp(colors, axis=0).max() < 1e-6, (side, np.ptp(colors, axis=0))
    ball = gbuffer.mask & (gbuffer.material == scene.material_index("clay"))
    radial = gbuffer.position[ball] - np.array([-1.2, 0.0, 0.0])  # Blender's Z-up to Y-up
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    # the smooth sphere keeps its smooth normals: within its facets' size of radial
    assert np.degrees(np.arccos(np.clip((gbuffer.normal[ball] * radial).sum(1), -1, 1))
                      ).max() < 4.0


def test_a_blender_texture_lands_where_blenders_uvs_put_it(blender_obj, tmp_path):
    scene = dl.load_scene(_obj_scene(tmp_path, blender_obj, camera=TOP,
                                     materials={"tiles": {"specular": [0, 0, 0]}}))
    image = scene.render()[0]
    gbuffer = scene.gbuffers()[0]
    floor = gbuffer.mask & (gbuffer.material == scene.material_index("tiles"))
    # Blender's floor spans x, y in [-1, 1] at z = -1; its OBJ is Y-up: (x, y, z) -> (x, z, -y)
    x, y = gbuffer.position[floor][:, 0], -gbuffer.position[floor][:, 2]
    colors = image[floor]
    for name, rgb in QUADRANTS.items():
        side_y = y > 0.3 if name.startswith("top") else y < -0.3
        side_x = x < -0.3 if name.endswith("left") else x > 0.3
        inside = side_y & side_x & (np.abs(x) < 0.85) & (np.abs(y) < 0.85)
        assert inside.sum() > 20, name
        chroma = colors[inside] / colors[inside].max(axis=1, keepdims=True)
        assert np.allclose(chroma, rgb, atol=1e-6), name


def test_a_fit_of_a_blender_obj_reads_back_into_blender(blender_obj, tmp_path, capsys):
    """Blender's OBJ: render its views' targets, fit every material back from a neutral start,
    write --mtl, and import that into Blender: its base colours and texture are the fit's."""
    views = [{"target": "targets/a.exr"},
             {"camera": TOP, "target": "targets/b.exr",
              "lights": [{"type": "point", "position": [1, 4, 3]}]}]
    path = _obj_scene(tmp_path, blender_obj, views=views)
    assert main(["render", str(path)]) == 0
    result = tmp_path / "result.json"
    rc = main(["fit", str(path), "--init", "neutral", "-o", str(result),
               "--free", "diffuse,specular,shininess", "--mtl", str(tmp_path / "fit.mtl")])
    assert rc == 0, capsys.readouterr().err
    fitted = json.loads(result.read_text())["materials"]
    read = json.loads(_blender("read-obj", tmp_path / "fit.obj").split("JSON", 1)[1])
    for name in ("jade", "clay"):
        assert np.allclose(read[name]["base_color"], fitted[name]["diffuse"], atol=1e-6)
    assert np.allclose(fitted["jade"]["diffuse"], [0.1, 0.5, 0.3], atol=1e-5)
    texels = np.asarray(read["tiles"]["image"])
    assert texels.shape[:2] == (16, 16)
    # Blender reads the 16-bit PNG as linear values: the fitted texels to 16-bit steps
    truth = np.zeros((16, 16, 3))
    for name, rgb in QUADRANTS.items():
        rows = slice(0, 8) if name.startswith("top") else slice(8, 16)
        cols = slice(0, 8) if name.endswith("left") else slice(8, 16)
        truth[rows, cols] = rgb
    observed = dl.read_image(tmp_path / "result.tiles.diffuse.observed.png").pixels[..., 0] > 0.5
    assert observed.mean() > 0.5
    assert np.abs(texels - truth)[observed].max() < 2e-3


@pytest.fixture(scope="module")
def blender_gltf(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("blender_gltf")
    _blender("gltf", folder)
    return folder


def _blender_to_gl(v) -> np.ndarray:
    """Blender's Z-up world to glTF's (and difflight's) Y-up: (x, y, z) -> (x, z, -y)."""
    x, y, z = v
    return np.array([x, z, -y])


@pytest.mark.filterwarnings("ignore::difflight.InputNote")  # the spot exponent's fit
def test_a_blender_gltf_scene_loads_in_one_line_with_its_camera_and_lights(blender_gltf,
                                                                           tmp_path):
    """Blender's GLB (camera, sun, point and spot, unitless strengths) as `"gltf": FILE`:
    objects land on the pixels Blender's own projection gives, the lights are Blender's, and
    the flat cube keeps its hard edges."""
    path = tmp_path / "scene.json"
    path.write_text(json.dumps({"gltf": str(blender_gltf / "scene.glb"),
                                "camera": {"width": 160, "height": 120}}))
    scene = dl.load_scene(path)
    facts = json.loads((blender_gltf / "blender.json").read_text())
    gbuffer = scene.gbuffers()[0]
    for name, (x, y) in facts["pixels"].items():
        hit = gbuffer.object[int(y), int(x)]
        assert hit >= 0 and scene.objects[hit].name.startswith(name), (name, hit)
    lights = {type(light).__name__: light for light in scene.views[0].lights}
    assert sorted(lights) == ["DirectionalLight", "PointLight", "SpotLight"]
    sun, point, spot = (facts["lights"][k] for k in ("SUN", "POINT", "SPOT"))
    # COMPAT export: a sun's strength as it is, a point or spot light's watts over 4 pi
    assert np.allclose(lights["DirectionalLight"].diffuse, np.multiply(sun["color"], 2.0),
                       rtol=1e-6)
    assert np.allclose(lights["PointLight"].diffuse,
                       np.multiply(point["color"], 2.0 / (4 * np.pi)), rtol=1e-6)
    assert np.allclose(lights["PointLight"].attenuation, [0, 0, 1])
    assert np.allclose(lights["DirectionalLight"].direction,
                       _blender_to_gl(sun["direction"]), atol=1e-6)
    assert np.allclose(lights["PointLight"].position, _blender_to_gl(point["location"]),
                       atol=1e-6)
    assert np.allclose(lights["SpotLight"].position, _blender_to_gl(spot["location"]),
                       atol=1e-6)
    assert np.allclose(lights["SpotLight"].direction, _blender_to_gl(spot["direction"]),
                       atol=1e-6)
    assert np.isclose(float(lights["SpotLight"].cutoff_deg), np.degrees(spot["spot_size"]) / 2,
                      atol=1e-4)
    # one light at a time: under the sun alone every face of the cube has one colour
    only_sun = dataclasses.replace(scene.views[0], lights=(lights["DirectionalLight"],))
    scene = dataclasses.replace(scene, views=(only_sun,))
    image = scene.render()[0]
    cube = gbuffer.mask & (gbuffer.material == scene.material_index("jade"))
    faces = np.round(gbuffer.face_normal[cube], 6)
    for side in np.unique(faces, axis=0):
        colors = image[cube][(faces == side).all(axis=1)]
        if len(colors) > 20:
            assert np.ptp(colors, axis=0).max() < 1e-6, side
