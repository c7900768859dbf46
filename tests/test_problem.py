"""The staged problem: its residual equals the unstaged render, with every static skip or none.

Each case builds a problem whose targets are the scene rendered (`Scene.render`, the unstaged
full-frame path) at known materials; the staged residual at those materials must vanish to
rounding, and at any other point the residual with all skips must equal the one without.
Each case also asserts that the plan skipped what it should, so a skip cannot silently stop
applying.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import dataset

import difflight as dl
from fitting._problem import SKIPS, build_problem, residuals_natural


def _with_lights(scene, change):
    views = tuple(dataclasses.replace(v, lights=change(v.lights)) for v in scene.views)
    return dataclasses.replace(scene, views=views)


def _no_specular_on_first_light(lights):
    return (eqx.tree_at(lambda l: l.specular, lights[0], jnp.zeros(3)), *lights[1:])


def _materials(scene, rng, **fixed):
    """Random materials in GL's ranges, with some fields set to given values."""
    m = scene.materials.shininess.shape[0]
    values = dict(
        ambient=rng.uniform(0, 0.3, (m, 3)), diffuse=rng.uniform(0.1, 0.8, (m, 3)),
        specular=rng.uniform(0.2, 0.9, (m, 3)), emission=rng.uniform(0, 0.1, (m, 3)),
        shininess=rng.uniform(5, 80, m),
    )
    values.update({k: np.broadcast_to(v, values[k].shape) for k, v in fixed.items()})
    return dl.Material(**{k: jnp.asarray(v) for k, v in values.items()})


def _theta(problem, materials, lights=None):
    """Physical values of the free slots: from `materials` and the scene's light colours
    (the truth), or light colours all `lights`."""
    theta = problem.free.values(materials, [v.light_colors for v in problem.views])
    if lights is None:
        return theta
    blocks = problem.free.split(theta)
    return problem.free.join(blocks | {"lights": jnp.full_like(blocks["lights"], lights)})


# (preset, free, free_lights, fixed values of the truth/start, light change, expected plan)
CASES = {
    "default free set": ("default", ("ambient", "diffuse", "specular", "shininess"), (),
                         {}, None, dict(fields=("ambient", "diffuse", "specular"), lobe=True)),
    "fixed emission folded": ("default", ("diffuse", "specular", "shininess"), (), {}, None,
                              dict(fields=("diffuse", "specular"), lobe=True, constant=True)),
    "zero emission skipped": ("spot", ("ambient", "diffuse", "specular", "shininess"), (),
                              dict(emission=0.0), None, dict(constant=False)),
    "fixed shininess stages the lobe": ("default", ("diffuse", "specular"), (), {}, None,
                                        dict(fields=("diffuse", "specular"), lobe=False)),
    "fixed specular, free shininess": ("glossy", ("diffuse", "shininess"), (), {}, None,
                                       dict(fields=("diffuse", "specular"), lobe=True)),
    "specular fixed at zero": ("default", ("ambient", "diffuse", "shininess"), (),
                               dict(specular=0.0), None,
                               dict(fields=("ambient", "diffuse"), lobe=False)),
    "light without specular": ("default", ("ambient", "diffuse", "specular", "shininess"), (),
                               {}, _no_specular_on_first_light, dict(lights_dropped=1)),
    "gouraud": ("gouraud", ("ambient", "diffuse", "specular", "shininess"), (), {}, None,
                dict(lobe=True)),
    "two sided": ("two_sided", ("ambient", "diffuse", "specular", "shininess"), (), {}, None,
                  dict(lobe=True)),
    "several views": ("multi_light", ("emission", "ambient", "diffuse", "specular",
                                      "shininess"), (), {}, None,
                      dict(fields=("emission", "ambient", "diffuse", "specular"))),
    "free light colours": ("default", ("diffuse", "shininess"), ("diffuse",), {}, None,
                           dict(general=True)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_staged_residual_matches_render_with_and_without_skips(case):
    preset, free, free_lights, fixed, change, expected = CASES[case]
    rng = np.random.default_rng(sorted(CASES).index(case))
    with jax.enable_x64(True):
        scene = dl.load_scene(dataset(preset) / "scene.json")
        if change is not None:
            scene = _with_lights(scene, change)
        truth = _materials(scene, rng, **fixed)
        start = _materials(scene, rng, **fixed)
        # The start's fixed fields are the truth's: the residual vanishes at the truth.
        start = eqx.tree_at(
            lambda m: [getattr(m, f) for f in ("ambient", "diffuse", "specular", "emission",
                                               "shininess") if f not in free],
            start,
            [getattr(truth, f) for f in ("ambient", "diffuse", "specular", "emission",
                                         "shininess") if f not in free],
        )
        targets = scene.render(truth)
        built = {
            name: build_problem(scene, targets, free=free, free_lights=free_lights, init=start,
                                skips=skips)
            for name, skips in (("all", SKIPS), ("none", ()))
        }
        for name, problem in built.items():
            at_truth = np.asarray(residuals_natural(_theta(problem, truth), problem))
            peak = max(float(np.abs(t).max()) for t in targets)
            assert np.abs(at_truth).max() <= 1e-12 * peak, (name, np.abs(at_truth).max())
        elsewhere = [
            np.asarray(residuals_natural(_theta(p, start, 0.5 if free_lights else None), p))
            for p in built.values()
        ]
        np.testing.assert_allclose(elsewhere[0], elsewhere[1], rtol=1e-12, atol=1e-13)
    plan = built["all"].views[0].plan
    for key, value in expected.items():
        if key == "lights_dropped":
            lights = [p.views[0].terms.log_cos.shape[1] for p in built.values()]
            assert lights[1] - lights[0] == value, lights
        else:
            assert getattr(plan, key) == value, (key, plan)
    baseline = built["none"].views[0].plan
    assert baseline.lobe or "specular" not in baseline.fields
    assert set(baseline.fields) >= set(plan.fields)


def test_unknown_skip_is_rejected():
    with pytest.raises(ValueError, match="unknown"):
        build_problem(dl.load_scene(dataset("default") / "scene.json"), [None],
                      skips=("no_such_skip",))
