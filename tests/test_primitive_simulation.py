"""The primitive set as a whole: determinism, growth like a cumulus, incompressibility, caching."""

import subprocess
import sys
import time

import numpy as np
import pytest

from cumuliform.atomic import file_lock
from cumuliform.primitive.cache import cache_lock_path, cache_path, cached_primitive
from cumuliform.primitive.params import PrimitiveParams
from cumuliform.primitive.primitive_set import growth_curves
from cumuliform.primitive.simulate import (PrimitiveSimulation, disk_lattice, disk_lattice_size, emission_schedule,
                                           simulate_primitive)

SMALL = PrimitiveParams(particles=1500, frames=40)


def test_same_seed_gives_identical_arrays_and_another_seed_differs():
    a = simulate_primitive(SMALL)
    b = simulate_primitive(SMALL)
    for name in ("positions", "cloud_water", "temperature", "birth_frame"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    c = simulate_primitive(PrimitiveParams(particles=1500, frames=40, seed=2))
    last = SMALL.frames - 1
    assert not np.array_equal(a.frame_positions(last), c.frame_positions(last))
    assert a.count(last) == c.count(last) == 1500


def test_result_does_not_depend_on_the_thread_count():
    import numba

    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        single = simulate_primitive(SMALL)
    finally:
        numba.set_num_threads(threads)
    np.testing.assert_array_equal(single.positions, simulate_primitive(SMALL).positions)


def test_disk_lattice_size_counts_the_lattice():
    radii = [50.0, 100.0, 2 ** 0.5 * 100.0, 250.0, 5 * 50.0, 449.9, 450.0] + list(np.linspace(51, 900, 300))
    for radius in radii:
        assert disk_lattice_size(radius, 50.0) == len(disk_lattice(radius, 50.0))


def test_emission_schedule_reaches_the_particle_count_at_the_last_frame():
    for params in (PrimitiveParams(), SMALL, PrimitiveParams(particles=50, frames=5)):
        layers = emission_schedule(params)
        assert sum(layer.count for layer in layers) == params.particles
        assert layers[-1].time_s <= (params.frames - 1) * params.frame_dt_s + 1e-6
        assert all(layer.count <= len(disk_lattice(layer.radius_m, params.spacing_m)) for layer in layers)
        speeds = {round(layer.speed_m_s, 9) for layer in layers}
        assert len(speeds) == 1  # one inflow speed: layers one spacing apart never overlap


def test_the_source_duration_and_warm_core_shape_the_emission():
    params = PrimitiveParams(particles=1500, frames=40, source_duration_s=200.0, source_noise_K=0.0,
                             source_core_excess_K=2.0)
    layers = emission_schedule(params)
    assert sum(layer.count for layer in layers) == 1500
    assert layers[-1].time_s <= 200.0 + 1e-6 < layers[-1].time_s + params.spacing_m / layers[0].speed_m_s
    sim = PrimitiveSimulation(params)
    sim.advance_to(0.0)  # the first layer
    P = sim.particles
    t_src, _ = params.source_air()
    r = np.hypot(P.live("x"), P.live("y")) / layers[0].radius_m
    excess = P.live("temperature") - t_src
    np.testing.assert_allclose(excess, 2.0 * np.clip(1 - r ** 2, 0, 1), atol=0.25)  # jitter moves r by 5 %
    assert excess[np.argmin(r)] > 1.9


def test_default_primitive_matches_paper_figure_2_counts(default_primitive_set):
    p = default_primitive_set
    assert p.n_frames == 154
    assert p.count(153) == 16_401
    assert p.positions.dtype == np.float32


def test_default_primitive_grows_like_a_cumulus(default_primitive_set):
    p = default_primitive_set
    counts = p.counts()
    assert np.all(np.diff(counts) >= 0)  # Nf(s) never decreases
    # and keeps growing: a layer leaves the source every 13 s of the 10 s frames
    assert np.all(counts[3:] > counts[:-3])
    curves = growth_curves(p)
    quarter, half, last = 38, 77, 153
    top, width, base = curves["cloud_top_m"], curves["cloud_width_m"], curves["cloud_base_m"]
    # The top rises and the cloud widens over the animation ...
    assert top[quarter] < top[half] < top[last]
    assert top[last] - top[quarter] > 800.0
    assert width[quarter] < width[half] < width[last]
    assert width[last] > 1.5 * width[quarter]
    # ... above a flat base: the lowest cloudy particles sit within a narrow band all along.
    bases = base[quarter:]
    assert np.ptp(bases) < 250.0
    assert 500.0 < np.median(bases) < 1500.0
    # Particles below the base carry no cloud water: it is condensation, not a blob of liquid.
    last_pos, water = p.frame_positions(last), p.frame_cloud_water(last)
    assert water[last_pos[:, 2] < np.median(bases) - 200.0].max(initial=0.0) < 1e-5
    assert (water > 1e-5).sum() > 0.3 * p.count(last)  # the rest is the rising sub-cloud column


def test_default_primitive_compressibility_is_bounded(default_primitive_set):
    stats = default_primitive_set.stats
    params = PrimitiveParams()
    # measured after every move: mean compression over particles, and the worst single particle
    assert stats["density_error_mean"] <= params.max_density_error
    assert stats["density_error_mean_worst_step"] <= 2 * params.max_density_error
    assert stats["density_error_max"] <= 5 * params.max_density_error_peak
    assert stats["steps"] >= 154


def test_cache_builds_once_and_rebuilds_a_damaged_file(empty_cache):
    params = PrimitiveParams(particles=300, frames=6)
    first, path, built = cached_primitive(params)
    assert built and path == cache_path(params) and path.exists()
    again, _, built = cached_primitive(params)
    assert not built
    np.testing.assert_array_equal(first.positions, again.positions)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    repaired, _, built = cached_primitive(params)
    assert built
    np.testing.assert_array_equal(first.positions, repaired.positions)


CACHE_USER = """
import sys
from cumuliform.primitive.cache import cached_primitive
from cumuliform.primitive.params import PrimitiveParams
print("ready", flush=True)
primitive, _, built = cached_primitive(PrimitiveParams(particles=300, frames=6))
print(built, int(primitive.counts()[-1]), flush=True)
"""


def test_processes_asking_for_one_set_at_once_build_it_once(empty_cache):
    """Two processes wait at the cache's lock (held here until both are there), then one builds, one reads."""
    params = PrimitiveParams(particles=300, frames=6)  # CACHE_USER's
    path = cache_path(params)
    with file_lock(cache_lock_path(params)):
        users = [subprocess.Popen([sys.executable, "-c", CACHE_USER], stdout=subprocess.PIPE, text=True)
                 for _ in range(2)]
        assert [user.stdout.readline() for user in users] == ["ready\n"] * 2
        time.sleep(0.5)  # both are now blocked on the lock, neither has found a file
        assert not path.exists()
    said = sorted(user.communicate(timeout=300)[0].split() for user in users)
    assert [user.returncode for user in users] == [0, 0]
    assert [words[0] for words in said] == ["False", "True"]  # built once, read once
    assert said[0][1] == said[1][1] == str(cached_primitive(params)[0].counts()[-1])


def test_cache_key_depends_on_every_parameter():
    assert cache_path(PrimitiveParams()) != cache_path(PrimitiveParams(seed=2))
    assert cache_path(PrimitiveParams()) != cache_path(PrimitiveParams(viscosity_m2_s=10.0))


@pytest.mark.parametrize("field, value", [("particles", 0), ("frames", 1), ("spacing_m", -1.0), ("cfl", 2.0),
                                          ("source_radius_m", 10.0), ("max_density_error", 0.5),
                                          ("source_height_m", 20.0), ("source_duration_s", 2000.0)])
def test_bad_parameters_are_rejected_by_name(field, value):
    with pytest.raises(ValueError, match=field):
        PrimitiveParams(**{field: value})
