"""Vapour and condensation particles drawn into frames, seen through the clouds in front of them (paper Figure 5)."""

import numba
import numpy as np
import pytest

from cumuliform.grid import GridSpec
from cumuliform.render.camera import Camera
from cumuliform.render.points import draw_particles, transmittance_to_points

GRID = GridSpec(origin=(0.0, 0.0, 0.0), voxel_size=10.0, shape=(20, 20, 20))
"""A 200 m box; a uniform slab fills its middle along y."""


def _slab(q: float = 1e-3) -> np.ndarray:
    density = np.zeros(GRID.shape, np.float32)
    density[:, 8:12, :] = q  # y from 80 to 120 m
    return density


def test_transmittance_to_a_point_is_beer_lambert_through_the_slab():
    density = _slab()
    eye = np.array([100.0, -500.0, 100.0])
    behind = np.array([[100.0, 150.0, 100.0], [100.0, 60.0, 100.0]])  # beyond the slab, before it
    t = transmittance_to_points(density, GRID, eye, behind, extinction_per_qc=100.0, step_voxels=0.1)
    # 40 m of slab at sigma_t = 100 x 1e-3 = 0.1 /m, plus half a voxel of trilinear ramp on each side (same area)
    assert t[0] == pytest.approx(np.exp(-0.1 * 40.0), rel=2e-2)
    assert t[1] == pytest.approx(1.0)


def test_a_particle_behind_a_thick_cloud_is_hidden_and_one_in_front_shows():
    density = _slab(0.05)
    camera = Camera((100.0, -500.0, 100.0), (100.0, 100.0, 100.0), fov_deg=30.0, width=64, height=64)
    points = np.array([[100.0, 160.0, 100.0], [100.0, 40.0, 100.0]])
    seen = transmittance_to_points(density, GRID, camera.position, points, 100.0)
    assert seen[0] < 1e-6 and seen[1] == 1.0
    for which in (0, 1):
        image = np.zeros((64, 64, 3), np.float32)
        draw_particles(image, camera, points[which:which + 1], np.ones(3), 0.8, 1.3, seen[which:which + 1])
        assert (image.max() > 0.5) == (which == 1)


def test_drawn_particles_do_not_depend_on_the_thread_count():
    rng = np.random.default_rng(1)
    camera = Camera((100.0, -400.0, 80.0), (100.0, 100.0, 100.0), fov_deg=40.0, width=96, height=64)
    points = rng.uniform(0, 200, (3000, 3))
    images = []
    for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
        numba.set_num_threads(threads)
        image = np.full((64, 96, 3), 0.2, np.float32)
        images.append(draw_particles(image, camera, points, np.array([0.7, 0.7, 0.8]), 0.8, 1.3, np.ones(3000)))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    np.testing.assert_array_equal(images[0], images[1])


def test_a_run_draws_the_rising_vapour_before_any_cloud(tmp_path, cached_default_primitive):
    from pathlib import Path

    from PIL import Image

    from cumuliform.cli import main

    tiny = str(Path(__file__).parent / "scenes" / "tiny.toml")
    for flag in ("--vapour", "--no-vapour"):
        assert main(["run", tiny, "--out", str(tmp_path / flag), "--frames", "300", flag, "--quiet", "--no-gif"]) == 0
    drawn, plain = (np.asarray(Image.open(tmp_path / flag / "frames/frame_00300.png"), float)
                    for flag in ("--vapour", "--no-vapour"))
    assert np.abs(drawn - plain).max() > 50  # vapour, no cloud yet: step 300 is before the first condensation
