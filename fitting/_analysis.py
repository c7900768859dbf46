"""What a solution means: the residual's linearization there, identifiability, the verdict,
and the `FitResult` that carries them."""

import dataclasses
import json
import math
import os
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

import difflight as dl

from ._cache import Program
from ._identify import Identifiability, identify
from ._params import MATERIAL_FIELDS, FreeSet
from ._problem import Problem, Report, residuals_natural, saturated_pixels
from ._shard import on_host


@dataclasses.dataclass(frozen=True)
class TextureFit:
    """One textured field's outcome: `texture`, the fitted (or, for a field not free, the
    given) `difflight.Texture`; for a free field `std_errors`, an `(H, W, 3)` image of
    standard errors (NaN where not observed or not determined), and `observed`, `(H, W)`,
    the texels some usable pixel reads in every channel (the others keep their start values,
    or a prior's fill)."""

    texture: dl.Texture
    std_errors: np.ndarray | None = dataclasses.field(default=None, repr=False)
    observed: np.ndarray | None = dataclasses.field(default=None, repr=False)

    @property
    def determined(self) -> np.ndarray | None:
        """`(H, W)`: the texels with a standard error in every channel (`None` for a field
        not free)."""
        return None if self.std_errors is None else np.isfinite(self.std_errors).all(axis=-1)


@dataclasses.dataclass(frozen=True)
class FitResult:
    """The outcome of `fit`.

    - `materials`: fitted materials by name (free values fitted, the rest as given).
    - `std_errors`: per material and free field, standard errors (NaN: undetermined).
    - `undetermined`: parameter combinations the targets do not determine: each with its
      `parameters`, `combination` (the direction's weights; `None` for a set undetermined
      together, such as a specular lobe with no highlight in view) and `description`.
    - `converged`: False on any solver failure, a non-finite loss, or (with `noise_sigma`)
      a residual far above the noise level; `reason` says which.
    - `loss`: `0.5 * sum(r^2)`; `rmse`: RMS of the usable residuals.
    - `iterations`; `result`: optimistix's `RESULTS` item (`message` is its text, "" for
      success); `solver`: the solver and strategy that ran; `seconds` (run, after compile),
      `compile_seconds` (the solver's program; a textured fit's start grid and analysis
      compile in their own stages); `dtype`.
    - `timings`: seconds per stage of the call, in order: `staging` (reading the targets and
      staging the problem), `geometry` (rasterizing; part of staging's wall time in `fit_many`),
      `multistart`, `compile` (the solver's), `solve`, `history` (with `history`: the
      parameters at each step), `analysis`; the command line adds
      `import` (process start to its first line) and `total` (the whole process).
    - `light_colors`: fitted light colours, when any were free: `{"views[v].lights[l].field": rgb}`.
    - `history`: `(step, seconds, loss)` per solver step, when asked for; `iterates` holds the
      free parameters' values at each of those steps (`identifiability.names` labels them;
      with variable projection, the colours projected at that step's shininess).
    - `identifiability`: the full analysis (parameter names, singular values, ...).
    - `notes`, `pixels`: what staging found in the data (`fitting._problem.Report`): notes
      (target values left out as clipped, materials no pixel shows, mostly back faces), and
      per view the pixels in the frame, covered and back-facing (`frame`, `covered`,
      `back_facing`) and the covered values (a pixel's channels: `values`), each one used,
      clipped or masked (`used_values` + `clipped_values` + `masked_values` = `values`);
      `pixel_use` per view an `(H, W)` map: 0 no object, 1 in the fit, 2 left out (not in
      `to_dict`).
    - `textures`: per material and textured field, a `TextureFit`: the fitted (or fixed)
      `difflight.Texture`, and for a free field its standard errors and observed texels;
      the field's colour in `materials` is the texture's mean. `save` writes them as EXR
      (and PNG) files beside the JSON.
    - `saturated_pixels`: with vertex colours clamped (Gouraud or flat shading with
      `clamp_vertex_color`), how many usable pixels have a vertex clamped at the solution
      (those vertices pass no gradient); 0 otherwise.
    """

    materials: dict[str, dl.Material]
    std_errors: dict[str, dict]
    undetermined: list[dict]
    converged: bool
    reason: str
    loss: float
    rmse: float
    iterations: int
    result: optx.RESULTS
    solver: str
    seconds: float
    compile_seconds: float
    dtype: str
    light_colors: dict[str, list[float]] = dataclasses.field(default_factory=dict)
    history: list[tuple[int, float, float]] = dataclasses.field(default_factory=list)
    identifiability: Identifiability | None = None
    iterates: list[np.ndarray] = dataclasses.field(default_factory=list, repr=False)
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    saturated_pixels: int = 0
    notes: list[str] = dataclasses.field(default_factory=list)
    pixels: list[dict] = dataclasses.field(default_factory=list)
    pixel_use: list[np.ndarray] = dataclasses.field(default_factory=list, repr=False)
    textures: dict[str, dict[str, TextureFit]] = dataclasses.field(default_factory=dict)

    @property
    def message(self) -> str:
        """optimistix's message for `result`: "" for success."""
        return optx.RESULTS[self.result]

    def to_dict(self, texture_files: dict[str, dict[str, dict]] | None = None) -> dict:
        """The JSON form; its `materials` block can be pasted into a scene file (a textured
        field as `{"texture": FILE, ...}` from `texture_files`, which `save` writes; else as
        the texture's mean colour)."""
        texture_files = texture_files or {}
        materials = {}
        for name, material in self.materials.items():
            materials[name] = dl.material_to_dict(material)
            for field, fitted in self.textures.get(name, {}).items():
                if field in texture_files.get(name, {}):
                    materials[name][field] = {"texture": texture_files[name][field]["texture"],
                                              "wrap": fitted.texture.wrap,
                                              "filter": fitted.texture.filter}
        textures = {}
        for name, fields in self.textures.items():
            for field, fitted in fields.items():
                texture, observed, errors = fitted.texture, fitted.observed, fitted.std_errors
                entry = {"size": [texture.shape[1], texture.shape[0]], "texels": int(
                    np.prod(texture.shape)), **texture_files.get(name, {}).get(field, {})}
                if observed is not None:
                    entry["observed_texels"] = int(observed.sum())
                if errors is not None:
                    determined = fitted.determined
                    entry["determined_texels"] = int(determined.sum())
                    if determined.any():  # over the texels with a standard error
                        entry["median_std_error"] = float(np.median(errors[determined]))
                textures[f"{name}.{field}"] = entry
        return {
            "converged": self.converged,
            "reason": self.reason,
            "materials": materials,
            "std_errors": self.std_errors,
            "undetermined": self.undetermined,
            "light_colors": self.light_colors,
            "loss": self.loss,
            "rmse": self.rmse,
            "iterations": self.iterations,
            "result": self.message or "successful",
            "solver": self.solver,
            "seconds": self.seconds,
            "compile_seconds": self.compile_seconds,
            "dtype": self.dtype,
            "timings": self.timings,
            "saturated_pixels": self.saturated_pixels,
            "notes": self.notes,
            "pixels": self.pixels,
            **({"textures": textures} if textures else {}),
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write `to_dict()` as JSON, atomically (a temporary file renamed at the end); the
        textures beside it as linear EXR, `STEM.MATERIAL.FIELD.exr`, with their standard
        errors (`....std_error.exr`, NaN where none) and observed texels
        (`....observed.png`, white where observed)."""
        path = Path(path)
        if not path.parent.is_dir():
            raise dl.InputError(f"{path}: output folder {path.parent} does not exist")
        files: dict[str, dict[str, dict]] = {}
        for name, fields in self.textures.items():
            for field, fitted in fields.items():
                stem = f"{path.stem}.{name}.{field}"
                entry = {"texture": f"{stem}.exr"}
                dl.write_image(path.parent / entry["texture"], np.asarray(fitted.texture.texels))
                errors, observed = fitted.std_errors, fitted.observed
                if errors is not None:
                    entry["std_error"] = f"{stem}.std_error.exr"
                    # NaN where a texel is unobserved or undetermined (EXR keeps NaN;
                    # `read_image(..., allow_nonfinite=True)` reads it back).
                    dl.write_image(path.parent / entry["std_error"], errors)
                if observed is not None:
                    entry["observed"] = f"{stem}.observed.png"
                    dl.write_image(path.parent / entry["observed"],
                                   np.repeat(observed[..., None], 3, -1).astype(np.float32),
                                   bits=8)
                files.setdefault(name, {})[field] = entry
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        tmp.write_text(json.dumps(_json_safe(self.to_dict(files)), indent=2) + "\n")
        os.replace(tmp, path)


def _json_safe(x):
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


class Linearization(eqx.Module):
    """What the analysis needs of the residual at a solution: the fitted `materials` (a
    stack, in the fit's dtype), and in float64 the residual's sum of squares, the triangular
    factor `R` of the Jacobian `J = Q R` (same singular values and right vectors as `J`,
    `P x P` instead of `R x P`), the gradient `J^T r` and whether they were finite. On the
    device as computed, or in numpy (`fit_many` hands out rows of a batch's)."""

    materials: dl.Material
    rss: Float[Array | np.ndarray, ""]
    factor: Float[Array | np.ndarray, "P P"]
    gradient: Float[Array | np.ndarray, " P"]
    finite: Bool[Array | np.ndarray, ""]


class SeparableLinearization(eqx.Module):
    """`Linearization` of a residual whose materials are independent (the light colours
    fixed): each residual moves with its own material's parameters only, so the Jacobian is
    block diagonal once its rows are grouped by material, and `K` products with it (one per
    kind of parameter, `FreeSet.kinds`: `diffuse[r]` of every material at once, ...) give all of
    it. `jacobian[r, k]` is the derivative of residual `r` by the parameter of kind `k` of
    its own material, `row_material[r]` that material; `gradient` is `J^T r` per free slot."""

    materials: dl.Material
    rss: Float[Array, ""]
    jacobian: Float[Array, "R K"]
    gradient: Float[Array, " P"]
    row_material: Int[Array, " R"]
    finite: Bool[Array, ""]


def _float64_problem(theta, problem: Problem):
    """The fitted materials, and `theta` and `problem` in float64 (`jax.enable_x64` must be
    on: the analysis runs in float64, as singular values of a float32 Jacobian bottom out at
    ~1e-7 and would hide real null directions)."""
    materials, _ = problem.free.assemble(
        problem.fixed, [v.light_colors for v in problem.views], theta)
    cast = lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x
    return materials, cast(theta), jax.tree.map(cast, problem)


def linearize(theta: Float[Array, " P"], problem: Problem, columns=None) -> Linearization:
    """`Linearization` at physical values `theta` (in float64, see `_float64_problem`), from
    the dense Jacobian. `columns` reorders the Jacobian's columns first (`fit_many` moves its
    padding's columns to the end, where they leave the leading block of `R` alone)."""
    materials, theta, problem = _float64_problem(theta, problem)
    fn = lambda t: residuals_natural(t, problem)
    r, jac = fn(theta), jax.jacfwd(fn)(theta)
    if columns is not None:
        jac = jac[:, columns]
    finite = jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(jac))
    jac = jnp.where(finite, jac, 0.0)
    factor = jnp.linalg.qr(jac, mode="r")
    return Linearization(materials, jnp.sum(r**2), factor, jac.T @ jnp.where(finite, r, 0.0),
                         finite)


def linearize_separable(theta: Float[Array, " P"], problem: Problem) -> SeparableLinearization:
    """`SeparableLinearization` at physical values `theta` (in float64): one JVP per kind
    of parameter, whatever the number of materials (the dense Jacobian is `R x P`). Needs
    the light colours fixed."""
    materials, theta, problem = _float64_problem(theta, problem)
    kinds, kind_of_slot = problem.free.kinds()
    tangents = np.zeros((len(kinds), theta.size))
    tangents[kind_of_slot, np.arange(theta.size)] = 1.0
    fn = lambda t: residuals_natural(t, problem)
    r = fn(theta)
    jac = jax.vmap(lambda t: jax.jvp(fn, (theta,), (t,))[1], out_axes=1)(jnp.asarray(tangents))
    finite = jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(jac))
    row_material = jnp.concatenate([jnp.repeat(v.pixel_material, 3) for v in problem.views])
    # J^T r by material and kind, then per slot (each slot is one material's one kind).
    by_material = jax.ops.segment_sum(jac * r[:, None], row_material,
                                      num_segments=problem.fixed.shininess.shape[0])
    owners = np.array([owner for _, owner, _ in problem.free.slots()], np.int32)
    gradient = by_material[owners, np.asarray(kind_of_slot, np.int32)]
    return SeparableLinearization(materials, jnp.sum(r**2), jac, gradient, row_material,
                                  finite)


_linearize_jit = Program(linearize)
_linearize_separable_jit = Program(linearize_separable)


def factor_blocks(linearization: Linearization | SeparableLinearization,
                  free: FreeSet) -> list[tuple[np.ndarray, np.ndarray]]:
    """The Jacobian as `identify`'s independent column blocks: the dense one whole, the
    separable one per material (the triangular factor of its own rows, by a QR each)."""
    if isinstance(linearization, Linearization):
        return [(np.arange(free.size), np.asarray(linearization.factor))]
    jac = on_host(linearization.jacobian)
    row_material = on_host(linearization.row_material)
    _, kind_of_slot = free.kinds()
    columns: dict[int, list[int]] = {}
    for slot, (_, owner, _) in enumerate(free.slots()):
        columns.setdefault(owner, []).append(slot)
    order = np.argsort(row_material, kind="stable")
    counts = np.bincount(row_material, minlength=max(columns) + 1)
    ends = np.cumsum(counts)
    blocks = []
    for owner, own in sorted(columns.items()):
        rows = order[ends[owner] - counts[owner]:ends[owner]]
        block = jac[np.ix_(rows, [kind_of_slot[j] for j in own])]
        blocks.append((np.asarray(own), np.linalg.qr(block, mode="r")))
    return blocks


# A Gauss-Newton step that moves no parameter by more than this (relative) has settled.
_SETTLED = 1e-6


# What a fit that hit its step limit can do about it.
STEP_ADVICE = "raise max_steps (--max-steps), or start closer (init, --init)"


def solver_reason(result, step_limit) -> str:
    """Why the solver's `result` fails a fit (`""` where it does not): `step_limit()`, in
    the user's terms, where it hit its step limit; else optimistix's message."""
    message = optx.RESULTS[result]
    if not message:
        return ""
    if message in (optx.RESULTS[optx.RESULTS.nonlinear_max_steps_reached],
                   optx.RESULTS[optx.RESULTS.max_steps_reached]):
        return step_limit()
    return f"solver: {message}"


def _step_limit_reason(iterations: int, names, theta, blocks, gradient) -> str:
    """Why a fit that hit its step limit failed, in the user's terms: whether its parameters
    were still moving, measured by the Gauss-Newton step from where it stopped (per block,
    `-(R^T R)^+ J^T r` over the singular values above 1e-8 of the largest: undetermined
    directions do not move), relative to each value (colours below 0.01 and shininess below 1
    in absolute terms)."""
    step = np.zeros_like(theta)
    for columns, factor in blocks:
        _, s, vt = np.linalg.svd(factor, full_matrices=False)
        keep = s > 1e-8 * s.max() if s.size and s.max() > 0 else np.zeros(s.shape, bool)
        v = vt[keep].T
        step[columns] = -v @ ((v.T @ gradient[columns]) / s[keep] ** 2)
    floor = np.array([1.0 if n.endswith(".shininess") else 0.01 for n in names])
    moves = np.abs(step) / np.maximum(np.abs(theta), floor)
    if not blocks or not np.all(np.isfinite(moves)):
        return (f"the step limit ({iterations} steps) was reached before the fit settled: "
                f"{STEP_ADVICE}")
    moving = np.flatnonzero(moves > _SETTLED)
    if moving.size == 0:
        return (f"the step limit ({iterations} steps) was reached, but a Gauss-Newton step from "
                f"where it stopped moves no parameter by more than {_SETTLED:g} relative: the "
                "values have likely settled short of the tolerance (loosen rtol, --rtol, or "
                "raise max_steps, --max-steps)")
    order = moving[np.argsort(-moves[moving])]
    shown = ", ".join(f"{names[j]} by {step[j]:+.3g} (now {theta[j]:.6g})" for j in order[:3])
    more = f", and {order.size - 3} more" if order.size > 3 else ""
    return (f"the step limit ({iterations} steps) was reached while the parameters were still "
            f"moving: a Gauss-Newton step from where it stopped changes {shown}{more}: "
            f"{STEP_ADVICE}")


def _quantization_rms(targets) -> float:
    bits = [t.bits for t in targets if isinstance(t, dl.Image) and not t.is_float]
    # A float file can hold an LDR capture (data_synth records its bits in the header).
    bits += [int(t.metadata["bits"]) for t in targets if isinstance(t, dl.Image)
             and t.metadata.get("bits") in ("8", "16")]
    # A uniform quantizer of step q has RMS error q / sqrt(12); sRGB's slope is at most 12.92.
    return max((12.92 / (2**b - 1)) / math.sqrt(12) for b in bits) if bits else 0.0


# A fitted specular colour below this in every channel shows no highlight.
_NO_SPECULAR = 1e-5


def _lobeless(slots, theta) -> dict[int, list[int]]:
    """Materials whose fitted specular colour is ~0 in every channel, with the slots of their
    specular channels and shininess. Such a material shows no highlight, so its shininess
    moves nothing (its column is zero) and a positive specular with a lobe narrow enough to
    miss every pixel renders the same: its specular and shininess are undetermined together,
    for every channel. (The local analysis would call some channels determined, at whatever
    shininess the solver stopped, and mix the zero columns into other combinations.)"""
    by_material: dict[int, dict[str, list[int]]] = {}
    for j, (block, owner, _) in enumerate(slots):
        if block in ("specular", "shininess"):
            by_material.setdefault(owner, {}).setdefault(block, []).append(j)
    return {owner: blocks["specular"] + blocks["shininess"]
            for owner, blocks in sorted(by_material.items())
            if "shininess" in blocks and "specular" in blocks
            and np.max(np.abs(theta[blocks["specular"]])) <= _NO_SPECULAR}


def _without(blocks, dropped: set[int]):
    """The Jacobian's column blocks without the `dropped` columns (a triangular factor's
    columns drop as the Jacobian's do: `J[:, keep] = Q R[:, keep]`)."""
    out = []
    for columns, factor in blocks:
        keep = ~np.isin(columns, list(dropped))
        if keep.any():
            out.append((columns[keep], factor[:, keep]))
    return out


def analyse(scene: dl.Scene, problem: Problem, theta, *, result: optx.RESULTS,
            iterations: int, solver_name: str, seconds: float, compile_seconds: float,
            dtype: str, noise_sigma: float | None, targets, history=None,
            linearization: Linearization | None = None,
            report: Report | None = None) -> FitResult:
    """The `FitResult` of a solution `theta` (physical values of `problem.free`'s slots):
    loss, identifiability, standard errors and the verdict.

    `linearization` at `theta` is computed here unless given (`fit_many` batches it)."""
    if linearization is None:
        with jax.enable_x64(True):
            linearization = (_linearize_jit(theta, problem) if problem.free.lights
                             else _linearize_separable_jit(theta, problem))
    rss, finite = np.asarray(linearization.rss), np.asarray(linearization.finite)
    theta = on_host(theta)
    usable_mask = np.concatenate([on_host(v.sqrt_weight).reshape(-1) > 0
                                  for v in problem.views])
    targets_flat = np.concatenate([on_host(v.target).reshape(-1) for v in problem.views])
    usable = int(usable_mask.sum())
    loss = 0.5 * float(rss)
    rmse = float(np.sqrt(rss / max(usable, 1)))
    slots = problem.free.slots()
    names = problem.free.names(scene.material_names)
    # Shininess in relative units (log s), below 1 in absolute ones: at 0 (GL's 0^0 = 1, a
    # lobe-less specular) relative units would call any shininess undetermined.
    scale = np.array([max(t, 1.0) if block == "shininess" else 1.0
                      for (block, _, _), t in zip(slots, theta)])
    blocks = []
    if finite:
        lobeless = _lobeless(slots, theta)
        blocks = _without(factor_blocks(linearization, problem.free),
                          {j for lobe in lobeless.values() for j in lobe})
        ident = identify(
            blocks, float(rss),
            float(np.sqrt(np.mean(targets_flat[usable_mask] ** 2))), names,
            np.maximum(scale, 1e-12), usable=usable,
        )
        ident = dataclasses.replace(ident, undetermined=ident.undetermined + tuple(
            {"parameters": [names[j] for j in lobe], "combination": None,
             "description": f"{scene.material_names[owner]}'s specular lobe: no highlight "
                            "in view (specular 0, or any specular whose lobe misses every "
                            "pixel)"}
            for owner, lobe in lobeless.items()))
    else:  # A diverged solve: nothing is determined, and the verdict below says why.
        ident = Identifiability(tuple(names), np.full(len(names), np.nan), (), math.nan,
                                np.full(len(names), np.nan))
    reason = solver_reason(result, lambda: _step_limit_reason(
        iterations, names, theta, blocks, on_host(linearization.gradient)))
    if not reason and not (math.isfinite(loss) and np.all(np.isfinite(theta))):
        reason = "the loss or the parameters are not finite"
    if not reason and noise_sigma is not None:
        allowed = 3.0 * math.hypot(noise_sigma, _quantization_rms(targets)) + 1e-9
        if rmse > allowed:
            reason = (f"residual RMSE {rmse:.3g} is far above the noise level "
                      f"(allowed {allowed:.3g})")
    std_errors: dict[str, dict] = {}
    light_colors: dict[str, list[float]] = {}
    for (block, owner, channel), value, se in zip(slots, theta.tolist(),
                                                   ident.std_errors.tolist()):
        if block == "lights":
            v, l, field = problem.free.lights[owner]
            light_colors.setdefault(f"views[{v}].lights[{l}].{field}", []).append(value)
        elif block == "shininess":
            std_errors.setdefault(scene.material_names[owner], {})[block] = se
        else:
            std_errors.setdefault(scene.material_names[owner], {}).setdefault(
                block, []).append(se)
    materials = jax.tree.map(np.asarray, linearization.materials)
    return FitResult(
        materials=dict(zip(scene.material_names, dl.unstack_materials(materials))),
        std_errors={name: {f: std_errors[name][f] for f in MATERIAL_FIELDS
                           if f in std_errors[name]}
                    for name in scene.material_names if name in std_errors},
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
        history=list(history.rows) if history is not None else [],
        iterates=list(history.iterates) if history is not None else [],
        identifiability=ident,
        saturated_pixels=saturated_pixels(theta, problem),
        notes=list(report.notes) if report else [],
        pixels=list(report.pixels) if report else [],
        pixel_use=list(report.pixel_use) if report else [],
    )
