"""Moist thermodynamics: the saturation curve, latent heat, dry and moist adiabatic lapse rates."""

import numpy as np
import pytest

from cumuliform.primitive import sph
from cumuliform.primitive.thermo import (CP_DRY, DRY_LAPSE, EPSILON, GRAVITY, LATENT_HEAT, R_DRY,
                                         environment_humidity, environment_temperature, pressure_at, saturation_adjustment,
                                         saturation_mixing_ratio, saturation_vapour_pressure)


@pytest.mark.parametrize("celsius, pascal", [(0.0, 611.2), (10.0, 1228.1), (20.0, 2339.3), (30.0, 4246.0)])
def test_saturation_vapour_pressure_matches_tables(celsius, pascal):
    # Reference values: the WMO / Smithsonian tables of saturation vapour pressure over water.
    assert saturation_vapour_pressure(273.15 + celsius) == pytest.approx(pascal, rel=5e-3)


def test_condensation_heats_by_latent_heat_over_cp():
    t0, p = 290.0, 90_000.0
    qv0 = 1.3 * saturation_mixing_ratio(t0, p)
    t1, qv1, qc1 = saturation_adjustment(t0, qv0, 0.0, p)
    condensed = qc1
    assert condensed > 0
    assert qv0 - qv1 == pytest.approx(condensed, rel=1e-9)  # water is conserved
    assert t1 - t0 == pytest.approx(LATENT_HEAT / CP_DRY * condensed, rel=0.02)
    assert qv1 == pytest.approx(saturation_mixing_ratio(t1, p), rel=1e-3)  # ends saturated


def test_evaporation_cools_and_is_limited_by_cloud_water():
    t0, p = 290.0, 90_000.0
    qv0 = 0.5 * saturation_mixing_ratio(t0, p)
    t1, qv1, qc1 = saturation_adjustment(t0, qv0, 1e-4, p)
    assert qc1 == 0.0
    assert qv1 - qv0 == pytest.approx(1e-4, rel=1e-9)
    assert t0 - t1 == pytest.approx(LATENT_HEAT / CP_DRY * 1e-4, rel=0.02)
    # subsaturated, cloud-free air is left alone
    assert saturation_adjustment(t0, qv0, 0.0, p) == (t0, qv0, 0.0)


def _lift(temperature, vapour, z0=100.0, speed=5.0, steps=200, dt=1.0):
    """Carry one particle up at a fixed speed through the solver's advance kernel; returns its path."""
    x, y, z = (np.array([v], np.float32) for v in (0.0, 0.0, z0))
    vx, vy, vz = (np.array([v], np.float32) for v in (0.0, 0.0, speed))
    t, qv, qc = (np.array([v], np.float32) for v in (temperature, vapour, 0.0))
    path = []
    for _ in range(steps):
        sph.advance(x, y, z, vx, vy, vz, t, qv, qc, dt, 0.0, 100_000.0, 8_500.0)
        path.append((float(z[0]), float(t[0]), float(qc[0])))
    return np.array(path)


def test_dry_particle_cools_at_the_dry_adiabatic_lapse_rate():
    path = _lift(300.0, 0.0)
    slope = np.polyfit(path[:, 0], path[:, 1], 1)[0]
    assert -slope == pytest.approx(GRAVITY / CP_DRY, rel=1e-3)
    assert -slope * 1000 == pytest.approx(9.77, abs=0.01)  # K per km
    assert np.all(path[:, 2] == 0)


def test_saturated_particle_cools_at_the_moist_adiabatic_lapse_rate():
    t0, z0 = 290.0, 1000.0
    qs = saturation_mixing_ratio(t0, pressure_at(z0, 100_000.0, 8_500.0))
    path = _lift(t0, qs, z0=z0, steps=60, dt=1.0)  # 300 m of ascent
    slope = -np.polyfit(path[:, 0], path[:, 1], 1)[0]
    t_mid = path[len(path) // 2, 1]
    q_mid = saturation_mixing_ratio(t_mid, pressure_at(path[len(path) // 2, 0], 100_000.0, 8_500.0))
    # The textbook pseudo-adiabatic lapse rate (AMS glossary), an independent formula.
    moist = GRAVITY * (1 + LATENT_HEAT * q_mid / (R_DRY * t_mid)) / (
        CP_DRY + LATENT_HEAT ** 2 * q_mid * EPSILON / (R_DRY * t_mid ** 2))
    assert slope == pytest.approx(moist, rel=0.05)
    assert slope < 0.7 * DRY_LAPSE  # latent heat makes saturated air cool much slower
    assert path[-1, 2] > 0  # and it carries cloud water


def test_environment_sounding_is_piecewise_linear_and_extrapolates():
    heights = np.array([0.0, 1000.0, 2000.0])
    temps = np.array([300.0, 290.0, 285.0])
    assert environment_temperature(500.0, heights, temps) == pytest.approx(295.0)
    assert environment_temperature(1500.0, heights, temps) == pytest.approx(287.5)
    assert environment_temperature(3000.0, heights, temps) == pytest.approx(280.0)  # last slope continues


def test_environment_humidity_is_piecewise_linear_and_constant_beyond_the_knots():
    heights = np.array([0.0, 520.0, 1480.0, 2000.0])
    humidity = np.array([0.76, 0.94, 0.79, 0.28])
    z = np.concatenate([np.linspace(-100.0, 2500.0, 541), heights])
    expected = np.interp(z, heights, humidity)  # NumPy's interpolation is constant beyond the ends
    assert [environment_humidity(v, heights, humidity) for v in z] == pytest.approx(expected, abs=1e-12)
    # a constant profile stays exactly constant (the default primitive's humidity, bit for bit)
    flat = np.full(4, 0.6)
    assert {environment_humidity(v, heights, flat) for v in z} == {0.6}
