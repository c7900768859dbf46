"""Variable projection (Golub-Pereyra): colours in closed form, the solver over shininess only.

Given the shininess values every colour enters the image linearly: a pixel of material `m`
shows, per channel `c`,

    e_mc + a_mc * A_c + d_mc * D_c + s_mc * S_c(shininess_m)

with the incoming ambient, diffuse and specular light `A, D, S` (`incoming_light`,
`incoming_specular`). The best colours at given shininess are then `M x 3` independent 4x4
linear least-squares problems, whose normal equations are accumulated with one segment sum over
the pixels. Levenberg-Marquardt (optimistix) works on the projected residual over
log-shininess alone and differentiates through the small solves. With light colours and
material colours both free the model is bilinear, and variable projection does not apply.
"""

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

import difflight as dl

from ._problem import Problem, initial_params, natural


_LINEAR = ("emission", "ambient", "diffuse", "specular")


def _free_mask(problem: Problem, count: int, dtype) -> jax.Array:
    """`(M, 4)`: 1 where a material's colour field (in `_LINEAR` order) is free."""
    mask = jnp.zeros((count, len(_LINEAR)), dtype)
    for field, indices in problem.free.materials:
        if field in _LINEAR:
            mask = mask.at[jnp.asarray(indices), _LINEAR.index(field)].set(1.0)
    return mask


def _bases(view, shininess):
    """Per covered pixel, `(N, 4, 3)`: what a unit of each linear colour field adds (weighted),
    and the pixel's material `(N,)`."""
    terms = view.terms
    m = terms.material
    ambient_in, diffuse_in = view.light_in
    specular_in = dl.incoming_specular(terms, shininess[m], view.light_colors[2])
    per_sample = jnp.stack([jnp.ones_like(ambient_in), ambient_in, diffuse_in, specular_in], 1)
    n, k = view.blend.shape
    blended = jnp.sum(per_sample.reshape(n, k, 4, 3) * view.blend[:, :, None, None], axis=1)
    # All corners of a Gouraud pixel lie on one face, so they share its material.
    return blended * view.sqrt_weight[:, None, :], m.reshape(n, k)[:, 0]


def project(log_shininess, problem: Problem):
    """The best colours at these shininess values, and the weighted residual they leave.

    **Returns:** `(colours, residual)`: `{field: (M, 3)}` for the four colour fields, `(R,)`.
    """
    fixed = problem.fixed
    shininess = fixed.shininess
    for field, indices in problem.free.materials:
        if field == "shininess":
            shininess = shininess.at[jnp.asarray(indices)].set(
                natural({"shininess": log_shininess})["shininess"]
            )
    count, dtype = shininess.shape[0], shininess.dtype
    free = _free_mask(problem, count, dtype)  # (M, 4)
    fixed_colors = jnp.stack([getattr(fixed, f) for f in _LINEAR], axis=1)  # (M, 4, 3)
    gram = jnp.zeros((count, 3, 4, 4), dtype)
    rhs = jnp.zeros((count, 3, 4), dtype)
    cached = []
    for view in problem.views:
        basis, material = _bases(view, shininess)  # (N, 4, 3), (N,)
        target = view.target * view.sqrt_weight
        free_px = free[material]  # (N, 4)
        known = jnp.sum(basis * ((1.0 - free_px)[:, :, None] * fixed_colors[material]), axis=1)
        active = basis * free_px[:, :, None]
        gram += jax.ops.segment_sum(
            jnp.einsum("nfc,ngc->ncfg", active, active), material, num_segments=count
        )
        rhs += jax.ops.segment_sum(
            jnp.einsum("nfc,nc->ncf", active, target - known), material, num_segments=count
        )
        cached.append((basis, material, target))
    # Fixed fields get an identity row, so their solution is exactly 0 and the fixed value
    # (put back below) stands. A whisker of ridge keeps the factorisation alive when a trial
    # step makes a column vanish (a huge shininess leaves no highlight in view).
    off = (1.0 - free)[:, None, :]  # (M, 1, 4)
    scale = jnp.max(jnp.diagonal(gram, axis1=-2, axis2=-1), axis=-1, keepdims=True)  # (M, 3, 1)
    ridge = jnp.finfo(dtype).eps * 16 * jnp.maximum(scale, jnp.finfo(dtype).tiny)
    system = gram + (off + ridge)[..., :, None] * jnp.eye(4, dtype=dtype)[None, None]
    solved = jnp.linalg.solve(system, rhs[..., None])[..., 0]  # (M, 3, 4)
    colors = jnp.where(free[:, :, None] > 0, jnp.swapaxes(solved, 1, 2), fixed_colors)
    residual = jnp.concatenate([
        (jnp.sum(basis * colors[material], axis=1) - target).reshape(-1)
        for basis, material, target in cached
    ])
    return {f: colors[:, i] for i, f in enumerate(_LINEAR)}, residual


def _outer_residual(y, problem):
    return project(y.get("shininess"), problem)[1]


def _solve_and_project(y0, problem, solver, max_steps):
    if not y0:  # No free shininess: one projection is the whole fit.
        y, result, steps = y0, optx.RESULTS.successful, jnp.array(0, jnp.int32)
    else:
        sol = optx.least_squares(
            _outer_residual, solver, y0, args=problem, max_steps=max_steps, throw=False
        )
        y, result, steps = sol.value, sol.result, sol.stats["num_steps"]
    return y, result, steps, project(y.get("shininess"), problem)[0]


_solve_jit = eqx.filter_jit(_solve_and_project)


def fit_varpro(scene, problem: Problem, *, rtol, atol, max_steps, dtype, noise_sigma, targets):
    """`fit(..., solver="varpro")`: see the module docstring."""
    from ._fit import _default_tolerance, _fit_problem, finish

    if problem.free.lights:
        raise dl.InputError(
            "solver: varpro fits material colours in closed form with the light colours fixed; "
            "with free light colours the model is bilinear (use lm)"
        )
    rtol = _default_tolerance(dtype) if rtol is None else rtol
    atol = _default_tolerance(dtype) if atol is None else atol
    max_steps = 256 if max_steps is None else max_steps
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    y0 = {k: v for k, v in initial_params(problem, None).items() if k == "shininess"}
    start = time.perf_counter()
    compiled = _solve_jit.lower(y0, problem, solver, max_steps).compile()
    compile_seconds = time.perf_counter() - start
    start = time.perf_counter()
    y, result, steps, colors = jax.block_until_ready(compiled(y0, problem, solver, max_steps))
    seconds = time.perf_counter() - start
    theta = natural(y)
    for field, indices in problem.free.materials:
        if field != "shininess":
            theta[field] = colors[field][jnp.asarray(indices)]
    if any(bool(jnp.any(theta[f] < 0)) for f in theta if f != "shininess"):
        # The unconstrained projection put a colour below zero (noise on a near-zero truth):
        # polish with the constrained LM from the projected point, colours clipped at 0.
        fields = [f for f, _ in problem.free.materials]
        values = [
            getattr(problem.fixed, f).at[jnp.asarray(ix)].set(
                theta[f] if f == "shininess" else jnp.maximum(theta[f], 0.0)
            )
            for f, ix in problem.free.materials
        ]
        start_point = eqx.tree_at(lambda m: [getattr(m, f) for f in fields], problem.fixed, values)
        return _fit_problem(
            scene, eqx.tree_at(lambda p: p.fixed, problem, start_point), "lm", "varpro+lm",
            rtol=rtol, atol=atol, max_steps=max_steps, learning_rate=0.0, dtype=dtype,
            noise_sigma=noise_sigma, history=False, progress=False, targets=targets,
        )
    return finish(
        scene, problem, theta, result=optx.RESULTS[result], iterations=int(steps),
        solver_name="varpro", seconds=seconds, compile_seconds=compile_seconds, dtype=dtype,
        noise_sigma=noise_sigma, history=[], targets=targets,
    )
