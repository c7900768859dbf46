"""GL light sources. Every light answers the same call, so shading never branches on type."""

import abc
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._custom_types import float_array, values_repr
from ._errors import InputError
from ._safe import safe_norm, safe_normalize, safe_pow, safe_reciprocal


_WHITE = (1.0, 1.0, 1.0)
_BLACK = (0.0, 0.0, 0.0)


def _concrete(x) -> np.ndarray | None:
    return None if isinstance(x, jax.core.Tracer) else np.asarray(x)


def _check_vector(value, name: str, *, nonzero: bool = False):
    v = _concrete(value)
    if jnp.shape(value) != (3,):
        raise ValueError(f"`{name}` must have shape (3,), got {jnp.shape(value)}.")
    if v is not None:
        if not np.all(np.isfinite(v)):
            raise InputError(f"light {name} must be finite, got {v.tolist()}")
        if nonzero and not np.any(v != 0):
            raise InputError(f"light {name} must be a non-zero vector, got {v.tolist()}")


def _check_attenuation(value):
    _check_vector(value, "attenuation")
    k = _concrete(value)
    if k is not None and (np.any(k < 0) or not np.any(k > 0)):
        raise InputError(
            f"light attenuation [k0, k1, k2] must be >= 0 and not all zero, got {k.tolist()}"
        )


def _check_colors(light):
    for name in ("ambient", "diffuse", "specular"):
        _check_vector(getattr(light, name), name)
        value = _concrete(getattr(light, name))
        if value is not None and np.any(value < 0):
            raise InputError(f"light {name} must be >= 0, got {value.tolist()}")


class AbstractLight(eqx.Module):
    """A GL light: its three colours and the geometry of what reaches a point.

    `ambient`, `diffuse` and `specular` are linear RGB `(3,)` colours.
    """

    ambient: eqx.AbstractVar[Float[Array, "3"]]
    diffuse: eqx.AbstractVar[Float[Array, "3"]]
    specular: eqx.AbstractVar[Float[Array, "3"]]

    def __repr__(self) -> str:
        return values_repr(self)

    @abc.abstractmethod
    def incidence(
        self, points: Float[Array, "N 3"]
    ) -> tuple[Float[Array, "N 3"], Float[Array, " N"]]:
        """What arrives at each of `points`.

        **Returns:** `(to_light, factor)`: the unit vector `VP_i` from each point toward the light,
        and GL's `attenuation * spot` factor, which scales all three terms of the light.
        """


class DirectionalLight(AbstractLight):
    """A light at infinity. `direction` is the direction the light travels (need not be unit)."""

    direction: Float[Array, "3"] = eqx.field(converter=float_array)
    ambient: Float[Array, "3"] = eqx.field(converter=float_array, default=_BLACK)
    diffuse: Float[Array, "3"] = eqx.field(converter=float_array, default=_WHITE)
    specular: Float[Array, "3"] = eqx.field(converter=float_array, default=_WHITE)

    def __check_init__(self):
        _check_vector(self.direction, "direction", nonzero=True)
        _check_colors(self)

    def incidence(self, points):
        to_light = -safe_normalize(self.direction)
        n = points.shape[0]
        return jnp.broadcast_to(to_light[None, :], (n, 3)), jnp.ones((n,), points.dtype)


def _positional(position, attenuation, points):
    offset = position[None, :] - points
    distance = safe_norm(offset)
    k0, k1, k2 = attenuation[0], attenuation[1], attenuation[2]
    # A light exactly at the point (distance 0) with k0 = 0 would divide by zero; the floor keeps
    # the value finite (and huge), which is GL's limit.
    factor = safe_reciprocal(k0 + k1 * distance + k2 * distance * distance)
    return safe_normalize(offset), factor


class PointLight(AbstractLight):
    """A positional light, attenuated by `1 / (k0 + k1 d + k2 d^2)` at distance `d`."""

    position: Float[Array, "3"] = eqx.field(converter=float_array)
    attenuation: Float[Array, "3"] = eqx.field(converter=float_array, default=(1.0, 0.0, 0.0))
    ambient: Float[Array, "3"] = eqx.field(converter=float_array, default=_BLACK)
    diffuse: Float[Array, "3"] = eqx.field(converter=float_array, default=_WHITE)
    specular: Float[Array, "3"] = eqx.field(converter=float_array, default=_WHITE)

    def __check_init__(self):
        _check_vector(self.position, "position")
        _check_attenuation(self.attenuation)
        _check_colors(self)

    def incidence(self, points):
        return _positional(self.position, self.attenuation, points)


class SpotLight(AbstractLight):
    """A positional light restricted to a cone.

    `spot = (-VP . s)^exponent` inside the cone `-VP . s >= cos(cutoff_deg)`, 0 outside;
    `cutoff_deg` is in [0, 90], or exactly 180 for no cone (then `spot = 1`).
    """

    position: Float[Array, "3"] = eqx.field(converter=float_array)
    direction: Float[Array, "3"] = eqx.field(converter=float_array)
    cutoff_deg: Float[Array, ""] = eqx.field(converter=float_array, default=180.0)
    exponent: Float[Array, ""] = eqx.field(converter=float_array, default=0.0)
    attenuation: Float[Array, "3"] = eqx.field(converter=float_array, default=(1.0, 0.0, 0.0))
    ambient: Float[Array, "3"] = eqx.field(converter=float_array, default=_BLACK)
    diffuse: Float[Array, "3"] = eqx.field(converter=float_array, default=_WHITE)
    specular: Float[Array, "3"] = eqx.field(converter=float_array, default=_WHITE)

    def __check_init__(self):
        _check_vector(self.position, "position")
        _check_vector(self.direction, "direction", nonzero=True)
        _check_attenuation(self.attenuation)
        _check_colors(self)
        for name in ("cutoff_deg", "exponent"):
            if jnp.shape(getattr(self, name)) != ():
                raise ValueError(f"`SpotLight({name}=...)` must be a scalar.")
        cutoff, exponent = _concrete(self.cutoff_deg), _concrete(self.exponent)
        if cutoff is not None and not (0.0 <= cutoff <= 90.0 or cutoff == 180.0):
            raise InputError(f"light cutoff_deg must be in [0, 90] or 180, got {float(cutoff)}")
        if exponent is not None and not (np.isfinite(exponent) and exponent >= 0):
            raise InputError(f"light exponent must be finite and >= 0, got {float(exponent)}")

    def incidence(self, points):
        to_light, factor = _positional(self.position, self.attenuation, points)
        cos_angle = -to_light @ safe_normalize(self.direction)
        cos_cutoff = jnp.cos(self.cutoff_deg * (math.pi / 180.0))
        no_cone = self.cutoff_deg >= 180.0
        inside = no_cone | (cos_angle >= cos_cutoff)
        spot = jnp.where(no_cone, 1.0, safe_pow(cos_angle, self.exponent))
        return to_light, factor * jnp.where(inside, spot, 0.0)
