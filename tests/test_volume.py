"""Volume stage: grids, the trilinear splat against a NumPy reference, conservation, threads; weights of a frame."""


import numba
import numpy as np
import pytest

from cumuliform.cloudstep import CloudStep
from cumuliform.grid import DEFAULT_MAX_VOXELS, GridSpec
from cumuliform.volume import SplatWorkspace, sample_steps, splat, splat_with_loss, step_density

# A voxel of 2 m (a power of two) and integer origin: voxel centres and faces are exact in float32 and float64, so
# particles placed on them are exactly there for the kernel and for the reference alike.
GRID = GridSpec(origin=(-3.0, 2.0, 1.0), voxel_size=2.0, shape=(5, 6, 7))


def reference_splat(positions, weights, grid):
    """Plain NumPy cloud-in-cell: np.add.at of the 8 trilinear weights, corners outside the grid dropped."""
    nz, ny, nx = grid.shape
    p = np.asarray(positions, np.float32).astype(np.float64)
    w = np.asarray(weights, np.float32).astype(np.float64)
    p[~np.isfinite(p).all(axis=1)] = grid.origin - 4 * grid.voxel_size  # NaN deposits nothing: as if outside
    u = (p - grid.origin) * (1.0 / grid.voxel_size) - 0.5  # voxel units from the first centre, (x, y, z)
    base = np.floor(u).astype(np.int64)
    frac = u - base
    counts = np.array([nx, ny, nz])
    density = np.zeros((nz, ny, nx))
    for corner in range(8):
        offset = np.array([(corner >> axis) & 1 for axis in range(3)])
        index = base + offset
        share = np.prod(np.where(offset == 1, frac, 1.0 - frac), axis=1)
        inside = np.all((index >= 0) & (index < counts), axis=1)
        ix, iy, iz = index[inside].T
        np.add.at(density, (iz, iy, ix), w[inside] * share[inside])
    return density / grid.voxel_volume


def special_positions(grid):
    """Voxel centres, voxel faces (between centres), the grid's outer faces and corners, just outside."""
    lo, hi = grid.bounds()
    h = grid.voxel_size
    xs, ys, zs = (grid.voxel_centres(a) for a in "xyz")
    points = [
        [xs[0], ys[0], zs[0]], [xs[-1], ys[-1], zs[-1]], [xs[3], ys[2], zs[1]],  # centres, incl. the extreme ones
        [xs[2] + h / 2, ys[2], zs[2]], [xs[1], ys[1] + h / 2, zs[3] + h / 2],  # faces between voxels
        lo, hi, [lo[0], ys[2], zs[2]], [hi[0], ys[2], zs[2]],  # the grid's corners and outer faces
        [lo[0] - h / 2, ys[1], zs[1]], [hi[0] + h / 2, ys[1], zs[1]],  # exactly half a voxel outside: nothing
        [lo[0] - h / 4, ys[1], zs[1]], [xs[2], hi[1] + h / 4, zs[1]],  # a quarter outside: the inside part
        [xs[2], ys[2], lo[2] - 10 * h], [np.nan, ys[2], zs[2]],  # far outside; not a number
    ]
    return np.array(points, np.float32)


def random_particles(grid, n, seed, spill_voxels=2.0):
    rng = np.random.default_rng(seed)
    lo, hi = grid.bounds()
    spill = spill_voxels * grid.voxel_size
    positions = rng.uniform(lo - spill, hi + spill, (n, 3)).astype(np.float32)
    weights = rng.uniform(0.1, 2.0, n).astype(np.float32)
    return positions, weights


# --- the grid ---------------------------------------------------------------------------------------------------


def test_grid_geometry_and_axis_order():
    lo, hi = GRID.bounds()
    np.testing.assert_array_equal(lo, [-3.0, 2.0, 1.0])
    np.testing.assert_array_equal(hi, [-3.0 + 7 * 2.0, 2.0 + 6 * 2.0, 1.0 + 5 * 2.0])  # shape is (nz, ny, nx)
    np.testing.assert_array_equal(GRID.voxel_centres("x"), -3.0 + 2.0 * (np.arange(7) + 0.5))
    np.testing.assert_array_equal(GRID.voxel_centres(2), GRID.voxel_centres("z"))
    assert GRID.voxel_centres("z").size == 5 and GRID.voxel_volume == 8.0 and GRID.n_voxels == 210
    same = GridSpec(np.array([-3, 2, 1]), 2, (5, 6, 7))
    assert GRID == same and hash(GRID) == hash(same)
    assert GRID != GridSpec((-3, 2, 1.5), 2, (5, 6, 7))
    with pytest.raises(ValueError):
        GRID.origin[0] = 1.0  # frozen
    for bad in ({"origin": (0, 0), "voxel_size": 1, "shape": (1, 1, 1)},
                {"origin": (0, 0, 0), "voxel_size": 0, "shape": (1, 1, 1)},
                {"origin": (0, 0, 0), "voxel_size": 1, "shape": (1, 0, 1)}):
        with pytest.raises(ValueError):
            GridSpec(**bad)


@pytest.mark.parametrize("lo, hi, budget", [
    ((0, 0, 0), (20_000, 15_000, 8_000), DEFAULT_MAX_VOXELS),
    ((-500, 300, 900), (2_500, 400, 5_000), 100_000),  # thin in y
    ((10, 10, 10), (10, 10, 10), 1_000),  # a point
    ((0, 0, 0), (1_000, 1_000, 0), 50_000),  # flat
])
def test_from_bounds_respects_the_budget_and_contains_the_bounds_with_a_margin(lo, hi, budget):
    grid = GridSpec.from_bounds(lo, hi, max_voxels=budget, margin_voxels=2)
    assert grid.n_voxels <= budget
    glo, ghi = grid.bounds()
    margin = 2 * grid.voxel_size * (1 - 1e-9)
    assert np.all(glo <= np.asarray(lo) - margin) and np.all(ghi >= np.asarray(hi) + margin)
    if np.ptp(np.array([lo, hi]), axis=0).max() > 0:
        # the voxel is as small as the budget allows: 0.1 % smaller would not fit
        finer = GridSpec.from_bounds(lo, hi, voxel_size=grid.voxel_size * 0.999, max_voxels=10**12)
        assert finer.n_voxels > budget


def test_from_bounds_with_a_given_voxel_size_refuses_to_exceed_the_budget():
    grid = GridSpec.from_bounds((0, 0, 0), (100, 100, 100), voxel_size=10.0, max_voxels=10**6)
    assert grid.voxel_size == 10.0 and grid.shape == (14, 14, 14)
    with pytest.raises(ValueError, match="budget"):
        GridSpec.from_bounds((0, 0, 0), (100, 100, 100), voxel_size=1.0, max_voxels=10**5)


# --- the splat --------------------------------------------------------------------------------------------------


def test_splat_equals_the_numpy_reference_including_centres_faces_and_outside():
    positions, weights = random_particles(GRID, 3_000, seed=1)
    special = special_positions(GRID)
    positions = np.concatenate([positions, special])
    weights = np.concatenate([weights, np.linspace(0.5, 1.5, len(special)).astype(np.float32)])
    result = splat_with_loss(positions, weights, GRID, threads=2)
    expected = reference_splat(positions, weights, GRID)
    assert result.density.dtype == np.float32 and result.density.shape == GRID.shape
    # float32 accumulation against float64: a few float32 roundings of each voxel's total
    np.testing.assert_allclose(result.density, expected, rtol=2e-6, atol=1e-7 * expected.max())
    # where the weight went: deposited + lost is every particle's weight (NaN particle: lost)
    finite = np.isfinite(positions).all(axis=1)
    assert result.deposited == pytest.approx(expected.sum() * GRID.voxel_volume, rel=1e-6)
    assert result.deposited + result.lost == pytest.approx(float(weights.astype(np.float64).sum()), rel=1e-9)
    assert result.lost > weights[~finite].sum()


def test_particles_outside_or_on_the_edge_deposit_only_their_inside_part():
    h = GRID.voxel_size
    lo, hi = GRID.bounds()
    xs, ys, zs = (GRID.voxel_centres(a) for a in "xyz")
    # exactly half a voxel or more outside: nothing at all
    for point in ([lo[0] - h / 2, ys[1], zs[1]], [xs[1], ys[1], hi[2] + h / 2], [-1e6, 0, 0], [np.nan] * 3):
        result = splat_with_loss(np.array([point], np.float32), np.array([3.0], np.float32), GRID, threads=1)
        assert not result.density.any() and result.deposited == 0.0 and result.lost == 3.0
    # on the outer face x = lo: its cube is half inside, the inside half lands on the first voxel centre
    result = splat_with_loss(np.array([[lo[0], ys[1], zs[1]]], np.float32), np.array([2.0], np.float32), GRID, 1)
    assert np.count_nonzero(result.density) == 1 and result.density[1, 1, 0] * GRID.voxel_volume == 1.0
    assert result.deposited == 1.0 and result.lost == 1.0


def test_a_particle_at_a_voxel_centre_deposits_only_there():
    xs, ys, zs = (GRID.voxel_centres(a) for a in "xyz")
    for k, j, i in [(2, 3, 4), (0, 0, 0), (4, 5, 6)]:
        result = splat_with_loss(np.array([[xs[i], ys[j], zs[k]]], np.float32), np.array([5.0], np.float32),
                                 GRID, threads=2)
        assert np.count_nonzero(result.density) == 1
        assert result.density[k, j, i] == np.float32(5.0 / GRID.voxel_volume)
        assert result.deposited == 5.0 and result.lost == 0.0


def test_mass_is_conserved_for_particles_inside():
    grid = GridSpec((100.0, -50.0, 0.0), 25.0, (30, 40, 50))
    lo, hi = grid.bounds()
    rng = np.random.default_rng(7)
    half = grid.voxel_size / 2  # a particle half a voxel inside every face has its whole cube in the grid
    positions = rng.uniform(lo + half, hi - half, (200_000, 3)).astype(np.float32)
    weights = rng.lognormal(0.0, 1.0, len(positions)).astype(np.float32)
    result = splat_with_loss(positions, weights, grid, threads=2)
    total = float(weights.sum(dtype=np.float64))
    assert float(result.density.sum(dtype=np.float64)) * grid.voxel_volume == pytest.approx(total, rel=1e-5)
    assert result.deposited == pytest.approx(total, rel=1e-12)
    assert abs(result.lost) <= 1e-12 * total


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="Numba runs a single thread here")
def test_result_does_not_depend_on_the_thread_count():
    positions, weights = random_particles(GRID, 50_000, seed=3, spill_voxels=0.5)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = splat_with_loss(positions, weights, GRID, threads=1)
        two_on_one_thread = splat(positions, weights, GRID, threads=2)
        numba.set_num_threads(2)
        two = splat_with_loss(positions, weights, GRID, threads=2)
        three = splat(positions, weights, GRID, threads=3)  # more private grids than Numba threads: fine
    finally:
        numba.set_num_threads(before)
    # fixed-point sums have no order: every chunking and thread count gives the same bytes
    for other in (two.density, two_on_one_thread, three):
        np.testing.assert_array_equal(other, one.density)
    # and the particles' order does not matter either (a float sum would differ in its last bits)
    order = np.random.default_rng(4).permutation(len(positions))
    np.testing.assert_array_equal(splat(positions[order], weights[order], GRID, threads=2), one.density)
    assert two.deposited == pytest.approx(one.deposited, rel=1e-12) and two.lost == pytest.approx(one.lost, rel=1e-9)


def test_parallel_splat_loses_no_update_when_every_particle_hits_one_voxel():
    grid = GridSpec((0.0, 0.0, 0.0), 1.0, (4, 4, 4))  # 1 m voxels: density == deposited weight
    centre = [grid.voxel_centres(a)[1] for a in "xyz"]
    n = 1_000_000  # the whole weight in one voxel: the largest sum the fixed point must hold
    positions = np.tile(np.array(centre, np.float32), (n, 1))
    weights = np.ones(n, np.float32)
    for threads in (1, 2, 4):
        density = splat(positions, weights, grid, threads=threads)
        assert density[1, 1, 1] == n and np.count_nonzero(density) == 1


def test_workspace_and_out_are_reused_without_leftovers():
    positions, weights = random_particles(GRID, 2_000, seed=5)
    workspace = SplatWorkspace(2, GRID.n_voxels)
    out = np.full(GRID.shape, 123.0, np.float32)  # garbage: out is overwritten, not added to
    first = splat(positions, weights, GRID, 2, out=out, workspace=workspace).copy()
    assert not workspace.grids.any()  # the reduction leaves the private grids zero for the next splat
    fresh = splat(positions, weights, GRID, 2)
    np.testing.assert_array_equal(first, fresh)
    again = splat(positions[:100], weights[:100], GRID, 2, out=out, workspace=workspace)
    assert again is not None and np.shares_memory(again, out)
    np.testing.assert_array_equal(again, splat(positions[:100], weights[:100], GRID, 2))
    with pytest.raises(ValueError):
        splat(positions, weights, GRID, 3, workspace=workspace)


def test_splat_rejects_mismatched_inputs():
    with pytest.raises(ValueError):
        splat(np.zeros((4, 2), np.float32), np.ones(4, np.float32), GRID, 1)
    with pytest.raises(ValueError):
        splat(np.zeros((4, 3), np.float32), np.ones(3, np.float32), GRID, 1)
    with pytest.raises(ValueError):
        splat(np.zeros((4, 3), np.float32), np.ones(4, np.float32), GRID, 0)


def test_sample_steps_spreads_evenly_and_keeps_the_last():
    assert sample_steps(range(5)) == [0, 1, 2, 3, 4]
    picked = sample_steps(range(612 + 1))
    assert len(picked) == 8 and picked[0] == 0 and picked[-1] == 612 and picked == sorted(picked)
    assert sample_steps([30, 10, 20], samples=2) == [10, 30] and sample_steps(range(9), samples=1) == [8]


# --- weights of a step (no simulation needed) -------------------------------------------------------------------


def test_step_weights_scale_with_the_copy_volume_r_cubed():
    sizes = np.array([1.0, 0.5, 1.5, 0.0], np.float32)
    counts = np.array([3, 2, 4, 1])
    offsets = np.concatenate([[0], np.cumsum(counts)])
    water = np.full(counts.sum(), 2e-3, np.float32)
    step = CloudStep(7, 10.0, np.zeros((counts.sum(), 3), np.float32), np.arange(4), offsets,
                     np.ones(4, np.int8), sizes, np.zeros(4, np.int32), 50.0,
                     {"cloud_water": lambda s, out: water})
    weights = step.weights
    expected = 2e-3 * np.repeat(sizes.astype(np.float64), counts) ** 3 * 50.0 ** 3
    np.testing.assert_allclose(weights, expected, rtol=1e-6)
    assert weights[3] * 8 == weights[0] and weights[-1] == 0.0  # R = 0.5: an eighth; R = 0: nothing
    np.testing.assert_array_equal(step.cloud_water, water)  # the water stays: weights have their own array


# --- with a real simulation (the fig6 preset on the session's default primitive) --------------------------------


@pytest.fixture(scope="module")
def fig6(default_primitive_set):
    from cumuliform.hybrid import HybridSimulation
    from cumuliform.scene import load_scene

    return HybridSimulation.build(load_scene("fig6"), primitive=default_primitive_set)


def _grid(sim, steps, max_voxels=DEFAULT_MAX_VOXELS):
    from cumuliform.frames import simulation_grid

    return simulation_grid(sim, list(steps), max_voxels)


def test_animation_grid_holds_every_cloudy_particle_and_step_density_conserves_the_weights(fig6):
    sim = fig6
    grid = _grid(sim, range(sim.steps + 1), max_voxels=500_000)
    assert grid.n_voxels <= 500_000 and grid.origin[2] <= 0.0
    buffers = sim.step_buffers()
    workspace = SplatWorkspace(2, grid.n_voxels)
    for step in (sim.steps, sim.steps - 37):  # the last step (sampled) and one that was not sampled
        cloud = sim.step(step)
        cloudy = cloud.positions[cloud.weights > 0]
        assert len(cloudy) > 0 and grid.contains(cloudy).all()
        result = step_density(sim.step(step, buffers), grid, threads=2, workspace=workspace)
        total = float(cloud.weights.sum(dtype=np.float64))
        assert result.lost <= 1e-9 * total  # the margin keeps every particle's cube inside
        assert float(result.density.sum(dtype=np.float64)) * grid.voxel_volume == pytest.approx(total, rel=1e-5)
        # reused buffers give the bytes of a fresh evaluation
        np.testing.assert_array_equal(result.density, splat(cloud.positions, cloud.weights, grid, threads=2))


def test_step_weights_are_water_times_r_cubed_times_the_spacing_cubed(fig6):
    sim = fig6
    cloud = sim.step(sim.steps)
    radius = np.repeat(sim.genealogy.size[cloud.copies].astype(np.float64), np.diff(cloud.offsets))
    spacing = sim.primitives[0].params["spacing_m"]
    np.testing.assert_allclose(cloud.weights, cloud.cloud_water * radius ** 3 * spacing ** 3, rtol=1e-6)


def test_grid_is_no_finer_than_the_mapped_particles_and_density_has_a_ceiling(fig6):
    sim = fig6
    grid = _grid(sim, [420, sim.steps])
    spacing = sim.mapped_particle_spacing()
    assert grid.voxel_size >= spacing * (1 - 1e-6)
    assert 10.0 < spacing < 150.0  # metres, not cells or km (fig6 plays congestus, the coarsest species: ~93 m)
    ceiling = sim.max_cloud_water()
    assert ceiling == pytest.approx(max(float(np.nanmax(p.cloud_water[-1])) for p in sim.primitives))
    free = step_density(sim.step(sim.steps), grid).density
    clipped = step_density(sim.step(sim.steps), grid, ceiling=ceiling).density
    assert free.max() > ceiling  # overlapping copies add up ...
    assert clipped.max() == pytest.approx(ceiling, rel=1e-6)  # ... up to the ceiling
    np.testing.assert_array_equal(clipped[free <= ceiling], free[free <= ceiling])


def test_weighted_mean_grid_averages_values_by_weight():
    from cumuliform.volume import weighted_mean

    grid = GridSpec(origin=(0.0, 0.0, 0.0), voxel_size=1.0, shape=(4, 4, 4))
    centre = np.array([[1.5, 1.5, 1.5]], np.float32)  # exactly on a voxel centre
    positions = np.repeat(centre, 2, axis=0)
    mean = weighted_mean(positions, np.array([1.0, 3.0], np.float32), np.array([2.0, 6.0], np.float32), grid, 1)
    assert mean[1, 1, 1] == pytest.approx((1 * 2 + 3 * 6) / 4)
    assert np.count_nonzero(mean) == 1  # no weight, no value
    rng = np.random.default_rng(0)
    cloud = rng.uniform(0.5, 3.5, (500, 3)).astype(np.float32)
    flat = weighted_mean(cloud, rng.uniform(0.1, 1, 500).astype(np.float32), np.full(500, 7.0, np.float32), grid, 2)
    np.testing.assert_allclose(flat[flat > 0], 7.0, rtol=1e-5)
