"""OBJ files read as they are written: per-corner `vn` normals (hard edges where they
differ), smoothing groups, parts (`o`, `g`), n-gons and negative indices; PLY normals; normals
placed with the mesh; scene materials merged field by field with the MTL's; the note on
Blender's `Ka 1 1 1`. Expected values come from the geometry and the lighting equation worked
out here, not from difflight."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
import trimesh
from helpers import BLENDER_CUBE_MTL, BLENDER_CUBE_OBJ, interior, ridge

import difflight as dl


CAMERA = {"eye": [3.0, 2.5, 4.0], "look_at": [0, 0, 0], "width": 72, "height": 64}
LIGHT = {"type": "directional", "direction": [-1.0, -2.0, -3.0]}


def _cube_scene(folder: Path, **extra) -> Path:
    (folder / "cube.obj").write_text(BLENDER_CUBE_OBJ)
    (folder / "cube materials.mtl").write_text(BLENDER_CUBE_MTL)
    scene = {"camera": CAMERA, "lights": [LIGHT],
             "objects": [{"mesh": {"file": "cube.obj"}, **extra.pop("object", {})}], **extra}
    (folder / "scene.json").write_text(json.dumps(scene))
    return folder / "scene.json"


def _load(path: Path) -> dl.Scene:
    with pytest.warns(dl.InputNote, match="Ka 1 1 1"), jax.enable_x64(True):
        return dl.load_scene(path)


def _lit(normal: np.ndarray) -> np.ndarray:
    """GL's colour of the cube's material (`Ka 1`, `Kd`, `Ks 0.5`, `Ns 160`) at a surface of
    `normal` under `LIGHT` (white), global ambient 0.2 and the infinite viewer."""
    to_light = -np.array(LIGHT["direction"]) / np.linalg.norm(LIGHT["direction"])
    view = np.array(CAMERA["eye"]) / np.linalg.norm(CAMERA["eye"])
    half = (to_light + view) / np.linalg.norm(to_light + view)
    n_l = normal @ to_light
    color = 0.2 * np.ones(3) + np.array([0.5, 0.3, 0.2]) * max(n_l, 0.0)
    return color + (0.5 * max(normal @ half, 0.0) ** 160 if n_l > 0 else 0.0)


@pytest.mark.parametrize("shading", ["phong", "gouraud", "flat"])
def test_blender_cube_has_hard_edges(tmp_path, shading):
    """Every interior pixel of each face is that face's colour, worked out from its normal
    (the cube's axes): no normal is welded across an edge."""
    scene = _load(_cube_scene(tmp_path, shading=shading))
    with jax.enable_x64(True):
        image, g = scene.render()[0], scene.gbuffers()[0]
    quad = np.where(g.mask, g.face // 2, -1)  # the file's six quads, two triangles each
    lines = [line for line in BLENDER_CUBE_OBJ.splitlines() if line.startswith("vn ")]
    seen = 0
    for q in range(6):
        inside = interior(quad == q)
        if inside.sum() < 20:
            continue  # a face turned away
        normal = np.array(lines[q].split()[1:], float)
        np.testing.assert_allclose(image[inside], np.broadcast_to(
            np.minimum(_lit(normal), 1.0), image[inside].shape), rtol=0, atol=1e-12)
        seen += 1
    assert seen == 3


def test_smooth_override_welds_the_cube(tmp_path):
    """`normals: smooth` ignores the file's normals and welds over the edges (the issue's
    blob); `flat` is the face normals, here the file's own."""
    smooth = _load(_cube_scene(tmp_path, object={"normals": "smooth"}))
    g = smooth.gbuffers()[0]
    corner = g.corner_normal[g.mask].reshape(-1, 3)
    np.testing.assert_allclose(np.abs(corner), 1 / np.sqrt(3), atol=1e-12)  # the diagonals
    flat = _load(_cube_scene(tmp_path, object={"normals": "flat"}))
    file = _load(_cube_scene(tmp_path))
    with jax.enable_x64(True):
        np.testing.assert_allclose(flat.render()[0], file.render()[0], atol=1e-12)


def test_smoothing_groups_meet_at_a_crease(tmp_path):
    """Two curved sides in smoothing groups 1 and 2, no `vn`: each side is smooth (its
    inner vertices carry the circle's radius) and the normal jumps at the crease, as worked
    out from the circles (`helpers.ridge`)."""
    text, positions, normals = ridge()
    (tmp_path / "ridge.obj").write_text(text)
    mesh, _, given = dl.load_mesh_groups(tmp_path / "ridge.obj")
    np.testing.assert_allclose(mesh.vertices[mesh.faces].reshape(-1, 3), positions, atol=1e-15)
    np.testing.assert_allclose(given[mesh.faces].reshape(-1, 3), normals, atol=1e-12)
    crease = np.flatnonzero(np.abs(mesh.vertices[:, 0]) < 1e-12)
    assert len(crease) == 4  # two file vertices, split by the groups
    # One group for both sides: the crease is smoothed over (its normal straight up).
    (tmp_path / "one.obj").write_text(text.replace("s 2", "s 1"))
    mesh, _, one = dl.load_mesh_groups(tmp_path / "one.obj")
    crease = np.abs(mesh.vertices[:, 0]) < 1e-12
    np.testing.assert_allclose(one[crease], np.broadcast_to([0, 0, 1], (2, 3)), atol=1e-12)


def test_a_uv_seam_stays_smooth_within_a_group(tmp_path):
    """Corners with other `vt` at one position are split vertices, yet one smoothing group
    welds their normals: the same as the file without UVs."""
    text, _, _ = ridge()
    faces = [line for line in text.splitlines() if line.startswith("f ")]
    # The first side's first three quads take one vt, the rest another: a seam between.
    seam = [" ".join(["f"] + [f"{c}/{1 if i < 3 else 2}" for c in f.split()[1:]])
            for i, f in enumerate(faces)]
    textured = text.replace("s 1", "vt 0 0\nvt 1 1\ns 1")
    for face, split in zip(faces, seam):
        textured = textured.replace(face + "\n", split + "\n")
    (tmp_path / "uv.obj").write_text(textured)
    (tmp_path / "plain.obj").write_text(text)
    uv, plain = (dl.load_mesh_groups(tmp_path / n) for n in ("uv.obj", "plain.obj"))
    assert len(uv.mesh.vertices) > len(plain.mesh.vertices)
    np.testing.assert_allclose(uv.normals[uv.mesh.faces], plain.normals[plain.mesh.faces],
                               atol=1e-15)


def test_negative_indices_give_the_same_mesh(tmp_path):
    """Every index written relative to the statements above it (-1 the last) reads as the
    positive one."""
    lines, counts, out = BLENDER_CUBE_OBJ.splitlines(), {"v": 0, "vt": 0, "vn": 0}, []
    for line in lines:
        word = line.split(" ", 1)[0]
        if word in counts:
            counts[word] += 1
        if word == "f":
            corners = []
            for corner in line.split()[1:]:
                v, t, n = (int(i) for i in corner.split("/"))
                corners.append(f"{v - counts['v'] - 1}/{t - counts['vt'] - 1}/"
                               f"{n - counts['vn'] - 1}")
            line = "f " + " ".join(corners)
        out.append(line)
    (tmp_path / "positive.obj").write_text(BLENDER_CUBE_OBJ)
    (tmp_path / "negative.obj").write_text("\n".join(out) + "\n")
    a, b = (dl.load_mesh_groups(tmp_path / f"{n}.obj") for n in ("positive", "negative"))
    assert "f -8/-14/-6" in (tmp_path / "negative.obj").read_text()
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
    np.testing.assert_array_equal(dl.mesh_uv(a.mesh), dl.mesh_uv(b.mesh))
    np.testing.assert_array_equal(a.normals, b.normals)


def test_ngons_are_fans_of_the_polygon(tmp_path):
    """A convex hexagon `f 1 2 3 4 5 6` is the fan from its first corner: the triangles GL
    draws of it as a polygon, covering its area once."""
    angles = np.radians(np.arange(6) * 60.0 + 10.0)
    lines = [f"v {np.cos(a):.17g} {np.sin(a):.17g} 0" for a in angles] + ["f 1 2 3 4 5 6"]
    (tmp_path / "hexagon.obj").write_text("\n".join(lines) + "\n")
    mesh = dl.load_mesh(tmp_path / "hexagon.obj")
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])
    assert mesh.area == pytest.approx(3 * np.sqrt(3) / 2, rel=1e-14)
    assert (mesh.face_normals[:, 2] > 0).all()


def test_parts_by_name(tmp_path):
    """`part` picks an `o` (or `g`) of the file: two objects from one file, each with its
    own material and placement; a name the file lacks is a one-line error naming them."""
    floor = ("g floor_group\no Floor\nv -3 -1 -3\nv 3 -1 -3\nv 3 -1 3\nv -3 -1 3\nvn 0 1 0\n"
             "f 12//7 11//7 10//7 9//7\n")
    (tmp_path / "cube.obj").write_text(BLENDER_CUBE_OBJ.replace("usemtl Material\n", "") + floor)
    cube = dl.load_mesh_groups(tmp_path / "cube.obj", part="Cube")
    floor = dl.load_mesh_groups(tmp_path / "cube.obj", part="Floor")
    group = dl.load_mesh_groups(tmp_path / "cube.obj", part="floor_group")
    assert (len(cube.mesh.faces), len(cube.mesh.vertices)) == (12, 24)
    assert (len(floor.mesh.faces), len(floor.mesh.vertices)) == (2, 4)
    np.testing.assert_array_equal(group.mesh.vertices, floor.mesh.vertices)
    np.testing.assert_array_equal(floor.normals, np.broadcast_to([0, 1, 0], (4, 3)))
    assert (floor.mesh.vertices[:, 1] == -1).all()
    scene = {"camera": CAMERA, "lights": [LIGHT],
             "materials": {"red": {"diffuse": [0.8, 0.1, 0.1]}, "grey": {}},
             "objects": [{"mesh": {"file": "cube.obj", "part": "Cube"}, "material": "red",
                          "scale": 0.5},
                         {"mesh": {"file": "cube.obj", "part": "Floor"}, "material": "grey"}]}
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    loaded = dl.load_scene(tmp_path / "scene.json")
    g = loaded.gbuffers()[0]
    assert set(np.unique(g.object[g.mask])) == {0, 1}
    scene["objects"][0]["mesh"]["part"] = "Cub"
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    with pytest.raises(dl.InputError) as e:
        dl.load_scene(tmp_path / "scene.json")
    text = str(e.value)
    assert "objects[0].mesh.part" in text and "no part named 'Cub'" in text, text
    assert "'Cube', 'floor_group', 'Floor'" in text and "\n" not in text
    sphere = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=1).export(sphere)
    with pytest.raises(dl.InputError, match="only OBJ files have named parts"):
        dl.load_mesh_groups(sphere, part="Cube")


@pytest.mark.parametrize("text, message", [
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "line 4: f: v index 4 is out of range"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -4 -2 -1\n", "line 4: f: v index -4 is out of range"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 0 2\n", "line 4: f: index 0"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "line 4: f: needs at least 3 corners"),
    ("v 0 0 0\nv 1 0 0\nvt 0 0\nv 0 1 0\nf 1/1 2/1 3\n", "line 5: f: corner '3' is not"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//2 2//1 3//1\n", "line 5: f: vn index 2"),
    ("v 0 0 0\nv 1 0 0 \\\n  \nv 0 1 x\nf 1 2 3\n", "line 4: v: 'x' is not a number"),
    ("v 0 0 0\nv 1 0 0\nv 0 1\nf 1 2 3\n", "line 3: v: needs at least 3 numbers"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\ns smooth\nf 1 2 3\n", "line 4: s: must be a smoothing"),
])
def test_bad_obj_lines_are_named(tmp_path, text, message):
    path = tmp_path / "bad.obj"
    path.write_text(text)
    with pytest.raises(dl.InputError) as e:
        dl.load_mesh(path)
    assert str(e.value).startswith(f"{path}: ") and message in str(e.value), str(e.value)
    assert "\n" not in str(e.value)


def test_ply_normals_are_used(tmp_path):
    """A flat sheet whose PLY normals all tilt: the G-buffer carries them, not the face's;
    `smooth` goes back to the computed ones."""
    tilt = np.array([0.0, 0.6, 0.8])
    header = ("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
              "property float z\nproperty float nx\nproperty float ny\nproperty float nz\n"
              "element face 2\nproperty list uchar int vertex_indices\nend_header\n")
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    body = "".join(f"{x} {y} 0 0 0.6 0.8\n" for x, y in corners) + "3 0 1 2\n3 0 2 3\n"
    (tmp_path / "sheet.ply").write_text(header + body)
    scene = {"camera": {"eye": [0, 0, 3], "look_at": [0, 0, 0], "width": 16, "height": 16},
             "materials": {"m": {}}, "lights": [LIGHT],
             "objects": [{"mesh": {"file": "sheet.ply"}, "material": "m"}]}
    g = dl.parse_scene(scene, folder=tmp_path).gbuffers()[0]
    assert g.mask.any()
    np.testing.assert_allclose(g.normal[g.mask], np.broadcast_to(tilt, (g.mask.sum(), 3)),
                               atol=1e-7)
    scene["objects"][0]["normals"] = "smooth"
    g = dl.parse_scene(scene, folder=tmp_path).gbuffers()[0]
    np.testing.assert_allclose(g.normal[g.mask], np.broadcast_to([0, 0, 1], (g.mask.sum(), 3)),
                               atol=1e-12)


@pytest.mark.parametrize("scale", [(1.0, 2.0, 0.5), (-1.0, 2.0, 0.5)])
def test_placed_normals_stay_perpendicular_and_outward(tmp_path, scale):
    """Under a non-uniform (and a mirroring) scale and a rotation, the cube's file normals
    stay perpendicular to its placed faces and point out of it, as the file said."""
    path = _cube_scene(tmp_path, object={"scale": list(scale), "rotate_deg": [30, 40, 50],
                                         "translate": [0.1, 0.2, 0.3]})
    obj = _load(path).objects[0]
    vertices = np.asarray(obj.mesh.vertices)
    for face in np.asarray(obj.mesh.faces):
        a, b, c = vertices[face]
        for n in obj.vertex_normals[face]:
            assert abs(n @ (b - a)) < 1e-12 and abs(n @ (c - a)) < 1e-12
            assert n @ (a - vertices.mean(axis=0)) > 0
            assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-15)


def test_written_obj_keeps_the_hard_edges(tmp_path):
    """`write_obj` of the cube writes the normals it shades with: loaded back, the render is
    the same."""
    scene = _load(_cube_scene(tmp_path, shading="gouraud"))
    out = dl.write_obj(tmp_path / "out.obj", scene, mtllib="cube materials.mtl")
    data = json.loads((tmp_path / "scene.json").read_text())
    data["objects"][0]["mesh"]["file"] = out.name
    (tmp_path / "again.json").write_text(json.dumps(data))
    again = _load(tmp_path / "again.json")
    with jax.enable_x64(True):
        np.testing.assert_allclose(again.render()[0], scene.render()[0], atol=1e-12)


JADE_MTL = "newmtl jade\nKd 0.1 0.5 0.3\nKs 0.5\nNs 422\n"


def test_scene_materials_merge_field_by_field_with_the_mtl(tmp_path):
    """The scene names jade's ambient only: the rest comes from the MTL (`Kd`, `Ks`, `Ns`);
    a name in no MTL takes GL's defaults for what it leaves out."""
    (tmp_path / "jade.mtl").write_text(JADE_MTL)
    (tmp_path / "tile.obj").write_text("mtllib jade.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\n"
                                       "usemtl jade\nf 1 2 3\nusemtl other\nf 1 3 2\n")
    scene = {"camera": CAMERA, "lights": [LIGHT],
             "materials": {"jade": {"ambient": [0.05, 0.05, 0.05]},
                           "other": {"diffuse": [0.4, 0.4, 0.4]}},
             "objects": [{"mesh": {"file": "tile.obj"}}]}
    with jax.enable_x64(True):
        loaded = dl.parse_scene(scene, folder=tmp_path)
    got = dict(zip(loaded.material_names, dl.unstack_materials(loaded.materials)))
    expected = {"jade": ([0.05] * 3, [0.1, 0.5, 0.3], [0.5] * 3, [0] * 3, 422.0),
                "other": ([0.2] * 3, [0.4] * 3, [0] * 3, [0] * 3, 0.0)}
    for name, values in expected.items():
        for field, value in zip(("ambient", "diffuse", "specular", "emission", "shininess"),
                                values):
            np.testing.assert_array_equal(np.asarray(getattr(got[name], field)), value,
                                          err_msg=f"{name}.{field}")


def test_blender_ambient_is_kept_with_a_note(tmp_path):
    """`Ka 1 1 1` stays ambient 1 (the file's value), with one note naming the MTL file
    and material; a scene that states the ambient hears nothing; the command line prints
    the note as one line."""
    path = _cube_scene(tmp_path)
    with pytest.warns(dl.InputNote) as notes, jax.enable_x64(True):
        scene = dl.load_scene(path)
    assert len(notes) == 1
    text = str(notes[0].message)
    assert "cube materials.mtl line 4 (newmtl Material)" in text
    assert "materials.Material.ambient" in text and "\n" not in text
    np.testing.assert_array_equal(np.asarray(scene.materials.ambient)[0], [1, 1, 1])
    quiet = _cube_scene(tmp_path, materials={"Material": {"ambient": [0, 0, 0]}})
    dl.load_scene(quiet)  # pytest's filterwarnings = error: no note here
    path = _cube_scene(tmp_path)
    run = subprocess.run([str(Path(sys.executable).parent / "difflight"), "render", str(path),
                          "-o", str(tmp_path / "out.exr")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stderr.count("difflight: note: ") == 1 and run.stderr.count("\n") == 1


@pytest.mark.parametrize("textured", [False, True])
def test_plain_obj_reads_as_trimesh_reads_it(tmp_path, textured):
    """An OBJ of triangles without `vn` or `s`: the corners, UVs and vertex count trimesh's
    own loader gives, and no file normals (the renderer computes them as before)."""
    from data_synth._meshes import obj_text

    sphere = trimesh.creation.icosphere(subdivisions=2)
    uv = sphere.vertices[:, :2] * 0.5 + 0.5 if textured else None
    (tmp_path / "ball.obj").write_text(obj_text(sphere.vertices, sphere.faces, uv=uv))
    ours = dl.load_mesh_groups(tmp_path / "ball.obj")
    theirs = trimesh.load(tmp_path / "ball.obj", process=False)
    assert ours.normals is None and ours.groups is None
    assert len(ours.mesh.vertices) == len(theirs.vertices)
    np.testing.assert_array_equal(ours.mesh.vertices[ours.mesh.faces],
                                  theirs.vertices[theirs.faces])
    if textured:
        np.testing.assert_array_equal(dl.mesh_uv(ours.mesh)[ours.mesh.faces],
                                      theirs.visual.uv[theirs.faces])


def test_transform_normals_by_hand():
    """The plane x + y = 0 scaled by (1, 2, 1) is 2x + y = 0: its normal (2, 1, 0)/sqrt(5);
    a uniform scale of 1e20 leaves normals as they were (turned with the rotation); zero
    rows stay zero."""
    np.testing.assert_allclose(dl.transform_normals(np.array([[1.0, 1.0, 0.0]]),
                                                    scale=(1, 2, 1)),
                               [[2 / np.sqrt(5), 1 / np.sqrt(5), 0]], atol=1e-15)
    placed = dl.transform_normals(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]), scale=1e20,
                                  rotate_deg=(90, 0, 0))
    np.testing.assert_allclose(placed, [[0, -1, 0], [0, 0, 0]], atol=1e-15)
