"""The texel standard errors: the diagonal of the inverse normal matrix by probing and exact
elimination of the coarse unknowns (`inverse_diagonal`), and `analyse_textured`.
"""


import jax.numpy as jnp
import numpy as np
import scipy.linalg.lapack
import scipy.ndimage
import scipy.sparse
import scipy.sparse.linalg

from .._identify import NOISE_FLOOR, THRESHOLD
from .factor import RIDGE, Factor, positions, sparse_normal
from .normal import determined, normal_at, normal_diagonal
from .operator import Block, TexturedProblem
from .prior import prior_diagonal


__all__ = ["COARSE_LIMIT", "COARSE_RATIO", "PROBE_SPACING", "REACH_MARGIN", "RIDGE_SHARE",
    "analyse_textured", "inverse_diagonal", "reach", "symmetric_inverse"]


# Texels this far apart in both directions share one probing solve of the standard errors.
PROBE_SPACING = 8
# A material's textures with at most 1/COARSE_RATIO of the texels of its largest free one
# are coarse (with the constants): eliminated exactly in the standard errors, while there are
# at most COARSE_LIMIT coarse unknowns in all (a dense Schur complement of that size).
COARSE_RATIO = 16
COARSE_LIMIT = 4096

# A coarse unknown's column solved through the fine texels is kept this many texels beyond
# the texels its column couples to: the fine inverse's couplings decay within it.
REACH_MARGIN = 4
# An unknown whose variance is above this share of the ridge's bound (`factor.RIDGE`) is held
# by the ridge, not the targets: undetermined.
RIDGE_SHARE = 1e-2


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
    unknowns (constants, coarse textures) are eliminated exactly (`inverse_diagonal`),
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


def reach(textures: list[Block], support: np.ndarray) -> np.ndarray:
    """The unknowns `support` (sorted indices) and those within `REACH_MARGIN` texels of them
    in each of these texture blocks (across the edge where it repeats), sorted. A maximum
    filter over the box the support spans, not the whole texture (one per coarse unknown)."""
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


def _color(reaches: list[np.ndarray], size: int) -> list[list[int]]:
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


def symmetric_inverse(matrix: np.ndarray) -> np.ndarray:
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


def inverse_diagonal(problem: TexturedProblem, normal, spacing: int = PROBE_SPACING
                     ) -> np.ndarray:
    """The diagonal of `N^-1`, `N = A^T A + lambda L` over the free unknowns it determines,
    per channel `(3, U)` (zero elsewhere), `normal` its entries (`normal_at`). With the
    fine unknowns `F` (`_fine_blocks`) and the coarse ones `C`,

        (N^-1)_FF = N_FF^-1 + Y S^-1 Y^T,   (N^-1)_CC = S^-1,
        Y = N_FF^-1 N_FC,   S = N_CC - N_FC^T Y,

    with `N_FF` factored (`Factor`): `diag(N_FF^-1)` is probed (texels `spacing` apart
    share a solve, whose entries at them are the diagonal plus inverse couplings `spacing`
    or more texels away, which decay within a few texels), and `Y` is solved column by
    column, coarse unknowns whose columns' reaches (the texels their column couples to,
    widened by `REACH_MARGIN`) are disjoint sharing a solve. Probing the whole `N` at once
    would count the couplings through a coarse texture (a fine texel's variance shares the
    coarse texel's over its whole footprint, several spacings wide) as part of the
    diagonal, much too high."""
    free = np.asarray(problem.free_mask[0]) > 0
    seen = np.asarray(determined(problem, prior_diagonal(problem, normal)))
    fine_blocks = _fine_blocks(problem)
    fine = np.zeros(problem.size, bool)
    for k in fine_blocks:
        b = problem.blocks[k]
        fine[b.offset:b.offset + b.size] = True
    fine &= free
    coarse = np.flatnonzero(free & ~fine & seen.any(axis=0))
    matrices = sparse_normal(problem, normal)
    probes = _probes(problem, fine_blocks, spacing)
    groups, reaches = [], []
    if coarse.size:
        # The coarse unknowns' reaches among the fine texels (in any channel), coloured.
        pattern = sum(abs(m[:, coarse]) for m in matrices).tocsc()
        textures = [problem.blocks[k] for k in fine_blocks]
        for k in range(coarse.size):
            support = np.sort(pattern.indices[pattern.indptr[k]:pattern.indptr[k + 1]])
            reaches.append(reach(textures, support[fine[support]]))
        groups = _color(reaches, problem.size)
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
            factor = Factor(fine_rows[:, f], positions(problem, f))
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
        inverse = symmetric_inverse(schur)
        out[c, coarse[keep]] = np.diag(inverse)
        out[c, f] += _quadratic_diagonal(y_c.tocsr()[:, keep], inverse)
    return np.where(seen, out, 0.0)


def analyse_textured(problem: TexturedProblem, x, y, residual, jacobians, *,
                     spacing: int = PROBE_SPACING):
    """`(observed, std_errors, shininess_std_errors, undetermined, shininess_undetermined)`
    at a solution (`jacobians` there, as `solve_textured` returns them): per channel and
    unknown `(3, U)` whether a usable pixel reads it (free ones only, `determined`), its standard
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
    normal = normal_at(problem, jnp.asarray(y))
    observed = np.asarray(determined(problem, normal_diagonal(problem, normal)))
    residual = np.asarray(residual)
    data_rows = sum(v.target.size for v in problem.views)
    usable = np.concatenate([np.asarray(v.sqrt_weight).reshape(-1) > 0 for v in problem.views])
    targets = np.concatenate([np.asarray(v.target).reshape(-1) for v in problem.views])
    unknowns = int(observed.sum()) + len(problem.shininess_free)
    sigma2 = float(np.sum(residual[:data_rows] ** 2)) / max(int(usable.sum()) - unknowns, 1)
    floored = max(sigma2, (NOISE_FLOOR * float(np.sqrt(np.mean(targets[usable] ** 2)))) ** 2)
    inverse = inverse_diagonal(problem, normal, spacing)
    held = inverse * RIDGE * np.asarray(prior_diagonal(problem, normal)) > RIDGE_SHARE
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
