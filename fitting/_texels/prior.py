"""The smoothness prior `lambda * sum (x_i - x_j)^2` over 4-neighbouring texels: its edges,
its Laplacian's products, its diagonal and its rows of the residual.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .normal import normal_diagonal
from .operator import Block, TexturedProblem, _joined


__all__ = ["laplacian", "prior_diagonal", "prior_edges", "prior_rows"]


def prior_edges(problem: TexturedProblem) -> tuple[np.ndarray, np.ndarray]:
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
    pairs as index arrays would be constants of the compiled program, which XLA folds (for
    seconds at a large texture)."""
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


def laplacian(problem: TexturedProblem, v: Float[Array, "3 U"]) -> Float[Array, "3 U"]:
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


def prior_diagonal(problem: TexturedProblem, normal) -> Float[Array, "3 U"]:
    """The diagonal of `A^T A + lambda L`."""
    diagonal = normal_diagonal(problem, normal)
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


def prior_rows(problem: TexturedProblem, x: Float[Array, "3 U"]) -> Float[Array, " E"]:
    """The smoothness prior's rows of the residual, `sqrt(lambda) (x_i - x_j)`."""
    rows = [d.reshape(3, -1) for _, b in _prior_blocks(problem) for d in _edge_differences(
        b, x[:, b.offset:b.offset + b.size].reshape(3, *b.shape))]
    return (math.sqrt(problem.smoothness) * jnp.concatenate(rows, axis=1)).reshape(-1)
