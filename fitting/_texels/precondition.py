"""The block-Jacobi preconditioner of the texel solves: each free texture's `TILE x TILE`
texel tiles, their blocks of the normal matrix inverted (`_tile_inverse`).
"""


import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .operator import Block, Coupling, TexturedProblem, Tiles, _joined, _stencil_places
from .prior import _block_edges


__all__ = ["TILE", "TILE_SHIFT"]


# The block-Jacobi preconditioner's tiles: TILE x TILE texels (about half Jacobi's CG steps).
TILE = 4
# Each tile's block is shifted by this much of its own diagonal before it is inverted: a tile
# can be singular where the whole matrix is not (texels seen only in sums, at a UV pole), and
# a tiny shift would amplify those directions past what CG recovers from.
TILE_SHIFT = 1e-3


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
    (no pivoting needed): plain XLA operations (`jnp.linalg.eigh` here hung the compiled
    Levenberg-Marquardt loop on its second call on a CPU)."""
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
