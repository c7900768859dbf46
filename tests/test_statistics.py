"""Statistics under noise: the estimates are unbiased and the standard errors are calibrated.

`DRAWS` independent draws of Gaussian noise (sigma = 0.01, seeded numpy) are added to the exact
float64 rendering of the `default` preset at 32x32; each is fitted from the neutral start with
`noise_sigma=0.01`. All fits have the same shapes, so they share one compiled solver.

For every determined parameter `p` (finite reported standard error) and draw `d`,
`z[d, p] = (estimate - truth) / std_error`. Under calibrated standard errors `z ~ N(0, 1)`:

- about 68.27% of the pooled |z| are <= 1 and 95.45% <= 2;
- the mean of z is 0 for each parameter (no bias);
- the mean of z^2 is 1 (this band, about +-0.24, catches standard errors off by ~12%).

Tolerance bands are 3 standard deviations of the statistic. The binomial standard deviation
`sqrt(p (1 - p) / K)` over the K = DRAWS x P pooled values would assume independence, but the
parameters of one draw are strongly correlated (|corr| up to 0.95 between ambient and diffuse),
so each band uses the larger of that and the empirical standard error of the per-draw statistic
over draws (`std / sqrt(DRAWS)`, draws being independent). Per parameter, the bias test is
`|mean z| sqrt(DRAWS) <= 3.5`: two-sided 4.7e-4 each, about 1% for the family of ~20.

The noise is seeded, so the test is deterministic: it cannot flake, it passes or fails for a
given library.
"""

import jax
import numpy as np
import pytest
from helpers import problem

import fitting


DRAWS = 40
SIGMA = 0.01
SIZE = (32, 32)
ONE_SE, TWO_SE = 0.6826894921370859, 0.9544997361036416


def _z_scores():
    scene, exact, _, truth = problem("default", SIZE)
    rng = np.random.default_rng(20261213)
    rows, names = [], None
    for _ in range(DRAWS):
        target = exact[0] + rng.normal(0.0, SIGMA, exact[0].shape)
        result = fitting.fit(scene, [target], noise_sigma=SIGMA, dtype="float64")
        assert result.converged, result.reason
        row, labels = [], []
        for name, fields in sorted(result.std_errors.items()):
            for field, se in sorted(fields.items()):
                estimate = np.atleast_1d(np.asarray(getattr(result.materials[name], field)))
                true = np.atleast_1d(np.asarray(getattr(truth[name], field)))
                se = np.atleast_1d(np.asarray(se, np.float64))
                for k in range(se.size):
                    labels.append(f"{name}.{field}[{k}]")
                    row.append((estimate[k] - true[k]) / se[k])
        names = labels if names is None else names
        assert labels == names
        rows.append(row)
    z = np.array(rows)
    determined = np.all(np.isfinite(z), axis=0)
    return z[:, determined], [n for n, ok in zip(names, determined) if ok]


def _band(per_draw: np.ndarray, p: float | None = None, values_per_draw: int = 1) -> float:
    """3 standard deviations of the pooled mean of a per-draw statistic (see the module):
    the empirical one over draws, or the binomial one for a fraction `p` if larger."""
    cluster = per_draw.std(ddof=1) / np.sqrt(per_draw.size)
    if p is None:
        return 3.0 * cluster
    binomial = np.sqrt(p * (1.0 - p) / (per_draw.size * values_per_draw))
    return 3.0 * max(cluster, binomial)


@pytest.mark.slow
def test_estimates_unbiased_and_standard_errors_calibrated(report_line):
    """Over DRAWS noise draws: 68% / 95% of estimates within 1 / 2 reported standard errors,
    mean z 0 per parameter, mean z^2 1 (bands in the module docstring)."""
    with jax.enable_x64(True):
        z, names = _z_scores()
    draws, params = z.shape
    assert params >= 16, f"only {params} determined parameters: {names}"
    a = np.abs(z)
    within1, within2 = (a <= 1).mean(axis=1), (a <= 2).mean(axis=1)
    band1, band2 = _band(within1, ONE_SE, params), _band(within2, TWO_SE, params)
    mean_sq = (z**2).mean(axis=1)
    band_sq = _band(mean_sq)
    bias = z.mean(axis=0) * np.sqrt(draws)
    report_line(f"[statistics] {draws} draws x {params} parameters: "
                f"within 1 SE {within1.mean():.3f} (expect {ONE_SE:.3f} +- {band1:.3f}), "
                f"within 2 SE {within2.mean():.3f} (expect {TWO_SE:.3f} +- {band2:.3f}), "
                f"mean z^2 {mean_sq.mean():.3f} (1 +- {band_sq:.3f}), "
                f"max |bias| {np.abs(bias).max():.2f} sigma/sqrt(n) (<= 3.5)")
    assert abs(within1.mean() - ONE_SE) <= band1
    assert abs(within2.mean() - TWO_SE) <= band2
    assert abs(mean_sq.mean() - 1.0) <= band_sq
    worst = int(np.argmax(np.abs(bias)))
    assert np.abs(bias).max() <= 3.5, (names[worst], bias[worst])
