"""The wind: what carries the vapour and the clouds sideways, and with shear makes them lean.

The paper's particles have no horizontal force. Real cumulus drift with the wind at their height, and where the
wind grows with height (shear) a cloud's top runs ahead of its base. A ``WindProfile`` gives the horizontal wind
at any height: a wind at the ground with a linear shear along one direction, or a table of layers (heights, speeds
and directions, linear in between and constant beyond its ends). The atmosphere moves vapour particles with the wind
at their height and a cloud's base with the wind at the condensation level; the mapping makes every particle of a
copy drift, relative to its base, with the difference of the wind between its height and the base's
(``docs/reproduction.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cumuliform.declare import Declared, key, rule

__all__ = ["MAX_WIND_M_S", "WindProfile"]

MAX_WIND_M_S = 100.0
"""Strongest wind accepted: the fastest jet streams blow at about 100 m/s."""

MAX_SHEAR_PER_KM = 50.0
"""Strongest shear accepted (m/s per km): severe-storm soundings reach 10-20."""


@dataclass(frozen=True)
class WindProfile(Declared, table="wind"):
    """The wind at every height (the paper has none: its particles feel no horizontal force).

    A wind at the ground with a linear shear along the same direction, or a table of layers (heights_m, speeds_m_s,
    directions_deg, linear in between and constant beyond its ends) instead. Directions are where the wind blows
    toward, in degrees clockwise from +y (north): 90 blows along +x.
    """

    speed_m_s: float = key(0.0, "Wind speed at the ground.", unit="m/s", low=0.0, high=MAX_WIND_M_S)
    direction_deg: float = key(90.0, "Direction the wind blows toward, clockwise from +y (north): 90 is along +x.",
                               unit="degrees", low=-360.0, high=360.0)
    shear_per_km: float = key(0.0, "Increase of the wind along direction_deg per kilometre of height (a typical "
                                   "fair-weather shear is 2-5 m/s per km; severe storms 10-20).",
                              unit="m/s per km", low=-MAX_SHEAR_PER_KM, high=MAX_SHEAR_PER_KM)
    heights_m: tuple[float, ...] = key((), "A layer table instead of speed and shear: heights of its layers, "
                                           "ascending.", unit="m", low=0.0, high=100_000.0, noun="heights")
    speeds_m_s: tuple[float, ...] = key((), "Wind speed at each height of the layer table.", unit="m/s", low=0.0,
                                        high=MAX_WIND_M_S, noun="speeds")
    directions_deg: tuple[float, ...] = key((), "Direction the wind blows toward at each height of the layer table.",
                                            unit="degrees", low=-360.0, high=360.0, noun="directions")

    @rule("heights_m", "The layer table's heights ascend, with one speed and one direction per height; with a layer "
                       "table, speed_m_s and shear_per_km stay 0.")
    def _layers(self) -> str | None:
        n = len(self.heights_m)
        if len(self.speeds_m_s) != n or len(self.directions_deg) != n:
            return (f"one speed and one direction per height ({n} heights, {len(self.speeds_m_s)} speeds, "
                    f"{len(self.directions_deg)} directions)")
        if any(b <= a for a, b in zip(self.heights_m, self.heights_m[1:])):
            return "ascending heights"
        if n and (self.speed_m_s != 0.0 or self.shear_per_km != 0.0):
            return "either a layer table or speed_m_s and shear_per_km, not both"
        return None

    @rule("shear_per_km", f"The wind stays within {MAX_WIND_M_S:g} m/s up to 15 km.")
    def _bounded(self) -> str | None:
        top = self.speed_m_s + self.shear_per_km * 15.0
        return None if abs(top) <= MAX_WIND_M_S else (
            f"a shear that keeps the wind within {MAX_WIND_M_S:g} m/s up to 15 km (it reaches {top:g} m/s)")

    @property
    def calm(self) -> bool:
        return self.speed_m_s == 0.0 and self.shear_per_km == 0.0 and not any(self.speeds_m_s)

    def velocity(self, z: np.ndarray) -> np.ndarray:
        """(..., 2) horizontal wind (u along x, v along y), m/s, at heights z (m). A linear shear goes on linearly
        below the ground too: a clear column under a cloud may reach there."""
        z = np.asarray(z, np.float64)
        if self.heights_m:
            heights = np.asarray(self.heights_m)
            east, north = _components(np.asarray(self.speeds_m_s), np.asarray(self.directions_deg))
            return np.stack([np.interp(z, heights, east), np.interp(z, heights, north)], axis=-1)
        speed = self.speed_m_s + self.shear_per_km * z / 1000.0
        east, north = _components(1.0, self.direction_deg)
        return np.stack([speed * east, speed * north], axis=-1)

    def shear(self, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        """(..., 2) mean shear (1/s) between heights ``low`` and ``high``: the wind's difference over the height's."""
        low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        depth = np.maximum(high - low, 1e-9)
        return (self.velocity(high) - self.velocity(low)) / depth[..., None]


def _components(speed: np.ndarray | float, direction_deg: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    angle = np.radians(direction_deg)
    return np.asarray(speed * np.sin(angle)), np.asarray(speed * np.cos(angle))
