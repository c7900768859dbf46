"""Pinhole and orthographic cameras, and the primary rays through pixel centres."""

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from ._errors import InputError


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    if not math.isfinite(norm) or norm == 0.0:
        raise InputError(f"{what} must be a finite non-zero vector, got {v.tolist()}")
    return v / norm


@dataclasses.dataclass(frozen=True)
class Camera:
    """A camera looking from `eye` toward `look_at`, with `up` giving the image's up direction.

    `projection="perspective"` uses `fov_y_deg`, the full vertical field of view;
    `projection="orthographic"` uses `ortho_height`, the height of the view in world units.
    Pixel (row i, column j) is sampled at its centre ((j + 0.5)/W, (i + 0.5)/H) across the image
    plane; row 0 is the top of the image.
    """

    eye: Sequence[float | int] = (0.0, 0.0, 5.0)
    look_at: Sequence[float | int] = (0.0, 0.0, 0.0)
    up: Sequence[float | int] = (0.0, 1.0, 0.0)
    width: int = 128
    height: int = 128
    fov_y_deg: float | int = 40.0
    projection: str = "perspective"
    ortho_height: float | int = 2.0

    def __post_init__(self):
        for name in ("eye", "look_at", "up"):
            value = tuple(float(x) for x in getattr(self, name))
            if len(value) != 3 or not all(math.isfinite(x) for x in value):
                raise InputError(f"camera.{name} must be 3 finite numbers, got {value}")
            object.__setattr__(self, name, value)
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"camera.{name} must be a positive integer, got {value!r}")
        if self.projection not in ("perspective", "orthographic"):
            raise InputError(
                "camera.projection must be 'perspective' or 'orthographic', "
                f"got {self.projection!r}"
            )
        if self.projection == "perspective" and not 0.0 < float(self.fov_y_deg) < 180.0:
            raise InputError(f"camera.fov_y_deg must be in (0, 180), got {self.fov_y_deg}")
        if self.projection == "orthographic" and not float(self.ortho_height) > 0.0:
            raise InputError(f"camera.ortho_height must be > 0, got {self.ortho_height}")
        forward = np.subtract(self.look_at, self.eye)
        axis = _unit(forward, "camera.look_at - camera.eye")
        up = _unit(np.asarray(self.up), "camera.up")
        if np.linalg.norm(np.cross(axis, up)) < 1e-9:
            raise InputError(
                f"camera.up {list(self.up)} is parallel to the view direction {forward.tolist()}"
            )

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """**Returns:** `(right, true_up, forward)`, orthonormal float64 `(3,)` vectors."""
        forward = _unit(np.subtract(self.look_at, self.eye), "view")
        right = _unit(np.cross(forward, self.up), "right")
        return right, np.cross(right, forward), forward

    @property
    def view_axis(self) -> np.ndarray:
        """Unit vector from the scene toward the eye along the optical axis.

        This is GL's infinite-viewer direction, (0, 0, 1) in eye coordinates.
        """
        return -self.basis()[2]

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Primary rays, one per pixel, row-major from the top-left pixel.

        **Returns:** `(origins, directions)`, float64 `(H*W, 3)` each, directions of unit length.
        """
        right, up, forward = self.basis()
        j, i = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        # Image-plane coordinates in [-1, 1] vertically, scaled by the aspect ratio horizontally.
        x = (2.0 * j / self.width - 1.0) * (self.width / self.height)
        y = 1.0 - 2.0 * i / self.height
        x, y = x.reshape(-1, 1), y.reshape(-1, 1)
        eye = np.asarray(self.eye)
        if self.projection == "perspective":
            half = math.tan(math.radians(float(self.fov_y_deg)) / 2.0)
            directions = forward + half * (x * right + y * up)
            directions /= np.linalg.norm(directions, axis=1, keepdims=True)
            origins = np.broadcast_to(eye, directions.shape).copy()
        else:
            half = 0.5 * float(self.ortho_height)
            origins = eye + half * (x * right + y * up)
            directions = np.broadcast_to(forward, origins.shape).copy()
        return origins, directions
