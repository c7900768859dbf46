"""Variable projection (Golub-Pereyra): colours in closed form, the solver over shininess only.

Given the shininess values every colour enters the image linearly: a pixel of material `m`
shows, per channel `c`,

    e_mc + a_mc * A_c + d_mc * D_c + s_mc * S_c(shininess_m)

with the incoming ambient, diffuse and specular light `A, D, S` (`incoming_light`,
`incoming_specular`). The best colours at given shininess are then `M x 3` independent 4x4
linear least-squares problems, whose normal equations are sums over each material's pixels (a
static slice: `build_problem` sorts the pixels by material). Levenberg-Marquardt (optimistix)
works on the projected residual over log-shininess alone and differentiates through the small
solves. With light colours and material colours both free the model is bilinear, and variable
projection does not apply.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

import difflight as dl

from ._params import shininess_of
from ._problem import Problem
from ._solve import AbstractStrategy


_LINEAR = ("emission", "ambient", "diffuse", "specular")


def _free_fields(problem: Problem, count: int) -> list[tuple[int, ...]]:
    """Per material, the positions in `_LINEAR` of its free colour fields (static)."""
    free = [set() for _ in range(count)]
    for field, indices in problem.free.materials:
        if field in _LINEAR:
            for i in indices:
                free[i].add(_LINEAR.index(field))
    return [tuple(sorted(f)) for f in free]


def _blend(view, per_sample):
    n, k = view.blend.shape
    x = per_sample.reshape(n, k, *per_sample.shape[1:])
    w = view.blend.reshape(n, k, *([1] * (per_sample.ndim - 1)))
    return jnp.sum(x * w, axis=1)


def _pixel_material(view):
    """Each pixel's material index `(N,)` (its samples share it)."""
    return view.terms.material.reshape(view.blend.shape)[:, 0]


def _per_material(view, count: int, reduce, *arrays):
    """Per material `m`, `reduce(*(x[pixels of m] for x in arrays))` (a sum over pixels),
    stacked to `(count, ...)`, zero where `m` has no pixel in this view.

    A staged view's pixels are sorted by material (`segments`: static slices); a padded view
    of `fit_many`'s batch has no segments, and zeroes the other materials' pixels instead."""
    if view.segments:
        sums = {m: reduce(*(x[a:b] for x in arrays)) for m, a, b in view.segments}
        zero = jnp.zeros_like(next(iter(sums.values())))
        return jnp.stack([sums.get(m, zero) for m in range(count)])
    pixel_material = _pixel_material(view)
    masked = lambda x, m: jnp.where((pixel_material == m).reshape(-1, *[1] * (x.ndim - 1)),
                                    x, 0.0)
    return jnp.stack([reduce(*(masked(x, m) for x in arrays)) for m in range(count)])


class _Static(eqx.Module):
    """The parts of the projection that do not depend on shininess, computed once per solve:
    per view the weighted emission/ambient/diffuse bases `(N, 3 fields, 3 channels)` and the
    weighted target, per material the Gram block and right-hand side of those three fields,
    `(M, 3 channels, 3, 3)` and `(M, 3, 3)`."""

    bases: tuple
    targets: tuple
    gram: jax.Array
    rhs: jax.Array


def _static(problem: Problem, count: int) -> _Static:
    bases, targets = [], []
    gram = rhs = 0.0
    for view in problem.views:
        ambient_in, diffuse_in = view.light_in
        per_sample = jnp.stack([jnp.ones_like(ambient_in), ambient_in, diffuse_in], axis=1)
        basis = _blend(view, per_sample) * view.sqrt_weight[:, None, :]
        target = view.target * view.sqrt_weight
        gram = gram + _per_material(view, count, lambda b: jnp.einsum("nfc,ngc->cfg", b, b),
                                    basis)
        rhs = rhs + _per_material(view, count, lambda b, t: jnp.einsum("nfc,nc->cf", b, t),
                                  basis, target)
        bases.append(basis)
        targets.append(target)
    return _Static(tuple(bases), tuple(targets), gram, rhs)


def _shown(problem: Problem, count: int) -> list[bool]:
    """Per material, whether any pixel may show it (statically known for sorted views)."""
    if not all(view.segments for view in problem.views):
        return [True] * count
    seen = {m for view in problem.views for m, _, _ in view.segments}
    return [m in seen for m in range(count)]


def project(log_shininess, problem: Problem, static: _Static):
    """The best colours at these shininess values, and the weighted residual they leave.

    Per material and channel the 4x4 normal equations of (emission, ambient, diffuse,
    specular) are the static 3x3 block plus the specular row, which is the only part that
    changes with shininess: five dot products per material, channel and iteration.

    **Returns:** `(colours, residual, losses)`: `{field: (M, 3)}` for the four colour fields,
    the residual `(R,)`, and each material's share of the loss `(M,)` (materials are
    independent given the lights, so each can pick its own shininess).
    """
    fixed = problem.fixed
    shininess = fixed.shininess
    for field, indices in problem.free.materials:
        if field == "shininess":
            shininess = shininess.at[jnp.asarray(indices)].set(shininess_of(log_shininess))
    count, dtype = shininess.shape[0], shininess.dtype
    free = _free_fields(problem, count)
    colors = jnp.stack([getattr(fixed, f) for f in _LINEAR], axis=1)  # (M, 4, 3)
    cross = square = spec_rhs = 0.0  # static basis . specular basis; its square; . target
    specular = []
    for view, basis, target in zip(problem.views, static.bases, static.targets):
        terms = view.terms
        spec = _blend(view, dl.incoming_specular(
            terms, shininess[terms.material], view.light_colors[2]
        )) * view.sqrt_weight
        cross = cross + _per_material(
            view, count, lambda b, sp: jnp.einsum("nfc,nc->cf", b, sp), basis, spec)
        square = square + _per_material(view, count, lambda sp: jnp.sum(sp**2, axis=0), spec)
        spec_rhs = spec_rhs + _per_material(
            view, count, lambda sp, t: jnp.sum(sp * t, axis=0), spec, target)
        specular.append(spec)
    for m, shown in enumerate(_shown(problem, count)):
        if not free[m] or not shown:
            continue
        gram = jnp.zeros((3, 4, 4), dtype)
        gram = gram.at[:, :3, :3].set(static.gram[m]).at[:, :3, 3].set(cross[m])
        gram = gram.at[:, 3, :3].set(cross[m]).at[:, 3, 3].set(square[m])
        rhs = jnp.concatenate([static.rhs[m], spec_rhs[m][:, None]], axis=1)  # (3, 4)
        f_idx, x_idx = list(free[m]), [f for f in range(4) if f not in free[m]]
        known = jnp.einsum("cfx,xc->cf", gram[:, f_idx][:, :, x_idx], colors[m, x_idx])
        system = gram[:, f_idx][:, :, f_idx]
        # A whisker of ridge keeps the factorisation alive when a trial step makes a column
        # vanish (a huge shininess leaves no highlight in view).
        eye = jnp.eye(len(f_idx), dtype=dtype)[None]
        scale = jnp.max(jnp.diagonal(system, axis1=-2, axis2=-1), axis=-1)
        ridge = jnp.finfo(dtype).eps * 16 * jnp.maximum(scale, jnp.finfo(dtype).tiny)
        system = system + ridge[:, None, None] * eye
        right = rhs[:, f_idx] - known
        # A padded material of a `fit_many` batch has no pixel: it keeps its colours.
        empty = scale == 0
        system = jnp.where(empty[:, None, None], eye, system)
        right = jnp.where(empty[:, None], colors[m, f_idx].T, right)
        solved = jnp.linalg.solve(system, right[..., None])[..., 0]
        colors = colors.at[m, f_idx].set(solved.T)
    residual = []
    losses = jnp.zeros((count,), dtype)
    for view, basis, target, spec in zip(problem.views, static.bases, static.targets, specular):
        if view.segments:  # each material's pixels are one slice
            for m, a, b in view.segments:
                image = (jnp.einsum("nfc,fc->nc", basis[a:b], colors[m, :3])
                         + spec[a:b] * colors[m, 3][None, :])
                residual.append((image - target[a:b]).reshape(-1))
                losses = losses.at[m].add(0.5 * jnp.sum(residual[-1] ** 2))
        else:
            own = colors[_pixel_material(view)]  # (N, 4, 3)
            image = jnp.einsum("nfc,nfc->nc", basis, own[:, :3]) + spec * own[:, 3]
            residual.append((image - target).reshape(-1))
            losses = losses + _per_material(view, count, lambda r: 0.5 * jnp.sum(r**2),
                                            image - target)
    return {f: colors[:, i] for i, f in enumerate(_LINEAR)}, jnp.concatenate(residual), losses


class VariableProjection(AbstractStrategy):
    """The solver's unknowns are the free log-shininess values; the colours are projected in
    closed form at each of them (`project`). Needs the light colours fixed."""

    name = "varpro"

    def prepare(self, problem):
        return problem, _static(problem, problem.fixed.shininess.shape[0])

    def residual(self, y, args):
        problem, static = args
        return project(y, problem, static)[1]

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


# The multi-start grid of shininess values, beside the given start: from broad to mirror-like.
START_GRID = (1.0, 4.0, 16.0, 64.0, 256.0, 1024.0, 4096.0, 16384.0)


@eqx.filter_jit
def _best_start(problem: Problem) -> Float[Array, " P"]:
    count = problem.fixed.shininess.shape[0]
    static = _static(problem, count)
    free = problem.free
    start = free.split(problem.start())["shininess"]
    grid = jnp.log(jnp.asarray(START_GRID, start.dtype))
    candidates = jnp.concatenate([start[None], jnp.broadcast_to(grid[:, None],
                                                                (grid.size, start.size))])
    colors, _, losses = jax.vmap(lambda c: project(c, problem, static))(candidates)
    indices = dict(free.materials)["shininess"]
    best = jnp.argmin(losses[:, jnp.asarray(indices)], axis=0)  # per free shininess
    chosen = candidates[best, jnp.arange(len(indices))]
    # Materials without a free shininess see the same value in every row: take row 0.
    rows = jnp.zeros((count,), best.dtype).at[jnp.asarray(indices)].set(best)
    picked = {f: c[rows, jnp.arange(count)] for f, c in colors.items()}
    return free.unconstrained(free.join({
        field: shininess_of(chosen) if field == "shininess"
        else jnp.maximum(picked[field][jnp.asarray(ix)], 0.0)
        for field, ix in free.materials
    }))


def multistart(problem: Problem) -> Float[Array, " P"]:
    """A better start `y` than `problem`'s own: per material, the shininess (the given one or
    one of `START_GRID`) whose projected loss is least, and the colours projected there
    (clipped at 0). Without a free shininess, or with free light colours (the projection needs
    them fixed), `problem`'s own start.

    A start far off in shininess can leave a material's lobe on no pixel, where d/ds = 0 and
    a local solver stops on the spot; the projected loss sees every candidate at once.
    """
    if problem.free.lights or "shininess" not in dict(problem.free.materials):
        return problem.start()
    return _best_start(problem)
