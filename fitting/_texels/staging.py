"""Staging a textured fit: the unknown blocks, each view's lookup taps and weighted light,
the normal matrix's couplings (stencils, strided stencils, ELL tables) and what does not move
with the shininess, assembled once (`stage_textured`).
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

import difflight as dl
from difflight._material import COLOR_FIELDS
from difflight._shade import blend_weights

from .._cache import Program
from .._problem import Problem, _light_of_field
from .factor import factor_problem
from .normal import _entries
from .operator import (
    STENCIL,
    Block,
    Coupling,
    TexturedProblem,
    TexturedView,
    _corner_taps,
    _corner_texels,
    _left,
    _moves,
    _stencil_places,
    _taps,
    apply_transpose,
)
from .precondition import _tile_inverse, _tiles


__all__ = ["BYTES_PER_TEXEL", "FACTOR_TEXELS", "stage_textured", "textured_free"]


# The textures whose entries do not move with the shininess are factored from this many
# texels (in all) up (`_factored_blocks`).
FACTOR_TEXELS = 512 * 512
# A free texture's memory per texel, counted against the fit's limit before staging (on top
# of its pixels'): measured peaks, mostly the factorizations of the fit and the analysis.
BYTES_PER_TEXEL = 10240


def textured_free(scene: dl.Scene, free) -> dict[str, tuple[str, ...]]:
    """The free fields per material name for `build_problem`, with every textured field added
    (fixed or not, a textured field must stay out of the fixed fields' staged light, which
    takes one colour per material)."""
    names = scene.material_names
    if isinstance(free, str):
        raise dl.InputError("free: must be a list of fields, e.g. ['diffuse', 'shininess']")
    per_material = ({name: tuple(free.get(name, ())) for name in names}
                    if isinstance(free, dict) else {name: tuple(free) for name in names})
    for m, field in zip(scene.textures.materials, scene.textures.fields):
        if field not in per_material[names[m]]:
            per_material[names[m]] += (field,)
    return per_material


def _blocks(scene: dl.Scene, problem: Problem, user_free) -> tuple[Block, ...]:
    """The unknowns: per material and colour field of `problem.free` (which holds the
    textured fields too), a texture or a constant; free where the user freed it."""
    blocks, offset = [], 0
    user = dict(user_free.materials)
    for field in COLOR_FIELDS:
        for m in dict(problem.free.materials).get(field, ()):
            texture = scene.textures.get(m, field)
            shape = None if texture is None else texture.shape
            block = Block(m, field, shape, offset, m in user.get(field, ()),
                          *(() if texture is None else (texture.wrap, texture.filter)))
            blocks.append(block)
            offset += block.size
    return tuple(blocks)


def _start_values(scene: dl.Scene, blocks, fixed: dl.Material) -> np.ndarray:
    rows = []
    for b in blocks:
        texture = scene.textures.get(b.material, b.field)
        rows.append(np.asarray(getattr(fixed, b.field))[b.material][None, :] if texture is None
                    else np.asarray(texture.texels, np.float64).reshape(-1, 3))
    return np.concatenate(rows)


def stage_textured(scene: dl.Scene, problem: Problem, user_free, gbuffers,
                   smoothness: float = 0.0, factor_texels: int = FACTOR_TEXELS,
                   budget: dl.limits.Budget | None = None) -> TexturedProblem:
    """Stage a textured fit from `build_problem`'s `problem` (built with `textured_free`'s
    fields, so no textured field is folded into the fixed light) and the user's free set;
    the textures whose entries do not move are factored if they hold at least
    `factor_texels` texels (`_factored_blocks`); each free texture is counted against
    `budget` first (`BYTES_PER_TEXEL`)."""
    blocks = _blocks(scene, problem, user_free)
    names = scene.material_names
    for b in blocks:
        if budget is not None and b.free and b.shape is not None:
            try:
                budget.add(f"fitting a {b.shape[1]}x{b.shape[0]} texture ({b.size:,} texels)",
                           b.size * BYTES_PER_TEXEL)
            except dl.InputError as e:
                raise dl.InputError(f"{scene.path or 'scene'}: materials.{names[b.material]}"
                                    f".{b.field}: {e}") from None
    fields = tuple(f for f in COLOR_FIELDS if any(b.field == f for b in blocks))
    views = []
    for view, g, model in zip(problem.views, gbuffers, (v.model for v in scene.views)):
        n, _ = view.blend.shape
        # Pixels in the staged order: covered pixels sorted (stably) by their material, as
        # `build_problem` sorts them.
        front = g.material[g.mask]
        material = (np.where(g.front_facing[g.mask], front, g.back_material[g.mask])
                    if model.two_sided else front)
        order = np.argsort(material, kind="stable")
        pixel_material = material[order]
        if not np.array_equal(pixel_material, np.asarray(view.pixel_material)):
            raise RuntimeError("the texel staging's pixel order differs from build_problem's")
        uv = np.zeros((n, 2)) if g.uv is None else g.uv[g.mask][order]
        dtype = view.target.dtype
        ranges, corner, weight = [], [], []
        for b in blocks:
            start = int(np.searchsorted(pixel_material, b.material, side="left"))
            end = int(np.searchsorted(pixel_material, b.material, side="right"))
            ranges.append((start, end))
            if b.shape is None:
                corner.append(None)
                weight.append(None)
            else:
                taps, w = _texture_taps(b.shape, jnp.asarray(uv[start:end]), b.wrap, b.filter)
                texel, w = _corner_taps(b.shape, np.asarray(taps), np.asarray(w))
                corner.append(jnp.asarray(texel, jnp.int32))
                weight.append(jnp.asarray(w, dtype))
        lobe = "specular" in fields and view.plan.lobe
        basis, target = _view_arrays(view, fields, lobe)
        views.append(TexturedView(
            basis=basis,
            target=target,
            sqrt_weight=view.sqrt_weight.T,
            corner=tuple(corner),
            weight=tuple(weight),
            terms=view.terms,
            blend=view.blend,
            specular_colors=view.light_colors[2],
            ranges=tuple(ranges),
            lobe=lobe,
        ))
    start = _start_values(scene, blocks, problem.fixed)
    free_mask = np.zeros((1, start.shape[0]))
    for b in blocks:
        free_mask[0, b.offset:b.offset + b.size] = float(b.free)
    dtype = problem.fixed.shininess.dtype
    couplings = _couplings(blocks, views)
    factored = _factored_blocks(blocks, couplings, factor_texels)
    tiles = _tiles(blocks, couplings, float(smoothness), factored)
    staged = TexturedProblem(
        views=tuple(views),
        couplings=couplings,
        fixed_entries=(None,) * len(couplings),
        tiles=tiles,
        fixed_tile_inverses=(None,) * len(tiles),
        start=jnp.asarray(start.T, dtype),
        free_mask=jnp.asarray(free_mask, dtype),
        shininess=problem.fixed.shininess,
        blocks=blocks,
        fields=fields,
        # The user's free shininess values of the materials in view (`problem.free` holds
        # only those, two-sided back materials included).
        shininess_free=tuple(m for m in dict(user_free.materials).get("shininess", ())
                             if m in dict(problem.free.materials).get("shininess", ())),
        smoothness=float(smoothness),
        channels=1 if _grey(views) else 3,
        factored=factored,
    )
    staged = _with_still_arrays(staged)
    return factor_problem(staged) if factored else staged


@Program
def _texture_taps(shape: tuple[int, int], uv: Float[Array, "N 2"], wrap: str, filter: str):
    """`dl.staging.texture_taps`, compiled (and kept on disk: staging calls it per view and texture,
    and its two dozen operations one by one cost a fresh process more)."""
    return dl.staging.texture_taps(shape, uv, wrap=wrap, filter=filter)


@Program
def _view_arrays(view, fields: tuple[str, ...], lobe: bool
                 ) -> tuple[Float[Array, "F 3 N"], Float[Array, "3 N"]]:
    """A staged view's weighted light per field (zero for specular while its lobe moves)
    and its weighted target less the fixed fields' light, channel-major."""
    basis = []
    for field in fields:
        if field == "specular" and lobe:
            light = jnp.zeros_like(view.light_in[0])
        else:
            light = _light_of_field(field, view.light_in, view.specular_in)
        basis.append((blend_weights(view.blend, light) * view.sqrt_weight).T)
    fixed_light = (blend_weights(view.blend, view.constant) if view.plan.constant
                   else jnp.zeros_like(view.target))
    return jnp.stack(basis), ((view.target - fixed_light) * view.sqrt_weight).T


@Program
def _still_arrays(problem: TexturedProblem):
    """What does not move with the shininess, staged once: the couplings' entries and the
    tiles' inverses (`None` for moving ones) and, where no fixed block's light moves,
    `still_pulled`. One compiled program (kept on disk), not a few hundred operations one
    by one."""
    bases = [v.basis for v in problem.views]  # the staged bases hold the still light
    fixed = tuple(None if c.moving else _entries(problem, bases, c) for c in problem.couplings)
    inverses = tuple(None if problem.couplings[t.coupling].moving else
                     _tile_inverse(problem, t, fixed[t.coupling]) for t in problem.tiles)
    pulled = None
    if not any(_moves(problem.views, b) for b in problem.blocks if not b.free):
        pulled = apply_transpose(problem, bases, _left(problem, bases),
                                  lambda b: not _moves(problem.views, b))
    return fixed, inverses, pulled


def _with_still_arrays(problem: TexturedProblem) -> TexturedProblem:
    """The problem with `_still_arrays` staged into it."""
    fixed, inverses, pulled = _still_arrays(problem)
    return dataclasses.replace(problem, fixed_entries=fixed, fixed_tile_inverses=inverses,
                               still_pulled=pulled)


def _factored_blocks(blocks: tuple[Block, ...], couplings: tuple[Coupling, ...],
                     min_texels: int) -> tuple[int, ...]:
    """The free textures whose entries do not move with the shininess (their self-coupling
    fixed; they couple to each other only by fixed entries), if they hold at least
    `min_texels` texels in all: factored once, and eliminated exactly in every solve
    (`solve`). Constants stay out (their dense rows make the minimum-degree order slow).
    Small textures are solved by CG instead, as a factored solve's triangular solves cost
    more than the CG steps it saves; large ones, with few pixels per texel, need hundreds of
    CG steps."""
    candidates = tuple(c.row for c in couplings if c.row == c.column and not c.moving
                       and blocks[c.row].shape is not None)
    return candidates if sum(blocks[k].size for k in candidates) >= max(min_texels, 1) else ()


def _grey(views) -> bool:
    """Whether every view's light is one in R, G and B: its bases, weights and (with a
    moving lobe) specular light colours equal across the channels."""
    def equal(a):
        a = np.asarray(a)
        return np.array_equal(a[..., 0, :], a[..., 1, :]) and np.array_equal(a[..., 0, :],
                                                                              a[..., 2, :])
    return all(equal(v.basis) and equal(v.sqrt_weight)
               and (not v.lobe or equal(np.asarray(v.specular_colors).T)) for v in views)


@Program
def _stencil_slots(row: tuple[int, int], column: tuple[int, int],
                   corner_row: Int[Array, " n"], weight_row: Float[Array, "4 n"],
                   corner_column: Int[Array, " n"], weight_column: Float[Array, "4 n"]
                   ) -> tuple[Int[Array, "4 4 n"], Bool[Array, ""]]:
    """The stencil slots (`place * row texels + row texel`) of every pixel's contributions
    between two textures' lookups (`(row tap, column tap, pixel)`, as `_entries` spreads
    them), and whether any pair is farther apart than the stencil reaches."""
    rows = _corner_texels(row, corner_row, weight_row)[:, None, :]
    columns = _corner_texels(column, corner_column, weight_column)[None, :, :]
    places = _stencil_places(row, column, rows, columns)
    slots = places * (row[0] * row[1]) + rows
    return slots.astype(jnp.int32), jnp.any(places < 0)


def _stencil_of(views, p: int, q: int, row: Block, column: Block
                ) -> tuple[tuple[Int[Array, " _c"] | None, ...], tuple[int, int]] | None:
    """Per view, the slots of the contributions between blocks `p` and `q` (`None` where
    no pixel reads them), and the stride, where the two are textures, `p` `stride` times
    `q`'s size, and every pair is within the stencil (`_stencil_places`); else `None`."""
    if row.shape is None or column.shape is None:
        return None
    (h, w), (hc, wc) = row.shape, column.shape
    if h % hc or w % wc:
        return None
    # All views at once, in one program: per view, slots of a few hundred thousand pixels.
    joined = lambda arrays: jnp.concatenate([a for a in arrays if a is not None], axis=-1)
    slots, apart = _stencil_slots(
        row.shape, column.shape, joined([v.corner[p] for v in views]),
        joined([v.weight[p] for v in views]), joined([v.corner[q] for v in views]),
        joined([v.weight[q] for v in views]))
    if bool(apart):
        return None
    ends = np.cumsum([0] + [end - start for start, end in (v.ranges[p] for v in views)])
    per_view = tuple(None if start == end else slots[:, :, start:end].reshape(-1)
                     for start, end in zip(ends[:-1], ends[1:]))
    return per_view, (h // hc, w // wc)


def _unique(keys: np.ndarray, bound: int) -> tuple[np.ndarray, np.ndarray]:
    """`np.unique(keys, return_inverse=True)` of keys in `[0, bound)`: by marking them in a
    table where it is no larger than a few times the keys (a constant's coupling to a
    texture: much faster than the sort), else by the sort."""
    if bound > 4 * keys.size:
        return np.unique(keys, return_inverse=True)
    seen = np.zeros(bound, bool)
    seen[keys] = True
    return np.flatnonzero(seen), (np.cumsum(seen) - 1)[keys]


def _couplings(blocks: tuple[Block, ...], views) -> tuple[Coupling, ...]:
    """The normal matrix's structure: per ordered pair of free blocks of one material read by
    some pixel, the ELL columns of every row (or its stencil) and where each pixel
    contribution lands."""
    out, stencils = [], {}

    def stencil(p, q):
        if (p, q) not in stencils:
            stencils[p, q] = _stencil_of(views, p, q, blocks[p], blocks[q])
        return stencils[p, q]

    for p, row in enumerate(blocks):
        for q, column in enumerate(blocks):
            if not (row.free and column.free and row.material == column.material):
                continue
            if all(start == end for start, end in (view.ranges[p] for view in views)):
                continue
            moving = _moves(views, row) or _moves(views, column)
            # Against a finer texture it couples to by a strided stencil, this block's rows
            # are that stencil's transpose (the normal matrix is symmetric; its pairs are
            # these, transposed): no entries of their own (the partner is found below).
            if row.shape != column.shape and stencil(q, p) is not None:
                out.append(Coupling(None, (None,) * len(views), None, p, q, moving, partner=-1))
                continue
            found = stencil(p, q)
            whole = False
            if found is not None:  # each contribution's slot from its place: no sort
                slots, stride = found
                neighbours = None
                own_slot = STENCIL.index((0, 0)) * row.size + np.arange(row.size)
            else:
                stride = (1, 1)
                pairs = []  # per view, each contribution's row and column texels
                for view in views:
                    start, end = view.ranges[p]
                    if start == end:
                        pairs.append(None)
                        continue
                    a, b = _taps(view, p, row), _taps(view, q, column)
                    shape = (len(a), len(b), end - start)
                    pairs.append((np.broadcast_to(a[:, None, :], shape).reshape(-1),
                                  np.broadcast_to(b[None, :, :], shape).reshape(-1)))
                rows = np.concatenate([pair[0] for pair in pairs if pair is not None])
                columns = np.concatenate([pair[1] for pair in pairs if pair is not None])
                unique, inverse = _unique(rows * column.size + columns, row.size * column.size)
                unique_rows, unique_columns = unique // column.size, unique % column.size
                counts = np.bincount(unique_rows, minlength=row.size)
                width = max(int(counts.max()), 1)
                first = np.concatenate([[0], np.cumsum(counts)[:-1]])
                position = np.arange(len(unique)) - first[unique_rows]
                neighbours = np.zeros((row.size, width), np.int64)
                neighbours[unique_rows, position] = unique_columns
                neighbours = jnp.asarray(neighbours, jnp.int32)
                slot_of_unique = unique_rows * width + position
                slot = slot_of_unique[inverse.reshape(-1)]
                own_slot = np.arange(row.size) * width  # a pad (zero) where no pixel reads
                own = unique_rows == unique_columns
                own_slot[unique_rows[own]] = slot_of_unique[own]
                whole = len(unique) == row.size * column.size
                ends = np.cumsum([0] + [0 if pair is None else len(pair[0]) for pair in pairs])
                slots = tuple(None if pair is None else slot[ends[v]:ends[v + 1]]
                              for v, pair in enumerate(pairs))
            slots = tuple(None if s is None else jnp.asarray(s, jnp.int32) for s in slots)
            diagonal = jnp.asarray(own_slot, jnp.int32) if p == q else None
            out.append(Coupling(neighbours, slots, diagonal, p, q, moving, found is not None,
                                stride, whole=whole))
    where = {(c.row, c.column): k for k, c in enumerate(out)}
    return tuple(c if c.partner is None else Coupling(
        None, c.slots, None, c.row, c.column, c.moving, partner=where[(c.column, c.row)])
        for c in out)
