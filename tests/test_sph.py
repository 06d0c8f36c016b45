"""The DFSPH solver: kernel, rest state, incompressibility, buoyancy."""

import math

import numpy as np
import pytest

from cumuliform.primitive import sph
from cumuliform.primitive.params import PrimitiveParams, Sounding
from cumuliform.primitive.simulate import REST_DENSITY, PrimitiveSimulation, lattice_mass
from cumuliform.primitive.thermo import DRY_LAPSE


def test_kernel_integrates_to_one_and_gradient_is_its_derivative():
    h = 2.0
    r = np.linspace(0.0, h, 20001)
    integral = np.trapezoid([4 * math.pi * x * x * sph.kernel(x, h) for x in r], r)
    assert integral == pytest.approx(1.0, rel=1e-6)
    for x in (0.3, 0.9, 1.0, 1.4, 1.9):
        numeric = (sph.kernel(x + 1e-6, h) - sph.kernel(x - 1e-6, h)) / 2e-6
        assert sph.kernel_gradient_factor(x, h) * x == pytest.approx(numeric, rel=1e-5)


def _block(spacing, n, centre):
    g = (np.arange(n) - (n - 1) / 2) * spacing
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3) + np.asarray(centre)


NEUTRAL = Sounding(heights_m=(0.0, 10_000.0), temperatures_K=(300.0, 300.0 - DRY_LAPSE * 10_000.0),
                   relative_humidity=0.0)
"""Dry air in a dry-adiabatic environment: neutral stratification (moist air would diffuse vapour upward)."""


def _neutral_block(height, **params):
    """A 10^3 lattice block of dry air at rest at the environment's temperature in the neutral sounding."""
    params = PrimitiveParams(particles=1000, sounding=NEUTRAL, **params)
    sim = PrimitiveSimulation(params, emit=False)
    points = _block(params.spacing_m, 10, (0.0, 0.0, height))
    te, qe = sim.environment(points[:, 2])
    sim.place(points, te, qe)
    return params, sim, points


def test_block_at_rest_in_neutral_conditions_stays_at_rest_and_incompressible():
    params, sim, points = _neutral_block(2000.0)
    sim.vmax = 0.5  # CFL steps of 50 s would be capped at max_dt_s
    sim.advance_to(600.0)
    P = sim.particles
    speed = np.sqrt(P.vx ** 2 + P.vy ** 2 + P.vz ** 2)
    # float32 temperatures round to 1.5e-5 K at 300 K, a buoyancy of up to 5e-7 m/s^2 that neutral air never
    # damps: after ten minutes at most 3e-4 m/s and 0.1-0.2 m. An imbalance of 0.01 K would give 0.2 m/s and 60 m.
    assert speed.max() < 1e-3
    order = np.argsort(P.ident)
    moved = np.sqrt((P.x[order] - points[:, 0]) ** 2 + (P.y[order] - points[:, 1]) ** 2
                    + (P.z[order] - points[:, 2]) ** 2).max()
    assert moved < 0.5  # metres, in a block 500 m wide
    # Interior particles sit at the rest density: the solver's peak bound holds with margin.
    assert sim.compression["worst"] <= params.max_density_error_peak
    assert np.median(P.density) == pytest.approx(REST_DENSITY, rel=1e-3)


def _bubble_rise(excess_k, seconds=120.0):
    params = PrimitiveParams(particles=800)
    sim = PrimitiveSimulation(params, emit=False)
    points = _block(params.spacing_m, 9, (0.0, 0.0, 2000.0))
    points = points[np.linalg.norm(points - [0.0, 0.0, 2000.0], axis=1) <= 4.5 * params.spacing_m]
    te, qe = sim.environment(points[:, 2])
    sim.place(points, te + excess_k, 0.5 * qe)  # dry enough not to condense
    sim.vmax = 0.5
    sim.advance_to(seconds)
    P = sim.particles
    return float(P.z[: P.n].mean() - points[:, 2].mean())


def test_warm_bubble_rises_and_neutral_bubble_does_not():
    # The neutral bubble has the environment's virtual temperature: half its vapour, a little warmer.
    te, qe = PrimitiveSimulation(PrimitiveParams(), emit=False).environment(np.array([2000.0]))
    neutral_excess = float(te[0] * 0.608 * 0.5 * qe[0] / (1 + 0.608 * 0.5 * qe[0]))
    warm = _bubble_rise(neutral_excess + 2.0)
    neutral = _bubble_rise(neutral_excess)
    # 2 K of excess: g dT/T = 0.07 m/s^2, so about 0.5 a t^2 = 480 m without drag or mixing.
    assert warm > 100.0
    assert abs(neutral) < 5.0


def test_pressure_forces_conserve_momentum():
    rng = np.random.default_rng(0)
    params = PrimitiveParams(particles=1000, sounding=NEUTRAL, surface_drag_per_s=0.0)
    sim = PrimitiveSimulation(params, emit=False)
    points = _block(params.spacing_m * 0.85, 10, (0.0, 0.0, 1000.0)) + rng.normal(0, 2.0, (1000, 3))
    te, qe = sim.environment(points[:, 2])
    sim.place(points, te, qe, velocities=rng.normal(0, 1.0, (1000, 3)))
    P = sim.particles
    before = np.array([P.vx.sum(), P.vy.sum(), P.vz.sum()], np.float64)
    sim.step(1.0)  # compressed by 15 %: the pressure solve does real work
    after = np.array([P.vx.sum(), P.vy.sum(), P.vz.sum()], np.float64)
    # pressure and viscosity are pairwise antisymmetric; no drag, and no buoyancy in neutral dry air
    assert sim.iterations["density"] >= 2
    speed_sum = np.abs(np.stack([P.vx, P.vy, P.vz])).sum()
    assert np.abs(after - before).max() < 1e-5 * speed_sum


def test_lattice_mass_gives_rest_density():
    params, sim, points = _neutral_block(1000.0)
    sim.step(0.1)
    P = sim.particles
    centre = np.argmin(np.linalg.norm(points - points.mean(axis=0), axis=1))
    assert P.density[np.flatnonzero(P.ident == centre)[0]] == pytest.approx(REST_DENSITY, rel=1e-5)
    assert lattice_mass(params.spacing_m, 2 * params.spacing_m) > 0
