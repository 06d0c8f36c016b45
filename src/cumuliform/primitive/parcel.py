"""Parcel theory for a sounding: lift the source's air without mixing and read off where a cloud can live.

The undiluted parcel is the textbook way to characterise a sounding (its lifting condensation level, level of
free convection, level of neutral buoyancy, CAPE and CIN). It uses the solver's own thermodynamics (dry
adiabatic cooling, saturation adjustment, Boussinesq buoyancy with cloud-water loading), so it is the upper
bound of what the simulation can do: entrainment only lowers the top and raises the base.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import PrimitiveParams, Sounding
from .primitive_set import CLOUDY
from .thermo import DRY_LAPSE, GRAVITY, VIRTUAL_FACTOR, pressure_at, saturation_adjustment


@dataclass(frozen=True)
class ParcelAscent:
    """A parcel's path: heights (m), its temperature (K), cloud water (kg/kg) and buoyancy (m/s^2)."""

    heights_m: np.ndarray
    temperature_K: np.ndarray
    cloud_water: np.ndarray
    buoyancy_m_s2: np.ndarray

    @property
    def lcl_m(self) -> float | None:
        """Lifting condensation level: where the parcel first carries cloud water."""
        cloudy = np.flatnonzero(self.cloud_water > CLOUDY)
        return float(self.heights_m[cloudy[0]]) if cloudy.size else None

    @property
    def lfc_m(self) -> float | None:
        """Level of free convection: the first height at or above the LCL where the parcel is buoyant."""
        lcl = self.lcl_m
        if lcl is None:
            return None
        free = np.flatnonzero((self.heights_m >= lcl) & (self.buoyancy_m_s2 > 0))
        return float(self.heights_m[free[0]]) if free.size else None

    @property
    def lnb_m(self) -> float | None:
        """Level of neutral buoyancy: where the buoyant layer above the LFC ends (the anvil's level)."""
        lfc = self.lfc_m
        if lfc is None:
            return None
        above = np.flatnonzero((self.heights_m > lfc) & (self.buoyancy_m_s2 <= 0))
        return float(self.heights_m[above[0]]) if above.size else float(self.heights_m[-1])

    def _integral(self, mask: np.ndarray) -> float:
        b = np.where(mask, self.buoyancy_m_s2, 0.0)
        return float(np.sum(0.5 * (b[1:] + b[:-1]) * np.diff(self.heights_m)))

    @property
    def cape_J_kg(self) -> float:
        """Convective available potential energy: the buoyancy integrated from the LFC to the LNB."""
        lfc, lnb = self.lfc_m, self.lnb_m
        if lfc is None:
            return 0.0
        z = self.heights_m
        return self._integral((z >= lfc) & (z <= lnb) & (self.buoyancy_m_s2 > 0))

    @property
    def cin_J_kg(self) -> float:
        """Convective inhibition: the negative buoyancy the parcel must cross below the LFC (a positive number)."""
        top = self.lfc_m if self.lfc_m is not None else self.heights_m[-1]
        return -self._integral((self.heights_m <= top) & (self.buoyancy_m_s2 < 0))

    def summary(self) -> dict[str, float | None]:
        return {"lcl_m": self.lcl_m, "lfc_m": self.lfc_m, "lnb_m": self.lnb_m,
                "cape_J_kg": round(self.cape_J_kg, 1), "cin_J_kg": round(self.cin_J_kg, 1) + 0.0}  # no -0.0


def lift_parcel(sounding: Sounding, height_m: float, temperature_K: float, vapour: float,
                top_m: float = 16_000.0, step_m: float = 10.0) -> ParcelAscent:
    """Lift a parcel from ``height_m`` to ``top_m`` without mixing: dry cooling, then condensation with latent
    heat; the cloud water stays in the parcel and weighs on it, as in the solver (no rain)."""
    z = np.arange(height_m, top_m + 0.5 * step_m, step_m)
    te, qe = sounding.environment(z)
    t, qv, qc = float(temperature_K), float(vapour), 0.0
    temps, clouds, buoy = np.empty_like(z), np.empty_like(z), np.empty_like(z)
    for k, height in enumerate(z):
        if k:
            t -= DRY_LAPSE * (height - z[k - 1])
        p = pressure_at(height, sounding.surface_pressure_Pa, sounding.scale_height_m)
        t, qv, qc = saturation_adjustment(t, qv, qc, p)
        tv, tve = t * (1.0 + VIRTUAL_FACTOR * qv), te[k] * (1.0 + VIRTUAL_FACTOR * qe[k])
        temps[k], clouds[k], buoy[k] = t, qc, GRAVITY * ((tv - tve) / tve - qc)
    return ParcelAscent(z, temps, clouds, buoy)


def source_parcel(params: PrimitiveParams, top_m: float = 16_000.0) -> ParcelAscent:
    """The ascent of the source's air (without its random noise) through the primitive's sounding."""
    return lift_parcel(params.sounding, params.source_height_m, *params.source_air(), top_m)
