"""Neighbour search on the voxel grid equals brute force."""

import numpy as np
import pytest

from cumuliform.primitive.neighbours import brute_force_pairs, neighbour_counts, neighbour_pairs


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_grid_equals_brute_force_on_random_points(seed):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-3.0, 5.0, (600, 3)) * np.array([1.0, 0.5, 2.0])
    assert neighbour_pairs(points, 1.0) == brute_force_pairs(points, 1.0)


def test_grid_equals_brute_force_with_points_on_cell_borders():
    # A lattice at half the radius puts points exactly on voxel faces, edges and corners, and pairs at
    # exactly the radius (which are not neighbours: the kernel vanishes there).
    g = np.arange(0.0, 4.01, 0.5)
    points = np.stack(np.meshgrid(g, g, g[:5], indexing="ij"), axis=-1).reshape(-1, 3)
    pairs = neighbour_pairs(points, 1.0)
    assert pairs == brute_force_pairs(points, 1.0)
    assert len(pairs) > 0


def test_compiled_counts_equal_brute_force():
    rng = np.random.default_rng(3)
    points = np.concatenate([rng.normal(0, 1.5, (1500, 3)), rng.uniform(0, 4, (300, 3)).round(0)])
    expected = np.zeros(len(points), np.int64)
    for i, _ in brute_force_pairs(points, 0.7):
        expected[i] += 1
    np.testing.assert_array_equal(neighbour_counts(points, 0.7), expected)


def test_single_point_and_coincident_points():
    assert neighbour_pairs(np.zeros((1, 3)), 1.0) == set()
    assert neighbour_pairs(np.zeros((3, 3)), 1.0) == brute_force_pairs(np.zeros((3, 3)), 1.0)
