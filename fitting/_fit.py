"""`fit`: recover materials from target images with optimistix, and say what is determined."""

import dataclasses
import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.experimental import multihost_utils
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Bool, Float

import difflight as dl

from ._identify import Identifiability, identify
from ._problem import (
    DEFAULT_FREE,
    LIGHT_FIELDS,
    MATERIAL_FIELDS,
    Problem,
    build_problem,
    initial_params,
    natural,
    residuals,
    residuals_natural,
)
from ._solvers import DEFAULT_MAX_STEPS, SOLVERS, make_solver


@dataclasses.dataclass(frozen=True)
class FitResult:
    """The outcome of `fit`.

    - `materials`: fitted materials by name (free values fitted, the rest as given).
    - `std_errors`: per material and free field, standard errors (NaN: undetermined).
    - `undetermined`: parameter combinations the targets do not determine.
    - `converged`: False on any solver failure, a non-finite loss, or (with `noise_sigma`)
      a residual far above the noise level; `reason` says which.
    - `loss`: `0.5 * sum(r^2)`; `rmse`: RMS of the usable residuals.
    - `iterations`, `result` (optimistix's message, "" for success), `seconds` (run, after
      compile), `compile_seconds`.
    - `light_colors`: fitted light colours, when any were free: `{"views[v].lights[l].field": rgb}`.
    - `history`: `(step, seconds, loss)` per solver step, when asked for; `iterates` holds the
      solver's unconstrained parameters at each of those steps.
    """

    materials: dict[str, dl.Material]
    std_errors: dict[str, dict]
    undetermined: list[dict]
    converged: bool
    reason: str
    loss: float
    rmse: float
    iterations: int
    result: str
    solver: str
    seconds: float
    compile_seconds: float
    dtype: str
    light_colors: dict[str, list[float]] = dataclasses.field(default_factory=dict)
    history: list[tuple[int, float, float]] = dataclasses.field(default_factory=list)
    identifiability: Identifiability | None = None
    iterates: list[dict] = dataclasses.field(default_factory=list, repr=False)

    def to_dict(self) -> dict:
        """The JSON form; its `materials` block can be pasted into a scene file."""
        return {
            "converged": self.converged,
            "reason": self.reason,
            "materials": {k: dl.material_to_dict(m) for k, m in self.materials.items()},
            "std_errors": self.std_errors,
            "undetermined": self.undetermined,
            "light_colors": self.light_colors,
            "loss": self.loss,
            "rmse": self.rmse,
            "iterations": self.iterations,
            "result": self.result or "successful",
            "solver": self.solver,
            "seconds": self.seconds,
            "compile_seconds": self.compile_seconds,
            "dtype": self.dtype,
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write `to_dict()` as JSON, atomically (a temporary file renamed at the end)."""
        path = Path(path)
        if not path.parent.is_dir():
            raise dl.InputError(f"{path}: output folder {path.parent} does not exist")
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        tmp.write_text(json.dumps(_json_safe(self.to_dict()), indent=2) + "\n")
        os.replace(tmp, path)


def _json_safe(x):
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _solve(y0, problem, solver, max_steps):
    solution = optx.least_squares(
        residuals, solver, y0, args=problem, max_steps=max_steps, throw=False
    )
    r = residuals(solution.value, problem)
    return solution.value, solution.result, solution.stats["num_steps"], 0.5 * jnp.sum(r * r)


_solve_jit = eqx.filter_jit(_solve)


class _History:
    """Host-side record of the solver's steps, fed by optimistix's `verbose` callback."""

    def __init__(self, progress: bool):
        self.rows: list[tuple[int, float, float]] = []
        self.iterates: list[dict] = []  # unconstrained `y` per step (for the benchmark)
        self.progress = progress
        self.start = time.perf_counter()
        self.last_print = 0.0

    def record(self, loss, y):
        now = time.perf_counter() - self.start
        self.rows.append((len(self.rows), now, float(loss)))
        self.iterates.append(jax.tree.map(np.asarray, y))
        if self.progress and now > 1.0 and now - self.last_print > 0.5:
            self.last_print = now
            print(f"  step {len(self.rows):5d}  loss {float(loss):.6e}  {now:6.1f} s", flush=True)

    def __call__(self, **kwargs):
        jax.debug.callback(self.record, kwargs["loss_this_step"][1], kwargs["y"][1])


def fit(
    scene: dl.Scene,
    targets: Sequence | None = None,
    *,
    free: Sequence[str] | Mapping[str, Sequence[str]] = DEFAULT_FREE,
    free_lights: Sequence[str] = (),
    solver: str | optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser = "lm",
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int | None = None,
    learning_rate: float = 0.05,
    dtype: str = "float64",
    init: dl.Material | None = None,
    weights: Sequence | None = None,
    clip_level: float | None = None,
    noise_sigma: float | None = None,
    history: bool = False,
    progress: bool = False,
    multistart: bool = True,
    devices: Sequence | None = None,
) -> FitResult:
    """Fit materials (and optionally light colours) of `scene` to its targets.

    **Arguments:**

    - `scene`: a `difflight.Scene`; its materials are the starting guess.
    - `targets`: one per view: `difflight.Image`, a path, or a linear `(H, W, 3)` array. Default:
      each view's `target` file.
    - `free`: keyword only; material fields to fit (all materials), or `{name: fields}`.
      Default: all but emission.
    - `free_lights`: keyword only; light colour fields to fit too.
    - `solver`: keyword only; a name from `SOLVERS` (`"lm"` default) or any optimistix
      least-squares solver or minimiser instance.
    - `rtol`, `atol`, `max_steps`: keyword only; the stopping rule (defaults per dtype/solver).
    - `learning_rate`: keyword only; Adam's peak learning rate.
    - `dtype`: keyword only; `"float64"` (default) or `"float32"`. x64 is switched on for the
      fit alone, not for the caller's program.
    - `init`, `weights`, `clip_level`: see `build_problem`.
    - `noise_sigma`: keyword only; the targets' known noise level: a fit whose RMSE is far above
      it (> 3 sigma plus quantization) is reported as not converged.
    - `history`, `progress`: keyword only; record the loss per step / print it on long fits.
    - `multistart`: keyword only; start each material from the best of its given shininess
      and a log grid (1 to 16384), judged by the loss with the colours projected in closed form
      (see `fitting._varpro.multistart`). A start 100x off can otherwise leave a lobe on no
      pixel, where a local solver stops. Skipped when light colours are free.
    - `devices`: keyword only; split every view's pixels over these devices (`jax.sharding`,
      one SPMD solve; for many views or large frames), on several hosts too after
      `jax.distributed.initialize()` (every process then calls `fit` alike). Default: one
      device.

    **Returns:** a `FitResult`.
    """
    check_options(dtype=dtype, max_steps=max_steps, rtol=rtol, atol=atol,
                  noise_sigma=noise_sigma)
    if targets is None:
        targets = [view.target for view in scene.views]
        missing = [i for i, t in enumerate(targets) if t is None]
        if missing:
            raise dl.InputError(f"views[{missing[0]}]: no target given and none in the scene file")
    targets = [
        dl.read_image(t, size=(v.camera.width, v.camera.height))
        if isinstance(t, str | os.PathLike) else t
        for t, v in zip(targets, scene.views)
    ]
    solver_name = solver if isinstance(solver, str) else type(solver).__name__
    if isinstance(solver, str) and solver not in SOLVERS:
        raise dl.InputError(f"solver: unknown solver '{solver}' (choose from {', '.join(SOLVERS)})")
    with jax.enable_x64(dtype == "float64"):
        problem = build_problem(
            scene, targets, free=free, free_lights=free_lights, init=init, weights=weights,
            clip_level=clip_level,
        )
        if multistart:
            from ._varpro import multistart as better_start

            problem = better_start(problem)
        if devices is not None and len(devices) > 1:
            from ._batch import pixel_mesh, shard_problem

            problem = shard_problem(problem, pixel_mesh(devices))
        if solver_name == "varpro":
            from ._varpro import fit_varpro

            return fit_varpro(scene, problem, rtol=rtol, atol=atol, max_steps=max_steps,
                              dtype=dtype, noise_sigma=noise_sigma, targets=targets)
        return _fit_problem(
            scene, problem, solver, solver_name, rtol=rtol, atol=atol, max_steps=max_steps,
            learning_rate=learning_rate, dtype=dtype, noise_sigma=noise_sigma,
            history=history, progress=progress, targets=targets,
        )


def check_options(*, dtype, max_steps, **tolerances):
    """One-line errors for the solver options `fit` and `fit_many` share."""
    if dtype not in ("float64", "float32"):
        raise dl.InputError(f"dtype: must be 'float64' or 'float32', got {dtype!r}")
    if max_steps is not None and (isinstance(max_steps, bool) or max_steps < 1):
        raise dl.InputError(f"max_steps: must be an integer >= 1, got {max_steps}")
    for name, value in tolerances.items():
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise dl.InputError(f"{name}: must be a finite number >= 0, got {value}")


def _default_tolerance(dtype: str) -> float:
    return 1e-10 if dtype == "float64" else 1e-6


def _fit_problem(scene, problem, solver, solver_name, *, rtol, atol, max_steps, learning_rate,
                 dtype, noise_sigma, history, progress, targets):
    rtol = _default_tolerance(dtype) if rtol is None else rtol
    atol = _default_tolerance(dtype) if atol is None else atol
    if max_steps is None:
        max_steps = DEFAULT_MAX_STEPS.get(solver_name, 1000)
    recorder = _History(progress) if (history or progress) else None
    if isinstance(solver, str):
        solver = make_solver(
            solver, rtol=rtol, atol=atol, learning_rate=learning_rate, max_steps=max_steps,
            verbose=recorder if recorder is not None and solver != "ncg" else False,
        )
    y0 = initial_params(problem, [v.light_colors for v in problem.views])
    start = time.perf_counter()
    compiled = _solve_jit.lower(y0, problem, solver, max_steps).compile()
    compile_seconds = time.perf_counter() - start
    if recorder is not None:
        recorder.start = time.perf_counter()
    start = time.perf_counter()
    y, result, steps, loss = jax.block_until_ready(compiled(y0, problem, solver, max_steps))
    jax.effects_barrier()
    seconds = time.perf_counter() - start
    return finish(
        scene, problem, natural(y), result=optx.RESULTS[result], iterations=int(steps),
        solver_name=solver_name, seconds=seconds, compile_seconds=compile_seconds, dtype=dtype,
        noise_sigma=noise_sigma, history=recorder.rows if recorder else [], targets=targets,
        iterates=recorder.iterates if recorder else [],
    )


def _quantization_rms(targets) -> float:
    bits = [t.bits for t in targets if isinstance(t, dl.Image) and not t.is_float]
    # A float file can hold an LDR capture (data_synth records its bits in the header).
    bits += [int(t.metadata["bits"]) for t in targets if isinstance(t, dl.Image)
             and t.metadata.get("bits") in ("8", "16")]
    # A uniform quantizer of step q has RMS error q / sqrt(12); sRGB's slope is at most 12.92.
    return max((12.92 / (2**b - 1)) / math.sqrt(12) for b in bits) if bits else 0.0


class Linearization(eqx.Module):
    """What the analysis needs of the residual at a solution (float64): its sum of squares,
    the triangular factor `R` of the Jacobian `J = Q R` (same singular values and right
    vectors as `J`, `P x P` instead of `N x P`), and whether both were finite. On the device
    as computed, or in numpy (`fit_many` hands out rows of a batch's)."""

    rss: Float[Array | np.ndarray, ""]
    factor: Float[Array | np.ndarray, "P P"]
    finite: Bool[Array | np.ndarray, ""]


def linearize(theta: dict, problem: Problem, columns=None) -> Linearization:
    """`Linearization` at physical values `theta`, computed in float64 (`jax.enable_x64` must
    be on). `columns` reorders the Jacobian's columns first (`fit_many` moves its padding
    materials' zero columns to the end, where they leave the leading block of `R` alone)."""
    cast = lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x
    problem = jax.tree.map(cast, problem)
    flat, unravel = ravel_pytree(jax.tree.map(cast, theta))
    fn = lambda f: residuals_natural(unravel(f), problem)
    r, jac = fn(flat), jax.jacfwd(fn)(flat)
    if columns is not None:
        jac = jac[:, columns]
    finite = jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(jac))
    factor = jnp.linalg.qr(jnp.where(finite, jac, 0.0), mode="r")
    return Linearization(jnp.sum(r**2), factor, finite)


_linearize_jit = eqx.filter_jit(linearize)


def _on_host(x) -> np.ndarray:
    """An array, whole, in numpy: gathered from every process when it is sharded over hosts
    (`fit(..., devices=...)` under `jax.distributed`)."""
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def _assembled(problem: Problem, theta: dict) -> tuple[dl.Material, list]:
    """`assemble` in numpy (no compile per scene shape): fitted materials and light colours."""
    materials = jax.tree.map(np.array, problem.fixed)
    for field, indices in problem.free.materials:
        getattr(materials, field)[list(indices)] = np.asarray(theta[field])
    colors = [[np.array(c) for c in v.light_colors] for v in problem.views]
    for row, (v, l, field) in enumerate(problem.free.lights):
        colors[v][LIGHT_FIELDS.index(field)][l] = np.asarray(theta["lights"][row])
    return materials, colors


def finish(scene, problem: Problem, theta: dict, *, result: str, iterations: int,
           solver_name: str, seconds: float, compile_seconds: float, dtype: str,
           noise_sigma: float | None, history, targets, iterates=(),
           linearization: Linearization | None = None) -> FitResult:
    """Analyse a solution `theta` (physical values): loss, identifiability, the verdict.

    `linearization` at `theta` is computed here unless given (`fit_many` batches it)."""
    # The analysis always runs in float64: singular values of a float32 Jacobian bottom out
    # at ~1e-7 and would hide real null directions.
    if linearization is None:
        with jax.enable_x64(True):
            linearization = _linearize_jit(theta, problem)
    rss, factor, finite = (np.asarray(x) for x in (linearization.rss, linearization.factor,
                                                     linearization.finite))
    materials, colors = _assembled(problem, theta)
    usable_mask = np.concatenate([_on_host(v.sqrt_weight).reshape(-1) > 0
                                  for v in problem.views])
    targets_flat = np.concatenate([_on_host(v.target).reshape(-1) for v in problem.views])
    usable = int(usable_mask.sum())
    loss = 0.5 * float(rss)
    rmse = float(np.sqrt(rss / max(usable, 1)))
    names = problem.free.names(scene.material_names)
    theta_flat = np.concatenate([np.ravel(theta[k]) for k in sorted(theta)])  # ravel_pytree's order
    scale = np.array([theta_flat[i] if n.endswith(".shininess") else 1.0
                      for i, n in enumerate(names)])
    if finite:
        ident = identify(
            factor, float(rss), float(np.sqrt(np.mean(targets_flat[usable_mask] ** 2))), names,
            np.maximum(scale, 1e-12), usable=usable,
        )
    else:  # A diverged solve: nothing is determined, and the verdict below says why.
        ident = Identifiability(tuple(names), np.full(len(names), np.nan), (), math.nan,
                                np.full(len(names), np.nan))
    reason = ""
    if result:
        reason = f"solver: {result}"
    elif not math.isfinite(loss) or not np.all(np.isfinite(theta_flat)):
        reason = "the loss or the parameters are not finite"
    elif noise_sigma is not None:
        allowed = 3.0 * math.hypot(noise_sigma, _quantization_rms(targets)) + 1e-9
        if rmse > allowed:
            reason = (f"residual RMSE {rmse:.3g} is far above the noise level "
                      f"(allowed {allowed:.3g})")
    fitted = dl.unstack_materials(materials)
    std_errors: dict[str, dict] = {name: {} for name in scene.material_names}
    se = dict(zip(names, ident.std_errors.tolist()))
    for field, indices in problem.free.materials:
        for i in indices:
            mat = scene.material_names[i]
            if field == "shininess":
                std_errors[mat][field] = se[f"{mat}.shininess"]
            else:
                std_errors[mat][field] = [se[f"{mat}.{field}[{c}]"] for c in "rgb"]
    light_colors = {}
    for v, l, field in problem.free.lights:
        k = ("ambient", "diffuse", "specular").index(field)
        light_colors[f"views[{v}].lights[{l}].{field}"] = [
            float(x) for x in colors[v][k][l]
        ]
    return FitResult(
        materials=dict(zip(scene.material_names, fitted)),
        std_errors={k: v for k, v in std_errors.items() if v},
        undetermined=list(ident.undetermined),
        converged=not reason,
        reason=reason,
        loss=loss,
        rmse=rmse,
        iterations=iterations,
        result=result,
        solver=solver_name,
        seconds=seconds,
        compile_seconds=compile_seconds,
        dtype=dtype,
        light_colors=light_colors,
        history=list(history),
        iterates=list(iterates),
        identifiability=ident,
    )


def relative_errors(result: FitResult, truth: Mapping[str, dl.Material], *,
                    determined_only: bool = True) -> dict[str, float]:
    """Per free scalar, `|fit - truth| / max(|truth|, 1e-3)` (absolute for zero truths)."""
    out = {}
    ident = result.identifiability
    for name, mat in result.materials.items():
        for field in MATERIAL_FIELDS:
            if field not in result.std_errors.get(name, {}):
                continue
            fitted = np.atleast_1d(np.asarray(getattr(mat, field), np.float64))
            true = np.atleast_1d(np.asarray(getattr(truth[name], field), np.float64))
            labels = ["shininess"] if field == "shininess" else [f"{field}[{c}]" for c in "rgb"]
            for label, f, t in zip(labels, fitted, true):
                key = f"{name}.{label}"
                if determined_only and ident is not None and not ident.determined(key):
                    continue
                out[key] = float(abs(f - t) / max(abs(t), 1e-3))
    return out
