"""The staged fitting problem: geometry computed once, materials applied per iteration.

`build_problem` turns a scene and its targets into `Problem`, a pytree of arrays: for each view
the covered pixels' `LightTerms` (light vectors, cosines, attenuation, spot, the specular
cosine's logarithm), the targets and the residual weights. `residuals` then costs a few
multiply-adds per pixel and one `exp` per pixel-light.
"""

import dataclasses
import functools
from collections.abc import Collection, Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

import difflight as dl
from difflight._material import COLOR_FIELDS
from difflight._shade import blend_weights

from ._cache import Program
from ._params import DEFAULT_FREE, MATERIAL_FIELDS, FreeSet, resolve_free


# The static skips of `build_problem` (see `Plan`): lights without a specular colour leave the
# lobe; a specular term fixed at zero (or without a specular light) is dropped; a fixed
# shininess stages the lobe; fixed colour fields fold into one staged constant.
SKIPS = ("specular_lights", "zero_specular", "fixed_lobe", "fixed_fields")
# Below this, 1 - x is not representable in float32: LDR values this close to 1 are clipped.
_CLIP_MARGIN = 1e-6
# A float target with this many covered values at exactly its maximum is taken as clipped.
_PLATEAU_MIN, _PLATEAU_SHARE = 16, 0.002
# Measured: a fit of the default preset (three lights) holds ~2.2 kB per covered pixel
# beyond its G-buffer (staged terms, targets, the solver's and the analysis's passes).
_FIT_BYTES_PER_PIXEL = 1024
_FIT_BYTES_PER_PIXEL_LIGHT = 512


@dataclasses.dataclass(frozen=True)
class Plan:
    """What one residual evaluation computes, decided statically by `build_problem` from the
    scene and the free set (each skip's gain: `difflight bench`, "skips" table).

    - `fields`: the material colour fields multiplied in per iteration: the free ones, and
      `specular` (free or not) while its lobe moves with a free shininess.
    - `lobe`: the specular lobe (one `exp` per pixel and specular light) is evaluated per
      iteration; without a free shininess its light is staged (`ViewData.specular_in`).
    - `constant`: the staged light of the fixed fields (`ViewData.constant`) is not all zero.
    - `general`: light colours are free, or vertex colours are clamped, so nothing is
      folded: the full `combine` runs.
    - `clamp`, `separate`: vertex colours are clamped before they are blended
      (`LightingModel.clamps_vertices`), the secondary apart (`separate_specular`); see
      `difflight.staging.vertex_colors`.

    Lights without a specular colour are dropped from the specular terms, and a specular colour
    fixed at zero (or no specular light) drops the specular term altogether.
    """

    fields: tuple[str, ...]
    lobe: bool
    constant: bool
    general: bool = False
    clamp: bool = False
    separate: bool = False

    def union(self, other: "Plan") -> "Plan":
        """The plan that computes everything either does (for a batch of problems, which
        share their colour path: `fit_many` groups them by `clamp` and `separate`)."""
        if (self.clamp, self.separate) != (other.clamp, other.separate):
            raise ValueError("plans of different colour paths (clamp, separate) have no union")
        return Plan(
            tuple(f for f in MATERIAL_FIELDS if f in self.fields or f in other.fields),
            self.lobe or other.lobe, self.constant or other.constant,
            self.general or other.general, self.clamp, self.separate,
        )


class ViewData(eqx.Module):
    """One view's staged data: `N` covered pixels, `K` samples per pixel, `L` lights (only the
    specular ones when the light colours are fixed)."""

    terms: dl.staging.LightTerms
    blend: Float[Array, "N K"]
    target: Float[Array, "N 3"]
    sqrt_weight: Float[Array, "N 3"]
    light_colors: tuple[Float[Array, "L 3"], Float[Array, "L 3"], Float[Array, "L 3"]]
    global_ambient: Float[Array, "3"]
    light_in: tuple[Float[Array, "NK 3"], Float[Array, "NK 3"]]  # staged `incoming_light`
    specular_in: Float[Array, "NK 3"]  # staged `incoming_specular` (fixed shininess), or 0
    constant: Float[Array, "NK 3"]  # the light of the fixed colour fields (see `Plan`)
    plan: Plan = eqx.field(static=True)

    @property
    def pixel_material(self) -> Int[Array, " N"]:
        """Each pixel's material index (its samples, the corners of its triangle, share it)."""
        return self.terms.material.reshape(self.blend.shape)[:, 0]


class Problem(eqx.Module):
    """Everything the residual needs: staged views, fixed values and the free set.

    The light of the fixed fields is folded into the views when they are built (`Plan`), so a
    `fixed` swapped in later (a new start) may differ from the built one in free entries only.
    """

    views: tuple[ViewData, ...]
    fixed: dl.Material
    free: FreeSet = eqx.field(static=True)

    @property
    def clamps(self) -> bool:
        """Whether some view clamps its vertex colours (then colours enter nonlinearly)."""
        return any(v.plan.clamp for v in self.views)

    @property
    def residual_count(self) -> int:
        return sum(int(np.prod(v.target.shape)) for v in self.views)

    def start(self) -> Float[Array, " P"]:
        """The unconstrained start `y` at the given values (`fixed`, the light colours)."""
        return self.free.unconstrained(
            self.free.values(self.fixed, [v.light_colors for v in self.views]))


def _light_of_field(field: str, light_in, specular_in):
    """What multiplies material colour `field` in the equation, per sample `(NK, 3)`."""
    if field == "emission":
        return jnp.ones_like(light_in[0])
    if field == "specular":
        return specular_in
    return light_in[("ambient", "diffuse").index(field)]


def render_view(view: ViewData, materials: dl.Material, colors) -> Float[Array, "N 3"]:
    """The covered pixels' linear colours from staged terms, computing what `view.plan` says."""
    plan, terms = view.plan, view.terms
    if plan.general:
        primary, secondary = dl.staging.combine(terms, materials, colors, view.global_ambient)
        return dl.staging.vertex_colors(view.blend, primary, secondary, clamp=plan.clamp,
                                separate=plan.separate)
    else:
        m = terms.material
        color = jnp.zeros_like(view.constant)
        for field in plan.fields:
            light = (
                dl.staging.incoming_specular(terms, materials.shininess[m], colors[2])
                if field == "specular" and plan.lobe
                else _light_of_field(field, view.light_in, view.specular_in)
            )
            color = color + getattr(materials, field)[m] * light
        if plan.constant:
            color = color + view.constant
    return blend_weights(view.blend, color)


def residuals_natural(theta: Float[Array, " P"], problem: Problem) -> Float[Array, " R"]:
    """Weighted residuals `sqrt(w) * (render - target)` of all views at physical values
    `theta`, flattened."""
    materials, colors = problem.free.assemble(
        problem.fixed, [v.light_colors for v in problem.views], theta)
    return jnp.concatenate(
        [
            (
                (render_view(view, materials, c) - view.target) * view.sqrt_weight
            ).reshape(-1)
            for view, c in zip(problem.views, colors)
        ]
    )


@Program
def _saturated(theta: Float[Array | np.ndarray, " P"], problem: Problem) -> Int[Array, ""]:
    materials, colors = problem.free.assemble(
        problem.fixed, [v.light_colors for v in problem.views], theta)
    count = jnp.zeros((), jnp.int32)
    for view, c in zip(problem.views, colors):
        if not view.plan.clamp:
            continue
        primary, secondary = dl.staging.combine(view.terms, materials, c, view.global_ambient)
        parts = (primary, secondary) if view.plan.separate else (primary + secondary,)
        outside = functools.reduce(jnp.logical_or, [jnp.any((x < 0) | (x > 1), axis=-1)
                                                    for x in parts])
        n, k = view.blend.shape
        usable = jnp.any(view.sqrt_weight > 0, axis=-1)
        count = count + jnp.sum(jnp.any(outside.reshape(n, k), axis=1) & usable,
                                dtype=jnp.int32)
    return count


def saturated_pixels(theta: Float[Array | np.ndarray, " P"], problem: Problem) -> int:
    """How many usable pixels have a vertex whose colour is clamped at `theta` (they pass no
    gradient through that vertex); 0 without vertex clamping."""
    return int(_saturated(theta, problem)) if problem.clamps else 0


def residuals(y: Float[Array, " P"], problem: Problem) -> Float[Array, " R"]:
    """The optimistix residual function `fn(y, args)` over unconstrained parameters."""
    return residuals_natural(problem.free.physical(y), problem)


def _target_array(target, view_index: int, camera: dl.Camera, clip_level):
    """Linear target pixels, the per-channel mask of clipped entries, the per-pixel mask of
    those its alpha shows, the target's name and the clip level applied (`None`: none given
    or implied by the file)."""
    where = f"views[{view_index}] target"
    if isinstance(target, dl.Image):
        pixels, alpha, name = target.pixels, target.alpha, target.path
        if clip_level is None and not target.is_float:
            clip_level = 1.0  # An LDR file saturates at its top code.
        if clip_level is None and "clip_level" in target.metadata:
            clip_level = float(target.metadata["clip_level"])
    else:
        array, alpha, name = np.asarray(target), None, where
        if not np.issubdtype(array.dtype, np.floating):
            # A photo loaded with PIL or imageio is 8-bit sRGB codes, not linear radiance:
            # fitting them as such converges to colours 255 times too large.
            raise dl.InputError(
                f"{where}: a {array.dtype} array is not linear radiance: read the image "
                "with difflight.read_image (it decodes 8- and 16-bit sRGB and marks clipped "
                "pixels), or pass linear floats (difflight.srgb_decode(codes / 255) for 8-bit "
                "sRGB)")
        pixels = array.astype(np.float64)
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        raise dl.InputError(f"{name}: target must be (H, W, 3), got shape {pixels.shape}")
    if pixels.shape[:2] != (camera.height, camera.width):
        raise dl.InputError(
            f"{name}: image is {pixels.shape[1]}x{pixels.shape[0]} but {where[:-7]}camera is "
            f"{camera.width}x{camera.height}"
        )
    bad = int(np.sum(~np.isfinite(pixels)))
    if bad:
        raise dl.InputError(f"{name}: {bad} pixel values are NaN or inf")
    clipped = (pixels >= clip_level - _CLIP_MARGIN if clip_level is not None
               else np.zeros(pixels.shape, bool))
    shown = np.ones(pixels.shape[:2], bool) if alpha is None else alpha > 0
    return np.asarray(pixels, np.float64), clipped, shown, name, clip_level


@dataclasses.dataclass
class Report:
    """What staging tells the user about the data (`FitResult.notes` and `.pixels`).

    - `notes`: one line each: target values left out as clipped, materials no pixel shows,
      a view of mostly back faces without `two_sided`.
    - `pixels`: per view, pixel counts: `frame`, `covered` (by an object), `used` (a channel
      in the fit), `clipped` (a channel at the clip level), `masked` (left out by the
      target's alpha or zero weights), `back_facing`.
    - `pixel_use`: per view, an `(H, W)` map: 0 no object, 1 in the fit (a channel of it), 2
      covered but left out (clipped or masked in every channel).
    """

    notes: list[str] = dataclasses.field(default_factory=list)
    pixels: list[dict] = dataclasses.field(default_factory=list)
    pixel_use: list[np.ndarray] = dataclasses.field(default_factory=list)


def _plateau(values: np.ndarray) -> tuple[float, int] | None:
    """`(1.0, count)` when many covered target values sit at exactly 1, their maximum, as a
    camera's clipped highlights do in a float file (smooth radiance almost never repeats its
    maximum): at least `_PLATEAU_MIN` values and `_PLATEAU_SHARE` of them."""
    count = int(np.count_nonzero(values == 1.0))
    if values.max() == 1.0 and count >= max(_PLATEAU_MIN, _PLATEAU_SHARE * values.size):
        return 1.0, count
    return None


def bucket(n: int, *, minimum: int = 256) -> int:
    """The padded pixel count for `n` pixels: the next power of two (at least `minimum`).

    Staging and `fit_many` pad pixel axes to it, so scenes of similar size share compiled code.
    """
    return max(minimum, 1 << max(n - 1, 0).bit_length())


def _decide_plan(colors, fixed, free: FreeSet, skips) -> tuple[Plan, tuple[int, ...], bool]:
    """A view's `Plan` (its `constant` decided later, from the staged values), the specular
    lights kept, and whether the specular term is kept at all; from concrete colours only."""
    if free.lights:  # light colours move: nothing can be folded
        fields = tuple(f for f, _ in free.materials if f != "shininess")
        return Plan(fields, True, False, True), tuple(range(colors[2].shape[0])), True
    free_fields = {f for f, _ in free.materials}
    keep = tuple(range(colors[2].shape[0]))
    if "specular_lights" in skips:  # lights with no specular colour add no highlight
        keep = tuple(int(i) for i in np.flatnonzero(np.any(colors[2] != 0, axis=1)))
    has_specular = "zero_specular" not in skips or (
        len(keep) > 0 and ("specular" in free_fields or bool(np.any(fixed.specular != 0)))
    )
    lobe = has_specular and ("shininess" in free_fields or "fixed_lobe" not in skips)
    present = tuple(f for f in COLOR_FIELDS if f != "specular" or has_specular)
    if "fixed_fields" in skips:
        fields = tuple(f for f in present if f in free_fields or (f == "specular" and lobe))
    else:
        fields = present
    return Plan(fields, lobe, False), keep, has_specular


# One light's columns at a time: compiled once per padded size, light type and model, so
# scenes that mix light types in any order and number share the compiled staging.
_stage_lights = Program(dl.staging.stage)


def _stage_padded(samples, lights, model, corners: int) -> dl.staging.LightTerms:
    """`dl.staging.stage` of a view's pixel-major samples (`corners` per pixel), padded at the end
    to `bucket(N)` pixels with copies of the last sample so views of similar size share the
    compiled staging; one light per compiled call, columns joined in numpy (no compile per
    light count)."""
    rows = samples.position.shape[0]
    take = np.concatenate([np.arange(rows),
                           np.full(bucket(rows // corners) * corners - rows, rows - 1)])
    samples = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[take]), samples)
    if not lights:
        return _stage_lights(samples, (), model)
    columns = [_stage_lights(samples, (light,), model) for light in lights]
    return jax.tree.map(
        lambda *xs: xs[0] if xs[0].ndim == 1 else jnp.asarray(np.concatenate(xs, axis=1)),
        *columns)


@Program
def _fold(terms, colors, ambient, fixed, plan: Plan, keep: tuple[int, ...],
          has_specular: bool):
    """The staged arrays of one view under `plan` (see `_plan_view`)."""
    light_in = dl.staging.incoming_light(terms, colors, ambient)
    zeros = jnp.zeros_like(light_in[0])
    if plan.general:
        return terms, colors, light_in, zeros, zeros
    keep_array = jnp.asarray(keep, jnp.int32)
    terms = jax.tree.map(lambda x: x if x.ndim == 1 else x[:, keep_array], terms)
    colors = tuple(c[keep_array] for c in colors)
    m = terms.material
    specular_in = (
        dl.staging.incoming_specular(terms, fixed.shininess[m], colors[2])
        if has_specular and not plan.lobe else zeros
    )
    constant = zeros
    for field in COLOR_FIELDS:
        if field not in plan.fields and (field != "specular" or has_specular):
            constant = constant + getattr(fixed, field)[m] * _light_of_field(
                field, light_in, specular_in)
    return terms, colors, light_in, specular_in, constant


def _plan_view(terms, lights, model, fixed, free: FreeSet, skips, **data) -> ViewData:
    """Decide a view's `Plan` (see `Plan`) and fold its staged `terms` (padded rows at the
    end, dropped here) into what the plan needs."""
    n, k = data["blend"].shape
    dtype = terms.factor.dtype
    colors = dl.staging.light_colors(lights, dtype)
    ambient = jnp.asarray(model.global_ambient, dtype)
    plan, keep, has_specular = _decide_plan(tuple(map(np.asarray, colors)),
                                            jax.tree.map(np.asarray, fixed), free, skips)
    if model.clamps_vertices:  # clamping is not linear in the colours: fold nothing
        fields = tuple(f for f, _ in free.materials if f != "shininess")
        plan = Plan(fields, True, False, True, True, model.separate_specular)
        keep, has_specular = tuple(range(colors[2].shape[0])), True
    terms, colors, light_in, specular_in, constant = _fold(
        terms, colors, ambient, fixed, plan, keep, has_specular)
    trim = lambda x: jnp.asarray(np.asarray(x)[:n * k])  # drop the padding (no compile)
    terms, light_in, specular_in, constant = jax.tree.map(
        trim, (terms, light_in, specular_in, constant))
    plan = dataclasses.replace(plan, constant=bool(np.any(np.asarray(constant) != 0)))
    return ViewData(terms=terms, light_colors=colors, global_ambient=ambient, light_in=light_in,
                    specular_in=specular_in, constant=constant, plan=plan, **data)


def build_problem(
    scene: dl.Scene,
    targets: Sequence,
    *,
    free: Sequence[str] | Mapping[str, Sequence[str]] = DEFAULT_FREE,
    free_lights: Sequence[str] = (),
    init: dl.Material | None = None,
    weights: Sequence | None = None,
    clip_level: float | None = None,
    gbuffers: Sequence[dl.GBuffer] | None = None,
    skips: Collection[str] = SKIPS,
    budget: dl.limits.Budget | None = None,
    report: "Report | None" = None,
) -> Problem:
    """Stage a scene's views against their targets (in the current default float dtype).

    **Arguments:**

    - `scene`: geometry, lights, cameras; its materials are the starting guess unless `init`.
    - `targets`: one per view: a `difflight.Image` (from `read_image`: LDR files have their
      clipped pixels left out automatically), or a linear `(H, W, 3)` array.
    - `free`: keyword only; material fields to fit, for all materials or per material name.
    - `free_lights`: keyword only; light colour fields (`ambient`, `diffuse`, `specular`) to fit
      as well, per view and light.
    - `init`: keyword only; the starting materials (a stack like `scene.materials`).
    - `weights`: keyword only; per view `(H, W)` or `(H, W, 3)` non-negative residual weights.
    - `clip_level`: keyword only; leave out target values at or above it. Default: 1 for LDR
      files, a float file's `clip_level` header, else 1 for a float target many of whose
      covered values sit at exactly 1, its maximum (clipped highlights; not in flat shading
      or under vertex clamping, which repeat such values themselves); `inf` keeps every
      value.
    - `gbuffers`: keyword only; precomputed `scene.gbuffers()` to reuse.
    - `skips`: keyword only; the static skips to apply (all by default; see `Plan` and
      `SKIPS`). Fewer skips give the same residual with more work: for checks and the benchmark.
    - `budget`: keyword only; the `difflight.limits.Budget` the staged problem's memory is counted
      against before it is built (default: one at the default limit; `fit_many` shares one
      over its batch).
    - `report`: keyword only; a `Report` to which what the user should know about the data
      is added: per view the pixels used and left out, and notes (target values left out as
      clipped, materials no pixel shows, mostly back faces without `two_sided`).
    """
    unknown = set(skips) - set(SKIPS)
    if unknown:
        raise ValueError(f"build_problem(skips=...): unknown {sorted(unknown)} (see SKIPS)")
    if clip_level is not None and not clip_level > 0:
        raise dl.InputError(f"clip_level: must be > 0, got {clip_level}")
    if len(targets) != len(scene.views):
        raise dl.InputError(
            f"{scene.path or 'scene'}: {len(scene.views)} view(s) but {len(targets)} target(s)"
        )
    gbuffers = scene.gbuffers() if gbuffers is None else gbuffers
    budget = dl.limits.Budget() if budget is None else budget
    for i, (g, view) in enumerate(zip(gbuffers, scene.views)):
        covered = int(np.count_nonzero(g.mask))
        if not covered:
            raise dl.InputError(
                f"{scene.path or 'scene'}: views[{i}]: no pixel of the image is covered by an "
                "object"
            )
        try:
            budget.add(f"fitting {covered:,} covered pixels under {len(view.lights)} lights",
                       covered * (_FIT_BYTES_PER_PIXEL + _FIT_BYTES_PER_PIXEL_LIGHT
                                  * len(view.lights)))
        except dl.InputError as e:
            raise dl.InputError(f"{scene.path or 'scene'}: views[{i}]: {e}") from None
    used = sorted(
        {int(m) for g in gbuffers for m in np.unique(g.material[g.mask])}
        | {
            int(m)
            for g, view in zip(gbuffers, scene.views)
            if view.model.two_sided
            for m in np.unique(g.back_material[g.mask & ~g.front_facing])
        }
    )
    free_set = resolve_free(
        free,
        scene.material_names,
        free_lights=free_lights,
        light_counts=[len(v.lights) for v in scene.views],
        used=used,
    )
    if not free_set.materials and not free_set.lights:
        raise dl.InputError("free: nothing to fit (no free parameter of a material in view)")
    fixed = scene.materials if init is None else init
    fixed = jax.tree.map(lambda x: jnp.asarray(x, jnp.asarray(1.0).dtype), fixed)
    views = []
    report = Report() if report is None else report
    unseen = [n for m, n in enumerate(scene.material_names) if m not in used]
    if unseen:
        report.notes.append(f"material(s) {', '.join(unseen)}: no pixel of any view shows "
                            "them; left at their starting values, not fitted")
    for i, (view, g, target) in enumerate(zip(scene.views, gbuffers, targets)):
        pixels, clipped, shown, name, applied = _target_array(target, i, view.camera,
                                                              clip_level)
        index = g.pixel_index
        target_flat = pixels.reshape(-1, 3)[index]
        clipped_flat = clipped.reshape(-1, 3)[index]
        # Flat shading repeats a vertex's colour over its triangle, and clamped vertex
        # colours reach exactly 1 themselves: no plateau is suspect there.
        suspect = (applied is None and view.model.shading != "flat"
                   and not view.model.clamps_vertices)
        plateau = _plateau(target_flat) if suspect else None
        if plateau is not None:
            top, count = plateau
            clipped_flat = clipped_flat | (target_flat >= top)
            report.notes.append(
                f"{name}: {count} covered values sit at exactly its maximum {top:g}, as "
                "clipped highlights do: left out (set clip_level, --clip-level, to choose; "
                "inf keeps every value)")
        weight = np.ones_like(target_flat)
        if weights is not None and weights[i] is not None:
            w = np.asarray(weights[i], np.float64)
            w = np.broadcast_to(w[..., None] if w.ndim == 2 else w, pixels.shape)
            if not np.all(np.isfinite(w)) or np.any(w < 0):
                raise dl.InputError(f"weights[{i}]: must be finite and >= 0")
            weight = w.reshape(-1, 3)[index]
        masked_flat = ~shown.reshape(-1)[index][:, None] | (weight == 0)
        usable_flat = ~clipped_flat & ~masked_flat
        if not np.any(target_flat[usable_flat] > 0):
            raise dl.InputError(f"{name}: target is black (or clipped) on every covered pixel")
        back = ~g.front_facing[g.mask]
        use = np.zeros(g.mask.shape, np.uint8)
        use.reshape(-1)[index] = np.where(usable_flat.any(axis=1), 1, 2)
        report.pixel_use.append(use)
        # The fit uses values (a pixel's channels), so values are counted; each covered value
        # is used, masked or clipped (masked first), and the three add up to `values`.
        masked_values = np.broadcast_to(masked_flat, clipped_flat.shape)
        report.pixels.append({
            "view": i, "frame": int(g.mask.size), "covered": int(index.size),
            "back_facing": int(np.count_nonzero(back)), "values": int(clipped_flat.size),
            "used_values": int(np.count_nonzero(usable_flat)),
            "clipped_values": int(np.count_nonzero(clipped_flat & ~masked_values)),
            "masked_values": int(np.count_nonzero(masked_values)),
        })
        if not view.model.two_sided and back.mean() > 0.5:
            report.notes.append(
                f"views[{i}]: {back.mean():.0%} of the covered pixels show back faces, lit "
                "as front ones without two_sided (a mesh wound clockwise? counter-clockwise "
                "faces are front: flip its faces, or set two_sided: true)")
        sqrt_weight = np.sqrt(weight) * usable_flat
        frags = dl.staging.fragments(g, view.camera, view.model)
        dtype = frags.samples.position.dtype
        # Lights built under another x64 mode carry another float dtype: match the samples'.
        lights = jax.tree.map(
            lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x,
            view.lights,
        )
        k = frags.corners
        terms = _stage_padded(frags.samples, lights, view.model, k)
        # Sort the pixels by the material that shades them: the per-material segment sums of
        # `_varpro` then add each material's pixels from one stretch of memory.
        rows = frags.weights.shape[0] * k
        pixel_material = np.asarray(terms.material)[:rows].reshape(-1, k)[:, 0]
        order = np.argsort(pixel_material, kind="stable")
        sample_order = np.concatenate([(order[:, None] * k + np.arange(k)).reshape(-1),
                                       np.arange(rows, terms.material.shape[0])])  # padding
        terms = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[sample_order]), terms)
        views.append(_plan_view(
            terms, lights, view.model, fixed, free_set, skips,
            blend=jnp.asarray(np.asarray(frags.weights)[order]),
            target=jnp.asarray(np.where(usable_flat, target_flat, 0.0)[order], dtype),
            sqrt_weight=jnp.asarray(sqrt_weight[order], dtype),
        ))
    return Problem(tuple(views), fixed, free_set)
