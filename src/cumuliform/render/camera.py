"""Pinhole cameras and the three standard views of a cloud (paper Figure 9: above, side, below).

World frame: metres, z up, ground at z = 0 (the same frame as ``cumuliform.volume.GridSpec``).

A ``Camera`` is a pinhole at ``position`` looking at ``target``; ``up`` picks the roll (it must not be parallel to the
view direction). ``fov_deg`` is the *vertical* field of view; the horizontal one follows from ``width / height``.
Pixel ``(row, col)`` (row 0 at the top of the image) sees along the ray through its centre::

    x = (2 (col + 0.5) / width - 1) tan(fov / 2) width / height
    y = (1 - 2 (row + 0.5) / height) tan(fov / 2)
    direction = normalize(forward + x right + y true_up)

with ``right = normalize(forward x up)`` and ``true_up = right x forward``. This is the convention of Mitsuba 3's
``perspective`` sensor with ``fov_axis = "y"`` and ``to_world = look_at(position, target, up)``, which the
validation test relies on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from cumuliform.validation import as_int, as_real

__all__ = ["Camera", "VIEWS", "content_bounds"]

VIEWS = ("side", "above", "below")
"""Names accepted by ``Camera.view``."""

EYE_HEIGHT = 2.0
"""Height (m) of the ``"below"`` camera: a person on the ground looking up (paper Figure 9)."""

MAX_BELOW_FOV = 120.0
"""Largest vertical field of view (degrees) ``Camera.view("below")`` chooses for a wide, low cloud field."""


def _vec3(name: str, value: object) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be three finite numbers (x, y, z), got {value!r}") from None
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be three finite numbers (x, y, z), got {value!r}")
    return arr


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera. See the module docstring for the pixel-to-ray convention.

    position: (3,) world point of the pinhole, metres.
    target:   (3,) world point the camera looks at (the image centre).
    up:       (3,) roughly-up direction; only its component orthogonal to the view direction matters.
    fov_deg:  vertical field of view in degrees, in (0, 179].
    width, height: image size in pixels, >= 1.
    """

    position: np.ndarray
    target: np.ndarray
    up: np.ndarray = (0.0, 0.0, 1.0)  # type: ignore[assignment]
    fov_deg: float = 45.0
    width: int = 1280
    height: int = 720

    def __post_init__(self) -> None:
        position = _vec3("camera position", self.position)
        target = _vec3("camera target", self.target)
        up = _vec3("camera up", self.up)
        forward = target - position
        if np.linalg.norm(forward) == 0.0:
            raise ValueError("camera target must differ from camera position")
        forward = forward / np.linalg.norm(forward)
        if np.linalg.norm(up) == 0.0 or np.linalg.norm(np.cross(forward, up / np.linalg.norm(up))) < 1e-6:
            raise ValueError(f"camera up {self.up!r} must be non-zero and not parallel to the view direction")
        for name, value in (("camera position", position), ("camera target", target), ("camera up", up)):
            value.setflags(write=False)
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "target", target)
        object.__setattr__(self, "up", up)
        object.__setattr__(self, "fov_deg", as_real("camera fov_deg", self.fov_deg, 1e-3, 179.0))
        object.__setattr__(self, "width", as_int("camera width", self.width, 1))
        object.__setattr__(self, "height", as_int("camera height", self.height, 1))

    def __repr__(self) -> str:
        p = ", ".join(f"{v:g}" for v in self.position)
        t = ", ".join(f"{v:g}" for v in self.target)
        return f"Camera(position=({p}), target=({t}), fov_deg={self.fov_deg:g}, {self.width}x{self.height})"

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit (forward, right, true_up) vectors of the image plane."""
        forward = self.target - self.position
        forward = forward / np.linalg.norm(forward)
        right = np.cross(forward, self.up)
        right /= np.linalg.norm(right)
        true_up = np.cross(right, forward)
        return forward, right, true_up

    def ray_directions(self) -> np.ndarray:
        """Unit ray directions, float64 (height, width, 3), of every pixel centre (NumPy; the kernels use the same
        formula)."""
        forward, right, true_up = self.basis()
        tan_half = math.tan(math.radians(self.fov_deg) / 2.0)
        aspect = self.width / self.height
        x = (2.0 * (np.arange(self.width) + 0.5) / self.width - 1.0) * tan_half * aspect
        y = (1.0 - 2.0 * (np.arange(self.height) + 0.5) / self.height) * tan_half
        d = forward + x[None, :, None] * right + y[:, None, None] * true_up
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def with_size(self, width: int, height: int) -> Camera:
        """The same camera with another image size (the field of view stays vertical)."""
        return Camera(self.position, self.target, self.up, self.fov_deg, width, height)

    @classmethod
    def view(
        cls,
        bounds: object,
        view: Literal["side", "above", "below"] = "side",
        width: int = 1280,
        height: int = 720,
        fov_deg: float | None = None,
        density: np.ndarray | None = None,
        margin: float = 1.1,
    ) -> Camera:
        """A standard view framing a cloud.

        bounds:  the grid (any object with ``origin`` and ``voxel_size``, plus ``shape`` or ``density``), or a
                 ``(lo, hi)`` pair of world points.
        view:    ``"side"``: from -y, at the cloud's mid height, looking horizontally along +y;
                 ``"above"``: from straight above, looking down (+y at the top of the image);
                 ``"below"``: on the ground (z = 2 m) under the cloud's centre looking straight up, as in paper
                 Figure 9 (+y at the top of the image, so x runs right to left, as seen from below).
        fov_deg: vertical field of view; default 40 for side and above; for below, the angle that takes in the
                 cloud base (at most 120).
        density: if given (the (nz, ny, nx) grid), frame the box of its non-zero voxels rather than the whole grid.
        margin:  >= 1; the framed box is this much larger than the tightest fit.
        """
        if view not in VIEWS:
            raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
        margin = as_real("margin", margin, 1.0, 100.0)
        width = as_int("camera width", width, 1)
        height = as_int("camera height", height, 1)
        lo, hi = _bounds(bounds, density)
        centre = 0.5 * (lo + hi)
        ext = hi - lo
        aspect = width / height

        if view == "below":
            base = max(lo[2], EYE_HEIGHT + 1.0)
            position = np.array([centre[0], centre[1], EYE_HEIGHT])
            target = position + np.array([0.0, 0.0, 1.0])
            if fov_deg is None:
                half_h = 0.5 * ext[1] * margin
                half_w = 0.5 * ext[0] * margin / aspect
                fov_deg = min(MAX_BELOW_FOV, math.degrees(2.0 * math.atan(max(half_h, half_w) / (base - EYE_HEIGHT))))
            return cls(position, target, (0.0, 1.0, 0.0), fov_deg, width, height)

        if fov_deg is None:
            fov_deg = 40.0
        fov = as_real("camera fov_deg", fov_deg, 1e-3, 179.0)
        tan_v = math.tan(math.radians(fov) / 2.0)
        tan_h = tan_v * aspect
        if view == "side":
            # image plane spans x (horizontal) and z (vertical); depth along y
            half_w, half_h, depth = 0.5 * ext[0], 0.5 * ext[2], ext[1]
            dist = 0.5 * depth + margin * max(half_w / tan_h, half_h / tan_v)
            position = centre + np.array([0.0, -dist, 0.0])
            return cls(position, centre, (0.0, 0.0, 1.0), fov, width, height)
        # above: image spans x (horizontal) and y (vertical); depth along z
        half_w, half_h, depth = 0.5 * ext[0], 0.5 * ext[1], ext[2]
        dist = 0.5 * depth + margin * max(half_w / tan_h, half_h / tan_v)
        position = centre + np.array([0.0, 0.0, dist])
        return cls(position, centre, (0.0, 1.0, 0.0), fov, width, height)


def _bounds(bounds: object, density: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """World (lo, hi) of a grid object or a (lo, hi) pair; with ``density``, of its non-zero voxels."""
    if hasattr(bounds, "origin") and hasattr(bounds, "voxel_size"):
        origin = _vec3("grid origin", getattr(bounds, "origin"))
        h = float(getattr(bounds, "voxel_size"))
        if density is not None:
            return content_bounds(density, origin, h)
        shape = getattr(bounds, "shape", None)
        if shape is None:
            raise ValueError("bounds needs a shape (nz, ny, nx) or a density array to frame")
        nz, ny, nx = (int(n) for n in shape)
        return origin, origin + h * np.array([nx, ny, nz], dtype=np.float64)
    try:
        lo, hi = bounds  # type: ignore[misc]
    except (TypeError, ValueError):
        raise ValueError(f"bounds must be a grid (origin, voxel_size, shape) or a (lo, hi) pair, got {bounds!r}") \
            from None
    lo, hi = _vec3("bounds lo", lo), _vec3("bounds hi", hi)
    if not (hi > lo).all():
        raise ValueError(f"bounds hi must exceed lo on every axis, got lo={lo}, hi={hi}")
    return lo, hi


def content_bounds(density: np.ndarray, origin: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """World (lo, hi) box of the non-zero voxels of a (nz, ny, nx) grid; the whole grid if it is empty."""
    density = np.asarray(density)
    if density.ndim != 3:
        raise ValueError(f"density must be a 3-D array (nz, ny, nx), got shape {density.shape}")
    nz, ny, nx = density.shape
    origin = np.asarray(origin, dtype=np.float64)
    full = (origin, origin + voxel_size * np.array([nx, ny, nz], dtype=np.float64))
    occupied = density > 0
    if not occupied.any():
        return full
    ranges = []
    for axis in (2, 1, 0):  # x, y, z
        other = tuple(a for a in (0, 1, 2) if a != axis)
        idx = np.flatnonzero(occupied.any(axis=other))
        ranges.append((idx[0], idx[-1] + 1))
    lo = origin + voxel_size * np.array([r[0] for r in ranges], dtype=np.float64)
    hi = origin + voxel_size * np.array([r[1] for r in ranges], dtype=np.float64)
    return lo, hi
