"""`fitting._cg.conjugate_gradient` against dense solves."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitting._cg import conjugate_gradient


def _system(seed: int, n: int = 40, condition: float = 1e4, b_scale: float = 1e-3):
    """An SPD matrix with eigenvalues spread over `condition` (its diagonal uneven, as a
    normal matrix's), a solution of order 30 with some entries exactly 0, and `b = A x`
    of order `b_scale`: unknowns far larger than the right-hand side, as on a random
    textured scene."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    a = (q * np.geomspace(1.0, 1.0 / condition, n)) @ q.T
    d = np.geomspace(1.0, 30.0, n)
    a = d[:, None] * a * d[None, :] * b_scale / 30.0
    x = 30.0 * rng.uniform(-1.0, 1.0, n)
    x[::7] = 0.0
    return a, a @ x, x


def _solve(a, b, steps=400, tolerance=1e-12, y0=None):
    a = jnp.asarray(a)
    jacobi = 1.0 / jnp.diagonal(a)
    scale = jnp.max(jnp.abs(b))
    return conjugate_gradient(lambda v: a @ v, b, lambda v: jacobi * v,
                              jnp.zeros_like(b) if y0 is None else y0, rtol=tolerance,
                              atol=tolerance * scale, max_steps=steps)


@pytest.mark.parametrize("seed", range(3))
def test_solves_to_its_residual_tolerance_where_the_unknowns_dwarf_the_right_hand_side(
        seed):
    """It stops when every residual entry is within `atol + rtol |b_i|`, however large the
    unknowns are against `b` (lineax's CG, stopping also on steps within `atol + rtol |y_i|`
    in `b`'s units, ran all 400 steps on these), and the solution is the dense one to the
    matrix's condition times the tolerance."""
    a, b, x = _system(seed)
    b = jnp.asarray(b)
    y, steps = _solve(a, b)
    assert int(steps) < 400
    residual = np.abs(np.asarray(b) - a @ np.asarray(y))
    assert np.all(residual <= 1e-12 * (np.max(np.abs(b)) + np.abs(np.asarray(b))))
    np.testing.assert_allclose(y, x, atol=np.linalg.cond(a) * 1e-12 * 30.0)
    # From the solution itself: no step at all.
    _, none = _solve(a, b, y0=jnp.asarray(np.linalg.solve(a, np.asarray(b))))
    assert int(none) == 0


def test_batched_columns_stop_each_at_its_own_tolerance():
    """Under `vmap` (the Jacobians' columns) each column stops where its own residual is
    within its tolerance, though the batch steps on until the slowest has: a right-hand
    side in two of the matrix's eigenvectors converges in two steps, a generic one takes
    tens."""
    rng = np.random.default_rng(5)
    q, _ = np.linalg.qr(rng.normal(size=(40, 40)))
    a = (q * np.geomspace(1.0, 1e-3, 40)) @ q.T
    b = jnp.asarray(np.stack([q[:, 3] + q[:, 30], rng.normal(size=40)]))
    identity = lambda v: v
    y, steps = jax.vmap(lambda v: conjugate_gradient(
        lambda u: jnp.asarray(a) @ u, v, identity, jnp.zeros_like(v), rtol=1e-12,
        atol=1e-12 * jnp.max(jnp.abs(v)), max_steps=400))(b)
    assert int(steps[0]) == 2 and 10 < int(steps[1]) < 400
    for k in range(2):
        residual = np.abs(np.asarray(b[k]) - a @ np.asarray(y[k]))
        assert np.all(residual <= 1e-12 * (np.max(np.abs(b[k])) + np.abs(np.asarray(b[k]))))


def test_a_consistent_singular_system_converges():
    """A positive semidefinite matrix with `b` in its range (texels read only in sums): the
    residual reaches the tolerance."""
    rng = np.random.default_rng(4)
    m = rng.normal(size=(30, 20))
    a = m @ m.T  # rank 20 of 30
    b = jnp.asarray(a @ rng.normal(size=30))
    y, steps = _solve(a, b, steps=300)
    assert int(steps) < 300
    assert np.max(np.abs(np.asarray(b) - a @ np.asarray(y))) <= 2e-12 * np.max(np.abs(b))
