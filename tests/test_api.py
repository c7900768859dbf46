"""The public API of the three packages (as dm_pix's `api_test.py`): every public name is
documented, options come keyword-only after the data arguments, and every callable runs once
on tiny inputs. A new public name fails here until it has a smoke call below."""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import trimesh
from helpers import dataset

import data_synth
import difflight as dl
import fitting


PACKAGES = (dl, dl.staging, dl.limits, fitting, data_synth)
# Data arguments that have a default (a default target, no truth to compare with): everything
# else with a default is an option, and options are keyword only.
DATA_WITH_DEFAULT = {"fit": {"targets"}, "fit_many": {"targets"},
                     "parameter_table": {"truth"}, "memory_limit": {"max_memory"}}


def _public(package):
    for name in sorted(vars(package)):
        obj = getattr(package, name)
        if name.startswith("_") or inspect.ismodule(obj):
            continue
        yield name, obj


ALL = [(p.__name__, name, obj) for p in PACKAGES for name, obj in _public(p)]
CALLABLES = [(p, n, o) for p, n, o in ALL if callable(o)]


@pytest.mark.parametrize("package,name,obj", CALLABLES, ids=[f"{p}.{n}" for p, n, _ in CALLABLES])
def test_public_callable_is_documented(package, name, obj):
    doc = inspect.getdoc(obj) or ""
    assert len(doc.split()) >= 4, f"{package}.{name} has no real docstring"


@pytest.mark.parametrize("package,name,obj", CALLABLES, ids=[f"{p}.{n}" for p, n, _ in CALLABLES])
def test_options_are_keyword_only(package, name, obj):
    if inspect.isclass(obj):  # dataclass and equinox fields are data, in declared order
        return
    for param in inspect.signature(obj).parameters.values():
        if param.default is not param.empty and param.kind == param.POSITIONAL_OR_KEYWORD:
            assert param.name in DATA_WITH_DEFAULT.get(name, ()), (
                f"{package}.{name}({param.name}=...) should be keyword only")


@pytest.fixture(scope="module")
def world():
    """Tiny inputs shared by the smoke calls: an 8x8 sphere, its fragments, staged terms, a
    16x16 dataset and its staged problem."""
    with jax.enable_x64(True):
        camera = dl.Camera(width=8, height=8)
        gbuffer = dl.sphere_gbuffer(camera)
        material = dl.Material(specular=(0.5, 0.5, 0.5), shininess=20.0)
        materials = dl.stack_materials([material])
        lights = (dl.DirectionalLight(direction=(-1.0, -1.0, -1.0)),)
        model = dl.LightingModel()
        frags = dl.staging.fragments(gbuffer, camera, model)
        terms = dl.staging.stage(frags.samples, lights, model)
        colors = dl.staging.light_colors(lights, jnp.float64)
        folder = dataset("default", (16, 16))
        scene = data_synth.neutral_scene(folder / "scene.json")
        targets = [dl.read_image(v.target) for v in scene.views]
        problem = fitting.build_problem(scene, targets)
    result = fitting.fit(scene, targets, max_steps=3)
    return dict(camera=camera, gbuffer=gbuffer, material=material, materials=materials,
                lights=lights, model=model, frags=frags, terms=terms, colors=colors,
                folder=folder, scene=scene, targets=targets, problem=problem, result=result)


def _fit_result(w):
    """The world's fit (run once), for the smoke calls that take a result."""
    return w["result"]


def _tmp(w, name):
    return w["tmp"] / name


def _mtl_file(w):
    path = _tmp(w, "a.mtl")
    path.write_text("newmtl a\nKd 0.5 0.5 0.5\nNs 5\n")
    return path


def _box_file(w):
    path = _tmp(w, "box.obj")
    trimesh.creation.box().export(path)
    return path


def _glb_file(w):
    path = _tmp(w, "box.glb")
    trimesh.creation.box().export(path)
    return path


SMOKE = {
    # difflight: data types
    "dl.AbstractLight": lambda w: isinstance(w["lights"][0], dl.AbstractLight),
    "dl.Camera": lambda w: dl.Camera(width=4, height=3).width == 4,
    "dl.DirectionalLight": lambda w: dl.DirectionalLight(direction=(0.0, 0.0, -1.0)),
    "dl.PointLight": lambda w: dl.PointLight(position=(0.0, 0.0, 3.0)),
    "dl.SpotLight": lambda w: dl.SpotLight(position=(0.0, 0.0, 3.0), direction=(0.0, 0.0, -1.0)),
    "dl.Material": lambda w: dl.Material(),
    "dl.LightingModel": lambda w: dl.LightingModel(two_sided=True),
    "dl.GBuffer": lambda w: dl.GBuffer(**{f: getattr(w["gbuffer"], f)
                                          for f in w["gbuffer"].__dataclass_fields__}),
    "dl.Samples": lambda w: dl.Samples(**{f: getattr(w["frags"].samples, f) for f in (
        "position", "normal", "view", "front_facing", "material", "back_material")}),
    "dl.staging.Fragments": lambda w: dl.staging.Fragments(w["frags"].samples, w["frags"].weights,
                                           w["frags"].pixel_index, w["frags"].shape),
    "dl.staging.LightTerms": lambda w: isinstance(w["terms"], dl.staging.LightTerms),
    "dl.Image": lambda w: isinstance(w["targets"][0], dl.Image),
    "dl.InputError": lambda w: issubclass(dl.InputError, ValueError),
    "dl.InputNote": lambda w: issubclass(dl.InputNote, UserWarning),
    "dl.RasterObject": lambda w: dl.RasterObject(trimesh.creation.box(), material=0),
    "dl.Scene": lambda w: isinstance(w["scene"], dl.Scene),
    "dl.SceneObject": lambda w: isinstance(w["scene"].objects[0], dl.SceneObject),
    "dl.View": lambda w: isinstance(w["scene"].views[0], dl.View),
    "dl.Texture": lambda w: dl.Texture(np.ones((2, 3, 3))).shape == (2, 3),
    "dl.MaterialTextures": lambda w: len(dl.MaterialTextures(
        (dl.Texture(np.ones((2, 2, 3))),), (0,), ("diffuse",))) == 1,
    # difflight: functions
    "dl.apply_exposure": lambda w: dl.apply_exposure(jnp.ones(3), 1.0),
    "dl.staging.blend": lambda w: dl.staging.blend(w["frags"],
                                                   jnp.ones((w["frags"].weights.size, 3))),
    "dl.clamp_unit": lambda w: dl.clamp_unit(jnp.ones(3)),
    "dl.staging.combine": lambda w: dl.staging.combine(w["terms"], w["materials"], w["colors"],
                                       jnp.full(3, 0.2)),
    "dl.face_normals": lambda w: dl.face_normals(np.eye(3), np.array([[0, 1, 2]])),
    "dl.staging.fragments": lambda w: dl.staging.fragments(w["gbuffer"], w["camera"], w["model"]),
    "dl.implicit_normal": lambda w: dl.implicit_normal(lambda p: jnp.sum(p * p),
                                                       np.ones((2, 3))),
    "dl.staging.incoming_light": lambda w: dl.staging.incoming_light(w["terms"], w["colors"],
                                                                     jnp.full(3, 0.2)),
    "dl.staging.incoming_specular": lambda w: dl.staging.incoming_specular(
        w["terms"], jnp.full(w["terms"].material.shape, 10.0), w["colors"][2]),
    "dl.staging.light_colors": lambda w: dl.staging.light_colors(w["lights"], jnp.float64),
    "dl.load_mesh": lambda w: dl.load_mesh(_box_file(w)),
    "dl.mesh_uv": lambda w: dl.mesh_uv(trimesh.creation.box()) is None,
    "dl.load_mesh_groups": lambda w: dl.load_mesh_groups(_box_file(w)).groups is None,
    "dl.LoadedMesh": lambda w: dl.LoadedMesh(trimesh.creation.box(), None, None).normals is None,
    "dl.MeshGroups": lambda w: dl.MeshGroups(("", "a"), np.ones(2, int), ()).names[1] == "a",
    "dl.read_gltf": lambda w: len(dl.read_gltf(_glb_file(w)).primitives) == 1,
    "dl.GltfScene": lambda w: isinstance(dl.read_gltf(_glb_file(w)), dl.GltfScene),
    "dl.read_mtl": lambda w: dl.read_mtl(_mtl_file(w))["a"].shininess == 5.0,
    "dl.MtlMaterial": lambda w: isinstance(dl.read_mtl(_mtl_file(w))["a"], dl.MtlMaterial),
    "dl.write_mtl": lambda w: dl.write_mtl(_tmp(w, "out.mtl"), {"a": dl.Material()})[-1]
    .is_file(),
    "dl.write_obj": lambda w: dl.write_obj(_tmp(w, "out.obj"), w["scene"], mtllib="out.mtl")
    .read_text().count("usemtl") >= 1,
    "dl.welded_vertex_normals": lambda w: dl.welded_vertex_normals(
        np.eye(3), np.array([[0, 1, 2]])).shape == (3, 3),
    "dl.sample_texture": lambda w: dl.sample_texture(
        dl.Texture(np.ones((2, 2, 3))), np.full((4, 2), 0.3)).shape == (4, 3),
    "dl.staging.texture_taps": lambda w: dl.staging.texture_taps(
        (2, 2), np.full((4, 2), 0.3))[0].shape
    == (4, 4),
    "dl.limits.Budget": lambda w: dl.limits.Budget("1M").limit == 2**20,
    "dl.staging.vertex_colors": lambda w: abs(float(dl.staging.vertex_colors(
        jnp.ones((1, 1)), jnp.full((1, 3), 1.8), jnp.full((1, 3), 0.5), clamp=True,
        separate=True)[0, 0]) - 1.5) < 1e-6,
    "dl.limits.memory_limit": lambda w: dl.limits.memory_limit() > 0,
    "dl.limits.parse_size": lambda w: dl.limits.parse_size("2K") == 2048,
    "dl.load_scene": lambda w: dl.load_scene(w["folder"] / "scene.json"),
    "dl.material_to_dict": lambda w: dl.material_to_dict(w["material"]),
    "dl.parse_materials": lambda w: dl.parse_materials({"clay": {"diffuse": [0.5, 0.4, 0.3]}}),
    "dl.parse_material_textures": lambda w: dl.parse_material_textures(
        {"clay": {"diffuse": [0.5, 0.4, 0.3]}}),
    "dl.parse_scene": lambda w: dl.parse_scene(
        {"camera": {"eye": [0, 0, 4], "look_at": [0, 0, 0], "width": 4, "height": 4},
         "materials": {"clay": {}}, "lights": [{"type": "directional", "direction": [0, 0, -1]}],
         "objects": [{"mesh": {"primitive": "box"}, "material": "clay"}]}),
    "dl.primitive_mesh": lambda w: dl.primitive_mesh("icosphere", {"subdivisions": 1}),
    "dl.rasterize": lambda w: dl.rasterize([dl.RasterObject(trimesh.creation.icosphere(1), 0)],
                                           w["camera"]),
    "dl.read_image": lambda w: dl.read_image(w["scene"].views[0].target),
    "dl.safe_normalize": lambda w: dl.safe_normalize(jnp.zeros(3)),
    "dl.shade_components": lambda w: dl.shade_components(w["frags"].samples, w["materials"],
                                                         w["lights"], w["model"]),
    "dl.staging.shade_fragments": lambda w: dl.staging.shade_fragments(
        w["frags"], w["materials"], w["lights"],
                                                       w["model"]),
    "dl.shade_gbuffer": lambda w: dl.shade_gbuffer(w["gbuffer"], w["camera"], w["materials"],
                                                   w["lights"], w["model"]),
    "dl.shade_samples": lambda w: dl.shade_samples(w["frags"].samples, w["materials"],
                                                   w["lights"], w["model"]),
    "dl.sphere_gbuffer": lambda w: dl.sphere_gbuffer(w["camera"], radius=0.5),
    "dl.srgb_decode": lambda w: dl.srgb_decode(jnp.full(3, 0.5)),
    "dl.srgb_encode": lambda w: dl.srgb_encode(jnp.full(3, 0.5)),
    "dl.stack_materials": lambda w: dl.stack_materials([w["material"], w["material"]]),
    "dl.staging.stage": lambda w: dl.staging.stage(w["frags"].samples, w["lights"], w["model"]),
    "dl.staging.to_image": lambda w: dl.staging.to_image(
        w["frags"], jnp.ones((w["frags"].weights.shape[0], 3))),
    "dl.transform_mesh": lambda w: dl.transform_mesh(trimesh.creation.box(), scale=2.0),
    "dl.transform_normals": lambda w: dl.transform_normals(np.eye(3), scale=(1, 2, 3)).shape
    == (3, 3),
    "dl.unstack_materials": lambda w: dl.unstack_materials(w["materials"]),
    "dl.vertex_normals": lambda w: dl.vertex_normals(np.eye(3), np.array([[0, 1, 2]])),
    "dl.write_image": lambda w: dl.write_image(_tmp(w, "x.exr"), np.ones((2, 2, 3))) or True,
    # fitting
    "fitting.AbstractStrategy": lambda w: isinstance(fitting.Joint(), fitting.AbstractStrategy),
    "fitting.BatchTiming": lambda w: fitting.BatchTiming(0.0, 0.0, 0),
    "fitting.FitResult": lambda w: isinstance(_fit_result(w), fitting.FitResult),
    "fitting.FreeSet": lambda w: fitting.FreeSet((("diffuse", (0,)),)).size == 3,
    "fitting.History": lambda w: fitting.History().rows == [],
    "fitting.Joint": lambda w: fitting.Joint().name == "joint",
    "fitting.TextureFit": lambda w: fitting.TextureFit(dl.Texture(np.ones((2, 3, 3)))).observed
    is None,
    "fitting.Problem": lambda w: isinstance(w["problem"], fitting.Problem),
    "fitting.Solved": lambda w: isinstance(fitting.solve(
        fitting.Joint(), fitting.make_solver("lm"), w["problem"].start(), w["problem"],
        max_steps=2), fitting.Solved),
    "fitting.VariableProjection": lambda w: fitting.VariableProjection().name == "varpro",
    "fitting.bucket": lambda w: fitting.bucket(300) == 512,
    "fitting.build_problem": lambda w: fitting.build_problem(w["scene"], w["targets"],
                                                             free=["diffuse"]),
    "fitting.comparison_plot": lambda w: fitting.comparison_plot(
        np.zeros((2, 2, 3)), np.ones((2, 2, 3)), _tmp(w, "f.png")) or _tmp(w, "f.png").is_file(),
    "fitting.convergence_plot": lambda w: fitting.convergence_plot(
        fitting.fit(w["scene"], w["targets"], max_steps=3, history=True),
        _tmp(w, "c.png")) or _tmp(w, "c.png").is_file(),
    "fitting.device_mesh": lambda w: fitting.device_mesh("pixels").size == jax.device_count(),
    "fitting.fit": lambda w: fitting.fit(w["scene"], w["targets"], max_steps=3),
    "fitting.fit_many": lambda w: fitting.fit_many([w["scene"]], [w["targets"]], max_steps=2),
    "fitting.make_solver": lambda w: isinstance(fitting.make_solver("dogleg"), optx.Dogleg),
    "fitting.multistart": lambda w: fitting.multistart(w["problem"]).shape
    == (w["problem"].free.size,),
    "fitting.parameter_table": lambda w: "parameter" in fitting.parameter_table(_fit_result(w)),
    "fitting.relative_errors": lambda w: fitting.relative_errors(
        _fit_result(w), data_synth.load_truth([w["scene"].views[0].target])),
    "fitting.residuals": lambda w: fitting.residuals(w["problem"].start(), w["problem"]),
    "fitting.texture_errors": lambda w: fitting.texture_errors(_fit_result(w), {}) == {},
    "fitting.shard_problem": lambda w: fitting.shard_problem(w["problem"],
                                                             fitting.device_mesh("pixels")),
    "fitting.solve": lambda w: fitting.solve(fitting.VariableProjection(),
                                             fitting.make_solver("lm"), w["problem"].start(),
                                             w["problem"], max_steps=2),
    "fitting.solve_problem": lambda w: jax.jit(lambda y: fitting.solve_problem(
        fitting.Joint(), fitting.make_solver("lm"), y, w["problem"], 2)[0])(
        w["problem"].start()),
    # data_synth
    "data_synth.more_views": lambda w: len(data_synth.more_views(
        data_synth.preset_scene("textured"), 6)["views"]) == 6,
    "data_synth.Capture": lambda w: data_synth.Capture(noise_sigma=0.01),
    "data_synth.load_truth": lambda w: data_synth.load_truth([w["scene"].views[0].target]),
    "data_synth.load_truth_textures": lambda w: data_synth.load_truth_textures(
        [w["scene"].views[0].target]) is None,
    "data_synth.neutral_scene": lambda w: data_synth.neutral_scene(w["folder"] / "scene.json"),
    "data_synth.preset_capture": lambda w: data_synth.preset_capture("saturated"),
    "data_synth.preset_files": lambda w: data_synth.preset_files("mesh_file"),
    "data_synth.preset_scene": lambda w: data_synth.preset_scene("default", size=(8, 8)),
    "data_synth.quantize_srgb": lambda w: data_synth.quantize_srgb(np.full(3, 0.5), bits=8),
    "data_synth.random_scene": lambda w: data_synth.random_scene(seed=1, size=(8, 8)),
    "data_synth.scene_seed": lambda w: data_synth.scene_seed(1, 2),
    "data_synth.with_size": lambda w: data_synth.with_size(
        data_synth.preset_scene("default"), (8, 8)),
    "data_synth.write_dataset": lambda w: data_synth.write_dataset(
        data_synth.preset_scene("default", size=(8, 8)), _tmp(w, "ds")),
    "data_synth.write_preset": lambda w: data_synth.write_preset("flat", _tmp(w, "flat"),
                                                                 size=(8, 8)),
    "data_synth.write_random": lambda w: data_synth.write_random(1, _tmp(w, "r"), seed=0,
                                                                 size=(8, 8)),
    "data_synth.add_textures": lambda w: data_synth.add_textures(
        data_synth.random_scene(seed=0, size=(8, 8)), seed=0),
}
_SHORT = {"difflight": "dl", "difflight.staging": "dl.staging", "difflight.limits": "dl.limits",
          "fitting": "fitting", "data_synth": "data_synth"}
NAMES = [f"{_SHORT[p]}.{n}" for p, n, _ in CALLABLES]


def test_every_public_callable_has_a_smoke_call():
    assert sorted(set(NAMES) - set(SMOKE)) == []
    assert sorted(set(SMOKE) - set(NAMES)) == []


@pytest.mark.parametrize("name", NAMES)
def test_smoke(name, world, tmp_path):
    with jax.enable_x64(True):
        result = SMOKE[name](world | {"tmp": tmp_path})
    assert result is not None and result is not False, name
