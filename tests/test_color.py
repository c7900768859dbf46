"""Output transforms (`difflight._color`): sRGB (IEC 61966-2-1), clamp, exposure."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl


def _iec_encode(x):
    """IEC 61966-2-1 forward transfer function, written out in float64."""
    x = float(x)
    return 12.92 * x if x <= 0.0031308 else 1.055 * x ** (1 / 2.4) - 0.055


@pytest.mark.parametrize(
    "linear, encoded",
    [
        (0.0, 0.0),
        (0.0031308, 0.040449936),  # 12.92 * 0.0031308: the end of the linear segment
        (0.001, 0.01292),
        (0.18, 0.4613561295004348),  # 18 % grey
        (0.5, 0.7353569830524495),
        (1.0, 1.0),
    ],
)
def test_srgb_encode_hand_values(linear, encoded):
    """srgb_encode at hand-computed points of the IEC formula."""
    assert float(dl.srgb_encode(linear)) == pytest.approx(encoded, rel=1e-12, abs=1e-15)
    assert _iec_encode(linear) == pytest.approx(encoded, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize(
    "encoded, linear",
    [
        (0.0, 0.0),
        (0.04045, 0.04045 / 12.92),  # 0.0031308049535603713: the end of the linear segment
        (0.7353569830524495, 0.5),
        (0.5, 0.21404114048223255),  # ((0.5 + 0.055) / 1.055) ** 2.4
        (1.0, 1.0),
    ],
)
def test_srgb_decode_hand_values(encoded, linear):
    """srgb_decode at hand-computed points of the inverse IEC formula."""
    assert float(dl.srgb_decode(encoded)) == pytest.approx(linear, rel=1e-12, abs=1e-15)


def test_srgb_encode_matches_the_formula_on_a_grid():
    """The whole curve, both segments, against the scalar IEC formula."""
    x = np.concatenate([np.linspace(0.0, 0.004, 41), np.linspace(0.004, 1.0, 200)])
    expected = np.array([_iec_encode(v) for v in x])
    np.testing.assert_allclose(np.asarray(dl.srgb_encode(x)), expected, rtol=1e-13, atol=1e-16)


def test_srgb_round_trip():
    """decode(encode(x)) = x and encode(decode(y)) = y on [0, 1]."""
    x = np.linspace(0.0, 1.0, 1001)
    np.testing.assert_allclose(np.asarray(dl.srgb_decode(dl.srgb_encode(x))), x,
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(dl.srgb_encode(dl.srgb_decode(x))), x,
                               rtol=1e-12, atol=1e-15)


def test_srgb_is_continuous_and_monotone():
    """The two segments meet at the threshold, and the curve increases."""
    t = 0.0031308
    below, above = dl.srgb_encode(t), dl.srgb_encode(np.nextafter(t, 1.0))
    assert abs(float(above) - float(below)) < 1e-7
    y = np.asarray(dl.srgb_encode(np.linspace(0.0, 1.0, 2001)))
    assert np.all(np.diff(y) > 0)


def test_srgb_clamps_out_of_range():
    """HDR and negative inputs are clamped to [0, 1] before encoding and decoding."""
    x = np.array([-1.0, -1e-9, 1.0 + 1e-9, 4.0])
    # 1.055 * 1 - 0.055 rounds to 1 - 2^-53 in float64, hence the 1e-15 tolerance.
    np.testing.assert_allclose(np.asarray(dl.srgb_encode(x)), [0.0, 0.0, 1.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(np.asarray(dl.srgb_decode(x)), [0.0, 0.0, 1.0, 1.0], atol=1e-15)
    np.testing.assert_array_equal(np.asarray(dl.srgb_encode(x))[:2], 0.0)


def test_clamp_unit():
    """clamp_unit clips to [0, 1] and passes values inside through unchanged."""
    x = np.array([-2.0, 0.0, 0.25, 1.0, 7.5])
    np.testing.assert_array_equal(np.asarray(dl.clamp_unit(x)), [0.0, 0.0, 0.25, 1.0, 1.0])


@pytest.mark.parametrize(
    "stops, factor", [(0.0, 1.0), (1.0, 2.0), (-1.0, 0.5), (3.0, 8.0), (0.5, 2.0**0.5)]
)
def test_exposure_stops(stops, factor):
    """+1 stop doubles the linear radiance, -1 halves it; 0 is the identity."""
    x = np.array([[0.1, 0.2, 0.3], [1.5, 0.0, 2.0]])
    np.testing.assert_allclose(np.asarray(dl.apply_exposure(x, stops)), factor * x, rtol=1e-15)


def test_exposure_is_applied_before_the_clamp():
    """An overexposed pixel saturates only in the encoded image, not in linear space."""
    x = np.array([0.6])
    bright = dl.apply_exposure(x, 1.0)
    assert float(bright[0]) == pytest.approx(1.2)
    assert float(dl.srgb_encode(bright)[0]) == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize("x", [0.0, 0.001, 0.0031308, 0.5, 1.0])
def test_srgb_gradients_are_finite(x):
    """jax.grad and jax.jacfwd of srgb_encode / srgb_decode are finite, also at 0 (where the
    1/2.4 power would have an infinite slope)."""
    for f in (dl.srgb_encode, dl.srgb_decode):
        g = jax.grad(f)(jnp.asarray(x))
        j = jax.jacfwd(f)(jnp.asarray(x))
        assert np.isfinite(g) and np.isfinite(j)


@pytest.mark.parametrize("x", [0.001, 0.002, 0.01, 0.2, 0.7])
def test_srgb_encode_gradient_values(x):
    """The slope is 12.92 on the linear segment and 1.055/2.4 x^(1/2.4 - 1) above it."""
    slope = 12.92 if x <= 0.0031308 else 1.055 / 2.4 * x ** (1 / 2.4 - 1)
    assert float(jax.grad(dl.srgb_encode)(jnp.asarray(x))) == pytest.approx(slope, rel=1e-12)


def test_srgb_in_float32(float32):
    """float32 in, float32 out, within float32 rounding of the float64 curve."""
    x = np.linspace(0.0, 1.0, 257, dtype=np.float32)
    y = dl.srgb_encode(jnp.asarray(x))
    assert y.dtype == jnp.float32
    expected = np.array([_iec_encode(v) for v in x.astype(np.float64)])
    np.testing.assert_allclose(np.asarray(y, np.float64), expected, rtol=1e-6, atol=1e-7)
    assert np.all(np.isfinite(np.asarray(jax.grad(lambda v: dl.srgb_encode(v).sum())(y))))
