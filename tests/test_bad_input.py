"""Bad input everywhere a user can give it: one line naming the file and field, exit status 2,
and nothing written or overwritten.

Every case runs through the command line (`difflight render SCENE -o out.exr` and
`difflight fit SCENE --target T -o out.json`, in process through `fitting._cli.main`), with and
without a pre-existing output file. Output is captured at the file-descriptor level (`capfd`),
so messages that C libraries print straight to stderr count too. "Nothing written" is checked
as a byte-for-byte snapshot of the whole folder before and after.

A few API-level checks follow: the same mistakes given to `fitting.fit`, `difflight.Material`,
the lights and `difflight.Camera` raise `difflight.InputError`.
"""

import json
import os
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

import difflight as dl
import fitting
from fitting._cli import main


WIDTH, HEIGHT = 12, 10
QUAD_OBJ = "v -0.6 -0.6 0\nv 0.6 -0.6 0\nv 0.6 0.6 0\nv -0.6 0.6 0\nf 1 2 3\nf 1 3 4\n"
ROOT = os.geteuid() == 0 if hasattr(os, "geteuid") else False


def _scene_data() -> dict:
    """A tiny valid scene: a primitive and a mesh file, two materials, one light of each type."""
    return {
        "version": 1,
        "camera": {"eye": [0, 0, 6], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov_y_deg": 40,
                   "width": WIDTH, "height": HEIGHT},
        "objects": [
            {"mesh": {"primitive": "icosphere", "subdivisions": 1}, "translate": [-0.9, 0, 0],
             "material": "red"},
            {"mesh": {"file": "meshes/quad.obj"}, "translate": [0.9, 0, 0], "material": "green"},
        ],
        "materials": {
            "red": {"diffuse": [0.7, 0.2, 0.2], "specular": [0.5, 0.5, 0.5], "shininess": 40},
            "green": {"diffuse": [0.1, 0.6, 0.3]},
        },
        "lights": [
            {"type": "directional", "direction": [-1, -1, -1]},
            {"type": "point", "position": [3, 3, 3], "attenuation": [1, 0, 0.02]},
            {"type": "spot", "position": [0, 4, 2], "direction": [0, -1, -0.5],
             "cutoff_deg": 30, "exponent": 8},
        ],
        "global_ambient": [0.2, 0.2, 0.2],
    }


def _write_image_channels(path: Path, channels: tuple[str, ...], value=0.5, size=(WIDTH, HEIGHT)):
    """An EXR with any channel names (write_image only writes RGB and RGBA)."""
    width, height = size
    spec = oiio.ImageSpec(width, height, len(channels), oiio.FLOAT)
    spec.channelnames = channels
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), spec)
    assert out.write_image(np.full((height, width, len(channels)), value, np.float32))
    assert out.close()


@pytest.fixture
def folder(tmp_path) -> Path:
    """A folder with the valid scene, its mesh and a valid target (constant 0.5)."""
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "quad.obj").write_text(QUAD_OBJ)
    (tmp_path / "scene.json").write_text(json.dumps(_scene_data()))
    dl.write_image(tmp_path / "target.exr", np.full((HEIGHT, WIDTH, 3), 0.5, np.float32))
    return tmp_path


def _snapshot(folder: Path) -> dict:
    return {
        str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else "<dir>")
        for p in sorted(folder.rglob("*"))
    }


def _argv(command: str, folder: Path, scene: Path, targets=None, extra=()) -> list[str]:
    if command == "render":
        return ["render", str(scene), "-o", str(folder / "out.exr"), *extra]
    targets = [folder / "target.exr"] if targets is None else targets
    target_args = ["--target", *map(str, targets)] if targets else []
    return ["fit", str(scene), *target_args, "-o", str(folder / "out.json"), *extra]


def _run_and_check(capfd, folder: Path, argv: list[str], fragments, *, existing: bool):
    """Run the CLI; assert exit 2, one stderr line holding every fragment, an empty stdout, and
    a folder unchanged byte for byte (a pre-existing output file included)."""
    if existing:
        (folder / "out.exr").write_bytes(b"old image")
        (folder / "out.json").write_text('{"old": true}\n')
    capfd.readouterr()
    before = _snapshot(folder)
    rc = main(argv)
    out, err = capfd.readouterr()
    assert rc == 2, (rc, err)
    assert out == "", out
    assert err.startswith("difflight: error: "), err
    assert err.endswith("\n") and err.count("\n") == 1, f"not one line: {err!r}"
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    assert _snapshot(folder) == before, "the folder changed"


# ------------------------------------------------------------------ scene files


def _set(path: str, value):
    """A mutation setting `data[...path...] = value` (dotted path, `[i]` list indices)."""

    def change(data, folder):
        keys = path.replace("[", ".").replace("]", "").split(".")
        node = data
        for key in keys[:-1]:
            node = node[int(key)] if key.isdigit() else node[key]
        last = keys[-1]
        node[int(last) if last.isdigit() else last] = value

    return change


def _mesh_file(name: str, text: str | None):
    """A mutation pointing object 1 at `meshes/NAME` holding `text` (None: not created,
    "<dir>": a folder)."""

    def change(data, folder):
        path = folder / "meshes" / name
        if text == "<dir>":
            path.mkdir()
        elif text is not None:
            path.write_text(text)
        data["objects"][1]["mesh"]["file"] = f"meshes/{name}"

    return change


_UP_PARALLEL = {"eye": [0, 0, 6], "look_at": [0, 0, 0], "up": [0, 0, 1], "width": WIDTH,
                "height": HEIGHT}
SCENE_CASES = {
    # name: (mutation, fragments of the message besides the scene file's path)
    "negative material colour": (_set("materials.red.diffuse", [-0.1, 0.2, 0.2]),
                                 ["materials.red.diffuse[0]", ">= 0"]),
    "negative emission": (_set("materials.green.emission", [0, -1, 0]),
                          ["materials.green.emission[1]"]),
    "negative light colour": (_set("lights[1].diffuse", [1, -0.5, 1]), ["lights[1].diffuse[1]"]),
    "negative global ambient": (_set("global_ambient", [-0.1, 0, 0]), ["global_ambient[0]"]),
    "negative background": (_set("background", [0, 0, -1]), ["background[2]"]),
    "negative shininess": (_set("materials.red.shininess", -3), ["materials.red.shininess"]),
    "NaN shininess": (_set("materials.red.shininess", float("nan")),
                      ["materials.red.shininess", "finite"]),
    "huge shininess": (_set("materials.red.shininess", 10**400), ["materials.red.shininess"]),
    "cutoff -5": (_set("lights[2].cutoff_deg", -5), ["lights[2].cutoff_deg"]),
    "cutoff 90.5": (_set("lights[2].cutoff_deg", 90.5), ["lights[2].cutoff_deg"]),
    "cutoff 120": (_set("lights[2].cutoff_deg", 120), ["lights[2].cutoff_deg"]),
    "cutoff 179.9": (_set("lights[2].cutoff_deg", 179.9), ["lights[2].cutoff_deg"]),
    "cutoff 181": (_set("lights[2].cutoff_deg", 181), ["lights[2].cutoff_deg"]),
    "negative spot exponent": (_set("lights[2].exponent", -1), ["lights[2].exponent"]),
    "negative attenuation": (_set("lights[1].attenuation", [1, -0.1, 0]),
                             ["lights[1].attenuation[1]"]),
    "zero attenuation": (_set("lights[1].attenuation", [0, 0, 0]), ["lights[1].attenuation"]),
    "zero directional direction": (_set("lights[0].direction", [0, 0, 0]),
                                   ["lights[0].direction", "non-zero"]),
    "zero spot direction": (_set("lights[2].direction", [0, 0, 0]), ["lights[2].direction"]),
    "up parallel to view": (_set("camera.up", [0, 0, 1]), ["camera", "up", "parallel"]),
    "up anti-parallel to view": (_set("camera.up", [0, 0, -2]), ["camera", "up", "parallel"]),
    "zero up": (_set("camera.up", [0, 0, 0]), ["camera.up", "non-zero"]),
    "eye at look_at": (_set("camera.look_at", [0, 0, 6]), ["camera"]),
    "view camera up parallel": (_set("views", [{"camera": _UP_PARALLEL}]),
                                ["views[0].camera", "parallel"]),
    "unknown top-level field": (_set("lihgts", []), ["'lihgts'", "'lights'"]),
    "misspelled camera field": (_set("camera.fov_y", 30), ["camera", "'fov_y'", "'fov_y_deg'"]),
    "misspelled material field": (_set("materials.red.shinyness", 5),
                                  ["materials.red", "'shinyness'", "'shininess'"]),
    "misspelled light field": (_set("lights[1].atenuation", [1, 0, 0]),
                               ["lights[1]", "'atenuation'", "'attenuation'"]),
    "misspelled object field": (_set("objects[0].materail", "red"),
                                ["objects[0]", "'materail'", "'material'"]),
    "misspelled primitive keyword": (_set("objects[0].mesh.subdivison", 1),
                                     ["objects[0].mesh", "'subdivison'", "'subdivisions'"]),
    "misspelled light type": (_set("lights[0].type", "directonal"),
                              ["lights[0].type", "'directional'"]),
    "misspelled material name": (_set("objects[0].material", "rde"),
                                 ["objects[0].material", "'red'"]),
    "misspelled view field": (_set("views", [{"targte": "t.exr"}]), ["views[0]", "'targte'"]),
    "missing mesh file": (_mesh_file("nope.obj", None),
                          ["objects[1].mesh.file", "nope.obj", "no such mesh file"]),
    "empty mesh file": (_mesh_file("empty.obj", ""),
                        ["objects[1].mesh.file", "empty.obj", "no triangle faces"]),
    "NaN vertex in mesh": (_mesh_file("nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n"),
                           ["objects[1].mesh.file", "nan.obj", "NaN"]),
    "mesh without faces": (_mesh_file("verts.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"),
                           ["objects[1].mesh.file", "verts.obj", "no triangle faces"]),
    "mesh is a folder": (_mesh_file("folder.obj", "<dir>"),
                         ["objects[1].mesh.file", "folder.obj", "directory"]),
    "unsupported mesh format": (_mesh_file("quad.fbx", QUAD_OBJ),
                                ["objects[1].mesh.file", "quad.fbx", "unsupported mesh format"]),
}


@pytest.mark.parametrize("existing", [False, True], ids=["fresh", "existing-output"])
@pytest.mark.parametrize("command", ["render", "fit"])
@pytest.mark.parametrize("case", list(SCENE_CASES))
def test_bad_scene_field(capfd, folder, case, command, existing):
    """Each bad scene field: exit 2, one line naming the scene file and the field, no output."""
    change, fragments = SCENE_CASES[case]
    data = _scene_data()
    change(data, folder)
    scene = folder / "scene.json"
    scene.write_text(json.dumps(data))
    _run_and_check(capfd, folder, _argv(command, folder, scene), [str(scene), *fragments],
                   existing=existing)


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
def test_number_beyond_float32_in_scene(capfd, folder):
    """A material colour of 1e39 (finite in float64, inf in float32): exit 2 naming the field."""
    data = _scene_data()
    data["materials"]["red"]["diffuse"] = [0.5, 1e39, 0.5]
    scene = folder / "scene.json"
    scene.write_text(json.dumps(data))
    _run_and_check(capfd, folder, _argv("render", folder, scene),
                   [str(scene), "materials.red.diffuse[1]"], existing=False)


@pytest.mark.parametrize("existing", [False, True], ids=["fresh", "existing-output"])
@pytest.mark.parametrize("command", ["render", "fit"])
@pytest.mark.parametrize("text,fragments", [
    ('{"camera": {"eye": [0, 0, 6]', ["invalid JSON"]),
    ("", ["invalid JSON"]),
    ("[1, 2, 3]", ["scene", "must be an object"]),
    (None, ["no such scene file"]),
], ids=["truncated JSON", "zero-byte scene", "not an object", "missing scene"])
def test_bad_scene_file(capfd, folder, command, existing, text, fragments):
    """An unparsable, empty, non-object or missing scene file: exit 2, one line, no output."""
    scene = folder / "bad.json"
    if text is not None:
        scene.write_text(text)
    _run_and_check(capfd, folder, _argv(command, folder, scene), [str(scene), *fragments],
                   existing=existing)


# ------------------------------------------------------------------ target images


def _target(kind: str, folder: Path) -> Path:
    """Write a bad target of `kind` into `folder` and return its path."""
    good = np.full((HEIGHT, WIDTH, 3), 0.5, np.float32)
    if kind == "missing":
        return folder / "nope.exr"
    if kind == "zero-byte":
        (folder / "empty.exr").write_bytes(b"")
        return folder / "empty.exr"
    if kind in ("truncated exr", "truncated png"):
        ext = kind[-3:]
        full = folder / f"full.{ext}"
        dl.write_image(full, np.random.default_rng(0).random((HEIGHT, WIDTH, 3), np.float32))
        data = full.read_bytes()
        full.unlink()
        (folder / f"cut.{ext}").write_bytes(data[: len(data) * 3 // 4])
        return folder / f"cut.{ext}"
    if kind == "not an image":
        (folder / "garbage.exr").write_bytes(b"this is not an image file\n" * 20)
        return folder / "garbage.exr"
    if kind == "a folder":
        (folder / "dir.exr").mkdir()
        return folder / "dir.exr"
    if kind == "unreadable":
        path = folder / "locked.exr"
        dl.write_image(path, good)
        path.chmod(0)
        return path
    if kind == "unsupported extension":
        (folder / "target.bmp").write_bytes(b"\xff\xd8\xff")
        return folder / "target.bmp"
    if kind == "wrong size":
        dl.write_image(folder / "small.exr", np.full((8, 8, 3), 0.5, np.float32))
        return folder / "small.exr"
    if kind in ("2 channels", "5 channels"):
        names = ("R", "G") if kind == "2 channels" else ("R", "G", "B", "A", "Z")
        _write_image_channels(folder / "channels.exr", names)
        return folder / "channels.exr"
    if kind in ("NaN pixel", "inf pixel"):
        bad = good.copy()
        bad[3, 4, 1] = np.nan if kind == "NaN pixel" else np.inf
        dl.write_image(folder / "nonfinite.exr", bad)
        return folder / "nonfinite.exr"
    if kind == "all black":
        dl.write_image(folder / "black.exr", np.zeros((HEIGHT, WIDTH, 3), np.float32))
        return folder / "black.exr"
    raise AssertionError(kind)


TARGET_CASES = {
    "missing": ["nope.exr", "no such file"],
    "zero-byte": ["empty.exr", "empty"],
    "truncated exr": ["cut.exr", "truncated or corrupt"],
    "truncated png": ["cut.png", "truncated or corrupt"],
    "not an image": ["garbage.exr", "not a readable image"],
    "a folder": ["dir.exr", "directory"],
    "unreadable": ["locked.exr", "cannot open"],
    "unsupported extension": ["target.bmp", "unsupported image extension"],
    "wrong size": ["small.exr", "8x8", f"{WIDTH}x{HEIGHT}"],
    "2 channels": ["channels.exr", "2 channels"],
    "5 channels": ["channels.exr", "5 channels"],
    "NaN pixel": ["nonfinite.exr", "NaN or inf"],
    "inf pixel": ["nonfinite.exr", "NaN or inf"],
    "all black": ["black.exr", "black"],
}


def _target_param(kind):
    marks = []
    if kind == "unreadable":
        marks.append(pytest.mark.skipif(ROOT, reason="root reads a file of mode 000"))
    return pytest.param(kind, marks=marks, id=kind)


@pytest.mark.parametrize("existing", [False, True], ids=["fresh", "existing-output"])
@pytest.mark.parametrize("kind", [_target_param(k) for k in TARGET_CASES])
def test_bad_target_image(capfd, folder, kind, existing):
    """Each bad `--target`: exit 2, one line naming the image file and the problem, and no
    `out.json` written (or a pre-existing one left as it was)."""
    target = _target(kind, folder)
    argv = _argv("fit", folder, folder / "scene.json", targets=[target])
    _run_and_check(capfd, folder, argv, TARGET_CASES[kind], existing=existing)


@pytest.mark.parametrize("existing", [False, True], ids=["fresh", "existing-output"])
def test_target_in_scene_file_missing(capfd, folder, existing):
    """A `views[0].target` that does not exist (no `--target`): the line names that file."""
    data = _scene_data()
    data["views"] = [{"target": "gone.exr"}]
    scene = folder / "scene.json"
    scene.write_text(json.dumps(data))
    argv = _argv("fit", folder, scene, targets=[])
    _run_and_check(capfd, folder, argv, [str(folder / "gone.exr"), "no such file"],
                   existing=existing)


@pytest.mark.parametrize("existing", [False, True], ids=["fresh", "existing-output"])
def test_no_target_anywhere(capfd, folder, existing):
    """A view with no `target` and no `--target`: the line names the scene file and view."""
    scene = folder / "scene.json"
    argv = _argv("fit", folder, scene, targets=[])
    _run_and_check(capfd, folder, argv, [str(scene), "views[0]", "target"], existing=existing)


@pytest.mark.parametrize("existing", [False, True], ids=["fresh", "existing-output"])
def test_target_count_mismatch(capfd, folder, existing):
    """Two `--target`s for a one-view scene: the line names `--target` and the scene file."""
    scene = folder / "scene.json"
    argv = _argv("fit", folder, scene, targets=[folder / "target.exr"] * 2)
    _run_and_check(capfd, folder, argv, ["--target", str(scene), "2 target(s)"],
                   existing=existing)


@pytest.mark.parametrize("existing", [False, True], ids=["fresh", "existing-output"])
def test_target_with_no_covered_pixel(capfd, folder, existing):
    """A camera that sees no object: exit 2, one line naming the scene file and the view."""
    data = _scene_data()
    data["camera"]["look_at"] = [0, 0, 12]  # looking away from every object
    scene = folder / "scene.json"
    scene.write_text(json.dumps(data))
    _run_and_check(capfd, folder, _argv("fit", folder, scene),
                   [str(scene), "views[0]", "no pixel"], existing=existing)


# ------------------------------------------------------------------ fit options


OPTION_CASES = {
    "missing output folder": (["-o", "{folder}/missing/out.json"], ["out.json", "does not exist"]),
    "unknown free field": (["--free", "diffuse,shinyness"], ["free", "'shinyness'"]),
    "unknown solver": (["--solver", "newton"], ["solver", "'newton'"]),
    "zero atol": (["--atol", "0"], ["atol"]),
    "negative rtol": (["--rtol", "-1"], ["rtol"]),
    "bad plot extension": (["--plot", "{folder}/plot.exr"], ["plot.exr", "unsupported"]),
    "varpro solver with joint method": (["--solver", "varpro", "--method", "joint"],
                                        ["--solver varpro", "--method joint"]),
}


def _option_param(name):
    """Options argparse accepts but `fit` must check itself (a regression of a fixed bug)."""
    return pytest.param(name, id=name)


OPTION_CASES_UNCHECKED = {
    "negative max steps": (["--max-steps", "-1"], ["max"]),
    "negative noise sigma": (["--noise-sigma", "-1"], ["noise"]),
    "NaN noise sigma": (["--noise-sigma", "nan"], ["noise"]),
    "NaN rtol": (["--rtol", "nan"], ["rtol"]),
}


def _check_option(capfd, folder, extra, fragments, existing):
    extra = [x.format(folder=folder) for x in extra]
    argv = _argv("fit", folder, folder / "scene.json")
    if "-o" in extra:
        argv = argv[:-2]
    _run_and_check(capfd, folder, argv + extra, fragments, existing=existing)


@pytest.mark.parametrize("existing", [False, True], ids=["fresh", "existing-output"])
@pytest.mark.parametrize("case", list(OPTION_CASES))
def test_bad_fit_option(capfd, folder, case, existing):
    """A bad `difflight fit` option: exit 2, one line naming the option, no output file."""
    _check_option(capfd, folder, *OPTION_CASES[case], existing)


@pytest.mark.parametrize("case", [_option_param(name) for name in OPTION_CASES_UNCHECKED])
def test_unchecked_fit_option(capfd, folder, case):
    """Options outside their range (steps < 1, noise sigma < 0 or NaN, NaN tolerance): exit 2,
    one line naming the option, no output file."""
    _check_option(capfd, folder, *OPTION_CASES_UNCHECKED[case], False)


@pytest.mark.parametrize("existing", [False, True], ids=["fresh", "existing-output"])
@pytest.mark.parametrize("name", ["out.jpg", "missing/out.exr"])
def test_bad_render_output(capfd, folder, name, existing):
    """`difflight render -o` with an unsupported format or a missing folder: exit 2, no file."""
    argv = ["render", str(folder / "scene.json"), "-o", str(folder / name)]
    _run_and_check(capfd, folder, argv, [name.split("/")[-1]], existing=existing)


def test_unparsable_option_exits_2_and_writes_nothing(capfd, folder):
    """argparse's own errors (`--max-steps two`) also exit 2 without a traceback or output."""
    before = _snapshot(folder)
    with pytest.raises(SystemExit) as exit_info:
        main(_argv("fit", folder, folder / "scene.json", extra=["--max-steps", "two"]))
    assert exit_info.value.code == 2
    err = capfd.readouterr().err
    assert "Traceback" not in err and "--max-steps" in err
    assert _snapshot(folder) == before


# ------------------------------------------------------------------ the library API


@pytest.fixture
def scene(folder):
    return dl.load_scene(folder / "scene.json")


@pytest.mark.parametrize("target,fragments", [
    (np.full((HEIGHT, WIDTH, 4), 0.5), ["(H, W, 3)"]),
    (np.full((HEIGHT, WIDTH), 0.5), ["(H, W, 3)"]),
    (np.full((HEIGHT + 1, WIDTH, 3), 0.5), [f"{WIDTH}x{HEIGHT + 1}", f"{WIDTH}x{HEIGHT}"]),
    (np.where(np.arange(3) == 1, np.nan, np.full((HEIGHT, WIDTH, 3), 0.5)), ["NaN or inf"]),
    (np.full((HEIGHT, WIDTH, 3), np.inf), ["NaN or inf"]),
    (np.zeros((HEIGHT, WIDTH, 3)), ["black"]),
], ids=["4 channels", "2-D", "wrong size", "NaN", "inf", "all black"])
def test_fit_rejects_bad_target_arrays(scene, target, fragments):
    """`fitting.fit` with a bad target array raises a one-line `InputError` before any solve."""
    with pytest.raises(dl.InputError) as info:
        fitting.fit(scene, [target])
    message = str(info.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)


@pytest.mark.parametrize("make", [
    lambda: dl.Material(shininess=-1.0),
    lambda: dl.Material(shininess=float("nan")),
    lambda: dl.Material(diffuse=(0.5, float("inf"), 0.5)),
    lambda: dl.SpotLight(position=(0, 0, 1), direction=(0, 0, -1), cutoff_deg=120.0),
    lambda: dl.SpotLight(position=(0, 0, 1), direction=(0, 0, -1), cutoff_deg=-1.0),
    lambda: dl.SpotLight(position=(0, 0, 1), direction=(0, 0, 0)),
    lambda: dl.SpotLight(position=(0, 0, 1), direction=(0, 0, -1), exponent=-1.0),
    lambda: dl.PointLight(position=(0, 0, 1), attenuation=(1.0, -0.1, 0.0)),
    lambda: dl.PointLight(position=(0, 0, 1), attenuation=(0.0, 0.0, 0.0)),
    lambda: dl.DirectionalLight(direction=(0.0, 0.0, 0.0)),
    lambda: dl.Camera(eye=(0, 0, 5), look_at=(0, 0, 0), up=(0, 0, 1)),
    lambda: dl.Camera(eye=(0, 0, 5), look_at=(0, 0, 5)),
    lambda: dl.Camera(up=(0, 0, 0)),
], ids=["shininess<0", "shininess NaN", "colour inf", "cutoff 120", "cutoff -1",
        "zero spot direction", "exponent<0", "attenuation<0", "attenuation 0",
        "zero direction", "up parallel", "eye at look_at", "zero up"])
def test_constructors_reject_bad_values(make):
    """The API's own checks: each bad value raises a one-line `InputError`."""
    with pytest.raises(dl.InputError) as info:
        make()
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("make", [
    lambda: dl.Material(diffuse=(-0.1, 0.5, 0.5)),
    lambda: dl.DirectionalLight(direction=(0, 0, -1), diffuse=(1.0, -1.0, 1.0)),
], ids=["material", "light"])
def test_constructors_reject_negative_colors(make):
    """A negative material or light colour raises `InputError`, as it does in a scene file."""
    with pytest.raises(dl.InputError):
        make()
