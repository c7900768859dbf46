"""Hostile input: what an input will need is estimated before anything large is allocated,
and what cannot fit ends in one line and exit 2 with nothing written. The command-line cases
run in a subprocess under an address-space limit (`ulimit -v`), so a regression fails the
test instead of taking the machine down; just under each limit works, just over is refused."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
import trimesh
from helpers import dataset, problem

import data_synth
import difflight as dl
import fitting
from difflight._limits import (
    BYTES_PER_FACE,
    BYTES_PER_VERTEX,
    RENDER_BYTES_PER_PIXEL,
    json_depth_error,
    primitive_faces,
)
from fitting._problem import build_problem
from fitting._texels import BYTES_PER_TEXEL, textured_free


SCRIPT = Path(sys.executable).parent / "difflight"
ADDRESS_SPACE_KB = 6_000_000  # jax maps ~1 GB at start; a regression would need far more
MATERIALS = {"clay": {"diffuse": [0.5, 0.4, 0.3]}}


def _scene(folder: Path, *, width=32, height=32, mesh=None, name="scene.json") -> Path:
    data = {"camera": {"eye": [0, 0, 4], "look_at": [0, 0, 0], "width": width,
                       "height": height},
            "objects": [{"mesh": mesh or {"primitive": "icosphere", "subdivisions": 2},
                         "material": "clay"}],
            "materials": MATERIALS, "lights": [{"type": "directional", "direction": [0, 0, -1]}]}
    path = folder / name
    path.write_text(json.dumps(data))
    return path


def _cli(tmp_path: Path, *args) -> tuple[int, str]:
    """Run `difflight ARGS` under the address-space limit: `(exit status, stderr)`."""
    command = " ".join(f"'{a}'" for a in (SCRIPT, *args))
    done = subprocess.run(["bash", "-c", f"ulimit -v {ADDRESS_SPACE_KB}; exec {command}"],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path,
                          env={"PATH": "/usr/bin:/bin", "DIFFLIGHT_CACHE": "off",
                               "HOME": str(tmp_path)})
    return done.returncode, done.stderr


def _refused(tmp_path, *args, says: str, output: str = "out.exr"):
    code, stderr = _cli(tmp_path, *args)
    assert code == 2, stderr[-2000:]
    assert len(stderr.strip().splitlines()) == 1 and says in stderr, stderr
    assert "Traceback" not in stderr
    assert not (tmp_path / output).exists()
    return stderr


@pytest.mark.slow
def test_a_huge_frame_is_refused_before_allocation(tmp_path):
    _refused(tmp_path, "render", _scene(tmp_path, width=200000, height=200000), "-o",
             "out.exr", says="camera: a 200000x200000 frame needs about 11.6 TiB")


@pytest.mark.slow
def test_frame_just_under_the_limit_renders_just_over_is_refused(tmp_path):
    limit = 2**20 * 8  # 8 MiB: the mesh takes ~0.2 MiB, a frame 320 bytes per pixel
    under = _scene(tmp_path, width=150, height=150, name="under.json")  # 6.9 MiB
    over = _scene(tmp_path, width=170, height=170, name="over.json")  # 8.8 MiB
    code, stderr = _cli(tmp_path, "render", under, "-o", "under.exr", "--max-memory", "8M")
    assert code == 0 and (tmp_path / "under.exr").exists(), stderr
    assert 150 * 150 * RENDER_BYTES_PER_PIXEL < limit < 170 * 170 * RENDER_BYTES_PER_PIXEL
    _refused(tmp_path, "render", over, "-o", "out.exr", "--max-memory", "8M",
             says="over the memory limit of 8 MiB")


@pytest.mark.slow
def test_a_huge_tessellation_is_refused_before_trimesh_builds_it(tmp_path):
    scene = _scene(tmp_path, mesh={"primitive": "icosphere", "subdivisions": 12})
    _refused(tmp_path, "render", scene, "-o", "out.exr",
             says="primitive 'icosphere' {'subdivisions': 12} (335,544,320 faces)")
    # Neighbours: 20,480 faces fit in 16 MiB, 81,920 do not.
    per_face = BYTES_PER_FACE + BYTES_PER_VERTEX
    assert 20480 * per_face < 16 * 2**20 < 81920 * per_face
    code, stderr = _cli(tmp_path, "render", _scene(
        tmp_path, mesh={"primitive": "icosphere", "subdivisions": 5}, name="five.json"),
        "-o", "five.exr", "--max-memory", "16M")
    assert code == 0, stderr
    _refused(tmp_path, "render", _scene(
        tmp_path, mesh={"primitive": "icosphere", "subdivisions": 6}, name="six.json"),
        "-o", "out.exr", "--max-memory", "16M", says="(81,920 faces)")


@pytest.mark.slow
def test_deeply_nested_json_is_refused_without_recursion(tmp_path):
    (tmp_path / "deep.json").write_text("[" * 100000 + "]" * 100000)
    _refused(tmp_path, "render", "deep.json", "-o", "out.exr",
             says="deep.json: invalid scene file: nested deeper than 64 levels")


def test_absurd_counts_are_refused_in_one_line(tmp_path):
    scene = _scene(tmp_path, mesh={"primitive": "uv_sphere", "count": [1e300, 1e300]})
    with pytest.raises(dl.InputError, match="faces\\) needs about .* TiB"):
        dl.load_scene(scene)


def test_json_depth_scan():
    assert json_depth_error("[" * 64 + "]" * 64) is None
    assert "deeper than 64" in json_depth_error("{\"a\":" * 65 + "1" + "}" * 65)
    assert json_depth_error(json.dumps({"name": "[" * 500})) is None  # inside a string
    assert json_depth_error(json.dumps({"name": "\\\"[[[" * 100})) is None  # escaped quotes


@pytest.mark.slow
def test_lying_mesh_headers_are_refused_before_reading(tmp_path):
    (tmp_path / "liar.ply").write_text(
        "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\n"
        "property float y\nproperty float z\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n")
    _refused(tmp_path, "render", _scene(tmp_path, mesh={"file": "liar.ply"}), "-o", "out.exr",
             says="liar.ply: header claims 4,000,000,000 vertices and 1 faces, more than")
    (tmp_path / "liar.off").write_text("OFF\n3 900000000 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    _refused(tmp_path, "render", _scene(tmp_path, mesh={"file": "liar.off"}, name="off.json"),
             "-o", "out.exr", says="liar.off: header claims 3 vertices and 900,000,000 faces")


def test_honest_mesh_files_load_and_count_against_the_limit(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=3)
    for ext in ("ply", "off", "stl", "obj"):
        mesh.export(tmp_path / f"ball.{ext}")
        budget = dl.limits.Budget("1G")
        loaded = dl.load_mesh(tmp_path / f"ball.{ext}", budget=budget)
        assert len(loaded.faces) == 1280
        # The estimate covers what is loaded (and for a text format, its parsing).
        assert budget.total >= 1280 * BYTES_PER_FACE
        with pytest.raises(dl.InputError, match=f"ball.{ext}: .* over the memory limit"):
            dl.load_mesh(tmp_path / f"ball.{ext}", budget=dl.limits.Budget(budget.total // 2))


@pytest.mark.parametrize("name,params", [
    ("icosphere", {}), ("icosphere", {"subdivisions": 0}), ("icosphere", {"subdivisions": 5}),
    ("uv_sphere", {}), ("uv_sphere", {"count": [5, 7]}), ("uv_sphere", {"count": [64, 3]}),
    ("capsule", {}), ("capsule", {"count": [6, 9]}),
    ("torus", {"major_radius": 1, "minor_radius": 0.3}),
    ("torus", {"major_radius": 1, "minor_radius": 0.3, "major_sections": 7,
               "minor_sections": 5}),
    ("cylinder", {"radius": 1, "height": 1}),
    ("cylinder", {"radius": 1, "height": 1, "sections": 7}),
    ("box", {}),
])
def test_face_count_from_keywords_bounds_trimesh(name, params):
    built = len(getattr(trimesh.creation, name)(**params).faces)
    assert built <= primitive_faces(name, params) <= 1.5 * built


@pytest.mark.slow
def test_synth_refuses_a_huge_size(tmp_path):
    _refused(tmp_path, "synth", "--preset", "default", "--out", "data", "--size", "200000",
             "200000", says="200000x200000 frame", output="data")


def test_fit_and_fit_many_count_the_staged_problem(tmp_path):
    scene, targets, _, _ = problem("default", (24, 24))
    covered = int(np.count_nonzero(scene.gbuffers()[0].mask))
    need = covered * (1024 + 512 * len(scene.views[0].lights))
    with pytest.raises(dl.InputError, match=f"fitting {covered:,} covered pixels under 3 "
                       "lights needs about .* over the memory limit"):
        fitting.fit(scene, targets, max_memory=need - 1)
    assert fitting.fit(scene, targets, max_memory=need + 1, method="joint",
                       max_steps=2).iterations == 2
    # fit_many counts the whole batch against one limit: two scenes need twice as much.
    folder = dataset("default", (24, 24))
    scenes = [data_synth.neutral_scene(folder / "scene.json") for _ in range(2)]
    with pytest.raises(dl.InputError, match="with the rest of the input"):
        fitting.fit_many(scenes, max_memory=int(1.5 * need), max_steps=1)


def test_a_textured_fit_counts_its_free_texels():
    """A free texture is counted against the fit's limit on top of its pixels (10 kB a
    texel: a 4096^2 one would take some 170 GB), refused in one line naming the field."""
    folder = dataset("textured", (40, 40))
    scene = data_synth.neutral_scene(folder / "scene.json")
    with jax.enable_x64(True):
        targets = [np.asarray(t) for t in dl.load_scene(folder / "scene.json").render()]
    pixels = dl.limits.Budget("1T")
    build_problem(scene, targets, free=textured_free(scene, fitting.DEFAULT_FREE),
                  budget=pixels)
    texels = 40 * 40 * BYTES_PER_TEXEL
    with pytest.raises(dl.InputError, match=r"scene: materials.print.diffuse: fitting a "
                       r"40x40 texture \(1,600 texels\) needs about 15.6 MiB .* over the memory "
                       "limit"):
        fitting.fit(scene, targets, max_memory=pixels.total + texels // 2)
    # The 5x5 specular texture's 250 kB fit beside it.
    fitting.fit(scene, targets, max_memory=pixels.total + texels + 26 * BYTES_PER_TEXEL,
                max_steps=1)


def test_an_image_is_checked_from_its_header(tmp_path):
    dl.write_image(tmp_path / "t.exr", np.zeros((64, 80, 3), np.float32))
    assert dl.read_image(tmp_path / "t.exr", max_memory="1M").pixels.shape == (64, 80, 3)
    with pytest.raises(dl.InputError, match=r"t.exr: a 80x64 image of 3 channels needs"):
        dl.read_image(tmp_path / "t.exr", max_memory="100K")


@pytest.mark.parametrize("text,expected", [
    ("8G", 8 * 2**30), ("512M", 512 * 2**20), ("1.5gb", int(1.5 * 2**30)), ("64KiB", 65536),
    (12345, 12345), ("100", 100),
])
def test_sizes(text, expected):
    assert dl.limits.parse_size(text) == expected


@pytest.mark.parametrize("bad", ["lots", "-1G", "0", "1e3G", True])
def test_bad_sizes_name_the_option(bad):
    with pytest.raises(dl.InputError, match="max_memory"):
        dl.limits.parse_size(bad)


def test_the_environment_sets_the_default_limit(monkeypatch):
    monkeypatch.setenv(dl.limits.MAX_MEMORY_ENV, "3G")
    assert dl.limits.memory_limit() == 3 * 2**30
    assert dl.limits.memory_limit("1G") == 2**30
    monkeypatch.setenv(dl.limits.MAX_MEMORY_ENV, "nonsense")
    with pytest.raises(dl.InputError, match=dl.limits.MAX_MEMORY_ENV):
        dl.limits.memory_limit()


@pytest.mark.slow
def test_legitimate_large_work_passes_the_checks(tmp_path):
    """A 4096² frame (measured: 5.1 GB at its peak) and a 1.3M-face mesh (0.9 GB) fit in 8
    and 2 GB."""
    dl.load_scene(_scene(tmp_path, width=4096, height=4096), max_memory="8G")
    scene = dl.load_scene(_scene(tmp_path, mesh={"primitive": "icosphere", "subdivisions": 8},
                                 name="fine.json"), max_memory="2G")
    assert len(scene.objects[0].mesh.faces) == 20 * 4**8
