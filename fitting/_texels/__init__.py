"""Fitting textured materials: every texel in closed form, Levenberg-Marquardt over shininess.

Given the shininess values every colour enters the image linearly, a textured one through
its bilinear lookup: a pixel of material `m` shows, per channel,

    fixed + sum_f  L_f(pixel) * sum_t w_t(pixel) x_f[texel_t(pixel)]

over the free (or textured) colour fields `f`, `L_f` the light the field multiplies
(`difflight.incoming_by_field`) and `(texel_t, w_t)` the lookup's taps (`texture_taps`; an
untextured field is one "texel" with weight 1). All unknowns `x` (every texel of every
texture, every constant colour) form one sparse linear least-squares problem, `A x = b`:
each pixel touches at most 4 unknowns per field and channel.

The modules, in the order a fit runs them:

- `operator`: the staged problem's types and `A` itself: lookups, their transpose (splats),
  `A x` and `A^T r`.
- `staging`: `stage_textured`: the unknown blocks, each view's taps and weighted light, and
  the normal matrix's structure, per pair of blocks of one material (a `Coupling`): two
  textures of one shape (or one a whole factor coarser) by a 9-point stencil, applied as
  shifted copies of the texture; any other pair in ELL form. What does not move with the
  shininess (all but a moving lobe's specular) is assembled once here.
- `normal`: the normal matrix `A^T A` from its entries, its products and diagonal.
- `prior`: with `smoothness = lambda > 0`, a Laplacian prior `lambda * sum (x_i - x_j)^2`
  over 4-neighbouring texels (the texture's wrap): it fills texels no pixel sees from their
  neighbours and shrinks the standard errors (then those of the posterior under the prior).
- `precondition`: block-Jacobi over `TILE x TILE` texel tiles for the conjugate gradients.
- `factor`: host-side SuperLU factorizations in a nested-dissection order. Large textures
  whose entries do not move (`FACTOR_TEXELS`) are factored once (`HostFactors`) and
  eliminated exactly: with two pixels per texel the tiles leave CG hundreds of steps.
- `projection`: the inner solve, CG (`fitting._cg`) on the normal equations (on the Schur
  complement of the factored textures), and the projection's Jacobians by the shininess.
- `driver`: the strategy `TexelProjection`, which `fitting._solve.solve` (the driver of
  every fit) runs: Levenberg-Marquardt (optimistix) over the free log-shininess values on
  the projected residual (variable projection, as `fitting._varpro` does for untextured
  materials), made a `ProjectedGaussNewton` so that each point's solves start from the last
  accepted point's unknowns moved along their Jacobian; a point far from it is solved only
  as finely as its distance warrants (`CGSettings.tolerances`).
- `inverse`: the diagonal of `N^-1` for the standard errors, `sigma^2 (A^T A)^-1`. It
  splits the unknowns into fine ones (per material its largest texture and those near its
  size) and coarse ones (constants, much coarser textures) and uses the block inverse: the
  coarse variances from the Schur complement `S = N_CC - N_CF N_FF^-1 N_FC`, the fine ones
  `diag(N_FF^-1)` (probed: texels `PROBE_SPACING` apart share a solve, as the inverse's
  couplings decay with distance) plus the coarse ones carried through `N_FF^-1 N_FC`; and
  `Refine`, CG on the exact `N` preconditioned by that block elimination.
- `analysis`: at the solution, the unknowns refined (and the shininess by a Gauss-Newton
  step), an error bound per unknown, the standard errors with the shininess uncertainty
  carried into the texels (`dx/ds cov(s) dx/ds^T`), and the verdicts. Unknowns no pixel
  sees keep their start values (a prior sets them) and are reported as unobserved.
- `fit`: `fit_textured`, what `fitting.fit` runs for a scene with textures.

**Internal interface.** The names below (each module's `__all__`) are what the tests and the
benchmark use; everything with a leading underscore is private to its module's neighbours.

- Staging: `textured_free`, `stage_textured` (a `TexturedProblem` of `Block`s and
  `Coupling`s), `FACTOR_TEXELS`, `BYTES_PER_TEXEL`.
- The operator at a shininess: `shininess_at`, `light_bases`; `apply` (`A x`),
  `apply_transpose` (`A^T r`).
- The normal matrix: `normal_entries` / `normal_at` (its assembled entries),
  `normal_product` (`A^T A v` from them), `normal_diagonal`, `determined` (the unknowns a
  solve determines), `sparse_normal` (as SciPy matrices); the prior's `laplacian`,
  `prior_rows`, `prior_edges`, `prior_diagonal`.
- Solves: `solve` (`(A^T A + lambda L)^+ rhs`), `project`, `linearized` (with its JVP),
  `CGSettings`; host factorizations `Factor`, `HostFactors`, `nested_dissection`,
  `positions`.
- The outer solve: `best_start`, `material_losses`, `TexelProjection`,
  `ProjectedGaussNewton`, `newton_finished`, `textured_start`, `solve_textured` (a
  `TexelSolve`).
- The analysis: `inverse_diagonal`, `symmetric_inverse`, `reach` (`inverse`),
  `analyse_textured`;
  `fit_textured`.
"""

from . import staging  # noqa: E402 (the module, for its programs)
from .analysis import analyse_textured as analyse_textured
from .driver import (
    ProjectedGaussNewton as ProjectedGaussNewton,
    TexelProjection as TexelProjection,
    TexelSolve as TexelSolve,
    best_start as best_start,
    material_losses as material_losses,
    newton_finished as newton_finished,
    solve_textured as solve_textured,
    textured_start as textured_start,
)
from .factor import (
    Factor as Factor,
    HostFactors as HostFactors,
    nested_dissection as nested_dissection,
    positions as positions,
    sparse_normal as sparse_normal,
)
from .fit import fit_textured as fit_textured
from .inverse import (
    COARSE_LIMIT as COARSE_LIMIT,
    REACH_MARGIN as REACH_MARGIN,
    inverse_diagonal as inverse_diagonal,
    reach as reach,
    symmetric_inverse as symmetric_inverse,
)
from .normal import (
    determined as determined,
    normal_at as normal_at,
    normal_diagonal as normal_diagonal,
    normal_entries as normal_entries,
    normal_product as normal_product,
)
from .operator import (
    Block as Block,
    TexturedProblem as TexturedProblem,
    apply as apply,
    apply_transpose as apply_transpose,
    light_bases as light_bases,
    shininess_at as shininess_at,
)
from .prior import (
    laplacian as laplacian,
    prior_diagonal as prior_diagonal,
    prior_edges as prior_edges,
    prior_rows as prior_rows,
)
from .projection import (
    CGSettings as CGSettings,
    linearized as linearized,
    project as project,
    solve as solve,
)
from .staging import (
    BYTES_PER_TEXEL as BYTES_PER_TEXEL,
    FACTOR_TEXELS as FACTOR_TEXELS,
    stage_textured as stage_textured,
    textured_free as textured_free,
)


# The programs a textured fit keeps on disk (`fitting._cache.Program`) besides the driver's:
# staging's, the start grid and the analysis's normal matrix.
PROGRAMS = (staging._texture_taps, staging._view_arrays, staging._still_arrays, best_start,
            normal_at)
