"""Parameters of the primitive's physical simulation, with the defaults that reproduce paper Figure 2.

The paper gives only the particle count (16,401) and step count (154); every physical constant below is
ours, chosen to be meteorologically sensible (docs/reproduction.md explains each).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cumuliform.declare import Declared, key, rule
from cumuliform.validation import check


@dataclass(frozen=True)
class Sounding:
    """The environment: temperature at a few heights above ground, linear in between (K, m)."""

    # A well-mixed boundary layer (9.4 K/km, nearly dry adiabatic), a conditionally unstable troposphere
    # (6.5 K/km) and a stable layer (1 K/km) above 4.5 km that caps the towers.
    heights_m: tuple[float, ...] = (0.0, 700.0, 4500.0, 6000.0)
    temperatures_K: tuple[float, ...] = (300.0, 293.4, 268.7, 267.2)
    relative_humidity: float = 0.6
    surface_pressure_Pa: float = 100_000.0
    scale_height_m: float = 8_500.0

    def knots(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.heights_m, np.float64), np.asarray(self.temperatures_K, np.float64)


MAX_PARTICLES = 2**20
"""Most fluid particles of a primitive (64 times the paper's 16,401)."""

MAX_PARTICLE_FRAMES = 2**30
"""Most particles x frames of a primitive: 20 bytes a particle a frame make 20 GiB of frames, and the simulation
(3.4 microseconds a particle a frame for the default, benchmarks/RESULTS.md) would take an hour."""


@dataclass(frozen=True)
class PrimitiveParams(Declared, table="primitive"):
    """The 3D cloud primitive set (SPEC section 1), simulated once and cached: scenes that agree on these keys share
    it. A scene sets only particles, frames and seed; the physical constants stay at their defaults.

    Everything here determines a primitive set: two equal parameter sets give identical arrays.
    """

    particles: int = key(16_401, "Fluid particles at the primitive's last frame (paper, Table 1 figure 2: 16,401; "
                                 "at most 2^20, 64 times that).",
                         unit="particles", low=1, high=MAX_PARTICLES)
    frames: int = key(154, "Frames of the primitive's animation, one per dt (paper, Table 1 figure 2: 154 steps).",
                      unit="frames", low=2, high=10_000)
    seed: int = key(1, "Seed of the primitive simulation; the default lets every scene share one cached primitive "
                       "set.", low=0)
    frame_dt_s: float = 10.0
    spacing_m: float = 50.0
    # The source: a disk on the ground that emits warm moist air in layers, one particle spacing apart.
    source_radius_start_m: float = 200.0
    source_radius_m: float = 450.0
    source_height_m: float = 50.0
    source_excess_K: float = 1.0
    source_relative_humidity: float = 0.78
    source_noise_K: float = 0.3
    sounding: Sounding = field(default_factory=Sounding)
    # Transport: eddy viscosity and diffusivity between particles, entrainment of environment air at the surface.
    viscosity_m2_s: float = 20.0
    thermal_diffusivity_m2_s: float = 20.0
    entrainment_per_s: float = 0.015
    surface_drag_per_s: float = 0.01
    # Solver (DFSPH): time step by CFL, average density error bound of the constant-density solve.
    cfl: float = 0.5
    max_dt_s: float = 5.0
    max_density_error: float = 1e-3
    max_density_error_peak: float = 1e-2
    max_divergence_error: float = 1e-3
    max_iterations: int = 100

    @rule("particles", f"particles x frames <= {MAX_PARTICLE_FRAMES} (20 GiB of frames, an hour of simulation).")
    def _size(self) -> str | None:
        size = self.particles * self.frames
        if size <= MAX_PARTICLE_FRAMES:
            return None
        return (f"particles x frames <= {MAX_PARTICLE_FRAMES:,} ({self.particles:,} x {self.frames:,} = {size:,}: "
                f"{20 * size / 2**30:,.0f} GiB of frames and hours of simulation)")

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(self.frame_dt_s > 0, "frame_dt_s", self.frame_dt_s, "> 0 seconds")
        _check(self.spacing_m > 0, "spacing_m", self.spacing_m, "> 0 metres")
        _check(self.source_radius_start_m >= self.spacing_m, "source_radius_start_m", self.source_radius_start_m,
               ">= spacing_m")
        _check(self.source_radius_m >= self.source_radius_start_m, "source_radius_m", self.source_radius_m,
               ">= source_radius_start_m")
        _check(self.source_height_m >= 0, "source_height_m", self.source_height_m, ">= 0 metres")
        _check(0 < self.source_relative_humidity <= 1, "source_relative_humidity", self.source_relative_humidity,
               "in (0, 1]")
        _check(0 <= self.sounding.relative_humidity <= 1, "sounding.relative_humidity",
               self.sounding.relative_humidity, "in [0, 1]")
        heights = self.sounding.heights_m
        _check(len(heights) >= 2 and len(heights) == len(self.sounding.temperatures_K), "sounding.heights_m",
               heights, "at least two heights, one per temperature")
        _check(all(b > a for a, b in zip(heights, heights[1:])), "sounding.heights_m", heights, "increasing")
        _check(0 < self.cfl <= 1, "cfl", self.cfl, "in (0, 1]")
        _check(self.max_dt_s > 0, "max_dt_s", self.max_dt_s, "> 0 seconds")
        for name in ("viscosity_m2_s", "thermal_diffusivity_m2_s", "entrainment_per_s", "surface_drag_per_s"):
            _check(getattr(self, name) >= 0, name, getattr(self, name), ">= 0")
        for name in ("max_density_error", "max_density_error_peak", "max_divergence_error"):
            _check(0 < getattr(self, name) < 0.1, name, getattr(self, name), "in (0, 0.1)")
        _check(self.max_iterations >= 1, "max_iterations", self.max_iterations, "an integer >= 1")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PrimitiveParams":
        data = dict(data)
        sounding = data.pop("sounding", {})
        sounding = {k: tuple(v) if isinstance(v, list) else v for k, v in sounding.items()}
        return cls(sounding=Sounding(**sounding), **data)

    def digest(self) -> str:
        """Short stable hash of the parameters, used to name cached primitive sets."""
        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _check(ok: bool, name: str, value: object, expected: str) -> None:
    check(ok, "primitive", name, value, expected)
