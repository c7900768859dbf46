"""Variable projection (Golub-Pereyra): colours in closed form, the solver over shininess only.

Given the shininess values every colour enters the image linearly: a pixel of material `m`
shows, per channel `c`,

    e_mc + a_mc * A_c + d_mc * D_c + s_mc * S_c(shininess_m)

with the incoming ambient, diffuse and specular light `A, D, S` (`incoming_light`,
`incoming_specular`). The best colours at given shininess are then `M x 3` independent 4x4
linear least-squares problems, whose normal equations are sums over each material's pixels:
segment sums over the pixels' material indices, one program whatever the number of
materials, solved as one batch of 4x4 systems. Levenberg-Marquardt (optimistix) works on the
projected residual over log-shininess alone and differentiates through the small solves.
With light colours and material colours both free the model is bilinear, and variable
projection does not apply.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

import difflight as dl
from difflight._material import COLOR_FIELDS
from difflight._shade import blend_weights

from ._cache import Program
from ._params import LOG_SHININESS_LIMIT, shininess_of
from ._problem import Problem
from ._solve import AbstractStrategy
from ._solvers import use_block_normal


def _free_mask(problem: Problem, count: int) -> np.ndarray:
    """`(M, 4)`: whether each material's `COLOR_FIELDS` colour field is free (static)."""
    mask = np.zeros((count, len(COLOR_FIELDS)), bool)
    for field, indices in problem.free.materials:
        if field in COLOR_FIELDS:
            mask[list(indices), COLOR_FIELDS.index(field)] = True
    return mask


def _per_material(view, count: int, values):
    """Sums of `values` `(N, ...)` over each material's pixels: `(count, ...)`, zero for a
    material without pixels. (Padded pixels of `fit_many`'s batch have zero weight, hence
    zero values.)"""
    return jax.ops.segment_sum(values, view.pixel_material, num_segments=count)


class _Static(eqx.Module):
    """The parts of the projection that do not depend on shininess, computed once per solve:
    per view the weighted emission/ambient/diffuse bases `(N, 3 fields, 3 channels)` and the
    weighted target, per material the Gram block and right-hand side of those three fields,
    `(M, 3 channels, 3, 3)` and `(M, 3 channels, 3)`."""

    bases: tuple
    targets: tuple
    gram: Float[Array, "M 3 3 3"]
    rhs: Float[Array, "M 3 3"]


def _static(problem: Problem, count: int) -> _Static:
    bases, targets = [], []
    gram = rhs = 0.0
    for view in problem.views:
        ambient_in, diffuse_in = view.light_in
        per_sample = jnp.stack([jnp.ones_like(ambient_in), ambient_in, diffuse_in], axis=1)
        basis = blend_weights(view.blend, per_sample) * view.sqrt_weight[:, None, :]
        target = view.target * view.sqrt_weight
        gram = gram + _per_material(view, count, jnp.einsum("nfc,ngc->ncfg", basis, basis))
        rhs = rhs + _per_material(view, count, jnp.einsum("nfc,nc->ncf", basis, target))
        bases.append(basis)
        targets.append(target)
    return _Static(tuple(bases), tuple(targets), gram, rhs)


def _solve_colors(gram: Float[Array, "M 3 4 4"], rhs: Float[Array, "M 3 4"],
                   known: Float[Array, "M 3 4"], free: Bool[Array, "M 4"]):
    """Per material and channel, the least-squares colours of the free fields given the
    others (`known`): the normal equations restricted to the free fields, as one batch of
    4x4 systems whose fixed rows and columns are the identity (so fixed fields keep their
    value, and a material with no free field, or no pixel, keeps all of its)."""
    dtype = gram.dtype
    free_f = free[:, None, :].astype(dtype)  # (M, 1, 4)
    both = free_f[..., :, None] * free_f[..., None, :]
    eye = jnp.broadcast_to(jnp.eye(4, dtype=dtype), gram.shape)
    right = rhs - jnp.einsum("mcfg,mcg->mcf", gram, (1 - free_f) * known)
    diagonal = jnp.diagonal(gram, axis1=-2, axis2=-1)
    scale = jnp.max(jnp.where(free[:, None, :], diagonal, 0.0), axis=-1)  # (M, 3)
    # A whisker of ridge keeps the factorisation alive when a trial step makes a column
    # vanish (a huge shininess leaves no highlight in view).
    ridge = jnp.finfo(dtype).eps * 16 * jnp.maximum(scale, jnp.finfo(dtype).tiny)
    system = both * gram + eye * ((1 - free_f) + free_f * ridge[..., None])[..., None, :]
    right = jnp.where(free[:, None, :], right, known)
    empty = (scale == 0)[..., None, None]  # no pixel (a padded material of `fit_many`)
    system = jnp.where(empty, eye, system)
    right = jnp.where(empty[..., 0], known, right)
    return jnp.linalg.solve(system, right[..., None])[..., 0]


def project(log_shininess, problem: Problem, static: _Static):
    """The best colours at these shininess values, and the weighted residual they leave.

    Per material and channel the 4x4 normal equations of (emission, ambient, diffuse,
    specular) are the static 3x3 block plus the specular row, which is the only part that
    changes with shininess: five segment sums per pixel and iteration.

    **Returns:** `(colours, residual, losses)`: `{field: (M, 3)}` for the four colour fields,
    the residual `(R,)`, and each material's share of the loss `(M,)` (materials are
    independent given the lights, so each can pick its own shininess).
    """
    fixed = problem.fixed
    shininess = fixed.shininess
    for field, indices in problem.free.materials:
        if field == "shininess":
            shininess = shininess.at[jnp.asarray(indices)].set(shininess_of(log_shininess))
    count = shininess.shape[0]
    cross = square = spec_rhs = 0.0  # static basis . specular basis; its square; . target
    specular = []
    for view, basis, target in zip(problem.views, static.bases, static.targets):
        terms = view.terms
        spec = blend_weights(view.blend, dl.staging.incoming_specular(
            terms, shininess[terms.material], view.light_colors[2]
        )) * view.sqrt_weight
        cross = cross + _per_material(view, count, jnp.einsum("nfc,nc->ncf", basis, spec))
        square = square + _per_material(view, count, spec**2)
        spec_rhs = spec_rhs + _per_material(view, count, spec * target)
        specular.append(spec)
    gram = jnp.concatenate([
        jnp.concatenate([static.gram, cross[..., :, None]], axis=-1),
        jnp.concatenate([cross, square[..., None]], axis=-1)[..., None, :],
    ], axis=-2)  # (M, 3 channels, 4, 4)
    rhs = jnp.concatenate([static.rhs, spec_rhs[..., None]], axis=-1)  # (M, 3, 4)
    known = jnp.stack([getattr(fixed, f) for f in COLOR_FIELDS], axis=-1)  # (M, 3, 4)
    colors = _solve_colors(gram, rhs, known, jnp.asarray(_free_mask(problem, count)))
    residual = []
    losses = jnp.zeros((count,), gram.dtype)
    for view, basis, target, spec in zip(problem.views, static.bases, static.targets, specular):
        own = colors[view.pixel_material]  # (N, 3 channels, 4 fields)
        image = jnp.einsum("nfc,ncf->nc", basis, own[..., :3]) + spec * own[..., 3]
        residual.append((image - target).reshape(-1))
        losses = losses + _per_material(view, count, 0.5 * jnp.sum((image - target)**2, axis=1))
    return ({f: colors[..., i] for i, f in enumerate(COLOR_FIELDS)}, jnp.concatenate(residual),
            losses)


def _owners(problem: Problem) -> Int[Array, " R"]:
    """For each entry of the projected residual, the position in the solver's `y` (the free
    log-shininess values) of the one that moves it, or -1 where its material's shininess is
    fixed."""
    count = problem.fixed.shininess.shape[0]
    slot = np.full(count, -1, np.int32)
    indices = dict(problem.free.materials).get("shininess", ())
    slot[list(indices)] = np.arange(len(indices), dtype=np.int32)
    slot = jnp.asarray(slot)
    return jnp.concatenate([jnp.repeat(slot[view.pixel_material], 3)
                            for view in problem.views])


@jax.custom_jvp
def _projected_residual(log_shininess, problem: Problem, static: _Static):
    return project(log_shininess, problem, static)[1]


@_projected_residual.defjvp
def _projected_residual_jvp(primals, tangents):
    """The projected residual is separable: with the lights fixed, a pixel's residual moves
    with its own material's shininess only (its colours are projected from its material's
    pixels alone). So the whole Jacobian, one non-zero per row, comes from one JVP along all
    shininess values at once, and the solver's per-parameter products are a gather and a
    multiply: the cost of a step no longer grows with the number of materials."""
    log_shininess, problem, static = primals
    residual, slope = jax.jvp(lambda l: project(l, problem, static)[1], (log_shininess,),
                              (jnp.ones_like(log_shininess),))
    owner = _owners(problem)
    moved = tangents[0][jnp.maximum(owner, 0)]
    return residual, jnp.where(owner >= 0, slope * moved, 0.0)


class VariableProjection(AbstractStrategy):
    """The solver's unknowns are the free log-shininess values; the colours are projected in
    closed form at each of them (`project`). Needs the light colours fixed."""

    name = "varpro"

    def prepare(self, problem):
        return problem, _static(problem, problem.fixed.shininess.shape[0])

    def residual(self, y, args):
        problem, static = args
        return _projected_residual(y, problem, static)

    def theta(self, y, args):
        problem, static = args
        colors = project(y, problem, static)[0]
        blocks = {field: colors[field][jnp.asarray(indices)]
                  for field, indices in problem.free.materials if field != "shininess"}
        if y.size:
            blocks["shininess"] = shininess_of(y)
        return problem.free.join(blocks)

    def start(self, problem, y):
        return problem.free.split(y).get("shininess", y[:0])

    def adapt(self, solver, problem):
        """Levenberg-Marquardt (by default a QR of the whole `(R + S) x S` damped Jacobian)
        solves its normal equations as a diagonal instead: the Jacobian is separable (one
        non-zero per row), so `J^T J` is diagonal, and a step costs two passes over the
        residual whatever the number of materials (a QR costs `R x S^2`)."""
        return use_block_normal(solver, range(len(dict(problem.free.materials).get(
            "shininess", ()))))


# The multi-start grid of shininess values, beside the given start: from none (GL's 0^0 = 1:
# a specular colour without a lobe; as its log, the lower end of `shininess_of`) through
# broad to mirror-like.
START_GRID = (0.0, 1.0, 4.0, 16.0, 64.0, 256.0, 1024.0, 4096.0, 16384.0)


@Program
def _best_start(problem: Problem) -> Float[Array, " P"]:
    count = problem.fixed.shininess.shape[0]
    static = _static(problem, count)
    free = problem.free
    start = free.split(problem.start())["shininess"]
    grid = jnp.maximum(jnp.log(jnp.asarray(START_GRID, start.dtype)), -LOG_SHININESS_LIMIT)
    candidates = jnp.concatenate([start[None], jnp.broadcast_to(grid[:, None],
                                                                (grid.size, start.size))])
    colors, _, losses = jax.vmap(lambda c: project(c, problem, static))(candidates)
    indices = dict(free.materials)["shininess"]
    best = jnp.argmin(losses[:, jnp.asarray(indices)], axis=0)  # per free shininess
    chosen = candidates[best, jnp.arange(len(indices))]
    # Materials without a free shininess see the same value in every row: take row 0.
    rows = jnp.zeros((count,), best.dtype).at[jnp.asarray(indices)].set(best)
    picked = {f: c[rows, jnp.arange(count)] for f, c in colors.items()}
    y = free.split(free.unconstrained(free.join({
        field: shininess_of(chosen) if field == "shininess"
        else jnp.maximum(picked[field][jnp.asarray(ix)], 0.0)
        for field, ix in free.materials
    })))
    # The chosen log-shininess as it is: `unconstrained` floors a start at 1e-3, where a
    # shininess of 0 would crawl toward its boundary for hundreds of steps.
    return free.join(y | {"shininess": chosen})


def multistart_applies(problem: Problem) -> bool:
    """The multi-start needs a free shininess and fixed light colours (it projects colours)."""
    return not problem.free.lights and "shininess" in dict(problem.free.materials)


def use_multistart(problem: Problem, requested: bool | None) -> bool:
    """`fit`'s `multistart` option: `None` is wherever it applies; `True` where it does not
    is a one-line error."""
    if requested and not multistart_applies(problem):
        raise dl.InputError("multistart: needs a free shininess and fixed light colours")
    return multistart_applies(problem) if requested is None else requested


def multistart(problem: Problem) -> Float[Array, " P"]:
    """A better start `y` than `problem`'s own: per material, the shininess (the given one or
    one of `START_GRID`) whose projected loss is least, and the colours projected there
    (clipped at 0). Without a free shininess, or with free light colours (the projection needs
    them fixed), `problem`'s own start.

    A start far off in shininess can leave a material's lobe on no pixel, where d/ds = 0 and
    a local solver stops on the spot; the projected loss sees every candidate at once.
    """
    return _best_start(problem) if multistart_applies(problem) else problem.start()
