"""Peer: the obvious script. A jitted unstaged Blinn-Phong residual, its `jax.jacfwd`, and
scipy's Levenberg-Marquardt (MINPACK), from the scene's own (neutral) start."""

import sys

import jax
import numpy as np
import scipy.optimize
from common import load, report


residual, theta0, error = load(sys.argv[1])
jacobian = jax.jit(jax.jacfwd(residual))
solution = scipy.optimize.least_squares(
    lambda t: np.asarray(residual(t)), theta0, jac=lambda t: np.asarray(jacobian(t)),
    method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12)
report(error(solution.x), int(solution.nfev))
