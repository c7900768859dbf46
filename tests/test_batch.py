"""Batched, sharded fitting agrees with fitting each scene alone, on one device or two."""

import functools
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import dataset, problem

import difflight as dl
import fitting
from data_synth import NEUTRAL


FIELDS = ("ambient", "diffuse", "specular", "shininess")


@functools.cache
def _cases():
    """Scenes of different sizes (so different pixel buckets) and numbers of materials."""
    cases = [problem("default", (32, 32)), problem("default", (40, 40)), problem("spot", (32, 32))]
    return [c[0] for c in cases], [c[1] for c in cases], [c[3] for c in cases]


@functools.cache
def _batched_on_two_devices():
    scenes, targets, _ = _cases()
    return fitting.fit_many(scenes, targets)


def _max_difference(a: fitting.FitResult, b: fitting.FitResult) -> float:
    return max(
        float(np.max(np.abs(np.asarray(getattr(a.materials[k], f), np.float64)
                            - np.asarray(getattr(b.materials[k], f), np.float64))
                     / np.maximum(np.abs(np.asarray(getattr(b.materials[k], f))), 1e-3)))
        for k in a.materials for f in FIELDS
    )


def test_two_cpu_devices_are_available():
    assert jax.device_count() == 2  # tests/conftest.py forces two host devices


def test_bucket_sizes():
    assert fitting.bucket(1) == 256 and fitting.bucket(256) == 256
    assert fitting.bucket(257) == 512 and fitting.bucket(5000) == 8192


@pytest.mark.slow
def test_batch_matches_each_fit_alone():
    scenes, targets, truths = _cases()
    batched, timing = _batched_on_two_devices()
    assert timing.groups >= 2  # several pixel buckets were compiled and solved
    for scene, target, truth, result in zip(scenes, targets, truths, batched):
        alone = fitting.fit(scene, target)
        assert result.converged and alone.converged
        assert _max_difference(result, alone) <= 1e-8
        assert max(fitting.relative_errors(result, truth).values()) <= 1e-6
        _assert_same_analysis(result, alone)


def _assert_same_analysis(a: fitting.FitResult, b: fitting.FitResult):
    assert a.std_errors.keys() == b.std_errors.keys()
    for name in a.std_errors:
        for field, value in a.std_errors[name].items():
            np.testing.assert_allclose(value, b.std_errors[name][field], rtol=1e-6,
                                       err_msg=f"{name}.{field}")
    assert [u["parameters"] for u in a.undetermined] == [u["parameters"] for u in b.undetermined]


@pytest.mark.slow
def test_batch_analysis_matches_each_fit_alone():
    """Standard errors and undetermined combinations from the batch's Jacobians (padded
    pixels, lights and materials, columns reordered) equal each fit's own. Emission and
    ambient from one image are undetermined. The first two scenes share a pixel bucket, the
    first padded from two materials to the second's three."""
    cases = [problem("default", (40, 40)), problem("glossy", (32, 32))]
    scenes, targets = [c[0] for c in cases], [c[1] for c in cases]
    free = ("emission", "ambient", "diffuse")
    batched, timing = fitting.fit_many(scenes, targets, free=free)
    assert timing.groups == 1
    assert any(r.undetermined for r in batched)
    for scene, target, result in zip(scenes, targets, batched):
        # fit_many solves jointly; so does this fit (its default would project the colours).
        _assert_same_analysis(result, fitting.fit(scene, target, free=free, method="joint"))


@pytest.mark.slow
def test_batch_multistart_rescues_poor_starting_shininess():
    """Every shininess 100x off the truth (see test_honest_failure): with the multi-start
    (the default, as in `fit`) the batch recovers the truth; without it the too-high start
    stops with its lobe on no pixel and the colours far off."""
    scenes, truths = [], []
    for factor in (100.0, 0.01):
        _, exact, _, truth = problem("default", (32, 32))
        data = json.loads((dataset("default", (32, 32)) / "scene.json").read_text())
        data["materials"] = {name: dict(NEUTRAL, shininess=m["shininess"] * factor)
                             for name, m in data["materials"].items()}
        scenes.append(dl.parse_scene(data))
        truths.append(truth)
    targets = [exact] * 2
    rescued, _ = fitting.fit_many(scenes, targets)
    for result, truth in zip(rescued, truths):
        assert result.converged, result.reason
        assert max(fitting.relative_errors(result, truth).values()) <= 1e-6
    stuck, _ = fitting.fit_many(scenes[:1], targets[:1], multistart=False)
    assert max(fitting.relative_errors(stuck[0], truths[0]).values()) > 0.1


@pytest.mark.slow
def test_sharded_batch_matches_one_device():
    scenes, targets, _ = _cases()
    two, _ = _batched_on_two_devices()
    one, _ = fitting.fit_many(scenes, targets, devices=jax.devices()[:1])
    for a, b in zip(two, one):
        assert _max_difference(a, b) <= 1e-12
        assert a.iterations == b.iterations


def _sharded_fit_case():
    """The one-fit case of the sharded tests: `(scene, targets, free)`."""
    scene, targets, _, _ = problem("multi_light", (33, 33))
    return scene, targets, ("emission", "ambient", "diffuse", "specular", "shininess")


def _two_processes(mode: str) -> list[list[dict]]:
    """Each process's results from `multihost_worker.py mode` run in two processes."""
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parent),
                                                      os.environ.get("PYTHONPATH", "")]))
    env.pop("XLA_FLAGS", None)
    worker = [sys.executable, str(Path(__file__).parent / "multihost_worker.py"), mode]
    runs = [subprocess.Popen(worker + [str(i), str(port)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=env) for i in range(2)]
    outputs = [run.communicate(timeout=600) for run in runs]
    for run, (_, err) in zip(runs, outputs):
        assert run.returncode == 0, err[-2000:]
    return [json.loads(out.strip().splitlines()[-1]) for out, _ in outputs]


def _assert_same_summary(got: dict, want: fitting.FitResult, rtol: float):
    assert got["converged"] and got["iterations"] == want.iterations
    for name, material in got["materials"].items():
        for field, value in material.items():
            np.testing.assert_allclose(value, getattr(want.materials[name], field), rtol=rtol,
                                       atol=1e-14, err_msg=f"{name}.{field}")
        for field, value in got["std_errors"].get(name, {}).items():
            np.testing.assert_allclose(value, want.std_errors[name][field], rtol=1e-9)


@pytest.mark.slow
def test_two_processes_match_one_process():
    """`fit_many` across hosts: two processes joined by `jax.distributed` (one CPU device
    each, the batch's global arrays split between them) give what one process with two
    devices gives, on both processes."""
    one, _ = _batched_on_two_devices()
    for results in _two_processes("many"):
        for got, want in zip(results, one):
            _assert_same_summary(got, want, rtol=1e-12)


@pytest.mark.slow
def test_fit_sharded_over_two_processes_matches_one_process():
    """One `fit(..., devices=jax.devices())` across hosts: its pixels split between two
    processes give what one process with its pixels on two devices gives."""
    scene, targets, free = _sharded_fit_case()
    want = fitting.fit(scene, targets, free=free, devices=jax.devices())
    for (got,) in _two_processes("fit"):
        _assert_same_summary(got, want, rtol=1e-9)


def test_batch_mesh_uses_auto_axes():
    mesh = fitting.device_mesh("batch")
    assert mesh.shape == {"batch": 2}
    assert all(t == jax.sharding.AxisType.Auto for t in mesh.axis_types)


@pytest.mark.parametrize("shading", ["phong", "gouraud"])
def test_chunked_shading_equals_whole_frame(shading):
    camera = dl.Camera(width=40, height=40)
    gbuffer = dl.sphere_gbuffer(camera)
    args = (gbuffer, camera, dl.Material(specular=(0.5, 0.4, 0.3), shininess=50.0),
            (dl.PointLight(position=(2.0, 3.0, 4.0)),),
            dl.LightingModel(local_viewer=True, shading=shading))
    whole = np.asarray(dl.shade_gbuffer(*args))
    chunked = np.asarray(dl.shade_gbuffer(*args, chunk_pixels=97))
    np.testing.assert_allclose(chunked, whole, rtol=0, atol=1e-15)


@pytest.mark.slow
@pytest.mark.parametrize("method", fitting.METHODS)
def test_fit_with_pixels_sharded_matches_one_device(method):
    """`fit(..., devices=...)` splits each view's pixels over both devices (odd pixel counts
    are padded) and gives the one-device answer: parameters within 1e-7 relative. (Sums over
    pixels add in another order, so the last steps, and the step count, differ: both stop
    once a step changes the parameters by less than 1e-10 relative.)"""
    scene, targets, free = _sharded_fit_case()  # all five fields are separable here
    truth = problem("multi_light", (33, 33))[3]
    one = fitting.fit(scene, targets, method=method, free=free)
    two = fitting.fit(scene, targets, method=method, free=free, devices=jax.devices())
    assert one.converged and two.converged, (one.reason, two.reason)
    assert _max_difference(two, one) <= 1e-7, _max_difference(two, one)
    assert max(fitting.relative_errors(two, truth).values()) <= 1e-6


def test_shard_problem_places_pixels_on_every_device():
    scene, targets, _, _ = problem("default", (33, 33))
    with jax.enable_x64(True):
        staged = fitting.build_problem(scene, targets)
        sharded = fitting.shard_problem(staged, fitting.device_mesh("pixels"))
    view = sharded.views[0]
    assert view.target.shape[0] % 2 == 0 and view.target.shape[0] >= staged.views[0].target.shape[0]
    for x in (view.target, view.terms.log_cos, view.light_in[0], view.constant):
        assert x.sharding.device_set == set(jax.devices())
        assert len({s.data.shape for s in x.addressable_shards}) == 1  # equal halves
        assert x.addressable_shards[0].data.shape[0] == x.shape[0] // 2
    assert view.light_colors[2].sharding.is_fully_replicated


@pytest.mark.parametrize("kwargs,message", [
    ({"dtype": "float16"}, "dtype: must be"),
    ({"max_steps": 0}, "max_steps: must be an integer >= 1"),
    ({"solver": "newton"}, "solver: unknown solver 'newton'"),
])
def test_bad_options_are_one_line_errors(kwargs, message):
    scene = dl.load_scene(dataset("default", (16, 16)) / "scene.json")  # checked before staging
    with pytest.raises(dl.InputError, match=message):
        fitting.fit_many([scene], **kwargs)


def test_target_count_must_match_scene_count():
    scene = dl.load_scene(dataset("default", (16, 16)) / "scene.json")
    with pytest.raises(dl.InputError, match="targets: 1 given for 2 scenes"):
        fitting.fit_many([scene, scene], [[None]])


@pytest.mark.slow
def test_batch_with_a_textured_scene_fits_it_alone():
    """A scene with textures in a batch is fitted by `fit` on its own (its texels in closed
    form): the same result as `fit`'s; the other scenes are batched as without it."""
    textured, exact, _, _ = problem("textured", (24, 24))
    scenes, targets, _ = _cases()
    results, timing = fitting.fit_many([scenes[0], textured], [targets[0], exact])
    alone = fitting.fit(textured, exact)
    assert "textured, alone" in results[1].solver and timing.groups == 1
    for field in ("diffuse", "specular"):
        np.testing.assert_allclose(results[1].textures["print"][field].texture.texels,
                                   alone.textures["print"][field].texture.texels,
                                   rtol=1e-9, atol=1e-12)
    assert _max_difference(results[0], fitting.fit(scenes[0], targets[0])) < 1e-5
    with pytest.raises(dl.InputError, match=r"^scenes\[1\]: dtype: a textured fit"):
        fitting.fit_many([scenes[0], textured], [targets[0], exact], dtype="float32")
