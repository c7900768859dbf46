"""Host-side sparse factorizations: the normal matrix as SciPy matrices (`sparse_normal`),
SuperLU in a nested-dissection order (`Factor`), and the factorizations of the textures that
do not move with the shininess, solved from the compiled solves by a callback
(`HostFactors`, `_solve_factored`).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg.lapack
import scipy.ndimage
import scipy.sparse
import scipy.sparse.linalg
from jaxtyping import Array, Float

from .normal import determined
from .operator import STENCIL, TexturedProblem
from .prior import prior_diagonal, prior_edges


__all__ = ["RIDGE", "Factor", "HostFactors", "factor_problem", "nested_dissection", "positions",
    "sparse_normal"]


# Every sparse factorization holds `N + RIDGE diag(N)` (`Factor`), and the analysis's
# Schur complement the same ridge: an unknown's variance is then at most `1 / (RIDGE d)`,
# and one whose variance is above RIDGE_SHARE of that bound is held by the ridge, not the
# targets, and reported undetermined: the bound caps a standard error at the noise floor
# below THRESHOLD for a texel a few pixels read, which would otherwise pass as determined.
RIDGE = 1e-12


class HostFactors:
    """The sparse LU factorizations (`Factor`) of the normal matrix's block over the factored
    unknowns (`TexturedProblem.factored`: the free textures whose entries do not move with the
    shininess), per channel (one for all three with grey lights), over the unknowns of that
    block a pixel reads (`index[c]`), held on the host.

    A compiled solve reaches them through `traced_solve`, whose callback closes over this
    object: nothing looks them up elsewhere. Lifetime: made when the problem is staged
    (`factor_problem`) and held by that problem, as a static field equal only to itself (and
    so by the programs compiled for it: each staged problem compiles its own solves, and,
    holding a host object, has no name across processes, so `fitting._cache.Program`
    compiles it as `filter_jit` does). `release` frees the factorizations once the solves
    with them are done (`fit_textured` does, before its analysis); a solve after it raises."""

    def __init__(self, index: list[np.ndarray], factors: list):
        self.index, self.factors = index, factors

    def release(self) -> None:
        """Free the factorizations (gigabytes for a large texture): the solves with them are
        done."""
        self.index, self.factors = None, None

    def solve(self, v: np.ndarray) -> np.ndarray:
        """`N_FF^-1 v` over the factored unknowns of `v` `(..., 3, U)`, zero elsewhere; a
        single factorization solves all channels (and batch entries) at once."""
        if self.factors is None:
            raise RuntimeError("a factored solve after its factorizations were released")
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

    def traced_solve(self, v: Float[Array, "*batch 3 U"]) -> Float[Array, "*batch 3 U"]:
        """`solve` from traced code: a callback to this object (batched under `vmap` into
        one call)."""
        # The vector goes and comes back as bytes: JAX converts a callback's operands and
        # result to the dtypes the thread running it canonicalizes them to, and that thread
        # does not see a `jax.enable_x64` context of the caller's (float64 would arrive as
        # float32).
        dtype = np.dtype(v.dtype)
        host = lambda a: self.solve(
            np.ascontiguousarray(a).view(dtype)[..., 0]).view(np.uint8).reshape(a.shape)
        solved = jax.pure_callback(
            host, jax.ShapeDtypeStruct((*v.shape, dtype.itemsize), jnp.uint8),
            jax.lax.bitcast_convert_type(v, jnp.uint8), vmap_method="expand_dims")
        return jax.lax.bitcast_convert_type(solved, v.dtype)


def factor_problem(problem: TexturedProblem) -> TexturedProblem:
    """The problem with its factored textures' block of the normal matrix factored
    (`HostFactors`) over the unknowns `determined` counts there at the fixed entries, which it
    counts there from then on (`factored_seen`): a solve zeroes the right-hand side of the
    unknowns it does not count, and a factorization that held one of them solved a system
    it no longer fitted (along a direction only its ridge holds: the solve runs off)."""
    couplings, factored = problem.couplings, problem.factored
    mask = np.zeros(problem.size, bool)
    for k in factored:
        b = problem.blocks[k]
        mask[b.offset:b.offset + b.size] = True
    # The moving couplings' entries do not reach the factored block's rows and columns, and
    # as zeros they leave the moving blocks out of the floor of `determined` there.
    normal = tuple(jnp.zeros((problem.channels, problem.blocks[c.row].size * c.width))
                   if entries is None else entries
                   for c, entries in zip(couplings, problem.fixed_entries))
    matrices = sparse_normal(problem, normal)[:problem.channels]
    seen = np.asarray(determined(problem, prior_diagonal(problem, normal)))[:problem.channels]
    index = [np.flatnonzero(mask & s) for s in seen]
    factors = [Factor(m[i][:, i], positions(problem, i)) for m, i in zip(matrices, index)]
    return dataclasses.replace(problem, factors=HostFactors(index, factors),
                               factored_seen=jnp.asarray(seen & mask, problem.start.dtype))


def _solve_factored(problem: TexturedProblem, v: Float[Array, "*batch 3 U"]
                    ) -> Float[Array, "*batch 3 U"]:
    """`N_FF^-1 v` over the factored unknowns (`HostFactors.solve`), zero elsewhere."""
    return problem.factors.traced_solve(v)


def sparse_normal(problem: TexturedProblem, normal) -> list[scipy.sparse.csr_matrix]:
    """The normal matrix `A^T A + lambda L` over the unknowns, one sparse `(U, U)` matrix per
    channel (one matrix three times with grey lights), from its assembled entries
    (`normal`, as `normal_product` applies them): the standard errors' direct solves."""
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
        i, j = prior_edges(problem)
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


class Factor:
    """A sparse LU factorization of a symmetric positive (semi)definite matrix in a
    nested-dissection order (`nested_dissection`, from the unknowns' texel positions):
    SuperLU on the reordered matrix, in its symmetric mode with the pivots on the diagonal
    (a positive definite matrix needs no others): less fill and faster factorizations and
    solves than SuperLU's own minimum-degree order of `A + A^T`. A relative ridge (`RIDGE`)
    on the diagonal keeps a singular matrix (texels read only in a fixed combination)
    factorable: their variances come out near the ridge's bound, not a crash; a
    well-determined variance moves by about its condition number times the ridge."""

    def __init__(self, matrix: scipy.sparse.spmatrix, position: np.ndarray):
        self.order = nested_dissection(matrix, position)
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
# cut covers its own (see `nested_dissection`).
HEAVY_CROSSING = 4.0


def nested_dissection(matrix: scipy.sparse.spmatrix, position: np.ndarray, leaf: int = 16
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
            # the cut, coupled to a wide patch of fine ones): it covers its own (the first
            # half's ends alone fill in several times as much beside a coarse texture).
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


def positions(problem: TexturedProblem, unknowns: np.ndarray) -> np.ndarray:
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
