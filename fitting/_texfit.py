"""Fitting textured materials: every texel in closed form, Levenberg-Marquardt over shininess.

Given the shininess values every colour enters the image linearly, a textured one through
its bilinear lookup: a pixel of material `m` shows, per channel,

    fixed + sum_f  L_f(pixel) * sum_t w_t(pixel) x_f[texel_t(pixel)]

over the free (or textured) colour fields `f`, `L_f` the light the field multiplies
(`difflight.incoming_by_field`) and `(texel_t, w_t)` the lookup's taps (`texture_taps`; an
untextured field is one "texel" with weight 1). All unknowns `x` (every texel of every
texture, every constant colour) form one sparse linear least-squares problem: each pixel
touches at most 4 unknowns per field and channel. It is solved by conjugate gradients on the
normal equations `A^T A x = A^T b` (`fitting._cg`) with `A^T A` assembled: per pair of
unknown blocks of one material (a `Coupling`), summed from the pixels' tap products: between
two textures of one shape (a texture's own block among them) a 9-point stencil, applied as
nine shifted copies of the texture; any other pair in ELL form, applied by a gather. The
entries that do not depend on the shininess (all but a moving lobe's specular) are assembled
once at staging, so a CG step is a few products per coupling instead of a gather and a
scatter over every pixel. The preconditioner is block-Jacobi over `TILE x TILE` texel tiles
(their blocks of the normal matrix inverted; about half the steps of plain Jacobi). Large
textures whose entries do not move (`FACTOR_TEXELS`; colour textures, not a moving
specular one) are factored once instead (SuperLU, on the host: `FixedFactors`) and
eliminated exactly, CG running on the Schur complement over the other unknowns (`_solve`):
with two pixels per texel the tiles leave CG hundreds of steps.
Levenberg-Marquardt (optimistix) moves the free log-shininess values on the projected
residual, differentiating through the solves (variable projection, as `fitting._varpro`
does for untextured materials). Its steps are taken here (`_lm`), so that each point's
solves start from the last accepted point's unknowns moved along their Jacobian (and from
its Jacobians): near convergence the start is nearly the answer, and a step costs a few CG
steps instead of about 150. A point far from the last accepted one is solved only as
finely as its distance warrants (`CGSettings.tolerances`): the outer solve's error after a
step is about the square of that step, and the last points are solved to 1e-12.

Unknowns no pixel sees (a zero column of `A`) keep their start values and are reported as
unobserved. With `smoothness = lambda > 0` a Laplacian prior `lambda * sum (x_i - x_j)^2` over
neighbouring texels (4-neighbours, the texture's wrap) is added to the normal equations: it
fills unobserved texels smoothly from their neighbours and shrinks the standard errors, which
are then those of the posterior under that prior, not of the data alone.

Standard errors: `sigma^2 (A^T A)^-1` on the diagonal, plus the shininess uncertainty carried
into the texels (`dx/ds cov(s) dx/ds^T`: the marginal of the joint linearization), with
`sigma^2` from the residual. The diagonal of `(A^T A)^-1` (`_inverse_diagonal`) splits the
unknowns into fine ones (per material its largest texture and those near its size) and
coarse ones (constants, much coarser textures), and uses the block inverse: the coarse
variances are the inverse of the Schur complement `S = N_CC - N_CF N_FF^-1 N_FC`, the fine
ones `diag(N_FF^-1)` plus the coarse ones carried through `N_FF^-1 N_FC`, both by solves
with a sparse LU factorization of `N_FF` (SuperLU: at 256^2 one factorization and ~100
solves per channel take a third of the time of the same solves by CG). `N_FF^-1`'s
diagonal is probed: texels `d` apart in both directions (`PROBE_SPACING`) share one solve of
the fine unknowns, whose entries at those texels are the diagonal plus the inverse's
couplings `d` or more texels away, which decay with the distance (at `d = 8` within 0.1% of
the exact diagonal, median, 7.5% at worst on the 256x256 textured preset; 23% at worst on a
40x40 one under coloured lights, whose weakly lit channels couple farther). `N_FF^-1 N_FC` is
solved exactly, coarse unknowns whose columns reach disjoint texels sharing a solve.
Channels with one normal matrix (grey lights) share the factorization and the solves.
"""

import dataclasses
import functools
import itertools
import math
import time
import weakref

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import scipy.linalg.lapack
import scipy.ndimage
import scipy.sparse
import scipy.sparse.linalg
from jaxtyping import Array, Bool, Float, Int

import difflight as dl
from difflight._shade import blend_weights

from ._analysis import STEP_ADVICE, FitResult, solver_reason
from ._cache import Program
from ._cg import conjugate_gradient
from ._identify import NOISE_FLOOR, THRESHOLD
from ._params import LOG_SHININESS_LIMIT, MATERIAL_FIELDS, resolve_free, shininess_of
from ._problem import Problem, _light_of_field, build_problem
from ._solvers import use_block_normal


# Texels this far apart in both directions share one probing solve of the standard errors.
PROBE_SPACING = 8
# A material's textures with at most 1/COARSE_RATIO of the texels of its largest free one
# are coarse (with the constants): eliminated exactly in the standard errors, while there are
# at most COARSE_LIMIT coarse unknowns in all (a dense Schur complement of that size).
COARSE_RATIO = 16
COARSE_LIMIT = 4096
# A coarse unknown's column solved through the fine texels is kept this many texels beyond
# the texels its column couples to: the fine inverse's couplings decay within it (on the
# 64x64 textured preset the coarse variances are within 2e-5 of the dense inverse's at 3,
# 1e-6 at 8; the fine ones' error is the probing's at any margin).
REACH_MARGIN = 4
# The block-Jacobi preconditioner's tiles: TILE x TILE texels (4: half the CG steps of
# Jacobi's on the textured preset; the tile blocks' condition falls from 47 to 11).
TILE = 4
# Each tile's block is shifted by this much of its own diagonal before it is inverted. A
# block can be singular where the whole matrix is not (texels only their sum is seen of,
# at a pole of a UV sphere): with a shift of 1e-12 of its largest entry the preconditioner
# then amplified those directions 1e12-fold, and CG on a random textured scene ran its
# 4000 steps without reaching 1e-6 (with this one, 49-81 steps to 1e-12; the textured
# preset's as many as before).
TILE_SHIFT = 1e-3
# An unknown whose normal-matrix diagonal is below this much of its material's largest is
# not solved for (`_seen`). On a random textured scene at 256^2 with 1e-12 the projections'
# CG could not reach 1e-12 (4000 steps a point) and the outer solve never settled (256
# steps, 9 minutes); with 1e-10, 12 steps, the shininess within 3e-9 (1e-8: within 1e-6,
# the texels left at their start biasing it).
FAINT = 1e-10
# The textures whose entries do not move with the shininess are factored from this many
# texels (in all) up (`_factored_blocks`).
FACTOR_TEXELS = 512 * 512
# Every sparse factorization holds `N + RIDGE diag(N)` (`_Factor`), and the analysis's
# Schur complement the same ridge: an unknown's variance is then at most `1 / (RIDGE d)`,
# and one whose variance is above RIDGE_SHARE of that bound is held by the ridge, not the
# targets, and reported undetermined. The bound caps a standard error at the noise floor at
# about the targets' RMS over `sqrt(d)`, below THRESHOLD for a texel a few pixels read: at
# 512^2 from 8 views at 256^2 the worst texel of the top row (read by few pixels, with the
# bottom row across the wrap) sat at 0.99 of the bound, its standard error at the floor
# 0.36, its value off by 78% (15 more texels are now undetermined, 47 in all); on
# `--random`'s scene 5 with textures, six texels the ambient colour trades with were off by
# up to 60%.
RIDGE = 1e-12
RIDGE_SHARE = 1e-2
# A free texture's memory per texel, counted against the fit's limit before staging (on
# top of its pixels'): measured peaks of the textured preset from 8 views at half its
# texture's size, less the process before staging, 9.5 kB per texel at 512^2 and 8.3 kB at
# 1024^2 (the factorizations, of the fit and then of the analysis, most of it), rounded up.
BYTES_PER_TEXEL = 10240
# A stencil coupling's texel offsets `(dy, dx)`, in the order of its entries.
STENCIL = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1))
# A lookup's taps: offsets `(down, right)` from its corner texel, in texels.
CORNER = ((0, 0), (0, 1), (1, 0), (1, 1))
# The colour fields in the order of a pixel's taps.
_FIELDS = ("emission", "ambient", "diffuse", "specular")
# The outer solve's projections: a point `d` (log shininess) from the warm start's is solved
# to `DISTANCE_TOLERANCE * d^2` (relative), within `CGSettings`' bounds; a cold start counts
# as COLD_DISTANCE away. On the 256x256 textured preset a projection at 1e-6 is
# within 1e-2 of the exact one, at 1e-10 within 6e-7 (the normal matrix's condition ~1e4).
DISTANCE_TOLERANCE = 1e-4
COLD_DISTANCE = 1.0
# The multi-start grid of shininess values (as `fitting._varpro.START_GRID`).
# Its candidates' rough solves: to this tolerance, in at most this many CG steps. A limit
# the solves stop at ranks the candidates by unconverged losses: on a random textured
# scene at 256^2 the start was 4096 with a limit of 20, 40 or 80 (truth 11.3; the outer
# solve settled at 187, a local minimum, RMSE 4e-4 on exact targets), 114 with 200, from
# which it reached the truth. On the textured preset at 128^2 the grid's solves take 2-32
# steps (109 in all; 90 with a limit of 20).
START_TOLERANCE = 1e-3
START_STEPS = 200
# The outer solve stops at an accepted point whose Gauss-Newton step `d` is within
# `max(t, NEWTON_FINISH sqrt(t))`, `t = atol + rtol |y|`, and takes that step to first
# order (the point, its unknowns and residual along their Jacobians), at no further
# projection: what that neglects is the next step, about `C d^2 <= C NEWTON_FINISH^2 t`,
# within the tolerance for a curvature `C` below 1e4 (about 30 at the textured preset's
# last points). On the 256^2 preset the outer solve then stops one point sooner (the last
# one's step was 1.3e-8, against a tolerance of 4.7e-10).
NEWTON_FINISH = 1e-2
_START_GRID = (1.0, 4.0, 16.0, 64.0, 256.0, 1024.0, 4096.0)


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
    terms: dl.LightTerms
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
    factor_key: Int[Array, ""]
    start: Float[Array, "3 U"]
    free_mask: Float[Array, "1 U"]
    shininess: Float[Array, " M"]
    blocks: tuple[Block, ...] = eqx.field(static=True)
    fields: tuple[str, ...] = eqx.field(static=True)
    shininess_free: tuple[int, ...] = eqx.field(static=True)
    smoothness: float = eqx.field(static=True, default=0.0)
    channels: int = eqx.field(static=True, default=3)
    factored: tuple[int, ...] = eqx.field(static=True, default=())
    factors: "FixedFactors | None" = eqx.field(static=True, default=None)
    # Over the factored textures, the unknowns their factorizations hold (`_with_factors`):
    # there `_seen` (1 or 3 rows, as `channels`).
    factored_seen: Float[Array, "_C U"] | None = None
    # `A^T (b - A_fixed start)` over the blocks whose light does not move (`_moves`), once;
    # `None` where a fixed block's light moves (and with it this).
    still_pulled: Float[Array, "3 U"] | None = None

    @property
    def size(self) -> int:
        return int(self.start.shape[1])


class FixedFactors:
    """The sparse LU factorizations (`_Factor`) of the normal matrix's block over the
    factored unknowns (`TexturedProblem.factored`: the free textures whose entries do not
    move with the shininess), per channel (one for all three with grey lights), over the
    unknowns of that block a pixel reads (`index[c]`), held on the host: a solve with them
    is a callback from the compiled solve (`_solve_factored`), which finds them by the
    problem's `factor_key` (`FACTORS`). A static field of the problem that keeps them alive:
    every one compares equal, so a problem staged anew reuses the compiled solves (and the
    compilation cache keeps the first one it saw: `release` frees a fit's factorizations
    when its solves are done)."""

    def __init__(self, key: int, index: list[np.ndarray], factors: list):
        self.key, self.index, self.factors = key, index, factors
        FACTORS[key] = self

    def __eq__(self, other) -> bool:
        return isinstance(other, FixedFactors)

    def __hash__(self) -> int:
        return hash(FixedFactors)

    def release(self) -> None:
        """Free the factorizations (at 1024^2 3 GB): the solves with them are done."""
        self.index, self.factors = [], []
        FACTORS.pop(self.key, None)

    def solve(self, v: np.ndarray) -> np.ndarray:
        """`N_FF^-1 v` over the factored unknowns of `v` `(..., 3, U)`, zero elsewhere; a
        single factorization solves all channels (and batch entries) at once."""
        out = np.zeros(v.shape, np.float64)
        flat, out_flat = v.reshape(-1, 3, v.shape[-1]), out.reshape(-1, 3, v.shape[-1])
        if len(self.factors) == 1:
            index = self.index[0]
            rhs = flat[:, :, index].reshape(-1, index.size).T
            out_flat[:, :, index] = self.factors[0].solve(np.asarray(rhs, np.float64)).T.reshape(
                flat.shape[0], 3, index.size)
        else:
            for c, (index, factor) in enumerate(zip(self.index, self.factors)):
                out_flat[:, c, index] = factor.solve(
                    np.asarray(flat[:, c, index].T, np.float64)).T
        return out.astype(v.dtype)


# The live staged problems' factorizations by key (their problems hold them).
FACTORS: "weakref.WeakValueDictionary[int, FixedFactors]" = weakref.WeakValueDictionary()
_FACTOR_KEYS = itertools.count()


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
    for field in _FIELDS:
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
                   budget: dl.Budget | None = None) -> TexturedProblem:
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
    fields = tuple(f for f in _FIELDS if any(b.field == f for b in blocks))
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
        factor_key=jnp.asarray(-1, jnp.int32),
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
    return _with_factors(staged) if factored else staged


@Program
def _texture_taps(shape: tuple[int, int], uv: Float[Array, "N 2"], wrap: str, filter: str):
    """`dl.texture_taps`, compiled (and kept on disk: staging calls it per view and texture,
    where its two dozen operations one by one cost a fresh process ~0.5 s at 256^2)."""
    return dl.texture_taps(shape, uv, wrap=wrap, filter=filter)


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
    by one: those cost a fresh process ~2.5 s at 256^2."""
    bases = [v.basis for v in problem.views]  # the staged bases hold the still light
    fixed = tuple(None if c.moving else _entries(problem, bases, c) for c in problem.couplings)
    inverses = tuple(None if problem.couplings[t.coupling].moving else
                     _tile_inverse(problem, t, fixed[t.coupling]) for t in problem.tiles)
    pulled = None
    if not any(_moves(problem.views, b) for b in problem.blocks if not b.free):
        pulled = _apply_transpose(problem, bases, _left(problem, bases),
                                  lambda b: not _moves(problem.views, b))
    return fixed, inverses, pulled


def _with_still_arrays(problem: TexturedProblem) -> TexturedProblem:
    """The problem with `_still_arrays` staged into it."""
    fixed, inverses, pulled = _still_arrays(problem)
    return dataclasses.replace(problem, fixed_entries=fixed, fixed_tile_inverses=inverses,
                               still_pulled=pulled)


def _moves(views, block: Block) -> bool:
    """Whether a block's light moves with the shininess in these views (a moving lobe's
    specular)."""
    return block.field == "specular" and any(v.lobe for v in views)


def _factored_blocks(blocks: tuple[Block, ...], couplings: tuple[Coupling, ...],
                     min_texels: int) -> tuple[int, ...]:
    """The free textures whose entries do not move with the shininess (their self-coupling
    fixed; they couple to each other only by fixed entries), if they hold at least
    `min_texels` texels in all: factored once, and eliminated exactly in every solve
    (`_solve`). Constants stay out (their dense rows make the minimum-degree order slow).
    Small textures are solved by CG instead, as a factored solve's triangular solves cost
    more than the CG steps it saves (at 128^2 on the textured preset the solve took 3.0 s
    instead of 0.9 s), while at 1024^2 from 8 views at 512^2 (two pixels per texel) CG
    needed over 600 steps of 0.55 s to 1e-6."""
    candidates = tuple(c.row for c in couplings if c.row == c.column and not c.moving
                       and blocks[c.row].shape is not None)
    return candidates if sum(blocks[k].size for k in candidates) >= max(min_texels, 1) else ()


def _with_factors(problem: TexturedProblem) -> TexturedProblem:
    """The problem with its factored textures' block of the normal matrix factored
    (`FixedFactors`) over the unknowns `_seen` counts there at the fixed entries, which it
    counts there from then on (`factored_seen`): a solve zeroes the right-hand side of the
    unknowns it does not count, and a factorization that held one of them solved a system
    it no longer fitted. At 1024^2 from 8 views at 512^2 the ambient constant's diagonal
    (a sum over every pixel) put the floor at 1.5e-6, above some read texels' diagonals:
    their rows' zeros left a component along a direction the factorization held only by its
    1e-12 ridge, and the factored solve came out at 1e14 (the fit's RSS at 3.5e22, at every
    shininess)."""
    couplings, factored = problem.couplings, problem.factored
    mask = np.zeros(problem.size, bool)
    for k in factored:
        b = problem.blocks[k]
        mask[b.offset:b.offset + b.size] = True
    # The moving couplings' entries do not reach the factored block's rows and columns, and
    # as zeros they leave the moving blocks out of the floor of `_seen` there.
    normal = tuple(jnp.zeros((problem.channels, problem.blocks[c.row].size * c.width))
                   if entries is None else entries
                   for c, entries in zip(couplings, problem.fixed_entries))
    matrices = _sparse_normal(problem, normal)[:problem.channels]
    seen = np.asarray(_seen(problem, _prior_diagonal(problem, normal)))[:problem.channels]
    index = [np.flatnonzero(mask & s) for s in seen]
    factors = [_Factor(m[i][:, i], _positions(problem, i)) for m, i in zip(matrices, index)]
    key = next(_FACTOR_KEYS)
    holder = FixedFactors(key, index, factors)
    problem = eqx.tree_at(lambda p: p.factor_key, problem, jnp.asarray(key, jnp.int32))
    return dataclasses.replace(problem, factors=holder,
                               factored_seen=jnp.asarray(seen & mask, problem.start.dtype))


def _grey(views) -> bool:
    """Whether every view's light is one in R, G and B: its bases, weights and (with a
    moving lobe) specular light colours equal across the channels."""
    def equal(a):
        a = np.asarray(a)
        return np.array_equal(a[..., 0, :], a[..., 1, :]) and np.array_equal(a[..., 0, :],
                                                                              a[..., 2, :])
    return all(equal(v.basis) and equal(v.sqrt_weight)
               and (not v.lobe or equal(np.asarray(v.specular_colors).T)) for v in views)


def _tiles(blocks: tuple[Block, ...], couplings: tuple[Coupling, ...], smoothness: float,
           factored: tuple[int, ...]) -> tuple[Tiles, ...]:
    """The preconditioner's tiles of every free texture read by some pixel but those
    `factored` (a texture's coupling to itself is a stencil: a tile's pairs one apart are
    at their stencil slots, an entry of zero where no pixel reads both)."""
    out = []
    for k, coupling in enumerate(couplings):
        b = blocks[coupling.row]
        if coupling.row != coupling.column or b.shape is None or coupling.row in factored:
            continue
        h, w = b.shape
        rows, columns = -(-h // TILE), -(-w // TILE)
        grid = np.full((rows * TILE, columns * TILE), -1, np.int64)
        grid[:h, :w] = np.arange(h * w).reshape(h, w)
        texels = grid.reshape(rows, TILE, columns, TILE).transpose(0, 2, 1, 3).reshape(
            rows * columns, TILE * TILE)
        valid = texels >= 0
        texels = np.where(valid, texels, 0)
        if not coupling.stencil:
            raise RuntimeError("a texture couples to itself by a stencil, got a table")
        i = np.broadcast_to(texels[:, :, None], (len(texels), TILE * TILE, TILE * TILE))
        j = np.broadcast_to(texels[:, None, :], i.shape)
        places = _stencil_places(b.shape, b.shape, i, j)
        pair = valid[:, :, None] & valid[:, None, :] & (places >= 0)
        slots = np.where(pair, places * b.size + i, -1)
        prior = None
        if smoothness:
            prior = np.zeros(slots.shape)
            tile_of, place = np.full(b.size, -1), np.full(b.size, -1)
            tile_of[texels[valid]], place[texels[valid]] = np.nonzero(valid)
            # The prior's principal blocks: every edge counts on its texels' diagonal, those
            # within the tile off it too (a tile's own Laplacian alone would be singular).
            i, j = _block_edges(b)
            for a in (i, j):
                np.add.at(prior, (tile_of[a], place[a], place[a]), smoothness)
            inside = tile_of[i] == tile_of[j]
            t, pi, pj = tile_of[i][inside], place[i][inside], place[j][inside]
            np.add.at(prior, (t, pi, pj), -smoothness)
            np.add.at(prior, (t, pj, pi), -smoothness)
            prior = jnp.asarray(prior)
        out.append(Tiles(jnp.asarray(slots, jnp.int32), prior, coupling.row, k))
    return tuple(out)


def _tile_inverse(problem: TexturedProblem, tiles: Tiles, entries: Float[Array, "C PK"]
                  ) -> Float[Array, "C S S T"]:
    """The inverses of the tiles' blocks of `A^T A + lambda L` per channel, the tile last
    (an unread texel, or a padding one, its own block of 1; each block shifted by
    `TILE_SHIFT` of its diagonal, so the preconditioner stays positive definite and
    amplifies no direction more than 1/`TILE_SHIFT` times Jacobi's)."""
    slots = tiles.slots
    block = jnp.where(slots[None] >= 0, entries[:, jnp.maximum(slots, 0)], 0.0)
    if tiles.prior is not None:
        block = block + tiles.prior[None]
    size = slots.shape[-1]
    diagonal = jnp.diagonal(block, axis1=-2, axis2=-1)
    shift = jnp.where(diagonal > 0, TILE_SHIFT * diagonal, 1.0)
    inverse = _spd_inverse(block + shift[..., None] * jnp.eye(size)[None, None])
    # The tile last: the preconditioner's products then run along it (a fifth faster).
    return jnp.moveaxis(inverse, 1, -1)


def _spd_inverse(matrix: Float[Array, "*batch n n"]) -> Float[Array, "*batch n n"]:
    """Batched inverse of symmetric positive definite matrices by Gauss-Jordan elimination
    (no pivoting needed): plain XLA operations. With `jnp.linalg.eigh` here instead, the
    compiled Levenberg-Marquardt loop hung on its second call on this machine's CPU."""
    n = matrix.shape[-1]
    augmented = jnp.concatenate([matrix, jnp.broadcast_to(jnp.eye(n, dtype=matrix.dtype),
                                                          matrix.shape)], axis=-1)

    def eliminate(k, a):
        row = a[..., k, :] / a[..., k, k][..., None]
        a = a - a[..., :, k][..., None] * row[..., None, :]
        return a.at[..., k, :].set(row)

    return jax.lax.fori_loop(0, n, eliminate, augmented)[..., n:]


def _tile_inverses(problem: TexturedProblem, normal) -> tuple[Float[Array, "_C _S _S _T"], ...]:
    """Every tile set's block inverses at these entries (the fixed ones as staged)."""
    return tuple(_tile_inverse(problem, tiles, normal[tiles.coupling]) if fixed is None
                 else fixed for tiles, fixed in zip(problem.tiles, problem.fixed_tile_inverses))


def _precondition(problem: TexturedProblem, tile_inverses, inverse: Float[Array, "3 U"],
                  v: Float[Array, "3 U"]) -> Float[Array, "3 U"]:
    """Block-Jacobi: each free texture's tiles solved with their own block of the normal
    matrix (`tile_inverses`), every other unknown scaled by its inverse diagonal
    (`inverse`)."""
    scaled = v * inverse
    parts = {}
    for tiles, blocks in zip(problem.tiles, tile_inverses):
        b = problem.blocks[tiles.block]
        (h, w), rows, columns = b.shape, -(-b.shape[0] // TILE), -(-b.shape[1] // TILE)
        local = jnp.pad(v[:, b.offset:b.offset + b.size].reshape(3, h, w),
                        ((0, 0), (0, rows * TILE - h), (0, columns * TILE - w)))
        local = local.reshape(3, rows, TILE, columns, TILE).transpose(0, 2, 4, 1, 3).reshape(
            3, TILE * TILE, rows * columns)  # (channel, texel in tile, tile)
        solved = jnp.sum(blocks * local[:, None], axis=2).reshape(
            3, TILE, TILE, rows, columns).transpose(0, 3, 1, 4, 2).reshape(
            3, rows * TILE, columns * TILE)[:, :h, :w]
        parts[tiles.block] = solved.reshape(3, -1)
    return _joined(problem, parts, lambda b: scaled[:, b.offset:b.offset + b.size])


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
    texture: at 256^2 a twentieth of the time of the sort), else by the sort."""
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


def _entries(problem: TexturedProblem, bases, coupling: Coupling) -> Float[Array, "C PK"]:
    """A coupling's entries: each pixel's `light_row light_column w_row w_column` summed
    into its slot (one channel at a time: a 1-D scatter is the fast one on a CPU; only
    the first with grey lights, `problem.channels`)."""
    row, column = problem.blocks[coupling.row], problem.blocks[coupling.column]
    size = row.size * coupling.width
    if coupling.partner is not None:  # applied from its partner's entries
        return jnp.zeros((problem.channels, 0), problem.start.dtype)
    out = jnp.zeros((problem.channels, size), problem.start.dtype)
    for view, basis, slots in zip(problem.views, bases, coupling.slots):
        if slots is None:
            continue
        start, end = view.ranges[coupling.row]
        light = (basis[problem.fields.index(row.field), :, start:end]
                 * basis[problem.fields.index(column.field), :, start:end])  # (3, n)
        weight = lambda k: (jnp.ones((1, end - start), light.dtype) if view.weight[k] is None
                            else view.weight[k])
        taps = (weight(coupling.row)[:, None, :]
                * weight(coupling.column)[None, :, :]).reshape(-1, end - start)
        out = out + jnp.stack([jax.ops.segment_sum((taps * light[c][None, :]).reshape(-1),
                                                   slots, num_segments=size)
                               for c in range(problem.channels)])
    return out


def _normal(problem: TexturedProblem, bases) -> tuple[Float[Array, "C PK"], ...]:
    """Every coupling's entries at these bases (the fixed ones as staged)."""
    return tuple(_entries(problem, bases, c) if fixed is None else fixed
                 for c, fixed in zip(problem.couplings, problem.fixed_entries))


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


def _normal_product(problem: TexturedProblem, normal, v: Float[Array, "3 U"], only=None
                    ) -> Float[Array, "3 U"]:
    """`A^T A v` from the assembled entries: per coupling, a stencil's shifted copies, the
    block sums of a strided stencil's transpose, or an ELL gather of its columns (entries
    of one channel broadcast against `v`'s three); `only(row, column)`: the couplings
    between those blocks alone (all by default)."""
    parts = {}
    for coupling, entries in zip(problem.couplings, normal):
        if only is not None and not only(coupling.row, coupling.column):
            continue
        row, column = problem.blocks[coupling.row], problem.blocks[coupling.column]
        own = v[:, column.offset:column.offset + column.size]
        if coupling.stencil:  # shifted copies of the (upsampled) texture: no gather
            (h, w), (hc, wc), (sy, sx) = row.shape, column.shape, coupling.stride
            padded = jnp.pad(own.reshape(3, hc, wc), ((0, 0), (1, 1), (1, 1)), mode="wrap")
            padded = jnp.repeat(jnp.repeat(padded, sy, axis=1), sx, axis=2)
            entries = entries.reshape(-1, len(STENCIL), h, w)
            part = sum(entries[:, k] * padded[:, sy * (1 + dy):sy * (1 + dy) + h,
                                              sx * (1 + dx):sx * (1 + dx) + w]
                       for k, (dy, dx) in enumerate(STENCIL)).reshape(3, -1)
        elif coupling.partner is not None:
            # The transpose of a strided stencil: each fine texel's products summed over
            # the coarse texel it lies in, then moved by the entry's offset.
            (h, w), (sy, sx) = column.shape, problem.couplings[coupling.partner].stride
            hc, wc = row.shape
            # One product and block sum over all nine offsets (half the time of nine; the
            # sum as a window reduction: on a CPU two thirds of the time of a reshaped sum).
            products = (normal[coupling.partner].reshape(-1, len(STENCIL), h, w)
                        * own.reshape(3, 1, h, w))
            sums = jax.lax.reduce_window(products, 0.0, jax.lax.add, (1, 1, sy, sx),
                                         (1, 1, sy, sx))
            part = sum(jnp.roll(sums[:, k], (dy, dx), axis=(1, 2))
                       for k, (dy, dx) in enumerate(STENCIL)).reshape(3, -1)
        else:  # at 256^2 the gather of a constant's row took 0.6 ms of a 4.8 ms product
            values = own[:, None, :] if coupling.whole else own[:, coupling.neighbours]
            part = jnp.sum(entries.reshape(-1, row.size, coupling.width) * values, axis=-1)
        parts[coupling.row] = parts[coupling.row] + part if coupling.row in parts else part
    return _joined(problem, parts)


def _diagonal(problem: TexturedProblem, normal) -> Float[Array, "3 U"]:
    """The normal matrix's diagonal (the squared column norms of `A`; zero for an unknown
    no pixel reads, or a fixed one)."""
    return _joined(problem, {c.row: entries[:, c.diagonal] for c, entries in
                             zip(problem.couplings, normal) if c.diagonal is not None})


def _bases(problem: TexturedProblem, shininess: Float[Array, " M"]) -> list:
    """Each view's weighted light per field `(F, 3, N)` at these shininess values."""
    out = []
    for view in problem.views:
        basis = view.basis
        if view.lobe:
            terms = view.terms
            specular = blend_weights(view.blend, dl.incoming_specular(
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


def _apply(problem: TexturedProblem, bases, x: Float[Array, "3 U"], only=None) -> list:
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


def _apply_transpose(problem: TexturedProblem, bases, residuals, only=None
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


def _neighbours(problem: TexturedProblem) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of 4-neighbouring texels of every free texture (the smoothness prior's edges),
    across the edge where the texture repeats."""
    first, second = [], []
    for _, b in _prior_blocks(problem):
        i, j = _block_edges(b)
        first.append(i + b.offset)
        second.append(j + b.offset)
    if not first:
        return np.zeros(0, np.int32), np.zeros(0, np.int32)
    return np.concatenate(first).astype(np.int32), np.concatenate(second).astype(np.int32)


def _block_edges(b: Block) -> tuple[np.ndarray, np.ndarray]:
    """A texture's pairs of 4-neighbouring texels (block-local indices), across the edge
    where it repeats."""
    h, w = b.shape
    grid = np.arange(h * w).reshape(h, w)
    first, second = [], []
    for axis in (0, 1):
        keep = np.ones_like(grid, bool)
        if b.wrap == "clamp":  # no edge across the texture's border
            keep[(-1, slice(None)) if axis == 0 else (slice(None), -1)] = False
        first.append(grid[keep])
        second.append(np.roll(grid, -1, axis=axis)[keep])
    return np.concatenate(first), np.concatenate(second)


def _edge_differences(b: Block, texels: Float[Array, "3 h w"]) -> list:
    """A texture's differences `x_i - x_j` over its 4-neighbour pairs (`_block_edges`' pairs,
    in its order), per axis `(3, h', w')` from a roll and a slice of the texture: the
    pairs as index arrays would be constants of the compiled program, which XLA folds (at
    1024^2 a scatter over 2 M pairs took over 9 s to fold)."""
    h, w = b.shape
    out = []
    for axis, length in ((1, h), (2, w)):
        d = texels - jnp.roll(texels, -1, axis=axis)
        if b.wrap == "clamp":  # no pair across the texture's border
            d = jax.lax.slice_in_dim(d, 0, length - 1, axis=axis)
        out.append(d)
    return out


def _prior_blocks(problem: TexturedProblem):
    """The free textures, the smoothness prior's blocks."""
    return [(k, b) for k, b in enumerate(problem.blocks) if b.shape is not None and b.free]


def _laplacian(problem: TexturedProblem, v: Float[Array, "3 U"]) -> Float[Array, "3 U"]:
    """`L v` for the graph Laplacian of the smoothness prior's texel pairs: each pair's
    difference added to its first texel and taken from its second."""
    parts = {}
    for k, b in _prior_blocks(problem):
        h, w = b.shape
        texels = v[:, b.offset:b.offset + b.size].reshape(3, h, w)
        part = jnp.zeros_like(texels)
        for axis, d in zip((1, 2), _edge_differences(b, texels)):
            if b.wrap == "clamp":
                pad = [(0, 0)] * 3
                pad[axis] = (0, 1)
                d = jnp.pad(d, pad)
            part = part + d - jnp.roll(d, 1, axis=axis)
        parts[k] = part.reshape(3, -1)
    return _joined(problem, parts)


@dataclasses.dataclass(frozen=True)
class CGSettings:
    """The conjugate-gradient solves' tolerance (relative, against the right-hand side's
    largest entry) and step limit; the derivative's solves (`_jacobians`) stop at
    `derivative_tolerance`: they only steer the outer solve and its standard errors (at an
    exact projection the gradient `J^T r` does not depend on their error, as `A^T r = 0`;
    `J^T J` is off by about `(75 t)^2` relative at a tolerance `t`, measured at 128^2). With
    `loosest` above `tolerance`, a point far from the one its solves start from is solved
    more roughly (`tolerances`)."""

    tolerance: float = 1e-12
    max_steps: int = 4000
    derivative_tolerance: float = 1e-8
    loosest: float = 0.0

    def tolerances(self, distance: Float[Array, ""]) -> tuple[Float[Array, ""], Float[Array, ""]]:
        """The projection's and the derivatives' tolerances at a point `distance` (the
        largest change of a log-shininess) from the warm start's: `DISTANCE_TOLERANCE *
        distance^2` within `[tolerance, loosest]`. An outer Gauss-Newton step leaves an
        error of about the square of the one before it, so a point `distance` from the last
        accepted one is no nearer the answer than that: solving it finer buys nothing, and
        the last points (steps of 1e-4 and less) are solved at `tolerance`."""
        tolerance = jnp.clip(DISTANCE_TOLERANCE * distance ** 2, self.tolerance,
                             max(self.loosest, self.tolerance))
        return tolerance, jnp.maximum(tolerance, self.derivative_tolerance)


def _prior_diagonal(problem: TexturedProblem, normal) -> Float[Array, "3 U"]:
    """The diagonal of `A^T A + lambda L`."""
    diagonal = _diagonal(problem, normal)
    if problem.smoothness:
        # A texel's pairs: two per axis (the texture repeats).
        parts = {}
        for k, b in _prior_blocks(problem):
            (h, w), count = b.shape, 4.0
            if b.wrap == "clamp":  # one pair before a texel, one after, within the border
                pairs = lambda n: (jnp.where(jnp.arange(n) > 0, 1.0, 0.0)
                                   + jnp.where(jnp.arange(n) < n - 1, 1.0, 0.0))
                count = pairs(h)[:, None] + pairs(w)[None, :]
            parts[k] = jnp.broadcast_to(count, (h, w)).reshape(1, -1).astype(diagonal.dtype)
        diagonal = diagonal + problem.smoothness * _joined(problem, parts)
    return diagonal


def _seen(problem: TexturedProblem, diagonal: Float[Array, "3 U"]) -> Bool[Array, "3 U"]:
    """The unknowns a solve determines: free, with a diagonal of the normal matrix (with the
    prior's, `diagonal`) above `FAINT` times the largest of its material's in its channel;
    over the factored textures, those their factorizations hold (`factored_seen`) that this
    diagonal is above zero at (the prior's diagonal: all of them; the pixels' alone: those
    some pixel reads). An unknown read that faintly is below what float64 solves resolve (a
    highlight a few pixels barely catch: at 1e-15 of the material's other unknowns, least
    squares set a specular colour of 9e5, and the ambient colour beside it moved to make up
    for it), so it is left at its start, as one no pixel reads."""
    strongest = {}
    for b in problem.blocks:
        if b.free:
            largest = jnp.max(diagonal[:, b.offset:b.offset + b.size], axis=1, keepdims=True)
            strongest[b.material] = jnp.maximum(strongest.get(b.material, 0.0), largest)
    floor = _joined(problem, {k: FAINT * strongest[b.material]
                              for k, b in enumerate(problem.blocks) if b.free})
    seen = (diagonal > floor) & (problem.free_mask > 0)
    if problem.factored_seen is None:
        return seen
    factored = _joined(problem, {k: jnp.ones((1, problem.blocks[k].size), diagonal.dtype)
                                 for k in problem.factored}) > 0
    return jnp.where(factored, (problem.factored_seen > 0) & (diagonal > 0), seen)


def _solve_factored(problem: TexturedProblem, v: Float[Array, "*batch 3 U"]
                    ) -> Float[Array, "*batch 3 U"]:
    """`N_FF^-1 v` over the factored unknowns (`FixedFactors.solve`), zero elsewhere: a
    callback to the host's factorizations (batched under `vmap` into one call)."""
    # The vector goes and comes back as bytes: JAX converts a callback's operands and result
    # to the dtypes the thread running it canonicalizes them to, and that thread does not
    # see a `jax.enable_x64` context of the caller's (float64 would arrive as float32).
    dtype = np.dtype(v.dtype)
    host = lambda k, a: FACTORS[int(np.ravel(k)[0])].solve(
        np.ascontiguousarray(a).view(dtype)[..., 0]).view(np.uint8).reshape(a.shape)
    solved = jax.pure_callback(host, jax.ShapeDtypeStruct((*v.shape, dtype.itemsize), jnp.uint8),
                               problem.factor_key, jax.lax.bitcast_convert_type(v, jnp.uint8),
                               vmap_method="expand_dims")
    return jax.lax.bitcast_convert_type(solved, v.dtype)


def _solve(problem: TexturedProblem, normal, rhs, tolerance, max_steps: int, warm=None):
    """`(A^T A + lambda L)^+ rhs` over the free, observed unknowns (zero elsewhere): the
    factored textures `F` (`_with_factors`) eliminated exactly, the others `M` (the moving
    ones, constants) by conjugate gradients on the Schur complement
    `S = N_MM - N_MF N_FF^-1 N_FM` (a product: two coupling products and a factored solve),
    block-Jacobi preconditioned (texel tiles of `N_MM`, `_precondition`), from `warm` (zero
    by default), to `tolerance` (a number or a traced scalar) against `rhs` wherever the
    solve starts, so a start near the solution saves the steps it is nearer by; then
    `x_F = N_FF^-1 (rhs_F - N_FM x_M)`. **Returns:** `(solution, steps)`."""
    dtype = problem.start.dtype
    diagonal = _prior_diagonal(problem, normal)
    seen = _seen(problem, diagonal)
    rhs = jnp.where(seen, rhs, 0.0)
    factored = set(problem.factored)
    iterated = seen & (_joined(problem, {k: jnp.zeros((1, problem.blocks[k].size), dtype)
                                         for k in factored},
                               lambda b: jnp.ones((1, b.size), dtype)) > 0)
    solve_factored = ((lambda v: _solve_factored(problem, v)) if factored
                      else jnp.zeros_like)
    base = solve_factored(rhs)  # N_FF^-1 rhs_F
    if not any(b.free and k not in factored for k, b in enumerate(problem.blocks)):
        return jnp.where(seen, base, 0.0), jnp.array(0)
    into_iterated = lambda row, column: column not in factored  # N_FM and N_MM
    from_factored = lambda row, column: row not in factored and column in factored  # N_MF

    def schur(v):
        v = jnp.where(iterated, v, 0.0)
        out = _normal_product(problem, normal, v, into_iterated)
        if factored:
            out = out - _normal_product(problem, normal, solve_factored(out), from_factored)
        if problem.smoothness:  # the prior couples texels of one texture only
            out = out + problem.smoothness * _laplacian(problem, v)
        return jnp.where(iterated, out, 0.0)

    # The preconditioner, the start and the tolerance only steer the iteration: no
    # derivative flows through them (nor through the iteration: `_jacobians` solves for it).
    inverse = jnp.where(iterated, 1.0 / jnp.where(iterated, diagonal, 1.0), 0.0)
    steer = jax.lax.stop_gradient((_tile_inverses(problem, normal), inverse))
    precondition = lambda v: jnp.where(iterated, _precondition(problem, *steer, v), 0.0)
    start = (jnp.zeros((3, problem.size), dtype) if warm is None
             else jax.lax.stop_gradient(jnp.where(iterated, warm, 0.0)))
    reduced = jnp.where(iterated, rhs - _normal_product(problem, normal, base, from_factored)
                        if factored else rhs, 0.0)
    scale = jax.lax.stop_gradient(jnp.maximum(jnp.max(jnp.abs(rhs)), jnp.finfo(dtype).tiny))
    # The CG stops when every entry of the residual is below `atol + rtol |b_i|`: an
    # absolute floor relative to the largest entry, as entries of b near zero would
    # otherwise never pass. The residual of `S` is the whole system's: its factored rows
    # are solved exactly.
    tolerance = jax.lax.stop_gradient(tolerance)
    solution, steps = conjugate_gradient(schur, reduced, precondition, start, rtol=tolerance,
                                         atol=tolerance * scale, max_steps=max_steps)
    moving = jnp.where(iterated, solution, 0.0)
    if factored:
        base = base - solve_factored(_normal_product(problem, normal, moving, into_iterated))
    return jnp.where(seen, base + moving, 0.0), steps


def _shininess(problem: TexturedProblem, log_shininess) -> Float[Array, " M"]:
    if not problem.shininess_free:
        return problem.shininess
    return problem.shininess.at[jnp.asarray(problem.shininess_free)].set(
        shininess_of(log_shininess))


def _prior_rows(problem: TexturedProblem, x: Float[Array, "3 U"]) -> Float[Array, " E"]:
    """The smoothness prior's rows of the residual, `sqrt(lambda) (x_i - x_j)`."""
    rows = [d.reshape(3, -1) for _, b in _prior_blocks(problem) for d in _edge_differences(
        b, x[:, b.offset:b.offset + b.size].reshape(3, *b.shape))]
    return (math.sqrt(problem.smoothness) * jnp.concatenate(rows, axis=1)).reshape(-1)


def _left(problem: TexturedProblem, bases) -> list:
    """The targets less the fixed blocks' light, `b - A_fixed start`, per view."""
    fixed = _apply(problem, bases, problem.start, lambda b: not b.free)
    return [v.target - a for v, a in zip(problem.views, fixed)]


def _pulled(problem: TexturedProblem, bases) -> tuple[list, Float[Array, "3 U"]]:
    """`_left`'s and `A^T` of it."""
    left = _left(problem, bases)
    if problem.still_pulled is None:
        return left, _apply_transpose(problem, bases, left)
    # The still blocks' share as staged (at 256^2 ~15 ms of a pass's ~23).
    return left, problem.still_pulled + _apply_transpose(
        problem, bases, left, lambda b: _moves(problem.views, b))


def _solve_unknowns(problem: TexturedProblem, bases, normal, tolerance, max_steps: int,
                    warm=None, pulled=None):
    """The least-squares unknowns `(3, U)` at these bases, from `warm` (the start values by
    default), to `tolerance` (`_solve`), and the CG steps taken (`pulled`: `_pulled`'s
    second, where known)."""
    start = problem.start
    # `A^T (b - A start)` as `A^T (b - A_fixed start) - N start`: the free blocks' share of
    # `A start` through the assembled normal matrix (a pixel reads only its own material's
    # blocks, all of whose free pairs are couplings) instead of a pass over the pixels.
    pulled = _pulled(problem, bases)[1] if pulled is None else pulled
    rhs = pulled - _normal_product(problem, normal, start * problem.free_mask)
    if problem.smoothness:
        rhs = rhs - problem.smoothness * _laplacian(problem, start * problem.free_mask)
    delta, steps = _solve(problem, normal, rhs * problem.free_mask, tolerance, max_steps,
                          None if warm is None else warm - start)
    return start + delta, steps


def _residual_at(problem: TexturedProblem, bases, x, images=None) -> Float[Array, " R"]:
    """The weighted residual at the unknowns `x` (`A x - b` per view and the prior's rows;
    `images`: `A x` where known)."""
    images = _apply(problem, bases, x) if images is None else images
    residual = [(a - v.target).reshape(-1) for v, a in zip(problem.views, images)]
    if problem.smoothness:  # the prior's rows, so LM minimises the same objective
        residual.append(_prior_rows(problem, x))
    return jnp.concatenate(residual)


def _project(log_shininess, problem: TexturedProblem, settings: CGSettings = CGSettings()):
    """The least-squares unknowns `(3, U)` at these shininess values, the weighted residual
    they leave (and the prior's rows, with a smoothness prior), and the CG steps taken."""
    bases = _bases(problem, _shininess(problem, log_shininess))
    x, steps = _solve_unknowns(problem, bases, _normal(problem, bases), settings.tolerance,
                               settings.max_steps)
    return x, _residual_at(problem, bases, x), steps


def _jacobians(problem: TexturedProblem, log_shininess, bases, normal, x, images, tolerance,
               max_steps: int, warm):
    """The projection's Jacobians by every free log-shininess, the unknowns' `(S, 3, U)` and
    the residual's `(S, R)` (Golub and Pereyra's): with `N = A^T A (+ lambda L)` and `x`
    optimal, `N dx = dA^T (b - A x) - A^T dA x`, and `dr = dA x + A dx`; one CG solve per
    column, from `warm` (`(S, 3, U)`), to `tolerance`; `images` is `A x`."""
    left = [v.target - a for v, a in zip(problem.views, images)]
    # Only the specular light moves with the shininess, and `A` is linear in the light.
    moves = lambda b: _moves(problem.views, b)

    def column(unit, start):
        _, moving = jax.jvp(lambda t: _bases(problem, _shininess(problem, t)),
                            (log_shininess,), (unit,))
        moved = _apply(problem, moving, x, moves)  # dA x
        pulled = _apply_transpose(problem, moving, left, moves)  # dA^T (b - A x)
        rhs = (pulled - _apply_transpose(problem, bases, moved)) * problem.free_mask
        dx, _ = _solve(problem, normal, rhs, tolerance, max_steps, start)
        image = _apply(problem, bases, dx)
        dr = [(m + a).reshape(-1) for m, a in zip(moved, image)]
        if problem.smoothness:
            dr.append(_prior_rows(problem, dx))
        return dx, jnp.concatenate(dr)

    units = jnp.eye(log_shininess.shape[0], dtype=log_shininess.dtype)
    return jax.vmap(column)(units, warm)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _linearized(log_shininess, problem: TexturedProblem, warm, settings: CGSettings):
    """The projection at these shininess values and its Jacobians (`_jacobians`): `(x,
    residual, jac_x, jac_r, cg_steps)`, its solves started from `warm = (y, x, jac_x)`,
    another point's projection moved to this one along its Jacobian (to first order; `(y,
    start, 0)` for none), to `settings.tolerances` at the distance between the two.
    Differentiable once in the shininess: the tangents of
    `x` and the residual are the Jacobians' products (a dense product, which the outer
    solver applies and transposes at no further solve; Levenberg-Marquardt builds `J^T J`
    from it); the Jacobians' own tangents are zero (they are read, as the next point's warm
    start and for the standard errors, never differentiated). A CG solve's failure to
    converge is reported in the result (its steps), not raised."""
    bases = _bases(problem, _shininess(problem, log_shininess))
    normal = _normal(problem, bases)
    warm_y, warm_x, warm_jac = warm
    shift = log_shininess - warm_y
    tolerance, derivative_tolerance = settings.tolerances(jnp.max(jnp.abs(shift), initial=0.0))
    x, steps = _solve_unknowns(problem, bases, normal, tolerance, settings.max_steps,
                               warm_x + jnp.tensordot(shift, warm_jac, axes=1))
    images = _apply(problem, bases, x)
    jac_x, jac_r = _jacobians(problem, log_shininess, bases, normal, x, images,
                              derivative_tolerance, settings.max_steps, warm_jac)
    return x, _residual_at(problem, bases, x, images), jac_x, jac_r, steps


@_linearized.defjvp
def _linearized_jvp(settings, primals, tangents):
    out = _linearized(*primals, settings)
    _, _, jac_x, jac_r, steps = out
    direction = tangents[0]
    zero_steps = np.zeros(np.shape(steps), jax.dtypes.float0)
    return out, (jnp.tensordot(direction, jac_x, axes=1), direction @ jac_r,
                 jnp.zeros_like(jac_x), jnp.zeros_like(jac_r), zero_steps)


def _material_losses(problem: TexturedProblem, log_shininess, warm: Float[Array, "3 U"]
                     ) -> tuple[Float[Array, " M"], Float[Array, "3 U"]]:
    """Each material's share of the projected loss (materials own disjoint pixels), from a
    rougher solve started at `warm` (it only ranks the start candidates), and the unknowns
    it found."""
    bases = _bases(problem, _shininess(problem, log_shininess))
    normal = _normal(problem, bases)
    left, pulled = _pulled(problem, bases)
    x, _ = _solve_unknowns(problem, bases, normal, START_TOLERANCE, START_STEPS, warm, pulled)
    # `|A_free x - left|^2 = x^T N x - 2 x^T A^T left + |left|^2` per material, through the
    # normal matrix (a product, against a pass over the pixels: at 256^2 ~4 against ~24 ms);
    # the unknowns of a block are its material's.
    free = x * problem.free_mask
    share = jnp.sum(free * (_normal_product(problem, normal, free) - 2.0 * pulled), axis=0)
    losses = jnp.zeros(problem.shininess.shape, x.dtype)
    for b in problem.blocks:
        losses = losses.at[b.material].add(jnp.sum(share[b.offset:b.offset + b.size]))
    for view, rest in zip(problem.views, left):
        material = view.terms.material.reshape(view.blend.shape)[:, 0]
        losses = losses + jax.ops.segment_sum(jnp.sum(rest ** 2, axis=0), material,
                                              num_segments=losses.shape[0])
    return losses, x


@Program
def best_start(problem: TexturedProblem) -> Float[Array, " S"]:
    """Per material with a free shininess, the start (its given value or one of a log grid)
    whose projected loss is least: a lobe that starts on no pixel would not move."""
    given = jnp.log(jnp.maximum(problem.shininess[jnp.asarray(problem.shininess_free)], 1e-3))
    grid = jnp.log(jnp.asarray(_START_GRID, given.dtype))
    candidates = jnp.concatenate([given[None], jnp.broadcast_to(
        grid[:, None], (grid.size, given.size))])
    # Each candidate's solve starts from the one before's unknowns (the colour texture
    # hardly moves with the shininess: at 128^2 145 CG steps in all instead of 180).
    _, losses = jax.lax.scan(lambda x, c: _material_losses(problem, c, x)[::-1],
                             problem.start, candidates)
    losses = losses[:, jnp.asarray(problem.shininess_free)]
    best = jnp.argmin(losses, axis=0)
    start = candidates[best, jnp.arange(given.size)]
    # A grid point between two others moves to the vertex of the parabola through the three
    # losses (in log shininess), within half a grid step: Levenberg-Marquardt starts closer.
    k = jnp.clip(best, 2, grid.size - 1)  # rows 1..grid.size of `losses` are the grid
    low, mid, high = (losses[k + d, jnp.arange(given.size)] for d in (-1, 0, 1))
    curvature = low - 2.0 * mid + high
    step = grid[1] - grid[0]
    offset = jnp.clip(0.5 * (low - high) / jnp.where(curvature > 0, curvature, 1.0), -0.5, 0.5)
    inner = (best >= 2) & (best <= grid.size - 1) & (curvature > 0)
    return jnp.where(inner, start + offset * step, start)


def _outer_fn(solver, settings: CGSettings):
    """The outer solver's function of the log-shininess and `(problem, warm)`: the projected
    residual (a minimiser's: half its sum of squares), the point, the projection and the
    residual as aux."""
    def residual(y, args):
        problem, warm = args
        x, r, jac_x, jac_r, steps = _linearized(y, problem, warm, settings)
        return r, (y, x, jac_x, jac_r, r, steps)

    if isinstance(solver, optx.AbstractLeastSquaresSolver):
        return residual
    return lambda y, args: (lambda r, aux: (0.5 * jnp.sum(r ** 2), aux))(*residual(y, args))


@Program
def _lm(problem: TexturedProblem, y0, solver, max_steps: int, settings: CGSettings):
    """The outer solve, stepped here with optimistix's `init`, `step` and `terminate` (as
    `optx.least_squares` steps it) so that each point's projection and Jacobians start from
    those at the last accepted point (`warm`): near convergence they are nearly the
    solution, and the last steps take a few CG steps instead of a hundred. The aux a step
    returns is the one before the last accepted point (optimistix's Gauss-Newton family
    returns its previous state's), so the warm start is read from the state's `aux` where
    the solver keeps one. **Returns:** `(y, result, steps, (y, x, jac_x, jac_r, residual,
    cg_steps))`: the last accepted point (its Gauss-Newton step taken to first order where
    `_newton_finished`) and the projection at `y` itself."""
    fn = _outer_fn(solver, settings)
    options, tags = {}, frozenset()
    # The first point starts cold, as if `COLD_DISTANCE` from a warm start: solved roughly.
    cold = (y0 - COLD_DISTANCE, problem.start,
            jnp.zeros((y0.shape[0], *problem.start.shape), y0.dtype))
    f_struct, aux_struct = jax.eval_shape(lambda: fn(y0, (problem, cold)))
    state = solver.init(fn, y0, (problem, cold), options, f_struct, aux_struct, tags)
    aux = (*cold, *jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), aux_struct[3:]))
    # The loop carries the state's arrays; the rest (its Jacobian's program) stays fixed.
    dynamic, static = eqx.partition(state, eqx.is_array)

    def cond(carry):
        _, steps, _, _, terminate, result = carry
        return ~terminate & (result == optx.RESULTS.successful) & (steps < max_steps)

    def body(carry):
        y, steps, dynamic, aux, _, _ = carry
        args = (problem, aux[:3])
        new_y, state, returned = solver.step(fn, y, args, options,
                                             eqx.combine(static, dynamic), tags)
        terminate, result = solver.terminate(fn, y, args, options, state, tags)
        result = optx.RESULTS.where(jnp.all(jnp.isfinite(y)), result, optx.RESULTS.nonfinite)
        if hasattr(state, "aux"):  # the last accepted point's, from the first step on
            aux = state.aux
            # A projection whose CG ran out of steps leaves noise no further point removes
            # (on random textured scenes near the solution, every point's 4000 steps): the
            # result then says the CG solve did not converge, at once.
            terminate = (terminate | _newton_finished(solver, aux)[0]
                         | (aux[5] >= settings.max_steps))
        else:
            aux = returned
        return new_y, steps + 1, eqx.filter(state, eqx.is_array), aux, terminate, result

    carry = (y0, jnp.array(0), dynamic, aux, jnp.array(False), optx.RESULTS.successful)
    y, steps, _, aux, terminate, result = jax.lax.while_loop(cond, body, carry)
    result = optx.RESULTS.where((result == optx.RESULTS.successful) & ~terminate,
                                optx.RESULTS.nonlinear_max_steps_reached, result)
    if hasattr(state, "aux"):  # the returned point is the last accepted one, or its step
        finished, step = _newton_finished(solver, aux)
        step = jnp.where(finished & (aux[5] < settings.max_steps) & (steps > 0), step, 0.0)
        y = jnp.where(steps > 0, aux[0] + step, y)
        aux = (y, aux[1] + jnp.tensordot(step, aux[2], axes=1), aux[2], aux[3],
               aux[4] + step @ aux[3], aux[5])
    return y, result, steps, aux


def _newton_finished(solver, aux) -> tuple[Bool[Array, ""], Float[Array, " S"]]:
    """Whether the Gauss-Newton step from the last accepted point (`aux`: its log-shininess,
    Jacobian and residual) is small enough to take to first order and stop
    (`NEWTON_FINISH`, each component), and the step. Under variable projection the
    residual is a function of the shininess alone, so a point the step would hardly move
    has converged, whatever noise the projections leave in the residual; optimistix's own
    test also wants every entry of the residual to change by less than `atol`, which that
    noise can exceed at every point (at 512^2 the outer solve went on and on, each point's
    solves one CG step long)."""
    y, jac_r, residual = aux[0], aux[3], aux[4]
    normal = jac_r @ jac_r.T
    ridge = 1e-12 * jnp.trace(normal) + jnp.finfo(normal.dtype).tiny
    step = -_spd_inverse(normal + ridge * jnp.eye(normal.shape[0], dtype=normal.dtype)) @ (
        jac_r @ residual)
    tolerance = solver.atol + solver.rtol * jnp.abs(y)
    bound = jnp.maximum(tolerance, NEWTON_FINISH * jnp.sqrt(tolerance))
    return jnp.all(jnp.abs(step) <= bound), step


@Program
def _final(problem: TexturedProblem, y):
    return _project(y, problem)


# A derivative solve to a tolerance `t` leaves each column of the projected residual's
# Jacobian off by up to about `JACOBIAN_ERROR * t` of the lobe's own motion `|dA x|`
# (measured: 4 t on a random textured scene; `CGSettings`' `J^T J` within `(75 t)^2`).
JACOBIAN_ERROR = 75.0


@Program
def _unsure(problem: TexturedProblem, y, x, jac_r, settings: CGSettings) -> Bool[Array, " S"]:
    """Per free shininess, whether its column of the projected residual's Jacobian (solved
    to `settings.derivative_tolerance`) is within its solves' error of zero
    (`JACOBIAN_ERROR` times its lobe's own motion `|dA x|`)."""
    moves = lambda b: _moves(problem.views, b)

    def motion(unit):
        _, moving = jax.jvp(lambda t: _bases(problem, _shininess(problem, t)), (y,), (unit,))
        return sum(jnp.sum(m ** 2) for m in _apply(problem, moving, x, moves))

    units = jnp.eye(y.shape[0], dtype=y.dtype)
    error = (JACOBIAN_ERROR * max(settings.derivative_tolerance, settings.tolerance)) ** 2
    return jnp.sum(jac_r ** 2, axis=1) <= error * jax.vmap(motion)(units)


@Program
def _jacobians_at(problem: TexturedProblem, y, x, warm, settings: CGSettings):
    """`_jacobians` at the solution `(y, x)`, to `settings.tolerance`, from `warm`."""
    bases = _bases(problem, _shininess(problem, y))
    return _jacobians(problem, y, bases, _normal(problem, bases), x, _apply(problem, bases, x),
                      settings.tolerance, settings.max_steps, warm)


def _settled(problem: TexturedProblem, y, x, jacobians, settings: CGSettings):
    """The Jacobians at the solution (`_jacobians`' `(jac_x, jac_r)`, solved to
    `settings.derivative_tolerance`), solved again to `settings.tolerance` where some
    shininess's column is within that error of zero (`_unsure`): a shininess the targets do
    not determine (its lobe's motion made up for exactly by the unknowns) would otherwise
    show the solves' error as its curvature `|J_k|^2`, and be reported determined (on a
    random textured scene 2.9e-9 at 1e-4 against 2e-24 at 1e-12, with the projected RMSE
    below 1e-12 from a shininess of 30 to 3000). The test is a program of its own, and the
    solves again another, compiled only where some column is unsure."""
    jac_x, jac_r = jacobians
    if not np.any(np.asarray(_unsure(problem, y, x, jac_r, settings))):
        return jacobians
    return _jacobians_at(problem, y, x, jac_x, settings)


def solve_textured(problem: TexturedProblem, solver, *, max_steps: int,
                   multistart: bool = True,
                   settings: CGSettings = CGSettings(loosest=1e-6, derivative_tolerance=1e-4)):
    """The outer solve over the free log-shininess (`solver`, Levenberg-Marquardt by default,
    on the projected residual), then the closed-form unknowns there; the projections' CG
    solves as `settings` says (by default the points far from the last accepted one to as
    little as 1e-6: `CGSettings.tolerances`; the derivatives to 1e-4, where `J^T J` is
    within 6e-5: at 128^2 the outer solve's CG steps 236 -> 162, its points as many).
    **Returns:** `(x, y, result, steps, cg_steps, residual, jacobians)`, `jacobians` the
    unknowns' and the residual's by the free log-shininess (`_jacobians`; `None` with no
    free shininess)."""
    # Levenberg-Marquardt's steps solve its normal equations as a diagonal: materials own
    # disjoint pixels and unknowns, so each shininess's column of the projected residual's
    # Jacobian has its own rows and `J^T J` is diagonal. optimistix's default QR of the
    # whole `(R + S) x S` damped Jacobian costs `R x S^2`, and on this machine's CPU it
    # gave different steps for the same Jacobian: at 256^2, in one run of four, a first
    # step 17x too long (to shininess 1.5 from 49.6, truth 40), which cost 250 CG steps.
    solver = use_block_normal(solver, range(len(problem.shininess_free)))
    if problem.shininess_free:
        y0 = (best_start(problem) if multistart else jnp.log(jnp.maximum(
            problem.shininess[jnp.asarray(problem.shininess_free)], 1e-3)))
        y0 = jnp.clip(y0, -LOG_SHININESS_LIMIT, LOG_SHININESS_LIMIT)
        y, result, steps, (_, x, jac_x, jac_r, residual, cg_steps) = _lm(problem, y0, solver,
                                                                          max_steps, settings)
        jacobians = _settled(problem, y, x, (jac_x, jac_r), settings)
    else:
        y = jnp.zeros((0,), problem.start.dtype)
        result, steps = optx.RESULTS.successful, jnp.array(0)
        x, residual, cg_steps = _final(problem, y)
        jacobians = None
    return x, y, result, int(steps), int(cg_steps), residual, jacobians


def _coarse_textures(problem: TexturedProblem) -> tuple[int, ...]:
    """The free textures with at most 1/`COARSE_RATIO` of the texels of their material's
    largest free texture."""
    textures = [k for k, b in enumerate(problem.blocks) if b.free and b.shape is not None]
    largest = {}
    for k in textures:
        b = problem.blocks[k]
        largest[b.material] = max(largest.get(b.material, 0), b.size)
    return tuple(k for k in textures
                 if problem.blocks[k].size * COARSE_RATIO <= largest[problem.blocks[k].material])


def _fine_blocks(problem: TexturedProblem) -> tuple[int, ...]:
    """The free textures whose diagonal is probed: all but the coarse ones. The other free
    unknowns (constants, coarse textures) are eliminated exactly (`_inverse_diagonal`),
    unless they are more than `COARSE_LIMIT`: then the coarse textures are probed too (and
    their couplings through the coarse texels count in the probed diagonal)."""
    coarse = _coarse_textures(problem)
    textures = tuple(k for k, b in enumerate(problem.blocks) if b.free and b.shape is not None)
    eliminated = sum(b.size for k, b in enumerate(problem.blocks)
                     if b.free and (b.shape is None or k in coarse))
    return (tuple(k for k in textures if k not in coarse) if eliminated <= COARSE_LIMIT
            else textures)


def _probes(problem: TexturedProblem, blocks: tuple[int, ...], spacing: int) -> np.ndarray:
    """Probe vectors `(P, U)` over these texture blocks: per field and offset `(a, b)` the
    texels `(a + i d, b + j d)` of its textures (different materials' are independent)."""
    probes = []
    for field in problem.fields:
        textures = [problem.blocks[k] for k in blocks if problem.blocks[k].field == field]
        if not textures:
            continue
        dy = min(spacing, max(b.shape[0] for b in textures))
        dx = min(spacing, max(b.shape[1] for b in textures))
        for a in range(dy):
            for c in range(dx):
                p = np.zeros(problem.size)
                for b in textures:
                    h, w = b.shape
                    grid = np.zeros((h, w))
                    grid[a::dy, c::dx] = 1.0
                    p[b.offset:b.offset + b.size] = grid.reshape(-1)
                probes.append(p)
    return np.stack(probes) if probes else np.zeros((0, problem.size))


@Program
def _normal_at(problem: TexturedProblem, y) -> tuple[Float[Array, "_C _PK"], ...]:
    return _normal(problem, _bases(problem, _shininess(problem, y)))


def _sparse_normal(problem: TexturedProblem, normal) -> list[scipy.sparse.csr_matrix]:
    """The normal matrix `A^T A + lambda L` over the unknowns, one sparse `(U, U)` matrix per
    channel (one matrix three times with grey lights), from its assembled entries
    (`normal`, as `_normal_product` applies them): the standard errors' direct solves."""
    rows, columns, values = [], [], []
    transposed = {c.partner for c in problem.couplings if c.partner is not None}
    for index, (coupling, entries) in enumerate(zip(problem.couplings, normal)):
        if coupling.partner is not None:  # its partner's transpose, added with it
            continue
        row, column = problem.blocks[coupling.row], problem.blocks[coupling.column]
        if coupling.stencil:
            (h, w), (hc, wc), (sy, sx) = row.shape, column.shape, coupling.stride
            i, j = np.divmod(np.arange(h * w), w)
            r = np.tile(np.arange(h * w), len(STENCIL))
            c = np.concatenate([((i // sy + dy) % hc) * wc + (j // sx + dx) % wc
                                for dy, dx in STENCIL])
        else:
            r = np.repeat(np.arange(row.size), coupling.width)
            c = np.asarray(coupling.neighbours).reshape(-1)
        r, c, v = r + row.offset, c + column.offset, np.asarray(entries).reshape(len(entries), -1)
        rows.append(r), columns.append(c), values.append(v)
        if index in transposed:
            rows.append(c), columns.append(r), values.append(v)
    if problem.smoothness:
        i, j = _neighbours(problem)
        ones = np.full((problem.channels, i.size), problem.smoothness)
        rows += [i, j, i, j]
        columns += [i, j, j, i]
        values += [ones, ones, -ones, -ones]
    r, c, v = np.concatenate(rows), np.concatenate(columns), np.concatenate(values, axis=1)
    shape = (problem.size, problem.size)
    out = []
    for channel in v:  # COO sums the duplicates, as the products do
        matrix = scipy.sparse.coo_matrix((channel, (r, c)), shape).tocsr()
        matrix.eliminate_zeros()
        out.append(matrix)
    return out * (3 // problem.channels)


class _Factor:
    """A sparse LU factorization of a symmetric positive (semi)definite matrix in a
    nested-dissection order (`_nested_dissection`, from the unknowns' texel positions):
    SuperLU on the reordered matrix, in its symmetric mode with the pivots on the diagonal
    (a positive definite matrix needs no others). Against SuperLU's own minimum-degree
    order of `A + A^T` (half COLAMD's fill), on the textured preset's colour texture: at
    256^2 the factorization 0.62 -> 0.32 s, fill 8.2 -> 7.0 M, solves a tenth faster; at
    512^2 5.1 -> 1.9 s, fill 40 -> 32 M, solves a fifth faster; the order itself 0.1 and
    0.6 s. A relative ridge (`RIDGE`) on the diagonal keeps a singular matrix (texels read
    only in a fixed combination) factorable: their variances come out near the ridge's
    bound, not a crash; a well-determined variance moves by about its condition number
    times the ridge."""

    def __init__(self, matrix: scipy.sparse.spmatrix, position: np.ndarray):
        self.order = _nested_dissection(matrix, position)
        matrix = scipy.sparse.csr_matrix(matrix + scipy.sparse.diags(RIDGE * matrix.diagonal()))
        self.lu = scipy.sparse.linalg.splu(
            matrix[self.order][:, self.order].tocsc(), permc_spec="NATURAL",
            diag_pivot_thresh=0.0, options={"SymmetricMode": True})

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """The solves of `rhs`'s columns (or of `rhs`, a vector)."""
        out = np.empty_like(rhs)
        out[self.order] = self.lu.solve(np.ascontiguousarray(rhs[self.order]))
        return out


# An unknown with this many times the median count of couplings across a nested-dissection
# cut covers its own (see `_nested_dissection`).
HEAVY_CROSSING = 4.0


def _nested_dissection(matrix: scipy.sparse.spmatrix, position: np.ndarray, leaf: int = 16
                       ) -> np.ndarray:
    """A fill-reducing order of a symmetric sparse matrix's unknowns from their positions
    `(n, 2)`: each part is split at the median of its wider extent, the unknowns that
    cover the couplings between the halves (the separator) are ordered after both, and
    parts of at most `leaf` unknowns stay as they are. Level by level over all parts at
    once (no recursion: at 1024^2 a million unknowns): each unknown's place is a base-3
    number, a digit per level (first half 0, second 1, separator 2; 0 once placed)."""
    n = matrix.shape[0]
    coo = scipy.sparse.coo_matrix(matrix)
    once = coo.row < coo.col  # each coupling once (the matrix is symmetric)
    first, second = coo.row[once].astype(np.int64), coo.col[once].astype(np.int64)
    part = np.zeros(n, np.int64)  # the part an unknown is in, -1 once placed
    key = np.zeros(n, np.int64)
    for _ in range(39):  # 3^39 < 2^63
        nodes = np.flatnonzero(part >= 0)
        if nodes.size == 0:
            break
        nodes = nodes[np.argsort(part[nodes], kind="stable")]
        labels = part[nodes]
        starts = np.flatnonzero(np.concatenate([[True], labels[1:] != labels[:-1]]))
        sizes = np.diff(np.append(starts, nodes.size))
        local = np.repeat(np.arange(starts.size), sizes)
        split = sizes[local] > leaf
        part[nodes[~split]] = -1
        digit = np.zeros(n, np.int64)
        if split.any():
            xy = position[nodes]
            extent = np.maximum.reduceat(xy, starts) - np.minimum.reduceat(xy, starts)
            coordinate = xy[np.arange(nodes.size), np.argmax(extent, axis=1)[local]]
            within = np.lexsort((coordinate, local))  # by part, then along its wider axis
            rank = np.empty(nodes.size, np.int64)
            rank[within] = np.arange(nodes.size) - starts[local[within]]
            side = np.full(n, -1)
            side[nodes] = np.where(split, rank >= sizes[local] // 2, -1)
            a, b = side[first], side[second]
            cut = (a >= 0) & (b >= 0) & (a != b) & (part[first] == part[second])
            # The couplings across the cut are covered by their first half's ends, but for
            # those of an unknown with far more of them than most (a coarse texel beside
            # the cut, coupled to a wide patch of fine ones): it covers its own. With the
            # first half's ends alone, a 64^2 specular texture beside a 512^2 colour one
            # filled in 3.9x as much as minimum degree; with this 0.64x (factored in a
            # quarter of its time).
            low, high = np.where(a[cut] == 0, first[cut], second[cut]), np.where(
                a[cut] == 0, second[cut], first[cut])
            ends = np.concatenate([low, high])
            crossing = np.bincount(ends, minlength=n)
            heavy = np.zeros(n, bool)
            if ends.size:
                heavy = crossing > HEAVY_CROSSING * np.median(crossing[ends])
            separator = np.zeros(n, bool)
            separator[heavy] = True
            separator[low[~heavy[low] & ~heavy[high]]] = True
            halved = nodes[split]
            digit[halved] = side[halved]
            digit[separator] = 2
            part[halved] = 2 * part[halved] + side[halved]
            part[separator] = -1
        key = 3 * key + digit
    return np.argsort(key, kind="stable")


def _positions(problem: TexturedProblem, unknowns: np.ndarray) -> np.ndarray:
    """Where these unknowns sit, `(n, 2)`: a texel at its centre in its texture's UV square
    (one square per material, side by side), a constant at the square's centre."""
    out = np.empty((unknowns.size, 2))
    for b in problem.blocks:
        inside = (unknowns >= b.offset) & (unknowns < b.offset + b.size)
        if b.shape is None:
            out[inside] = (2.0 * b.material + 0.5, 0.5)
            continue
        (h, w), (rows, columns) = b.shape, np.divmod(unknowns[inside] - b.offset, b.shape[1])
        out[inside] = np.stack([2.0 * b.material + (columns + 0.5) / w, (rows + 0.5) / h], 1)
    return out


def _solved(factor, rhs: np.ndarray, batch: int = 16) -> np.ndarray:
    """`factor`'s solves of the columns of a dense `rhs`, `batch` columns at a time."""
    out = np.empty_like(rhs)
    for start in range(0, rhs.shape[1], batch):
        out[:, start:start + batch] = factor.solve(rhs[:, start:start + batch])
    return out


def _equal(a: scipy.sparse.csr_matrix, b: scipy.sparse.csr_matrix) -> bool:
    """Whether two sparse matrices in canonical CSR form (sorted, summed) are equal."""
    return (np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)
            and np.array_equal(a.data, b.data))


def _reach(textures: list[Block], support: np.ndarray) -> np.ndarray:
    """The unknowns `support` (sorted indices) and those within `REACH_MARGIN` texels of them
    in each of these texture blocks (across the edge where it repeats), sorted. A maximum
    filter over the box the support spans, not the whole texture: at 256^2 one over the
    whole texture for each of 1025 coarse unknowns took 0.5 s."""
    out = [support]
    for b in textures:
        low, high = np.searchsorted(support, [b.offset, b.offset + b.size])
        if low == high:
            continue
        (h, w), margin = b.shape, REACH_MARGIN
        rows, columns = np.divmod(support[low:high] - b.offset, w)
        if b.wrap == "repeat":  # from the first texel the short way round (a smaller box)
            rows = rows[0] + (rows - rows[0] + h // 2) % h - h // 2
            columns = columns[0] + (columns - columns[0] + w // 2) % w - w // 2
        top, left = rows.min() - margin, columns.min() - margin
        box = np.zeros((rows.max() + margin + 1 - top, columns.max() + margin + 1 - left),
                       np.uint8)
        box[rows - top, columns - left] = 1
        rows, columns = np.nonzero(scipy.ndimage.maximum_filter(box, size=2 * margin + 1,
                                                                mode="constant"))
        rows, columns = rows + top, columns + left
        if b.wrap == "repeat":
            rows, columns = rows % h, columns % w
        inside = (rows >= 0) & (rows < h) & (columns >= 0) & (columns < w)
        out.append(rows[inside] * w + columns[inside] + b.offset)
    # Sorted and deduplicated by a sort (a box wider than a repeating texture covers some
    # texels twice): numpy's `unique` hashes, 5 times slower on these.
    out = np.sort(np.concatenate(out))
    return out[np.concatenate([[True], out[1:] != out[:-1]])] if out.size else out


def _colour(reaches: list[np.ndarray], size: int) -> list[list[int]]:
    """Groups of the coarse unknowns whose reaches (index arrays) are disjoint, greedily,
    the widest first."""
    groups, taken = [], []
    for k in sorted(range(len(reaches)), key=lambda k: -len(reaches[k])):
        for group, used in zip(groups, taken):
            if not used[reaches[k]].any():
                group.append(k)
                used[reaches[k]] = True
                break
        else:
            used = np.zeros(size, bool)
            used[reaches[k]] = True
            groups.append([k])
            taken.append(used)
    return groups


def _quadratic_diagonal(rows: scipy.sparse.csr_matrix, inner: np.ndarray) -> np.ndarray:
    """`diag(Y G Y^T)` for a sparse `Y` (`rows`) and a dense symmetric `G`, row by row from
    the entries each row holds."""
    counts = np.diff(rows.indptr)
    out = np.zeros(rows.shape[0])
    width = int(counts.max()) if counts.size else 0
    if width == 0:
        return out
    place = np.arange(rows.nnz) - np.repeat(rows.indptr[:-1], counts)
    line = np.repeat(np.arange(rows.shape[0]), counts)
    index = np.zeros((rows.shape[0], width), np.int64)
    value = np.zeros((rows.shape[0], width))
    index[line, place], value[line, place] = rows.indices, rows.data
    for start in range(0, rows.shape[0], 4096):
        i, v = index[start:start + 4096], value[start:start + 4096]
        pairs = inner[i[:, :, None], i[:, None, :]]
        out[start:start + 4096] = np.einsum("ra,rab,rb->r", v, pairs, v)
    return out


def _symmetric_inverse(matrix: np.ndarray) -> np.ndarray:
    """The pseudo-inverse of a symmetric positive semidefinite matrix: from its Cholesky
    factor (LAPACK's `potrf`, `potri`) where it is invertible well within float64
    (`n^2 max|M| max|M^-1|`, a bound on its condition number, below 1e14: NumPy's `pinv`
    would then drop no eigenvalue and give the same to rounding, in a fifth of the time),
    else by `pinv`."""
    n = matrix.shape[0]
    factor, info = scipy.linalg.lapack.dpotrf(matrix, lower=True)
    if info == 0:
        inverse, info = scipy.linalg.lapack.dpotri(factor, lower=True)
    if info != 0:
        return np.linalg.pinv(matrix, hermitian=True)
    inverse = np.tril(inverse) + np.tril(inverse, -1).T  # `potri` fills one triangle
    bound = n ** 2 * np.max(np.abs(matrix), initial=0.0) * np.max(np.abs(inverse), initial=0.0)
    if not np.isfinite(bound) or bound >= 1e14:
        return np.linalg.pinv(matrix, hermitian=True)
    return inverse


def _inverse_diagonal(problem: TexturedProblem, normal, spacing: int = PROBE_SPACING
                      ) -> np.ndarray:
    """The diagonal of `N^-1`, `N = A^T A + lambda L` over the free unknowns it determines,
    per channel `(3, U)` (zero elsewhere), `normal` its entries (`_normal_at`). With the
    fine unknowns `F` (`_fine_blocks`) and the coarse ones `C`,

        (N^-1)_FF = N_FF^-1 + Y S^-1 Y^T,   (N^-1)_CC = S^-1,
        Y = N_FF^-1 N_FC,   S = N_CC - N_FC^T Y,

    with `N_FF` factored (`_Factor`): `diag(N_FF^-1)` is probed (texels `spacing` apart
    share a solve, whose entries at them are the diagonal plus inverse couplings `spacing`
    or more texels away, which decay within a few texels), and `Y` is solved column by
    column, coarse unknowns whose columns' reaches (the texels their column couples to,
    widened by `REACH_MARGIN`) are disjoint sharing a solve. Probing the whole `N` at once
    would count the couplings through a coarse texture (a fine texel's variance shares the
    coarse texel's over its whole footprint, several spacings wide) as part of the
    diagonal: at 64^2 on the `textured` preset 26% too high (median)."""
    free = np.asarray(problem.free_mask[0]) > 0
    seen = np.asarray(_seen(problem, _prior_diagonal(problem, normal)))
    fine_blocks = _fine_blocks(problem)
    fine = np.zeros(problem.size, bool)
    for k in fine_blocks:
        b = problem.blocks[k]
        fine[b.offset:b.offset + b.size] = True
    fine &= free
    coarse = np.flatnonzero(free & ~fine & seen.any(axis=0))
    matrices = _sparse_normal(problem, normal)
    probes = _probes(problem, fine_blocks, spacing)
    groups, reaches = [], []
    if coarse.size:
        # The coarse unknowns' reaches among the fine texels (in any channel), coloured.
        pattern = sum(abs(m[:, coarse]) for m in matrices).tocsc()
        textures = [problem.blocks[k] for k in fine_blocks]
        for k in range(coarse.size):
            support = np.sort(pattern.indices[pattern.indptr[k]:pattern.indptr[k + 1]])
            reaches.append(_reach(textures, support[fine[support]]))
        groups = _colour(reaches, problem.size)
    group_of = np.zeros(coarse.size, np.int64)
    for g, group in enumerate(groups):
        group_of[group] = g
    column_of = np.repeat(np.arange(coarse.size), [r.size for r in reaches])
    row_of = np.concatenate(reaches) if reaches else np.zeros(0, np.int64)
    out = np.zeros((3, problem.size))
    for c, matrix in enumerate(matrices):
        # A channel whose matrix (and observed unknowns) another's equals (grey lights)
        # shares its factorization and solves.
        twin = next((d for d in range(c) if np.array_equal(seen[c], seen[d])
                     and _equal(matrix, matrices[d])), None)
        if twin is not None:
            out[c] = out[twin]
            continue
        f = np.flatnonzero(fine & seen[c])
        keep = seen[c, coarse]
        fine_rows = matrix[f]
        n_fc = fine_rows[:, coarse].tocsc()
        place = np.full(problem.size, -1)
        place[f] = np.arange(f.size)
        y_c = scipy.sparse.csc_matrix((f.size, coarse.size))
        if f.size:
            factor = _Factor(fine_rows[:, f], _positions(problem, f))
            if len(probes):
                out[c, f] = np.sum(_solved(factor, probes[:, f].T) * probes[:, f].T, axis=1)
            if coarse.size:
                rhs = np.stack([np.asarray(n_fc[:, group].sum(axis=1)).ravel()
                                for group in groups], axis=1)
                solved = _solved(factor, rhs)
                inside = place[row_of] >= 0
                y_c = scipy.sparse.csc_matrix(
                    (solved[place[row_of[inside]], group_of[column_of[inside]]],
                     (place[row_of[inside]], column_of[inside])), (f.size, coarse.size))
        if not keep.any():
            continue
        schur = matrix[coarse][:, coarse].toarray() - (n_fc.T @ y_c).toarray()
        schur = 0.5 * (schur + schur.T)[np.ix_(keep, keep)]
        # The ridge the fine factorization holds, on the coarse unknowns too: the Schur
        # complement of `N + RIDGE diag(N)`, so every variance has the bound `RIDGE_SHARE`
        # compares against (a coarse unknown the fine texels make up for, an ambient
        # colour, then shows at it instead of being dropped by `pinv`).
        schur[np.diag_indices_from(schur)] += RIDGE * matrix.diagonal()[coarse[keep]]
        inverse = _symmetric_inverse(schur)
        out[c, coarse[keep]] = np.diag(inverse)
        out[c, f] += _quadratic_diagonal(y_c.tocsr()[:, keep], inverse)
    return np.where(seen, out, 0.0)


def analyse_textured(problem: TexturedProblem, x, y, residual, jacobians, *,
                     spacing: int = PROBE_SPACING):
    """`(observed, std_errors, shininess_std_errors, undetermined, shininess_undetermined)`
    at a solution (`jacobians` there, as `solve_textured` returns them): per channel and
    unknown `(3, U)` whether a usable pixel reads it (free ones only, `_seen`), its standard
    error (NaN where not observed or undetermined) and whether the targets leave it
    undetermined; the free shininess values' standard errors and whether each is
    undetermined (see the module). An unknown or a shininess is undetermined, as
    `identify` calls a combination, where its standard error exceeds `THRESHOLD` (colour
    units; log shininess) with the noise level floored at `NOISE_FLOOR` of the targets'
    RMS, so that noise-free data still tell a combination they never see apart (texels
    only their sum is read of, an ambient colour the textures can make up for, a shininess
    whose highlight no pixel shows); an unknown also where the factorizations' ridge holds
    its variance (`RIDGE_SHARE`), which caps a standard error at the floor below
    `THRESHOLD` for a texel a few pixels read."""
    normal = _normal_at(problem, jnp.asarray(y))
    observed = np.asarray(_seen(problem, _diagonal(problem, normal)))
    residual = np.asarray(residual)
    data_rows = sum(v.target.size for v in problem.views)
    usable = np.concatenate([np.asarray(v.sqrt_weight).reshape(-1) > 0 for v in problem.views])
    targets = np.concatenate([np.asarray(v.target).reshape(-1) for v in problem.views])
    unknowns = int(observed.sum()) + len(problem.shininess_free)
    sigma2 = float(np.sum(residual[:data_rows] ** 2)) / max(int(usable.sum()) - unknowns, 1)
    floored = max(sigma2, (NOISE_FLOOR * float(np.sqrt(np.mean(targets[usable] ** 2)))) ** 2)
    inverse = _inverse_diagonal(problem, normal, spacing)
    held = inverse * RIDGE * np.asarray(_prior_diagonal(problem, normal)) > RIDGE_SHARE
    undetermined = observed & ((floored * inverse > THRESHOLD ** 2) | held)
    variance = sigma2 * inverse
    shininess_se = np.zeros(0)
    shininess_undetermined = np.zeros(0, bool)
    if problem.shininess_free:
        jac_x, jac_r = (np.asarray(j) for j in jacobians)  # (S, 3, U), (S, R)
        jac_r = jac_r[:, :data_rows].T
        # Materials own disjoint pixels, so `J^T J` is diagonal (`solve_textured`): its
        # pseudo-inverse is each column's own, and a shininess that moves no pixel
        # undetermined, not the others' business.
        curvature = np.sum(jac_r ** 2, axis=0)
        variance_y = np.where(curvature > 0, sigma2 / np.where(curvature > 0, curvature, 1.0),
                              0.0)
        shininess_undetermined = floored > THRESHOLD ** 2 * curvature
        shininess_se = np.where(shininess_undetermined, np.nan,
                                np.sqrt(variance_y) * np.exp(np.asarray(y)))
        # The shininess's uncertainty carried into the unknowns: diag(J_x cov_y J_x^T).
        variance = variance + np.einsum("scu,s,scu->cu", jac_x, variance_y, jac_x)
    std_errors = np.where(observed & ~undetermined, np.sqrt(np.maximum(variance, 0.0)), np.nan)
    return observed, std_errors, shininess_se, undetermined, shininess_undetermined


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
        # Texels as `FitResult.observed_texels` counts them: observed in every channel.
        what = (f"{int((unsure.any(axis=0) & observed.all(axis=0)).sum())} of its "
                f"{int(observed.all(axis=0).sum())} observed texels (read only in "
                "combinations with others)")
    return _undetermined(parameter, f"the targets do not determine {what}: its standard "
                                    f"error at the noise floor is over {THRESHOLD:g}, or "
                                    f"bounded only by the solves' {RIDGE:g} ridge")


def fit_textured(scene: dl.Scene, targets, *, free, init, weights, clip_level, solver,
                 solver_name: str, max_steps: int, multistart: bool | None,
                 noise_sigma: float | None, smoothness: float, gbuffers, budget, report,
                 clock) -> FitResult:
    """`fitting.fit` for a scene with textures (in float64; see the module): stages, solves
    and analyses, and returns the `FitResult` with the fitted textures, their standard
    errors and observed texels."""
    user = resolve_free(free, scene.material_names)
    problem = clock.time("staging", lambda: build_problem(
        scene, targets, free=textured_free(scene, free), init=init, weights=weights,
        clip_level=clip_level, gbuffers=gbuffers, budget=budget, report=report))
    staged = clock.time("staging", lambda: stage_textured(scene, problem, user, gbuffers,
                                                          smoothness, budget=budget))
    start = time.perf_counter()
    x, y, result, steps, cg_steps, residual, jacobians = solve_textured(
        staged, solver, max_steps=max_steps, multistart=multistart is not False)
    seconds = time.perf_counter() - start
    clock.add(solve=seconds)
    if staged.factors is not None:  # the analysis factors a block of its own
        staged.factors.release()
    observed, std_errors, shininess_se, unsure, shininess_unsure = clock.time(
        "analysis", lambda: analyse_textured(staged, x, y, residual, jacobians))
    x = np.asarray(x)
    residual = np.asarray(residual)
    data_rows = sum(v.target.size for v in staged.views)
    rss = float(np.sum(residual[:data_rows] ** 2))
    usable = int(sum(np.count_nonzero(np.asarray(v.sqrt_weight)) for v in staged.views))
    rmse = math.sqrt(rss / max(usable, 1))
    names = scene.material_names
    fixed = jax.tree.map(np.asarray, problem.fixed)
    values = {f: np.array(getattr(fixed, f), np.float64) for f in dl.TEXTURE_FIELDS}
    shininess = np.array(fixed.shininess, np.float64)
    shininess[list(staged.shininess_free)] = np.exp(np.asarray(y))
    textures, texture_se, observed_texels, std = {}, {}, {}, {}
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
        textures.setdefault(name, {})[b.field] = scene.textures.get(
            b.material, b.field).with_texels(texels)
        # The colour a report shows for the field (as a scene file's): the texture's mean,
        # at least 0 (texels a few pixels barely read can come out far negative).
        values[b.field][b.material] = np.maximum(texels.reshape(-1, 3).mean(axis=0), 0.0)
        if b.free:
            seen = observed[:, rows].all(axis=0).reshape(h, w)
            observed_texels.setdefault(name, {})[b.field] = seen
            texture_se.setdefault(name, {})[b.field] = std_errors[:, rows].T.reshape(h, w, 3)
            if not seen.all():
                undetermined.append(_undetermined(
                    f"{name}.{b.field}", f"{int((~seen).sum())} of {h * w} texels of "
                                         f"{name}'s {b.field} texture are read by no usable "
                                         f"pixel (or below {FAINT:g} of the material's "
                                         "strongest): left at their start values"))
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
    # every unknown block free, the (weighted) targets less the fixed light. More is a
    # solve that ran off (at 1024^2 from 8 views at 512^2 the first projection's RSS was
    # 3.5e22 while a factorization held texels the solves left out, `_with_factors`, and
    # the fit stopped at a shininess of 5e276, reported converged).
    if (not reason and all(b.free for b in staged.blocks)
            and rss > 1.01 * sum(float(np.sum(np.asarray(v.target) ** 2))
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
    probed = sorted(set(_coarse_textures(staged)) & set(_fine_blocks(staged)))
    if probed:
        fields = ", ".join(f"{names[staged.blocks[k].material]}.{staged.blocks[k].field}"
                           for k in probed)
        notes.append(f"texel standard errors: more than {COARSE_LIMIT} coarse unknowns, so the "
                     f"coarse textures ({fields}) are probed with the fine ones: the fine "
                     "texels' standard errors can be too high (on the textured preset by 13% "
                     "median)")
    return FitResult(
        materials=dict(zip(names, materials)),
        std_errors={n: {f: std[n][f] for f in MATERIAL_FIELDS if f in std[n]}
                    for n in names if n in std},
        undetermined=undetermined,
        converged=not reason, reason=reason, loss=0.5 * rss, rmse=rmse, iterations=steps,
        result=result, solver=solver_name, seconds=seconds, compile_seconds=math.nan,
        dtype="float64", notes=notes, pixels=list(report.pixels),
        pixel_use=list(report.pixel_use), textures=textures, texture_std_errors=texture_se,
        observed_texels=observed_texels,
    )
