"""OBJ + MTL: `usemtl` groups take their materials from the MTL file (colours, `Ns`, maps
multiplied by their colour), UVs as the file gives them, one-line errors, and fitted
materials written back as MTL + OBJ that load and render as the fit."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import difflight as dl


# A flat strip of three quads in z = 0 (every normal +z, so splitting it into objects
# changes no normal), UVs running across it; the middle quad is `blue`.
STRIP_OBJ = """mtllib strip.mtl
v 0 0 0
v 1 0 0
v 2 0 0
v 3 0 0
v 0 1 0
v 1 1 0
v 2 1 0
v 3 1 0
vt 0 0
vt 0.333 0
vt 0.667 0
vt 1 0
vt 0 1
vt 0.333 1
vt 0.667 1
vt 1 1
usemtl red
f 1/1 2/2 6/6
f 1/1 6/6 5/5
usemtl blue
f 2/2 3/3 7/7 6/6
usemtl red
f 3/3 4/4 8/8
f 3/3 8/8 7/7
"""
STRIP_MTL = """# two materials
newmtl red
Ka 0.1 0.0 0.0
Kd 0.7 0.2 0.1
Ks 0.4
Ns 25
illum 2
d 1.0
newmtl blue
Kd 0.5 0.5 0.5
map_Kd -clamp on blue.png
Ks 0.2 0.2 0.3
Ke 0.01 0.02 0.03
Ns 60
"""


def _write(folder: Path, obj=STRIP_OBJ, mtl=STRIP_MTL, texture=None, scene_extra=None):
    (folder / "strip.obj").write_text(obj)
    (folder / "strip.mtl").write_text(mtl)
    rng = np.random.default_rng(0)
    texels = rng.uniform(0.1, 1.0, size=(6, 5, 3)) if texture is None else texture
    dl.write_image(folder / "blue.png", texels, bits=16)
    scene = {
        "camera": {"eye": [1.5, 0.5, 2.5], "look_at": [1.5, 0.5, 0], "width": 40, "height": 20},
        "objects": [{"name": "strip", "mesh": {"file": "strip.obj"}}],
        "lights": [{"type": "point", "position": [1.0, 0.8, 1.5]}],
        "local_viewer": True, **(scene_extra or {}),
    }
    (folder / "scene.json").write_text(json.dumps(scene))
    return folder / "scene.json"


def test_read_mtl_statements(tmp_path):
    _write(tmp_path)
    materials = dl.read_mtl(tmp_path / "strip.mtl")
    assert list(materials) == ["red", "blue"]
    red, blue = materials["red"], materials["blue"]
    assert red.colors == {"ambient": (0.1, 0.0, 0.0), "diffuse": (0.7, 0.2, 0.1),
                          "specular": (0.4, 0.4, 0.4)}  # `Ks 0.4`: g and b default to r
    assert red.shininess == 25.0 and red.maps == {}
    assert blue.maps["diffuse"].path == tmp_path / "blue.png"
    assert blue.maps["diffuse"].wrap == "clamp"
    assert blue.colors["emission"] == (0.01, 0.02, 0.03)


def test_illum_models(tmp_path):
    path = tmp_path / "m.mtl"
    path.write_text("newmtl plain\nKd 0.5 0.4 0.3\nKs 1 1 1\nillum 1\n"
                    "newmtl constant\nKd 0.5 0.4 0.3\nKa 1 1 1\nillum 0\n")
    plain, constant = dl.read_mtl(path).values()
    assert plain.fields()[0]["specular"] == (0.0, 0.0, 0.0)  # illum 1: no highlight
    colors, _ = constant.fields()  # illum 0: the diffuse colour, unlit
    assert colors["emission"] == (0.5, 0.4, 0.3)
    assert colors["ambient"] == colors["diffuse"] == colors["specular"] == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("text, message", [
    ("Kd 1 1 1\n", "line 1: Kd: comes before any newmtl"),
    ("newmtl a\nKd 1 2\n", "line 2: Kd: must be 1 or 3 numbers"),
    ("newmtl a\nKd -1 0 0\n", "line 2: Kd: must be a finite number >= 0.0"),
    ("newmtl a\nKs spectral x.rfl\n", "'spectral' colours are not supported"),
    ("newmtl a\nNs high\n", "line 2: Ns: must be a number"),
    ("newmtl a\nnewmtl a\n", "line 2: newmtl: material 'a' is defined twice"),
    ("newmtl a\nmap_Kd -s 2 2 1 t.png\n", "the option -s is not supported"),
    ("newmtl a\nmap_Kd -foo t.png\n", "map_Kd: unknown option -foo"),
    ("newmtl a\nmap_Kd\n", "map_Kd: needs an image file"),
    ("newmtl a\nillum 2.5\n", "illum: must be an integer 0 to 10"),
])
def test_mtl_errors_name_file_and_line(tmp_path, text, message):
    path = tmp_path / "bad.mtl"
    path.write_text(text)
    with pytest.raises(dl.InputError) as e:
        dl.read_mtl(path)
    assert str(e.value).startswith(f"{path}: line ") and message in str(e.value)
    assert "\n" not in str(e.value)


def _file_corner_uvs():
    """Per triangle in file order, the `vt` of its corners, parsed here independently
    (quads split as a fan)."""
    vt = [list(map(float, line.split()[1:])) for line in STRIP_OBJ.splitlines()
          if line.startswith("vt ")]
    out, groups, name = [], [], None
    for line in STRIP_OBJ.splitlines():
        if line.startswith("usemtl"):
            name = line.split()[1]
        if line.startswith("f "):
            corners = [int(c.split("/")[1]) - 1 for c in line.split()[1:]]
            for k in range(1, len(corners) - 1):
                out.append([vt[corners[0]], vt[corners[k]], vt[corners[k + 1]]])
                groups.append(name)
    return np.array(out), groups


def test_obj_groups_keep_the_files_uvs(tmp_path):
    # trimesh's own loader packs two textured materials into one atlas, rewriting the UVs.
    _write(tmp_path)
    mesh, groups, _ = dl.load_mesh_groups(tmp_path / "strip.obj")
    expected, names = _file_corner_uvs()
    uv = dl.mesh_uv(mesh)
    got = uv[np.asarray(mesh.faces)]
    assert [groups.names[g] for g in groups.face] == names
    assert groups.libraries == (tmp_path / "strip.mtl",)
    # Each triangle's corners may start anywhere in its cycle; compare as sets of corners.
    for g, e in zip(got, expected):
        assert sorted(map(tuple, np.round(g, 9))) == sorted(map(tuple, np.round(e, 9)))


def test_mtllib_names_with_spaces_or_several_libraries(tmp_path):
    """`mtllib` lists several files, space-separated; a name holding spaces (Blender writes
    it unquoted) is one file where the whole line names one."""
    _write(tmp_path, obj=STRIP_OBJ.replace("mtllib strip.mtl", "mtllib strip materials.mtl"))
    (tmp_path / "strip.mtl").rename(tmp_path / "strip materials.mtl")
    groups = dl.load_mesh_groups(tmp_path / "strip.obj").groups
    assert groups.libraries == (tmp_path / "strip materials.mtl",)
    with jax.enable_x64(True):
        scene = dl.load_scene(tmp_path / "scene.json")
    assert scene.material_names == ("red", "blue")
    np.testing.assert_array_equal(
        np.asarray(scene.materials.diffuse)[scene.material_index("red")], [0.7, 0.2, 0.1])
    red, blue = STRIP_MTL.split("newmtl blue")
    (tmp_path / "red.mtl").write_text(red)
    (tmp_path / "blue.mtl").write_text("newmtl blue" + blue)
    _write(tmp_path, obj=STRIP_OBJ.replace("mtllib strip.mtl", "mtllib red.mtl blue.mtl"))
    groups = dl.load_mesh_groups(tmp_path / "strip.obj").groups
    assert groups.libraries == (tmp_path / "red.mtl", tmp_path / "blue.mtl")
    with jax.enable_x64(True):
        assert dl.load_scene(tmp_path / "scene.json").material_names == ("red", "blue")


def _reference_scene(folder: Path, texels):
    """The same strip as three OBJ files of one material each, materials in the scene file,
    the map multiplied by its `Kd 0.5` by hand."""
    lines = STRIP_OBJ.splitlines()
    head = [line for line in lines if line.startswith(("v ", "vt "))]
    parts = {"red": [], "blue": []}
    name = None
    for line in lines:
        if line.startswith("usemtl"):
            name = line.split()[1]
        if line.startswith("f "):
            parts[name].append(line)
    for name, faces in parts.items():
        (folder / f"{name}.obj").write_text("\n".join(head + faces) + "\n")
    dl.write_image(folder / "half.exr", texels * 0.5)
    scene = json.loads((folder / "scene.json").read_text())
    scene["objects"] = [{"mesh": {"file": "red.obj"}, "material": "red"},
                        {"mesh": {"file": "blue.obj"}, "material": "blue"}]
    scene["materials"] = {
        "red": {"ambient": [0.1, 0, 0], "diffuse": [0.7, 0.2, 0.1], "specular": [0.4] * 3,
                "emission": [0, 0, 0], "shininess": 25},
        "blue": {"ambient": [0.2] * 3, "diffuse": {"texture": "half.exr", "wrap": "clamp"},
                 "specular": [0.2, 0.2, 0.3], "emission": [0.01, 0.02, 0.03], "shininess": 60},
    }
    (folder / "reference.json").write_text(json.dumps(scene))
    return folder / "reference.json"


def test_mtl_scene_renders_as_the_scene_file_says(tmp_path):
    path = _write(tmp_path)
    texels = dl.read_image(tmp_path / "blue.png").pixels.astype(np.float64)
    reference = _reference_scene(tmp_path, texels)
    with jax.enable_x64(True):
        scene, expected = dl.load_scene(path), dl.load_scene(reference)
        assert scene.material_names == ("red", "blue")
        got, want = scene.render(), expected.render()
    for g, w in zip(got, want):
        assert np.mean(np.any(g > 0, axis=-1)) > 0.3
        np.testing.assert_allclose(g, w, atol=1e-12)


def test_scene_materials_override_the_mtl(tmp_path):
    path = _write(tmp_path, scene_extra={"materials": {"red": {"diffuse": [0, 1, 0]}}})
    with jax.enable_x64(True):
        scene = dl.load_scene(path)
    red = scene.material_index("red")
    np.testing.assert_array_equal(np.asarray(scene.materials.diffuse)[red], [0, 1, 0])
    assert scene.material_names == ("red", "blue")


@pytest.mark.parametrize("change, where, message", [
    (lambda o, m: ("f 1 2 3\n" + o, m), "objects[0].mesh.file",
     "1 face comes before any usemtl: give the object a 'material'"),
    (lambda o, m: (o.replace("usemtl blue", "usemtl green"), m), "objects[0].mesh.file",
     "usemtl 'green' is in neither the scene's materials nor"),
    (lambda o, m: (o.replace("mtllib strip.mtl", "mtllib gone.mtl"), m),
     "objects[0].mesh.file", "gone.mtl: no such MTL file"),
    (lambda o, m: (o, m.replace("Kd 0.5 0.5 0.5", "Kd 0.5 x 0.5")), "objects[0].mesh.file",
     "strip.mtl: line 10: Kd: must be a number"),
    (lambda o, m: (o, m.replace("blue.png", "nothere.png")), "map_diffuse.texture",
     "nothere.png"),
])
def test_mtl_scene_errors(tmp_path, change, where, message):
    obj, mtl = change(STRIP_OBJ, STRIP_MTL)
    path = _write(tmp_path, obj=obj, mtl=mtl)
    with pytest.raises(dl.InputError) as e:
        dl.load_scene(path)
    text = str(e.value)
    assert text.startswith(f"{path}: objects[0]") and where in text and message in text, text
    assert "\n" not in text


def test_object_without_groups_still_needs_a_material(tmp_path):
    path = _write(tmp_path, obj=STRIP_OBJ.replace("usemtl red\n", "").replace("usemtl blue\n", ""))
    with pytest.raises(dl.InputError, match=r"objects\[0\]: missing required field 'material'"):
        dl.load_scene(path)


def test_textured_mtl_material_needs_uvs(tmp_path):
    obj = "\n".join(" ".join(c.split("/")[0] for c in line.split()) if line.startswith("f ")
                    else line for line in STRIP_OBJ.splitlines() if not line.startswith("vt "))
    path = _write(tmp_path, obj=obj)
    with pytest.raises(dl.InputError, match="material 'blue' has a texture .* no texture coord"):
        dl.load_scene(path)


def test_one_name_from_two_libraries_must_agree(tmp_path):
    path = _write(tmp_path)
    (tmp_path / "other.mtl").write_text("newmtl red\nKd 0 0 1\n")
    (tmp_path / "other.obj").write_text(STRIP_OBJ.replace("strip.mtl", "other.mtl")
                                        .replace("usemtl blue", "usemtl red"))
    scene = json.loads(path.read_text())
    scene["objects"].append({"mesh": {"file": "other.obj"}, "translate": [0, 2, 0]})
    path.write_text(json.dumps(scene))
    with pytest.raises(dl.InputError, match="material 'red' of .*other.mtl differs from the one "
                                            "of that name in .*strip.mtl"):
        dl.load_scene(path)


def test_written_mtl_and_obj_render_as_the_materials(tmp_path):
    """write_mtl + write_obj of a scene: loaded back, it renders as the scene (to 16-bit
    PNG precision), and an HDR texture (texels above 1) keeps its values through the
    colour statement it is scaled by."""
    rng = np.random.default_rng(3)
    texels = rng.uniform(0.1, 1.0, size=(6, 5, 3))
    path = _write(tmp_path, texture=texels)
    with jax.enable_x64(True):
        scene = dl.load_scene(path)
        materials = dict(zip(scene.material_names, dl.unstack_materials(scene.materials)))
        hdr = np.asarray(scene.textures.get(1, "diffuse").texels) * 3.0  # up to ~1.5
        textures = {"blue": {"diffuse": scene.textures.get(1, "diffuse").with_texels(hdr)}}
        out = tmp_path / "out"
        out.mkdir()
        written = dl.write_mtl(out / "fit.mtl", materials, textures=textures)
        dl.write_obj(out / "fit.obj", scene, mtllib="fit.mtl")
        assert [p.name for p in written] == ["fit.blue.diffuse.png", "fit.mtl"]
        data = json.loads(path.read_text())
        data["objects"] = [{"mesh": {"file": "out/fit.obj"}}]
        (tmp_path / "again.json").write_text(json.dumps(data))
        again = dl.load_scene(tmp_path / "again.json")
        assert again.material_names == scene.material_names
        np.testing.assert_allclose(np.asarray(again.textures.get(1, "diffuse").texels), hdr,
                                   rtol=1e-4, atol=1e-5)
        got = again.render()
        want = scene.render(textures=scene.textures.replace([textures["blue"]["diffuse"]]))
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, atol=1e-4)


def test_cli_fit_writes_mtl(tmp_path):
    path = _write(tmp_path)
    with jax.enable_x64(True):
        image = dl.load_scene(path).render()[0]
    dl.write_image(tmp_path / "target.exr", image)
    run = lambda *extra: subprocess.run(
        [str(Path(sys.executable).parent / "difflight"), "fit", str(path), "--target",
         str(tmp_path / "target.exr"), "-o", str(tmp_path / "result.json"), "--free",
         "red:diffuse", *extra], capture_output=True, text=True)
    bad = run("--mtl", str(tmp_path / "fit.txt"))
    assert bad.returncode != 0 and bad.stderr.count("\n") == 1
    assert "fit.txt: unsupported output format '.txt' (use one of .mtl)" in bad.stderr
    done = run("--mtl", str(tmp_path / "fit.mtl"))
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "fit.obj").is_file() and (tmp_path / "fit.blue.diffuse.png").is_file()
    red = dl.read_mtl(tmp_path / "fit.mtl")["red"]
    np.testing.assert_allclose(red.colors["diffuse"], [0.7, 0.2, 0.1], rtol=1e-6)


def test_groups_do_not_split_the_smooth_normals(tmp_path):
    """A curved strip whose middle quad is another group: the loader splits the vertices
    where groups meet, yet the normals there are those of the whole surface, with the
    object's own material as with per-MTL materials."""
    bent = STRIP_OBJ.replace("v 1 0 0\n", "v 1 0 0.3\n").replace("v 1 1 0\n", "v 1 1 0.3\n")
    # No UVs (a mesh with UVs has its normals welded anyway).
    bent = "\n".join(" ".join(c.split("/")[0] for c in line.split()) if line.startswith("f ")
                     else line for line in bent.splitlines() if not line.startswith("vt "))
    plain = "\n".join(line for line in bent.splitlines() if not line.startswith("usemtl"))
    (tmp_path / "plain.obj").write_text(plain + "\n")
    path = _write(tmp_path, obj=bent)
    for material in (None, "red"):
        data = json.loads(path.read_text())
        if material:
            data["objects"][0]["material"] = material
        # Every field stated, so nothing merges in from the MTL of the grouped file.
        grey = {"ambient": [0.2] * 3, "diffuse": [0.5] * 3, "specular": [0] * 3,
                "emission": [0] * 3, "shininess": 0}
        data["materials"] = {"red": grey, "blue": grey}
        path.write_text(json.dumps(data))
        data["objects"][0]["mesh"]["file"] = "plain.obj"
        data["objects"][0]["material"] = "red"
        (tmp_path / "plain.json").write_text(json.dumps(data))
        with jax.enable_x64(True):
            got = dl.load_scene(path).render()[0]
            want = dl.load_scene(tmp_path / "plain.json").render()[0]
        np.testing.assert_allclose(got, want, atol=1e-12)
