"""The light of a cloud scene: the sun, the sky and the ground.

Units are relative: radiance and irradiance share one arbitrary unit (think W m^-2 sr^-1 and W m^-2), and the
tone map's ``exposure`` sets the brightness. With the defaults, a white Lambertian surface facing the sun has
radiance about 1, which ``tonemap(exposure=1)`` shows as a bright, unclipped white.

* ``Sun``: a directional light (a delta in direction, like Mitsuba's ``directional`` emitter). ``direction`` points
  *toward* the sun; ``colour * strength`` is the RGB irradiance on a surface perpendicular to the sun's rays.
* ``Sky``: a uniform radiance ``colour * strength`` from every direction not blocked by the ground (the upper
  hemisphere when there is a ground, the whole sphere when not). Seen directly as the background and used as the
  ambient light of the cloud and the ground.
* ``Ground``: a Lambertian plane at z = 0 with RGB ``albedo``, lit by the sun through the cloud (cloud shadows) and
  by the sky (dimmed under the cloud).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cumuliform.validation import as_real

__all__ = ["Sun", "Sky", "Ground", "sun_direction"]


def _rgb(name: str, value: object, high: float = math.inf) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be three finite numbers (r, g, b) >= 0, got {value!r}") from None
    if arr.shape == (1,):
        arr = np.repeat(arr, 3)
    if arr.shape != (3,) or not np.isfinite(arr).all() or (arr < 0).any() or (arr > high).any():
        bound = f" and <= {high:g}" if math.isfinite(high) else ""
        raise ValueError(f"{name} must be three finite numbers (r, g, b) >= 0{bound}, got {value!r}")
    arr.setflags(write=False)
    return arr


def sun_direction(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    """Unit vector toward the sun from its elevation above the horizon and its azimuth (degrees, 0 = +y (north),
    90 = +x (east))."""
    el = math.radians(as_real("elevation_deg", elevation_deg, -90.0, 90.0))
    az = math.radians(as_real("azimuth_deg", azimuth_deg, -360.0, 360.0))
    return np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)])


@dataclass(frozen=True, eq=False)
class Sun:
    """A directional light.

    direction: (3,) toward the sun (normalised here); default 45 degrees up, from the south-west-ish.
    colour:    RGB tint, each >= 0 (default a slightly warm white).
    strength:  scale of the irradiance, >= 0 (default pi: a white Lambertian surface facing the sun has radiance
               about 1).
    """

    direction: np.ndarray = (-0.35, -0.6, 0.72)  # type: ignore[assignment]
    colour: np.ndarray = (1.0, 0.97, 0.92)  # type: ignore[assignment]
    strength: float = math.pi

    def __post_init__(self) -> None:
        try:
            d = np.array(self.direction, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            d = np.zeros(0)
        if d.shape != (3,) or not np.isfinite(d).all() or np.linalg.norm(d) == 0:
            raise ValueError(f"sun direction must be three finite numbers, not all zero, got {self.direction!r}")
        d = d / np.linalg.norm(d)
        d.setflags(write=False)
        object.__setattr__(self, "direction", d)
        object.__setattr__(self, "colour", _rgb("sun colour", self.colour))
        object.__setattr__(self, "strength", as_real("sun strength", self.strength, 0.0, math.inf))

    @property
    def irradiance(self) -> np.ndarray:
        """RGB irradiance perpendicular to the sun's rays (colour * strength)."""
        return np.asarray(self.colour) * self.strength

    def __repr__(self) -> str:
        d = ", ".join(f"{v:.3g}" for v in self.direction)
        return f"Sun(direction=({d}), colour={tuple(self.colour.tolist())}, strength={self.strength:g})"


@dataclass(frozen=True, eq=False)
class Sky:
    """Uniform sky radiance ``colour * strength`` (default a pale blue, about a tenth of a sunlit white cloud)."""

    colour: np.ndarray = (0.45, 0.62, 1.0)  # type: ignore[assignment]
    strength: float = 0.15

    def __post_init__(self) -> None:
        object.__setattr__(self, "colour", _rgb("sky colour", self.colour))
        object.__setattr__(self, "strength", as_real("sky strength", self.strength, 0.0, math.inf))

    @property
    def radiance(self) -> np.ndarray:
        return np.asarray(self.colour) * self.strength

    def __repr__(self) -> str:
        return f"Sky(colour={tuple(self.colour.tolist())}, strength={self.strength:g})"


@dataclass(frozen=True, eq=False)
class Ground:
    """A Lambertian plane at z = 0; ``albedo`` RGB in [0, 1] (default a dull grassland, about 0.14), or, with
    ``texture`` (a ``cumuliform.render.sky.GroundTexture``), the texture's albedo at every point (the light the
    ground sends up to the clouds then takes the texture's mean)."""

    albedo: np.ndarray = (0.13, 0.15, 0.11)  # type: ignore[assignment]
    texture: object | None = None

    def __post_init__(self) -> None:
        from cumuliform.render.sky import GroundTexture  # sky.py builds on this module

        object.__setattr__(self, "albedo", _rgb("ground albedo", self.albedo, high=1.0))
        if self.texture is not None and not isinstance(self.texture, GroundTexture):
            raise ValueError(f"ground texture must be a cumuliform.render.sky.GroundTexture or None, got "
                             f"{type(self.texture).__name__}")

    def __repr__(self) -> str:
        texture = "" if self.texture is None else f", texture={self.texture!r}"
        return f"Ground(albedo={tuple(self.albedo.tolist())}{texture})"
