"""The texel fit's verdicts at a solution (`analyse_textured`): the unknowns refined on the
exact normal matrix, an error bound per unknown, the standard errors from the inverse's
diagonal (`inverse`), and which unknowns the targets leave undetermined.
"""


import dataclasses

import jax.numpy as jnp
import numpy as np

from .._cache import Program
from .._identify import NOISE_FLOOR, THRESHOLD
from .factor import RIDGE, sparse_normal
from .inverse import PROBE_SPACING, inverse_diagonal
from .normal import determined, normal_at, normal_diagonal
from .operator import TexturedProblem
from .prior import prior_diagonal
from .projection import pull_and_residual


__all__ = ["PERTURBATION", "RIDGE_SHARE", "SCALE_FLOOR", "UNSETTLED", "analyse_textured"]


# after the solution's refinement (`analyse_textured`); below it, every one within 1e-6.
RIDGE_SHARE = 1e-5
# that: undetermined.
UNSETTLED = 1e-7
SCALE_FLOOR = 1e-3
# about `s` times this, and is left off the solution by `s` times the direction's drift.
PERTURBATION = 1e3


def _scale(problem: TexturedProblem, x: np.ndarray) -> np.ndarray:
    """Each unknown's size `(3, U)`: its magnitude, at least `SCALE_FLOOR` of its block's
    largest in that channel."""
    out = np.abs(x)
    for b in problem.blocks:
        part = out[:, b.offset:b.offset + b.size]
        np.maximum(part, SCALE_FLOOR * part.max(axis=1, keepdims=True), out=part)
    return out


_pull_at = Program(pull_and_residual)


def analyse_textured(problem: TexturedProblem, x, y, jacobians, *,
                     spacing: int = PROBE_SPACING):
    """`(x, y, residual, observed, std_errors, shininess_std_errors, undetermined,
    shininess_undetermined)` at a solution (`jacobians` there, as `solve_textured` returns
    them): the unknowns `x` and shininess values `y` refined (below) and the weighted
    residual they leave; per channel and unknown `(3, U)` whether a usable pixel reads it
    (free ones only, `determined`), its standard error (NaN where not observed or
    undetermined) and whether the targets leave it undetermined; the free shininess values'
    standard errors and whether each is undetermined. An unknown or a shininess is
    undetermined, as `identify` calls a combination, where its standard error exceeds
    `THRESHOLD` (colour units; log shininess) with the noise level floored at `NOISE_FLOOR`
    of the targets' RMS, so that noise-free data still tell a combination they never see
    apart (texels only their sum is read of, an ambient colour the textures can make up
    for, a shininess whose highlight no pixel shows); an unknown also where the
    factorizations' ridge holds its variance (`RIDGE_SHARE`), which caps a standard error
    at the floor below `THRESHOLD` for a texel a few pixels read; and one whose error bound
    exceeds `UNSETTLED` of its value (`_scale`).

    The refinement: `x += N^-1 (A^T (b - A x) - lambda L x)`, `b - A x` formed per pixel
    (`pull_and_residual`; corrected semi-normal equations, Bjorck's: about the accuracy of
    a factorization of `A` rather than of `A^T A`), by CG on the exact `N` (`Refine`),
    which also removes the bias of the solves' ridge (`RIDGE diag(N)`); with free shininess
    values, a Gauss-Newton step of them from the refined residual and the unknowns refined
    again there. The error bound per unknown: `sqrt((N^-1)_ii r^T N^-1 r)` of the residual
    `r` left (Cauchy-Schwarz), the next shininess step carried into it, and how far it
    stays moved when every unknown is moved off and refined again (`PERTURBATION`): on
    exact targets the texels along a repeat seam few pixels read were otherwise up to 94%
    off and reported determined."""
    normal = normal_at(problem, jnp.asarray(y))
    observed = np.asarray(determined(problem, normal_diagonal(problem, normal)))
    inverse, refine = inverse_diagonal(problem, normal, spacing)
    matrices = sparse_normal(problem, normal)
    # The pixel passes need no factorization (and, without one, the program is kept).
    pixels = dataclasses.replace(problem, factors=None)
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)

    def pull(x):
        pull, residual = _pull_at(pixels, jnp.asarray(y), jnp.asarray(x, problem.start.dtype))
        return np.asarray(pull, np.float64), np.asarray(residual)

    x = x + refine(matrices, pull(x)[0])[0]
    jac_x = jac_r = None
    if problem.shininess_free:
        jac_x, jac_r = (np.asarray(j) for j in jacobians)  # (S, 3, U), (S, R)
        # A Gauss-Newton step of the shininess from the refined unknowns' residual (the
        # solve's was as far off as its CG left the unknowns), the unknowns carried along
        # to first order, then refined at the new shininess.
        shift = _gauss_newton(jac_r, pull(x)[1])
        y, x = y + shift, x + np.tensordot(shift, jac_x, axes=1)
        matrices = sparse_normal(problem, normal_at(problem, jnp.asarray(y)))
        x = x + refine(matrices, pull(x)[0])[0]
    left, residual = pull(x)
    # The unknowns' error `N^-1 r`, bounded per unknown by Cauchy-Schwarz in the `N^-1`
    # inner product, `|e_i| <= sqrt((N^-1)_ii r^T N^-1 r)`, plus the next shininess step's
    # carried into it.
    energy = refine(matrices, left, steps=0)[1][:, None]
    error = np.sqrt(inverse * np.where(energy > 0, energy, 0.0))
    if problem.shininess_free:
        error = error + np.abs(np.tensordot(_gauss_newton(jac_r, residual), jac_x, axes=1))
    # Along a direction the normal matrix is singular in to rounding (texels along a repeat
    # seam: a pattern no pixel tells from zero), neither the solve nor the refinement
    # moves the unknowns back, and an unknown with a share in it is off by that share of
    # how far the solve left the direction (up to 94% on exact targets). The share: how
    # far an unknown stays moved when every unknown is moved by `PERTURBATION` times its
    # scale (random signs) and solved back; the direction's drift: at most the largest
    # value of its material's unknowns.
    scale = _scale(problem, x)
    kick = (PERTURBATION * scale * observed
            * np.random.default_rng(0).choice([-1.0, 1.0], size=x.shape))
    pull_back = -np.stack([m @ k for m, k in zip(matrices, kick)]) * observed
    share = np.abs(kick + refine(matrices, pull_back)[0]) / (PERTURBATION * scale)
    error = np.maximum(error, share * _material_extent(problem, x))
    data_rows = sum(v.target.size for v in problem.views)
    usable = np.concatenate([np.asarray(v.sqrt_weight).reshape(-1) > 0 for v in problem.views])
    targets = np.concatenate([np.asarray(v.target).reshape(-1) for v in problem.views])
    unknowns = int(observed.sum()) + len(problem.shininess_free)
    sigma2 = float(np.sum(residual[:data_rows] ** 2)) / max(int(usable.sum()) - unknowns, 1)
    floored = max(sigma2, (NOISE_FLOOR * float(np.sqrt(np.mean(targets[usable] ** 2)))) ** 2)
    held = inverse * RIDGE * np.asarray(prior_diagonal(problem, normal)) > RIDGE_SHARE
    unsettled = error > UNSETTLED * scale
    undetermined = observed & ((floored * inverse > THRESHOLD ** 2) | held | unsettled)
    variance = sigma2 * inverse
    shininess_se = np.zeros(0)
    shininess_undetermined = np.zeros(0, bool)
    if problem.shininess_free:
        jac_r = jac_r[:, :data_rows].T
        # Materials own disjoint pixels, so `J^T J` is diagonal (`solve_textured`): its
        # pseudo-inverse is each column's own, and a shininess that moves no pixel
        # undetermined, not the others' business.
        curvature = np.sum(jac_r ** 2, axis=0)
        variance_y = np.where(curvature > 0, sigma2 / np.where(curvature > 0, curvature, 1.0),
                              0.0)
        shininess_undetermined = floored > THRESHOLD ** 2 * curvature
        shininess_se = np.where(shininess_undetermined, np.nan,
                                np.sqrt(variance_y) * np.exp(np.asarray(y)))
        # The shininess's uncertainty carried into the unknowns: diag(J_x cov_y J_x^T).
        variance = variance + np.einsum("scu,s,scu->cu", jac_x, variance_y, jac_x)
    std_errors = np.where(observed & ~undetermined, np.sqrt(np.maximum(variance, 0.0)), np.nan)
    return (x, y, residual, observed, std_errors, shininess_se, undetermined,
            shininess_undetermined)


def _material_extent(problem: TexturedProblem, x: np.ndarray) -> np.ndarray:
    """Per channel and unknown `(3, U)` the largest magnitude of its material's unknowns in
    that channel."""
    out = np.zeros_like(x)
    for material in {b.material for b in problem.blocks}:
        blocks = [b for b in problem.blocks if b.material == material]
        largest = np.max([np.abs(x[:, b.offset:b.offset + b.size]).max(axis=1)
                          for b in blocks], axis=0)
        for b in blocks:
            out[:, b.offset:b.offset + b.size] = largest[:, None]
    return out


def _gauss_newton(jac_r: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """The Gauss-Newton step `-(J J^T)^+ J r` of the shininess values, `J` `(S, R)`."""
    return -np.linalg.pinv(jac_r @ jac_r.T, hermitian=True) @ (jac_r @ residual)
