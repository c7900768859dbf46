"""The normal matrix `A^T A` from its assembled entries: each coupling's entries summed from
the pixels' tap products (`_entries`), its products (`normal_product`), its diagonal, and the
unknowns a solve determines (`determined`).
"""


import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._cache import Program
from .operator import STENCIL, Coupling, TexturedProblem, _joined, light_bases, shininess_at


__all__ = ["FAINT", "determined", "normal_at", "normal_diagonal", "normal_entries",
    "normal_product"]


# An unknown whose normal-matrix diagonal is below this much of its material's largest is
# not solved for (`determined`): lower, CG cannot reach 1e-12 on such unknowns; higher, the
# texels left at their start bias the shininess.
FAINT = 1e-10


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


def normal_entries(problem: TexturedProblem, bases) -> tuple[Float[Array, "C PK"], ...]:
    """Every coupling's entries at these bases (the fixed ones as staged)."""
    return tuple(_entries(problem, bases, c) if fixed is None else fixed
                 for c, fixed in zip(problem.couplings, problem.fixed_entries))


def normal_product(problem: TexturedProblem, normal, v: Float[Array, "3 U"], only=None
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
        else:  # a row holding every column (`whole`) needs no gather
            values = own[:, None, :] if coupling.whole else own[:, coupling.neighbours]
            part = jnp.sum(entries.reshape(-1, row.size, coupling.width) * values, axis=-1)
        parts[coupling.row] = parts[coupling.row] + part if coupling.row in parts else part
    return _joined(problem, parts)


def normal_diagonal(problem: TexturedProblem, normal) -> Float[Array, "3 U"]:
    """The normal matrix's diagonal (the squared column norms of `A`; zero for an unknown
    no pixel reads, or a fixed one)."""
    return _joined(problem, {c.row: entries[:, c.diagonal] for c, entries in
                             zip(problem.couplings, normal) if c.diagonal is not None})


def determined(problem: TexturedProblem, diagonal: Float[Array, "3 U"]) -> Bool[Array, "3 U"]:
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


@Program
def normal_at(problem: TexturedProblem, y) -> tuple[Float[Array, "_C _PK"], ...]:
    return normal_entries(problem, light_bases(problem, shininess_at(problem, y)))
