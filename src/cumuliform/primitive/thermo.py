"""Moist thermodynamics of air parcels: saturation, condensation with latent heat, the stratified environment.

All functions are small compiled kernels on scalars so the SPH passes can call them per particle.
Units: kelvin, pascal, metres, mixing ratios in kg/kg.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

GRAVITY = 9.81  # m s^-2
CP_DRY = 1004.0  # J kg^-1 K^-1, specific heat of dry air at constant pressure
R_DRY = 287.04  # J kg^-1 K^-1
R_VAPOUR = 461.5  # J kg^-1 K^-1
LATENT_HEAT = 2.5e6  # J kg^-1, vaporisation at 0 C
EPSILON = R_DRY / R_VAPOUR  # 0.622, ratio of molar masses
DRY_LAPSE = GRAVITY / CP_DRY  # K m^-1, the dry adiabatic lapse rate Gamma (9.77 K/km)
VIRTUAL_FACTOR = 1.0 / EPSILON - 1.0  # 0.608: T_v = T (1 + 0.608 q_v)


@njit(cache=True, fastmath=True)
def saturation_vapour_pressure(temperature: float) -> float:
    """Bolton's (1980) fit of the Clausius-Clapeyron curve over water, Pa (0.1 % from -30 to 35 C)."""
    celsius = temperature - 273.15
    return 611.2 * math.exp(17.67 * celsius / (celsius + 243.5))


@njit(cache=True, fastmath=True)
def saturation_mixing_ratio(temperature: float, pressure: float) -> float:
    es = saturation_vapour_pressure(temperature)
    es = min(es, 0.5 * pressure)  # keeps the ratio finite for absurdly hot parcels
    return EPSILON * es / (pressure - es)


@njit(cache=True, fastmath=True)
def pressure_at(z: float, surface_pressure: float, scale_height: float) -> float:
    """Hydrostatic pressure of an isothermal-scale-height atmosphere."""
    return surface_pressure * math.exp(-z / scale_height)


@njit(cache=True, fastmath=True)
def saturation_adjustment(temperature: float, vapour: float, cloud: float, pressure: float) -> tuple[float, float, float]:
    """Condense supersaturated vapour (or evaporate cloud water into subsaturated air) at constant enthalpy.

    Returns (temperature, vapour, cloud) after adjustment. Every kg/kg condensed heats the parcel by exactly
    L/cp, so the latent heat term Q C_c of eq. (2) is consistent with the condensed mass. Two Newton steps on
    q_v - q_s(T) bring the parcel to saturation within 1e-4 of q_s.
    """
    for _ in range(2):
        qs = saturation_mixing_ratio(temperature, pressure)
        dqs_dt = qs * LATENT_HEAT / (R_VAPOUR * temperature * temperature)
        delta = (vapour - qs) / (1.0 + LATENT_HEAT / CP_DRY * dqs_dt)
        if delta < 0.0:
            delta = max(delta, -cloud)  # evaporation is limited by the cloud water present
        if delta == 0.0:
            break
        vapour -= delta
        cloud += delta
        temperature += LATENT_HEAT / CP_DRY * delta
    return temperature, vapour, max(cloud, 0.0)


@njit(cache=True, fastmath=True)
def environment_temperature(z: float, knot_heights: np.ndarray, knot_temperatures: np.ndarray) -> float:
    """Piecewise-linear sounding T_e(z); beyond the last knot the last layer's lapse rate continues."""
    n = knot_heights.shape[0]
    k = 0
    while k < n - 2 and z > knot_heights[k + 1]:
        k += 1
    slope = (knot_temperatures[k + 1] - knot_temperatures[k]) / (knot_heights[k + 1] - knot_heights[k])
    return knot_temperatures[k] + slope * (z - knot_heights[k])


@njit(cache=True, fastmath=True)
def environment_humidity(z: float, knot_heights: np.ndarray, knot_humidities: np.ndarray) -> float:
    """Piecewise-linear relative humidity of the sounding; constant beyond its first and last knots (a linear
    extrapolation would leave [0, 1])."""
    n = knot_heights.shape[0]
    if z <= knot_heights[0]:
        return knot_humidities[0]
    if z >= knot_heights[n - 1]:
        return knot_humidities[n - 1]
    k = 0
    while z > knot_heights[k + 1]:
        k += 1
    slope = (knot_humidities[k + 1] - knot_humidities[k]) / (knot_heights[k + 1] - knot_heights[k])
    return knot_humidities[k] + slope * (z - knot_heights[k])
