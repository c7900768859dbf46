"""The textured fit's linear operator `A` and its data: the staged problem's types, each
pixel's bilinear lookups (`_lookup`) and their transpose (`_splat`), `A x` (`apply`) and
`A^T r` (`apply_transpose`), and the weighted light per field at a shininess (`light_bases`).
"""

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

import difflight as dl
from difflight._shade import blend_weights

from .._params import shininess_of


__all__ = ["CORNER", "STENCIL", "Block", "Coupling", "TexturedProblem", "TexturedView", "Tiles",
    "apply", "apply_transpose", "light_bases", "shininess_at"]


# A stencil coupling's texel offsets `(dy, dx)`, in the order of its entries.
STENCIL = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1))
# A lookup's taps: offsets `(down, right)` from its corner texel, in texels.
CORNER = ((0, 0), (0, 1), (1, 0), (1, 1))


@dataclasses.dataclass(frozen=True)
class Block:
    """One unknown colour of the linear problem: material `material`'s field `field`, a
    texture of `shape` texels (`None`: one constant colour), at rows `offset:offset+size` of
    the unknowns; `free` (fitted) or fixed at its start (a fixed textured field)."""

    material: int
    field: str
    shape: tuple[int, int] | None
    offset: int
    free: bool
    wrap: str = "repeat"
    filter: str = "linear"

    @property
    def size(self) -> int:
        return 1 if self.shape is None else self.shape[0] * self.shape[1]


class TexturedView(eqx.Module):
    """One view's staged data, channel-major (`N` pixels in `build_problem`'s order, sorted
    by material, `F` fields, `K` samples per pixel): the weighted light per field (zero for
    specular while its lobe moves), the weighted target less the fixed fields' light, and per
    unknown block the pixels of its material (`ranges`, a stretch of the sorted pixels) and
    a textured block's taps there (`corner`, the texel at the top left of the 2 x 2 square
    its lookup reads, and `weight` per tap at the `CORNER` offsets from it; `None` for a
    constant)."""

    basis: Float[Array, "F 3 N"]
    target: Float[Array, "3 N"]
    sqrt_weight: Float[Array, "3 N"]
    # Each block's taps are over its own material's pixels: as many as those (`_n`).
    corner: tuple[Int[Array, " _n"] | None, ...]
    weight: tuple[Float[Array, "4 _n"] | None, ...]
    terms: dl.staging.LightTerms
    blend: Float[Array, "N K"]
    specular_colors: Float[Array, "L 3"]
    ranges: tuple[tuple[int, int], ...] = eqx.field(static=True)
    lobe: bool = eqx.field(static=True)


class Coupling(eqx.Module):
    """The normal matrix's entries between two free unknown blocks of one material, rows of
    block `row`, columns of block `column`. Two textures of one shape couple texels at most
    one apart (a bilinear lookup reads a 2 x 2 square, across the edge where it repeats): a
    9-point `stencil`, entries `(9, P)` by offset `(dy, dx)` in row-major order of
    `STENCIL`. So do a texture and one `stride = (sy, sx)` times coarser (row texel
    `(i, j)` and column texel `(i // sy + dy, j // sx + dx)`); the coarse one's rows are
    then this coupling's transpose, applied from its entries (`partner`, no entries of its
    own). Any other pair in ELL form: row `a` holds the entries at columns
    `neighbours[a, :]` (padded with zero entries), flattened `(P, K)`; `whole`: every row
    holds every column in order (a constant and the texture it covers, either way round),
    so a product needs no gather. `slots[v]` places
    each of view `v`'s pixel contributions `(taps of row, taps of column, pixels)` among
    the flattened entries; `diagonal` (for `row == column`) is each row's own entry there
    (a zero where no pixel reads the row). `moving`: the entries change with the shininess
    (a moving lobe's specular)."""

    neighbours: Int[Array, "P K"] | None
    slots: tuple[Int[Array, " _C"] | None, ...]
    diagonal: Int[Array, " P"] | None
    row: int = eqx.field(static=True)
    column: int = eqx.field(static=True)
    moving: bool = eqx.field(static=True)
    stencil: bool = eqx.field(static=True, default=False)
    stride: tuple[int, int] = eqx.field(static=True, default=(1, 1))
    partner: int | None = eqx.field(static=True, default=None)
    whole: bool = eqx.field(static=True, default=False)

    @property
    def width(self) -> int:
        """Entries per row."""
        if self.partner is not None:
            return 0
        return len(STENCIL) if self.stencil else int(self.neighbours.shape[1])


class Tiles(eqx.Module):
    """A free texture's `TILE x TILE` texel tiles, the block-Jacobi preconditioner's blocks
    (the texture padded to whole tiles; tile `t` in row-major order of the tiles, its texels
    in row-major order within it): `slots[t, i, j]` the entry between the tile's texels `i`
    and `j` among its self-coupling's entries (-1: none, or a padding texel), `prior` the
    smoothness prior's Laplacian there (`None` without one)."""

    slots: Int[Array, "T S S"]
    prior: Float[Array, "T S S"] | None
    block: int = eqx.field(static=True)
    coupling: int = eqx.field(static=True)


class TexturedProblem(eqx.Module):
    """The textured fit's staged problem: views, the unknowns' start `(3, U)` (channel
    major), which are free, and the shininess values (`shininess_free` the materials whose
    shininess the solver moves); the normal matrix's couplings, with the entries of those
    that do not move with the shininess (`fixed_entries`, `None` for moving ones). The
    entries and tile inverses hold `channels` channels: 1 where every view's light is one in
    R, G and B (grey lights, `_grey`), so the normal matrix is one for all three (broadcast
    against the unknowns' three), else 3."""

    views: tuple[TexturedView, ...]
    couplings: tuple[Coupling, ...]
    fixed_entries: tuple[Float[Array, "_C _PK"] | None, ...]
    tiles: tuple[Tiles, ...]
    fixed_tile_inverses: tuple[Float[Array, "_C _S _S _T"] | None, ...]
    start: Float[Array, "3 U"]
    free_mask: Float[Array, "1 U"]
    shininess: Float[Array, " M"]
    blocks: tuple[Block, ...] = eqx.field(static=True)
    fields: tuple[str, ...] = eqx.field(static=True)
    shininess_free: tuple[int, ...] = eqx.field(static=True)
    smoothness: float = eqx.field(static=True, default=0.0)
    channels: int = eqx.field(static=True, default=3)
    factored: tuple[int, ...] = eqx.field(static=True, default=())
    # The factored textures' `factor.HostFactors` (`None` without any), equal only to itself.
    factors: object = eqx.field(static=True, default=None)
    # Over the factored textures, the unknowns their factorizations hold (`factor_problem`):
    # there `determined` (1 or 3 rows, as `channels`).
    factored_seen: Float[Array, "_C U"] | None = None
    # `A^T (b - A_fixed start)` over the blocks whose light does not move (`_moves`), once;
    # `None` where a fixed block's light moves (and with it this).
    still_pulled: Float[Array, "3 U"] | None = None

    @property
    def size(self) -> int:
        return int(self.start.shape[1])


def _moves(views, block: Block) -> bool:
    """Whether a block's light moves with the shininess in these views (a moving lobe's
    specular)."""
    return block.field == "specular" and any(v.lobe for v in views)


def _corner_taps(shape: tuple[int, int], taps: np.ndarray, weights: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """`texture_taps`' taps `(n, 4)` as `_lookup` reads them: the corner texel (the top left
    of the lookup's 2 x 2 square; its flat index) and the weights `(4, n)` at the `CORNER`
    offsets from it, across the edge as a repeating texture wraps (a tap a clamped or nearest
    lookup reads twice has its weights summed, the offset it does not read a weight of 0)."""
    h, w = shape
    rows, columns = np.divmod(taps, w)
    # The top row is the lookup's second (rows count down from the top, v up), the left
    # column its first.
    corner = (rows[:, 2], columns[:, 0])
    dy, dx = (rows - corner[0][:, None]) % h, (columns - corner[1][:, None]) % w
    if not np.all((dy <= 1) & (dx <= 1)):
        raise RuntimeError("a bilinear lookup's taps lie outside a 2 x 2 square")
    out = np.zeros((len(CORNER), len(taps)), weights.dtype)
    pixels = np.arange(len(taps))
    for k in range(taps.shape[1]):  # each pixel once per tap: no repeated index
        out[2 * dy[:, k] + dx[:, k], pixels] += weights[:, k]
    return corner[0] * w + corner[1], out


def _taps(view: TexturedView, k: int, block: Block) -> np.ndarray:
    """Block `k`'s texel indices `(taps, n)` over its pixels in `view` (a constant: one
    tap, index 0; `_corner_texels` for a texture)."""
    start, end = view.ranges[k]
    if view.corner[k] is None:
        return np.zeros((1, end - start), np.int64)
    return _corner_texels(block.shape, np.asarray(view.corner[k], np.int64),
                          np.asarray(view.weight[k]))


def _corner_texels(shape: tuple[int, int], corner: Int[Array | np.ndarray, " n"],
                   weight: Float[Array | np.ndarray, "4 n"]) -> Int[Array | np.ndarray, "4 n"]:
    """The texels of a lookup's taps at the `CORNER` offsets from `corner`, across the edge
    as a repeating texture wraps; a tap of weight 0 at the corner's texel (a nearest
    lookup's taps are then its one texel, as are a clamped lookup's past the edge). NumPy
    or JAX arrays, as given."""
    xp = corner.__array_namespace__()
    h, w = shape
    rows, columns = corner // w, corner % w
    taps = xp.stack([((rows + dy) % h) * w + (columns + dx) % w for dy, dx in CORNER])
    return xp.where(weight != 0, taps, taps[0])


def _stencil_places(row: tuple[int, int], column: tuple[int, int],
                    rows: Int[Array | np.ndarray, "..."], columns: Int[Array | np.ndarray, "..."]
                    ) -> Int[Array | np.ndarray, "..."]:
    """Each pair's place in `STENCIL` between a texture of shape `row` and one of shape
    `column` that many times coarser (`stride = row // column` per axis; `(1, 1)`: one
    shape): row texel `(i, j)` and column texel `(i // sy + dy, j // sx + dx)` (the
    difference modulo the column texture's size, across the edge where it repeats: 0, +1,
    -1 in this order of precedence where it is 1 or 2 texels wide), -1 for a pair farther
    apart. NumPy or JAX arrays, as given (broadcast against each other)."""
    xp = rows.__array_namespace__()
    (h, w), (hc, wc) = row, column
    places = []
    for a, b, size, step in ((rows // w, columns // wc, hc, h // hc),
                             (rows % w, columns % wc, wc, w // wc)):
        gap = (b - a // step) % size
        places.append(xp.where(gap == 0, 1, xp.where(gap == 1, 2, xp.where(
            gap == size - 1, 0, -len(STENCIL)))))
    out = places[0] * 3 + places[1]
    return xp.where(out < 0, -1, out)


def _stretched(parts: dict, length: int, dtype) -> Float[Array, "3 L"]:
    """A `(3, length)` vector from parts over disjoint stretches (`parts[start, end]`, `(1 or
    3, end - start)`), zero between them: one concatenation (updating a slice of the whole
    vector per part copies it each time)."""
    pieces, done = [], 0
    for (start, end), part in sorted(parts.items()):
        pieces += [jnp.zeros((3, start - done), dtype), jnp.broadcast_to(part, (3, end - start))]
        done = end
    pieces.append(jnp.zeros((3, length - done), dtype))
    return jnp.concatenate(pieces, axis=1)


def _joined(problem: TexturedProblem, parts: dict, rest=None) -> Float[Array, "3 U"]:
    """A vector over the unknowns from per-block parts (`parts[k]`, `(1 or 3, size)`, for
    block `k`), `rest(block)` (zero by default) for the blocks without one."""
    stretches = {}
    for k, b in enumerate(problem.blocks):
        part = parts[k] if k in parts else None if rest is None else rest(b)
        if part is not None:
            stretches[b.offset, b.offset + b.size] = part
    return _stretched(stretches, problem.size, problem.start.dtype)


def light_bases(problem: TexturedProblem, shininess: Float[Array, " M"]) -> list:
    """Each view's weighted light per field `(F, 3, N)` at these shininess values."""
    out = []
    for view in problem.views:
        basis = view.basis
        if view.lobe:
            terms = view.terms
            specular = blend_weights(view.blend, dl.staging.incoming_specular(
                terms, shininess[terms.material], view.specular_colors)).T * view.sqrt_weight
            basis = basis.at[problem.fields.index("specular")].set(specular)
        out.append(basis)
    return out


def _shifted(texels: Float[Array, "3 B"], shape: tuple[int, int]) -> Float[Array, "B 12"]:
    """Per texel its `CORNER` neighbours' colours `(channel, tap)` (across the edge as a
    repeating texture wraps), so that a lookup reads one row of 12 per pixel: on a CPU a
    third of the time of four gathers of single values."""
    h, w = shape
    grid = texels.reshape(3, h, w)
    shifted = jnp.stack([jnp.roll(grid, (-dy, -dx), axis=(1, 2)) for dy, dx in CORNER], axis=-1)
    return shifted.transpose(1, 2, 0, 3).reshape(h * w, 3 * len(CORNER))


def _lookup(shifted: Float[Array, "B 12"], corner: Int[Array, " n"], weight: Float[Array, "4 n"]
            ) -> Float[Array, "3 n"]:
    """Each pixel's bilinear lookup from its texture's `_shifted` rows."""
    rows = shifted.at[corner].get(mode="promise_in_bounds")
    return jnp.sum(rows.reshape(-1, 3, len(CORNER)) * weight.T[:, None, :], axis=-1).T


def _splat(values: Float[Array, "3 n"], corner: Int[Array, " n"], weight: Float[Array, "4 n"],
           shape: tuple[int, int]) -> Float[Array, "3 B"]:
    """`_lookup`'s transpose: each pixel's taps scattered as one row, then moved back from
    the corner to the texel each tap reads."""
    h, w = shape
    taps = (values.T[:, :, None] * weight.T[:, None, :]).reshape(-1, 3 * len(CORNER))
    rows = jnp.zeros((h * w, taps.shape[1]), values.dtype).at[corner].add(
        taps, mode="promise_in_bounds").reshape(h, w, 3, len(CORNER))
    out = sum(jnp.roll(rows[..., k], (dy, dx), axis=(0, 1)) for k, (dy, dx) in enumerate(CORNER))
    return out.reshape(h * w, 3).T


def apply(problem: TexturedProblem, bases, x: Float[Array, "3 U"], only=None) -> list:
    """`A x` per view `(3, N)`: each pixel's weighted colour from the unknowns (from the
    blocks `only` keeps, a predicate on a `Block`, if given)."""
    used = [k for k, b in enumerate(problem.blocks) if only is None or only(b)]
    # Each texture's shifted rows once, for every view's lookups.
    shifted = {k: _shifted(x[:, b.offset:b.offset + b.size], b.shape)
               for k, b in enumerate(problem.blocks) if k in used and b.shape is not None}
    out = []
    for view, basis in zip(problem.views, bases):
        parts = {}  # per stretch of pixels (a material's), the blocks' sum there
        for k in used:
            b, (start, end) = problem.blocks[k], view.ranges[k]
            if start == end:
                continue
            value = (x[:, b.offset:b.offset + b.size] if b.shape is None
                     else _lookup(shifted[k], view.corner[k], view.weight[k]))
            part = basis[problem.fields.index(b.field), :, start:end] * value
            parts[start, end] = parts[start, end] + part if (start, end) in parts else part
        out.append(_stretched(parts, view.target.shape[1], x.dtype))
    return out


def apply_transpose(problem: TexturedProblem, bases, residuals, only=None
                    ) -> Float[Array, "3 U"]:
    """`A^T r`: each pixel's weighted residual onto the unknowns it reads (those of the
    blocks `only` keeps, if given; zero elsewhere)."""
    parts = {}
    for view, basis, r in zip(problem.views, bases, residuals):
        for k, (b, (start, end), corner, weight) in enumerate(zip(
                problem.blocks, view.ranges, view.corner, view.weight)):
            if start == end or (only is not None and not only(b)):
                continue
            light = basis[problem.fields.index(b.field), :, start:end]
            values = light * r[:, start:end]
            if corner is None:
                part = jnp.sum(values, axis=1, keepdims=True)
            else:
                part = _splat(values, corner, weight, b.shape)
            parts[k] = parts[k] + part if k in parts else part
    return _joined(problem, parts)


def shininess_at(problem: TexturedProblem, log_shininess) -> Float[Array, " M"]:
    if not problem.shininess_free:
        return problem.shininess
    return problem.shininess.at[jnp.asarray(problem.shininess_free)].set(
        shininess_of(log_shininess))


def _left(problem: TexturedProblem, bases) -> list:
    """The targets less the fixed blocks' light, `b - A_fixed start`, per view."""
    fixed = apply(problem, bases, problem.start, lambda b: not b.free)
    return [v.target - a for v, a in zip(problem.views, fixed)]


def _pulled(problem: TexturedProblem, bases) -> tuple[list, Float[Array, "3 U"]]:
    """`_left`'s and `A^T` of it."""
    left = _left(problem, bases)
    if problem.still_pulled is None:
        return left, apply_transpose(problem, bases, left)
    # The still blocks' share as staged (most of a pass).
    return left, problem.still_pulled + apply_transpose(
        problem, bases, left, lambda b: _moves(problem.views, b))
