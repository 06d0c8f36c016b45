"""Soundings, parcel theory and the species library; the cheap species simulated in full.

The congestus and cumulonimbus take 20-60 s each: their full shape measures are held by
benchmarks/bench_species.py; here they are held by cheaper consequences (their soundings and parcels).
"""

import dataclasses
import json

import numpy as np
import pytest

from cumuliform.cli import main
from cumuliform.primitive.cache import cache_path
from cumuliform.primitive.fileformat import read_primitive, write_primitive
from cumuliform.primitive.params import PrimitiveParams, Sounding
from cumuliform.primitive.parcel import lift_parcel, source_parcel
from cumuliform.primitive.shape import cloud_shape
from cumuliform.primitive.simulate import simulate_primitive
from cumuliform.primitive.species import species, species_names, species_params
from cumuliform.primitive.thermo import DRY_LAPSE, EPSILON, GRAVITY, pressure_at, saturation_mixing_ratio

# ------------------------------------------------------------------------------------------------ soundings


def test_constant_potential_temperature_is_the_dry_adiabat_and_vapour_round_trips():
    s = Sounding.from_potential_temperature("mixed", (0.0, 1000.0, 3000.0), (300.0, 300.0, 300.0),
                                            (12.0, 10.0, 4.0), surface_pressure_Pa=100_000.0)
    assert -np.diff(s.temperatures_K) / np.diff(s.heights_m) == pytest.approx(DRY_LAPSE, rel=2e-3)
    _, vapour = s.environment(np.array(s.heights_m))
    assert vapour * 1000 == pytest.approx([12.0, 10.0, 4.0], rel=2e-3)  # the solver sees the vapour given
    # the fitted scale height of a 300 K column is close to R T / g = 8.8 km (8.5 to 8.6 km for 285 K mean)
    assert 8000.0 < s.scale_height_m < 9000.0


def test_inversions_and_tropopause_are_found_where_the_textbooks_put_them():
    bomex = species("mediocris").params.sounding
    assert bomex.inversions() == [(1480.0, 2000.0)]  # the trade inversion
    assert bomex.tropopause_m() is None  # it is not a tropopause: the lapse rate recovers above it
    wk = species("cumulonimbus").params.sounding
    assert wk.tropopause_m() == 12_000.0
    assert wk.temperatures_K[wk.heights_m.index(12_000.0)] == pytest.approx(213.0, abs=5.0)  # WK's T_tr
    assert all(bottom >= 12_000.0 for bottom, _ in wk.inversions())  # the stratosphere warms, nothing below
    assert species("humilis").params.sounding.inversions() == [(1300.0, 1500.0)]


@pytest.mark.parametrize("sounding, field", [
    (dict(relative_humidity=(0.5, 0.5)), "sounding.relative_humidity"),
    (dict(relative_humidity=1.5), "sounding.relative_humidity"),
    (dict(heights_m=(0.0, 700.0, 600.0, 6000.0)), "sounding.heights_m"),
    (dict(temperatures_K=(30.0, 20.0, 10.0, 5.0)), "sounding.temperatures_K"),
    (dict(scale_height_m=0.0), "sounding.scale_height_m"),
])
def test_bad_soundings_are_rejected_by_name(sounding, field):
    with pytest.raises(ValueError, match=field):
        PrimitiveParams(sounding=Sounding(**sounding))


def test_old_parameter_dicts_with_one_humidity_still_load():
    data = PrimitiveParams().to_dict()
    for key in ("source_core_excess_K", "source_duration_s"):
        del data[key]
    del data["sounding"]["name"]
    assert PrimitiveParams.from_dict(data).sounding.humidity_knots() == pytest.approx([0.6] * 4)
    profile = dataclasses.replace(Sounding(), relative_humidity=(0.8, 0.7, 0.5, 0.3))
    params = PrimitiveParams(sounding=profile)
    assert PrimitiveParams.from_dict(json.loads(json.dumps(params.to_dict()))) == params


# ------------------------------------------------------------------------------------------------ parcels


@pytest.mark.parametrize("t0, rh", [(300.0, 0.6), (300.0, 0.8), (295.0, 0.5), (305.0, 0.4), (290.0, 0.9)])
def test_lifting_condensation_level_matches_boltons_formula(t0, rh):
    s = Sounding()
    p = pressure_at(0.0, s.surface_pressure_Pa, s.scale_height_m)
    q = rh * saturation_mixing_ratio(t0, p)
    e_hpa = q * p / (EPSILON + q) / 100.0
    t_lcl = 2840.0 / (3.5 * np.log(t0) - np.log(e_hpa) - 4.805) + 55.0  # Bolton (1980), eq. 21
    z_lcl = (t0 - t_lcl) / DRY_LAPSE
    assert lift_parcel(s, 0.0, t0, q, top_m=4000.0, step_m=5.0).lcl_m == pytest.approx(z_lcl, abs=20.0)


def test_a_dry_warm_parcel_feels_g_dT_over_T():
    dry = Sounding(heights_m=(0.0, 10_000.0), temperatures_K=(300.0, 300.0 - DRY_LAPSE * 10_000.0),
                   relative_humidity=0.0)
    ascent = lift_parcel(dry, 0.0, 301.0, 0.0, top_m=5000.0)
    te, _ = dry.environment(ascent.heights_m)
    assert ascent.buoyancy_m_s2 == pytest.approx(GRAVITY * 1.0 / te, rel=1e-6)
    assert ascent.lcl_m is None and ascent.cape_J_kg == 0.0


def test_each_species_parcel_stops_at_its_cap():
    """Parcel theory predicts each species' depth: the undiluted source air is buoyant from its condensation
    level to its cap (the simulated cloud, diluted by entrainment, stays within)."""
    parcels = {name: source_parcel(species(name).params) for name in species_names()}
    depth = {name: a.lnb_m - a.lcl_m for name, a in parcels.items()}
    assert depth["humilis"] < 500.0 < depth["mediocris"] < 2000.0 < depth["congestus"] < 5000.0 < depth["cumulonimbus"]
    assert 1300.0 <= parcels["humilis"].lnb_m <= 1500.0  # inside the subsidence inversion
    assert 1480.0 <= parcels["mediocris"].lnb_m <= 2000.0  # inside the trade inversion
    assert 4500.0 <= parcels["congestus"].lnb_m <= 5500.0  # inside the mid-level stable layer
    cb = parcels["cumulonimbus"]
    assert abs(cb.lnb_m - 12_000.0) < 500.0  # at the tropopause: the anvil's level
    # above it the Boussinesq buoyancy is negative: the stratosphere stops the tower
    assert np.all(cb.buoyancy_m_s2[cb.heights_m > cb.lnb_m + 200.0] < 0)
    # WK report about 2200 J/kg for q_v0 = 14 g/kg with rain falling out; keeping the water (and its weight)
    # in the parcel, as the solver does, costs a few hundred
    assert 1500.0 < cb.cape_J_kg < 2500.0
    assert parcels["humilis"].cape_J_kg < 50.0


# ------------------------------------------------------------------------------------------------ library


def test_every_species_is_documented_valid_and_cached_apart():
    paths = set()
    for name in species_names():
        sp = species(name)
        assert sp.name == name and sp.looks and sp.reference and sp.params.sounding.name
        # the source's air is the environment's own boundary-layer vapour, warmed by the excess
        te, qe = sp.params.sounding.environment(np.array([sp.params.source_height_m]))
        assert sp.params.source_air()[1] == pytest.approx(qe[0], rel=1e-3)
        paths.add(cache_path(sp.params))
    paths.add(cache_path(PrimitiveParams()))
    assert len(paths) == len(species_names()) + 1
    assert {"humilis", "mediocris", "congestus", "cumulonimbus"} <= set(species_names())
    assert species_params(None) == PrimitiveParams()  # no species: the paper's Figure 2 primitive


def test_the_cache_key_depends_on_the_sounding():
    base = species_params("mediocris")
    wetter = dataclasses.replace(base.sounding, relative_humidity=(0.76, 0.94, 0.80, 0.28, 0.28))
    assert cache_path(dataclasses.replace(base, sounding=wetter)) != cache_path(base)


def test_an_unknown_species_is_a_one_line_error():
    with pytest.raises(ValueError, match="unknown cloud species 'nimbostratus': expected one of humilis"):
        species("nimbostratus")


# ------------------------------------------------------------------------------------------------ simulated


@pytest.fixture(scope="module")
def humilis():
    return simulate_primitive(species_params("humilis"))


def _last_shape(primitive):
    last = primitive.n_frames - 1
    return cloud_shape(primitive.frame_positions(last), primitive.frame_cloud_water(last))


def test_humilis_is_flat_and_wide_under_its_inversion(humilis):
    shape = _last_shape(humilis)
    assert shape["aspect"] <= 0.5
    assert shape["top_m"] <= 1500.0  # held by the inversion
    assert abs(shape["base_m"] - source_parcel(species_params("humilis")).lcl_m) < 150.0  # at the LCL
    assert humilis.stats["density_error_max"] <= 0.15  # a stalled source gives 0.5-0.7


def test_mediocris_is_about_as_deep_as_wide():
    primitive = simulate_primitive(species_params("mediocris"))
    shape = _last_shape(primitive)
    assert 0.5 <= shape["aspect"] <= 1.0
    assert shape["top_m"] <= 2000.0  # the trade inversion's top
    assert primitive.stats["density_error_max"] <= 0.15


def test_the_primitive_command_builds_a_species_and_states_its_shape(tmp_path, humilis):
    write_primitive(cache_path(species_params("humilis")), humilis)  # the command finds it in the cache
    out = tmp_path / "humilis"
    assert main(["primitive", "--species", "humilis", "--out", str(out), "--quiet"]) == 0
    stats = json.loads((out / "primitive_stats.json").read_text())
    assert stats["species"] == "humilis" and stats["built_now"] is False
    assert stats["shape"]["aspect"] == pytest.approx(_last_shape(humilis)["aspect"])
    assert stats["sounding"]["name"].startswith("fair-weather")
    assert stats["sounding"]["inversions_m"] == [[1300.0, 1500.0]]
    assert stats["parcel"]["lcl_m"] == source_parcel(species_params("humilis")).lcl_m
    stored = read_primitive(out / "primitive.cfprim")
    assert PrimitiveParams.from_dict(stored.params) == species_params("humilis")  # the file records the sounding
    assert (out / "primitive_strip.png").stat().st_size > 10_000
