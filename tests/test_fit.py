"""Recovery of known materials through `fitting.fit`, and honest reports when it cannot."""

import json

import jax
import numpy as np
import optimistix as optx
import pytest
from helpers import dataset, problem

import data_synth
import difflight as dl
import fitting
from data_synth import NEUTRAL


ALL_FIELDS = ("ambient", "diffuse", "specular", "emission", "shininess")
# multi_light's truth has emission, which the default free set keeps fixed.
FREE = {"multi_light": ALL_FIELDS}


def _max_error(result, truth):
    errors = fitting.relative_errors(result, truth)
    assert errors, "no determined parameter to compare"
    return max(errors.values())


@pytest.mark.parametrize("name", [name if name == "default" else
                                  pytest.param(name, marks=pytest.mark.slow)
                                  for name in data_synth.PRESETS])
def test_noise_free_recovery_float64(name):
    """Every preset, from a neutral guess, to 1e-6 relative in every determined parameter."""
    scene, exact, files, truth = problem(name)
    if name == "saturated":
        pytest.skip("the saturated target is 8-bit by construction: see the noisy test")
    result = fitting.fit(scene, exact, free=FREE.get(name, fitting.DEFAULT_FREE))
    assert result.converged, result.reason
    assert result.result == optx.RESULTS.successful and result.message == ""
    assert _max_error(result, truth) <= 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("name", ["default", "spot", "gouraud", "multi_light"])
def test_noise_free_recovery_float32(name):
    scene, exact, files, truth = problem(name)
    result = fitting.fit(scene, files, free=FREE.get(name, fitting.DEFAULT_FREE), dtype="float32")
    assert result.converged, result.reason
    assert _max_error(result, truth) <= 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("name,capture", [
    ("default", {"noise_sigma": 0.01}),
    # Pure 8-bit rounding is deterministic, not independent noise: with read noise on top (as a
    # real sensor has) the standard errors hold; without it one parameter in twenty sat at 3.1.
    ("saturated", {"noise_sigma": 0.01}),
    ("spot", {"noise_sigma": 0.005, "bits": 16}),
])
def test_noisy_recovery_within_three_standard_errors(name, capture):
    scene, exact, files, truth = problem(name, **capture)
    sigma = capture.get("noise_sigma", 0.0)
    result = fitting.fit(scene, files, noise_sigma=sigma)
    assert result.converged, result.reason
    for key, mat_se in result.std_errors.items():
        for field, se in mat_se.items():
            fitted = np.atleast_1d(getattr(result.materials[key], field))
            true = np.atleast_1d(getattr(truth[key], field))
            se = np.atleast_1d(np.asarray(se, float))
            ok = np.isfinite(se)
            assert np.all(np.abs(fitted - true)[ok] <= 3 * se[ok] + 1e-9), (key, field)


# Honest per-solver tolerances, measured on this problem: second-order solvers reach rounding,
# the minimisers stop where the gradient's tolerance test does.
SOLVER_TOLERANCE = {
    "lm": 1e-8, "gauss_newton": 1e-8, "dogleg": 1e-8, "varpro": 1e-8,
    "bfgs": 1e-6, "lbfgs": 1e-4, "ncg": 1e-4, "adam": 1e-4,
}


@pytest.mark.slow
@pytest.mark.parametrize("solver", [*fitting.SOLVERS, "varpro"])
def test_every_solver_recovers_default(solver):
    scene, exact, files, truth = problem("default")
    # optax's schedules mix int32 step counts with floats, which strict promotion rejects.
    promotion = "standard" if solver == "adam" else "strict"
    options = {"method": "varpro"} if solver == "varpro" else {"solver": solver}
    with jax.numpy_dtype_promotion(promotion):
        result = fitting.fit(scene, exact, **options)
    assert result.converged, result.reason
    assert _max_error(result, truth) <= SOLVER_TOLERANCE[solver]


def test_solver_instance_accepted():
    scene, exact, files, truth = problem("default")
    result = fitting.fit(scene, exact, solver=optx.Dogleg(rtol=1e-10, atol=1e-10))
    # One name per solver in every message: an instance of a known class has its name.
    assert result.converged and result.solver == "dogleg"
    assert _max_error(result, truth) <= 1e-8


def _without_attenuated_ambient(name):
    """A preset's scene (truth, neutral start) with no ambient from attenuated lights: then
    every pixel of a material sees the same ambient light, a constant like its emission."""
    data = json.loads((dataset(name) / "scene.json").read_text())
    for light in data["lights"]:
        if light["type"] != "directional":
            light["ambient"] = [0.0, 0.0, 0.0]
    truth_scene = dl.parse_scene(data)
    with jax.enable_x64(True):
        target = np.asarray(truth_scene.render()[0])
    data["materials"] = {k: NEUTRAL for k in data["materials"]}
    return dl.parse_scene(data), target, dict(zip(truth_scene.material_names,
                                                  dl.unstack_materials(truth_scene.materials)))


@pytest.mark.slow
def test_emission_ambient_confound_reported_from_one_image():
    """One image, ambient light the same everywhere: only emission + k * ambient is seen."""
    scene, target, truth = _without_attenuated_ambient("default")
    result = fitting.fit(scene, [target], free=ALL_FIELDS)
    confounded = {p for u in result.undetermined for p in u["parameters"]}
    for name in scene.material_names:
        for c in "rgb":
            assert f"{name}.emission[{c}]" in confounded
            assert f"{name}.ambient[{c}]" in confounded
    for name in scene.material_names:
        assert all(np.isnan(result.std_errors[name]["emission"]))
        assert np.isfinite(result.std_errors[name]["shininess"])
    # Determined parameters are still recovered.
    assert _max_error(result, truth) <= 1e-6


@pytest.mark.slow
def test_multi_light_separates_emission_and_ambient():
    scene, exact, files, truth = problem("multi_light")
    result = fitting.fit(scene, exact, free=ALL_FIELDS)
    assert result.undetermined == []
    errors = fitting.relative_errors(result, truth)
    assert any(".emission[" in k for k in errors) and any(".ambient[" in k for k in errors)
    assert max(errors.values()) <= 1e-6


@pytest.mark.slow
def test_specular_without_highlight_is_undetermined():
    """Move the lights behind the camera's view of the highlight: no pixel shows it."""
    data = json.loads((dataset("default") / "scene.json").read_text())
    # Only a dim light from straight behind the objects: diffuse only, no visible lobe.
    data["lights"] = [{"type": "directional", "direction": [0, 0, 1], "diffuse": [1, 1, 1],
                       "specular": [1, 1, 1]}, {"type": "point", "position": [0, 5, 0],
                       "diffuse": [1, 1, 1], "specular": [0, 0, 0]}]
    data["views"][0].pop("lights", None)
    truth_scene = dl.parse_scene(data)
    with jax.enable_x64(True):
        target = np.asarray(truth_scene.render()[0])
    result = fitting.fit(truth_scene, [target])
    names = {p for u in result.undetermined for p in u["parameters"]}
    assert any(".specular[" in n for n in names) or any(".shininess" in n for n in names)


def test_step_limit_is_not_success():
    scene, exact, files, truth = problem("default")
    result = fitting.fit(scene, exact, max_steps=2)
    assert not result.converged
    assert "step limit" in result.reason


def test_nan_target_is_an_input_error():
    scene, exact, files, truth = problem("default")
    with pytest.raises(dl.InputError, match="NaN"):
        fitting.fit(scene, [np.full_like(exact[0], np.nan)])


def test_result_json_round_trip(tmp_path):
    scene, exact, files, truth = problem("default")
    result = fitting.fit(scene, exact)
    path = tmp_path / "result.json"
    result.save(path)
    data = json.loads(path.read_text())
    for key in ("converged", "materials", "std_errors", "undetermined", "loss", "iterations",
                "seconds"):
        assert key in data
    # The materials block pastes back into a scene file.
    materials = dl.parse_materials(data["materials"])
    for name, m in materials.items():
        np.testing.assert_allclose(m.diffuse, truth[name].diffuse, rtol=1e-6)


def test_x64_is_scoped_to_the_fit():
    scene, exact, files, truth = problem("default")
    with jax.enable_x64(False):
        fitting.fit(scene, files)
        assert jax.numpy.asarray(1.0).dtype == np.float32
