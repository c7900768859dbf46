"""What the data determine: undetermined combinations and standard errors from the Jacobian.

At the solution `theta`, with `J = d residual / d theta` (`R x P`), columns are scaled so
colours are in their own units and shininess in relative units (`s * d/ds`, i.e. log s). From the
SVD `J = U S V^T`, a direction `v_i` is undetermined when its standard error
`sigma / S_i` exceeds `threshold` (0.5: a colour uncertain by half its range, or a shininess
uncertain by half itself). `sigma` is the residual's noise level `sqrt(RSS / (R - P))`, floored
at `1e-6` of the target's RMS so noise-free data still tell an exact null space (emission against
ambient in one image) and a near one (a specular colour with no highlight in view) from a
determined parameter. The undetermined directions are rotated to reduced row echelon form so
each names a few parameters (`red.emission[r] + 0.42 red.ambient[r]`). Determined parameters get
standard errors from `sigma^2 (J^T J)^-1` restricted to the determined subspace.
"""

import dataclasses

import numpy as np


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


def _rref(rows: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    a = rows.copy()
    pivot_row = 0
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
    return a[:pivot_row]


def _describe(weights: dict[str, float]) -> str:
    parts = []
    for i, (name, w) in enumerate(weights.items()):
        sign = "-" if w < 0 else ("+" if i else "")
        magnitude = "" if abs(abs(w) - 1) < 1e-9 else f"{abs(w):.4g} "
        parts.append(f"{sign} {magnitude}{name}".strip() if i else f"{sign}{magnitude}{name}")
    return " ".join(parts)


def identify(
    jacobian: np.ndarray,
    rss: float,
    target_rms: float,
    names: list[str],
    scale: np.ndarray,
    *,
    usable: int,
    threshold: float = 0.5,
    noise_floor: float = 1e-6,
) -> Identifiability:
    """Analyse `jacobian` (`R x P`, float64, or its triangular factor: the same singular
    values and right vectors) at the solution.

    **Arguments:**

    - `jacobian`: at the solution, in physical parameter units.
    - `rss`: the residual's sum of squares there.
    - `target_rms`: RMS of the usable target values (sets the noise floor).
    - `names`: the `P` parameter names.
    - `scale`: per-parameter unit: 1 for colours, the value itself for shininess.
    - `usable`: keyword only; the number of residuals that carry data (weight > 0).
    """
    p = jacobian.shape[1]
    dof = max(usable - p, 1)
    sigma = max(float(np.sqrt(rss / dof)), noise_floor * target_rms)
    scaled = jacobian * scale[None, :]
    _, s, vt = np.linalg.svd(scaled, full_matrices=False)
    with np.errstate(divide="ignore"):
        direction_error = np.where(s > 0, sigma / np.maximum(s, 1e-300), np.inf)
    bad = direction_error > threshold
    std_errors = np.sqrt(
        np.sum((vt[~bad] / np.maximum(s[~bad], 1e-300)[:, None]) ** 2 * sigma**2, axis=0)
    ) * scale
    undetermined = []
    if bad.any():
        null = _rref(vt[bad])
        involved = np.zeros(p, bool)
        for row in null:
            keep = np.abs(row) > 1e-6
            involved |= keep
            weights = {names[j]: float(row[j] * scale[j]) for j in np.flatnonzero(keep)}
            undetermined.append(
                {"parameters": list(weights), "combination": weights,
                 "description": _describe(weights)}
            )
        std_errors = np.where(involved, np.nan, std_errors)
    return Identifiability(tuple(names), std_errors, tuple(undetermined), sigma, s)
