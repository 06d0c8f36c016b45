"""The shape of a cloud from its particles: depth, width profile, aspect and anvil, as a cloud spotter reads it.

Measured on the cloudy particles only (cloud water above ``CLOUDY``), with percentiles so that a few stray
particles do not change the answer:

- depth D: the 99th minus the 1st percentile of height (base to top);
- width W(z): twice the 95th percentile of the horizontal distance to the cloud's axis (the vertical line
  through the cloudy particles' mean horizontal position), over the particles within z +- 0.05 D;
- aspect D / max W: below 0.5 a humilis (flat), 0.5-1 a mediocris, 1-2 a congestus (towering);
- anvil ratio: the widest W in the top quarter of the depth over W at mid-depth (an anvil: 2.5 or more).

Widths are sampled every 0.05 D from base + 0.05 D to top - 0.05 D, so every window lies inside the cloud;
a window with fewer than ``MIN_PARTICLES`` particles has no width.
"""

from __future__ import annotations

import numpy as np

from .primitive_set import CLOUDY

LEVELS = 20
"""Width windows are z +- D / LEVELS (0.05 D), sampled every D / LEVELS."""
MIN_PARTICLES = 10
"""Fewest particles in a window for its 95th percentile to mean anything."""


def cloud_shape(positions: np.ndarray, cloud_water: np.ndarray, threshold: float = CLOUDY) -> dict:
    """Depth, width profile, aspect and anvil ratio of the cloudy particles (positions (n, 3) in metres, z up).

    Returns a JSON-ready dict; every measure is None when there are too few cloudy particles to measure it.
    """
    positions = np.asarray(positions, np.float64)
    cloudy = positions[np.asarray(cloud_water) > threshold]
    shape: dict = {"cloudy_particles": int(len(cloudy)), "base_m": None, "top_m": None, "depth_m": None,
                   "axis_m": None, "levels_m": [], "widths_m": [], "max_width_m": None, "aspect": None,
                   "mid_width_m": None, "top_quarter_width_m": None, "anvil_ratio": None}
    if len(cloudy) < MIN_PARTICLES:
        return shape
    z = cloudy[:, 2]
    base, top = (float(v) for v in np.percentile(z, [1, 99]))
    depth = top - base
    axis = cloudy[:, :2].mean(axis=0)
    radius = np.hypot(cloudy[:, 0] - axis[0], cloudy[:, 1] - axis[1])
    fractions = np.arange(1, LEVELS) / LEVELS
    levels = base + depth * fractions
    widths = np.array([_width(radius, z, level, depth / LEVELS) for level in levels])
    shape.update(base_m=base, top_m=top, depth_m=depth, axis_m=[float(axis[0]), float(axis[1])],
                 levels_m=[float(v) for v in levels], widths_m=[_json(w) for w in widths])
    if np.isfinite(widths).any():
        widest = float(np.nanmax(widths))
        shape.update(max_width_m=widest, aspect=depth / widest if widest > 0 else None)
    mid = widths[np.argmin(np.abs(fractions - 0.5))]
    upper = widths[fractions >= 0.75]
    top_quarter = float(np.nanmax(upper)) if np.isfinite(upper).any() else float("nan")
    shape.update(mid_width_m=_json(mid), top_quarter_width_m=_json(top_quarter))
    if np.isfinite(mid) and np.isfinite(top_quarter) and mid > 0:
        shape["anvil_ratio"] = top_quarter / mid
    return shape


def _width(radius: np.ndarray, z: np.ndarray, level: float, half: float) -> float:
    inside = radius[np.abs(z - level) <= half]
    return 2.0 * float(np.percentile(inside, 95)) if len(inside) >= MIN_PARTICLES else float("nan")


def _json(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None
