"""`difflight render SCENE -o OUT`: the images it writes, and how it fails on bad input."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import dataset

import difflight as dl
from fitting._cli import main


EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
SCRIPT = Path(sys.executable).parent / "difflight"


def _scene_data():
    return {
        "camera": {"eye": [0, 0, 6], "look_at": [0, 0, 0], "fov_y_deg": 40, "width": 20,
                   "height": 16},
        "objects": [
            {"mesh": {"primitive": "icosphere", "subdivisions": 2}, "translate": [-1.2, 0, 0],
             "material": "red"},
            {"mesh": {"file": "meshes/wave.obj"}, "scale": 0.5, "translate": [0, -1.2, 0],
             "material": "green"},
        ],
        "materials": {
            "red": {"diffuse": [0.7, 0.2, 0.2], "specular": [0.5, 0.5, 0.5], "shininess": 40},
            "green": {"diffuse": [0.1, 0.6, 0.3]},
        },
        "lights": [
            {"type": "directional", "direction": [-1, -1, -1]},
            {"type": "point", "position": [3, 3, 3], "attenuation": [1, 0, 0.02],
             "diffuse": [1, 0.9, 0.8]},
            {"type": "spot", "position": [0, 4, 2], "direction": [0, -1, -0.5],
             "cutoff_deg": 30, "exponent": 8, "specular": [1, 1, 1]},
        ],
        "local_viewer": True,
        "background": [0.05, 0.05, 0.1],
    }


def _write_scene(folder: Path, data, name="scene.json") -> Path:
    """The scene file, with the example's wave mesh copied beside it (relative path)."""
    (folder / "meshes").mkdir(exist_ok=True)
    shutil.copy(EXAMPLES / "meshes" / "wave.obj", folder / "meshes" / "wave.obj")
    path = folder / name
    path.write_text(json.dumps(data))
    return path


def _srgb(x):
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


# ---------------------------------------------------------------- images written


def test_render_writes_exr(tmp_path, capsys):
    scene = _write_scene(tmp_path, _scene_data())
    out = tmp_path / "out.exr"
    assert main(["render", str(scene), "-o", str(out)]) == 0
    assert capsys.readouterr().out == f"wrote {out}\n"
    expected = dl.load_scene(scene).render()[0]
    image = dl.read_image(out, size=(20, 16))
    assert image.pixels.shape == (16, 20, 3)
    assert np.allclose(image.pixels, expected, rtol=1e-6, atol=1e-7)
    assert image.pixels.max() > 0.3 and np.allclose(image.pixels[0, 0], [0.05, 0.05, 0.1])
    assert sorted(os.listdir(tmp_path)) == ["meshes", "out.exr", "scene.json"]


def test_render_writes_png(tmp_path):
    scene = _write_scene(tmp_path, _scene_data())
    out = tmp_path / "out.png"
    assert main(["render", str(scene), "-o", str(out)]) == 0
    expected = dl.load_scene(scene).render()[0]
    stored = _srgb(dl.read_image(out).pixels)
    # 8-bit sRGB of the clamped linear image, to within rounding.
    assert stored.shape == (16, 20, 3)
    assert np.abs(stored - _srgb(expected)).max() <= 0.5 / 255 + 1e-4
    assert sorted(os.listdir(tmp_path)) == ["meshes", "out.png", "scene.json"]


def test_render_overwrites_an_existing_output(tmp_path):
    scene = _write_scene(tmp_path, _scene_data())
    out = tmp_path / "out.exr"
    out.write_bytes(b"old")
    assert main(["render", str(scene), "-o", str(out)]) == 0
    assert dl.read_image(out).pixels.shape == (16, 20, 3)


def test_render_writes_one_image_per_view(tmp_path, capsys):
    data = _scene_data()
    data["views"] = [
        {"target": "view0.exr"},
        {"camera": {"eye": [0, 3, 5], "look_at": [0, -0.5, 0], "width": 12, "height": 10},
         "lights": [{"type": "point", "position": [0, 5, 5]}], "global_ambient": [0, 0, 0]},
    ]
    scene = _write_scene(tmp_path, data)
    out = tmp_path / "out.exr"
    assert main(["render", str(scene), "-o", str(out)]) == 0
    paths = [tmp_path / "out_0.exr", tmp_path / "out_1.exr"]
    assert capsys.readouterr().out == "".join(f"wrote {p}\n" for p in paths)
    assert not out.exists()
    assert not (tmp_path / "view0.exr").exists()  # a target is an input, never written
    expected = dl.load_scene(scene).render()
    for path, image, size in zip(paths, expected, [(20, 16), (12, 10)]):
        pixels = dl.read_image(path, size=size).pixels
        assert np.allclose(pixels, image, rtol=1e-6, atol=1e-7)
    assert not np.allclose(expected[0][:10, :12], expected[1])


def _two_target_views(data):
    data["views"] = [
        {"target": "targets/front.exr"},
        {"camera": {"eye": [0, 3, 5], "look_at": [0, -0.5, 0], "width": 12, "height": 10},
         "target": "targets/top.png"},
    ]
    return data


def test_render_without_output_writes_each_views_target(tmp_path, capsys):
    scene = _write_scene(tmp_path, _two_target_views(_scene_data()))
    assert main(["render", str(scene)]) == 0
    paths = [tmp_path / "targets" / "front.exr", tmp_path / "targets" / "top.png"]
    assert capsys.readouterr().out == "".join(f"wrote {p}\n" for p in paths)
    expected = dl.load_scene(scene).render()
    assert np.allclose(dl.read_image(paths[0]).pixels, expected[0], rtol=1e-6, atol=1e-7)
    png = dl.read_image(paths[1]).pixels
    assert np.abs(png - np.clip(expected[1], 0, 1)).max() < 0.02  # 8-bit sRGB steps
    # render -> fit: the fit reads the files it wrote without being told where they are
    assert main(["fit", str(scene), "-o", str(tmp_path / "result.json"), "--free",
                 "diffuse", "--max-steps", "3"]) in (0, 1)
    assert json.loads((tmp_path / "result.json").read_text())["materials"]


def test_render_to_a_folder_writes_the_targets_names_there(tmp_path, capsys):
    scene = _write_scene(tmp_path, _two_target_views(_scene_data()))
    out = tmp_path / "elsewhere"
    out.mkdir()
    assert main(["render", str(scene), "-o", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["front.exr", "top.png"]
    assert not (tmp_path / "targets").exists()


@pytest.mark.parametrize("views, message", [
    ([{"target": "a.exr"}, {}], "views[1] names no 'target' to render to"),
    (None, "the scene names no 'target' to render to"),
    ([{"target": "a.exr"}, {"target": "a.exr"}], "views[0] and views[1] would both be "
                                                 "written to"),
    ([{"target": "photo.jpg"}], "views[0].target: cannot render to '.jpg'"),
])
def test_render_to_targets_refuses_what_it_cannot_write(tmp_path, capsys, views, message):
    data = _scene_data()
    if views is not None:
        data["views"] = views
    scene = _write_scene(tmp_path, data)
    assert main(["render", str(scene)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err


# ---------------------------------------------------------------- errors


def _mutated(change):
    data = _scene_data()
    change(data)
    return data


_BAD_SCENES = {
    "bad JSON": ('{"camera": {"eye": [0, 0, 6]', ["invalid JSON"]),
    "missing mesh": (
        _mutated(lambda d: d["objects"][1]["mesh"].update(file="meshes/nope.obj")),
        ["objects[1].mesh.file", "nope.obj"],
    ),
    "negative shininess": (
        _mutated(lambda d: d["materials"]["red"].update(shininess=-3)),
        ["materials.red.shininess"],
    ),
    "cutoff 120": (
        _mutated(lambda d: d["lights"][2].update(cutoff_deg=120)), ["lights[2].cutoff_deg"]
    ),
    "unknown field": (_mutated(lambda d: d.update(lihgts=[])), ["'lihgts'", "'lights'"]),
    "unknown camera field": (
        _mutated(lambda d: d["camera"].update(fov=30)), ["camera", "'fov'"]
    ),
}


def _check_failure(capsys, rc, names):
    out, err = capsys.readouterr()
    assert rc == 2
    assert out == ""
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith("difflight: error: ") and "Traceback" not in err
    for name in names:
        assert name in err, (name, err)


@pytest.mark.parametrize("existing", [False, True])
@pytest.mark.parametrize("case", list(_BAD_SCENES))
def test_bad_scene_exits_2_with_one_line_and_no_output(tmp_path, capsys, case, existing):
    data, fragments = _BAD_SCENES[case]
    scene = _write_scene(tmp_path, {})
    scene.write_text(data if isinstance(data, str) else json.dumps(data))
    out = tmp_path / "out.exr"
    if existing:
        out.write_bytes(b"old image")
    rc = main(["render", str(scene), "-o", str(out)])
    _check_failure(capsys, rc, [str(scene), *fragments])
    if existing:
        assert out.read_bytes() == b"old image"
    else:
        assert not out.exists()
    assert sorted(os.listdir(tmp_path)) == sorted(["meshes", "scene.json"] + ["out.exr"] * existing)


def test_bad_scene_with_views_writes_no_view_image(tmp_path, capsys):
    data = _scene_data()
    data["views"] = [{}, {"lights": [{"type": "spot", "position": [0, 0, 5],
                                      "direction": [0, 0, -1], "cutoff_deg": 120}]}]
    scene = _write_scene(tmp_path, data)
    rc = main(["render", str(scene), "-o", str(tmp_path / "out.exr")])
    _check_failure(capsys, rc, [str(scene), "views[1].lights[0].cutoff_deg"])
    assert sorted(os.listdir(tmp_path)) == ["meshes", "scene.json"]


def test_missing_scene_file(tmp_path, capsys):
    scene = tmp_path / "nope.json"
    rc = main(["render", str(scene), "-o", str(tmp_path / "out.exr")])
    _check_failure(capsys, rc, [str(scene)])
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("name", ["out.jpg", "missing_folder/out.exr"])
def test_bad_output_path(tmp_path, capsys, name):
    scene = _write_scene(tmp_path, _scene_data())
    out = tmp_path / name
    rc = main(["render", str(scene), "-o", str(out)])
    _check_failure(capsys, rc, [str(out)])
    assert sorted(os.listdir(tmp_path)) == ["meshes", "scene.json"]


def test_material_color_given_as_a_number_exits_2(tmp_path, capsys):
    # BUG (difflight/_scene.py `_material`): `list(0.5)` raises TypeError, which `main` does not
    # catch, so the command line prints a traceback instead of one line.
    data = _scene_data()
    data["materials"]["green"]["diffuse"] = 0.5
    scene = _write_scene(tmp_path, data)
    rc = main(["render", str(scene), "-o", str(tmp_path / "out.exr")])
    _check_failure(capsys, rc, [str(scene), "materials.green.diffuse"])


# ---------------------------------------------------------------- the installed console script


def test_console_script_bad_scene(tmp_path):
    assert SCRIPT.exists(), SCRIPT
    data = _scene_data()
    data["lights"][2]["cutoff_deg"] = 120
    scene = _write_scene(tmp_path, data)
    out = tmp_path / "out.png"
    result = subprocess.run(
        [str(SCRIPT), "render", str(scene), "-o", str(out)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    assert result.stderr.count("\n") == 1 and str(scene) in result.stderr
    assert "lights[2].cutoff_deg" in result.stderr
    assert result.stdout == ""
    assert not out.exists()


@pytest.mark.slow
def test_console_script_demo(tmp_path):
    """`difflight demo` (what `make demo` runs): synthesizes the default preset, fits it from
    the neutral start, and writes its report; every parameter comes back to 1e-5."""
    out = tmp_path / "demo"
    result = subprocess.run([str(SCRIPT), "demo", "--out", str(out)],
                            capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    for name in ("result.json", "fit.png", "fit.exr", "convergence.png"):
        assert (out / name).stat().st_size > 0, name
    report = json.loads((out / "result.json").read_text())
    assert report["converged"] and not report["undetermined"]
    worst = re.search(r"worst relative error (\S+) ", result.stdout)
    assert worst and float(worst.group(1)) <= 1e-5, result.stdout[-500:]


@pytest.mark.slow
def test_console_script_fit_fills_and_reuses_the_compilation_cache(tmp_path):
    """`difflight fit` keeps its compiled and traced programs in `$DIFFLIGHT_CACHE` (default:
    on); a second process reads them back, adds few, and gets the same answer. Its result carries
    the seconds of every stage, the process's own included."""
    folder = dataset("default", (24, 24))
    cache = tmp_path / "cache"
    env = dict(os.environ, DIFFLIGHT_CACHE=str(cache))
    runs = []
    for i in range(2):
        out = tmp_path / f"result{i}.json"
        done = subprocess.run([str(SCRIPT), "fit", str(folder / "scene.json"), "-o", str(out),
                               "--verbose"], capture_output=True, text=True, timeout=600,
                              cwd=tmp_path, env=env)
        assert done.returncode == 0, done.stderr[-2000:]
        assert "seconds: import" in done.stdout
        runs.append((json.loads(out.read_text()), len(list(cache.rglob("*"))),
                     sorted((cache / "programs").glob("*.bin"))))
    (first, entries_first, programs_first), (second, entries_second, programs_second) = runs
    assert entries_first > 5  # the cache was on and filled
    assert entries_second - entries_first < entries_first / 4  # and mostly reused
    # Traced programs too (the solve's not: --verbose's progress callback has no name
    # across processes), all of them loaded by the second run.
    assert len(programs_first) >= 4 and programs_second == programs_first
    assert first["materials"] == second["materials"]
    # --verbose records the steps: their parameters are a stage of their own.
    assert list(first["timings"]) == ["import", "staging", "geometry", "multistart", "compile",
                                      "solve", "history", "analysis", "total"]
    assert all(v >= 0 for v in first["timings"].values())
