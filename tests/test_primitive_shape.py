"""cloud_shape on clouds whose depth, widths and anvil are known by construction."""

import numpy as np
import pytest

from cumuliform.primitive.shape import cloud_shape


def _cylinder(rng, n, radius, bottom, top, centre=(0.0, 0.0)):
    """Points uniform in a vertical cylinder: the radius of a uniform disk is R sqrt(u)."""
    r = radius * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    return np.stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a), rng.uniform(bottom, top, n)], axis=1)


def test_a_cylinder_has_its_depth_and_diameter():
    rng = np.random.default_rng(0)
    points = _cylinder(rng, 200_000, 500.0, 1000.0, 3000.0, centre=(1234.0, -4321.0))
    shape = cloud_shape(points, np.full(len(points), 1e-3))
    # percentiles of a uniform distribution: the 1st and 99th of 2 km lie 20 m inside the ends
    assert shape["base_m"] == pytest.approx(1020.0, abs=5.0)
    assert shape["depth_m"] == pytest.approx(0.98 * 2000.0, abs=10.0)
    # the 95th percentile of R sqrt(u) is R sqrt(0.95): W = 2 R sqrt(0.95) = 975 m, the same at every level
    assert shape["axis_m"] == pytest.approx([1234.0, -4321.0], abs=5.0)
    assert shape["max_width_m"] == pytest.approx(2 * 500.0 * np.sqrt(0.95), rel=0.01)
    assert np.ptp(shape["widths_m"]) < 0.02 * shape["max_width_m"]
    assert shape["aspect"] == pytest.approx(1960.0 / 975.0, rel=0.02)
    assert shape["anvil_ratio"] == pytest.approx(1.0, abs=0.03)
    assert len(shape["levels_m"]) == 19  # every 0.05 D from base + 0.05 D to top - 0.05 D


def test_a_mushroom_has_an_anvil_and_clear_particles_do_not_count():
    rng = np.random.default_rng(1)
    stem = _cylinder(rng, 60_000, 1000.0, 1000.0, 9000.0)
    anvil = _cylinder(rng, 60_000, 4000.0, 9000.0, 10_500.0)
    clear = _cylinder(rng, 50_000, 9000.0, 0.0, 12_000.0)  # a wide haze without cloud water
    points = np.concatenate([stem, anvil, clear])
    water = np.concatenate([np.full(120_000, 1e-3), np.zeros(50_000)])
    shape = cloud_shape(points, water)
    assert shape["cloudy_particles"] == 120_000
    assert shape["top_m"] < 10_500.0 and shape["base_m"] > 1000.0
    # mid-depth is in the stem, the top quarter reaches into the anvil: the ratio of their radii, 4
    assert shape["mid_width_m"] == pytest.approx(2000.0 * np.sqrt(0.95), rel=0.02)
    assert shape["anvil_ratio"] == pytest.approx(4.0, rel=0.03)
    assert shape["aspect"] < 1.2


def test_a_flat_cloud_is_wider_than_deep():
    rng = np.random.default_rng(2)
    points = _cylinder(rng, 50_000, 1500.0, 800.0, 1200.0)
    shape = cloud_shape(points, np.full(len(points), 1e-4))
    assert shape["aspect"] == pytest.approx(392.0 / (3000.0 * np.sqrt(0.95)), rel=0.03)


def test_too_few_cloudy_particles_give_no_measures():
    points = np.zeros((5, 3))
    shape = cloud_shape(points, np.full(5, 1e-3))
    assert shape["cloudy_particles"] == 5
    assert shape["depth_m"] is None and shape["aspect"] is None and shape["anvil_ratio"] is None
    assert cloud_shape(np.zeros((100, 3)), np.zeros(100))["depth_m"] is None
