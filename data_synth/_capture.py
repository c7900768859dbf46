"""The capture model: what a camera does to rendered radiance (exposure, noise, clip, bits)."""

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from jaxtyping import ArrayLike, Float

import difflight as dl


_BITS = (None, 8, 16)


@dataclasses.dataclass(frozen=True)
class Capture:
    """How a target image is "photographed" from the noise-free rendering.

    `apply` runs these steps, in this order, on linear radiance `x`:

    1. exposure: `x = exposure * x`;
    2. shot noise (when `photons` is set): `x = Poisson(photons * x) / photons`, so the variance
        is `x / photons` and a white pixel (`x = 1`) collects `photons` photons on average;
    3. read noise (when `noise_sigma > 0`): `x = x + Normal(0, noise_sigma)`, independent per
        channel;
    4. clip to [0, 1] (when `clip` or `bits`);
    5. quantize (when `bits`): sRGB-encode, round to `2**bits - 1` levels as an 8/16-bit file
        does, and decode back to linear.

    The default `Capture()` changes nothing: the target is the rendering itself, in float32.

    **Arguments:**

    - `noise_sigma`: standard deviation of the Gaussian read noise, linear units, `>= 0`.
    - `photons`: photon count at white (`> 0`) for Poisson shot noise, or `None` for none.
    - `exposure`: linear multiplier applied before any noise, `> 0`.
    - `clip`: clip to [0, 1] as an LDR sensor does (implied by `bits`).
    - `bits`: `8` or `16` to quantize the target in sRGB, or `None` to keep float.

    **Raises:**

    `ValueError` naming the field for a value out of range.
    """

    noise_sigma: float = 0.0
    photons: float | None = None
    exposure: float = 1.0
    clip: bool = False
    bits: int | None = None

    def __post_init__(self):
        if not (math.isfinite(self.noise_sigma) and self.noise_sigma >= 0):
            raise ValueError(f"`Capture(noise_sigma=...)` must be >= 0, got {self.noise_sigma}.")
        if self.photons is not None and not (math.isfinite(self.photons) and self.photons > 0):
            raise ValueError(f"`Capture(photons=...)` must be > 0 or None, got {self.photons}.")
        if not (math.isfinite(self.exposure) and self.exposure > 0):
            raise ValueError(f"`Capture(exposure=...)` must be > 0, got {self.exposure}.")
        if self.bits not in _BITS:
            raise ValueError(f"`Capture(bits=...)` must be None, 8 or 16, got {self.bits!r}.")

    @property
    def clipped(self) -> bool:
        """Whether targets are clipped to [0, 1] (`clip`, or any quantization)."""
        return self.clip or self.bits is not None

    @property
    def noise_free(self) -> bool:
        """Whether `apply` returns the rendering unchanged (up to the cast to float32)."""
        return (
            self.noise_sigma == 0
            and self.photons is None
            and self.exposure == 1.0
            and not self.clipped
        )

    def to_dict(self) -> dict:
        """The settings as a JSON object (`clip_level` is 1.0 when clipped, else `None`)."""
        return {
            **dataclasses.asdict(self),
            "clipped": self.clipped,
            "clip_level": 1.0 if self.clipped else None,
        }

    def apply(self, image: Float[ArrayLike, "..."], *, seed: int | Sequence[int]) -> np.ndarray:
        """Capture one image: exposure, shot noise, read noise, clip, quantize (see the class).

        **Arguments:**

        - `image`: linear radiance of any shape (usually `(H, W, 3)`), numpy or JAX.
        - `seed`: seed of `np.random.default_rng` (an int, or a sequence of ints such as
            `(seed, view_index)`). The same seed gives the same bytes. Keyword only argument.

        **Returns:**

        A float32 numpy array of the same shape, linear.
        """
        x = np.asarray(image, np.float64)
        if self.noise_free:
            return np.ascontiguousarray(np.asarray(image, np.float32))
        # One generator per call, never the global one: the noise depends on `seed` alone.
        rng = np.random.default_rng(seed)
        x = x * self.exposure
        if self.photons is not None:
            # Radiance is never negative, but max() keeps Poisson's rate valid anyway.
            x = rng.poisson(self.photons * np.maximum(x, 0.0)) / self.photons
        if self.noise_sigma > 0:
            x = x + rng.normal(0.0, self.noise_sigma, x.shape)
        if self.clipped:
            x = np.clip(x, 0.0, 1.0)
        x = x.astype(np.float32)
        if self.bits is not None:
            x = quantize_srgb(x, bits=self.bits)
        return np.ascontiguousarray(x)


def quantize_srgb(linear: Float[ArrayLike, "..."], *, bits: int) -> np.ndarray:
    """Round linear values to the levels of an sRGB-encoded `bits`-bit file, back in linear.

    The same arithmetic as `difflight.write_image` followed by `difflight.read_image`: encode
    with `difflight.srgb_encode` (clamping to [0, 1]), `round(v * (2**bits - 1))`, decode with
    `difflight.srgb_decode`. All in float32, so the result does not depend on JAX's x64 mode.

    **Arguments:**

    - `linear`: linear values of any shape.
    - `bits`: `8` or `16`. Keyword only argument.

    **Returns:**

    A float32 numpy array of the same shape; its encoded values lie within `0.5 / (2**bits - 1)`
    of the encoded input's.
    """
    if bits not in (8, 16):
        raise ValueError(f"`quantize_srgb(bits=...)` must be 8 or 16, got {bits!r}.")
    top = 2**bits - 1
    encoded = np.asarray(dl.srgb_encode(np.asarray(linear, np.float32)), np.float32)
    levels = np.rint(np.clip(encoded, 0.0, 1.0) * np.float32(top))
    return np.asarray(dl.srgb_decode((levels / np.float32(top)).astype(np.float32)), np.float32)
