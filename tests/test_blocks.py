"""The per-material block structure that keeps the cost flat in the number of materials:
`BlockNormal` is least squares, the separable linearization's analysis is the dense one's,
and Levenberg-Marquardt by blocks lands where its QR does."""

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest
from helpers import problem as preset_problem

import fitting
from fitting._analysis import _linearize_jit, _linearize_separable_jit, factor_blocks
from fitting._identify import identify
from fitting._solvers import BlockNormal


def _block_matrix(rng, rows=120, groups=5, kinds=3):
    """A matrix whose columns in different groups have disjoint row supports: one group
    lacks a kind, one column is empty, and one group is rank deficient."""
    row_group = rng.integers(0, groups, rows)
    columns = [(g, k) for g in range(groups) for k in range(kinds) if (g, k) != (2, 1)]
    a = np.zeros((rows, len(columns)))
    for j, (g, _) in enumerate(columns):
        a[row_group == g, j] = rng.normal(size=np.count_nonzero(row_group == g))
    a[:, 0] = 0.0
    a[:, columns.index((3, 2))] = 2 * a[:, columns.index((3, 0))]
    return a, BlockNormal(tuple(g for g, _ in columns), tuple(k for _, k in columns))


def test_block_normal_is_least_squares():
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        a, solver = _block_matrix(rng)
        b = rng.normal(size=a.shape[0])
        operator = lx.MatrixLinearOperator(jnp.asarray(a))
        x = lx.linear_solve(operator, jnp.asarray(b), solver, throw=False).value
        np.testing.assert_allclose(x, np.linalg.pinv(a) @ b, atol=1e-12)
        # Levenberg-Marquardt's damped system [A; sqrt(l) I] x = [b; 0], as optimistix poses it.
        damping = 1e-3
        damped = lx.FunctionLinearOperator(
            lambda y: (jnp.asarray(a) @ y, jnp.sqrt(damping) * y),
            jax.ShapeDtypeStruct((a.shape[1],), jnp.float64))
        x = lx.linear_solve(damped, (jnp.asarray(b), jnp.zeros(a.shape[1])), solver).value
        expected = np.linalg.solve(a.T @ a + damping * np.eye(a.shape[1]), a.T @ b)
        np.testing.assert_allclose(x, expected, atol=1e-12)
        # The transpose of the pseudo-inverse (lineax differentiates solves through it).
        c = rng.normal(size=a.shape[1])
        state, options = solver.transpose(solver.init(operator, {}), {})
        np.testing.assert_allclose(solver.compute(state, jnp.asarray(c), options)[0],
                                   np.linalg.pinv(a).T @ c, atol=1e-12)


def test_separable_analysis_equals_the_dense_one():
    """Per-material QRs and SVDs give the dense Jacobian's standard errors, singular values
    and undetermined combinations (at a noise level of 0.01, emission and ambient are hard to
    tell apart in one image)."""
    scene, targets, _, _ = preset_problem("default", (32, 32))
    free = ("ambient", "diffuse", "specular", "emission", "shininess")
    with jax.enable_x64(True):
        staged = fitting.build_problem(scene, targets, free=free)
        theta = staged.free.physical(staged.start()) * 1.1
        dense = factor_blocks(_linearize_jit(theta, staged), staged.free)
        blocks = factor_blocks(_linearize_separable_jit(theta, staged), staged.free)
    assert len(dense) == 1 and len(blocks) == scene.materials.shininess.shape[0]
    names = staged.free.names(scene.material_names)
    scale = np.where([b == "shininess" for b, _, _ in staged.free.slots()],
                     np.asarray(theta), 1.0)
    a, b = (identify(f, 1e-4 * staged.residual_count, 0.3, names, scale,
                     usable=staged.residual_count)
            for f in (dense, blocks))
    assert len(a.undetermined) >= 3
    assert [u["description"] for u in a.undetermined] == \
        [u["description"] for u in b.undetermined]
    np.testing.assert_array_equal(np.isnan(a.std_errors), np.isnan(b.std_errors))
    np.testing.assert_allclose(a.std_errors, b.std_errors, rtol=1e-9)
    np.testing.assert_allclose(a.singular_values, b.singular_values,
                               rtol=1e-9, atol=1e-12 * a.singular_values.max())


@pytest.mark.slow
def test_joint_by_blocks_lands_where_qr_does():
    scene, targets, _, _ = preset_problem("default", (32, 32))
    blocks = fitting.fit(scene, targets, method="joint")
    qr = fitting.fit(scene, targets, method="joint", solver=optx.LevenbergMarquardt(
        rtol=1e-10, atol=1e-10, linear_solver=lx.SVD()))  # not QR, so kept as given
    for name, material in blocks.materials.items():
        for field in ("ambient", "diffuse", "specular", "shininess"):
            np.testing.assert_allclose(getattr(material, field),
                                       getattr(qr.materials[name], field), rtol=1e-7, atol=1e-9)
    assert abs(blocks.iterations - qr.iterations) <= 1


def test_diverged_fit_with_a_tiny_singular_value_is_undetermined_without_overflow():
    """A diverged fit's sigma (rss 1e36) over a singular value of 1e-295 overflows the
    float64 range: every direction is reported undetermined (NaN standard errors; sigma
    ~1e17 swamps the unit one too), with no floating-point warning (the test suite turns
    warnings into errors)."""
    factor = np.diag([1.0, 1e-295])
    result = identify([(np.arange(2), factor)], 1e36, 0.5, ["a", "b"], np.ones(2),
                      usable=100)
    assert np.isnan(result.std_errors).all() and len(result.undetermined) == 2
