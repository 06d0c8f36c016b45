"""The 3D cloud primitive set: every frame of the small physical simulation, as arrays.

Particles are numbered in order of birth and a particle once born stays, so frame ``s`` holds exactly the
first ``count(s)`` particles. Arrays are dense over (frame, particle) so that a frame is one contiguous slice
(cheap to memory-map and to interpolate between frames); entries of particles not yet born are NaN.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class PrimitiveSet:
    """Positions, cloud water and temperature of the primitive's particles at every stored frame.

    positions:    (frames, particles, 3) float32, metres, z up, origin at the source centre on the ground.
    cloud_water:  (frames, particles) float32, condensed water mixing ratio in kg/kg (rendering density).
    temperature:  (frames, particles) float32, kelvin.
    birth_frame:  (particles,) int32, non-decreasing: the first frame at which each particle exists.
    frame_dt_s:   seconds of simulated time between stored frames.
    params:       the physical parameters and seed that produced it (JSON-compatible).
    stats:        solver statistics (steps, density errors, timings), JSON-compatible.
    """

    positions: np.ndarray
    cloud_water: np.ndarray
    temperature: np.ndarray
    birth_frame: np.ndarray
    frame_dt_s: float
    params: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)
    units: str = "m"

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_particles(self) -> int:
        return int(self.positions.shape[1])

    @property
    def seed(self) -> int | None:
        return self.params.get("seed")

    def counts(self) -> np.ndarray:
        """Nf(s) for every frame: the number of particles that exist at frame s."""
        return np.searchsorted(self.birth_frame, np.arange(self.n_frames), side="right").astype(np.int64)

    def count(self, frame: int) -> int:
        return int(np.searchsorted(self.birth_frame, frame, side="right"))

    def frame_positions(self, frame: int) -> np.ndarray:
        """Positions of the particles existing at ``frame``: a view, no copy."""
        return self.positions[frame, : self.count(frame)]

    def frame_cloud_water(self, frame: int) -> np.ndarray:
        return self.cloud_water[frame, : self.count(frame)]

    def frame_temperature(self, frame: int) -> np.ndarray:
        return self.temperature[frame, : self.count(frame)]


CLOUDY = 1e-5
"""Cloud water mixing ratio (kg/kg) above which a particle counts as cloud (0.01 g/kg)."""


def growth_curves(primitive: PrimitiveSet) -> dict[str, np.ndarray]:
    """Per frame: particle count, cloud top and base heights, horizontal extent of the cloudy particles."""
    counts = primitive.counts()
    top = np.full(primitive.n_frames, np.nan)
    base = np.full(primitive.n_frames, np.nan)
    width = np.full(primitive.n_frames, np.nan)
    for s in range(primitive.n_frames):
        pos = primitive.frame_positions(s)
        cloudy = primitive.frame_cloud_water(s) > CLOUDY
        if cloudy.any():
            p = pos[cloudy]
            top[s] = p[:, 2].max()
            base[s] = np.percentile(p[:, 2], 1)
            width[s] = max(np.ptp(p[:, 0]), np.ptp(p[:, 1]))
    return {"particles": counts, "cloud_top_m": top, "cloud_base_m": base, "cloud_width_m": width}

