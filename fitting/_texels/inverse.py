"""The diagonal of the inverse normal matrix, by probing and exact elimination of the coarse
unknowns (`inverse_diagonal`), and solves with the exact normal matrix preconditioned by the
same elimination (`Refine`): what the texel standard errors and the solution's refinement
(`analysis`) are made of.
"""


import dataclasses

import numpy as np
import scipy.linalg.lapack
import scipy.ndimage
import scipy.sparse
import scipy.sparse.linalg

from .factor import RIDGE, Factor, positions, sparse_normal
from .normal import determined
from .operator import Block, TexturedProblem
from .prior import prior_diagonal


__all__ = ["COARSE_LIMIT", "COARSE_RATIO", "DEFINITE_SLACK", "EXACT_LIMIT", "PROBE_AGREEMENT",
    "PROBE_SPACING", "REACH_MARGIN", "REFINE_STEPS", "REFINE_TOLERANCE", "Refine",
    "coarse_textures", "fine_blocks", "inverse_diagonal", "reach", "symmetric_inverse"]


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
# A Schur complement with an eigenvalue below -DEFINITE_SLACK of its largest diagonal entry
# is indefinite beyond rounding: its columns' reaches were too short.
DEFINITE_SLACK = 1e-10
# An unknown whose variance is above this share of the ridge's bound (`factor.RIDGE`) is held
# by the ridge, not the targets: undetermined. Its solve is as near the ridge as its
# rounding: above 1e-5, texels along a repeat seam came out up to 277% off on exact targets
# Probed variances whose two probings differ by more than this share, or at or below zero,
# are solved for exactly, at most EXACT_LIMIT of them per channel.
PROBE_AGREEMENT = 0.5
EXACT_LIMIT = 256
# An unknown its solution's last refinement still moves by more than this share of its value
# (at least `SCALE_FLOOR` of its block's largest, for one near zero) is as unsettled as
# The refinement's CG (`Refine`) stops after this many steps or once the residual's energy
# `r^T M^-1 r` is down by this factor's square.
REFINE_STEPS = 60
REFINE_TOLERANCE = 1e-12
# How far the unknowns are moved off (times their scale) to find those the targets do not
# pin (`analyse_textured`): an unknown with a share `s` in a singular direction moves by


def coarse_textures(problem: TexturedProblem) -> tuple[int, ...]:
    """The free textures with at most 1/`COARSE_RATIO` of the texels of their material's
    largest free texture."""
    textures = [k for k, b in enumerate(problem.blocks) if b.free and b.shape is not None]
    largest = {}
    for k in textures:
        b = problem.blocks[k]
        largest[b.material] = max(largest.get(b.material, 0), b.size)
    return tuple(k for k in textures
                 if problem.blocks[k].size * COARSE_RATIO <= largest[problem.blocks[k].material])


def fine_blocks(problem: TexturedProblem) -> tuple[int, ...]:
    """The free textures whose diagonal is probed: all but the coarse ones. The other free
    unknowns (constants, coarse textures) are eliminated exactly (`inverse_diagonal`),
    unless they are more than `COARSE_LIMIT`: then the coarse textures are probed too (and
    their couplings through the coarse texels count in the probed diagonal)."""
    coarse = coarse_textures(problem)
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


def _unit_diagonal(factor, size: int, index: np.ndarray, batch: int = 16) -> np.ndarray:
    """The entries `(M^-1)_ii` at `index` of `factor`'s `(size, size)` matrix `M`, by
    solves of unit vectors, `batch` at a time."""
    out = np.empty(index.size)
    for start in range(0, index.size, batch):
        part = index[start:start + batch]
        units = np.zeros((size, part.size))
        units[part, np.arange(part.size)] = 1.0
        out[start:start + part.size] = factor.solve(units)[part, np.arange(part.size)]
    return out


def _equal(a: scipy.sparse.csr_matrix, b: scipy.sparse.csr_matrix) -> bool:
    """Whether two sparse matrices in canonical CSR form (sorted, summed) are equal."""
    return (np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)
            and np.array_equal(a.data, b.data))


def reach(textures: list[Block], support: np.ndarray, margin: int = REACH_MARGIN) -> np.ndarray:
    """The unknowns `support` (sorted indices) and those within `margin` texels of them in
    each of these texture blocks (across the edge where it repeats), sorted. A maximum
    filter over the box the support spans, not the whole texture (one per coarse unknown)."""
    out = [support]
    for b in textures:
        low, high = np.searchsorted(support, [b.offset, b.offset + b.size])
        if low == high:
            continue
        h, w = b.shape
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


def inverse_diagonal(problem: TexturedProblem, normal, spacing: int = PROBE_SPACING):
    """The diagonal of `N^-1`, `N = A^T A + lambda L` over the free unknowns it determines,
    per channel `(3, U)` (zero elsewhere), `normal` its entries (`normal_at`). With the
    fine unknowns `F` (`fine_blocks`) and the coarse ones `C`,

        (N^-1)_FF = N_FF^-1 + Y S^-1 Y^T,   (N^-1)_CC = S^-1,
        Y = N_FF^-1 N_FC,   S = N_CC - N_FC^T Y,

    with `N_FF` factored (`Factor`): `diag(N_FF^-1)` is probed (texels `spacing` apart
    share a solve, whose entries at them are the diagonal plus inverse couplings `spacing`
    or more texels away, which decay within a few texels), and `Y` is solved column by
    column, coarse unknowns whose columns' reaches (the texels their column couples to,
    widened by `REACH_MARGIN`) are disjoint sharing a solve. Probing the whole `N` at once
    would count the couplings through a coarse texture (a fine texel's variance shares the
    coarse texel's over its whole footprint, several spacings wide) as part of the
    diagonal, much too high.

    **Returns:** the diagonal `(3, U)` and a `Refine` of `N^-1` over the same unknowns,
    preconditioned by the same factorization and Schur complement."""
    free = np.asarray(problem.free_mask[0]) > 0
    seen = np.asarray(determined(problem, prior_diagonal(problem, normal)))
    probed = fine_blocks(problem)
    fine = np.zeros(problem.size, bool)
    for k in probed:
        b = problem.blocks[k]
        fine[b.offset:b.offset + b.size] = True
    fine &= free
    coarse = np.flatnonzero(free & ~fine & seen.any(axis=0))
    matrices = sparse_normal(problem, normal)
    probes = _probes(problem, probed, spacing)
    columns = _CoarseColumns(problem, probed, fine, coarse, matrices)
    out = np.zeros((3, problem.size))
    preconditioners, unknowns = [], []
    for c, matrix in enumerate(matrices):
        # A channel whose matrix (and observed unknowns) another's equals (grey lights)
        # shares its factorization and solves.
        twin = next((d for d in range(c) if np.array_equal(seen[c], seen[d])
                     and _equal(matrix, matrices[d])), None)
        if twin is not None:
            out[c] = out[twin]
            preconditioners.append(preconditioners[twin])
            unknowns.append(unknowns[twin])
            continue
        f = np.flatnonzero(fine & seen[c])
        keep = seen[c, coarse]
        fine_rows = matrix[f]
        n_fc = fine_rows[:, coarse].tocsc()
        factor = Factor(fine_rows[:, f], positions(problem, f)) if f.size else None
        if factor is not None and len(probes):
            lattice = probes[:, f].T
            out[c, f] = np.sum(_solved(factor, lattice) * lattice, axis=1)
            # A probe's far couplings can outweigh the diagonal it sums them with (along
            # the seam a repeat wrap joins, where the inverse's couplings decay slowly):
            # the same probes with random signs sum them with other signs, and a variance
            # the two do not agree on within `PROBE_AGREEMENT` (or at or below zero) is
            # solved for on its own, up to `EXACT_LIMIT` of them; beyond, it is unknown
            # (undetermined).
            signs = np.random.default_rng(c).choice([-1.0, 1.0], size=(f.size, 1))
            signed = np.sum(_solved(factor, lattice * signs) * lattice * signs, axis=1)
            wrong = np.flatnonzero((np.minimum(out[c, f], signed) <= 0)
                                   | (np.abs(out[c, f] - signed)
                                      > PROBE_AGREEMENT * np.abs(out[c, f])))
            out[c, f[wrong[EXACT_LIMIT:]]] = np.inf
            out[c, f[wrong[:EXACT_LIMIT]]] = _unit_diagonal(factor, f.size,
                                                         wrong[:EXACT_LIMIT])
        inverse = np.zeros((0, 0))
        if keep.any():
            y_c, inverse = columns.schur_inverse(matrix, f, factor, n_fc, keep)
            out[c, coarse[keep]] = np.diag(inverse)
            out[c, f] += _quadratic_diagonal(y_c.tocsr()[:, keep], inverse)
        preconditioners.append(_block_elimination(problem.size, f, factor, coarse[keep],
                                                  n_fc[:, keep].tocsr(), inverse))
        unknowns.append(np.sort(np.concatenate([f, coarse[keep]])))
    out = np.where(seen, out, 0.0)
    return out, Refine(tuple(preconditioners), tuple(unknowns))


class _CoarseColumns:
    """The coarse unknowns' columns `Y = N_FF^-1 N_FC` kept within their reaches, and the
    Schur complement's inverse from them (`schur_inverse`), per channel."""

    def __init__(self, problem: TexturedProblem, fine_blocks, fine: np.ndarray,
                 coarse: np.ndarray, matrices):
        self.size, self.fine, self.coarse = problem.size, fine, coarse
        self.textures = [problem.blocks[k] for k in fine_blocks]
        # Each coarse unknown's support among the fine texels (in any channel).
        pattern = sum(abs(m[:, coarse]) for m in matrices).tocsc()
        self.supports = []
        for k in range(coarse.size):
            support = np.sort(pattern.indices[pattern.indptr[k]:pattern.indptr[k + 1]])
            self.supports.append(support[fine[support]])
        self.layouts = {}

    def _layout(self, margin: int):
        """Per coarse unknown its reach at this margin, and the groups (disjoint reaches)
        that share a solve."""
        if margin not in self.layouts:
            reaches = [reach(self.textures, support, margin) for support in self.supports]
            self.layouts[margin] = reaches, _color(reaches, self.size)
        return self.layouts[margin]

    def schur_inverse(self, matrix, f: np.ndarray, factor, n_fc, keep: np.ndarray):
        """`(Y, S^-1)` for one channel: `Y` `(F, C)` sparse and `S^-1` over the coarse
        unknowns `keep`. The reach's margin doubles (from `REACH_MARGIN`) while the Schur
        complement the truncated columns give is indefinite beyond rounding: along the seam
        a repeat wrap joins, the couplings of `N_FF^-1` decay over more texels."""
        place = np.full(self.size, -1)
        place[f] = np.arange(f.size)
        widest = max((max(b.shape) for b in self.textures), default=0)
        margin = REACH_MARGIN
        while True:
            reaches, groups = self._layout(margin)
            y_c = scipy.sparse.csc_matrix((f.size, self.coarse.size))
            if factor is not None and groups:
                group_of = np.zeros(self.coarse.size, np.int64)
                for g, group in enumerate(groups):
                    group_of[group] = g
                column_of = np.repeat(np.arange(self.coarse.size), [r.size for r in reaches])
                row_of = np.concatenate(reaches)
                solved = _solved(factor, np.stack(
                    [np.asarray(n_fc[:, group].sum(axis=1)).ravel() for group in groups],
                    axis=1))
                inside = place[row_of] >= 0
                rows = place[row_of[inside]]
                y_c = scipy.sparse.csc_matrix(
                    (solved[rows, group_of[column_of[inside]]], (rows, column_of[inside])),
                    (f.size, self.coarse.size))
            widths = np.array([r.size for r in reaches])[keep]
            schur, definite = _schur(matrix, self.coarse[keep], n_fc[:, keep], y_c[:, keep],
                                     widths)
            if definite or margin >= widest:
                return y_c, symmetric_inverse(schur)
            margin *= 2


def _schur(matrix, coarse: np.ndarray, n_fc, y_c, widths: np.ndarray):
    """The Schur complement `S = N_CC - N_FC^T Y` over these coarse unknowns (plus the
    ridge, below), and whether it is positive definite beyond rounding. Entry `(i, j)`
    is `N_ij - N_Fi . Y_j` from the column of the two with the wider reach (`widths`): the
    one truncated less (a constant's column spans every texel, a texel's a few)."""
    raw = matrix[coarse][:, coarse].toarray() - (n_fc.T @ y_c).toarray()
    wider = widths[None, :] > widths[:, None]
    schur = np.where(wider, raw, np.where(wider.T, raw.T, 0.5 * (raw + raw.T)))
    # The ridge the fine factorization holds, on the coarse unknowns too: the Schur
    # complement of `N + RIDGE diag(N)`, so every variance has the bound `RIDGE_SHARE`
    # compares against (a coarse unknown the fine texels make up for, an ambient colour,
    # then shows at it instead of being dropped by `pinv`).
    schur[np.diag_indices_from(schur)] += RIDGE * matrix.diagonal()[coarse]
    # No eigenvalue below `-DEFINITE_SLACK` of the largest diagonal entry: Cholesky of
    # `S` with that added to its diagonal holds.
    slack = DEFINITE_SLACK * np.max(np.diag(schur), initial=0.0)
    info = scipy.linalg.lapack.dpotrf(schur + slack * np.eye(len(schur)), lower=True)[1]
    return schur, info == 0


def _block_elimination(size: int, fine: np.ndarray, factor, coarse: np.ndarray, n_fc,
                       inverse):
    """`v -> M^-1 v` over one channel's fine and coarse unknowns (zero elsewhere), `M` the
    normal matrix as the standard errors approximate it: block elimination, `t = N_FF^-1
    v_F`, `x_C = S^-1 (v_C - N_FC^T t)`, `x_F = t - N_FF^-1 N_FC x_C`, with the
    factorization's ridge and the Schur complement from `Y` kept within its reach. `M` is
    symmetric positive definite (a block `L D L^T` with the Schur block replaced)."""

    def solve(v):
        t = factor.solve(v[fine][:, None])[:, 0] if fine.size else np.zeros(0)
        out = np.zeros(size)
        if coarse.size:
            out[coarse] = inverse @ (v[coarse] - n_fc.T @ t)
            if fine.size:
                t = t - factor.solve((n_fc @ out[coarse])[:, None])[:, 0]
        out[fine] = t
        return out

    return solve


@dataclasses.dataclass(frozen=True)
class Refine:
    """`N^-1 v` per channel by conjugate gradients on the exact normal matrix `N`,
    preconditioned by the standard errors' approximation `M` (`_block_elimination`): the
    Schur complement's reach and the factorization's ridge make `M^-1` alone leave errors
    far above rounding along the seam a repeat wrap joins (there, repeated `x += M^-1 (v -
    N x)` diverges). `M^-1 N - I` is small but for a rank up to the coarse unknowns', so
    CG settles in a few dozen steps."""

    preconditioners: tuple
    unknowns: tuple[np.ndarray, ...]

    def __call__(self, matrices, rhs: np.ndarray, steps: int = REFINE_STEPS):
        """`(x, energy)`: `x ~ N^-1 rhs` `(3, U)` for the channels' matrices `N`, and per
        channel `r^T M^-1 r` at it (`r = rhs - N x`), after at most `steps` CG steps
        (none: `x = 0`, the energy `rhs^T M^-1 rhs`)."""
        x = np.zeros_like(rhs)
        energy = np.zeros(len(rhs))
        for c, (matrix, apply, index) in enumerate(zip(matrices, self.preconditioners,
                                                       self.unknowns)):
            r = np.zeros(rhs.shape[1])
            r[index] = rhs[c, index]
            z = apply(r)
            p, rz = z, float(r @ z)
            start = best = rz
            current = np.zeros(rhs.shape[1])
            for _ in range(steps):
                if not rz > REFINE_TOLERANCE ** 2 * start:
                    break
                q = np.zeros_like(r)
                q[index] = (matrix @ p)[index]
                curvature = float(p @ q)
                if not curvature > 0:  # down to rounding
                    break
                alpha = rz / curvature
                current += alpha * p
                r -= alpha * q
                z = apply(r)
                rz, previous = float(r @ z), rz
                if not rz >= 0:
                    break
                # Near rounding the residual's energy rises again: the lowest one's iterate.
                if rz < best:
                    best, x[c] = rz, current
                p = z + (rz / previous) * p
            energy[c] = best
        return x, energy
