"""The hybrid simulation of the presets: Table 1 counts, flat cloud base, the Python API."""

import numpy as np
import pytest

from cumuliform.hybrid import HybridSimulation
from cumuliform.scene import load_scene

TABLE_1 = {"fig1": 1_592_646, "fig5": 4_534_381, "fig6": 492_646, "fig7a": 1_405_644, "fig7b": 1_707_802,
           "fig8": 1_973_087}
"""The paper's Table 1: cloud particles at the last step."""


@pytest.fixture(scope="module")
def simulations(default_primitive_set):
    return {name: HybridSimulation.build(load_scene(name), primitive=default_primitive_set)
            for name in (*TABLE_1, "fig9")}


@pytest.mark.parametrize("name", list(TABLE_1))
def test_presets_reproduce_table_1_within_25_percent(simulations, name):
    sim = simulations[name]
    final = int(sim.genealogy.cloud_counts[-1].sum())
    assert final == pytest.approx(TABLE_1[name], rel=0.25)
    # and the mapping evaluates to exactly that many particles
    assert len(sim.step(sim.steps).positions) == final


def test_fig9_is_sparse(simulations):
    fig9 = simulations["fig9"]
    area_km2 = np.prod(fig9.density.shape) * (fig9.scene.atmosphere.cell_size_m / 1000.0) ** 2
    per_km2 = {name: simulations[name].genealogy.cloud_counts[-1].sum()
               / (np.prod(simulations[name].density.shape) * (simulations[name].scene.atmosphere.cell_size_m / 1e3) ** 2)
               for name in TABLE_1}
    assert fig9.genealogy.cloud_counts[-1].sum() / area_km2 < min(per_km2.values())


def test_recursion_reaches_deeper_levels_and_condensation_starts_near_step_350(simulations):
    for name in ("fig6", "fig7a", "fig7b", "fig8"):
        sim = simulations[name]
        assert sim.genealogy.copy_counts[-1, 1] > 0  # level-2 copies exist
        assert 330 <= sim.record.first_condensation_step <= 370  # paper: "around step 350"


def test_vapour_and_condensation_particles_api(simulations):
    sim = simulations["fig7a"]
    positions, condensed = sim.vapour_particles(420)
    assert positions.shape == (sim.record.n_particles, 3)
    assert condensed.sum() == sim.step_counts()["condensation_particles"][420]
    frame = sim.step(420)
    assert frame.positions.dtype == np.float32
    assert set(np.unique(frame.level)) <= set(range(1, sim.scene.mapping.max_level + 1))


@pytest.mark.parametrize("name", [*TABLE_1, "fig9"])
def test_clouds_stand_on_the_condensation_level_and_deeper_levels_build_them(simulations, name):
    """Issue 11's measures, in every preset, early in the growth and at the last step: each level-1 copy's base
    (1st percentile of its cloudy particles) within 50 m of the height where its source condensed, the bases of a
    step spread by at most 30 m, at most 0.5 % of any copy's cloud water more than 100 m below its family's
    level-1 base, no particle below the ground."""
    from cumuliform.report import base_report

    sim = simulations[name]
    for t in (sim.record.first_condensation_step + 60, sim.steps):
        report = base_report(sim, t)
        assert report["level1_copies"] > 0
        assert report["level1_base_minus_condensation_m"]["max_abs"] <= 50.0, report
        assert report["level1_base_std_m"] <= 30.0, report
        assert report["worst_share_of_water_100m_below_family_base"] <= 0.005, report
        assert report["particles_below_ground"] == 0, report


@pytest.mark.parametrize("name", ["fig7a", "fig9"])
def test_cumulus_presets_are_fields_of_separate_clouds(simulations, name):
    """Seen from above at the last step, a cumulus preset is many clouds with clear sky between them, their outlines
    as ragged as real fields' (area-perimeter dimension about 1.35, Lovejoy 1982), not one merged mass (the species
    at the paper's R0 = 1.5 made fig7a one cloud covering 1.3 times the map)."""
    from cumuliform.report import field_shape

    shape = field_shape(simulations[name], simulations[name].steps)
    assert shape["clouds"] >= 10 and 0.05 < shape["cover"] < 0.5, shape
    assert 1.2 < shape["fractal_dimension"] < 1.5, shape


def test_a_sheared_wind_makes_clouds_lean_by_shear_times_rise_time(default_primitive_set):
    """Each particle of a copy drifts ahead of its base by shear x the time integral of its height above the base
    (a parcel rising steadily to h over a time T leans by shear h T / 2); bases drift with the wind at their height."""
    import dataclasses
    from pathlib import Path

    from cumuliform.primitive.primitive_set import growth_curves
    from cumuliform.wind import WindProfile

    from cumuliform.mapping import CloudMapper

    scene = load_scene(str(Path(__file__).parent / "scenes" / "tiny.toml"))
    shear = 4.0 / 1000.0  # 4 m/s per km, along +x
    calm = HybridSimulation.build(scene, primitive=default_primitive_set)
    # the same copies (a wind also moves the vapour to other cells, so the genealogy would differ), in the wind
    windy = CloudMapper(calm.genealogy, dataclasses.replace(calm.record, wind=WindProfile(shear_per_km=4.0)),
                        calm.mapper.library)
    t = scene.steps
    a, b = calm.step(t), windy.step(t)
    np.testing.assert_array_equal(a.copies, b.copies)
    g = calm.genealogy
    base = growth_curves(default_primitive_set)["cloud_base_m"]
    dt = scene.atmosphere.dt_s
    checked = 0
    for k, c in enumerate(a.copies):
        if g.level[c] != 1:
            continue
        run = slice(a.offsets[k], a.offsets[k + 1])
        moved = b.positions[run].astype(np.float64) - a.positions[run]
        particle = calm.record.condensation_order[g.parent[c]]
        z_c = calm.record.condensation_height[particle]
        age = (t - calm.record.condensed_step[particle]) * dt  # the base drifts from the moment it condensed
        np.testing.assert_allclose(np.median(moved[:, 1]), 0.0, atol=1e-3)  # nothing across the wind
        # the base drifts with the wind at the condensation level, shear x z_c (no wind at the ground here) ...
        lean = moved[:, 0] - shear * z_c * age
        # ... and each particle leans by shear x the integral of its height above the base over its life: the
        # copy plays the primitive A times faster and R times larger; integrated here frame by frame
        s = g.speed[c] * (t - g.t0[c])
        frames = int(min(np.floor(s), default_primitive_set.n_frames - 1))
        heights = default_primitive_set.positions[: frames + 1, : len(lean), 2] - np.nan_to_num(
            base[: frames + 1, None], nan=np.nanmin(base))
        integral = np.nansum(heights, axis=0) * dt / g.speed[c] * g.size[c]  # held past the end: frozen
        cloudy = a.cloud_water[run] > 1e-5
        expected = shear * integral[cloudy]
        assert np.abs(lean[cloudy] - expected).max() < 0.1 * np.abs(expected).max() + 20.0
        # the cloud leans downwind with height: tops ahead of bases
        top = a.positions[run][cloudy, 2] > np.percentile(a.positions[run][cloudy, 2], 90)
        assert lean[cloudy][top].mean() > 100.0
        checked += 1
    assert checked >= 3


def test_copies_with_a_lifetime_evaporate_from_the_edges_inward_then_go(default_primitive_set):
    import dataclasses
    from pathlib import Path

    scene = load_scene(str(Path(__file__).parent / "scenes" / "tiny.toml"))
    scene = dataclasses.replace(scene, mapping=dataclasses.replace(scene.mapping, lifetime_s=150.0,
                                                                   lifetime_spread=0.0, dissipation_s=300.0))
    sim = HybridSimulation.build(scene, primitive=default_primitive_set)
    g = sim.genealogy
    c = int(np.flatnonzero(g.level == 1)[0])
    start = g.decay[c]
    assert start == pytest.approx(g.t0[c] + 15.0)  # 150 s after its selection, in 10 s steps
    end = start + 30.0

    def cloud_of(t):
        cloud = sim.step(int(t))
        k = np.flatnonzero(cloud.copies == c)
        if k.size == 0:
            return None
        run = slice(cloud.offsets[k[0]], cloud.offsets[k[0] + 1])
        return cloud.cloud_water[run].copy(), cloud.positions[run].copy()

    steps = np.arange(np.ceil(start), np.floor(end))
    cloudy_counts, widths, masses = [], [], []
    for t in steps:
        water, positions = cloud_of(t)
        cloudy = water > 1e-5
        cloudy_counts.append(int(cloudy.sum()))
        masses.append(float(water.sum()))
        xy = positions[cloudy, :2]
        widths.append(float(np.ptp(xy[:, 0])) if len(xy) else 0.0)
    # it fades over the dissipation time (the young copy is still growing meanwhile), it does not pop
    assert cloudy_counts[0] > 10 * max(cloudy_counts[-1], 1)
    assert 0.1 * masses[0] < masses[len(masses) // 2] < 0.9 * masses[0]
    assert max(-np.diff(masses)) < 0.3 * masses[0]
    assert widths[-3] < 0.8 * widths[0]  # and shrinks
    # the particles that clear first are the thinnest, at the edges, not the core: against the same copy without
    # a lifetime (the first copy is selected before any lifetime matters)
    undecayed = HybridSimulation.build(load_scene(str(Path(__file__).parent / "scenes" / "tiny.toml")),
                                       primitive=default_primitive_set)
    assert (undecayed.genealogy.t0[c], undecayed.genealogy.parent[c]) == (g.t0[c], g.parent[c])  # the same copy
    t = int(steps[len(steps) // 3])
    full = undecayed.step(t)
    k = int(np.flatnonzero(full.copies == c)[0])
    run = slice(full.offsets[k], full.offsets[k + 1])
    water, left = full.cloud_water[run], cloud_of(t)[0]
    cleared, kept = (water > 1e-5) & (left <= 1e-5), left > 1e-5
    assert cleared.sum() > 0 and kept.sum() > 0
    assert water[cleared].max() <= water[kept].min()
    centre = full.positions[run][kept].mean(axis=0)
    distance = np.linalg.norm(full.positions[run] - centre, axis=1)
    assert np.median(distance[cleared]) > np.median(distance[kept])
    assert cloud_of(np.ceil(end)) is None  # gone
    assert sim.mapper.count(int(np.ceil(end))) == sim.step(int(np.ceil(end))).n_particles  # counts agree
    # any step on its own: a fresh simulation evaluates one step alone to the same bytes
    again = HybridSimulation.build(scene, primitive=default_primitive_set)
    t = int(steps[len(steps) // 2])
    np.testing.assert_array_equal(again.step(t).cloud_water, sim.step(t).cloud_water)


def test_levels_filled_by_the_presets(simulations):
    """docs/reproduction.md's account of how deep each preset's recursion goes (copies per level, last step)."""
    filled = {name: int((sim.genealogy.copy_counts[-1] > 0).sum()) for name, sim in simulations.items()}
    assert filled["fig6"] == 2 and filled["fig7a"] == 3 and filled["fig8"] == 3
    fig8 = simulations["fig8"]
    m = fig8.scene.mapping
    ts4 = fig8.record.first_condensation_step + 3 * m.level_delay_steps
    assert ts4 > fig8.steps  # level 4's window opens after the last step
