"""Recursive mapping: eq. (10)-(16), windows, Lmax growth, frame independence."""

import math

import numpy as np
import pytest

from cumuliform.atmosphere import AtmosphereParams, simulate
from cumuliform.mapping import (CloudMapper, MappingError, MappingParams, PrimitiveFrames, PrimitiveLibrary,
                                build_genealogy, cloud_base_per_frame, particle_of_copy, source_positions)
from cumuliform.noise import fbm_noise
from cumuliform.primitive.primitive_set import PrimitiveSet

STEPS = 480


def _primitive(frames=12, particles=60, seed=0):
    """A small synthetic primitive: particles born in batches, rising and spreading, cloudy above 1 km."""
    rng = np.random.default_rng(seed)
    birth = np.sort(rng.integers(0, frames // 2, particles)).astype(np.int32)
    birth[0] = 0
    start = rng.normal(0, 100, (particles, 3)) + [0, 0, 900]
    velocity = rng.normal(0, 10, (particles, 3)) + [0, 0, 40]
    positions = np.full((frames, particles, 3), np.nan, np.float32)
    water = np.full((frames, particles), np.nan, np.float32)
    for s in range(frames):
        alive = birth <= s
        p = start + velocity * (s - birth)[:, None]
        positions[s, alive] = p[alive]
        water[s, alive] = np.where(p[alive, 2] > 1000, 1e-3, 0.0)
    return PrimitiveSet(positions, water, np.full_like(water, 280.0), birth, 10.0, {"seed": seed})


@pytest.fixture(scope="module")
def world():
    density = fbm_noise((24, 32), 3.0, seed=4)
    atmosphere = AtmosphereParams(Wp_max=1.5)
    record = simulate(atmosphere, density, STEPS, seed=5)
    frames = PrimitiveFrames.from_primitive(_primitive())
    params = MappingParams(max_level=3, selection_ratio=(0.2, 0.5), first_window_steps=40, level_delay_steps=20,
                           window_steps=(30, 25), seed=3)
    genealogy = build_genealogy(params, record, frames, density, atmosphere.cell_size_m)
    return density, atmosphere, record, frames, params, genealogy


def test_scene_has_copies_of_every_level(world):
    *_, genealogy = world
    assert set(np.unique(genealogy.level)) == {1, 2, 3}


def test_eq13_level1_count_follows_condensation_inside_its_window(world):
    _, _, record, _, params, g = world
    ts1 = record.first_condensation_step
    assert ts1 > 0
    for t in range(STEPS + 1):
        if t < ts1:
            assert g.copy_counts[t, 0] == 0
        elif t <= ts1 + params.first_window_steps:
            assert g.copy_counts[t, 0] == math.floor(params.ratio(1) * record.n_condensed[t])
        else:
            assert g.copy_counts[t, 0] == g.copy_counts[ts1 + params.first_window_steps, 0]


def test_eq13_deeper_levels_count_parent_particles_in_whole_primitives(world):
    _, _, record, frames, params, g = world
    ts1 = record.first_condensation_step
    for level in (2, 3):
        start = ts1 + (level - 1) * params.level_delay_steps
        end = start + params.window(level)
        target = [math.floor(params.ratio(level) * g.cloud_counts[t, level - 2] / frames.n_particles)
                  for t in range(start, end + 1)]
        # selection never undoes itself: the count is the running maximum of the target
        np.testing.assert_array_equal(g.copy_counts[start:end + 1, level - 1], np.maximum.accumulate(target))
        assert g.copy_counts[start - 1, level - 1] == 0
        assert g.copy_counts[-1, level - 1] == g.copy_counts[end, level - 1]


def test_selection_windows_and_level_delay(world):
    _, _, record, _, params, g = world
    ts1 = record.first_condensation_step
    for level in (1, 2, 3):
        start = ts1 + (level - 1) * params.level_delay_steps
        t0 = g.t0[g.level == level]
        assert t0.min() >= start and t0.max() <= start + params.window(level)


def test_lmax_grows_only_after_particles_of_the_last_level_appear(world):
    *_, params, g = world
    lmax = g.max_level_reached
    assert lmax[0] == 1 and lmax.max() == params.max_level
    assert np.all(np.diff(lmax) >= 0) and np.all(np.diff(lmax) <= 1)
    for t in np.flatnonzero(np.diff(lmax)) + 1:
        assert g.cloud_counts[t, lmax[t - 1] - 1] > 0


def test_eq14_cloud_counts_equal_the_evaluated_frames(world):
    _, _, record, frames, params, g = world
    mapper = CloudMapper(g, record, frames)
    for t in (record.first_condensation_step, 400, STEPS):
        frame = mapper.step(t)
        np.testing.assert_array_equal(frame.count_per_level(params.max_level), g.cloud_counts[t])
        # eq. (14) by hand: sum over copies of Nf(A (t - t0))
        live = g.t0 <= t
        expected = frames.counts[np.clip(np.floor(g.speed[live] * (t - g.t0[live])), 0, frames.n_frames - 1)
                                 .astype(int)].sum()
        assert len(frame.positions) == expected


def test_eq15_sources_are_existing_particles(world):
    _, _, record, frames, _, g = world
    first = g.level == 1
    assert np.all(g.parent[first] < record.n_condensed[g.t0[first]])
    deeper = np.flatnonzero(~first)
    parents = g.parent[deeper]
    assert np.all(g.t0[parents] <= g.t0[deeper]) and np.all(g.level[parents] == g.level[deeper] - 1)
    s_parent = g.speed[parents] * (g.t0[deeper] - g.t0[parents])
    assert np.all(g.parent_particle[deeper] < frames.count_at(s_parent))
    # and cloud particles of their parents: clouds build clouds, not the clear air under them
    frame = frames.frame_of(s_parent)[0]
    assert np.all(frames.cloud_water[frame, g.parent_particle[deeper]] > 1e-5)


def test_copies_below_the_minimum_size_are_counted_but_not_made(world):
    density, atmosphere, record, frames, params, g = world
    assert g.skipped.sum() == 0 and g.size.min() >= params.min_size
    strict = MappingParams(**{**params.__dict__, "min_size": float(np.median(g.size[g.level == 1]))})
    fewer = build_genealogy(strict, record, frames, density, atmosphere.cell_size_m)
    assert fewer.skipped[0] > 0 and fewer.size.min() >= strict.min_size
    assert fewer.copy_counts[-1, 0] + fewer.skipped[0] == g.copy_counts[-1, 0]  # the same sources were selected


def test_eq16_size_and_speed_follow_the_map_under_the_source(world):
    density, atmosphere, record, frames, params, g = world
    for c in range(g.n_copies):
        src = source_positions(int(g.t0[c]), np.array([c]), g, record, frames)[0]
        ix, iy = (int(np.clip(np.floor(v / atmosphere.cell_size_m), 0, n - 1))
                  for v, n in ((src[0], density.shape[1]), (src[1], density.shape[0])))
        assert tuple(g.cell[c]) == (ix, iy)
        f = density[iy, ix]
        assert g.size[c] == pytest.approx(params.size_scale * f, rel=1e-6)
        assert g.speed[c] == pytest.approx(1 + params.speed_scale * f, rel=1e-6)


def test_eq10_eq11_positions_by_hand(world):
    _, _, record, frames, _, g = world
    mapper = CloudMapper(g, record, frames)
    checked_fractional = 0
    for c in (0, g.n_copies // 2, g.n_copies - 1):
        t = int(g.t0[c]) + 3  # mid-animation: s = 3 A is fractional
        frame = mapper.step(t)
        k = int(np.flatnonzero(frame.copies == c)[0])
        s = min(float(g.speed[c]) * (t - g.t0[c]), frames.n_frames - 1)
        f0 = int(math.floor(s)); f1 = min(f0 + 1, frames.n_frames - 1); w = s - f0
        checked_fractional += w > 0.05
        n = frames.counts[f0]
        anchor = frames.anchor_at(np.array([s]))[0]  # the cloud base at s (test_anchor_... holds it)
        pf = frames.positions[f0, :n] * (1 - w) + frames.positions[f1, :n] * w - anchor
        ps = source_positions(t, np.array([c]), g, record, frames)[0]
        # below the base the clear column is squeezed so that it ends on the ground at the lowest
        below = min(g.size[c], max(ps[2], 0) / anchor[2])
        expected = ps + pf * np.where(pf[:, 2:] < 0, [g.size[c], g.size[c], below], g.size[c])
        np.testing.assert_allclose(frame.positions[frame.offsets[k]:frame.offsets[k + 1]], expected, atol=2e-3)
    assert checked_fractional >= 2


def test_anchor_follows_the_cloud_base_of_every_frame():
    primitive = _primitive()
    frames = PrimitiveFrames.from_primitive(primitive)
    from cumuliform.primitive.primitive_set import growth_curves
    base = growth_curves(primitive)["cloud_base_m"]
    anchor = frames.anchor_at(np.arange(primitive.n_frames))
    np.testing.assert_allclose(anchor[:, 2], base)
    np.testing.assert_array_equal(anchor[:, :2], 0.0)
    assert (1000.0 < anchor[:, 2]).all() and (anchor[:, 2] < 1100.0).all()
    # between frames: the base of the interpolated cloud (1st percentile of the interpolated cloudy heights)
    for s in (2.3, 7.65):
        f, w = int(s), np.float32(s - int(s))
        n = frames.counts[f]
        z = frames.positions[f, :n, 2] + w * (frames.positions[f + 1, :n, 2] - frames.positions[f, :n, 2])
        q = frames.cloud_water[f, :n] + w * (frames.cloud_water[f + 1, :n] - frames.cloud_water[f, :n])
        assert frames.anchor_at(np.array([s]))[0, 2] == pytest.approx(np.percentile(z[q > 1e-5], 1), abs=1e-3)
    # frames without cloud take the base of the cloud about to grow (or, at the end, the last one)
    nan = np.nan
    np.testing.assert_array_equal(cloud_base_per_frame(np.array([nan, nan, 5.0, 7.0, nan])), [5, 5, 5, 7, 7])
    np.testing.assert_array_equal(cloud_base_per_frame(np.array([nan, nan])), [0, 0])


def test_level1_copies_stand_on_their_condensation_height_and_nothing_goes_below_ground(world):
    _, _, record, frames, params, g = world
    mapper = CloudMapper(g, record, frames)
    level1 = np.flatnonzero(g.level == 1)
    for t in (int(g.t0[level1].max()) + 5, STEPS):
        cloud = mapper.step(t)
        assert cloud.positions[:, 2].min() >= 0.0
        water = cloud.cloud_water
        for k, c in enumerate(cloud.copies):
            if g.level[c] != 1:
                continue
            run = slice(cloud.offsets[k], cloud.offsets[k + 1])
            cloudy = cloud.positions[run][water[run] > 1e-5, 2]
            height = record.condensation_height[record.condensation_order[g.parent[c]]]
            # on it, up to the interpolation between this coarse primitive's frames (40 m of rise apart, water
            # switching on at 1 km: a percentile of lerps is not the lerp of percentiles)
            assert abs(np.percentile(cloudy, 1) - height) < 50.0


def test_level2_source_moves_with_its_parent_particle(world):
    _, _, record, frames, _, g = world
    mapper = CloudMapper(g, record, frames)
    child = int(np.flatnonzero(g.level == 2)[0])
    parent = int(g.parent[child])
    for t in (int(g.t0[child]), int(g.t0[child]) + 7, STEPS):
        frame = mapper.step(t)
        k = int(np.flatnonzero(frame.copies == parent)[0])
        particle = frame.positions[frame.offsets[k] + g.parent_particle[child]]
        np.testing.assert_allclose(source_positions(t, np.array([child]), g, record, frames)[0], particle,
                                   atol=2e-3)


def test_copies_hold_the_last_primitive_frame():
    frames = PrimitiveFrames.from_primitive(_primitive(frames=4))
    f0, f1, w = frames.frame_of(np.array([2.5, 3.0, 9.7]))
    np.testing.assert_array_equal(f0, [2, 3, 3])
    np.testing.assert_array_equal(f1, [3, 3, 3])
    np.testing.assert_allclose(w, [0.5, 0.0, 0.0])


def test_steps_in_any_order_equal_a_sequential_run(world):
    _, _, record, frames, _, g = world
    mapper = CloudMapper(g, record, frames)
    steps = list(range(record.first_condensation_step - 2, STEPS + 1, 7))
    sequential = {t: mapper.step(t).positions.copy() for t in steps}
    shuffled = np.random.default_rng(0).permutation(steps)
    buffers = mapper.buffers()
    for t in shuffled:
        np.testing.assert_array_equal(mapper.step(int(t), buffers).positions, sequential[t])
    # and a fresh mapper asked for one step alone
    alone = CloudMapper(g, record, frames).step(steps[-3])
    np.testing.assert_array_equal(alone.positions, sequential[steps[-3]])


def test_same_seed_same_genealogy_other_seed_differs(world):
    density, atmosphere, record, frames, params, g = world
    again = build_genealogy(params, record, frames, density, atmosphere.cell_size_m)
    for name in ("level", "parent", "parent_particle", "t0", "speed", "size", "cell"):
        np.testing.assert_array_equal(getattr(again, name), getattr(g, name))
    other = build_genealogy(MappingParams(**{**params.__dict__, "seed": 9}), record, frames, density,
                            atmosphere.cell_size_m)
    assert not np.array_equal(other.parent, g.parent)


def test_literal_rule_multiplies_counts_and_is_refused_past_the_cap(world, monkeypatch):
    density, atmosphere, record, frames, params, g = world
    literal = MappingParams(**{**params.__dict__, "count_rule": "literal", "max_level": 2})
    lit = build_genealogy(literal, record, frames, density, atmosphere.cell_size_m)
    assert lit.copy_counts[-1, 1] > 10 * g.copy_counts[-1, 1]
    import cumuliform.mapping as mapping
    monkeypatch.setattr(mapping, "MAX_CLOUD_PARTICLES", int(lit.cloud_counts.sum(axis=1).max()) - 1)
    with pytest.raises(MappingError, match="count_rule = 'literal'"):
        build_genealogy(literal, record, frames, density, atmosphere.cell_size_m)


def test_cloud_frame_ids_and_levels(world):
    _, _, record, frames, _, g = world
    frame = CloudMapper(g, record, frames).step(STEPS)
    assert frame.positions.dtype == np.float32
    ids = frame.copy_id
    assert ids.shape == (len(frame.positions),)
    np.testing.assert_array_equal(frame.level, g.level[ids])
    np.testing.assert_array_equal(frame.age, ((STEPS - g.t0[ids]) * frames.frame_dt_s).astype(np.float32))
    assert frame.field("weights") is frame.weights  # computed once, kept
    with pytest.raises(ValueError, match="outside"):
        CloudMapper(g, record, frames).step(STEPS + 1)


def test_cloud_water_follows_the_primitive_particle(world):
    _, _, record, frames, _, g = world
    mapper = CloudMapper(g, record, frames)
    c = g.n_copies - 1
    t = int(g.t0[c]) + 2
    frame = mapper.step(t)
    water = frame.cloud_water
    k = int(np.flatnonzero(frame.copies == c)[0])
    s = float(g.speed[c]) * 2
    f0 = int(math.floor(s)); f1 = min(f0 + 1, frames.n_frames - 1); w = s - f0
    n = frames.counts[f0]
    expected = frames.cloud_water[f0, :n] * (1 - w) + frames.cloud_water[f1, :n] * w
    np.testing.assert_allclose(water[frame.offsets[k]:frame.offsets[k + 1]], expected, rtol=1e-5, atol=1e-9)
    assert water.shape == (len(frame.positions),) and np.all(water >= 0)


def test_copies_play_the_species_their_map_value_picks(world):
    """Several primitives: a copy over a cell of density f plays the first species whose threshold exceeds f; each
    species' copies are mapped from its own primitive, into one step."""
    density, atmosphere, record, frames, params, _ = world
    tall = PrimitiveFrames.from_primitive(_primitive(frames=16, particles=90, seed=7))
    mixed = MappingParams(**{**params.__dict__, "species": ("figure2", "congestus"), "species_thresholds": (0.5,)})
    g = build_genealogy(mixed, record, (frames, tall), density, atmosphere.cell_size_m)
    f = density[g.cell[:, 1], g.cell[:, 0]]
    np.testing.assert_array_equal(g.species, (f >= 0.5).astype(np.int8))
    assert set(np.unique(g.species)) == {0, 1}
    mapper = CloudMapper(g, record, PrimitiveLibrary((frames, tall)))
    t = STEPS
    cloud = mapper.step(t)
    for k, c in enumerate(cloud.copies[:40]):
        primitive = (frames, tall)[g.species[c]]
        s = min(float(g.speed[c]) * (t - g.t0[c]), primitive.n_frames - 1)
        assert np.diff(cloud.offsets)[k] == primitive.count_at(np.array([s]))[0]
        run = slice(cloud.offsets[k], cloud.offsets[k + 1])
        expected = particle_of_copy(t, np.array([c] * (run.stop - run.start)), np.arange(run.stop - run.start), g,
                                    record, mapper.library)
        np.testing.assert_allclose(cloud.positions[run], expected, atol=3e-3)
    with pytest.raises(ValueError, match="2 species need as many primitives"):
        build_genealogy(mixed, record, frames, density, atmosphere.cell_size_m)
