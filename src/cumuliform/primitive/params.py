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

from .thermo import CP_DRY, GRAVITY, R_DRY, pressure_at, saturation_mixing_ratio

REFERENCE_PRESSURE = 100_000.0
"""p0 of the potential temperature (Pa)."""
KAPPA = R_DRY / CP_DRY


@dataclass(frozen=True)
class Sounding:
    """The environment: temperature and relative humidity at a few heights above ground (K, fraction, m).

    Both are linear between knots. Above the last knot the temperature keeps the last layer's lapse rate (make
    it isothermal for a stratosphere) and the humidity stays at its last value. An inversion is a layer whose
    temperature rises with height; the tropopause is where the lapse rate drops to 2 K/km for good (the WMO's
    definition, see ``tropopause_m``). ``relative_humidity`` is one value for the whole column or one per knot.
    """

    # A well-mixed boundary layer (9.4 K/km, nearly dry adiabatic), a conditionally unstable troposphere
    # (6.5 K/km) and a stable layer (1 K/km) above 4.5 km that caps the towers.
    heights_m: tuple[float, ...] = (0.0, 700.0, 4500.0, 6000.0)
    temperatures_K: tuple[float, ...] = (300.0, 293.4, 268.7, 267.2)
    relative_humidity: float | tuple[float, ...] = 0.6
    surface_pressure_Pa: float = 100_000.0
    scale_height_m: float = 8_500.0
    name: str = "summer cumulus day (cumuliform's default)"

    @classmethod
    def from_potential_temperature(cls, name: str, heights_m: tuple[float, ...], theta_K: tuple[float, ...],
                                   vapour_g_kg: tuple[float, ...], surface_pressure_Pa: float = 100_000.0
                                   ) -> "Sounding":
        """A sounding from the form the literature gives: potential temperature and vapour mixing ratio at knots.

        Pressure follows from hydrostatic balance (the Exner function falls by g / (c_p theta) per metre, theta
        linear between knots), temperature is theta times the Exner function; the scale height is the
        least-squares fit of ln p. Relative humidity is taken against that fitted pressure, so the vapour the
        solver sees at each knot is the one given.
        """
        z = np.asarray(heights_m, np.float64)
        fine = np.linspace(z[0], z[-1], max(int((z[-1] - z[0]) / 5.0), 1) + 1)
        inverse = 1.0 / np.interp(fine, z, theta_K)
        integral = np.concatenate([[0.0], np.cumsum(0.5 * (inverse[1:] + inverse[:-1]) * np.diff(fine))])
        exner = (surface_pressure_Pa / REFERENCE_PRESSURE) ** KAPPA - GRAVITY / CP_DRY * integral
        log_ratio = np.log(exner / exner[0]) / KAPPA  # ln(p / p_s)
        scale_height = -float(np.sum(fine ** 2) / np.sum(fine * log_ratio))
        temperatures = np.asarray(theta_K) * np.interp(z, fine, exner)
        rh = [min(q / 1000.0 / saturation_mixing_ratio(t, pressure_at(h, surface_pressure_Pa, scale_height)), 1.0)
              for q, t, h in zip(vapour_g_kg, temperatures, z)]
        return cls(heights_m=tuple(float(v) for v in z), temperatures_K=tuple(round(float(t), 2) for t in temperatures),
                   relative_humidity=tuple(round(float(r), 4) for r in rh), surface_pressure_Pa=surface_pressure_Pa,
                   scale_height_m=round(scale_height, 1), name=name)

    def knots(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.heights_m, np.float64), np.asarray(self.temperatures_K, np.float64)

    def humidity_knots(self) -> np.ndarray:
        """Relative humidity at every knot (a single value repeated)."""
        rh = np.asarray(self.relative_humidity, np.float64)
        return np.full(len(self.heights_m), float(rh)) if rh.ndim == 0 else rh

    def environment(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Temperature (K) and vapour mixing ratio (kg/kg) at heights z: the profiles the solver's kernels use."""
        z = np.atleast_1d(np.asarray(z, np.float64))
        heights, temps = self.knots()
        slope = (temps[-1] - temps[-2]) / (heights[-1] - heights[-2])
        te = np.where(z > heights[-1], temps[-1] + slope * (z - heights[-1]), np.interp(z, heights, temps))
        rh = np.interp(z, heights, self.humidity_knots())
        qe = np.array([r * saturation_mixing_ratio(t, pressure_at(h, self.surface_pressure_Pa, self.scale_height_m))
                       for r, t, h in zip(rh, te, z)])
        return te, qe

    def lapse_rates_K_per_km(self) -> np.ndarray:
        """-dT/dz of each layer between knots; negative in an inversion."""
        z, t = self.knots()
        return -np.diff(t) / np.diff(z) * 1000.0

    def inversions(self) -> list[tuple[float, float]]:
        """(bottom, top) heights of the layers whose temperature rises with height."""
        z = self.heights_m
        return [(z[k], z[k + 1]) for k, rate in enumerate(self.lapse_rates_K_per_km()) if rate < 0]

    def tropopause_m(self) -> float | None:
        """The WMO tropopause: the lowest knot above the boundary layer from which the lapse rate stays at or
        below 2 K/km up the whole rest of the sounding (its extrapolation included); None if there is none.

        The WMO also asks that the mean lapse rate within 2 km above stays below 2 K/km: with linear layers
        and the last one extrapolated, 'every layer above' implies it. Inversions lower down (a trade-wind
        inversion) are not tropopauses because the lapse rate recovers above them.
        """
        rates = self.lapse_rates_K_per_km()
        for k in range(1, len(rates)):
            if rates[k - 1] > 2.0 and np.all(rates[k:] <= 2.0):
                return float(self.heights_m[k])
        return None

    def validate(self) -> None:
        heights, temps = self.heights_m, self.temperatures_K
        _check(len(heights) >= 2 and len(heights) == len(temps), "sounding.heights_m", heights,
               "at least two heights, one per temperature")
        _check(all(b > a for a, b in zip(heights, heights[1:])), "sounding.heights_m", heights, "increasing")
        _check(all(150.0 < t < 350.0 for t in temps), "sounding.temperatures_K", temps, "kelvin in (150, 350)")
        rh = self.relative_humidity
        ok = (len(rh) == len(heights) if isinstance(rh, tuple) else isinstance(rh, (int, float)))
        _check(ok and all(0 <= v <= 1 for v in np.atleast_1d(rh)), "sounding.relative_humidity", rh,
               "one value in [0, 1], or one per height")
        _check(self.surface_pressure_Pa > 0, "sounding.surface_pressure_Pa", self.surface_pressure_Pa, "> 0 Pa")
        _check(self.scale_height_m > 0, "sounding.scale_height_m", self.scale_height_m, "> 0 metres")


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
    source_core_excess_K: float = 0.0  # extra excess at the centre, parabolic to zero at the rim (a warm core)
    source_duration_s: float | None = None  # None: the source emits until the last frame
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
        span = (self.frames - 1) * self.frame_dt_s
        _check(self.source_duration_s is None or 0 < self.source_duration_s <= span, "source_duration_s",
               self.source_duration_s, f"None or seconds in (0, {span:g}] (the animation's length)")
        _check(self.source_height_m >= 0.5 * self.spacing_m, "source_height_m", self.source_height_m,
               ">= half the spacing (the solver's floor)")
        _check(0 < self.source_relative_humidity <= 1, "source_relative_humidity", self.source_relative_humidity,
               "in (0, 1]")
        self.sounding.validate()
        _check(0 < self.cfl <= 1, "cfl", self.cfl, "in (0, 1]")
        _check(self.max_dt_s > 0, "max_dt_s", self.max_dt_s, "> 0 seconds")
        for name in ("viscosity_m2_s", "thermal_diffusivity_m2_s", "entrainment_per_s", "surface_drag_per_s"):
            _check(getattr(self, name) >= 0, name, getattr(self, name), ">= 0")
        for name in ("max_density_error", "max_density_error_peak", "max_divergence_error"):
            _check(0 < getattr(self, name) < 0.1, name, getattr(self, name), "in (0, 0.1)")
        _check(self.max_iterations >= 1, "max_iterations", self.max_iterations, "an integer >= 1")

    def source_air(self) -> tuple[float, float]:
        """Temperature (K) and vapour mixing ratio (kg/kg) of the air the source emits, before its noise."""
        s = self.sounding
        te, _ = s.environment(np.array([self.source_height_m]))
        t = float(te[0]) + self.source_excess_K
        return t, self.source_relative_humidity * saturation_mixing_ratio(
            t, pressure_at(self.source_height_m, s.surface_pressure_Pa, s.scale_height_m))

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
