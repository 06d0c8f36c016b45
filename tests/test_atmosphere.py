"""Tests of the vapour-particle stage (SPEC section 3): eq. (3)-(9), condensation, exact replay."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from cumuliform.atmosphere import (
    AtmosphereParams,
    condensation_height,
    environment_temperature,
    euler_step,
    expected_counts,
    generate,
    simulate,
)
from cumuliform.noise import fbm_noise
from cumuliform.wind import WindProfile

N_STEPS = 600  # every default particle condenses by step ~400


@pytest.fixture(scope="module")
def density() -> np.ndarray:
    return fbm_noise((32, 32), 3.0, seed=3)


@pytest.fixture(scope="module", params=["jitter", "paper"])
def default_run(request, density):
    return simulate(AtmosphereParams(height_spread=request.param), density, N_STEPS, seed=11)


def sequential(params: AtmosphereParams, z0, tv0, n_steps: int):
    """The plain step-by-step run from t0: (z, Uz, Tv) at every step, shape (n_steps + 1, k)."""
    z, uz, tv = z0.copy(), np.zeros_like(z0), tv0.copy()
    out = [np.stack([z, uz, tv])]
    for _ in range(n_steps):
        z, uz, tv = euler_step(params, z, uz, tv)
        out.append(np.stack([z, uz, tv]))
    path = np.stack(out)
    return path[:, 0], path[:, 1], path[:, 2]


def counts_per_cell(vapour, shape) -> np.ndarray:
    ny, nx = shape
    return np.bincount(vapour.cell_iy.astype(np.int64) * nx + vapour.cell_ix, minlength=ny * nx).reshape(shape)


# --- generation, eq. (3)-(5) --------------------------------------------------------------------------------


def test_counts_follow_eq3_exactly_when_integer():
    density = np.tile(np.array([0.0, 0.25, 0.5, 0.75, 1.0]), (8, 2))  # Wp = 2, 3, 4, 5, 6
    params = AtmosphereParams(Wp_min=2.0, Wp_max=6.0)
    vapour = generate(params, density, np.random.default_rng(0))
    np.testing.assert_array_equal(counts_per_cell(vapour, density.shape), 2 + 4 * density)


def test_counts_follow_eq3_in_expectation_when_fractional():
    density = fbm_noise((64, 64), 2.7, seed=5)
    params = AtmosphereParams(Wp_min=0.5, Wp_max=2.2)
    wp = expected_counts(params, density)
    counts = counts_per_cell(generate(params, density, np.random.default_rng(1)), density.shape)
    assert np.all((counts == np.floor(wp)) | (counts == np.ceil(wp)))
    frac = wp - np.floor(wp)
    sigma = math.sqrt(float(np.sum(frac * (1 - frac))))
    assert abs(counts.sum() - wp.sum()) < 4 * sigma


def test_positions_are_uniform_inside_their_cell(density):
    params = AtmosphereParams(cell_size_m=40.0, Wp_min=3.0, Wp_max=3.0)
    vapour = generate(params, density, np.random.default_rng(2))
    np.testing.assert_array_equal(np.floor(vapour.x / 40.0), vapour.cell_ix)
    np.testing.assert_array_equal(np.floor(vapour.y / 40.0), vapour.cell_iy)
    offsets = np.concatenate([vapour.x / 40.0 - vapour.cell_ix, vapour.y / 40.0 - vapour.cell_iy])
    assert abs(offsets.mean() - 0.5) < 0.02 and abs(offsets.var() - 1 / 12) < 0.005


def test_paper_heights_and_temperatures_follow_eq4_eq5(density):
    params = AtmosphereParams(height_spread="paper")
    vapour = generate(params, density, np.random.default_rng(3))
    f = density[vapour.cell_iy, vapour.cell_ix]
    np.testing.assert_allclose(vapour.z, 100.0 + 400.0 * f, rtol=0, atol=1e-9)
    np.testing.assert_allclose(vapour.tv, 30.0 - 4.0 * f, rtol=0, atol=1e-9)


def test_jitter_heights_spread_around_eq4_and_temperatures_follow_eq5(density):
    params = AtmosphereParams()
    vapour = generate(params, density, np.random.default_rng(3))
    f = density[vapour.cell_iy, vapour.cell_ix]
    offset = vapour.z - (100.0 + 400.0 * f)
    assert np.all(np.abs(offset) <= 100.0 + 1e-9)
    assert vapour.z.min() >= 100.0 and vapour.z.max() <= 500.0
    assert offset.std() > 40.0  # a real spread: uniform +-100 m has std 58 m before truncation
    np.testing.assert_allclose(vapour.tv, 30.0 - 4.0 * (vapour.z - 100.0) / 400.0, rtol=0, atol=1e-9)
    paper = generate(dataclasses.replace(params, height_spread="paper"), density, np.random.default_rng(3))
    np.testing.assert_array_equal(vapour.x, paper.x)  # same particles, only the heights differ


# --- the rise, eq. (6)-(9) ----------------------------------------------------------------------------------


def test_one_euler_step_matches_eq7_by_hand():
    params = AtmosphereParams(Tsl_max_C=20.0, Cb_N_per_C=2.0, m_kg=0.5, g_m_s2=1.0, dt_s=2.0, Tdp_C=10.0)
    z, uz, tv = euler_step(params, np.array([1000.0, 1000.0, 1000.0]), np.array([3.0, 3.0, 3.0]),
                           np.array([18.0, 10.0, 9.0]))
    # Te = 20 - 6.4 = 13.6; f = 2 (Tv - 13.6) - 0.5; Uz += 2 f / 0.5; z += 2 * 3 (old velocity);
    # Tv -= C * 6 m with C = 10 C/km for Tv >= Tdp (18 and exactly 10) and 6 C/km for Tv = 9 < Tdp.
    np.testing.assert_allclose(uz, [3 + 4 * 8.3, 3 + 4 * (-7.7), 3 + 4 * (-9.7)], rtol=1e-12)
    np.testing.assert_allclose(z, [1006.0, 1006.0, 1006.0], rtol=1e-15)
    np.testing.assert_allclose(tv, [18 - 0.06, 10 - 0.06, 9 - 0.036], rtol=1e-12)


def test_first_step_does_not_move_because_position_uses_old_velocity():
    z, uz, _ = euler_step(AtmosphereParams(), np.array([200.0]), np.array([0.0]), np.array([29.0]))
    assert z[0] == 200.0 and uz[0] > 0


def test_environment_cools_6_4_per_km():
    params = AtmosphereParams(Tsl_max_C=23.0)
    te = environment_temperature(params, np.array([0.0, 1000.0, 2500.0]))
    np.testing.assert_allclose(te, [23.0, 16.6, 7.0], rtol=1e-12)


def test_particle_cools_10_per_km_dry_and_6_per_km_condensed(default_run):
    record = default_run
    i = int(np.argmax(record.condensed_step))
    n = int(record.condensed_step[i])
    z, _, tv = sequential(record.params, record.z0[i : i + 1], record.tv0[i : i + 1], N_STEPS)
    z, tv = z[:, 0], tv[:, 0]
    dry = (tv[n] - tv[1]) / (z[n] - z[1])  # steps 1..n all used Tv(t) >= Tdp
    moist = (tv[-1] - tv[n + 1]) / (z[-1] - z[n + 1])
    assert z[n] - z[1] > 500 and z[-1] - z[n + 1] > 300
    assert dry == pytest.approx(-0.010, rel=1e-9)
    assert moist == pytest.approx(-0.006, rel=1e-9)


def test_condensation_happens_at_the_first_step_below_dew_point(density):
    params = AtmosphereParams(Tv_min_C=24.0)  # a sloped base: particles condense over a range of steps
    record = simulate(params, density, 450, seed=4)
    z, _, tv = sequential(params, record.z0, record.tv0, 450)
    below = tv < params.Tdp_C
    first = np.where(below.any(axis=0), below.argmax(axis=0), -1)
    np.testing.assert_array_equal(record.condensed_step, first)
    hit = first >= 0
    assert hit.sum() > 0.5 * hit.size and not hit.all()
    np.testing.assert_array_equal(record.condensation_height[hit], z[first[hit], np.flatnonzero(hit)])
    assert np.all(np.isnan(record.condensation_height[~hit]))
    np.testing.assert_array_equal(record.n_condensed, [(first[hit] <= t).sum() for t in range(451)])
    np.testing.assert_array_equal(record.n_vapour + record.n_condensed, record.n_particles)


def test_tv_equal_to_dew_point_is_not_yet_condensed():
    # Paper heights: the f = 1 cell starts at Pvz_max with Tv exactly Tv_min = Tdp (not below), and step 1 does
    # not move it (old velocity 0), so it condenses at step 2 (a cool environment keeps it rising); a start below
    # Tdp condenses at step 0.
    density = np.ones((8, 8))
    at = simulate(AtmosphereParams(height_spread="paper", Tv_min_C=21.0, Tsl_max_C=15.0), density, 5, seed=0)
    assert np.all(at.tv0 == 21.0) and np.all(at.condensed_step == 2)
    below = simulate(AtmosphereParams(height_spread="paper", Tv_min_C=20.5), density, 5, seed=0)
    assert np.all(below.condensed_step == 0) and np.all(below.n_condensed == below.n_particles)


def test_conditional_instability_decelerates_dry_accelerates_condensed(default_run):
    record = default_run
    for i in (int(np.argmin(record.condensed_step)), int(np.argmax(record.condensed_step))):
        n = int(record.condensed_step[i])
        _, uz, _ = sequential(record.params, record.z0[i : i + 1], record.tv0[i : i + 1], N_STEPS)
        accel = np.diff(uz[:, 0]) / record.params.dt_s  # accel[k] = f(k) / m
        change = np.diff(accel)
        assert np.all(change[1:n] < 0), "upward acceleration must fall while dry"
        assert np.all(change[n:] > 0), "and rise once condensed"
        assert np.all(uz[1:, 0] > 0)


def test_default_cloud_base_is_flat_at_the_dew_point_altitude(default_run):
    record = default_run
    params = record.params
    z_c = condensation_height(params, record.z0, record.tv0)
    np.testing.assert_allclose(z_c, 1000.0, rtol=0, atol=1e-9)  # the same for every particle
    assert record.z0.max() < 1000.0  # all start below the base
    assert 300 <= record.first_condensation_step <= 400  # the paper: condensation begins around step 350
    assert np.all(record.condensed_step >= 0)
    heights = record.condensation_height
    top_speed = record.state(int(record.condensed_step.max())).uz.max()
    assert heights.min() >= 1000.0 - 1e-9
    assert heights.max() <= 1000.0 + params.dt_s * top_speed  # at most one step's rise above z_c
    assert heights.max() <= 1005.0


def test_wind_moves_particles_horizontally_only(density):
    wind = WindProfile(speed_m_s=math.hypot(2.0, 1.0), direction_deg=math.degrees(math.atan2(2.0, -1.0)))
    calm = simulate(AtmosphereParams(), density, 50, seed=8)
    windy = simulate(AtmosphereParams(), density, 50, seed=8, wind=wind)
    shift = windy.positions(50) - calm.positions(50)
    np.testing.assert_allclose(shift[:, :2], np.broadcast_to([1000.0, -500.0], shift[:, :2].shape), atol=1e-6)
    np.testing.assert_array_equal(shift[:, 2], 0.0)


def test_sheared_wind_carries_each_particle_with_the_wind_at_its_height(density):
    """x(t) = x0 + sum over steps of u(z) dt with the height before each step; and a cloud base, once its particle
    condensed, moves with the wind at the condensation height only."""
    wind = WindProfile(speed_m_s=3.0, direction_deg=90.0, shear_per_km=4.0)  # along +x, 3 m/s + 4 m/s per km
    params = AtmosphereParams()
    steps = 420
    record = simulate(params, density, steps, seed=8, wind=wind)
    z, _, _ = sequential(params, record.z0, record.tv0, steps)
    u = 3.0 + 4.0 * z[:-1] / 1000.0  # the wind at each step's starting height
    expected_x = record.x0 + params.dt_s * u.sum(axis=0)
    np.testing.assert_allclose(record.positions(steps)[:, 0], expected_x, rtol=0, atol=1e-6)
    np.testing.assert_allclose(record.positions(steps)[:, 1], record.y0, rtol=0, atol=1e-9)
    condensed = np.flatnonzero(record.condensed_step >= 0)
    base = record.cloud_base_positions(steps, condensed)
    t_c = record.condensed_step[condensed]
    z_c = record.condensation_height[condensed]
    x_c = record.x0[condensed] + params.dt_s * np.array([u[:t, i].sum() for t, i in zip(t_c, condensed)])
    np.testing.assert_allclose(base[:, 0], x_c + (steps - t_c) * params.dt_s * (3.0 + 4.0 * z_c / 1000.0),
                               rtol=0, atol=1e-6)
    np.testing.assert_array_equal(base[:, 2], z_c)


# --- frame independence -------------------------------------------------------------------------------------


def test_replayed_positions_equal_the_sequential_run_exactly(density):
    params = AtmosphereParams(Tv_min_C=24.5)
    wind = WindProfile(heights_m=(0.0, 800.0, 3000.0), speeds_m_s=(1.0, 4.0, 9.0), directions_deg=(60.0, 80.0, 120.0))
    n_steps = 500
    record = simulate(params, density, n_steps, seed=9, checkpoint_every=7, wind=wind)
    z, uz, tv = sequential(params, record.z0, record.tv0, n_steps)
    drift = np.concatenate([np.zeros((1, record.n_particles, 2)),
                            np.cumsum(params.dt_s * wind.velocity(z[:-1]), axis=0)])  # the steps' wind, summed
    rng = np.random.default_rng(0)
    steps = np.concatenate([[0, n_steps, record.first_condensation_step], rng.integers(0, n_steps + 1, 12)])
    for t in rng.permutation(steps):
        t = int(t)
        expected = np.stack([record.x0 + drift[t, :, 0], record.y0 + drift[t, :, 1], z[t]], axis=1)
        np.testing.assert_allclose(record.positions(t), expected, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(record.positions(t)[:, 2], z[t])
        expected = record.positions(t)  # from here on: bit for bit, in any order and subset
        subset = rng.choice(record.n_particles, size=100, replace=False)
        np.testing.assert_array_equal(record.positions(t, subset), expected[subset])
        state = record.state(t)
        np.testing.assert_array_equal(state.positions, expected)
        np.testing.assert_array_equal(state.uz, uz[t])
        np.testing.assert_array_equal(state.tv, tv[t])
        ids = record.condensation_ids(t)
        assert ids.size == record.n_condensed[t]
        assert np.all(record.condensed_step[ids] <= t) and np.all(np.diff(record.condensed_step[ids]) >= 0)
        np.testing.assert_array_equal(record.condensation_positions(t), expected[ids])


def test_checkpoint_memory_is_40_bytes_per_condensation_particle_per_checkpoint(density):
    record = simulate(AtmosphereParams(), density, 450, seed=1, checkpoint_every=16)
    block_ends = [min(k * 16 + 15, 450) for k in range(len(record.checkpoints))]
    assert len(record.checkpoints) == 450 // 16 + 1
    assert record.checkpoint_nbytes == 40 * sum(int(record.n_condensed[e]) for e in block_ends)


def test_record_arrays_are_read_only(default_run):
    with pytest.raises(ValueError):
        default_run.z0[0] = 0.0
    with pytest.raises(ValueError):
        default_run.checkpoints[-1][0, 0] = 0.0


# --- determinism and validation -----------------------------------------------------------------------------


def test_deterministic_for_a_seed_and_different_across_seeds(density):
    params = AtmosphereParams()
    a, b, c = (simulate(params, density, 420, seed=s) for s in (5, 5, 6))
    for name in ("x0", "y0", "z0", "tv0", "condensed_step", "condensation_height"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.positions(420), b.positions(420))
    assert a.n_particles != c.n_particles or not np.array_equal(a.x0, c.x0)
    assert not np.array_equal(a.z0[:100], c.z0[:100])


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("cell_size_m", 0.0),
        ("cell_size_m", "50"),
        ("Wp_min", -1.0),
        ("Wp_max", -0.5),
        ("Pvz_min_m", -10.0),
        ("Pvz_max_m", 100.0),
        ("Tv_max_C", 20.0),
        ("Tdp_C", -300.0),
        ("Ce_C_per_km", -6.4),
        ("dry_lapse_C_per_km", math.nan),
        ("Cb_N_per_C", 0.0),
        ("m_kg", -1.0),
        ("g_m_s2", -9.81),
        ("dt_s", 0.0),
        ("dt_s", math.inf),
        ("height_spread", "gauss"),
        ("Pvz_jitter_m", -1.0),
        ("Tsl_max_C", True),
    ],
)
def test_invalid_parameters_name_the_field(field, value):
    with pytest.raises(ValueError, match=rf"{field} = {re.escape(repr(value))} is invalid"):
        AtmosphereParams(**{field: value})


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"n_steps": -1}, "n_steps"),
        ({"n_steps": 2.5}, "n_steps"),
        ({"checkpoint_every": 0}, "checkpoint_every"),
        ({"seed": -1}, "seed"),
        ({"seed": "1"}, "seed"),
        ({"density": np.zeros(10)}, "2D"),
        ({"density": np.full((8, 8), 1.5)}, r"\[0, 1\]"),
        ({"density": np.full((8, 8), np.nan)}, r"\[0, 1\]"),
        ({"params": AtmosphereParams(Wp_max=1e9)}, "more than"),
    ],
)
def test_invalid_simulate_arguments(kwargs, message):
    args = {"params": AtmosphereParams(), "density": np.full((8, 8), 0.5), "n_steps": 10, "seed": 0, **kwargs}
    with pytest.raises(ValueError, match=message):
        simulate(**args)


def test_invalid_queries(density):
    record = simulate(AtmosphereParams(), density, 10, seed=0)
    with pytest.raises(ValueError, match="step"):
        record.positions(11)
    with pytest.raises(ValueError, match="particle numbers"):
        record.positions(5, np.array([record.n_particles]))
    with pytest.raises(ValueError, match="particle numbers"):
        record.positions(5, np.array([0.5]))
