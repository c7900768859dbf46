"""`fit`: recover materials from target images with optimistix, and say what is determined."""

import dataclasses
import math
import os
from collections.abc import Callable, Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.sharding import NamedSharding, PartitionSpec

import difflight as dl

from ._analysis import FitResult, analyse
from ._cache import bound_compiled_code, use_compilation_cache
from ._params import DEFAULT_FREE
from ._problem import Problem, Report, build_problem
from ._shard import device_mesh, place, shard_problem
from ._solve import Joint, Solved, solve
from ._solvers import (
    DEFAULT_MAX_STEPS,
    INSTANCE_MAX_STEPS,
    History,
    Solver,
    Stopwatch,
    check_options,
    make_solver,
    solver_name,
)
from ._texels.fit import fit_textured
from ._varpro import VariableProjection, multistart as best_start, use_multistart


METHODS = ("auto", "joint", "varpro")
# What float32 texel solves reach: the textured preset's normal equations at 64², by CG in
# float32 (the normal matrix formed in float32, or cast), against 3e-14 in float64.
FLOAT32_TEXELS = ("stall at 1e-4 relative error (median; 5e-3 at worst) where float64 "
                  "reaches 3e-14")
# Variable projection's outer problem has one unknown per material: LM's step limit.
_VARPRO_MAX_STEPS = 256


def resolve_solver(solver: str | Solver, *, dtype: str,
                   max_steps: int | None) -> tuple[Solver, str, int]:
    """`(instance, label, max_steps)` for `fit`'s `solver` and `max_steps` options."""
    if isinstance(solver, str):
        if solver == "varpro":
            raise dl.InputError("solver: variable projection is a method, not a solver: "
                                "fit(..., method='varpro') (its solver defaults to lm)")
        adam_steps = max_steps if solver == "adam" else None
        instance = make_solver(solver, dtype=dtype, max_steps=adam_steps)
        return instance, solver, max_steps or DEFAULT_MAX_STEPS[solver]
    if not isinstance(solver, optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser):
        raise dl.InputError(f"solver: must be a name ({', '.join(DEFAULT_MAX_STEPS)}) or an "
                            f"optimistix least-squares solver or minimiser, got {solver!r}")
    return solver, solver_name(solver), max_steps or INSTANCE_MAX_STEPS


def read_targets(scene: dl.Scene, targets: Sequence | None, max_memory=None) -> list:
    """One target per view: paths read at the view's camera size (checked against
    `max_memory` before their pixels are), arrays and images as they are; default: each
    view's `target` file."""
    if targets is None:
        targets = [view.target for view in scene.views]
        missing = [i for i, t in enumerate(targets) if t is None]
        if missing:
            raise dl.InputError(f"views[{missing[0]}]: no target given and none in the scene file")
    if len(targets) != len(scene.views):
        raise dl.InputError(
            f"{scene.path or 'scene'}: {len(scene.views)} view(s) but {len(targets)} target(s)")
    return [
        dl.read_image(t, size=(v.camera.width, v.camera.height), max_memory=max_memory)
        if isinstance(t, str | os.PathLike) else t
        for t, v in zip(targets, scene.views)
    ]


def fit(
    scene: dl.Scene,
    targets: Sequence | None = None,
    *,
    free: Sequence[str] | Mapping[str, Sequence[str]] = DEFAULT_FREE,
    free_lights: Sequence[str] = (),
    init: dl.Material | None = None,
    weights: Sequence | None = None,
    clip_level: float | None = None,
    solver: str | Solver = "lm",
    method: str = "auto",
    max_steps: int | None = None,
    dtype: str = "float64",
    multistart: bool | None = None,
    noise_sigma: float | None = None,
    history: bool | Callable[[int, float, float], None] = False,
    devices: Sequence | None = None,
    max_memory: int | str | None = None,
    texture_smoothness: float = 0.0,
) -> FitResult:
    """Fit materials (and optionally light colours) of `scene` to its targets.

    **Arguments:**

    - `scene`: a `difflight.Scene`; its materials are the starting guess.
    - `targets`: one per view: `difflight.Image`, a path, or a linear `(H, W, 3)` array. Default:
      each view's `target` file.
    - `free`: keyword only; material fields to fit (all materials), or `{name: fields}`.
      Default: all but emission.
    - `free_lights`: keyword only; light colour fields to fit too.
    - `init`, `weights`, `clip_level`: keyword only; see `build_problem`.
    - `solver`: keyword only; a name from `SOLVERS` (`"lm"` default, tolerances by `dtype`;
      `make_solver` builds one with your own) or any optimistix least-squares solver or
      minimiser instance.
    - `method`: keyword only; `"joint"`: the solver moves every free parameter; `"varpro"`:
      variable projection, the colours solved in closed form and the solver over the
      shininess values alone (needs fixed light colours; see `fitting._varpro`). Should it
      leave a colour below zero (noise on a near-zero truth), a joint solve polishes from
      there with the colours clipped at 0 (reported as `varpro+NAME`). `"auto"` (default):
      `varpro` for Levenberg-Marquardt (the default solver) with fixed light colours in
      float64 (in float32 its normal equations lose ~1e-3), else `joint`; `FitResult.solver`
      says which ran (`varpro` or `lm`, ...).
    - `max_steps`: keyword only; the solver's step limit (default per solver, `DEFAULT_MAX_STEPS`;
      for Adam also the length of its learning-rate schedule).
    - `dtype`: keyword only; `"float64"` (default) or `"float32"`. x64 is switched on for the
      fit alone, not for the caller's program; the analysis always runs in float64.
    - `multistart`: keyword only; start each material from the best of its given shininess
      and a log grid (1 to 16384), judged by the loss with the colours projected in closed
      form (see `fitting._varpro.multistart`). A start 100x off can otherwise leave a lobe on
      no pixel, where a local solver stops. Default: on wherever it applies (a free
      shininess, fixed light colours); `True` where it does not is an error.
    - `noise_sigma`: keyword only; the targets' known noise level: a fit whose RMSE is far above
      it (> 3 sigma plus quantization) is reported as not converged.
    - `history`: keyword only; record `(step, seconds, loss)` per solver step in
      `FitResult.history`; a callable is also called with each row as it comes (to print
      progress). Needs a solver with optimistix's `verbose` field (not `NonlinearCG`).
    - `devices`: keyword only; split every view's pixels over these devices (`jax.sharding`,
      one SPMD solve; for many views or large frames), on several hosts too after
      `jax.distributed.initialize()` (every process then calls `fit` alike). Default: one
      device.
    - `max_memory`: keyword only; the memory limit the targets and the staged problem are
      checked against before they are allocated (bytes or a size like `"8G"`; default:
      `DIFFLIGHT_MAX_MEMORY`, else a share of the memory available;
      `difflight.limits.memory_limit`).

    - `texture_smoothness`: keyword only; for a scene with textures, the weight `lambda` of
      a Laplacian prior over neighbouring texels (default 0: the data alone). A prior: it
      fills texels no pixel sees from their neighbours and shrinks the standard errors
      (then those of the posterior under the prior).

    A scene with textures (`scene.textures`) is fitted per texel: every colour (each texel of
    a textured field, each constant one) in closed form by conjugate gradients, the solver
    over the shininess values (`fitting._texels`); in float64, with the light colours fixed.

    **Returns:** a `FitResult`.
    """
    check_options(dtype=dtype, max_steps=max_steps, noise_sigma=noise_sigma)
    if method not in METHODS:
        raise dl.InputError(f"method: must be one of {', '.join(METHODS)}, got {method!r}")
    solver, label, steps = resolve_solver(solver, dtype=dtype, max_steps=max_steps)
    use_compilation_cache()
    bound_compiled_code()
    clock = Stopwatch()
    targets = clock.time("staging", lambda: read_targets(scene, targets, max_memory))
    recorder = None
    if history:
        recorder = History(on_step=history if callable(history) else None)
    report = Report()
    if len(scene.textures):
        return _fit_textured(
            scene, targets, free=free, free_lights=free_lights, init=init, weights=weights,
            clip_level=clip_level, solver=solver, label=label, steps=steps, method=method,
            dtype=dtype, multistart=multistart, noise_sigma=noise_sigma, recorder=recorder,
            devices=devices, max_memory=max_memory, smoothness=texture_smoothness,
            clock=clock)
    with jax.enable_x64(dtype == "float64"):
        gbuffers = clock.time("geometry", scene.gbuffers)
        problem = clock.time("staging", lambda: build_problem(
            scene, targets, free=free, free_lights=free_lights, init=init, weights=weights,
            clip_level=clip_level, gbuffers=gbuffers, budget=dl.limits.Budget(max_memory),
            report=report,
        ))
        if method == "auto":  # variable projection is faster wherever it applies (BENCHMARKS)
            # In float32 its normal equations, formed in float32, lose ~1e-3 (the joint LM
            # keeps 1e-5): joint there.
            method = ("varpro" if isinstance(solver, optx.LevenbergMarquardt)
                      and not problem.free.lights and not problem.clamps
                      and dtype == "float64" else "joint")
        if method == "varpro" and max_steps is None:
            steps = _VARPRO_MAX_STEPS
        if method == "varpro" and problem.free.lights:
            raise dl.InputError(
                "method: varpro solves material colours in closed form with the light colours "
                "fixed; with free light colours the model is bilinear (use method='joint')"
            )
        if method == "varpro" and problem.clamps:
            raise dl.InputError(
                "method: varpro solves material colours in closed form, but clamped vertex "
                "colours (Gouraud or flat shading with clamp_vertex_color) are not linear in "
                "them (use method='joint', or clamp_vertex_color: false)"
            )
        started = use_multistart(problem, multistart)
        y0 = clock.time("multistart", lambda: jax.block_until_ready(
            best_start(problem) if started else problem.start()))
        if devices is not None and len(devices) > 1:
            mesh = device_mesh("pixels", devices=devices)
            problem = shard_problem(problem, mesh)
            # Replicated like the problem's small arrays (a start computed by a program
            # loaded from the cache is committed to its one device).
            y0 = place(y0, NamedSharding(mesh, PartitionSpec()))
        strategy = VariableProjection() if method == "varpro" else Joint()
        solved = solve(strategy, solver, y0, problem, max_steps=steps, history=recorder)
        if method == "varpro":
            solved, polished = _polish_negative_colors(solved, solver, problem, steps)
            label = ("varpro" if label == "lm" else f"varpro({label})") + (
                f"+{label}" if polished else "")
        clock.add(compile=solved.compile_seconds, solve=solved.seconds)
        if recorder is not None and recorder.iterates:
            clock.time("history", lambda: _physical_iterates(recorder, strategy, problem))
        result = clock.time("analysis", lambda: analyse(
            scene, problem, solved.theta, result=solved.result, iterations=solved.steps,
            solver_name=label, seconds=solved.seconds, compile_seconds=solved.compile_seconds,
            dtype=dtype, noise_sigma=noise_sigma, targets=targets, history=recorder,
            report=report,
        ))
    if not result.converged:
        result = dataclasses.replace(result, notes=result.notes + _diagnose(
            scene, result, gbuffers, targets))
    return dataclasses.replace(result, timings=clock.seconds)


def _fit_textured(scene: dl.Scene, targets, *, free, free_lights, init, weights, clip_level,
                  solver, label, steps, method, dtype, multistart, noise_sigma, recorder,
                  devices, max_memory, smoothness, clock) -> FitResult:
    """`fit` of a scene with textures: the options that cannot apply are errors, each with
    the reason (the README's options table)."""
    if free_lights:
        raise dl.InputError(
            "free_lights: a texel's colour and the light colour that lights it enter the image "
            "as a product, so with both free the texels are not the closed-form solution of "
            "one linear least-squares problem; fix the light colours (fit them on an "
            "untextured scene of the same lights first)")
    if dtype != "float64":
        raise dl.InputError(
            f"dtype: a textured fit runs in float64: in {dtype} its texel solves "
            f"{FLOAT32_TEXELS}")
    if method == "joint":
        raise dl.InputError(
            "method: joint would hand the solver every texel, and Levenberg-Marquardt's "
            "normal matrix over them is dense (3 x texels squared entries: 3e11 bytes at "
            "256x256); use method='auto' or 'varpro' (the texels in closed form)")
    if devices is not None and len(devices) > 1:
        raise dl.InputError(
            "devices: a textured fit's solves work on the normal matrix over the texels, "
            "assembled once from every pixel; splitting the pixels over devices would split "
            "only that assembly, not the solves")
    if not (math.isfinite(smoothness) and smoothness >= 0):
        raise dl.InputError(f"texture_smoothness: must be a finite number >= 0, got "
                            f"{smoothness}")
    with jax.enable_x64(True):
        gbuffers = clock.time("geometry", scene.gbuffers)
        result = fit_textured(
            scene, targets, free=free, init=init, weights=weights, clip_level=clip_level,
            solver=solver, solver_name="varpro" if label == "lm" else f"varpro({label})",
            max_steps=steps, multistart=multistart, noise_sigma=noise_sigma,
            smoothness=smoothness, gbuffers=gbuffers, budget=dl.limits.Budget(max_memory),
            report=Report(), clock=clock, history=recorder)
    history = {} if recorder is None else {"history": list(recorder.rows)}
    return dataclasses.replace(result, timings=clock.seconds, **history)


def _physical_iterates(history: History, strategy, problem: Problem) -> None:
    """`history.iterates` from the solver's `y` to the free parameters' values (one program
    over all steps: variable projection's colours are projected at each step's shininess)."""
    args = strategy.prepare(problem)
    theta_of = eqx.filter_jit(lambda ys, args: jax.lax.map(lambda y: strategy.theta(y, args), ys))
    history.iterates = list(np.asarray(theta_of(jnp.stack(history.iterates), args)))


def _diagnose(scene: dl.Scene, result: FitResult, gbuffers, targets) -> list[str]:
    """After a failed fit, what its residual and parameters say in the user's terms: a
    residual concentrated on silhouette pixels (the camera or the mesh misregistered with the
    target), colours stuck at the boundary 0."""
    notes = []
    with jax.enable_x64(True):
        fitted = scene.render(dl.stack_materials(result.materials.values()))
    for i, (image, g, target) in enumerate(zip(fitted, gbuffers, targets)):
        pixels = target.pixels if isinstance(target, dl.Image) else np.asarray(target)
        mask = g.mask
        inner = mask.copy()
        inner[1:] &= mask[:-1]
        inner[:-1] &= mask[1:]
        inner[:, 1:] &= mask[:, :-1]
        inner[:, :-1] &= mask[:, 1:]
        edge = mask & ~inner
        if edge.sum() < 20 or inner.sum() < 20:
            continue
        rms = lambda where: float(np.sqrt(np.mean((image[where] - pixels[where]) ** 2)))
        ratio = rms(edge) / max(rms(inner), 1e-12)
        if ratio > 2.5 and rms(edge) > 1e-3:
            notes.append(f"views[{i}]: the residual is {ratio:.3g}x larger on silhouette "
                         "pixels than inside: the camera or the mesh is likely misregistered "
                         "with the target (or its edges mix in the background: --mask them)")
    at_zero = [f"{name}.{field}" for name, fields in result.std_errors.items()
               for field in fields if field != "shininess"
               and np.any(np.asarray(getattr(result.materials[name], field)) == 0.0)]
    if at_zero:
        notes.append(f"{', '.join(at_zero)}: at 0, the boundary of their range (a colour "
                     "cannot go below it): a model the target does not fit can push it there")
    return notes


def _polish_negative_colors(solved: Solved, solver, problem: Problem,
                             max_steps: int) -> tuple[Solved, bool]:
    """Variable projection's colours are unconstrained: where one came out below zero (noise
    on a near-zero truth), a joint solve from the projected point, the colours clipped at 0.
    Its steps and seconds add to the projection's; the flag says whether it ran."""
    theta = np.asarray(solved.theta)
    colors = np.array([block != "shininess" for block, _, _ in problem.free.slots()], bool)
    # A projection that stopped short (its step limit) is reported as it is.
    if optx.RESULTS[solved.result] or not np.any(theta[colors] < 0):
        return solved, False
    clipped = np.where(colors, np.maximum(theta, 0.0), theta)
    start = problem.free.unconstrained(jnp.asarray(clipped))
    polished = solve(Joint(), solver, start, problem, max_steps=max_steps)
    return Solved(
        polished.theta, polished.result, solved.steps + polished.steps,
        solved.seconds + polished.seconds, solved.compile_seconds + polished.compile_seconds,
    ), True
