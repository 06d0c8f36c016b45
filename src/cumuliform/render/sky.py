"""A physical clear sky: sky radiance, the sun's colour, skylight, aerial perspective and a lit ground.

The model is Hillaire's (2020, "A Scalable and Production Ready Sky and Atmosphere Rendering Technique", EGSR),
itself built on Bruneton & Neyret (2008): a spherical planet (radius 6360 km, atmosphere top at 6460 km) with
Rayleigh scattering, aerosol (Mie) scattering and absorption, and ozone absorption, each with a fixed density
profile; single scattering of the sun through a transmittance table, multiple scattering by Hillaire's isotropic
approximation, and per-view tables for the background (sky view), the haze between the camera and scene points
(aerial perspective) and the skylight on clouds. Physics and choices: docs/rendering.md, section "Sky".

Spectral, converted to linear sRGB: 16 bins of 20 nm (390-710 nm), the extraterrestrial solar spectrum, CIE 1931
colour matching functions, white-balanced so that the sun above the atmosphere is white.

**Units** (cumuliform's relative units, render/lights.py): the sun's irradiance above the atmosphere is
``SkySettings.sun_irradiance`` (default pi) in each of R, G, B; every radiance scales with it. With the default, one
unit of radiance is the solar constant / pi, about 433 W m^-2 sr^-1, or ``SOLAR_ILLUMINANCE_LUX / pi`` (about
42 kcd/m^2) in luminance; a white Lambertian surface facing a high sun has radiance about 0.8-0.9.

Use::

    atm = Atmosphere(SkySettings())                         # transmittance + multiple scattering: once
    view = atm.view(camera.position, sun_direction(20, 200))  # per camera position and sun
    background = view.radiance(directions)                  # (..., 3), sun disk included
    transmittance, inscatter = view.aerial_perspective(directions, distances)
    sun = view.sun_irradiance(points)                       # (..., 3) on a surface facing the sun
    light = view.skylight(z)                                # mean sky radiance above/below, zenith, horizon, E
    tables = view.tables                                     # for the @njit lookups in sky_kernels

Callers that run these on several threads take ``cumuliform._threading.KERNEL_LOCK`` first, as for every
parallel kernel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import NamedTuple

import numpy as np

from cumuliform.render import sky_kernels as K
from cumuliform.render.lights import Sky, Sun
from cumuliform.validation import as_int, as_real

__all__ = [
    "SkySettings", "Atmosphere", "SkyView", "SkyTables", "Skylight", "GroundTexture", "WAVELENGTHS",
    "rayleigh_cross_section", "rayleigh_optical_depth", "cie_xyz", "xyz_from_rgb", "SOLAR_ILLUMINANCE_LUX",
]

# ----------------------------------------------------------------------------------------------------------------
# spectral data

WAVELENGTHS = np.arange(400.0, 701.0, 20.0)
"""Centres (nm) of the 16 spectral bins, each 20 nm wide (390-710 nm)."""

_TABLE_START_NM = 390.0
"""First wavelength of the 10 nm data bins below ([390, 400), [400, 410), ..., [700, 710))."""

_SOLAR_IRRADIANCE = np.array([
    1.14716, 1.72765, 1.73054, 1.6887, 1.61253, 1.91198, 2.03474, 2.02042, 2.02212, 1.93377, 1.95809, 1.91686,
    1.8298, 1.8685, 1.8931, 1.85149, 1.8504, 1.8341, 1.8345, 1.8147, 1.78158, 1.7533, 1.6965, 1.68194, 1.64654,
    1.6048, 1.52143, 1.55622, 1.5113, 1.474, 1.4482, 1.41018,
])
"""Extraterrestrial solar spectral irradiance, W m^-2 nm^-1, 10 nm bin averages (ASTM G-173, as binned by
Bruneton 2017 for his demo); only its shape matters here (white balance)."""

_OZONE_CROSS_SECTION = np.array([
    6.636e-28, 1.527e-27, 2.763e-27, 5.52e-27, 8.451e-27, 1.582e-26, 2.316e-26, 3.669e-26, 4.924e-26, 7.752e-26,
    9.016e-26, 1.48e-25, 1.602e-25, 2.139e-25, 2.755e-25, 3.091e-25, 3.5e-25, 4.266e-25, 4.672e-25, 4.398e-25,
    4.701e-25, 5.019e-25, 4.305e-25, 3.74e-25, 3.215e-25, 2.662e-25, 2.238e-25, 1.852e-25, 1.473e-25, 1.209e-25,
    9.423e-26, 7.455e-26,
])
"""Ozone absorption cross-section, m^2 per molecule, 233 K, 10 nm bin averages (Serdyuchenko et al. 2014, as
binned by Bruneton 2017)."""

DOBSON_UNIT = 2.687e20
"""Molecules per m^2 in one Dobson unit."""

_XYZ_TO_SRGB = np.array([[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]])
"""CIE XYZ to linear sRGB (IEC 61966-2-1)."""

_AVOGADRO = 6.02214076e23
_STANDARD_PRESSURE = 101325.0  # Pa
_GRAVITY_45 = 9.80616  # m s^-2 at 45 degrees latitude, sea level (Bodhaine et al. 1999)
_CO2 = 360e-6  # volume mixing ratio (Bodhaine et al. 1999's standard air)


def cie_xyz(wavelength_nm: np.ndarray | float) -> np.ndarray:
    """CIE 1931 2-degree colour matching functions (x, y, z) by the multi-lobe Gaussian fit of Wyman, Sloan &
    Shirley (2013, JCGT 2(2)); shape ``(..., 3)``."""
    lam = np.asarray(wavelength_nm, dtype=np.float64)

    def g(mu: float, s1: float, s2: float) -> np.ndarray:
        s = np.where(lam < mu, s1, s2)
        return np.exp(-0.5 * ((lam - mu) / s) ** 2)

    x = 1.056 * g(599.8, 37.9, 31.0) + 0.362 * g(442.0, 16.0, 26.7) - 0.065 * g(501.1, 20.4, 26.2)
    y = 0.821 * g(568.8, 46.9, 40.5) + 0.286 * g(530.9, 16.3, 31.1)
    z = 1.217 * g(437.0, 11.8, 36.0) + 0.681 * g(459.0, 26.0, 13.8)
    return np.stack([x, y, z], axis=-1)


def rayleigh_cross_section(wavelength_nm: np.ndarray | float) -> np.ndarray:
    """Rayleigh scattering cross-section of standard air (m^2 per molecule) as Bodhaine et al. (1999, J. Atmos.
    Oceanic Technol. 16, eq. 2): refractive index of Peck & Reeder (1972) corrected to 360 ppm CO2, King factor
    of N2, O2, Ar and CO2 weighted by abundance, molecule density 2.546899e25 m^-3 at 288.15 K, 1013.25 hPa."""
    lam = np.asarray(wavelength_nm, dtype=np.float64) * 1e-3  # micrometres
    inv2 = 1.0 / lam**2
    n300 = 1e-8 * (8060.51 + 2480990.0 / (132.274 - inv2) + 17455.7 / (39.32957 - inv2))
    n = 1.0 + n300 * (1.0 + 0.54 * (_CO2 - 0.0003))
    f_n2 = 1.034 + 3.17e-4 * inv2
    f_o2 = 1.096 + 1.385e-3 * inv2 + 1.448e-4 * inv2**2
    c = _CO2 * 100.0  # percent by volume
    king = (78.084 * f_n2 + 20.946 * f_o2 + 0.934 + c * 1.15) / (78.084 + 20.946 + 0.934 + c)
    ns = 2.546899e25
    lam_m = lam * 1e-6
    return 24.0 * math.pi**3 * (n * n - 1.0) ** 2 / (lam_m**4 * ns**2 * (n * n + 2.0) ** 2) * king


def _air_column() -> float:
    """Molecules per m^2 above sea level: p N_A / (m_air g) with the molar mass of 360 ppm CO2 air."""
    molar_mass = (15.0556 * _CO2 + 28.9595) * 1e-3  # kg/mol (Bodhaine et al. 1999, eq. 17)
    return _STANDARD_PRESSURE * _AVOGADRO / (molar_mass * _GRAVITY_45)


def rayleigh_optical_depth(wavelength_nm: np.ndarray | float) -> np.ndarray:
    """Vertical Rayleigh optical depth of the whole atmosphere above sea level (standard pressure)."""
    return rayleigh_cross_section(wavelength_nm) * _air_column()


def _bin_nm() -> np.ndarray:
    """1 nm sample wavelengths (bin, sample) of each spectral bin: (16, 20)."""
    return WAVELENGTHS[:, None] - 9.5 + np.arange(20.0)[None, :]


def _rgb_weights() -> np.ndarray:
    """w[c, bin]: linear sRGB of each bin's share of the solar spectrum, each row summing to 1."""
    lam = _bin_nm()
    solar = _SOLAR_IRRADIANCE[((lam - _TABLE_START_NM) // 10).astype(int)]
    xyz = (cie_xyz(lam) * solar[..., None]).sum(axis=1)  # (16, 3)
    rgb = xyz @ _XYZ_TO_SRGB.T  # (16, 3)
    return np.ascontiguousarray((rgb / rgb.sum(axis=0)).T)


def xyz_from_rgb(rgb: object, sun_irradiance: float = math.pi) -> np.ndarray:
    """CIE XYZ of white-balanced linear sRGB ``(..., 3)`` (this module's output), scaled so that the sun above the
    atmosphere (``sun_irradiance`` in each channel) has Y = 1: undoes the white balance, then sRGB to XYZ.
    Luminance in cd/m^2 is ``Y * SOLAR_ILLUMINANCE_LUX``."""
    lam = _bin_nm()
    solar = _SOLAR_IRRADIANCE[((lam - _TABLE_START_NM) // 10).astype(int)]
    sun_xyz = (cie_xyz(lam) * solar[..., None]).sum(axis=(0, 1))
    sun_rgb = _XYZ_TO_SRGB @ sun_xyz
    xyz = (np.asarray(rgb, dtype=np.float64) * sun_rgb) @ np.linalg.inv(_XYZ_TO_SRGB).T
    return xyz / (sun_xyz[1] * sun_irradiance)


def _solar_illuminance() -> float:
    lam = _bin_nm().ravel()
    solar = _SOLAR_IRRADIANCE[((lam - _TABLE_START_NM) // 10).astype(int)]
    return float(683.0 * np.sum(cie_xyz(lam)[:, 1] * solar))


SOLAR_ILLUMINANCE_LUX = _solar_illuminance()
"""Illuminance of the sun above the atmosphere from the solar spectrum above (390-710 nm), lux: what
``sun_irradiance`` stands for in photometric terms."""


# ----------------------------------------------------------------------------------------------------------------
# settings


@dataclass(frozen=True)
class SkySettings:
    """The atmosphere and the sun (plain numbers: a future ``[sky]`` scene table).

    Defaults: a clear continental day (aerosol optical depth 0.1 at 550 nm, horizontal visibility about 40 km
    at the ground), 300 Dobson units of ozone, a grey ground of albedo 0.1 beyond the scene.
    """

    sun_irradiance: float = math.pi
    """Solar irradiance above the atmosphere, relative units, each of R, G, B (lights.Sun's strength)."""
    ground_altitude: float = 0.0
    """Height of the scene's ground (z = 0) above the bottom of the atmosphere (sea level), m."""
    aerosol_optical_depth: float = 0.1
    """Vertical aerosol extinction optical depth at 550 nm (0.02: very clean; 0.1: clear; 0.3-0.5: hazy)."""
    aerosol_scale_height: float = 1200.0
    """Aerosol density scale height, m (Bruneton 2017, Hillaire 2020)."""
    angstrom_exponent: float = 1.3
    """Aerosol extinction ~ wavelength^-alpha (1.3: Angstrom's continental value)."""
    aerosol_albedo: float = 0.9
    """Aerosol single-scattering albedo."""
    aerosol_asymmetry: float = 0.8
    """Aerosol phase asymmetry g (Cornette-Shanks)."""
    rayleigh_scale_height: float = 8000.0
    """Air density scale height, m."""
    air_density: float = 1.0
    """Multiplier of the air column (1: standard pressure at sea level)."""
    ozone: float = 300.0
    """Ozone column, Dobson units (a tent 10-40 km, peak at 25 km)."""
    ground_albedo: float = 0.1
    """Albedo of the planet's ground beyond the scene (lights the sky from below; seen below the horizon)."""
    planet_radius: float = 6_360_000.0
    """m."""
    atmosphere_height: float = 100_000.0
    """Top of the atmosphere above the planet, m."""
    multiple_scattering: bool = True
    """Hillaire's multiple-scattering term; False: single scattering only."""
    sun_angular_diameter: float = 0.53
    """Degrees."""
    limb_darkening: float = 0.6
    """Coefficient u of the sun disk's linear limb darkening 1 - u (1 - cos); 0: a uniform disk."""
    sun_disk: bool = True
    """Draw the sun disk in the background."""
    aerial_perspective: bool = True
    """Renders composite the haze between the camera and the clouds or the ground (``render``)."""
    max_distance: float = 60_000.0
    """Range of the aerial-perspective table, m (farther scene points are clamped to it)."""
    skylight_height: float = 20_000.0
    """Top of the skylight table above the scene's ground, m."""

    def __post_init__(self) -> None:
        checks = {
            "sun_irradiance": (0.0, 1e9), "ground_altitude": (-500.0, 10_000.0),
            "aerosol_optical_depth": (0.0, 5.0), "aerosol_scale_height": (100.0, 20_000.0),
            "angstrom_exponent": (-1.0, 4.0), "aerosol_albedo": (0.0, 1.0), "aerosol_asymmetry": (-0.95, 0.95),
            "rayleigh_scale_height": (1000.0, 20_000.0), "air_density": (0.0, 10.0), "ozone": (0.0, 1000.0),
            "ground_albedo": (0.0, 1.0), "planet_radius": (1e5, 1e8), "atmosphere_height": (10_000.0, 1e6),
            "sun_angular_diameter": (0.0, 10.0), "limb_darkening": (0.0, 1.0), "max_distance": (100.0, 1e6),
            "skylight_height": (100.0, 1e6),
        }
        for name, (low, high) in checks.items():
            object.__setattr__(self, name, as_real(f"sky.{name}", getattr(self, name), low, high))
        for name in ("multiple_scattering", "sun_disk", "aerial_perspective"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"sky.{name} must be true or false, got {getattr(self, name)!r}")
        if self.skylight_height >= self.atmosphere_height:
            raise ValueError(f"sky.skylight_height must be below sky.atmosphere_height "
                             f"({self.atmosphere_height:g} m), got {self.skylight_height:g}")

    @classmethod
    def from_turbidity(cls, turbidity: float, **overrides: object) -> SkySettings:
        """Aerosols from a turbidity in the sense of Preetham et al. (1999): Angstrom's turbidity coefficient
        ``beta = 0.04608 T - 0.04586`` at 1 um with ``alpha = 1.3``, i.e. an optical depth at 550 nm of
        ``beta 0.55^-1.3`` (T = 2: 0.10; T = 3: 0.20; T = 6: 0.50)."""
        t = as_real("sky.turbidity", turbidity, 1.0, 10.0)
        beta = 0.04608 * t - 0.04586
        aod = max(beta, 0.0) * 0.55**-1.3
        return cls(**{"aerosol_optical_depth": aod, "angstrom_exponent": 1.3, **overrides})

    def as_dict(self) -> dict[str, float | bool]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# ----------------------------------------------------------------------------------------------------------------
# tables

_TRANSMITTANCE = (64, 256, 128)  # (n_r, n_mu, steps per half ray)
_MULTIPLE = (32, 32, 8, 20)  # (n_r, n_mu_s, directions per axis, steps)
_GROUND_SKY = (32, 8, 24)  # (n_mu_s, rings, steps)
_SKYVIEW = (128, 96, 40)  # (rows, azimuths over [0, pi], steps)
_AERIAL = (32, 64, 48, 2)  # (distance slices, rows, azimuths over [0, pi], steps per slice)
_SKYLIGHT = (16, 12, 12, 32)  # (heights, rings per hemisphere, azimuths over [0, pi], steps)


class SkyTables(NamedTuple):
    """What the ``@njit`` lookups of ``sky_kernels`` take (all C-contiguous):

    * ``geo`` float64 (N_GEO,): camera, sun, ranges (``sky_kernels.G_*``); ``atm`` float64 (N_ATM,)
    * ``trans_rgb`` float32 (64, 256, 3): ``sun_rgb(trans_rgb, geo, atm, x, y, z)``,
      ``sun_disk_rgb(trans_rgb, geo, atm, dx, dy, dz)``
    * ``skyview`` float32 (128, 96, 3): ``sky_rgb(skyview, geo, dx, dy, dz)``
    * ``ap`` float32 (33, 64, 48, 6): ``aerial_rgb(ap, geo, dx, dy, dz, distance)``
    * ``skylight`` float32 (16, 5, 3): ``skylight_rgb(skylight, geo, z, sky_kernels.SKY_UPPER)`` etc.
    """

    geo: np.ndarray
    atm: np.ndarray
    trans_rgb: np.ndarray
    skyview: np.ndarray
    ap: np.ndarray
    skylight: np.ndarray


class Skylight(NamedTuple):
    """Skylight at scene heights (each ``(..., 3)`` RGB): ``upper`` and ``lower`` are the mean radiance of the
    upper and lower hemisphere (the lower one sees the atmosphere below and the planet's ground, not the scene's
    ground); ``zenith`` the radiance straight up; ``horizon`` the mean radiance of elevations 0 to 4.8 degrees;
    ``irradiance`` the sky's irradiance on an upward-facing surface. For an isotropic phase function the
    in-scattered skylight is ``(upper + lower) / 2``."""

    upper: np.ndarray
    lower: np.ndarray
    zenith: np.ndarray
    horizon: np.ndarray
    irradiance: np.ndarray


def _unit_vector(name: str, value: object) -> np.ndarray:
    try:
        v = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        v = np.zeros(0)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) == 0:
        raise ValueError(f"{name} must be three finite numbers, not all zero, got {value!r}")
    return v / np.linalg.norm(v)


def _vectors(name: str, value: object) -> tuple[np.ndarray, tuple[int, ...]]:
    """``(..., 3)`` finite array as (n, 3) float64 plus its leading shape."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim < 1 or arr.shape[-1] != 3 or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be a finite (..., 3) array, got shape {arr.shape}")
    return np.ascontiguousarray(arr.reshape(-1, 3)), arr.shape[:-1]


class Atmosphere:
    """The atmosphere of ``settings``: spectral coefficients, the transmittance and multiple-scattering tables
    (independent of the sun and the camera: build once per settings, 0.3-0.5 s on 2 busy cores)."""

    def __init__(self, settings: SkySettings | None = None) -> None:
        s = SkySettings() if settings is None else settings
        if not isinstance(s, SkySettings):
            raise ValueError(f"settings must be a SkySettings, got {type(s).__name__}")
        self.settings = s
        lam = _bin_nm()
        rayleigh = rayleigh_cross_section(lam).mean(axis=1) * _air_column() * s.air_density
        mie = s.aerosol_optical_depth * ((lam / 550.0) ** -s.angstrom_exponent).mean(axis=1)
        pairs = ((np.arange(len(WAVELENGTHS)) * 2)[:, None] + np.arange(2)[None, :])
        ozone_peak = s.ozone * DOBSON_UNIT / 15_000.0
        coef = np.empty((4, len(WAVELENGTHS)))
        coef[0] = rayleigh / s.rayleigh_scale_height
        coef[2] = mie / s.aerosol_scale_height
        coef[1] = coef[2] * s.aerosol_albedo
        coef[3] = _OZONE_CROSS_SECTION[pairs].mean(axis=1) * ozone_peak
        self.coef = coef
        """(4, 16) per metre at the densest point: Rayleigh scattering, Mie scattering, Mie extinction, ozone."""
        atm = np.zeros(K.N_ATM)
        atm[K.A_RB] = s.planet_radius
        atm[K.A_RT] = s.planet_radius + s.atmosphere_height
        atm[K.A_HR] = s.rayleigh_scale_height
        atm[K.A_HM] = s.aerosol_scale_height
        atm[K.A_OZ_C] = 25_000.0
        atm[K.A_OZ_W] = 15_000.0
        atm[K.A_ALBEDO] = s.ground_albedo
        atm[K.A_G] = s.aerosol_asymmetry
        atm[K.A_SUN_RADIUS] = math.radians(0.5 * s.sun_angular_diameter)
        atm[K.A_MS] = 1.0 if s.multiple_scattering else 0.0
        self.atm = atm
        self.rgb_weights = _rgb_weights()
        """(3, 16): linear sRGB of each bin per unit white-balanced solar irradiance."""
        n_r, n_mu, steps = _TRANSMITTANCE
        self.columns = K.transmittance_table(atm, n_r, n_mu, steps)
        """(64, 256, 3) float64: column densities (Rayleigh, Mie, ozone; m) to the top, Bruneton's mapping."""
        self.trans_rgb = K.transmittance_rgb_table(self.columns, coef, self.rgb_weights)
        self.tsun = np.ascontiguousarray(np.exp(-np.einsum("ijc,cl->ijl", self.columns, coef[[0, 2, 3]])))
        """(64, 256, 16) float64: spectral transmittance to the top (what the marches look the sun up in)."""
        n_r, n_mu, n_dir, steps = _MULTIPLE
        if s.multiple_scattering:
            self.psi = K.multiple_scattering_table(atm, coef, self.tsun, n_r, n_mu, n_dir, steps)
        else:
            self.psi = np.zeros((n_r, n_mu, len(WAVELENGTHS)))
        n_mu, rings, steps = _GROUND_SKY
        self.ground_sky = K.ground_sky_irradiance(atm, coef, self.tsun, self.psi, n_mu, rings, steps)
        """(32, 16): the sky's irradiance on the ground per unit solar irradiance, by sun cosine."""

    def __repr__(self) -> str:
        return f"Atmosphere({self.settings!r})"

    def optical_depth(self, altitude: float, mu: float) -> np.ndarray:
        """Spectral optical depth (16 bins) from ``altitude`` (m above the bottom of the atmosphere) toward zenith
        cosine ``mu`` to the top, from the transmittance table (rays that meet the planet: to its horizon)."""
        r = self.settings.planet_radius + as_real("altitude", altitude, 0.0, self.settings.atmosphere_height)
        columns = np.array(K.column_to_top(self.columns, r, as_real("mu", mu, -1.0, 1.0), self.atm))
        return columns @ self.coef[[0, 2, 3]]

    def _offset(self) -> float:
        return self.settings.planet_radius + self.settings.ground_altitude

    def _geo(self, camera: np.ndarray, sun: np.ndarray) -> np.ndarray:
        s = self.settings
        geo = np.zeros(K.N_GEO)
        geo[K.G_RB] = s.planet_radius
        geo[K.G_RT] = s.planet_radius + s.atmosphere_height
        geo[K.G_OFFSET] = self._offset()
        geo[K.G_CX:K.G_CZ + 1] = camera
        geo[K.G_SX:K.G_SZ + 1] = sun
        horizontal = math.hypot(sun[0], sun[1])
        geo[K.G_HX:K.G_HY + 1] = (sun[0] / horizontal, sun[1] / horizontal) if horizontal > 1e-9 else (0.0, 1.0)
        r = float(np.linalg.norm(camera + (0.0, 0.0, self._offset())))
        geo[K.G_HORIZON] = -math.acos(min(s.planet_radius / r, 1.0))
        geo[K.G_AP_MAX] = s.max_distance
        geo[K.G_SKYLIGHT_ZMAX] = s.skylight_height
        geo[K.G_E0] = s.sun_irradiance
        geo[K.G_SUN_RADIUS] = math.radians(0.5 * s.sun_angular_diameter)
        geo[K.G_LIMB] = s.limb_darkening
        geo[K.G_DISK] = 1.0 if s.sun_disk else 0.0
        return geo

    def view(self, camera_position: object, sun_direction: object) -> SkyView:
        """The per-view tables for a camera at scene point ``camera_position`` (m, z above the scene's ground)
        and a sun toward unit ``sun_direction`` (``lights.sun_direction(elevation, azimuth)``)."""
        try:
            camera = np.array(camera_position, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            camera = np.zeros(0)
        if camera.shape != (3,) or not np.isfinite(camera).all():
            raise ValueError(f"camera_position must be three finite numbers, got {camera_position!r}")
        top = self.settings.atmosphere_height - self.settings.ground_altitude
        if not -self.settings.ground_altitude <= camera[2] < top:
            raise ValueError(f"camera_position z must lie inside the atmosphere "
                             f"([{-self.settings.ground_altitude:g}, {top:g}) m), got {camera[2]:g}")
        return SkyView(self, camera, _unit_vector("sun_direction", sun_direction))

    def rays(self, origins: object, directions: object, distances: object, sun_direction: object,
             steps: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """Aerial perspective of arbitrary rays from scene points ``origins`` along unit ``directions`` over
        ``distances`` (m), marched one by one in ``steps`` segments (no table): (transmittance, in-scattered
        radiance), each float32 ``(..., 3)``. About 40x the cost of ``SkyView.aerial_perspective``."""
        o, shape = _vectors("origins", origins)
        d, dshape = _vectors("directions", directions)
        dist = np.ascontiguousarray(np.asarray(distances, dtype=np.float64).reshape(-1))
        if dshape != shape or dist.shape[0] != o.shape[0] or not np.isfinite(dist).all() or (dist < 0).any():
            raise ValueError("origins, directions and distances must have matching shapes (..., 3), (..., 3), "
                             "(...) and distances must be finite and >= 0")
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        geo = self._geo(np.zeros(3), _unit_vector("sun_direction", sun_direction))
        out = K.rays_kernel(o, d, dist, geo, self.atm, self.coef, self.tsun, self.psi, self.rgb_weights,
                            as_int("steps", steps, 1, 100_000))
        return out[:, :3].reshape(*shape, 3), out[:, 3:].reshape(*shape, 3)


class SkyView:
    """The sky seen from one camera position under one sun (``Atmosphere.view``): sky-view, aerial-perspective
    and skylight tables, about 0.35 s to build on 2 busy cores (benchmarks/bench_sky.py). They depend on the
    camera's altitude and the sun; a horizontal move of 10 km changes them by a 0.09 degree tilt."""

    def __init__(self, atmosphere: Atmosphere, camera: np.ndarray, sun: np.ndarray) -> None:
        a = atmosphere
        self.atmosphere = a
        self.camera = camera
        self.sun_direction = sun
        geo = a._geo(camera, sun)
        n_el, n_az, steps = _SKYVIEW
        skyview = K.skyview_table(geo, a.atm, a.coef, a.tsun, a.psi, a.ground_sky, a.rgb_weights, n_el, n_az,
                                  steps)
        n_dist, n_el, n_az, substeps = _AERIAL
        ap = K.aerial_perspective_table(geo, a.atm, a.coef, a.tsun, a.psi, a.rgb_weights, n_dist, n_el, n_az,
                                        substeps)
        n_z, rings, n_az, steps = _SKYLIGHT
        skylight = K.skylight_table(geo, a.atm, a.coef, a.tsun, a.psi, a.ground_sky, a.rgb_weights, n_z, rings,
                                    n_az, steps)
        self.tables = SkyTables(geo, a.atm, a.trans_rgb, skyview, ap, skylight)

    def radiance(self, directions: object, sun_disk: bool | None = None) -> np.ndarray:
        """Background radiance toward unit ``directions`` ``(..., 3)`` from the camera: float32 ``(..., 3)``.
        The sun disk is drawn when ``sun_disk`` (default: the settings' ``sun_disk``). Directions below the
        horizon see the planet's ground (albedo ``ground_albedo``) through the haze."""
        d, shape = _vectors("directions", directions)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        disk = self.atmosphere.settings.sun_disk if sun_disk is None else bool(sun_disk)
        t = self.tables
        return K.sky_rgb_many(t.skyview, t.trans_rgb, t.geo, t.atm, d, disk).reshape(*shape, 3)

    def aerial_perspective(self, directions: object, distances: object) -> tuple[np.ndarray, np.ndarray]:
        """Haze between the camera and the points at ``distances`` (m) along unit ``directions``:
        (transmittance, in-scattered radiance), each float32 ``(..., 3)``; a surface of radiance ``L`` there is
        seen as ``T L + L_in``. Distances beyond ``max_distance`` are clamped to it."""
        d, shape = _vectors("directions", directions)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        dist = np.ascontiguousarray(np.asarray(distances, dtype=np.float64).reshape(-1))
        if dist.shape[0] != d.shape[0] or not np.isfinite(dist).all():
            raise ValueError(f"distances must be finite with one per direction, got shape {np.shape(distances)}")
        out = K.aerial_rgb_many(self.tables.ap, self.tables.geo, d, dist)
        return out[:, :3].reshape(*shape, 3), out[:, 3:].reshape(*shape, 3)

    def sun_irradiance(self, points: object) -> np.ndarray:
        """The sun's irradiance (on a surface facing it) at scene ``points`` ``(..., 3)``, after the atmosphere
        and the planet's shadow: float32 ``(..., 3)``; its colour is the sunlight's (reddening at sunset)."""
        p, shape = _vectors("points", points)
        t = self.tables
        return K.sun_rgb_many(t.trans_rgb, t.geo, t.atm, p).reshape(*shape, 3)

    def sun(self, point: object = (0.0, 0.0, 0.0)) -> Sun:
        """A ``lights.Sun`` with this sun's direction and its colour and strength at scene ``point``."""
        e = self.sun_irradiance(np.asarray(point, dtype=np.float64)).astype(np.float64)
        strength = float(e.max())
        colour = e / strength if strength > 0 else np.zeros(3)
        return Sun(direction=self.sun_direction, colour=colour, strength=strength)

    def skylight(self, z: object) -> Skylight:
        """Skylight at scene heights ``z`` (m, any shape; linear between the table's heights, which are spaced
        quadratically from 0 to ``skylight_height``, clamped to that range)."""
        zz = np.asarray(z, dtype=np.float64)
        if not np.isfinite(zz).all():
            raise ValueError("z must be finite")
        table = self.tables.skylight
        f = np.sqrt(np.clip(zz / self.atmosphere.settings.skylight_height, 0.0, 1.0)) * (table.shape[0] - 1)
        i = np.minimum(f.astype(int), table.shape[0] - 2)
        a = (f - i)[..., None, None]
        v = (1.0 - a) * table[i] + a * table[i + 1]
        return Skylight(*(v[..., k, :] for k in range(K.N_SKYLIGHT)))

    def uniform_sky(self, z: float = 0.0) -> Sky:
        """A ``lights.Sky`` (uniform radiance) with the mean radiance of the upper hemisphere at height ``z``:
        the renderer's ambient term as it is today, fed by the physical sky."""
        upper = self.skylight(z).upper.astype(np.float64)
        strength = float(upper.max())
        colour = upper / strength if strength > 0 else np.zeros(3)
        return Sky(colour=colour, strength=strength)

    def ground_irradiance(self, points: object) -> tuple[np.ndarray, np.ndarray]:
        """Irradiance on a horizontal ground at scene ``points`` ``(..., 3)``: (sun, sky), each ``(..., 3)``;
        cloud shadows and sky occlusion are the caller's factors on each."""
        p, shape = _vectors("points", points)
        sun = self.sun_irradiance(p).astype(np.float64) * max(self.sun_direction[2], 0.0)
        sky = self.skylight(p[:, 2]).irradiance
        return sun.reshape(*shape, 3), sky.reshape(*shape, 3)

    def ground_radiance(self, points: object, albedo: object, sun_visibility: object = 1.0,
                        sky_visibility: object = 1.0) -> np.ndarray:
        """Radiance of a Lambertian ground of RGB ``albedo`` (``(..., 3)`` or (3,)) at ``points``:
        ``albedo / pi (E_sun sun_visibility + E_sky sky_visibility)``; the visibilities (cloud shadow, sky
        occlusion) broadcast against the points' leading shape."""
        sun, sky = self.ground_irradiance(points)
        vs = np.asarray(sun_visibility, dtype=np.float64)[..., None]
        vk = np.asarray(sky_visibility, dtype=np.float64)[..., None]
        return np.asarray(albedo, dtype=np.float64) / math.pi * (sun * vs + sky * vk)


# ----------------------------------------------------------------------------------------------------------------
# ground texture


@dataclass(frozen=True, eq=False)
class GroundTexture:
    """A tiling RGB albedo for the ground plane: procedural 1/f^beta noise around ``albedo`` (default), or a
    user image (``image``: a path; sRGB pixel values decoded to linear albedo) tiled every ``scale`` metres.

    The procedural tile is ``albedo (1 + contrast (2 n - 1))`` with ``n`` the FFT noise of ``cumuliform.noise``
    (periodic, so tiles join seamlessly), clipped to [0, 1]. Image row 0 is the tile's max-y edge (seen from
    above with y up, as density maps). ``albedo_at(x, y)`` samples bilinearly with wrap-around."""

    albedo: tuple[float, float, float] = (0.13, 0.15, 0.11)
    scale: float = 2000.0
    contrast: float = 0.5
    beta: float = 2.5
    seed: int = 0
    size: int = 256
    image: str | None = None

    def __post_init__(self) -> None:
        from cumuliform.noise import fbm_noise

        object.__setattr__(self, "scale", as_real("ground.scale", self.scale, 1e-3, 1e9))
        if self.image is not None:
            tile = _read_albedo_image(Path(self.image))
        else:
            base = np.asarray(self.albedo, dtype=np.float64).reshape(-1)
            if base.shape != (3,) or not np.isfinite(base).all() or (base < 0).any() or (base > 1).any():
                raise ValueError(f"ground.albedo must be three numbers in [0, 1], got {self.albedo!r}")
            contrast = as_real("ground.contrast", self.contrast, 0.0, 1.0)
            size = as_int("ground.size", self.size, 8, 4096)
            n = fbm_noise((size, size), self.beta, self.seed)
            tile = np.clip(base[None, None, :] * (1.0 + contrast * (2.0 * n[..., None] - 1.0)), 0.0, 1.0)
        tile = np.ascontiguousarray(tile, dtype=np.float32)
        tile.setflags(write=False)
        object.__setattr__(self, "tile", tile)

    def albedo_at(self, x: object, y: object) -> np.ndarray:
        """Albedo ``(..., 3)`` at ground coordinates ``x``, ``y`` (m, broadcast)."""
        tile = self.tile  # type: ignore[attr-defined]
        ny, nx = tile.shape[:2]
        u = np.asarray(x, dtype=np.float64) / self.scale * nx - 0.5
        v = np.asarray(y, dtype=np.float64) / self.scale * ny - 0.5
        u, v = np.broadcast_arrays(u, v)
        i0 = np.floor(u).astype(np.int64)
        j0 = np.floor(v).astype(np.int64)
        a = (u - i0)[..., None]
        b = (v - j0)[..., None]
        i0 %= nx
        j0 %= ny
        i1 = (i0 + 1) % nx
        j1 = (j0 + 1) % ny
        row = lambda j: (1 - a) * tile[j, i0] + a * tile[j, i1]  # noqa: E731
        return (1 - b) * row(j0) + b * row(j1)


def _read_albedo_image(path: Path) -> np.ndarray:
    """An RGB image as linear albedo ``(ny, nx, 3)`` in [0, 1], row 0 = min y."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise FileNotFoundError(f"ground texture image not found: {path}")
    try:
        with Image.open(path) as image:
            pixels = np.asarray(image.convert("RGB"), dtype=np.float64) / 255.0
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise ValueError(f"not a readable image: {path} ({exc})") from None
    linear = np.where(pixels <= 0.04045, pixels / 12.92, ((pixels + 0.055) / 1.055) ** 2.4)
    return np.flipud(linear)
