"""What the data determine: undetermined combinations and standard errors from the Jacobian.

At the solution `theta`, with `J = d residual / d theta` (`R x P`), columns are scaled so
colours are in their own units and shininess in relative units (`s * d/ds`, i.e. log s; below
s = 1 in absolute ones). From the SVD `J = U S V^T`, a direction `v_i` is undetermined when
its standard error `sigma / S_i` exceeds `threshold` (0.5: a colour uncertain by half its
range, or a shininess uncertain by half itself, or by half a unit below 1). `sigma` is the
residual's noise level `sqrt(RSS / (R - P))`, floored at `1e-6` of the target's RMS so
noise-free data still tell an exact null space (emission against ambient in one image) and
a near one (a specular colour with no highlight in view) from a determined parameter. The
undetermined directions are rotated to reduced row echelon form so each names a few
parameters (`red.emission[r] + 0.42 red.ambient[r]`). Determined parameters get standard
errors from `sigma^2 (J^T J)^-1` restricted to the determined subspace.
"""

import dataclasses
from collections.abc import Sequence

import numpy as np


# A direction is undetermined when its standard error exceeds this (colour units; relative
# for a shininess), with the noise level floored at `NOISE_FLOOR` of the target's RMS.
THRESHOLD = 0.5
NOISE_FLOOR = 1e-6


@dataclasses.dataclass(frozen=True)
class Identifiability:
    """`std_errors[j]` is NaN for a parameter involved in an undetermined combination."""

    names: tuple[str, ...]
    std_errors: np.ndarray
    undetermined: tuple[dict, ...]
    sigma: float
    singular_values: np.ndarray

    def determined(self, name: str) -> bool:
        return bool(np.isfinite(self.std_errors[self.names.index(name)]))


def _rref(rows: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, list[int]]:
    """Reduced row echelon form of `rows`, and the pivot column of each of its rows."""
    a = rows.copy()
    pivot_row, pivots = 0, []
    for col in range(a.shape[1]):
        if pivot_row == a.shape[0]:
            break
        best = pivot_row + int(np.argmax(np.abs(a[pivot_row:, col])))
        if abs(a[best, col]) < tol:
            continue
        a[[pivot_row, best]] = a[[best, pivot_row]]
        a[pivot_row] /= a[pivot_row, col]
        for r in range(a.shape[0]):
            if r != pivot_row:
                a[r] -= a[r, col] * a[pivot_row]
        pivot_row += 1
        pivots.append(col)
    return a[:pivot_row], pivots


def _describe(weights: dict[str, float]) -> str:
    parts = []
    for i, (name, w) in enumerate(weights.items()):
        sign = "-" if w < 0 else ("+" if i else "")
        magnitude = "" if abs(abs(w) - 1) < 1e-9 else f"{abs(w):.4g} "
        parts.append(f"{sign} {magnitude}{name}".strip() if i else f"{sign}{magnitude}{name}")
    return " ".join(parts)


def identify(
    blocks: Sequence[tuple[np.ndarray, np.ndarray]],
    rss: float,
    target_rms: float,
    names: list[str],
    scale: np.ndarray,
    *,
    usable: int,
    threshold: float = THRESHOLD,
    noise_floor: float = NOISE_FLOOR,
) -> Identifiability:
    """Analyse the Jacobian at the solution, given as independent column blocks.

    **Arguments:**

    - `blocks`: `(columns, factor)` pairs that partition the `P` parameters (a parameter in
      none is left undetermined, its standard error NaN): `factor` is the
      Jacobian's block of those columns (float64, in physical units, its rows those the
      columns touch), or its triangular factor (the same singular values and right
      vectors). One block is the whole Jacobian; with the light colours fixed each material
      is its own block, since its parameters move only its own pixels, and the SVD of a
      block-diagonal matrix is its blocks' SVDs.
    - `rss`: the residual's sum of squares there.
    - `target_rms`: RMS of the usable target values (sets the noise floor).
    - `names`: the `P` parameter names.
    - `scale`: per-parameter unit: 1 for colours, the value itself for shininess.
    - `usable`: keyword only; the number of residuals that carry data (weight > 0).
    """
    p = len(names)
    dof = max(usable - p, 1)
    sigma = max(float(np.sqrt(rss / dof)), noise_floor * target_rms)
    std_errors = np.full(p, np.nan)  # NaN for any parameter in no block
    singular_values, null = [], []  # null: (pivot column, row over all P) per combination
    for columns, factor in blocks:
        k = len(columns)
        # A block with fewer rows than columns has k - rows zero singular values as well.
        factor = np.concatenate([factor, np.zeros((max(k - factor.shape[0], 0), k))])
        _, s, vt = np.linalg.svd(factor * scale[columns][None, :], full_matrices=False)
        # A diverged fit's sigma (~1e18) over a singular value near 1e-300 overflows to inf:
        # that direction is undetermined, as a zero singular value's is.
        with np.errstate(divide="ignore", over="ignore"):
            direction_error = np.where(s > 0, sigma / np.maximum(s, 1e-300), np.inf)
        bad = direction_error > threshold
        own = np.sqrt(np.sum(
            (vt[~bad] / np.maximum(s[~bad], 1e-300)[:, None]) ** 2 * sigma**2, axis=0
        )) * scale[columns]
        if bad.any():
            rows, pivots = _rref(vt[bad])
            for row, pivot in zip(rows, pivots):
                whole = np.zeros(p)
                whole[columns] = row
                null.append((int(columns[pivot]), whole))
                own = np.where(np.abs(row) > 1e-6, np.nan, own)
        std_errors[columns] = own
        singular_values.append(s)
    undetermined = []
    for _, row in sorted(null, key=lambda item: item[0]):  # by pivot, as one RREF orders them
        weights = {names[j]: float(row[j] * scale[j]) for j in np.flatnonzero(np.abs(row) > 1e-6)}
        undetermined.append(
            {"parameters": list(weights), "combination": weights,
             "description": _describe(weights)}
        )
    return Identifiability(tuple(names), std_errors, tuple(undetermined), sigma,
                           np.sort(np.concatenate(singular_values))[::-1])
