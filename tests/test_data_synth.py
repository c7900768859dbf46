"""data_synth: capture/noise statistics, seeds, presets, random scenes and dataset folders."""

import json

import equinox as eqx
import numpy as np
import pytest
import trimesh

import data_synth as ds
import difflight as dl
from data_synth import _meshes


SIZE = (48, 48)


def _srgb_encode(x):
    # Independent of difflight._color: IEC 61966-2-1.
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def _constant(value, shape=(512, 512, 3)):
    return np.full(shape, value, np.float32)


# --- Capture ------------------------------------------------------------------------------------


def test_default_capture_is_identity():
    image = np.random.default_rng(0).uniform(0.0, 3.0, (8, 9, 3))
    capture = ds.Capture()
    assert capture.noise_free and not capture.clipped
    out = capture.apply(image, seed=0)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, image.astype(np.float32))


@pytest.mark.parametrize(
    "kwargs",
    [dict(noise_sigma=-0.1), dict(photons=0.0), dict(exposure=0.0), dict(bits=12),
     dict(noise_sigma=float("nan"))],
)
def test_capture_rejects_bad_settings(kwargs):
    with pytest.raises(ValueError):
        ds.Capture(**kwargs)


def test_same_seed_same_noise_different_seed_different_noise():
    image = _constant(0.3, (32, 32, 3))
    capture = ds.Capture(noise_sigma=0.02, photons=300.0, bits=16)
    a, b = capture.apply(image, seed=1), capture.apply(image, seed=1)
    assert a.tobytes() == b.tobytes()
    assert not np.array_equal(a, capture.apply(image, seed=2))
    assert not np.array_equal(capture.apply(image, seed=(1, 0)), capture.apply(image, seed=(1, 1)))


def test_read_noise_sigma():
    sigma = 0.02
    out = ds.Capture(noise_sigma=sigma).apply(_constant(0.5), seed=3)
    assert abs(out.std() / sigma - 1.0) < 0.05
    assert abs(out.mean() - 0.5) < 5 * sigma / np.sqrt(out.size)


@pytest.mark.parametrize("level", [0.05, 0.2, 0.8])
def test_shot_noise_variance_law(level):
    photons = 500.0
    out = ds.Capture(photons=photons).apply(_constant(level), seed=4).astype(np.float64)
    assert abs(out.var() / (level / photons) - 1.0) < 0.05
    assert abs(out.mean() - level) < 5 * np.sqrt(level / photons / out.size)


def test_exposure_comes_before_noise_and_variances_add():
    level, photons, sigma, exposure = 0.2, 400.0, 0.01, 2.0
    capture = ds.Capture(photons=photons, noise_sigma=sigma, exposure=exposure)
    out = capture.apply(_constant(level), seed=5).astype(np.float64)
    # Poisson(p * e * x) / p has mean e * x and variance e * x / p; read noise adds sigma^2.
    assert abs(out.mean() - exposure * level) < 1e-3
    assert abs(out.var() / (exposure * level / photons + sigma**2) - 1.0) < 0.05


def test_clip():
    out = ds.Capture(noise_sigma=0.1, clip=True).apply(_constant(0.95, (64, 64, 3)), seed=6)
    assert out.min() >= 0.0 and out.max() == 1.0


@pytest.mark.parametrize("bits", [8, 16])
def test_quantization_error_bounds(bits):
    top = 2**bits - 1
    x = np.random.default_rng(7).uniform(0.0, 1.2, (64, 64, 3))
    out = ds.Capture(bits=bits).apply(x, seed=0)
    assert out.min() >= 0.0 and out.max() <= 1.0
    encoded = _srgb_encode(out)
    # Within half a level of the clipped input, in the encoded domain ...
    assert np.abs(encoded - _srgb_encode(x)).max() <= 0.5 / top + 1e-6
    # ... and on a level (float32 decode/encode round trip: well under 0.05 of a level).
    assert np.abs(encoded * top - np.rint(encoded * top)).max() < 0.05
    # In linear: the decoding curve's slope is at most 2.4 / 1.055 (at 1).
    assert np.abs(out - np.clip(x, 0, 1)).max() <= 2.4 / 1.055 * 0.5 / top + 1e-6


@pytest.mark.parametrize("bits", [8, 16])
def test_quantization_matches_an_integer_file(tmp_path, bits):
    x = np.random.default_rng(8).uniform(0.0, 1.0, (16, 16, 3)).astype(np.float32)
    dl.write_image(tmp_path / "q.png", x, bits=bits)
    stored = dl.read_image(tmp_path / "q.png").pixels
    np.testing.assert_allclose(ds.quantize_srgb(x, bits=bits), stored, rtol=0, atol=1e-6)


# --- Meshes -------------------------------------------------------------------------------------


@pytest.mark.parametrize("build", [_meshes.torus_knot, _meshes.blob])
def test_closed_meshes_are_watertight_and_outward(build):
    vertices, faces = build()
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0


def test_open_cylinder_faces_outward():
    vertices, faces = _meshes.open_cylinder(radius=0.8, height=1.8)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    radial = mesh.triangles_center * [1.0, 0.0, 1.0]
    assert np.all(np.einsum("ij,ij->i", mesh.face_normals, radial) > 0)


def test_uv_sphere_is_closed_outward_and_mapped():
    """The UV sphere: on the unit sphere, every face with an area and outward, `u` once
    around, `v` 1 at the north pole (+y) and 0 at the south; welded at the seam and poles
    it is watertight."""
    vertices, faces, uv = _meshes.uv_sphere(rings=8, segments=16)
    np.testing.assert_allclose(np.linalg.norm(vertices, axis=1), 1.0)
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    assert np.linalg.norm(normal, axis=1).min() > 1e-3
    assert np.all(np.einsum("ij,ij->i", normal, a + b + c) > 0)
    np.testing.assert_allclose(uv[:, 1], (vertices[:, 1] + 1.0) / 2.0, atol=0.2)
    assert uv[:, 0].min() == 0.0 and uv[:, 0].max() == 1.0
    welded = trimesh.Trimesh(vertices, faces)  # merges the repeated vertices
    assert welded.is_watertight and welded.volume > 0


# --- Presets ------------------------------------------------------------------------------------


def test_presets_listing():
    assert list(ds.PRESETS)[0] == "default"
    assert set(ds.PRESETS) >= {
        "default", "spot", "glossy", "saturated", "two_sided", "gouraud", "flat", "multi_light",
        "mesh_file",
    }
    assert all(isinstance(d, str) and d and "\n" not in d for d in ds.PRESETS.values())
    with pytest.raises(dl.InputError, match="did you mean 'default'"):
        ds.preset_scene("defualt")


def test_size_overrides_every_camera():
    scene = ds.preset_scene("two_sided", size=(40, 30))
    cameras = [scene["camera"]] + [v["camera"] for v in scene["views"]]
    assert len(cameras) == 3
    assert all((c["width"], c["height"]) == (40, 30) for c in cameras)
    assert ds.preset_scene("default")["camera"]["width"] == 256


def _lights(scene):
    views = scene.get("views", [{}])
    return [light for v in views for light in v.get("lights", scene.get("lights", []))]


def test_preset_contents():
    get = ds.preset_scene
    default = get("default")
    assert default["local_viewer"] and len(default["materials"]) == 2
    assert sorted(light["type"] for light in default["lights"]) == ["directional", "point", "point"]
    assert len({m["shininess"] for m in default["materials"].values()}) == 2
    for m in default["materials"].values():
        assert min(m["ambient"]) > 0 and min(m["diffuse"]) > 0 and min(m["specular"]) > 0
        assert m["emission"] == [0.0, 0.0, 0.0]
    spots = [light for light in _lights(get("spot")) if light["type"] == "spot"]
    assert spots and all(s["cutoff_deg"] < 90 and s["exponent"] > 0 for s in spots)
    shininess = [m["shininess"] for m in get("glossy")["materials"].values()]
    assert min(shininess) >= 500 and max(shininess) >= 5000
    two_sided = get("two_sided")
    assert two_sided["two_sided"] and len(two_sided["views"]) == 2
    assert "back_material" in two_sided["objects"][0]
    assert get("gouraud")["shading"] == "gouraud" and get("flat")["shading"] == "flat"
    multi = get("multi_light")
    assert len(multi["views"]) >= 3
    assert len({json.dumps(v["lights"]) for v in multi["views"]}) == len(multi["views"])
    assert len({tuple(v["global_ambient"]) for v in multi["views"]}) == len(multi["views"])
    assert all(max(m["emission"]) > 0 for m in multi["materials"].values())
    mesh_file = get("mesh_file")
    assert len(mesh_file["materials"]) == 3
    assert all("file" in o["mesh"] for o in mesh_file["objects"])
    assert set(ds.preset_files("mesh_file")) == {"knot.obj", "blob.obj"}
    assert ds.preset_capture("saturated") == ds.Capture(clip=True, bits=8)
    assert ds.preset_capture("default") == ds.Capture()


def _visible_materials(scene: dl.Scene) -> set[int]:
    seen = set()
    for view, g in zip(scene.views, scene.gbuffers()):
        assert g.mask.any()
        back = ~g.front_facing if view.model.two_sided else np.zeros_like(g.mask)
        index = np.where(back, g.back_material, g.material)
        seen |= set(np.unique(index[g.mask]).tolist())
    return seen


@pytest.mark.parametrize("name", list(ds.PRESETS))
def test_preset_dataset(tmp_path, name):
    out = ds.write_preset(name, tmp_path / name, size=SIZE)
    scene = dl.load_scene(out / "scene.json")
    assert _visible_materials(scene) == set(range(len(scene.material_names)))
    truth = json.loads((out / "truth.json").read_text())
    written = json.loads((out / "scene.json").read_text())
    assert truth["preset"] == name and truth["seed"] == 0
    assert set(truth["materials"]) == set(written["materials"])
    for material, fields in truth["materials"].items():
        for key, value in written["materials"][material].items():
            assert fields[key] == value, (material, key)
    capture = ds.preset_capture(name)
    assert truth["capture"] == capture.to_dict()
    # Rendering the written scene.json again reproduces the (noise-free) targets exactly.
    for i, (image, view) in enumerate(zip(scene.render(), scene.views)):
        assert view.target == out / f"view{i}.exr" and (out / f"view{i}.png").is_file()
        target = dl.read_image(view.target)
        assert not target.is_float or target.bits == 32
        np.testing.assert_array_equal(capture.apply(image, seed=(0, i)), target.pixels)
        assert json.loads(target.metadata["truth"]) == truth
        assert target.metadata["noise_sigma"] == "0.0"
        assert target.metadata["view"] == str(i)
    for mesh in ds.preset_files(name):
        assert (out / mesh).is_file()


def test_saturated_is_clipped_and_marked(tmp_path):
    out = ds.write_preset("saturated", tmp_path, size=SIZE)
    truth = json.loads((out / "truth.json").read_text())
    target = dl.read_image(out / "view0.exr")
    assert truth["clipped"] and truth["clip_level"] == 1.0 and truth["capture"]["bits"] == 8
    assert target.metadata["clip_level"] == "1.0" and target.metadata["bits"] == "8"
    assert target.pixels.max() == 1.0 and truth["views"][0]["clipped_pixels"] > 0
    levels = _srgb_encode(target.pixels) * 255
    assert np.abs(levels - np.rint(levels)).max() < 1e-3
    # Even a noisy capture keeps the preset's clipping.
    noisy = ds.preset_capture("saturated", capture=ds.Capture(noise_sigma=0.01, bits=16))
    assert noisy.clip and noisy.bits == 16


def test_same_seed_same_bytes(tmp_path):
    capture = ds.Capture(noise_sigma=0.02, photons=1000.0)
    # SIZE, as in test_preset_dataset: the same pixel count reuses JAX's compiled kernels.
    a = ds.write_preset("flat", tmp_path / "a", capture=capture, seed=7, size=SIZE)
    b = ds.write_preset("flat", tmp_path / "b", capture=capture, seed=7, size=SIZE)
    c = ds.write_preset("flat", tmp_path / "c", capture=capture, seed=8, size=SIZE)
    names = sorted(p.name for p in a.iterdir())
    assert names == ["scene.json", "truth.json", "view0.exr", "view0.png"]
    for name in ["scene.json", "truth.json", "view0.png"]:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    # OpenImageIO stamps each EXR with the time of writing (a `DateTime` header), so EXR bytes
    # can differ across seconds: compare the pixel bytes and our metadata instead.
    ea, eb = dl.read_image(a / "view0.exr"), dl.read_image(b / "view0.exr")
    assert ea.pixels.tobytes() == eb.pixels.tobytes() and ea.metadata == eb.metadata
    assert (a / "scene.json").read_bytes() == (c / "scene.json").read_bytes()
    pixels = lambda d: dl.read_image(d / "view0.exr").pixels
    assert not np.array_equal(pixels(a), pixels(c))
    clean = dl.load_scene(a / "scene.json").render()[0]
    assert 0.01 < np.std(pixels(a) - clean) < 0.05


def test_write_dataset_rejects_bad_arguments(tmp_path):
    scene = ds.preset_scene("default", size=(8, 8))
    with pytest.raises(ValueError, match="relative"):
        ds.write_dataset(scene, tmp_path, extra_files={"../escape.obj": ""})
    with pytest.raises(ValueError, match="seed"):
        ds.write_dataset(scene, tmp_path, seed=-1)


def _specular_pixels(scene: dl.Scene, threshold: float) -> list[int]:
    """Per material, the pixels where its specular term adds more than `threshold`."""
    g = scene.gbuffers()[0]
    full = scene.render()[0]
    flat = eqx.tree_at(lambda m: m.specular, scene.materials, 0 * scene.materials.specular)
    specular = (full - scene.render(flat)[0]).max(axis=-1)
    return [
        int(((specular > threshold) & g.mask & (g.material == k)).sum())
        for k in range(len(scene.material_names))
    ]


def test_glossy_highlights_cover_enough_pixels():
    scene = dl.parse_scene(ds.preset_scene("glossy"))
    assert min(_specular_pixels(scene, 0.05)) > 20


def test_default_highlights_of_both_materials_are_visible():
    # At 256x256 the counts are 1977 and 368 pixels; at SIZE about 1/28 of that.
    scene = dl.parse_scene(ds.preset_scene("default", size=SIZE))
    assert min(_specular_pixels(scene, 0.05)) > 5


# --- Random scenes ------------------------------------------------------------------------------


def test_random_scene_ranges_and_light_types():
    kinds = set()
    for seed in range(40):
        scene = ds.random_scene(seed=seed)
        assert scene == ds.random_scene(seed=seed)
        assert 1 <= len(scene["objects"]) <= 3
        types = [light["type"] for light in scene["lights"]]
        assert 1 <= len(types) <= 3 and len(set(types)) == len(types)
        kinds |= set(types)
        for m in scene["materials"].values():
            assert all(0 <= a <= 0.3 for a in m["ambient"])
            assert all(0.05 <= d <= 0.9 for d in m["diffuse"])
            assert all(0 <= s <= 1 for s in m["specular"])
            assert 5 <= m["shininess"] <= 2000 and m["emission"] == [0.0, 0.0, 0.0]
    assert kinds == {"directional", "point", "spot"}
    assert ds.random_scene(seed=0) != ds.random_scene(seed=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_scene_parses_and_covers(seed):
    scene = dl.parse_scene(ds.random_scene(seed=seed, size=SIZE))
    assert all(g.mask.any() for g in scene.gbuffers())


def test_write_random(tmp_path):
    # One scene: each distinct scene costs seconds of JAX compilation on CPU.
    assert ds.write_random(0, tmp_path, seed=5) == []
    paths = ds.write_random(1, tmp_path, seed=5, size=(32, 32))
    assert [p.name for p in paths] == ["scene_000"]
    assert len({ds.scene_seed(5, k) for k in range(100)} | {ds.scene_seed(6, 0)}) == 101
    for k, path in enumerate(paths):
        truth = json.loads((path / "truth.json").read_text())
        assert truth["random"] == {"seed": 5, "index": k, "scene_seed": ds.scene_seed(5, k),
                                   "textures": False}
        assert truth["seed"] == ds.scene_seed(5, k)
        written = json.loads((path / "scene.json").read_text())
        del written["views"]
        assert written == ds.random_scene(seed=ds.scene_seed(5, k), size=(32, 32))
        image = dl.load_scene(path / "scene.json").render()[0]
        np.testing.assert_array_equal(
            np.asarray(image, np.float32), dl.read_image(path / "view0.exr").pixels
        )


def test_write_random_with_textures(tmp_path):
    """`textures=True`: the same scene draws (lights, camera, places), the first object (and
    some others) a UV sphere under a textured diffuse colour, its texture beside the scene
    and in the truth; the target is the written scene's rendering."""
    (path,) = ds.write_random(1, tmp_path, seed=5, size=(32, 32), textures=True)
    plain = ds.random_scene(seed=ds.scene_seed(5, 0), size=(32, 32))
    written = json.loads((path / "scene.json").read_text())
    assert written["lights"] == plain["lights"] and written["camera"] == plain["camera"]
    assert [o["translate"] for o in written["objects"]] == [
        o["translate"] for o in plain["objects"]]
    first = written["objects"][0]
    assert first["mesh"] == {"file": "sphere.obj"}
    assert written["materials"][first["material"]]["diffuse"] == {
        "texture": f"{first['material']}_diffuse.exr"}
    truth = json.loads((path / "truth.json").read_text())
    assert truth["random"]["textures"] is True
    scene = dl.load_scene(path / "scene.json")
    assert len(scene.textures) >= 1 and scene.textures.get(0, "diffuse").shape == (4, 8)
    textures = ds.load_truth_textures([path / "view0.exr"])
    np.testing.assert_array_equal(textures[first["material"]]["diffuse"],
                                  scene.textures.get(0, "diffuse").texels)
    image = scene.render()[0]
    np.testing.assert_array_equal(np.asarray(image, np.float32),
                                  dl.read_image(path / "view0.exr").pixels)
