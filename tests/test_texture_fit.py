"""Fitting textures: a known texture recovered per texel from the `textured` preset, the
probed standard errors against the dense inverse and against the scatter of noisy fits,
texels no pixel sees, the result's files and the options that cannot apply."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.ndimage
import scipy.sparse
import scipy.sparse.linalg
from helpers import dataset

import data_synth
import difflight as dl
import fitting
import fitting._texels as tex
from fitting._params import resolve_free
from fitting._problem import build_problem


SIZE = (40, 40)  # a 40x40 colour texture and a 5x5 specular one, four 40x40 views


def _exact(folder):
    with jax.enable_x64(True):
        truth = dl.load_scene(folder / "scene.json")
        return truth, [np.asarray(t) for t in truth.render()]


@pytest.fixture(scope="module")
def fitted():
    folder = dataset("textured", SIZE)
    truth, exact = _exact(folder)
    scene = data_synth.neutral_scene(folder / "scene.json")
    return folder, truth, scene, fitting.fit(scene, exact)


def test_fit_recovers_a_known_texture(fitted):
    """From flat neutral textures, every observed texel of both textures, the ambient colour
    and the shininess come back to 1e-6 relative on exact targets."""
    _, truth, _, result = fitted
    assert result.converged, result.reason
    truth_textures = {"print": {f: np.asarray(truth.textures.get(0, f).texels)
                                for f in ("diffuse", "specular")}}
    errors = fitting.texture_errors(result, truth_textures)
    assert set(errors) == {"print.diffuse", "print.specular"}
    for name, e in errors.items():
        assert e["max"] < 1e-6, (name, e)
        assert e["observed"] > 0.9 * np.prod(result.textures["print"][name[6:]].texture.shape)
    np.testing.assert_allclose(result.materials["print"].shininess, 40.0, rtol=1e-6)
    np.testing.assert_allclose(result.materials["print"].ambient, 0.05, rtol=1e-6)
    table = fitting.parameter_table(result, None, truth_textures=truth_textures)
    assert "print.diffuse: 40x40 texture" in table and "relative error max" in table
    fitted_diffuse = result.textures["print"]["diffuse"]
    counts = (f"{int(fitted_diffuse.observed.sum())} of 1600 texels observed, "
              f"{int(np.isfinite(fitted_diffuse.std_errors).all(axis=-1).sum())} determined")
    assert counts in table


def test_result_files_round_trip_into_a_scene(fitted, tmp_path):
    """`save` writes the textures as EXR beside the JSON, whose materials block points to
    them: pasted into the scene file, it renders the fit."""
    folder, truth, _, result = fitted
    result.save(tmp_path / "result.json")
    saved = json.loads((tmp_path / "result.json").read_text())
    diffuse = saved["materials"]["print"]["diffuse"]
    assert diffuse["texture"] == "result.print.diffuse.exr"
    saved_errors = dl.read_image(tmp_path / "result.print.diffuse.std_error.exr",
                                 allow_nonfinite=True).pixels
    # Bit for bit as float32, NaN (no standard error) included.
    np.testing.assert_array_equal(
        saved_errors, result.textures["print"]["diffuse"].std_errors.astype(np.float32))
    assert (tmp_path / "result.print.specular.observed.png").is_file()
    assert saved["textures"]["print.diffuse"]["observed_texels"] > 0
    se = result.textures["print"]["diffuse"].std_errors
    assert (saved["textures"]["print.diffuse"]["determined_texels"]
            == int(np.isfinite(se).all(axis=-1).sum()))
    data = json.loads((folder / "scene.json").read_text())
    data["materials"] = saved["materials"]
    for view in data["views"]:
        view.pop("target")
    (tmp_path / "sheet.obj").write_text((folder / "sheet.obj").read_text())
    (tmp_path / "scene.json").write_text(json.dumps(data))
    with jax.enable_x64(True):
        again = dl.load_scene(tmp_path / "scene.json").render()
        want = truth.render()
    for a, b in zip(again, want):
        np.testing.assert_allclose(a, b, atol=2e-6)  # float32 EXR texels


def _colored(folder, out):
    """A copy of a `textured` dataset in `out` with coloured lights (the preset's are grey):
    diffuse and specular colours differing by channel and by view."""
    shutil.copytree(folder, out, dirs_exist_ok=True)
    data = json.loads((out / "scene.json").read_text())
    for k, view in enumerate(data["views"]):
        for light in view["lights"]:
            light["diffuse"] = [0.9, 0.6, 0.3] if k % 2 else [0.3, 0.7, 0.5]
            light["specular"] = [0.5, 0.8, 0.6]
    (out / "scene.json").write_text(json.dumps(data))
    return out


def _small_problem(folder, targets, free=("diffuse", "specular", "shininess"), smoothness=0.0,
                   factored=False, weights=None):
    """The staged problem; `factored`: its fixed textures factored however small (by default
    these small ones are solved by CG, as the library does below `FACTOR_TEXELS`)."""
    scene = data_synth.neutral_scene(folder / "scene.json")
    user = resolve_free(free, scene.material_names)
    problem = build_problem(scene, targets, free=tex.textured_free(scene, free),
                            weights=weights)
    return tex.stage_textured(scene, problem, user, scene.gbuffers(), smoothness,
                                  factor_texels=0 if factored else tex.FACTOR_TEXELS)


def _dense_normal(staged, y):
    """`A^T A` per channel `(U, 3, U)`, column by column from the pixel-wise products `A`
    and `A^T` (not from the assembled entries the solver uses), free unknowns only."""
    bases = tex.light_bases(staged, tex.shininess_at(staged, y))
    mask = staged.free_mask
    mv = lambda v: tex.apply_transpose(staged, bases, tex.apply(staged, bases,
                                                                           v * mask)) * mask
    u = staged.size
    return jax.lax.map(lambda e: mv(jnp.broadcast_to(e, (3, u))), jnp.eye(u), batch_size=256)


def _check_assembly(staged):
    """The assembled entries times a random vector are `A^T (A v)` computed pixel by pixel,
    as is the sparse matrix built from them (the standard errors' direct solves), and their
    diagonal is A's squared column norms."""
    with jax.enable_x64(True):
        y = jnp.log(jnp.array([30.0]))[:len(staged.shininess_free)]
        dense = np.asarray(_dense_normal(staged, y))
        normal = tex.normal_entries(staged, tex.light_bases(
            staged, tex.shininess_at(staged, y)))
        v = jnp.asarray(np.random.default_rng(0).normal(size=(3, staged.size)))
        got = np.asarray(tex.normal_product(staged, normal, v * staged.free_mask)
                         * staged.free_mask)
        diagonal = np.asarray(tex.normal_diagonal(staged, normal)) * np.asarray(staged.free_mask)
        sparse = [m @ np.asarray(v * staged.free_mask)[c]
                  for c, m in enumerate(tex.sparse_normal(staged, normal))]
    want = np.einsum("ucw,cu->cw", dense, np.asarray(v))
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
    np.testing.assert_allclose(np.stack(sparse), want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
    np.testing.assert_allclose(diagonal, np.einsum("ucu->cu", dense), rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("free", [("diffuse", "specular", "shininess"),
                                  ("ambient", "diffuse", "specular", "emission", "shininess"),
                                  ("diffuse",)])
@pytest.mark.parametrize("colored", [False, True])
def test_assembled_normal_matrix_is_a_transpose_a(free, colored, tmp_path):
    """The assembled entries (moving lobe or not, constants and textures coupled) against
    the pixel-wise operator (`_check_assembly`): one channel's under the preset's grey
    lights, each channel's own under coloured ones."""
    folder = dataset("textured", SIZE)
    if colored:
        folder = _colored(folder, tmp_path)
    _, exact = _exact(folder)
    with jax.enable_x64(True):
        staged = _small_problem(folder, exact, free)
    assert staged.channels == (3 if colored else 1)
    _check_assembly(staged)


@pytest.mark.parametrize("factored", [False, True])
def test_projection_jacobians_match_finite_differences(factored):
    """The projection's Jacobians by log-shininess (variable projection's, the tangents the
    outer solver gets) against central differences of the projection, away from the truth
    (the residual's term counts); and solves started from another point's projection and
    Jacobians (the outer solve's warm start) reach the same values in fewer CG steps; with
    the colour texture by CG or factored (the Jacobians' solves batched into one host
    call)."""
    folder = dataset("textured", SIZE)
    _, exact = _exact(folder)
    with jax.enable_x64(True):
        staged = _small_problem(folder, exact, factored=factored)
        assert bool(staged.factored) == factored
        settings = tex.CGSettings()
        y, h = jnp.log(jnp.array([25.0])), 1e-5
        cold = (y, staged.start, jnp.zeros((1, *staged.start.shape)))
        linearized = lambda t, warm=cold: tex.linearized(t, staged, warm, settings)
        (x, r, jac_x, jac_r, steps), (dx, dr, *_) = jax.jvp(linearized, (y,), (jnp.ones(1),))
        plus, minus = (tex.project(y + h * s, staged)[:2] for s in (1.0, -1.0))
        there = jnp.log(jnp.array([25.5]))
        near = linearized(there, (there, *cold[1:]))
        warm = linearized(y, (there, near[0], near[2]))
    for got, jac, want in ((dx, jac_x[0], (plus[0] - minus[0]) / (2 * h)),
                           (dr, jac_r[0], (plus[1] - minus[1]) / (2 * h))):
        scale = np.abs(np.asarray(want)).max()
        np.testing.assert_allclose(np.asarray(got), want, atol=1e-6 * scale)
        np.testing.assert_allclose(np.asarray(jac), want, atol=1e-6 * scale)
    # The projection's solves stop at 1e-12, the Jacobians' at 1e-8 (of the right-hand side).
    for cold_value, warm_value, tolerance in zip((x, r, jac_x, jac_r), warm[:4],
                                                 (1e-9, 1e-9, 1e-6, 1e-6)):
        scale = np.abs(np.asarray(cold_value)).max()
        np.testing.assert_allclose(np.asarray(warm_value), cold_value, atol=tolerance * scale)
    assert int(warm[4]) < int(steps), (int(warm[4]), int(steps))


@pytest.mark.parametrize("free, factored, colored, smoothness", [
    (("diffuse", "specular", "shininess"), False, False, 0.0),
    (("diffuse", "specular", "shininess"), True, False, 0.0),
    (("diffuse", "specular", "shininess"), True, True, 0.0),
    (("diffuse", "specular", "shininess"), True, False, 1e-3),
    (("diffuse",), False, False, 0.0),
    (("diffuse",), True, False, 0.0),
])
def test_projection_is_the_dense_least_squares_solution(free, factored, colored, smoothness,
                                                        tmp_path):
    """The projection (CG on the assembled normal matrix, the free blocks' share of `A
    start` taken through it) against a dense solve built from the pixel-wise `A`, the
    fixed blocks' light (a fixed specular texture) on the target's side; with the colour
    texture factored and the rest by CG on the Schur complement (with no free unknown
    left to iterate: one factored solve), under grey lights (one factorization) and
    coloured ones (one per channel), with a smoothness prior."""
    folder = dataset("textured", (16, 16))
    folder = _colored(folder, tmp_path) if colored else folder
    _, exact = _exact(folder)
    with jax.enable_x64(True):
        staged = _small_problem(folder, exact, free, smoothness, factored)
        assert (staged.channels, bool(staged.factored)) == (3 if colored else 1, factored)
        y = jnp.log(jnp.array([30.0]))[:len(staged.shininess_free)]
        x, _, steps = tex.project(y, staged)
        x = np.asarray(x)
        dense = np.asarray(_dense_normal(staged, y))
        if smoothness:
            prior = lambda e: smoothness * tex.laplacian(staged, e * staged.free_mask)
            dense = dense + np.asarray(jax.lax.map(
                lambda e: prior(jnp.broadcast_to(e, (3, staged.size))) * staged.free_mask,
                jnp.eye(staged.size), batch_size=256))
        bases = tex.light_bases(staged, tex.shininess_at(staged, y))
        fixed = staged.start * (1.0 - staged.free_mask)
        left = [v.target - a for v, a in zip(staged.views,
                                             tex.apply(staged, bases, fixed))]
        rhs = np.asarray(tex.apply_transpose(staged, bases, left) * staged.free_mask)
    start = np.asarray(staged.start)
    assert np.any(np.asarray(staged.free_mask) == 0) == (free == ("diffuse",))
    # With the colour texture the only free block, factored, no CG step is taken.
    assert (int(steps) == 0) == (factored and free == ("diffuse",))
    for c in range(3):
        normal = dense[:, c, :]
        seen = np.diag(normal) > 0
        want = start[c].copy()
        want[seen] = np.linalg.solve(normal[np.ix_(seen, seen)], rhs[c, seen])
        np.testing.assert_allclose(x[c], want, atol=1e-8 * np.abs(want).max())


def test_a_factored_texture_solves_for_the_texels_the_solve_counts():
    """Texels read only by pixels weighted 1e-14 (a square of UV space in every view) have
    diagonals above zero but below `FAINT` of the ambient constant's (a sum over every
    pixel): the solve leaves them at their start (`determined`), so the colour texture's
    factorization must hold exactly the others. One that held them too solved a system
    whose right-hand side it no longer fitted: at 1024^2 from 8 views at 512^2 it came out
    at 1e14 through a direction only its ridge held. The projection is the dense solve
    over the counted unknowns."""
    folder = dataset("textured", SIZE)
    _, exact = _exact(folder)
    scene = data_synth.neutral_scene(folder / "scene.json")
    weights = []
    for g in scene.gbuffers():
        inside = np.all((g.uv > 0.3) & (g.uv < 0.5), axis=-1) & g.mask
        weights.append(np.where(inside, 1e-14, 1.0))
    free = ("ambient", "diffuse", "specular", "shininess")
    with jax.enable_x64(True):
        staged = _small_problem(folder, exact, free, factored=True, weights=weights)
        y = jnp.log(jnp.array([30.0]))
        normal = tex.normal_entries(staged, tex.light_bases(
            staged, tex.shininess_at(staged, y)))
        diagonal = np.asarray(tex.prior_diagonal(staged, normal))
        seen = np.asarray(tex.determined(staged, jnp.asarray(diagonal)))
        x, _, _ = tex.project(y, staged)
        dense = np.asarray(_dense_normal(staged, y))[:, 0, :]
        bases = tex.light_bases(staged, tex.shininess_at(staged, y))
        fixed = staged.start * (1.0 - staged.free_mask)
        left = [v.target - a for v, a in zip(staged.views,
                                             tex.apply(staged, bases, fixed))]
        rhs = np.asarray(tex.apply_transpose(staged, bases, left) * staged.free_mask)[0]
    (k,) = staged.factored
    texture = staged.blocks[k]
    rows = slice(texture.offset, texture.offset + texture.size)
    faint = (diagonal[0, rows] > 0) & ~seen[0, rows]
    assert faint.sum() >= 4, faint.sum()
    (index,) = staged.factors.index
    np.testing.assert_array_equal(index, texture.offset + np.flatnonzero(seen[0, rows]))
    want = np.asarray(staged.start)[0].copy()
    counted = seen[0]
    want[counted] = np.linalg.solve(dense[np.ix_(counted, counted)], rhs[counted])
    np.testing.assert_allclose(np.asarray(x)[0], want, atol=1e-8 * np.abs(want).max())


@pytest.mark.parametrize("shift, converged", [(1e-12, True), (1e-8, True), (1e-6, False)])
def test_outer_solve_stops_where_the_newton_step_is_within_tolerance(shift, converged):
    """The outer solve's own stopping test: the Gauss-Newton step from the last accepted
    point (its Jacobian and residual), against `max(t, NEWTON_FINISH sqrt(t))` for `t =
    atol + rtol |y|` (about 2e-7 here), whatever the residual's noise orthogonal to the
    Jacobian (the projections' solves leave such noise: each residual entry moves by more
    than `atol` from point to point); the step it would take, exactly."""
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        jac_r = rng.normal(size=(2, 500))
        noise = rng.normal(size=500) * 1e-6
        noise -= jac_r.T @ np.linalg.lstsq(jac_r.T, noise, rcond=None)[0]  # orthogonal to J
        residual = jac_r.T @ np.array([shift, -shift]) + noise
        y = jnp.log(jnp.array([40.0, 200.0]))
        solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)
        aux = (y, None, None, jnp.asarray(jac_r), jnp.asarray(residual), None)
        finished, step = tex.newton_finished(solver, aux)
    assert bool(finished) == converged
    np.testing.assert_allclose(step, [-shift, shift], rtol=1e-6)


def _random_textured(tmp_path):
    """`--random`'s scene 5 with textures: one 32x32 view of three UV spheres, m0 under a 4x8
    colour texture whose highlight tells nothing (the projected RMSE is below 1e-12 at any
    shininess from 30 to 3000, the true one 389), m1 under 4x8 colour and 1x2 specular
    textures, m2 out of view."""
    (path,) = data_synth.write_random(1, tmp_path, seed=5, size=(32, 32), textures=True)
    return path


def test_each_shininess_moves_its_own_pixels_and_the_solves_converge(tmp_path):
    """Levenberg-Marquardt's steps take `J^T J` as diagonal (`solve_textured`): with two
    free shininess values, no row of the projected residual's Jacobian moves with both. And
    the projection's CG solve converges on this scene, where tile blocks are singular
    (texels read only in sums at the spheres' poles): with the tiles shifted by 1e-12 of
    their largest entry it ran 4000 steps without reaching 1e-6."""
    path = _random_textured(tmp_path)
    _, exact = _exact(path)
    with jax.enable_x64(True):
        staged = _small_problem(path, exact, free=fitting.DEFAULT_FREE)
        assert len(staged.shininess_free) == 2
        y = jnp.log(jnp.array([30.0, 300.0]))
        cold = (y, staged.start, jnp.zeros((2, *staged.start.shape)))
        *_, jac_r, steps = tex.linearized(y, staged, cold, tex.CGSettings())
    moves = np.abs(np.asarray(jac_r)) > 0
    assert moves[0].any() and moves[1].any() and not (moves[0] & moves[1]).any()
    assert int(steps) < 300, int(steps)


@pytest.mark.parametrize("free", [fitting.DEFAULT_FREE, ("diffuse", "shininess")])
def test_start_grid_losses_are_the_pixels_sums_of_squares(tmp_path, free):
    """The start grid ranks each material's projected loss, computed through the normal
    matrix (`x^T N x - 2 x^T A^T b' + |b'|^2`): the per-material sums of squares of the
    pixels' residuals `A x - b`, at a rough projection (any `x`: an identity), on
    `_random_textured` (three materials, one out of view), with every colour free and with
    fixed (moving) specular textures."""
    path = _random_textured(tmp_path)
    _, exact = _exact(path)
    with jax.enable_x64(True):
        staged = _small_problem(path, exact, free=free)
        for value in (3.0, 6.0):
            y = jnp.full((len(staged.shininess_free),), value)
            losses, x = tex.material_losses(staged, y, staged.start)
            bases = tex.light_bases(staged, tex.shininess_at(staged, y))
            want = np.zeros(staged.shininess.shape)
            for view, image in zip(staged.views, tex.apply(staged, bases, x)):
                material = np.asarray(view.terms.material.reshape(view.blend.shape)[:, 0])
                np.add.at(want, material, np.sum(np.asarray(image - view.target) ** 2, axis=0))
            # The identity's cancellation leaves ~1e-15 of the targets' squares.
            floor = 1e-13 * sum(float(np.sum(np.asarray(v.target) ** 2)) for v in staged.views)
            np.testing.assert_allclose(losses, want, rtol=1e-9, atol=floor)
            assert want.max() > 1e3 * floor

def test_a_random_textured_scene_fits_what_it_shows_and_names_what_it_cannot(tmp_path):
    """On `_random_textured`: the fit converges; m1's ambient colour and shininess are the
    truth; m0's ambient colour and shininess, which the targets do not determine, are
    listed as undetermined with NaN standard errors (noise-free data: the floor of
    `identify` tells them), every reported colour at least 0 (the fit raised on m0's
    negative ambient colour before); and every texel reported with a standard error is the
    truth: m0's colour texels, which its ambient colour trades with, are all undetermined
    (six of them were reported with standard errors and off by up to 60% while the
    ambient's direction only the solves' ridge held)."""
    path = _random_textured(tmp_path)
    truth, exact = _exact(path)
    result = fitting.fit(data_synth.neutral_scene(path / "scene.json"), exact)
    assert result.converged, result.reason
    true = dict(zip(truth.material_names, dl.unstack_materials(truth.materials)))
    np.testing.assert_allclose(result.materials["m1"].ambient, true["m1"].ambient, rtol=1e-6)
    np.testing.assert_allclose(result.materials["m1"].shininess, true["m1"].shininess,
                               rtol=1e-6)
    unsure = {p for entry in result.undetermined for p in entry["parameters"]}
    assert {"m0.ambient", "m0.shininess"} <= unsure
    assert not {"m1.ambient", "m1.shininess"} & unsure
    assert np.isnan(result.std_errors["m0"]["shininess"])
    assert np.all(np.isnan(result.std_errors["m0"]["ambient"]))
    assert np.isfinite(result.std_errors["m1"]["shininess"])
    names = truth.material_names
    for name, fields in result.textures.items():
        for field, fitted in fields.items():
            want = np.asarray(truth.textures.get(names.index(name), field).texels)
            reported = np.isfinite(fitted.std_errors)
            np.testing.assert_allclose(np.asarray(fitted.texture.texels)[reported], want[reported],
                                       rtol=1e-6, atol=1e-9)
    assert not np.isfinite(result.textures["m0"]["diffuse"].std_errors).any()
    assert np.isfinite(result.textures["m1"]["diffuse"].std_errors).sum() > 50


def test_rough_far_points_reach_the_exact_schedule_answer(monkeypatch):
    """The outer solve's points far from the last accepted one solved roughly (the default
    `CGSettings(loosest=1e-6)`) end where solving every point to 1e-12 ends, in fewer CG
    steps."""
    folder = dataset("textured", SIZE)
    _, exact = _exact(folder)
    steps = []
    with jax.enable_x64(True):
        staged = _small_problem(folder, exact)
        solve = tex.solve

        def counted(*args, **kwargs):
            out = solve(*args, **kwargs)
            jax.debug.callback(steps[-1].append, out[1])
            return out

        monkeypatch.setattr(fitting._texels.projection, "solve", counted)
        results = []
        for settings in ({}, {"settings": tex.CGSettings()}):
            steps.append([])  # each call traces anew (its settings are static)
            results.append(tex.solve_textured(staged, optx.LevenbergMarquardt(1e-10, 1e-10),
                                                  max_steps=100, multistart=False, **settings))
    jax.clear_caches()  # no later solve reuses the programs that count
    (rough, y_rough, *_), (exact_x, y_exact, *_) = results
    np.testing.assert_allclose(np.asarray(y_rough), y_exact, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(rough), exact_x,
                               atol=1e-9 * np.abs(np.asarray(exact_x)).max())
    assert sum(map(int, steps[0])) < 0.8 * sum(map(int, steps[1])), steps


def test_outer_solve_stops_where_a_projection_runs_out_of_cg_steps():
    """A projection whose CG solve stops at its step limit ends the outer solve at that
    point (its noise no further point removes; `fit` then reports that the CG solve did not
    converge); with the limit raised, the same solve takes several points."""
    folder = dataset("textured", SIZE)
    _, exact = _exact(folder)
    solver = optx.LevenbergMarquardt(1e-10, 1e-10)
    with jax.enable_x64(True):
        staged = _small_problem(folder, exact)
        outs = [tex.solve_textured(staged, solver, max_steps=100, multistart=False,
                                       settings=tex.CGSettings(max_steps=limit))
                for limit in (3, 4000)]
    (_, _, _, steps, cg_steps, *_), (_, _, _, free_steps, free_cg, *_) = outs
    assert steps == 1 and cg_steps == 3, (steps, cg_steps)
    assert free_steps > 2 and free_cg < 4000, (free_steps, free_cg)


@pytest.mark.parametrize("shape, wrap, filter, kinds", [
    ((16, 16), "repeat", "linear", ["stencil 1x1"] * 4),
    ((16, 16), "clamp", "linear", ["stencil 1x1"] * 4),
    ((16, 16), "clamp", "nearest", ["stencil 1x1"] * 4),
    ((8, 4), "repeat", "linear", ["stencil 1x1", "stencil 2x4", "transpose", "stencil 1x1"]),
    ((8, 4), "clamp", "nearest", ["stencil 1x1", "stencil 2x4", "transpose", "stencil 1x1"]),
    ((5, 5), "repeat", "linear", ["stencil 1x1", "ELL", "ELL", "stencil 1x1"]),
])
def test_texture_couplings_by_stencil_or_ell(tmp_path, shape, wrap, filter, kinds):
    """A specular texture beside the 16x16 colour one (four 16x16 views), as large, coarser
    by whole factors, or neither (its wrap and filter varied): the couplings colour-colour,
    colour-specular, specular-colour and specular-specular are stencils (strided by the
    factors), their transposes, or ELL, and every product is `A^T A v` as the pixel-wise
    operator computes it."""
    shutil.copytree(dataset("textured", (16, 16)), tmp_path, dirs_exist_ok=True)
    gloss = np.random.default_rng(1).uniform(0.2, 0.8, (*shape, 3))
    dl.write_image(tmp_path / "gloss.exr", gloss)
    data = json.loads((tmp_path / "scene.json").read_text())
    data["materials"]["print"]["specular"] = {"texture": "gloss.exr", "wrap": wrap,
                                              "filter": filter}
    (tmp_path / "scene.json").write_text(json.dumps(data))
    _, exact = _exact(tmp_path)
    with jax.enable_x64(True):
        staged = _small_problem(tmp_path, exact)
    kind = lambda c: ("transpose" if c.partner is not None else
                      f"stencil {c.stride[0]}x{c.stride[1]}" if c.stencil else "ELL")
    assert [kind(c) for c in staged.couplings] == kinds
    _check_assembly(staged)


@pytest.mark.parametrize("shape, wrap", [((5, 3), "repeat"), ((5, 3), "clamp"),
                                         ((1, 4), "repeat"), ((2, 1), "clamp")])
def test_smoothness_prior_against_its_pair_list(tmp_path, shape, wrap):
    """The smoothness prior's Laplacian product, residual rows and diagonal (computed from
    rolls and slices of each texture) against the same from the list of 4-neighbour pairs
    (`prior_edges`, as the standard errors' sparse matrix takes them): the 16x16 colour
    texture repeats, the specular one is odd-sized, one texel wide or high, either wrap."""
    shutil.copytree(dataset("textured", (16, 16)), tmp_path, dirs_exist_ok=True)
    dl.write_image(tmp_path / "gloss.exr", np.random.default_rng(1).uniform(0.2, 0.8, (*shape, 3)))
    data = json.loads((tmp_path / "scene.json").read_text())
    data["materials"]["print"]["specular"] = {"texture": "gloss.exr", "wrap": wrap}
    (tmp_path / "scene.json").write_text(json.dumps(data))
    _, exact = _exact(tmp_path)
    smoothness = 0.5
    with jax.enable_x64(True):
        staged = _small_problem(tmp_path, exact, smoothness=smoothness)
        v = np.random.default_rng(2).normal(size=(3, staged.size)) * np.asarray(staged.free_mask)
        normal = tex.normal_at(staged, jnp.log(jnp.array([40.0])))
        laplacian = np.asarray(tex.laplacian(staged, jnp.asarray(v)))
        rows = np.asarray(tex.prior_rows(staged, jnp.asarray(v)))
        prior_diagonal = np.asarray(tex.prior_diagonal(staged, normal)
                                    - tex.normal_diagonal(staged, normal))
    i, j = tex.prior_edges(staged)
    d = v[:, i] - v[:, j]
    want = np.zeros_like(v)
    np.add.at(want, (slice(None), i), d)
    np.add.at(want, (slice(None), j), -d)
    np.testing.assert_allclose(laplacian, want, atol=1e-14)
    np.testing.assert_allclose(rows, np.sqrt(smoothness) * d.reshape(-1), atol=1e-14)
    count = np.bincount(i, minlength=staged.size) + np.bincount(j, minlength=staged.size)
    np.testing.assert_allclose(prior_diagonal, np.broadcast_to(smoothness * count, v.shape),
                               atol=1e-14)


@pytest.mark.parametrize("size, smoothness, colored", [((64, 64), 0.0, False),
                                                     ((40, 40), 1e-3, False),
                                                     ((40, 40), 0.0, True)])
def test_inverse_diagonal_matches_the_dense_inverse(size, smoothness, colored, tmp_path):
    """The diagonal of `(A^T A + lambda L)^-1` (the colour texture probed, the ambient colour
    and the 8x coarser specular texture eliminated exactly) against the inverse of the dense
    normal matrix built column by column from the pixel-wise operator: the colour texels
    within 0.5% (median) and 5% at worst, the coarse unknowns within 1e-4. (Probing every
    texture at once was 26% too high at 64x64, median: through the specular texture a colour
    texel's variance is shared over the specular texel's footprint, 24 texels wide.) The
    preset's lights are grey, so its channels share one factorization; with coloured
    lights each channel has its own, and the approximations are coarser there (weakly lit
    channels couple texels farther apart): the worst colour texel within 30%, the coarse
    unknowns within 1e-3."""
    folder = _colored(dataset("textured", size), tmp_path) if colored else dataset(
        "textured", size)
    _, exact = _exact(folder)
    with jax.enable_x64(True):
        staged = _small_problem(folder, exact, smoothness=smoothness)
        y = jnp.log(jnp.array([40.0]))
        columns = np.asarray(_dense_normal(staged, y))
        if smoothness:
            prior = lambda e: smoothness * tex.laplacian(staged, e * staged.free_mask)
            columns = columns + np.asarray(jax.lax.map(
                lambda e: prior(jnp.broadcast_to(e, (3, staged.size))) * staged.free_mask,
                jnp.eye(staged.size), batch_size=256))
        diagonal, _ = tex.inverse_diagonal(staged, tex.normal_at(staged, y))
    for c in range(3):
        normal = columns[:, c, :]
        seen = np.diag(normal) > 0
        want = np.full(staged.size, np.nan)
        want[seen] = np.diag(np.linalg.inv(normal[np.ix_(seen, seen)]))
        for b in staged.blocks:
            part = slice(b.offset, b.offset + b.size)
            error = (np.abs(diagonal[c, part] - want[part]) / want[part])[seen[part]]
            if b.field == "diffuse":
                # Under the coloured lights the probing's worst texel is 23% off (median
                # 0.09%): a channel lit weakly in some views couples texels farther apart.
                worst = 0.3 if colored else 0.05
                assert np.median(error) < 0.005 and error.max() < worst, np.quantile(
                    error, [0.5, 1])
            else:  # (under the coloured lights the coarse texels' worst is 1.8e-4)
                assert error.max() < (1e-3 if colored else 1e-4), (b.field, error.max())


def test_too_many_coarse_unknowns_are_probed_and_noted(monkeypatch):
    """Past `COARSE_LIMIT` coarse unknowns the coarse texture is probed with the fine one,
    and the result says so."""
    folder = dataset("textured", (16, 16))
    _, exact = _exact(folder)
    scene = data_synth.neutral_scene(folder / "scene.json")
    # The 2x2 specular texture and the ambient colour.
    monkeypatch.setattr(fitting._texels.inverse, "COARSE_LIMIT", 2)
    result = fitting.fit(scene, exact)
    assert result.converged, result.reason
    assert any("print.specular" in n and "probed with the fine ones" in n
               for n in result.notes), result.notes


@pytest.mark.slow
def test_symmetric_inverse_is_the_pseudo_inverse():
    """The Schur complement's inverse from its Cholesky factor where it is well invertible,
    NumPy's `pinv` where it is singular or nearly (the same answer either way)."""
    rng = np.random.default_rng(0)
    m = rng.normal(size=(60, 200))
    invertible = m @ m.T
    np.testing.assert_allclose(tex.symmetric_inverse(invertible),
                               np.linalg.pinv(invertible, hermitian=True), rtol=1e-10,
                               atol=1e-14)
    q, _ = np.linalg.qr(rng.normal(size=(60, 60)))
    for spectrum in (np.r_[np.ones(40), np.zeros(20)], np.geomspace(1.0, 1e-17, 60)):
        matrix = (q * spectrum) @ q.T
        np.testing.assert_array_equal(tex.symmetric_inverse(matrix),
                                      np.linalg.pinv(matrix, hermitian=True))


def test_texel_standard_errors_are_calibrated():
    """Gaussian noise on the targets: the errors of the observed texels, divided by their
    standard errors, cover 95% within 1.96 (within a few percent, over ~1700 texels)."""
    folder = dataset("textured", (32, 32))
    truth, exact = _exact(folder)
    rng = np.random.default_rng(3)
    sigma = 0.01
    noisy = [t + rng.normal(0.0, sigma, t.shape) for t in exact]
    scene = data_synth.neutral_scene(folder / "scene.json")
    result = fitting.fit(scene, noisy, noise_sigma=sigma)
    assert result.converged, result.reason
    fitted = np.asarray(result.textures["print"]["diffuse"].texture.texels)
    true = np.asarray(truth.textures.get(0, "diffuse").texels)
    se = result.textures["print"]["diffuse"].std_errors
    seen = result.textures["print"]["diffuse"].observed
    z = ((fitted - true) / se)[seen]
    coverage = float(np.mean(np.abs(z) < 1.96))
    assert 0.92 < coverage < 0.975, coverage


def test_unseen_texels_keep_their_start_and_a_prior_fills_them():
    """Texels read by no usable pixel (the left half of every view masked) stay at their
    start, are reported, and have no standard error; a smoothness prior fills them from
    their neighbours."""
    folder = dataset("textured", SIZE)
    truth, exact = _exact(folder)
    scene = data_synth.neutral_scene(folder / "scene.json")
    weights = []
    for t in exact:
        w = np.ones(t.shape[:2])
        w[:, : t.shape[1] // 2] = 0.0
        weights.append(w)
    free = {"print": ["diffuse"]}
    result = fitting.fit(scene, exact, free=free, weights=weights)
    seen = result.textures["print"]["diffuse"].observed
    assert 0 < seen.sum() < seen.size
    texels = np.asarray(result.textures["print"]["diffuse"].texture.texels)
    np.testing.assert_array_equal(texels[~seen], 0.5)  # NEUTRAL's diffuse
    assert np.all(np.isnan(result.textures["print"]["diffuse"].std_errors[~seen]))
    assert any("texels of print's diffuse texture are read by no usable pixel" in
               u["description"] for u in result.undetermined)
    smooth = fitting.fit(scene, exact, free=free, weights=weights, texture_smoothness=1e-3)
    filled = np.asarray(smooth.textures["print"]["diffuse"].texture.texels)
    assert np.all(np.isfinite(filled)) and not np.allclose(filled[~seen], 0.5)
    (said,) = [u["description"] for u in smooth.undetermined
               if "texels of print's diffuse texture" in u["description"]]
    assert "set by the texture_smoothness prior" in said and "start values" not in said


@pytest.mark.parametrize("options, match", [
    ({"free_lights": ["diffuse"]}, "free_lights: a texel's colour and the light colour"),
    ({"dtype": "float32"}, "dtype: a textured fit runs in float64"),
    ({"method": "joint"}, "method: joint would hand the solver every texel"),
    ({"devices": jax.devices() * 2}, "devices: a textured fit's solves work on the normal"),
    ({"texture_smoothness": -1.0}, "texture_smoothness: must be"),
])
def test_options_that_cannot_apply_are_errors(options, match):
    folder = dataset("textured", (16, 16))
    scene = data_synth.neutral_scene(folder / "scene.json")
    with pytest.raises(dl.InputError, match=match):
        fitting.fit(scene, **options)


def test_cli_fits_a_textured_preset(tmp_path):
    """`difflight fit` (the console script, x64 off as a user runs it) on a textured dataset
    from flat neutral textures: the table reports each texture against the truth, and the
    textures are written beside the result."""
    folder = dataset("textured", (24, 24))
    out = tmp_path / "r.json"
    script = Path(sys.executable).parent / "difflight"
    done = subprocess.run([str(script), "fit", str(folder / "scene.json"), "--init", "neutral",
                           "-o", str(out)], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "print.diffuse: 24x24 texture" in done.stdout
    assert "relative error max" in done.stdout
    assert (tmp_path / "r.print.diffuse.exr").is_file()


def test_init_file_gives_the_start_textures(tmp_path):
    """`--init FILE`: the scene's textured fields start from the file's textures (here the
    dataset's own scene file, the truth), or flat at a colour the file gives; a texture of
    another size, or one for a field the scene has as one colour, is an error."""
    from fitting._cli import _init_option

    folder = dataset("textured", (24, 24))
    truth, _ = _exact(folder)
    scene = data_synth.neutral_scene(folder / "scene.json")
    started, init = _init_option(str(folder / "scene.json"), scene)
    for field in ("diffuse", "specular"):
        np.testing.assert_array_equal(started.textures.get(0, field).texels,
                                      truth.textures.get(0, field).texels)
    np.testing.assert_allclose(init.ambient, truth.materials.ambient)
    data = json.loads((folder / "scene.json").read_text())
    block = data["materials"]["print"]

    def init_with(**fields):
        path = tmp_path / "init.json"
        path.write_text(json.dumps({"materials": {"print": {**block, **fields}}}))
        return _init_option(str(path), scene)

    for name in ("albedo.exr", "gloss.exr"):
        shutil.copy(folder / name, tmp_path)
    flat, _ = init_with(diffuse=[0.3, 0.2, 0.1])
    np.testing.assert_allclose(flat.textures.get(0, "diffuse").texels,
                               np.broadcast_to([0.3, 0.2, 0.1], (24, 24, 3)))
    dl.write_image(tmp_path / "small.exr", np.full((8, 8, 3), 0.5))
    with pytest.raises(dl.InputError, match=r"materials\.print\.diffuse is a 8x8 texture, "
                                            r"the scene's 24x24"):
        init_with(diffuse={"texture": "small.exr"})
    with pytest.raises(dl.InputError, match=r"materials\.print\.ambient is a texture, but the "
                                            r"scene's print\.ambient is one colour"):
        init_with(ambient={"texture": "albedo.exr"})


@pytest.mark.parametrize("wrap", ["repeat", "clamp"])
@pytest.mark.parametrize("shape, count", [((41, 37), 1), ((41, 37), 4), ((41, 37), 40),
                                          ((5, 3), 2), ((1, 7), 3)])
@pytest.mark.parametrize("seam", [False, True])
def test_reach_widens_a_support_as_a_maximum_filter_does(wrap, shape, count, seam):
    """`reach` (the texels a coarse unknown's column couples to, widened by
    `REACH_MARGIN`) as a maximum filter over the whole texture gives (across the edge where
    it repeats, to the border where it clamps): for random texels, and for a footprint
    across the corner where the edges meet."""
    rng = np.random.default_rng(count)
    texture = tex.Block(0, "diffuse", shape, 1, True, wrap=wrap)
    support = np.zeros(1 + texture.size, bool)
    support[0] = True
    if seam:  # a 3 x 3 footprint around the top left texel
        rows, columns = np.meshgrid(np.arange(-1, 2) % shape[0], np.arange(-1, 2) % shape[1])
        support[1 + rows.ravel() * shape[1] + columns.ravel()] = True
    else:
        support[1 + rng.choice(texture.size, count, replace=False)] = True
    want = support.copy()
    want[1:] = scipy.ndimage.maximum_filter(
        support[1:].reshape(shape).astype(np.uint8), size=2 * tex.REACH_MARGIN + 1,
        mode="wrap" if wrap == "repeat" else "constant").reshape(-1) > 0
    np.testing.assert_array_equal(tex.reach([texture], np.flatnonzero(support)),
                                  np.flatnonzero(want))


def _bilinear_rows(shape: tuple[int, int], uv: np.ndarray, light: np.ndarray
                   ) -> scipy.sparse.csr_matrix:
    """`A`'s rows for a texture of `shape` read by bilinear lookups at `uv` (the texture
    repeating), each pixel's under its own `light`."""
    taps, weights = (np.asarray(a) for a in dl.staging.texture_taps(shape, uv))
    return scipy.sparse.csr_matrix(((weights * light[:, None]).ravel(), (
        np.repeat(np.arange(len(uv)), 4), taps.ravel())), (len(uv), shape[0] * shape[1]))


def _fill(factor) -> int:
    return factor.L.nnz + factor.U.nnz


def test_nested_dissection_factors_textures_with_less_fill():
    """The nested-dissection order (from the unknowns' positions) is a permutation, its
    factorization solves the matrix, and it fills in less than SuperLU's own
    minimum-degree order: a colour texture alone, and beside an 8x coarser specular one
    read by the same pixels (each coarse texel coupled to a patch of fine ones across the
    cuts); two materials' textures and a constant factor together."""
    rng = np.random.default_rng(3)
    (h, w), (hc, wc) = (96, 128), (12, 16)
    uv = rng.random((3 * h * w, 2))
    a = _bilinear_rows((h, w), uv, rng.uniform(0.2, 1.0, len(uv)))
    coarse = _bilinear_rows((hc, wc), uv, rng.uniform(0.0, 0.5, len(uv)))
    blocks = (tex.Block(0, "diffuse", (h, w), 0, True),
              tex.Block(0, "specular", (hc, wc), h * w, True),
              tex.Block(1, "diffuse", (8, 8), h * w + hc * wc, True),
              tex.Block(0, "ambient", None, h * w + hc * wc + 64, True))
    size = blocks[-1].offset + 1
    staged = tex.TexturedProblem(
        views=(), couplings=(), fixed_entries=(), tiles=(), fixed_tile_inverses=(),
        start=jnp.zeros((3, size)), free_mask=jnp.ones((1, size)),
        shininess=jnp.ones(2), fields=("ambient", "diffuse", "specular"), shininess_free=(),
        blocks=blocks)
    position = tex.positions(staged, np.arange(size))
    np.testing.assert_allclose(position[[0, h * w - 1, h * w]], [
        (0.5 / w, 0.5 / h), ((w - 0.5) / w, (h - 0.5) / h), (0.5 / wc, 0.5 / hc)])
    assert np.all(position[blocks[2].offset:blocks[3].offset, 0] > 2.0)
    np.testing.assert_allclose(position[-1], (0.5, 0.5))
    for rows in (a, scipy.sparse.hstack([a, coarse])):
        matrix = (rows.T @ rows).tocsr()
        n = matrix.shape[0]
        order = tex.nested_dissection(matrix, position[:n])
        np.testing.assert_array_equal(np.sort(order), np.arange(n))
        factor = tex.Factor(matrix, position[:n])
        rhs = rng.standard_normal((n, 3))
        np.testing.assert_allclose(matrix @ factor.solve(rhs), rhs, atol=1e-8)
        minimum_degree = scipy.sparse.linalg.splu(
            matrix.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
            options={"SymmetricMode": True})
        assert _fill(factor.lu) < 0.9 * _fill(minimum_degree), (n, _fill(factor.lu),
                                                                 _fill(minimum_degree))
    # With a second material's texture and a constant read with the first: one matrix.
    other = _bilinear_rows((8, 8), rng.random((256, 2)), np.ones(256))
    light = scipy.sparse.csr_matrix(rng.random((len(uv), 1)))
    rows = scipy.sparse.bmat([[a, coarse, None, light], [None, None, other, None]])
    matrix = (rows.T @ rows).tocsr()
    factor = tex.Factor(matrix, position)
    rhs = rng.standard_normal(size)
    np.testing.assert_allclose(matrix @ factor.solve(rhs), rhs, atol=1e-8)


def test_a_fit_whose_solves_ran_off_is_not_converged(monkeypatch):
    """Texels whose residual exceeds that of every free colour at zero (no least-squares
    solution leaves more) are a solve that ran off: the fit says so instead of reporting a
    converged answer (at 1024^2 one stopped at a shininess of 5e276, RSS 3.5e22)."""
    folder = dataset("textured", SIZE)
    _, exact = _exact(folder)
    solve = tex.solve_textured

    def ran_off(*args, **kwargs):
        solved = solve(*args, **kwargs)
        return solved._replace(x=solved.x * 1e6, residual=solved.residual + 1e3)

    monkeypatch.setattr(fitting._texels.fit, "solve_textured", ran_off)
    result = fitting.fit(data_synth.neutral_scene(folder / "scene.json"), exact)
    assert not result.converged
    assert "ran off" in result.reason


@pytest.mark.slow
def test_texels_reported_determined_are_right_along_the_seam(tmp_path):
    """On exact targets every texel reported determined is within 1e-6 relative, along the
    seam a repeat wrap joins too (texels few pixels read, near the factorizations' ridge:
    120 of them were reported determined and off by up to 277% before the solution's
    refinement and the tighter ridge share); a 128² texture from eight 64² views."""
    # The preset's sheet and its files for 128² views (a 128² colour texture), seen from
    # eight 64² views.
    scene = data_synth.more_views(data_synth.preset_scene("textured", size=(64, 64)), 8)
    folder = data_synth.write_dataset(
        scene, tmp_path / "eight", preset="textured",
        extra_files=data_synth.preset_files("textured", size=(128, 128)))
    truth, exact = _exact(folder)
    result = fitting.fit(data_synth.neutral_scene(folder / "scene.json"), exact)
    assert result.converged, result.reason
    true = data_synth.load_truth_textures([folder / "view0.exr"])["print"]
    for field, fitted in result.textures["print"].items():
        determined = np.isfinite(fitted.std_errors)
        assert determined.mean() > 0.99, (field, determined.mean())
        error = np.abs(np.asarray(fitted.texture.texels) - true[field]) / np.abs(true[field])
        assert error[determined].max() < 1e-6, (field, error[determined].max())
        assert np.all(fitted.std_errors[determined] > 0), field
