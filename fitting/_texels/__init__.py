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
specular one) are factored once instead (SuperLU, on the host: `HostFactors`) and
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
