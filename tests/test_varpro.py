"""Variable projection's structure: its one-JVP Jacobian equals plain forward-mode autodiff of
the projection, and its projected colours are the least-squares colours."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import problem as preset_problem

import fitting
from fitting._problem import residuals_natural
from fitting._varpro import _static, project


@pytest.mark.parametrize("preset,free", [
    ("default", fitting.DEFAULT_FREE),
    pytest.param("multi_light", ("emission", "ambient", "diffuse", "specular", "shininess"),
                 marks=pytest.mark.slow),
    # One material's shininess fixed: its pixels' residuals move with no solver unknown.
    pytest.param("spot", {"floor": ("diffuse", "specular"), "plastic": fitting.DEFAULT_FREE,
                          "metal": fitting.DEFAULT_FREE}, marks=pytest.mark.slow),
])
def test_separable_jacobian_equals_autodiff(preset, free):
    scene, targets, _, _ = preset_problem(preset, (24, 24))
    with jax.enable_x64(True):
        staged = fitting.build_problem(scene, targets, free=free)
        strategy = fitting.VariableProjection()
        args = strategy.prepare(staged)
        y = strategy.start(staged, staged.start()) + jnp.linspace(0.1, 0.9, staged.free.split(
            staged.start())["shininess"].size)
        # Compiled (eager, op by op, these took 20 s).
        structured = eqx.filter_jit(jax.jacfwd(strategy.residual))(y, args)
        plain = eqx.filter_jit(jax.jacfwd(lambda l, a: project(l, *a)[1]))(y, args)
        linearized = eqx.filter_jit(lambda l, a: jax.linearize(
            lambda z: strategy.residual(z, a), l)[1](jnp.ones_like(l)))(y, args)
    np.testing.assert_allclose(structured, plain, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(linearized, plain.sum(axis=1), rtol=1e-12, atol=1e-12)
    assert np.count_nonzero(np.abs(np.asarray(plain)).sum(axis=0)) == y.size  # each moves


def test_projected_colors_are_the_least_squares_colors():
    """At fixed shininess the projection's colours minimise the residual: the joint residual's
    gradient with respect to every free colour vanishes there."""
    scene, targets, _, _ = preset_problem("default", (24, 24))
    with jax.enable_x64(True):
        staged = fitting.build_problem(scene, targets)
        static = _static(staged, staged.fixed.shininess.shape[0])
        log_s = jnp.log(jnp.asarray([30.0, 90.0]))
        colors, _, _ = project(log_s, staged, static)
        blocks = {f: colors[f][jnp.asarray(ix)] for f, ix in staged.free.materials
                  if f != "shininess"} | {"shininess": jnp.exp(log_s)}
        theta = staged.free.join(blocks)
        gradient = eqx.filter_jit(jax.grad(
            lambda t, p: 0.5 * jnp.sum(residuals_natural(t, p) ** 2)))(theta, staged)
    color_slots = [i for i, (b, _, _) in enumerate(staged.free.slots()) if b != "shininess"]
    assert np.max(np.abs(np.asarray(gradient)[color_slots])) < 1e-9
