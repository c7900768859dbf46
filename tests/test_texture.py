"""Texture maps: GL's lookup conventions against an independent per-pixel loop, textured
renders in every shading mode, UVs from mesh files, and the scene format's errors."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

import difflight as dl


QUAD_OBJ = """v -1 -1 0
v 1 -1 0
v 1 1 0
v -1 1 0
vt {u0} {v0}
vt {u1} {v0}
vt {u1} {v1}
vt {u0} {v1}
f 1/1 2/2 3/3
f 1/1 3/3 4/4
"""


def _gl_texel(texels, row_up, column, wrap):
    """Texel (row counted up from the bottom, column) with GL's wrap rule."""
    h, w, _ = texels.shape
    if wrap == "repeat":
        row_up, column = row_up % h, column % w
    else:
        row_up, column = min(max(row_up, 0), h - 1), min(max(column, 0), w - 1)
    return texels[h - 1 - row_up, column].astype(np.float64)


def gl_lookup(texels, u, v, wrap="repeat", filter="linear"):
    """OpenGL 2.1 section 3.8.8, one lookup at a time, written from the specification."""
    h, w, _ = texels.shape
    if filter == "nearest":
        return _gl_texel(texels, int(np.floor(v * h)), int(np.floor(u * w)), wrap)
    x, y = u * w - 0.5, v * h - 0.5
    i0, j0 = int(np.floor(y)), int(np.floor(x))
    a, b = x - j0, y - i0
    return ((1 - a) * (1 - b) * _gl_texel(texels, i0, j0, wrap)
            + a * (1 - b) * _gl_texel(texels, i0, j0 + 1, wrap)
            + (1 - a) * b * _gl_texel(texels, i0 + 1, j0, wrap)
            + a * b * _gl_texel(texels, i0 + 1, j0 + 1, wrap))


@pytest.mark.parametrize("wrap", ["repeat", "clamp"])
@pytest.mark.parametrize("filter", ["linear", "nearest"])
def test_lookup_matches_gl_rules(wrap, filter):
    rng = np.random.default_rng(1)
    texels = rng.uniform(size=(5, 7, 3))
    uv = rng.uniform(-1.5, 2.5, size=(400, 2))
    uv[:8] = [[0, 0], [1, 1], [0.5 / 7, 1 - 0.5 / 5], [1, 0], [0, 1], [-1, 3], [0.999, 0.001],
              [2.0, -1.0]]
    with jax.enable_x64(True):
        got = np.asarray(dl.sample_texture(dl.Texture(texels, wrap=wrap, filter=filter), uv))
    want = np.array([gl_lookup(texels, u, v, wrap, filter) for u, v in uv])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
    # The texel centre (row 0, column 0) reads that texel alone.
    assert np.allclose(got[2], texels[0, 0]) or filter == "nearest"


def _quad_scene(tmp_path: Path, texels, *, field="diffuse", uv=(0.0, 0.0, 1.0, 1.0),
                shading="phong", size=(40, 30), **texture):
    u0, v0, u1, v1 = uv
    (tmp_path / "quad.obj").write_text(QUAD_OBJ.format(u0=u0, v0=v0, u1=u1, v1=v1))
    dl.write_image(tmp_path / "t.exr", texels.astype(np.float32))
    material = {"ambient": [0.1, 0.1, 0.1], "diffuse": [0.5, 0.5, 0.5],
                "specular": [0.3, 0.3, 0.3], "shininess": 20}
    material[field] = {"texture": "t.exr", **texture}
    data = {
        "camera": {"eye": [0.3, 0.2, 3], "look_at": [0, 0, 0], "width": size[0],
                   "height": size[1], "fov_y_deg": 50},
        "objects": [{"mesh": {"file": "quad.obj"}, "material": "m"}],
        "materials": {"m": material},
        "lights": [{"type": "point", "position": [0.5, 0.8, 1.5], "specular": [1, 1, 1]}],
        "shading": shading, "clamp_vertex_color": False, "local_viewer": True,
    }
    (tmp_path / "scene.json").write_text(json.dumps(data))
    return dl.load_scene(tmp_path / "scene.json")


@pytest.mark.parametrize("field", ["ambient", "diffuse", "specular", "emission"])
@pytest.mark.parametrize("shading", ["phong", "gouraud"])
def test_textured_render_is_the_field_replaced_per_pixel(tmp_path, field, shading):
    """A textured field's render equals, per pixel, the untextured render with that field's
    colour set to the GL lookup at the pixel's UV: the equation is linear in each colour, so
    the render with the field at 1 (per channel) and at 0 gives the light it multiplies."""
    rng = np.random.default_rng(2)
    # float32 values, as the EXR file stores them.
    texels = rng.uniform(0.05, 1.0, size=(6, 9, 3)).astype(np.float32).astype(np.float64)
    scene = _quad_scene(tmp_path, texels, field=field, shading=shading, uv=(-0.3, 0.1, 1.6, 1.2))
    with jax.enable_x64(True):
        image = scene.render()[0]
        import dataclasses

        plain = dataclasses.replace(scene, textures=dl.MaterialTextures())
        at = lambda value: plain.render(dl.Material(**{
            **{f: getattr(scene.materials, f)[0] for f in dl.TEXTURE_FIELDS},
            "shininess": scene.materials.shininess[0], field: value}))[0]
        zero, one = at(np.zeros(3)), at(np.ones(3))
    g = scene.gbuffers()[0]
    assert g.mask.sum() > 400
    lookup = np.zeros_like(image)
    for i, j in np.argwhere(g.mask):
        lookup[i, j] = gl_lookup(texels, *g.uv[i, j])
    want = zero + lookup * (one - zero)
    np.testing.assert_allclose(image[g.mask], want[g.mask], rtol=1e-12, atol=1e-14)


def test_seam_normals_are_smooth_and_textured_material_needs_uvs(tmp_path):
    """A UV sphere's OBJ splits vertices along its seam: the normals there are those of the
    welded surface (no crease); a textured material on a mesh without UVs names the object."""
    scene = _quad_scene(tmp_path, np.ones((2, 2, 3)))
    obj = scene.raster_objects()[0]
    assert obj.uv is not None and obj.uv.shape == (4, 2)
    data = json.loads((tmp_path / "scene.json").read_text())
    data["objects"][0] = {"name": "ball", "mesh": {"primitive": "icosphere"}, "material": "m"}
    (tmp_path / "scene.json").write_text(json.dumps(data))
    with pytest.raises(dl.InputError, match=r"objects\[0\]\.material: material 'm' has a "
                       r"texture \(diffuse\) but the mesh of 'ball' has no texture coordinates"):
        dl.load_scene(tmp_path / "scene.json")
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0.0]])
    faces = np.array([[0, 1, 2], [0, 3, 4]])  # vertex 4 duplicates vertex 1 (a seam)
    welded = dl.welded_vertex_normals(vertices, faces)
    np.testing.assert_allclose(welded[1], welded[4])
    assert not np.allclose(welded[1], [0, 0, 1])


@pytest.mark.parametrize("value, match", [
    ({"texture": "missing.png"}, r"materials\.m\.diffuse\.texture: .*missing\.png"),
    ({"texture": "t.exr", "wrap": "mirror"}, r"materials\.m\.diffuse\.wrap: must be one of"),
    ({"texture": "t.exr", "filter": "cubic"}, r"materials\.m\.diffuse\.filter: must be one of"),
    ({"texture": "t.exr", "mipmap": True}, r"materials\.m\.diffuse: unknown field 'mipmap'"),
    ({"wrap": "clamp"}, r"materials\.m\.diffuse: missing required field 'texture'"),
])
def test_texture_field_errors_name_the_field(tmp_path, value, match):
    _quad_scene(tmp_path, np.ones((2, 2, 3)))
    data = json.loads((tmp_path / "scene.json").read_text())
    data["materials"]["m"]["diffuse"] = value
    (tmp_path / "scene.json").write_text(json.dumps(data))
    with pytest.raises(dl.InputError, match=match):
        dl.load_scene(tmp_path / "scene.json")


def test_eight_bit_textures_are_srgb_decoded(tmp_path):
    texels = np.array([[[0.5, 0.25, 1.0]]])
    dl.write_image(tmp_path / "t8.png", texels, bits=8)
    scene = _quad_scene(tmp_path, texels)
    data = json.loads((tmp_path / "scene.json").read_text())
    data["materials"]["m"]["diffuse"] = {"texture": "t8.png"}
    (tmp_path / "scene.json").write_text(json.dumps(data))
    scene = dl.load_scene(tmp_path / "scene.json")
    got = np.asarray(scene.textures.textures[0].texels)[0, 0]
    np.testing.assert_allclose(got, texels[0, 0], atol=4e-3)  # 8-bit steps; linear: 0.73


def test_filled_texture_keeps_size_and_sampling():
    """`Texture.filled`: every texel at one colour, the size, wrap and filter kept."""
    texture = dl.Texture(np.random.default_rng(0).uniform(size=(3, 5, 3)), wrap="clamp",
                         filter="nearest")
    flat = texture.filled([0.1, 0.2, 0.3])
    assert (flat.shape, flat.wrap, flat.filter) == ((3, 5), "clamp", "nearest")
    np.testing.assert_array_equal(flat.texels, np.broadcast_to([0.1, 0.2, 0.3], (3, 5, 3)))
