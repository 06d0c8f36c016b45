"""The clear-sky model (render/sky.py) against analytic integrals, brute-force quadrature and published values."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from numba import njit

from cumuliform.render import sky as S
from cumuliform.render import sky_kernels as K
from cumuliform.render.lights import sun_direction

RB = 6_360_000.0


@pytest.fixture(scope="module")
def atm() -> S.Atmosphere:
    return S.Atmosphere()


@pytest.fixture(scope="module")
def single() -> S.Atmosphere:
    return S.Atmosphere(S.SkySettings(multiple_scattering=False))


# ---------------------------------------------------------------------------------------------------------------
# a brute-force reference: NumPy, spectral, no tables


def _density(atmosphere: S.Atmosphere, h: np.ndarray) -> np.ndarray:
    """(..., 3) relative densities (Rayleigh, Mie, ozone)."""
    s = atmosphere.settings
    h = np.maximum(h, 0.0)
    return np.stack([np.exp(-h / s.rayleigh_scale_height), np.exp(-h / s.aerosol_scale_height),
                     np.maximum(0.0, 1.0 - np.abs(h - 25_000.0) / 15_000.0)], axis=-1)


def _columns_along(atmosphere: S.Atmosphere, p: np.ndarray, d: np.ndarray, length: float, n: int) -> np.ndarray:
    """Column densities along a straight ray from planet-frame p, trapezoid rule on n points."""
    t = np.linspace(0.0, length, n)
    q = p[None, :] + t[:, None] * d[None, :]
    rho = _density(atmosphere, np.linalg.norm(q, axis=1) - RB)
    return np.trapezoid(rho, t, axis=0)


def _to_top(p: np.ndarray, d: np.ndarray, rt: float) -> float:
    b = float(p @ d)
    return -b + math.sqrt(b * b - float(p @ p) + rt * rt)


def _sun_column(atmosphere: S.Atmosphere, q: np.ndarray, sun: np.ndarray) -> np.ndarray:
    rt = RB + atmosphere.settings.atmosphere_height
    return _columns_along(atmosphere, q, sun, _to_top(q, sun, rt), 4000)


def _brute_single_scattering(atmosphere: S.Atmosphere, origin: np.ndarray, d: np.ndarray, length: float,
                             sun: np.ndarray, n: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """(transmittance rgb, single-scattered radiance rgb) along a ray from scene point ``origin``: midpoint rule
    with n points, the sun's optical depth at each point integrated anew (4000 points)."""
    s = atmosphere.settings
    coef = atmosphere.coef
    p0 = origin + np.array([0.0, 0.0, RB + s.ground_altitude])
    dt = length / n
    t = (np.arange(n) + 0.5) * dt
    q = p0[None, :] + t[:, None] * d[None, :]
    r = np.linalg.norm(q, axis=1)
    rho = _density(atmosphere, r - RB)
    ext = rho @ coef[[0, 2, 3]]  # (n, 16)
    tau_mid = np.cumsum(ext, axis=0) * dt - 0.5 * ext * dt
    sun_tau = np.array([_sun_column(atmosphere, qi, sun) for qi in q]) @ coef[[0, 2, 3]]
    nu = float(d @ sun)
    p_r = 3.0 / (16.0 * math.pi) * (1.0 + nu * nu)
    g = s.aerosol_asymmetry
    p_m = 3.0 / (8.0 * math.pi) * (1 - g * g) / (2 + g * g) * (1 + nu * nu) / (1 + g * g - 2 * g * nu) ** 1.5
    source = (rho[:, :1] * coef[0] * p_r + rho[:, 1:2] * coef[1] * p_m) * np.exp(-sun_tau)
    radiance = (np.exp(-tau_mid) * source).sum(axis=0) * dt
    transmittance = np.exp(-ext.sum(axis=0) * dt)
    w = atmosphere.rgb_weights
    return w @ transmittance, w @ radiance * s.sun_irradiance


# ---------------------------------------------------------------------------------------------------------------
# published values


def _bodhaine_eq30(lam_nm: np.ndarray) -> np.ndarray:
    """Bodhaine et al. (1999) eq. 30: their fit of the Rayleigh optical depth at sea level, 1013.25 hPa, 45 deg
    latitude, 360 ppm CO2 (0.2426 at 440 nm, 0.0973 at 550 nm, 0.0410 at 680 nm)."""
    lam = lam_nm * 1e-3
    return 0.0021520 * (1.0455996 - 341.29061 * lam**-2 - 0.90230850 * lam**2) / (
        1.0 + 0.0027059889 * lam**-2 - 85.968563 * lam**2)


def test_rayleigh_optical_depth_matches_bodhaine() -> None:
    lam = np.array([400.0, 440.0, 500.0, 550.0, 600.0, 680.0, 700.0])
    ours = S.rayleigh_optical_depth(lam)
    np.testing.assert_allclose(ours, _bodhaine_eq30(lam), rtol=4e-3)
    assert abs(ours[3] - 0.0973) < 0.0005 and abs(ours[1] - 0.2426) < 0.001


def test_zenith_transmittance_is_beer_lambert_of_the_published_depths(atm: S.Atmosphere) -> None:
    """The table's optical depth straight up from sea level: Rayleigh as Bodhaine (bin-averaged), aerosols as set
    (0.1 at 550 nm), ozone 300 DU times its cross-section."""
    tau = atm.optical_depth(0.0, 1.0)
    lam = S._bin_nm()
    rayleigh = _bodhaine_eq30(lam).mean(axis=1)
    aerosol = 0.1 * ((lam / 550.0) ** -1.3).mean(axis=1)
    ozone = 300 * S.DOBSON_UNIT * S._OZONE_CROSS_SECTION[np.arange(32).reshape(16, 2)].mean(axis=1)
    np.testing.assert_allclose(tau, rayleigh + aerosol + ozone, rtol=5e-3)
    # 550 nm bin: 0.0973 + 0.1 + 0.032 (ozone)
    assert abs(tau[7] - (0.097 + 0.1 + 0.030)) < 0.005


def test_vertical_columns_are_the_analytic_integral(atm: S.Atmosphere) -> None:
    top = 100_000.0
    for h in (0.0, 1500.0, 12_000.0, 30_000.0):
        cols = np.array(K.column_to_top(atm.columns, RB + h, 1.0, atm.atm))
        exact_r = 8000.0 * (math.exp(-h / 8000.0) - math.exp(-top / 8000.0))
        exact_m = 1200.0 * (math.exp(-h / 1200.0) - math.exp(-top / 1200.0))

        def tent(z: float) -> float:  # integral of the ozone tent from 0 to z
            a = min(max(z, 10_000.0), 25_000.0) - 10_000.0
            b = min(max(z, 25_000.0), 40_000.0) - 25_000.0
            return a * a / 30_000.0 + b - b * b / 30_000.0

        exact = np.array([exact_r, exact_m, tent(top) - tent(h)])
        # on a table row (sea level) the quadrature's error; between rows (in r) bilinear interpolation adds up to
        # 0.8 % of the aerosol column: below 3e-4 in optical depth
        np.testing.assert_allclose(cols, exact, rtol=1e-3 if h == 0.0 else 8e-3, atol=1.0)
        assert np.abs((cols - exact) @ atm.coef[[0, 2, 3]]).max() < 3e-4


@pytest.mark.parametrize("h, mu", [(0.0, 0.0), (2000.0, 0.0), (10_000.0, -0.05), (500.0, 0.05), (0.0, 0.2)])
def test_slant_and_horizontal_columns_match_quadrature(atm: S.Atmosphere, h: float, mu: float) -> None:
    """Rays through the densest air (grazing, dipping below the start) against a 400k-point trapezoid rule."""
    p = np.array([0.0, 0.0, RB + h])
    d = np.array([math.sqrt(1 - mu * mu), 0.0, mu])
    exact = _columns_along(atm, p, d, _to_top(p, d, RB + 100_000.0), 400_000)
    cols = np.array(K.column_to_top(atm.columns, RB + h, mu, atm.atm))
    np.testing.assert_allclose(cols, exact, rtol=6e-3)


# ---------------------------------------------------------------------------------------------------------------
# aerial perspective


def test_aerial_perspective_transmittance_is_beer_lambert(atm: S.Atmosphere) -> None:
    """Horizontal rays of 0.5-2 km (curvature raises them < 0.35 m: flat air) have T = exp(-sigma_t(h) L)
    per bin; longer and slanted rays match quadrature."""
    view = atm.view((0.0, 0.0, 800.0), sun_direction(30, 120))
    w = atm.rgb_weights
    for z, length in ((800.0, 500.0), (800.0, 2000.0)):
        rho = _density(atm, np.array(z))
        exact = w @ np.exp(-(rho @ atm.coef[[0, 2, 3]]) * length)
        t_rays, _ = atm.rays([[0.0, 0.0, z]], [[1.0, 0.0, 0.0]], [length], view.sun_direction)
        t_tab, _ = view.aerial_perspective([[1.0, 0.0, 0.0]], [length])
        np.testing.assert_allclose(t_rays[0], exact, rtol=2e-4)
        np.testing.assert_allclose(t_tab[0], exact, rtol=2e-3)
    for d, length in (([0.0, 1.0, 0.0], 30_000.0), ([0.6, 0.0, 0.8], 20_000.0), ([0.0, 0.995, -0.0998], 8000.0)):
        d = np.array(d) / np.linalg.norm(d)
        exact = w @ np.exp(-_columns_along(atm, np.array([0, 0, RB + 800.0]), d, length, 100_000)
                           @ atm.coef[[0, 2, 3]])
        t_rays, _ = atm.rays([[0.0, 0.0, 800.0]], [d], [length], view.sun_direction)
        t_tab, _ = view.aerial_perspective([d], [length])
        np.testing.assert_allclose(t_rays[0], exact, rtol=1e-3)
        np.testing.assert_allclose(t_tab[0], exact, rtol=1e-2)


@pytest.mark.parametrize("d, length", [
    ([0.0, 1.0, 0.0], 20_000.0),    # horizontal, toward the sun's azimuth
    ([0.0, -1.0, 0.0], 20_000.0),   # away from the sun
    ([1.0, 0.0, 0.0], 5000.0),      # sideways, short
    ([0.0, 0.8, 0.6], 15_000.0),    # climbing toward the sun
    ([0.3, -0.9, -0.1], 9000.0),    # descending
])
def test_inscattering_matches_brute_force(single: S.Atmosphere, d: list[float], length: float) -> None:
    """Single scattering along a ray (sun 20 degrees up), against a midpoint rule with 1500 points whose sun
    optical depths are integrated anew at each point: 1 % for the marched rays, 3 % for the camera's table."""
    sun = sun_direction(20, 0)
    d = np.array(d) / np.linalg.norm(d)
    origin = np.array([0.0, 0.0, 1500.0])
    t_ref, l_ref = _brute_single_scattering(single, origin, d, length, sun)
    t_rays, l_rays = single.rays([origin], [d], [length], sun)
    np.testing.assert_allclose(t_rays[0], t_ref, rtol=2e-3)
    np.testing.assert_allclose(l_rays[0], l_ref, rtol=1e-2)
    view = single.view(origin, sun)
    t_tab, l_tab = view.aerial_perspective([d], [length])
    np.testing.assert_allclose(t_tab[0], t_ref, rtol=1e-2)
    np.testing.assert_allclose(l_tab[0], l_ref, rtol=3e-2)


@pytest.mark.parametrize("d", [[0.0, 0.0, 1.0], [0.0, 0.5, 0.866], [0.7, -0.7, 0.15], [0.0, -1.0, 0.4]])
def test_sky_radiance_matches_brute_force(single: S.Atmosphere, d: list[float]) -> None:
    """The sky-view table against the brute-force march to the top (single scattering, sun 35 degrees up)."""
    sun = sun_direction(35, 0)
    d = np.array(d) / np.linalg.norm(d)
    origin = np.array([0.0, 0.0, 300.0])
    p0 = origin + [0, 0, RB]
    length = _to_top(p0, d, RB + 100_000.0)
    _, l_ref = _brute_single_scattering(single, origin, d, length, sun, n=3000)
    view = single.view(origin, sun)
    np.testing.assert_allclose(view.radiance(d, sun_disk=False), l_ref, rtol=3e-2)


# ---------------------------------------------------------------------------------------------------------------
# the sun


def test_sun_reddens_toward_the_horizon(atm: S.Atmosphere) -> None:
    ratios = []
    for el in (60.0, 20.0, 5.0, 1.0):
        e = atm.view((0.0, 0.0, 10.0), sun_direction(el, 90)).sun_irradiance([0.0, 0.0, 0.0])
        assert (e >= 0).all() and e[0] > e[1] > e[2] * 0.999
        ratios.append(e[0] / max(e[2], 1e-30))
    assert all(b > 1.3 * a for a, b in zip(ratios[:-1], ratios[1:-1])), ratios  # at 1 degree blue is ~0
    high = atm.view((0.0, 0.0, 10.0), sun_direction(60, 90)).sun_irradiance([0.0, 0.0, 0.0])
    assert 0.65 * math.pi < high[1] < 0.85 * math.pi  # tau(550) = 0.23 at airmass 1.15


@pytest.mark.parametrize("el", [60.0, 10.0, 3.0, 1.0])
def test_sun_irradiance_is_beer_lambert_along_the_sun_ray(atm: S.Atmosphere, el: float) -> None:
    sun = sun_direction(el, 45)
    point = np.array([0.0, 0.0, 200.0])
    e = atm.view((0.0, 0.0, 10.0), sun).sun_irradiance(point)
    exact = atm.rgb_weights @ np.exp(-_sun_column(atm, point + [0, 0, RB], sun) @ atm.coef[[0, 2, 3]])
    # deep red sunlight lies outside sRGB: its blue is clipped at 0
    np.testing.assert_allclose(e / math.pi, np.maximum(exact, 0.0), rtol=2e-2, atol=3e-4)


def test_sun_below_the_horizon_lights_only_high_points(atm: S.Atmosphere) -> None:
    view = atm.view((0.0, 0.0, 10.0), sun_direction(-2, 0))
    low, high = view.sun_irradiance([[0.0, 0.0, 0.0], [0.0, 0.0, 8000.0]])
    assert (low == 0).all()
    assert high[0] > 1e-3 and high[0] > 3 * high[2]  # a red sun on high cloud tops after sunset


def test_sun_disk_carries_the_sun_irradiance(atm: S.Atmosphere) -> None:
    """Integrating the drawn disk over its solid angle gives the sun's irradiance (limb darkening normalised)."""
    sun = sun_direction(40, 30)
    view = atm.view((0.0, 0.0, 0.0), sun)
    alpha = math.radians(0.53 / 2)
    u = np.cross(sun, [0, 0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(sun, u)
    n = 201
    x = (np.arange(n) + 0.5) / n * 2.2 * alpha - 1.1 * alpha
    xx, yy = np.meshgrid(x, x)
    dirs = sun + xx[..., None] * u + yy[..., None] * v
    disk = view.radiance(dirs, sun_disk=True) - view.radiance(dirs, sun_disk=False)
    e = disk.reshape(-1, 3).sum(axis=0) * (2.2 * alpha / n) ** 2
    np.testing.assert_allclose(e, view.sun_irradiance(np.zeros(3)), rtol=2e-2)


# ---------------------------------------------------------------------------------------------------------------
# energy, symmetry, sanity


def _hemisphere_irradiance(view: S.SkyView, up: bool, n: int = 160) -> np.ndarray:
    mu = (np.arange(n) + 0.5) / n
    phi = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * math.pi
    m, p = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - m**2)
    d = np.stack([s * np.cos(p), s * np.sin(p), m if up else -m], -1)
    return (view.radiance(d, sun_disk=False) * m[..., None]).sum(axis=(0, 1)) * (2 * math.pi / (n * 2 * n))


@pytest.mark.parametrize("el", [90.0, 30.0])
def test_energy_is_conserved(el: float) -> None:
    """A conservative atmosphere (Rayleigh only) over a black ground: the sun's flux at the top equals the
    direct and diffuse flux on the ground plus the flux going back to space. Single scattering alone loses
    3-11 % (blue most); Hillaire's multiple scattering brings it within 2 %."""
    sun = sun_direction(el, 0)
    expected = math.pi * math.sin(math.radians(el))
    for ms, tol in ((False, None), (True, 0.02)):
        atm = S.Atmosphere(S.SkySettings(aerosol_optical_depth=0.0, ozone=0.0, ground_albedo=0.0,
                                         multiple_scattering=ms))
        low = atm.view((0.0, 0.0, 0.0), sun)
        top = atm.view((0.0, 0.0, 99_000.0), sun)
        total = (low.sun_irradiance(np.zeros(3)) * math.sin(math.radians(el)) + _hemisphere_irradiance(low, True)
                 + _hemisphere_irradiance(top, False)) / expected
        if tol is None:
            assert (total < 0.99).any(), total
        else:
            np.testing.assert_allclose(total, 1.0, atol=tol)


def test_sky_is_finite_positive_and_mirror_symmetric(atm: S.Atmosphere) -> None:
    rng = np.random.default_rng(3)
    d = rng.normal(size=(5000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for el in (60.0, 5.0, 0.0, -2.0, -8.0):
        sun = sun_direction(el, 200)
        view = atm.view((100.0, -50.0, 1200.0), sun)
        radiance = view.radiance(d)
        assert np.isfinite(radiance).all() and (radiance >= 0).all()
        # mirror the directions about the sun's vertical plane
        h = np.array([sun[0], sun[1], 0.0]) / math.hypot(sun[0], sun[1])
        mirrored = 2 * (d @ h)[:, None] * h - d
        mirrored[:, 2] = d[:, 2]
        np.testing.assert_allclose(view.radiance(mirrored, sun_disk=False), view.radiance(d, sun_disk=False),
                                   rtol=1e-5, atol=1e-9)
        t, l_in = view.aerial_perspective(d, rng.uniform(0, 60_000, 5000))
        assert np.isfinite(t).all() and np.isfinite(l_in).all() and (t >= 0).all() and (t <= 1.0001).all()
        for field in view.skylight(np.linspace(0, 20_000, 7)):
            assert np.isfinite(field).all() and (field >= 0).all()


def test_skylight_irradiance_is_the_hemisphere_integral(atm: S.Atmosphere) -> None:
    view = atm.view((0.0, 0.0, 0.0), sun_direction(25, 0))
    np.testing.assert_allclose(view.skylight(0.0).irradiance, _hemisphere_irradiance(view, True), rtol=3e-2)
    light = view.skylight(0.0)
    assert (light.zenith < light.horizon).all()  # the horizon is brighter than the zenith
    assert (light.zenith[2] > light.zenith[0]) and (light.upper[2] > light.upper[0])  # and the sky blue


def test_tables_do_not_depend_on_the_thread_count() -> None:
    import numba

    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = S.Atmosphere().view((0.0, 0.0, 500.0), sun_direction(10, 30)).tables
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        two = S.Atmosphere().view((0.0, 0.0, 500.0), sun_direction(10, 30)).tables
    finally:
        numba.set_num_threads(before)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)


# ---------------------------------------------------------------------------------------------------------------
# colour


def test_cie_fit_matches_the_tabulated_functions() -> None:
    """Wyman, Sloan & Shirley's fit against Mitsuba's CIE 1931 tables (their paper: errors < 0.03)."""
    if os.environ.get("CUMULIFORM_SKIP_MITSUBA") == "1":
        pytest.skip("CUMULIFORM_SKIP_MITSUBA=1")
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    lam = np.arange(390.0, 711.0, 5.0)
    reference = np.array([list(mi.cie1931_xyz(float(x))) for x in lam])
    np.testing.assert_allclose(S.cie_xyz(lam), reference, atol=0.03)


def test_white_balance_makes_the_sun_white(atm: S.Atmosphere) -> None:
    np.testing.assert_allclose(atm.rgb_weights.sum(axis=1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(S.xyz_from_rgb([math.pi] * 3)[1], 1.0, rtol=1e-12)
    assert 125_000 < S.SOLAR_ILLUMINANCE_LUX < 137_000  # published: 128-135 klux


def _mitsuba_sky(turbidity: float, sun: np.ndarray):
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    sky = mi.load_dict({"type": "sunsky", "sun_direction": list(map(float, sun)), "turbidity": turbidity,
                        "albedo": 0.3, "sun_scale": 0.0})

    def radiance(d: np.ndarray) -> np.ndarray:
        si = dr.zeros(mi.SurfaceInteraction3f)
        si.wi = -mi.ScalarVector3f(*(d / np.linalg.norm(d)))
        return np.array(sky.eval(si))

    return radiance


def test_sky_against_hosek_wilkie() -> None:
    """Mitsuba 3's ``sunsky`` (the Hosek-Wilkie 2012 model fitted to path-traced skies) at turbidity 1 (no
    aerosol in Preetham's turbidity relation) against our aerosol-free sky: the luminance pattern normalised
    at the zenith within 25 % at elevations 10-60 degrees (our sky is 10-23 % darker 90 degrees from a low sun;
    elsewhere within 15 %), the zenith's chromaticity within 0.02 in x and y.
    (Absolute levels are not compared: Mitsuba's sky and sun differ from ours by a constant factor of 2, which
    the energy test rules out on our side.)"""
    if os.environ.get("CUMULIFORM_SKIP_MITSUBA") == "1":
        pytest.skip("CUMULIFORM_SKIP_MITSUBA=1")
    to_xyz = np.linalg.inv(S._XYZ_TO_SRGB)
    atm = S.Atmosphere(S.SkySettings(aerosol_optical_depth=0.0, ground_albedo=0.3))
    for el in (10.0, 30.0, 60.0):
        sun = sun_direction(el, 0)
        hosek = _mitsuba_sky(1.0, sun)
        view = atm.view((0.0, 0.0, 1.0), sun)
        zm = to_xyz @ hosek(np.array([0.0, 0.0, 1.0]))
        zo = S.xyz_from_rgb(view.radiance([0.0, 0.0, 1.0], sun_disk=False))
        np.testing.assert_allclose(zo[:2] / zo.sum(), zm[:2] / zm.sum(), atol=0.02)
        for az in (0.0, 45.0, 90.0, 135.0, 180.0):
            for e in (10.0, 30.0, 60.0):
                d = np.array(sun_direction(e, az))
                if math.degrees(math.acos(min(float(d @ sun), 1.0))) < 15.0:
                    continue  # Hosek's circumsolar region
                m = (to_xyz @ hosek(d))[1] / zm[1]
                o = S.xyz_from_rgb(view.radiance(d, sun_disk=False))[1] / zo[1]
                assert abs(o / m - 1.0) < 0.25, (el, az, e, o / m)


# ---------------------------------------------------------------------------------------------------------------
# the renderer's interface


@njit(cache=False)
def _lookups(t: S.SkyTables, d: np.ndarray, dist: float, p: np.ndarray) -> np.ndarray:
    out = np.zeros(18)
    out[0:3] = K.sky_rgb(t.skyview, t.geo, d[0], d[1], d[2])
    out[3:9] = K.aerial_rgb(t.ap, t.geo, d[0], d[1], d[2], dist)
    out[9:12] = K.sun_rgb(t.trans_rgb, t.geo, t.atm, p[0], p[1], p[2])
    out[12:15] = K.skylight_rgb(t.skylight, t.geo, p[2], K.SKY_UPPER)
    out[15:18] = K.sun_disk_rgb(t.trans_rgb, t.geo, t.atm, d[0], d[1], d[2])
    return out


def test_njit_lookups_match_the_numpy_api(atm: S.Atmosphere) -> None:
    sun = sun_direction(12, 75)
    view = atm.view((200.0, 300.0, 900.0), sun)
    for d in ([0.2, 0.9, 0.3], list(sun)):
        d = np.array(d) / np.linalg.norm(d)
        p = np.array([1000.0, -2000.0, 2500.0])
        out = _lookups(view.tables, d, 12_000.0, p)
        np.testing.assert_allclose(out[0:3] + out[15:18], view.radiance(d), rtol=1e-5)
        t, l_in = view.aerial_perspective(d, 12_000.0)
        np.testing.assert_allclose(out[3:9], np.concatenate([t, l_in]), rtol=1e-5)
        np.testing.assert_allclose(out[9:12], view.sun_irradiance(p), rtol=1e-5)
        np.testing.assert_allclose(out[12:15], view.skylight(p[2]).upper, rtol=1e-5)


def test_lights_for_todays_renderer(atm: S.Atmosphere) -> None:
    view = atm.view((0.0, 0.0, 500.0), sun_direction(8, 180))
    sun = view.sun((0.0, 0.0, 1500.0))
    np.testing.assert_allclose(sun.irradiance, view.sun_irradiance([0.0, 0.0, 1500.0]), rtol=1e-6)
    sky = view.uniform_sky(1500.0)
    np.testing.assert_allclose(sky.radiance, view.skylight(1500.0).upper, rtol=1e-6)


def test_ground_irradiance_and_radiance(atm: S.Atmosphere) -> None:
    sun = sun_direction(40, 0)
    view = atm.view((0.0, 0.0, 500.0), sun)
    e_sun, e_sky = view.ground_irradiance([[0.0, 0.0, 0.0]])
    np.testing.assert_allclose(e_sun[0], view.sun_irradiance(np.zeros(3)) * math.sin(math.radians(40)), rtol=1e-5)
    np.testing.assert_allclose(e_sky[0], view.skylight(0.0).irradiance, rtol=1e-6)
    lit = view.ground_radiance([[0.0, 0.0, 0.0]], (0.2, 0.2, 0.2))
    shadowed = view.ground_radiance([[0.0, 0.0, 0.0]], (0.2, 0.2, 0.2), sun_visibility=0.0)
    np.testing.assert_allclose(lit[0], 0.2 / math.pi * (e_sun[0] + e_sky[0]), rtol=1e-6)
    assert (shadowed < 0.35 * lit).all() and (shadowed[0, 2] > shadowed[0, 0])  # blue shadows


def test_ground_texture_tiles_and_reads_images(tmp_path) -> None:
    from PIL import Image

    tex = S.GroundTexture(scale=1000.0, seed=4)
    x = np.linspace(0, 3000, 301)
    np.testing.assert_allclose(tex.albedo_at(x, 7.0), tex.albedo_at(x + 1000.0, 1007.0), atol=1e-6)
    np.testing.assert_allclose(tex.tile.reshape(-1, 3).mean(axis=0), (0.13, 0.15, 0.11), rtol=0.15)
    pixels = np.zeros((2, 2, 3), dtype=np.uint8)
    pixels[0] = 255  # top row white
    Image.fromarray(pixels).save(tmp_path / "g.png")
    img = S.GroundTexture(image=str(tmp_path / "g.png"), scale=2.0)
    np.testing.assert_allclose(img.albedo_at(0.5, 1.5), 1.0, atol=1e-6)  # top of the picture = max y
    np.testing.assert_allclose(img.albedo_at(0.5, 0.5), 0.0, atol=1e-6)


@pytest.mark.parametrize("kwargs, message", [
    ({"aerosol_optical_depth": -1}, "sky.aerosol_optical_depth must be a finite number in"),
    ({"ground_albedo": "grey"}, "sky.ground_albedo must be a real number"),
    ({"multiple_scattering": 1}, "sky.multiple_scattering must be true or false"),
    ({"skylight_height": 200_000.0}, "sky.skylight_height must be"),
])
def test_bad_settings_name_the_field(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        S.SkySettings(**kwargs)


def test_bad_calls_name_the_argument(atm: S.Atmosphere) -> None:
    with pytest.raises(ValueError, match="camera_position z must lie inside the atmosphere"):
        atm.view((0.0, 0.0, 2e5), (0, 0, 1))
    with pytest.raises(ValueError, match="sun_direction must be three finite numbers"):
        atm.view((0.0, 0.0, 0.0), (0, 0, 0))
    view = atm.view((0.0, 0.0, 0.0), (0, 0, 1))
    with pytest.raises(ValueError, match=r"directions must be a finite \(\.\.\., 3\) array"):
        view.radiance([1.0, 2.0])
    with pytest.raises(FileNotFoundError, match="ground texture image not found"):
        S.GroundTexture(image="/nonexistent.png")


def test_turbidity_follows_preetham() -> None:
    assert abs(S.SkySettings.from_turbidity(2.0).aerosol_optical_depth - 0.1006) < 1e-3
    assert abs(S.SkySettings.from_turbidity(3.0).aerosol_optical_depth - 0.2008) < 1e-3
