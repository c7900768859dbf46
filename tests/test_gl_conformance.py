"""Conformance with real OpenGL: the same scenes drawn by Mesa's fixed-function pipeline
(`gl_reference`, OSMesa) and by difflight agree pixel by pixel, in Gouraud and flat
shading, under directional, point and spot lights, with a local or infinite viewer,
orthographic cameras, two-sided open meshes, flat-normal objects, several views, vertex
colours clamped (GL's default) or not, a separate specular colour; and a fit from GL's own
image recovers the materials. Skipped, with the reason, where OSMesa or PyOpenGL is missing
(`.ci/run` installs both)."""

import json

import gl_reference
import jax
import numpy as np
import pytest
from helpers import BLENDER_CUBE_OBJ, dataset, interior, obj_corners, ridge

import difflight as dl
import fitting
from data_synth._meshes import obj_text, open_cylinder


_REASON = gl_reference.available()
pytestmark = pytest.mark.skipif(_REASON is not None, reason=str(_REASON))

# Mesa's pow is approximate (relative error ~2.7e-7 x shininess) and it interpolates in
# float32: compare to 1e-4 relative (floored at 0.01) away from silhouettes.
RTOL, FLOOR = 1e-4, 0.01
MATERIALS = {
    "clay": {"ambient": [0.1, 0.1, 0.1], "diffuse": [0.6, 0.3, 0.2],
             "specular": [0.5, 0.5, 0.5], "shininess": 30, "emission": [0.02, 0.0, 0.0]},
    "glaze": {"ambient": [0.2, 0.1, 0.1], "diffuse": [0.2, 0.5, 0.6],
              "specular": [0.8, 0.6, 0.4], "shininess": 90},
    "inside": {"ambient": [0.3, 0.3, 0.1], "diffuse": [0.7, 0.7, 0.2],
               "specular": [0.1, 0.1, 0.1], "shininess": 5},
}
LIGHTS = {
    "directional": {"type": "directional", "direction": [-1, -0.5, -1.5],
                    "diffuse": [0.9, 0.9, 0.8], "ambient": [0.1, 0.1, 0.1]},
    "point": {"type": "point", "position": [2, 2, 3], "attenuation": [1, 0.1, 0.02]},
    "spot": {"type": "spot", "position": [1, 2, 3], "direction": [-0.3, -0.6, -1],
             "cutoff_deg": 35, "exponent": 8, "attenuation": [1, 0.05, 0]},
}
OBJECTS = [
    {"mesh": {"primitive": "icosphere", "subdivisions": 2}, "material": "clay"},
    {"mesh": {"primitive": "torus", "major_radius": 0.9, "minor_radius": 0.25},
     "material": "glaze", "translate": [0.4, -0.3, 0.6], "rotate_deg": [60, 0, 0]},
]
CAMERA = {"eye": [0.3, 0.8, 4], "look_at": [0, 0, 0], "width": 96, "height": 80}


def _scene(tmp_path=None, *, lights=("directional",), objects=OBJECTS, camera=CAMERA,
           **model) -> dl.Scene:
    data = {"camera": camera, "objects": objects, "materials": MATERIALS,
            "lights": [LIGHTS[name] for name in lights], **model}
    if tmp_path is None:
        return dl.parse_scene(data)
    (tmp_path / "scene.json").write_text(json.dumps(data))
    return dl.load_scene(tmp_path / "scene.json")


def _agreement(scene: dl.Scene, corners=None) -> list[float]:
    """Per view: the share of interior pixels where difflight and GL agree to `RTOL` (GL
    drawing `corners`, see `gl_reference.render`, where given)."""
    with jax.enable_x64(True):
        ours = scene.render()
    shares = []
    for v, (image, gbuffer) in enumerate(zip(ours, scene.gbuffers())):
        gl, covered = gl_reference.render(scene, v, corners=corners)
        assert np.mean(gbuffer.mask == covered) > 0.995  # the same silhouettes
        inner = interior(gbuffer.mask & covered)
        assert inner.sum() > 500
        error = np.abs(image - gl)[inner]
        close = np.all(error <= RTOL * np.maximum(np.abs(gl[inner]), FLOOR), axis=-1)
        shares.append(float(close.mean()))
    return shares


# A pixel centre within ~1e-3 px of an edge between two triangles may take the other
# triangle's colour in llvmpipe (it snaps vertices to 1/256 px for coverage): harmless in
# Gouraud shading (the colours meet there), a few pixels of the other face's in flat shading.
AGREE = {"gouraud": 0.999, "flat": 0.995}


@pytest.mark.parametrize("local_viewer", [False, True])
@pytest.mark.parametrize("light", list(LIGHTS))
@pytest.mark.parametrize("shading", ["gouraud", "flat"])
def test_lights_and_viewers(shading, light, local_viewer):
    scene = _scene(lights=(light,), shading=shading, local_viewer=local_viewer)
    assert min(_agreement(scene)) >= AGREE[shading]


@pytest.mark.parametrize("shading", ["gouraud", "flat"])
def test_orthographic_two_sided_flat_normals_and_views(tmp_path, shading):
    """An open tube (OBJ) seen inside and out with a back material, a flat-normal box, an
    orthographic camera and a second, perspective view under other lights."""
    vertices, faces = open_cylinder(radius=0.8, height=1.6, sections=24, rings=4)
    (tmp_path / "tube.obj").write_text(obj_text(vertices, faces))
    objects = [
        {"mesh": {"file": "tube.obj"}, "material": "clay", "back_material": "inside",
         "rotate_deg": [50, 0, 0]},
        {"mesh": {"primitive": "box", "extents": [0.6, 0.6, 0.6]}, "material": "glaze",
         "translate": [1.2, 0.6, 0.3], "rotate_deg": [20, 30, 0], "normals": "flat"},
    ]
    scene = _scene(tmp_path, objects=objects, camera=dict(
        CAMERA, projection="orthographic", ortho_height=3.5), lights=("point", "spot"),
        shading=shading, two_sided=True, local_viewer=True,
        views=[{}, {"camera": dict(CAMERA, eye=[-2, 1.5, 3]),
                    "lights": [LIGHTS["directional"]]}])
    assert min(_agreement(scene)) >= AGREE[shading]


@pytest.mark.parametrize("separate", [False, True])
@pytest.mark.parametrize("clamp", [True, False])
@pytest.mark.parametrize("shading", ["gouraud", "flat"])
def test_bright_light_vertex_clamping_and_separate_specular(shading, clamp, separate):
    """Lights bright enough to take most vertex colours past 1: GL clamps each vertex colour
    (the primary and secondary apart with GL_SEPARATE_SPECULAR_COLOR) before interpolating,
    or with glClampColor(GL_CLAMP_VERTEX_COLOR, GL_FALSE) keeps them; difflight's
    `clamp_vertex_color` and `separate_specular` do the same."""
    bright = {"type": "point", "position": [2, 2, 3], "diffuse": [3, 3, 3],
              "specular": [2, 2, 2], "ambient": [0.3, 0.3, 0.3]}
    data = {"camera": CAMERA, "objects": OBJECTS, "materials": MATERIALS, "lights": [bright],
            "shading": shading, "clamp_vertex_color": clamp, "separate_specular": separate}
    scene = dl.parse_scene(data)
    with jax.enable_x64(True):
        image = scene.render()[0]
    if clamp:
        assert image.max() <= (2.0 if separate else 1.0) + 1e-12
    else:
        assert image.max() > 1.5
    assert min(_agreement(scene)) >= AGREE[shading]


def test_clamping_changes_the_image_where_gl_says():
    """Guard: the bright scene's clamped and unclamped renders really differ."""
    bright = {"type": "point", "position": [2, 2, 3], "diffuse": [3, 3, 3]}
    base = {"camera": CAMERA, "objects": OBJECTS, "materials": MATERIALS, "lights": [bright],
            "shading": "gouraud"}
    on, off = (dl.parse_scene(dict(base, clamp_vertex_color=c)).render()[0]
               for c in (True, False))
    assert np.mean(np.abs(on - off) > 0.05) > 0.05


@pytest.mark.slow
@pytest.mark.parametrize("shading,clamp", [("gouraud", False), ("flat", True)])
def test_fit_from_gl_images(tmp_path, shading, clamp):
    """GL's own image as the target: a fit from a neutral guess recovers every material
    parameter (to Mesa's float32 and approximate-pow accuracy)."""
    lights = ("point", "spot")
    truth = _scene(lights=lights, shading=shading, clamp_vertex_color=clamp)
    gl, _ = gl_reference.render(truth)
    neutral = {name: {"ambient": [0.1] * 3, "diffuse": [0.5] * 3, "specular": [0.5] * 3,
                      "shininess": 10, "emission": MATERIALS[name].get("emission", [0] * 3)}
               for name in ("clay", "glaze")}  # emission, confounded with ambient, fixed
    start = dl.parse_scene({"camera": CAMERA, "objects": OBJECTS,
                            "materials": {**MATERIALS, **neutral},
                            "lights": [LIGHTS[n] for n in lights], "shading": shading,
                            "clamp_vertex_color": clamp})
    result = fitting.fit(start, [gl.astype(np.float32)])
    assert result.converged, result.reason
    if clamp:
        assert result.solver == "lm"  # clamped vertex colours are not linear in the colours
    for name in ("clay", "glaze"):
        fitted, true = result.materials[name], dl.parse_materials(MATERIALS)[name]
        for field in ("ambient", "diffuse", "specular", "shininess"):
            np.testing.assert_allclose(getattr(fitted, field), getattr(true, field),
                                       rtol=2e-3, atol=2e-3, err_msg=f"{name}.{field}")


@pytest.mark.slow
def test_fit_through_clamped_vertices_from_gl():
    """A bright light saturates a few hundred pixels' vertices in GL's Gouraud image (clamped,
    GL's default): the fit, with the same clamp, still recovers every material parameter and
    says how many pixels were saturated."""
    bright = {"type": "point", "position": [2, 2, 3], "diffuse": [1.6, 1.6, 1.6],
              "specular": [1.2, 1.2, 1.2], "ambient": [0.1, 0.1, 0.1]}
    data = {"camera": CAMERA, "objects": OBJECTS, "materials": MATERIALS,
            "lights": [bright, LIGHTS["spot"]], "shading": "gouraud"}
    gl, _ = gl_reference.render(dl.parse_scene(data))
    neutral = {name: {"ambient": [0.1] * 3, "diffuse": [0.5] * 3, "specular": [0.5] * 3,
                      "shininess": 10, "emission": MATERIALS[name].get("emission", [0] * 3)}
               for name in ("clay", "glaze")}
    result = fitting.fit(dl.parse_scene(dict(data, materials={**MATERIALS, **neutral})),
                         [gl.astype(np.float32)])
    assert result.converged and result.solver == "lm", result.reason
    assert result.saturated_pixels > 100
    for name in ("clay", "glaze"):
        fitted, true = result.materials[name], dl.parse_materials(MATERIALS)[name]
        for field in ("ambient", "diffuse", "specular", "shininess"):
            np.testing.assert_allclose(getattr(fitted, field), getattr(true, field),
                                       rtol=2e-3, atol=2e-3, err_msg=f"{name}.{field}")


@pytest.mark.parametrize("wrap, filter", [("repeat", "linear"), ("clamp", "nearest")])
def test_textures_match_gl(tmp_path, wrap, filter):
    """A diffuse texture in Gouraud shading against GL's `GL_MODULATE` of the lit colour (the
    material's other colours 0, so the two models coincide): UVs from an OBJ, stretched past
    [0, 1] so the wrap mode acts; GL's texture origin, texel centres, filtering and
    perspective-correct interpolation. Bilinear: every interior pixel to 2e-5; nearest: the
    same but for pixels whose UV falls within rounding of a texel edge."""
    folder = dataset("textured", (64, 64))
    obj = []
    for line in (folder / "sheet.obj").read_text().splitlines():
        if line.startswith("vt "):
            u, v = (float(t) for t in line.split()[1:])
            line = f"vt {1.6 * u - 0.3:.9g} {1.4 * v - 0.2:.9g}"
        obj.append(line)
    (tmp_path / "sheet.obj").write_text("\n".join(obj) + "\n")
    (tmp_path / "albedo.exr").write_bytes((folder / "albedo.exr").read_bytes())
    data = json.loads((folder / "scene.json").read_text())
    data["materials"]["print"] = {
        "ambient": [0, 0, 0], "specular": [0, 0, 0], "emission": [0, 0, 0], "shininess": 1,
        "diffuse": {"texture": "albedo.exr", "wrap": wrap, "filter": filter}}
    data.update(global_ambient=[0, 0, 0], shading="gouraud", clamp_vertex_color=False)
    for view in data["views"]:
        view.pop("target")
    (tmp_path / "scene.json").write_text(json.dumps(data))
    scene = dl.load_scene(tmp_path / "scene.json")
    with jax.enable_x64(True):
        ours = scene.render()
    for v, (image, gbuffer) in enumerate(zip(ours, scene.gbuffers())):
        gl, covered = gl_reference.render(scene, v)
        inner = interior(gbuffer.mask & covered)
        assert inner.sum() > 3000
        error = np.abs(image - gl)[inner].max(axis=-1)
        if filter == "linear":
            assert error.max() < 2e-5, np.quantile(error, [0.5, 0.99, 1.0])
        else:
            assert np.mean(error < 2e-5) > 0.99, np.quantile(error, [0.5, 0.99, 1.0])


def _model(scale, rotate_deg, translate) -> np.ndarray:
    """The `(4, 4)` matrix of a scene object's placement (README: scale, then rotate about x,
    y, z, then translate)."""
    cx, cy, cz = np.cos(np.radians(rotate_deg))
    sx, sy, sz = np.sin(np.radians(rotate_deg))
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    model = np.eye(4)
    model[:3, :3] = rz @ ry @ rx @ np.diag(scale)
    model[:3, 3] = translate
    return model


@pytest.mark.parametrize("shading", ["gouraud", "flat"])
def test_file_normals_and_hard_edges_match_gl(tmp_path, shading):
    """Blender's flat cube (a `vn` per corner, quads) and a ridge of two smoothing groups
    (no `vn`: smooth within each side, a crease between), placed with non-uniform scales and
    rotations, against GL drawing the corners read from the files here (the cube's `vn`; the
    ridge's normals from its circles, `helpers.ridge`) in their own space under its modelview
    matrix, which places the normals by its inverse transpose."""
    text, ridge_positions, ridge_normals = ridge()
    # One material per object here (gl_reference draws no usemtl groups).
    (tmp_path / "cube.obj").write_text(BLENDER_CUBE_OBJ.replace("usemtl Material\n", ""))
    (tmp_path / "ridge.obj").write_text(text)
    placements = [((0.4, 0.6, 0.5), (20, 35, 10), (-0.8, 0.1, 0.0)),
                  ((0.7, 0.5, 0.9), (50, -20, 15), (0.7, -0.2, 0.2))]
    objects = [{"mesh": {"file": name}, "material": material, "scale": list(scale),
                "rotate_deg": list(rotate), "translate": list(translate)}
               for name, material, (scale, rotate, translate)
               in zip(("cube.obj", "ridge.obj"), ("clay", "glaze"), placements)]
    scene = _scene(tmp_path, objects=objects, lights=("directional", "point"),
                   shading=shading, local_viewer=True)
    corners = [(*obj_corners(BLENDER_CUBE_OBJ), _model(*placements[0])),
               (ridge_positions, ridge_normals, _model(*placements[1]))]
    assert min(_agreement(scene, corners)) >= AGREE[shading]
