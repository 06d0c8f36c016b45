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

from cumuliform.declare import Declared, key, rule
from cumuliform.validation import as_int, as_real

__all__ = ["Camera", "CameraParams", "VIEWS", "content_bounds"]

VIEWS = ("side", "above", "below")
"""Names accepted by ``Camera.view``."""

EYE_HEIGHT = 2.0
"""Height (m) of the ``"below"`` camera: a person on the ground looking up (paper Figure 9)."""

MAX_BELOW_FOV = 100.0
"""Largest vertical field of view (degrees) ``Camera.view("below")`` chooses for a wide, low cloud field (wider, a
pinhole stretches the clouds near the frame's edges into spikes radiating from its centre)."""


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


# --- the [camera] table: a named view, a fixed camera, or a path over steps ----------------------------------

GROUND_EYE_HEIGHT = 1.7
"""Eye height (m) of the ``"ground"`` view: a person at the edge of the field looking across it to the horizon."""


def _triples(values: tuple[float, ...]) -> list[np.ndarray]:
    return [np.array(values[i:i + 3], np.float64) for i in range(0, len(values), 3)]


@dataclass(frozen=True)
class CameraParams(Declared, table="camera"):
    """Where the camera is: a view named after the paper's figures, one fixed camera, or a path of keyframes over
    the steps (fly-overs, time-lapses), the same for every renderer and export.

    Named views frame the animation's grid: "side" from -y at mid height, "above" straight down, "below" from the
    ground under the field's centre looking up (paper Figure 9), "ground" from the field's near edge at eye height
    across the field to the horizon, "aerial" from the south, 30 degrees above the horizon, over the whole field.
    "custom" places the camera at ``position_m`` looking at ``target_m``, or moves
    it through the keyframes ``key_steps`` (positions, targets and optional fields of view, three numbers per
    point), on a Catmull-Rom curve through them, held before the first and after the last.
    """

    view: Literal["side", "above", "below", "ground", "aerial", "custom"] = key(
        "side", '"side", "above", "below", "ground", "aerial" (named views that frame the field) or "custom" '
                "(position and target, or keyframes).")
    fov_deg: float | None = key(None, "Vertical field of view; not set: 40 for side and above, 60 for ground, "
                                      "the angle that takes in the clouds for below (at most 100).",
                                unit="degrees", low=1.0, high=150.0)
    position_m: tuple[float, ...] = key((), 'The camera of view = "custom": x, y, z.', unit="m",
                                        low=-1e7, high=1e7, noun="coordinates")
    target_m: tuple[float, ...] = key((), "The point it looks at: x, y, z.", unit="m", low=-1e7, high=1e7,
                                      noun="coordinates")
    key_steps: tuple[int, ...] = key((), "Keyframes of a camera path: the steps they are at, ascending.",
                                     unit="steps", low=0, noun="steps")
    key_positions_m: tuple[float, ...] = key((), "The camera at each keyframe: x, y, z per keyframe, one after the "
                                                 "other.", unit="m", low=-1e7, high=1e7, noun="coordinates")
    key_targets_m: tuple[float, ...] = key((), "The point looked at at each keyframe: x, y, z per keyframe.",
                                           unit="m", low=-1e7, high=1e7, noun="coordinates")
    key_fovs_deg: tuple[float, ...] = key((), "The field of view at each keyframe (none: fov_deg throughout).",
                                          unit="degrees", low=1.0, high=150.0, noun="angles")

    @rule("view", 'view = "custom" takes position_m and target_m (3 numbers each) or keyframes; the named views '
                  "take neither.")
    def _custom(self) -> str | None:
        placed = bool(self.position_m or self.target_m)
        keyed = bool(self.key_steps)
        if self.view != "custom":
            return None if not (placed or keyed) else (
                f'"custom" to place the camera (position_m, target_m or keyframes are set; view is "{self.view}")')
        if placed and keyed:
            return '"custom" with either position_m and target_m or keyframes, not both'
        if placed and (len(self.position_m) != 3 or len(self.target_m) != 3):
            return '"custom" with position_m and target_m of 3 numbers each (x, y, z)'
        if not placed and not keyed:
            return '"custom" with position_m and target_m, or keyframes'
        if placed and np.allclose(self.position_m, self.target_m):
            return '"custom" with target_m away from position_m'
        return None

    @rule("key_steps", "Keyframe steps ascend, with 3 position and 3 target numbers per keyframe and 0 or 1 field "
                       "of view per keyframe.")
    def _keys(self) -> str | None:
        n = len(self.key_steps)
        if not n:
            return None if not (self.key_positions_m or self.key_targets_m or self.key_fovs_deg) else (
                "keyframe steps for the key_positions_m, key_targets_m and key_fovs_deg given")
        if any(b <= a for a, b in zip(self.key_steps, self.key_steps[1:])):
            return "ascending steps"
        if len(self.key_positions_m) != 3 * n or len(self.key_targets_m) != 3 * n:
            return (f"3 position and 3 target numbers per keyframe ({n} keyframes: {3 * n} each; got "
                    f"{len(self.key_positions_m)} and {len(self.key_targets_m)})")
        if len(self.key_fovs_deg) not in (0, n):
            return f"0 or {n} fields of view (one per keyframe), not {len(self.key_fovs_deg)}"
        for i, (p, t) in enumerate(zip(_triples(self.key_positions_m), _triples(self.key_targets_m))):
            if np.allclose(p, t):
                return f"each keyframe's target away from its position (keyframe {i + 1} looks at itself)"
        return None

    @property
    def moves(self) -> bool:
        return len(self.key_steps) > 1

    def camera(self, bounds: object, width: int, height: int, step: int = 0) -> Camera:
        """The camera at ``step`` for a field in ``bounds`` (a grid, or a (lo, hi) pair)."""
        if self.view in VIEWS:
            return Camera.view(bounds, self.view, width, height, fov_deg=self.fov_deg)  # type: ignore[arg-type]
        if self.view == "ground":
            return _ground_view(bounds, width, height, self.fov_deg or 60.0)
        if self.view == "aerial":
            return _aerial_view(bounds, width, height, self.fov_deg or 40.0)
        if not self.key_steps:
            position, target = np.array(self.position_m), np.array(self.target_m)
            return Camera(position, target, _up(position, target), self.fov_deg or 40.0, width, height)
        steps = np.asarray(self.key_steps, np.float64)
        position = _catmull_rom(steps, _triples(self.key_positions_m), step)
        target = _catmull_rom(steps, _triples(self.key_targets_m), step)
        fov = (float(np.interp(step, steps, self.key_fovs_deg)) if self.key_fovs_deg else (self.fov_deg or 40.0))
        if np.allclose(position, target):  # the two curves may cross between keyframes: look north for that step
            target = position + np.array([0.0, 1.0, 0.0])
        return Camera(position, target, _up(position, target), fov, width, height)


def _up(position: np.ndarray, target: np.ndarray) -> tuple[float, float, float]:
    """z up, or +y at the top of the image for a camera looking straight up or down."""
    view = target - position
    return (0.0, 1.0, 0.0) if np.linalg.norm(np.cross(view, (0.0, 0.0, 1.0))) < 1e-6 * np.linalg.norm(view) else (
        0.0, 0.0, 1.0)


def _ground_view(bounds: object, width: int, height: int, fov_deg: float) -> Camera:
    """From the middle of the field's near (-y) edge at eye height, looking along +y a little above the horizon."""
    lo, hi = _bounds(bounds, None)
    centre = 0.5 * (lo + hi)
    position = np.array([centre[0], lo[1], GROUND_EYE_HEIGHT])
    distance = max(hi[1] - lo[1], 1.0)
    rise = math.tan(math.radians(fov_deg) / 4.0) * distance  # the horizon a quarter of the frame below the centre
    return Camera(position, position + np.array([0.0, distance, rise]), (0.0, 0.0, 1.0), fov_deg, width, height)


def _aerial_view(bounds: object, width: int, height: int, fov_deg: float, elevation_deg: float = 30.0) -> Camera:
    """From the south (-y), ``elevation_deg`` above the horizon, at the distance that takes in the whole field."""
    lo, hi = _bounds(bounds, None)
    centre = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    tan_half = math.tan(math.radians(fov_deg) / 2.0) * min(1.0, width / height)
    distance = radius / tan_half
    el = math.radians(elevation_deg)
    position = centre + distance * np.array([0.0, -math.cos(el), math.sin(el)])
    return Camera(position, centre, (0.0, 0.0, 1.0), fov_deg, width, height)


def _catmull_rom(times: np.ndarray, points: list[np.ndarray], t: float) -> np.ndarray:
    """The point at time t of the Catmull-Rom spline through ``points`` at ``times`` (tangents from the
    neighbouring keys, cubic Hermite in between): it passes through every keyframe with a continuous velocity;
    held before the first and after the last."""
    if t <= times[0] or len(points) == 1:
        return points[0].copy()
    if t >= times[-1]:
        return points[-1].copy()
    i = int(np.searchsorted(times, t, side="right")) - 1
    p0, p1 = points[max(i - 1, 0)], points[i]
    p2, p3 = points[i + 1], points[min(i + 2, len(points) - 1)]
    t0, t1 = times[max(i - 1, 0)], times[i]
    t2, t3 = times[i + 1], times[min(i + 2, len(times) - 1)]
    m1 = (p2 - p0) / (t2 - t0) if t2 > t0 else np.zeros(3)
    m2 = (p3 - p1) / (t3 - t1) if t3 > t1 else np.zeros(3)
    h = t2 - t1
    u = (t - t1) / h
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * p1 + h10 * h * m1 + h01 * p2 + h11 * h * m2
