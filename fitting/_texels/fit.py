"""`fit_textured`: `fitting.fit` for a scene with textures, staged, solved, analysed and
reported as a `FitResult`.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np

import difflight as dl

from .._analysis import STEP_ADVICE, FitResult, TextureFit, solver_reason
from .._identify import THRESHOLD
from .._params import MATERIAL_FIELDS, resolve_free
from .._problem import build_problem
from .._solvers import History
from . import inverse
from .analysis import analyse_textured
from .driver import solve_textured, textured_start
from .factor import RIDGE
from .inverse import coarse_textures, fine_blocks
from .normal import FAINT
from .projection import CGSettings
from .staging import stage_textured, textured_free


__all__ = ["fit_textured"]


def _undetermined(parameter: str, description: str) -> dict:
    """A `FitResult.undetermined` entry for one parameter on its own."""
    return {"parameters": [parameter], "combination": None, "description": description}


def _undetermined_entry(parameter: str, unsure: np.ndarray, observed: np.ndarray,
                        shape: tuple[int, int] | None) -> dict:
    """`FitResult.undetermined`'s entry for a field some of whose unknowns `unsure` (`(3,
    size)`) the targets do not determine (`analyse_textured`)."""
    channels = "".join(c for c, bad in zip("rgb", unsure.any(axis=1)) if bad)
    if shape is None:
        what = f"its colour (channel{'s' if len(channels) > 1 else ''} {channels})"
    else:
        # Texels as `TextureFit.observed` counts them: observed in every channel.
        what = (f"{int((unsure.any(axis=0) & observed.all(axis=0)).sum())} of its "
                f"{int(observed.all(axis=0).sum())} observed texels (read only in "
                "combinations with others)")
    return _undetermined(parameter, f"the targets do not determine {what}: its standard "
                                    f"error at the noise floor is over {THRESHOLD:g}, or "
                                    f"bounded only by the solves' {RIDGE:g} ridge")


def fit_textured(scene: dl.Scene, targets, *, free, init, weights, clip_level, solver,
                 solver_name: str, max_steps: int, multistart: bool | None,
                 noise_sigma: float | None, smoothness: float, gbuffers, budget, report,
                 clock, history: History | None = None) -> FitResult:
    """`fitting.fit` for a scene with textures (in float64; see the module): stages, solves
    and analyses, and returns the `FitResult` with the fitted textures, their standard
    errors and observed texels."""
    user = resolve_free(free, scene.material_names)
    problem = clock.time("staging", lambda: build_problem(
        scene, targets, free=textured_free(scene, free), init=init, weights=weights,
        clip_level=clip_level, gbuffers=gbuffers, budget=budget, report=report))
    staged = clock.time("staging", lambda: stage_textured(scene, problem, user, gbuffers,
                                                          smoothness, budget=budget))
    y0 = clock.time("multistart", lambda: jax.block_until_ready(
        textured_start(staged, multistart is not False)))
    x, y, result, steps, cg_steps, solved_residual, jacobians, seconds, compile_seconds = (
        solve_textured(staged, solver, max_steps=max_steps, y0=y0, history=history))
    clock.add(compile=compile_seconds, solve=seconds)
    if staged.factors is not None:  # the analysis factors a block of its own
        staged.factors.release()
    # The analysis refines the unknowns and the shininess: its `x`, `y` and residual are the
    # result's.
    x, y, residual, observed, std_errors, shininess_se, unsure, shininess_unsure = clock.time(
        "analysis", lambda: analyse_textured(staged, x, y, jacobians))
    data_rows = sum(v.target.size for v in staged.views)
    rss = float(np.sum(residual[:data_rows] ** 2))
    solved_rss = float(np.sum(np.asarray(solved_residual)[:data_rows] ** 2))
    usable = int(sum(np.count_nonzero(np.asarray(v.sqrt_weight)) for v in staged.views))
    rmse = math.sqrt(rss / max(usable, 1))
    names = scene.material_names
    fixed = jax.tree.map(np.asarray, problem.fixed)
    values = {f: np.array(getattr(fixed, f), np.float64) for f in dl.TEXTURE_FIELDS}
    shininess = np.array(fixed.shininess, np.float64)
    shininess[list(staged.shininess_free)] = np.exp(np.asarray(y))
    textures, std = {}, {}
    undetermined, notes = [], list(report.notes)
    for b in staged.blocks:
        rows = slice(b.offset, b.offset + b.size)
        name = names[b.material]
        if b.free and unsure[:, rows].any():
            undetermined.append(_undetermined_entry(f"{name}.{b.field}", unsure[:, rows],
                                                    observed[:, rows], b.shape))
        if b.shape is None:
            value = x[:, rows][:, 0]
            if np.any(value < 0):
                # A Material's colours are >= 0 (GL's are not clamped, but difflight's
                # scene format takes none below 0): noise on a colour near 0, or one the
                # targets do not determine (then listed as undetermined).
                notes.append(f"{name}.{b.field} came out below 0 "
                             f"({', '.join(f'{v:.3g}' for v in value)}): reported at 0")
            values[b.field][b.material] = np.maximum(value, 0.0)
            if b.free:
                std.setdefault(name, {})[b.field] = std_errors[:, rows][:, 0].tolist()
                if not observed[:, rows].all():
                    undetermined.append(_undetermined(
                        f"{name}.{b.field}", f"read by no usable pixel (or below {FAINT:g} "
                                             "of the material's strongest): left at its "
                                             "start value"))
            continue
        h, w = b.shape
        texels = x[:, rows].T.reshape(h, w, 3)
        texture = scene.textures.get(b.material, b.field).with_texels(texels)
        textures.setdefault(name, {})[b.field] = TextureFit(texture)
        # The colour a report shows for the field (as a scene file's): the texture's mean,
        # at least 0 (texels a few pixels barely read can come out far negative).
        values[b.field][b.material] = np.maximum(texels.reshape(-1, 3).mean(axis=0), 0.0)
        if b.free:
            seen = observed[:, rows].all(axis=0).reshape(h, w)
            textures[name][b.field] = TextureFit(
                texture, std_errors=std_errors[:, rows].T.reshape(h, w, 3), observed=seen)
            if not seen.all():
                # With a prior, the solve sets the texels no pixel reads from their neighbours.
                fate = ("set by the texture_smoothness prior from their neighbours, not "
                        "measured" if smoothness > 0 else "left at their start values")
                undetermined.append(_undetermined(
                    f"{name}.{b.field}", f"{int((~seen).sum())} of {h * w} texels of "
                                         f"{name}'s {b.field} texture are read by no usable "
                                         f"pixel (or below {FAINT:g} of the material's "
                                         f"strongest): {fate}"))
    for k, m in enumerate(staged.shininess_free):
        std.setdefault(names[m], {})["shininess"] = float(shininess_se[k])
        if shininess_unsure[k]:
            undetermined.append(_undetermined(
                f"{names[m]}.shininess", "no pixel's highlight tells it (its standard error "
                                         f"at the noise floor is over {THRESHOLD:g} in log "
                                         "shininess)"))
    materials = dl.unstack_materials(dl.Material(
        **{f: jnp.asarray(v) for f, v in values.items()}, shininess=jnp.asarray(shininess)))
    reason = solver_reason(result, lambda: f"the step limit ({steps} steps) was reached "
                                           f"before the shininess settled: {STEP_ADVICE}")
    if not reason and not (math.isfinite(rss) and np.all(np.isfinite(x))):
        reason = "the loss or the parameters are not finite"
    # A least-squares solution leaves no more than every free colour at zero would: with
    # every unknown block free, the (weighted) targets less the fixed light. More, before
    # the analysis's refinement (which makes it so at any shininess), is a solve that ran
    # off, which would otherwise be reported converged.
    if (not reason and all(b.free for b in staged.blocks)
            and solved_rss > 1.01 * sum(float(np.sum(np.asarray(v.target) ** 2))
                                        for v in staged.views)):
        reason = ("the texel solves ran off: the residual exceeds that of every free colour "
                  "at zero (texels or a highlight seen too little to be determined: add "
                  "views, or a texture_smoothness prior)")
    if not reason and noise_sigma is not None and rmse > 3.0 * noise_sigma + 1e-9:
        reason = f"residual RMSE {rmse:.3g} is far above the noise level ({noise_sigma:.3g})"
    if not reason and int(cg_steps) >= CGSettings().max_steps:
        reason = (f"the texels' conjugate-gradient solve did not converge in {cg_steps} steps "
                  "(texels seen too little to be determined: add views, or a "
                  "texture_smoothness prior)")
    probed = sorted(set(coarse_textures(staged)) & set(fine_blocks(staged)))
    if probed:
        fields = ", ".join(f"{names[staged.blocks[k].material]}.{staged.blocks[k].field}"
                           for k in probed)
        notes.append(f"texel standard errors: more than {inverse.COARSE_LIMIT} coarse "
                     f"unknowns, so the coarse textures ({fields}) are probed with the fine "
                     "ones: the fine texels' standard errors can be too high (on the "
                     "textured preset by 13% median)")
    return FitResult(
        materials=dict(zip(names, materials)),
        std_errors={n: {f: std[n][f] for f in MATERIAL_FIELDS if f in std[n]}
                    for n in names if n in std},
        undetermined=undetermined,
        converged=not reason, reason=reason, loss=0.5 * rss, rmse=rmse, iterations=steps,
        result=result, solver=solver_name, seconds=seconds,
        compile_seconds=compile_seconds,
        dtype="float64", notes=notes, pixels=list(report.pixels),
        pixel_use=list(report.pixel_use), textures=textures,
    )
