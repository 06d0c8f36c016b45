"""Compiled kernels of the clear-sky model (``sky.py``): table builders and per-sample lookups.

The atmosphere is a sphere of radius ``RB`` (the planet) inside ``RT`` (the top), in a *planet frame* with its
centre at the origin; the scene point ``p`` (metres, z up, ground at z = 0) is ``p + (0, 0, RB + ground
altitude)`` there. Three constituents with fixed profiles and spectral coefficients (``coef[row, wavelength]``,
per metre at the densest point): Rayleigh scattering ``exp(-h / HR)`` (row 0), Mie scattering and extinction
``exp(-h / HM)`` (rows 1, 2), ozone absorption in a tent ``max(0, 1 - |h - OZ_C| / OZ_W)`` (row 3).

Because every profile is a fixed shape times a spectral constant, an optical depth is ``coef . D`` with ``D`` the
three *column densities* (integrals of each profile along the path, metres). The transmittance table stores
``D`` from a point (radius ``r``, view cosine ``mu``) to the top, in the parameterisation of Bruneton (2017,
"Precomputed Atmospheric Scattering: a New Implementation"), so one table serves every wavelength.

Radiances are computed per unit solar irradiance at the top of the atmosphere, spectrally (``N_LAMBDA`` bins), and
turned into linear sRGB by a weight matrix ``w[3, N_LAMBDA]`` that already holds the solar spectrum and the
white balance (each row sums to 1: the sun above the atmosphere is white).

The multiple-scattering table is Hillaire's (2020, "A Scalable and Production Ready Sky and Atmosphere Rendering
Technique", EGSR): second-order light ``L2`` and transfer ``f_ms`` from 64 directions with an isotropic phase
function, ``Psi = L2 / (1 - f_ms)``; a point with scattering ``sigma_s`` adds ``sigma_s Psi`` to its source.

Tables in RGB (for the renderer): ``trans_rgb[ir, imu, 3]``, ``skyview[iel, iaz, 3]``,
``ap[idist, iel, iaz, 6]`` (transmittance rgb, in-scattered rgb), ``skylight[iz, field, 3]``. Their geometry lives
in the float64 array ``geo`` (indices ``G_*``). Every ``*_rgb`` lookup is ``@njit`` and may be called from other
kernels.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from cumuliform.render.jit import njit_inlined

N_LAMBDA = 16
"""Spectral bins: 20 nm wide, centred on 400, 420, ..., 700 nm."""

# indices into the ``atm`` array (the atmosphere's constants)
A_RB, A_RT, A_HR, A_HM, A_OZ_C, A_OZ_W, A_ALBEDO, A_G, A_SUN_RADIUS, A_MS = range(10)
N_ATM = 10

# indices into the ``geo`` array (the geometry of one view: camera, sun, table ranges)
(G_RB, G_RT, G_OFFSET, G_CX, G_CY, G_CZ, G_SX, G_SY, G_SZ, G_HX, G_HY, G_HORIZON, G_AP_MAX, G_SKYLIGHT_ZMAX,
 G_E0, G_SUN_RADIUS, G_LIMB, G_DISK) = range(18)
N_GEO = 18

# fields of the skylight table
SKY_UPPER, SKY_LOWER, SKY_ZENITH, SKY_HORIZON, SKY_IRRADIANCE = range(5)
N_SKYLIGHT = 5

INV_4PI = 1.0 / (4.0 * math.pi)


# ----------------------------------------------------------------------------------------------------------------
# geometry and profiles


@njit_inlined
def densities(h: float, atm: np.ndarray) -> tuple[float, float, float]:
    """Relative densities (Rayleigh, Mie, ozone) at altitude ``h`` above the planet (clamped at 0)."""
    h = max(h, 0.0)
    ozone = max(0.0, 1.0 - abs(h - atm[A_OZ_C]) / atm[A_OZ_W])
    return math.exp(-h / atm[A_HR]), math.exp(-h / atm[A_HM]), ozone


@njit_inlined
def distance_to_top(r: float, mu: float, rt: float) -> float:
    """Distance from radius ``r`` along a ray of zenith cosine ``mu`` to the sphere ``rt`` (r <= rt)."""
    disc = r * r * (mu * mu - 1.0) + rt * rt
    return max(-r * mu + math.sqrt(max(disc, 0.0)), 0.0)


@njit_inlined
def distance_to_ground(r: float, mu: float, rb: float) -> float:
    """Distance to the planet along the ray, or -1 when the ray misses it."""
    if mu >= 0.0:
        return -1.0
    disc = r * r * (mu * mu - 1.0) + rb * rb
    if disc < 0.0:
        return -1.0
    return max(-r * mu - math.sqrt(disc), 0.0)


@njit_inlined
def _trans_coords(r: float, mu: float, rb: float, rt: float) -> tuple[float, float]:
    """(x_r, x_mu) in [0, 1] of Bruneton's transmittance parameterisation."""
    big_h = math.sqrt(rt * rt - rb * rb)
    rho = math.sqrt(max(r * r - rb * rb, 0.0))
    d = distance_to_top(r, mu, rt)
    d_min = rt - r
    d_max = rho + big_h
    x_mu = (d - d_min) / (d_max - d_min) if d_max > d_min else 0.0
    return min(rho / big_h, 1.0), min(max(x_mu, 0.0), 1.0)


@njit_inlined
def _trans_r_mu(x_r: float, x_mu: float, rb: float, rt: float) -> tuple[float, float]:
    """Inverse of ``_trans_coords``."""
    big_h = math.sqrt(rt * rt - rb * rb)
    rho = big_h * x_r
    r = math.sqrt(rho * rho + rb * rb)
    d_min = rt - r
    d_max = rho + big_h
    d = d_min + x_mu * (d_max - d_min)
    if d <= 0.0:
        return r, 1.0
    mu = (big_h * big_h - rho * rho - d * d) / (2.0 * r * d)
    return r, min(max(mu, -1.0), 1.0)


@njit_inlined
def _cell(x: float, n: int) -> tuple[int, float]:
    """Lower index and weight for linear interpolation of samples at ``i / (n - 1)``, clamped."""
    f = min(max(x, 0.0), 1.0) * (n - 1)
    i = min(int(f), n - 2)
    return i, f - i


@njit_inlined
def column_to_top(trans: np.ndarray, r: float, mu: float, atm: np.ndarray) -> tuple[float, float, float]:
    """Column densities (Rayleigh, Mie, ozone; metres) from radius ``r`` toward ``mu`` to the top (table)."""
    x_r, x_mu = _trans_coords(r, mu, atm[A_RB], atm[A_RT])
    i, a = _cell(x_r, trans.shape[0])
    j, b = _cell(x_mu, trans.shape[1])
    return _lerp2(trans, i, a, j, b, 0), _lerp2(trans, i, a, j, b, 1), _lerp2(trans, i, a, j, b, 2)


@njit_inlined
def _lerp2(table: np.ndarray, i: int, a: float, j: int, b: float, lam: int) -> float:
    """Bilinear interpolation of channel ``lam`` of a ``(ni, nj, C)`` table between ``[i, j]`` and
    ``[i + 1, j + 1]`` with weights ``a``, ``b``."""
    return ((1 - a) * ((1 - b) * table[i, j, lam] + b * table[i, j + 1, lam])
            + a * ((1 - b) * table[i + 1, j, lam] + b * table[i + 1, j + 1, lam]))


@njit_inlined
def sun_fraction(r: float, mu_s: float, rb: float, sun_radius: float) -> float:
    """Fraction of the sun's disk above the planet's horizon seen from radius ``r`` (a linear ramp across the
    disk's angular diameter; 1 for a point sun well above the horizon)."""
    sin_h = min(rb / r, 1.0)
    cos_h = -math.sqrt(max(1.0 - sin_h * sin_h, 0.0))
    elevation = (mu_s - cos_h) / max(sin_h, 1e-6)  # angle above the horizon, small-angle
    if sun_radius <= 0.0:
        return 1.0 if elevation >= 0.0 else 0.0
    return min(max(0.5 + 0.5 * elevation / sun_radius, 0.0), 1.0)


@njit_inlined
def rayleigh_phase(nu: float) -> float:
    return 3.0 / (16.0 * math.pi) * (1.0 + nu * nu)


@njit_inlined
def cornette_shanks_phase(nu: float, g: float) -> float:
    """Cornette & Shanks (1992): a Henyey-Greenstein lobe with a Rayleigh-like ``1 + nu^2`` factor."""
    k = 3.0 / (8.0 * math.pi) * (1.0 - g * g) / (2.0 + g * g)
    denom = 1.0 + g * g - 2.0 * g * nu
    return k * (1.0 + nu * nu) / (denom * math.sqrt(denom))


# ----------------------------------------------------------------------------------------------------------------
# transmittance table


@njit(cache=True, fastmath=True)
def _column_along(r: float, mu: float, length: float, atm: np.ndarray, steps: int) -> tuple[float, float, float]:
    """Column densities along a straight ray of ``length`` from radius ``r`` (zenith cosine ``mu``), by the
    midpoint rule with samples packed quadratically toward the ray's lowest point (the densest)."""
    t_low = min(max(-r * mu, 0.0), length)
    cr = 0.0
    cm = 0.0
    co = 0.0
    for part in range(2):
        a = t_low if part == 1 else 0.0
        span = (length - t_low) if part == 1 else t_low
        if span <= 0.0:
            continue
        for s in range(steps):
            u0 = s / steps
            u1 = (s + 1) / steps
            if part == 1:
                t = a + span * (0.5 * (u0 + u1)) ** 2
                dt = span * (u1 * u1 - u0 * u0)
            else:
                t = t_low - span * (0.5 * (u0 + u1)) ** 2
                dt = span * (u1 * u1 - u0 * u0)
            rr = math.sqrt(r * r + t * t + 2.0 * r * mu * t)
            dr, dm, do = densities(rr - atm[A_RB], atm)
            cr += dr * dt
            cm += dm * dt
            co += do * dt
    return cr, cm, co


@njit(cache=True, parallel=True, fastmath=True)
def transmittance_table(atm: np.ndarray, n_r: int, n_mu: int, steps: int) -> np.ndarray:
    """Column densities to the top for every (x_r, x_mu) sample ``(i / (n_r - 1), j / (n_mu - 1))``:
    float64 ``(n_r, n_mu, 3)``."""
    out = np.empty((n_r, n_mu, 3))
    for idx in prange(n_r * n_mu):
        i = idx // n_mu
        j = idx % n_mu
        r, mu = _trans_r_mu(i / (n_r - 1), j / (n_mu - 1), atm[A_RB], atm[A_RT])
        length = distance_to_top(r, mu, atm[A_RT])
        cr, cm, co = _column_along(r, mu, length, atm, steps)
        out[i, j, 0] = cr
        out[i, j, 1] = cm
        out[i, j, 2] = co
    return out


@njit(cache=True, parallel=True, fastmath=True)
def transmittance_rgb_table(trans: np.ndarray, coef: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The transmittance table as linear sRGB of white-balanced sunlight: float32 ``(n_r, n_mu, 3)``."""
    n_r, n_mu = trans.shape[0], trans.shape[1]
    out = np.empty((n_r, n_mu, 3), dtype=np.float32)
    for idx in prange(n_r * n_mu):
        i = idx // n_mu
        j = idx % n_mu
        acc = np.zeros(3)
        for lam in range(coef.shape[1]):
            t = math.exp(-(coef[0, lam] * trans[i, j, 0] + coef[2, lam] * trans[i, j, 1]
                           + coef[3, lam] * trans[i, j, 2]))
            for c in range(3):
                acc[c] += w[c, lam] * t
        for c in range(3):
            out[i, j, c] = max(acc[c], 0.0)  # deep red sunlight lies just outside sRGB (blue < 0)
    return out


# ----------------------------------------------------------------------------------------------------------------
# in-scattering along a ray


@njit_inlined
def _tsun_cell(tsun: np.ndarray, r: float, mu: float, atm: np.ndarray) -> tuple[int, float, int, float]:
    x_r, x_mu = _trans_coords(r, mu, atm[A_RB], atm[A_RT])
    i, a = _cell(x_r, tsun.shape[0])
    j, b = _cell(x_mu, tsun.shape[1])
    return i, a, j, b


@njit_inlined
def _ms_cell(ms: np.ndarray, r: float, mu_s: float, atm: np.ndarray) -> tuple[int, float, int, float]:
    i, a = _cell((r - atm[A_RB]) / (atm[A_RT] - atm[A_RB]), ms.shape[0])
    j, b = _cell(0.5 + 0.5 * mu_s, ms.shape[1])
    return i, a, j, b


@njit_inlined
def _ground_irradiance_cell(gsky: np.ndarray, mu_s: float) -> tuple[int, float]:
    return _cell(0.5 + 0.5 * mu_s, gsky.shape[0])


@njit(cache=True, fastmath=True)
def integrate_ray(px: float, py: float, pz: float, dx: float, dy: float, dz: float, t_max: float,
                  sx: float, sy: float, sz: float, atm: np.ndarray, coef: np.ndarray, tsun: np.ndarray,
                  ms: np.ndarray, gsky: np.ndarray, steps: int, power: int, planet: bool,
                  radiance: np.ndarray, column: np.ndarray) -> None:
    """In-scattered radiance (per unit solar irradiance, spectral, added to ``radiance``) and column densities
    (added to ``column``) along the ray from planet-frame point ``p`` in unit direction ``d`` up to ``t_max`` or
    the top of the atmosphere. With ``planet``, the ray also ends on the planet and adds the Lambertian ground
    (``atm[A_ALBEDO]``) lit by the sun and by the sky (``gsky[mu_s, wavelength]``); without, it runs on below the
    surface in air of the ground's density (scene points lie above the sphere: the flat ground z = 0 is tangent
    to it).

    Midpoint rule in ``steps`` segments spaced as ``u^power`` (u uniform in [0, 1]): packed toward the start, or
    toward the end for a ray that ends on the planet (where the air is densest); sun light through the spectral
    transmittance table ``tsun`` times the visible fraction of the sun's disk, multiple scattering from ``ms``."""
    rb = atm[A_RB]
    rt = atm[A_RT]
    r0 = math.sqrt(px * px + py * py + pz * pz)
    mu0 = (px * dx + py * dy + pz * dz) / r0
    t_top = distance_to_top(min(r0, rt), mu0, rt)
    t_ground = distance_to_ground(r0, mu0, rb) if planet else -1.0
    hit_ground = 0.0 <= t_ground <= min(t_max, t_top)
    t_end = min(t_max, t_top)
    if hit_ground:
        t_end = t_ground
    nu = dx * sx + dy * sy + dz * sz
    p_r = rayleigh_phase(nu)
    p_m = cornette_shanks_phase(nu, atm[A_G])
    n_lam = coef.shape[1]
    use_ms = atm[A_MS] > 0.0
    cr = column[0]
    cm = column[1]
    co = column[2]
    for s in range(steps):
        u0 = s / steps
        u1 = (s + 1) / steps
        um = 0.5 * (u0 + u1)
        if hit_ground:
            t = t_end * (1.0 - (1.0 - um) ** power)
            dt = t_end * ((1.0 - u0) ** power - (1.0 - u1) ** power)
        else:
            t = t_end * um**power
            dt = t_end * (u1**power - u0**power)
        qx = px + t * dx
        qy = py + t * dy
        qz = pz + t * dz
        r = math.sqrt(qx * qx + qy * qy + qz * qz)
        dr, dm, do = densities(r - rb, atm)
        mu_s = (qx * sx + qy * sy + qz * sz) / r
        frac = sun_fraction(r, mu_s, rb, atm[A_SUN_RADIUS])
        ti, ta, tj, tb = _tsun_cell(tsun, r, mu_s, atm)
        hr = cr + 0.5 * dr * dt
        hm = cm + 0.5 * dm * dt
        ho = co + 0.5 * do * dt
        i, a, j, b = _ms_cell(ms, r, mu_s, atm)
        for lam in range(n_lam):
            tv = math.exp(-(coef[0, lam] * hr + coef[2, lam] * hm + coef[3, lam] * ho))
            ts = frac * _lerp2(tsun, ti, ta, tj, tb, lam)
            psi = 0.0
            if use_ms:
                psi = _lerp2(ms, i, a, j, b, lam)
            s_r = coef[0, lam] * dr
            s_m = coef[1, lam] * dm
            radiance[lam] += tv * (s_r * (p_r * ts + psi) + s_m * (p_m * ts + psi)) * dt
        cr += dr * dt
        cm += dm * dt
        co += do * dt
    column[0] = cr
    column[1] = cm
    column[2] = co
    if hit_ground:
        qx = px + t_ground * dx
        qy = py + t_ground * dy
        qz = pz + t_ground * dz
        r = math.sqrt(qx * qx + qy * qy + qz * qz)
        mu_s = (qx * sx + qy * sy + qz * sz) / r
        frac = sun_fraction(r, mu_s, rb, atm[A_SUN_RADIUS])
        ti, ta, tj, tb = _tsun_cell(tsun, r, mu_s, atm)
        k, c = _ground_irradiance_cell(gsky, mu_s)
        for lam in range(n_lam):
            tv = math.exp(-(coef[0, lam] * cr + coef[2, lam] * cm + coef[3, lam] * co))
            ts = frac * _lerp2(tsun, ti, ta, tj, tb, lam)
            e_sky = (1 - c) * gsky[k, lam] + c * gsky[k + 1, lam]
            radiance[lam] += tv * atm[A_ALBEDO] / math.pi * (ts * max(mu_s, 0.0) + e_sky)


# ----------------------------------------------------------------------------------------------------------------
# multiple scattering (Hillaire 2020) and the sky's irradiance on the ground


@njit(cache=True, parallel=True, fastmath=True)
def multiple_scattering_table(atm: np.ndarray, coef: np.ndarray, tsun: np.ndarray, n_r: int, n_mu: int,
                              n_dir: int, steps: int) -> np.ndarray:
    """Hillaire's ``Psi_ms(r, mu_s)`` per unit solar irradiance: float64 ``(n_r, n_mu, N_LAMBDA)`` at
    ``r = RB + (RT - RB) i / (n_r - 1)`` (kept 1 m inside the shell), ``mu_s = 2 j / (n_mu - 1) - 1``; ``n_dir^2``
    directions stratified uniformly on the sphere, isotropic phase function, the ground lit by the sun only."""
    n_lam = coef.shape[1]
    out = np.zeros((n_r, n_mu, n_lam))
    rb = atm[A_RB]
    rt = atm[A_RT]
    for idx in prange(n_r * n_mu):
        i = idx // n_mu
        j = idx % n_mu
        r = min(max(rb + (rt - rb) * i / (n_r - 1), rb + 1.0), rt - 1.0)
        mu_s = 2.0 * j / (n_mu - 1) - 1.0
        sx = math.sqrt(max(1.0 - mu_s * mu_s, 0.0))
        sz = mu_s
        l2 = np.zeros(n_lam)
        fms = np.zeros(n_lam)
        for a in range(n_dir):
            cos_t = 1.0 - 2.0 * (a + 0.5) / n_dir
            sin_t = math.sqrt(max(1.0 - cos_t * cos_t, 0.0))
            for b in range(n_dir):
                phi = 2.0 * math.pi * (b + 0.5) / n_dir
                dx = sin_t * math.cos(phi)
                dy = sin_t * math.sin(phi)
                dz = cos_t
                t_top = distance_to_top(r, cos_t, rt)
                t_ground = distance_to_ground(r, cos_t, rb)
                t_end = t_ground if t_ground >= 0.0 else t_top
                dt = t_end / steps
                cr = 0.0
                cm = 0.0
                co = 0.0
                for s in range(steps):
                    t = (s + 0.5) * dt
                    qx = t * dx
                    qy = t * dy
                    qz = r + t * dz
                    rr = math.sqrt(qx * qx + qy * qy + qz * qz)
                    dr, dm, do = densities(rr - rb, atm)
                    mus = (qx * sx + qz * sz) / rr
                    frac = sun_fraction(rr, mus, rb, atm[A_SUN_RADIUS])
                    ti, ta, tj, tb = _tsun_cell(tsun, rr, mus, atm)
                    hr = cr + 0.5 * dr * dt
                    hm = cm + 0.5 * dm * dt
                    ho = co + 0.5 * do * dt
                    for lam in range(n_lam):
                        tv = math.exp(-(coef[0, lam] * hr + coef[2, lam] * hm + coef[3, lam] * ho))
                        ts = frac * _lerp2(tsun, ti, ta, tj, tb, lam)
                        sig = coef[0, lam] * dr + coef[1, lam] * dm
                        l2[lam] += tv * sig * ts * INV_4PI * dt
                        fms[lam] += tv * sig * dt
                    cr += dr * dt
                    cm += dm * dt
                    co += do * dt
                if t_ground >= 0.0:
                    qx = t_ground * dx
                    qy = t_ground * dy
                    qz = r + t_ground * dz
                    rr = math.sqrt(qx * qx + qy * qy + qz * qz)
                    mus = (qx * sx + qz * sz) / rr
                    frac = sun_fraction(rr, mus, rb, atm[A_SUN_RADIUS])
                    ti, ta, tj, tb = _tsun_cell(tsun, rr, mus, atm)
                    for lam in range(n_lam):
                        tv = math.exp(-(coef[0, lam] * cr + coef[2, lam] * cm + coef[3, lam] * co))
                        ts = frac * _lerp2(tsun, ti, ta, tj, tb, lam)
                        l2[lam] += tv * ts * max(mus, 0.0) * atm[A_ALBEDO] / math.pi
        n = n_dir * n_dir
        for lam in range(n_lam):
            # both integrals over the sphere carry the isotropic phase 1 / (4 pi): the mean over directions
            out[i, j, lam] = (l2[lam] / n) / (1.0 - min(fms[lam] / n, 0.999))
    return out


@njit(cache=True, parallel=True, fastmath=True)
def ground_sky_irradiance(atm: np.ndarray, coef: np.ndarray, tsun: np.ndarray, ms: np.ndarray, n_mu: int,
                          n_dir: int, steps: int) -> np.ndarray:
    """Irradiance of the sky (not the sun) on the horizontal ground per unit solar irradiance, at sun cosines
    ``2 j / (n_mu - 1) - 1``: float64 ``(n_mu, N_LAMBDA)``, from ``n_dir`` equal-area rings x ``2 n_dir``
    azimuths of the upper hemisphere."""
    n_lam = coef.shape[1]
    out = np.zeros((n_mu, n_lam))
    r = atm[A_RB] + 1.0
    no_ground = np.zeros((2, n_lam))
    for j in prange(n_mu):
        mu_s = 2.0 * j / (n_mu - 1) - 1.0
        sx = math.sqrt(max(1.0 - mu_s * mu_s, 0.0))
        radiance = np.zeros(n_lam)
        column = np.zeros(3)
        acc = np.zeros(n_lam)
        for a in range(n_dir):
            cos_t = (a + 0.5) / n_dir
            sin_t = math.sqrt(1.0 - cos_t * cos_t)
            for b in range(2 * n_dir):
                phi = math.pi * (b + 0.5) / n_dir
                radiance[:] = 0.0
                column[:] = 0.0
                integrate_ray(0.0, 0.0, r, sin_t * math.cos(phi), sin_t * math.sin(phi), cos_t, 1e30, sx, 0.0,
                              mu_s, atm, coef, tsun, ms, no_ground, steps, 3, False, radiance, column)
                for lam in range(n_lam):
                    acc[lam] += radiance[lam] * cos_t
        d_omega = 2.0 * math.pi / (n_dir * 2 * n_dir)  # equal-area cells of the hemisphere
        for lam in range(n_lam):
            out[j, lam] = acc[lam] * d_omega
    return out


# ----------------------------------------------------------------------------------------------------------------
# per-view tables (RGB)


@njit_inlined
def _direction(el: float, az: float, hx: float, hy: float) -> tuple[float, float, float]:
    """Unit vector at elevation ``el`` and azimuth ``az`` from the sun's horizontal direction ``(hx, hy)``."""
    ce = math.cos(el)
    ca = math.cos(az)
    sa = math.sin(az)
    return ce * (ca * hx - sa * hy), ce * (ca * hy + sa * hx), math.sin(el)


@njit_inlined
def skyview_elevation(v: float, horizon: float) -> float:
    """Elevation of the sky-view row coordinate ``v`` in [0, 1]: ``v = 1/2`` is the planet's horizon (elevation
    ``horizon`` <= 0), and rows pack quadratically toward it (Hillaire 2020's mapping)."""
    if v >= 0.5:
        x = 2.0 * v - 1.0
        return horizon + (0.5 * math.pi - horizon) * x * x
    x = 1.0 - 2.0 * v
    return horizon - (0.5 * math.pi + horizon) * x * x


@njit_inlined
def skyview_v(el: float, horizon: float) -> float:
    if el >= horizon:
        return 0.5 + 0.5 * math.sqrt(min((el - horizon) / (0.5 * math.pi - horizon), 1.0))
    return 0.5 - 0.5 * math.sqrt(min((horizon - el) / (0.5 * math.pi + horizon), 1.0))


@njit(cache=True, parallel=True, fastmath=True)
def skyview_table(geo: np.ndarray, atm: np.ndarray, coef: np.ndarray, tsun: np.ndarray, ms: np.ndarray,
                  gsky: np.ndarray, w: np.ndarray, n_el: int, n_az: int, steps: int) -> np.ndarray:
    """Sky radiance (RGB, times ``geo[G_E0]``) seen from the camera: float32 ``(n_el, n_az, 3)`` at row
    coordinates ``v = i / (n_el - 1)`` (``skyview_elevation``: the first and last rows are the nadir and the
    zenith; with ``n_el`` even no row lies on the horizon itself) and azimuths from the sun ``pi k / (n_az - 1)``
    (the sky is mirror-symmetric about the sun's vertical plane)."""
    n_lam = coef.shape[1]
    out = np.empty((n_el, n_az, 3), dtype=np.float32)
    off = geo[G_OFFSET]
    for idx in prange(n_el * n_az):
        i = idx // n_az
        k = idx % n_az
        el = skyview_elevation(i / (n_el - 1), geo[G_HORIZON])
        dx, dy, dz = _direction(el, math.pi * k / (n_az - 1), geo[G_HX], geo[G_HY])
        radiance = np.zeros(n_lam)
        column = np.zeros(3)
        integrate_ray(geo[G_CX], geo[G_CY], geo[G_CZ] + off, dx, dy, dz, 1e30, geo[G_SX], geo[G_SY], geo[G_SZ],
                      atm, coef, tsun, ms, gsky, steps, 3, True, radiance, column)
        for c in range(3):
            acc = 0.0
            for lam in range(n_lam):
                acc += w[c, lam] * radiance[lam]
            out[i, k, c] = max(acc, 0.0) * geo[G_E0]
    return out


@njit_inlined
def ap_elevation(v: float) -> float:
    """Elevation of the aerial-perspective row coordinate ``v`` in [0, 1], packed quadratically toward the
    horizontal (where the haze changes fastest with elevation)."""
    x = 2.0 * v - 1.0
    return math.copysign(0.5 * math.pi * x * x, x)


@njit_inlined
def ap_v(el: float) -> float:
    return 0.5 + 0.5 * math.copysign(math.sqrt(min(abs(el) / (0.5 * math.pi), 1.0)), el)


@njit(cache=True, parallel=True, fastmath=True)
def aerial_perspective_table(geo: np.ndarray, atm: np.ndarray, coef: np.ndarray, tsun: np.ndarray,
                             ms: np.ndarray, w: np.ndarray, n_dist: int, n_el: int, n_az: int,
                             substeps: int) -> np.ndarray:
    """Transmittance and in-scattered radiance (RGB, the radiance times ``geo[G_E0]``) from the camera to
    distances ``geo[G_AP_MAX] (k / n_dist)^2``, k = 0..n_dist: float32 ``(n_dist + 1, n_el, n_az, 6)`` at row
    coordinates ``i / (n_el - 1)`` (``ap_elevation``) and azimuths from the sun ``pi m / (n_az - 1)``. Each
    slice continues the previous one's march (``substeps`` uniform segments per slice); the planet does not stop
    the march (scene points lie above it)."""
    n_lam = coef.shape[1]
    out = np.empty((n_dist + 1, n_el, n_az, 6), dtype=np.float32)
    off = geo[G_OFFSET]
    d_max = geo[G_AP_MAX]
    no_ground = np.zeros((2, n_lam))
    for idx in prange(n_el * n_az):
        i = idx // n_az
        m = idx % n_az
        el = ap_elevation(i / (n_el - 1))
        dx, dy, dz = _direction(el, math.pi * m / (n_az - 1), geo[G_HX], geo[G_HY])
        radiance = np.zeros(n_lam)
        column = np.zeros(3)
        px = geo[G_CX]
        py = geo[G_CY]
        pz = geo[G_CZ] + off
        t_prev = 0.0
        for c in range(3):
            out[0, i, m, c] = 1.0
            out[0, i, m, 3 + c] = 0.0
        for k in range(1, n_dist + 1):
            t = d_max * (k / n_dist) ** 2
            # march the next slice from where the last one ended
            integrate_ray(px + t_prev * dx, py + t_prev * dy, pz + t_prev * dz, dx, dy, dz, t - t_prev,
                          geo[G_SX], geo[G_SY], geo[G_SZ], atm, coef, tsun, ms, no_ground, substeps, 1,
                          False, radiance, column)
            t_prev = t
            for c in range(3):
                tr = 0.0
                li = 0.0
                for lam in range(n_lam):
                    tr += w[c, lam] * math.exp(-(coef[0, lam] * column[0] + coef[2, lam] * column[1]
                                                 + coef[3, lam] * column[2]))
                    li += w[c, lam] * radiance[lam]
                out[k, i, m, c] = max(tr, 0.0)
                out[k, i, m, 3 + c] = max(li, 0.0) * geo[G_E0]
    return out


@njit(cache=True, fastmath=True)
def _integrate_rgb(px: float, py: float, pz: float, dx: float, dy: float, dz: float, sx: float, sy: float,
                   sz: float, atm: np.ndarray, coef: np.ndarray, tsun: np.ndarray, ms: np.ndarray,
                   gsky: np.ndarray, w: np.ndarray, steps: int, out: np.ndarray) -> None:
    """Sky radiance (RGB per unit solar irradiance, ground included) from planet-frame point ``p`` toward ``d``."""
    n_lam = coef.shape[1]
    radiance = np.zeros(n_lam)
    column = np.zeros(3)
    integrate_ray(px, py, pz, dx, dy, dz, 1e30, sx, sy, sz, atm, coef, tsun, ms, gsky, steps, 3, True, radiance,
                  column)
    for c in range(3):
        acc = 0.0
        for lam in range(n_lam):
            acc += w[c, lam] * radiance[lam]
        out[c] = max(acc, 0.0)


@njit(cache=True, parallel=True, fastmath=True)
def skylight_table(geo: np.ndarray, atm: np.ndarray, coef: np.ndarray, tsun: np.ndarray, ms: np.ndarray,
                   gsky: np.ndarray, w: np.ndarray, n_z: int, n_ring: int, n_az: int, steps: int) -> np.ndarray:
    """Skylight at heights ``z = geo[G_SKYLIGHT_ZMAX] (i / (n_z - 1))^2`` above the scene's origin: float32
    ``(n_z, N_SKYLIGHT, 3)`` (RGB, times ``geo[G_E0]``): mean radiance of the upper and of the lower hemisphere,
    the zenith's radiance, the mean radiance of the lowest upper ring (elevations 0 to asin(1 / n_ring)), and the
    irradiance on an upward-facing surface. ``n_ring`` equal-area rings per hemisphere x ``n_az`` azimuths over
    [0, pi] (mirror symmetry)."""
    out = np.zeros((n_z, N_SKYLIGHT, 3), dtype=np.float32)
    off = geo[G_OFFSET]
    sx = geo[G_SX]
    sy = geo[G_SY]
    sz = geo[G_SZ]
    for iz in prange(n_z):
        pz = off + geo[G_SKYLIGHT_ZMAX] * (iz / (n_z - 1)) ** 2
        rgb = np.zeros(3)
        upper = np.zeros(3)
        lower = np.zeros(3)
        horizon = np.zeros(3)
        irr = np.zeros(3)
        for a in range(2 * n_ring):
            cos_t = 1.0 - (a + 0.5) / n_ring
            for b in range(n_az):
                az = math.pi * (b + 0.5) / n_az
                dx, dy, dz = _direction(math.asin(cos_t), az, geo[G_HX], geo[G_HY])
                _integrate_rgb(0.0, 0.0, pz, dx, dy, dz, sx, sy, sz, atm, coef, tsun, ms, gsky, w, steps, rgb)
                for c in range(3):
                    if a < n_ring:
                        upper[c] += rgb[c]
                        irr[c] += rgb[c] * cos_t
                        if a == n_ring - 1:
                            horizon[c] += rgb[c]
                    else:
                        lower[c] += rgb[c]
        _integrate_rgb(0.0, 0.0, pz, 0.0, 0.0, 1.0, sx, sy, sz, atm, coef, tsun, ms, gsky, w, steps, rgb)
        n = n_ring * n_az
        e0 = geo[G_E0]
        for c in range(3):
            out[iz, SKY_UPPER, c] = upper[c] / n * e0
            out[iz, SKY_LOWER, c] = lower[c] / n * e0
            out[iz, SKY_ZENITH, c] = rgb[c] * e0
            out[iz, SKY_HORIZON, c] = horizon[c] / n_az * e0
            out[iz, SKY_IRRADIANCE, c] = irr[c] * (2.0 * math.pi / n) * e0
    return out


@njit(cache=True, parallel=True, fastmath=True)
def rays_kernel(origins: np.ndarray, directions: np.ndarray, distances: np.ndarray, geo: np.ndarray,
                atm: np.ndarray, coef: np.ndarray, tsun: np.ndarray, ms: np.ndarray, w: np.ndarray,
                steps: int) -> np.ndarray:
    """Aerial perspective of arbitrary rays by marching each (no table): float32 ``(n, 6)`` = transmittance rgb,
    in-scattered rgb (times ``geo[G_E0]``). Origins are scene points; directions unit vectors."""
    n = origins.shape[0]
    n_lam = coef.shape[1]
    out = np.empty((n, 6), dtype=np.float32)
    no_ground = np.zeros((2, n_lam))
    off = geo[G_OFFSET]
    for q in prange(n):
        radiance = np.zeros(n_lam)
        column = np.zeros(3)
        integrate_ray(origins[q, 0], origins[q, 1], origins[q, 2] + off, directions[q, 0], directions[q, 1],
                      directions[q, 2], distances[q], geo[G_SX], geo[G_SY], geo[G_SZ], atm, coef, tsun, ms,
                      no_ground, steps, 1, False, radiance, column)
        for c in range(3):
            tr = 0.0
            li = 0.0
            for lam in range(n_lam):
                tr += w[c, lam] * math.exp(-(coef[0, lam] * column[0] + coef[2, lam] * column[1]
                                             + coef[3, lam] * column[2]))
                li += w[c, lam] * radiance[lam]
            out[q, c] = max(tr, 0.0)
            out[q, 3 + c] = max(li, 0.0) * geo[G_E0]
    return out


# ----------------------------------------------------------------------------------------------------------------
# per-sample lookups for the renderer (RGB tables; all @njit, scalars in, tuples out)


@njit_inlined
def _azimuth_from_sun(dx: float, dy: float, geo: np.ndarray) -> float:
    """Azimuth of a direction from the sun's vertical plane, in [0, pi]."""
    along = dx * geo[G_HX] + dy * geo[G_HY]
    across = dy * geo[G_HX] - dx * geo[G_HY]
    return math.atan2(abs(across), along)


@njit_inlined
def _bilinear3(table: np.ndarray, fi: float, fk: float, c0: int) -> tuple[float, float, float]:
    """Bilinear interpolation of channels ``c0 .. c0 + 2`` of a ``(ni, nk, C)`` table at fractional indices."""
    ni = table.shape[0]
    nk = table.shape[1]
    fi = min(max(fi, 0.0), ni - 1.0)
    fk = min(max(fk, 0.0), nk - 1.0)
    i = min(int(fi), ni - 2)
    k = min(int(fk), nk - 2)
    a = fi - i
    b = fk - k
    return (_lerp2(table, i, a, k, b, c0), _lerp2(table, i, a, k, b, c0 + 1), _lerp2(table, i, a, k, b, c0 + 2))


@njit_inlined
def sky_rgb(skyview: np.ndarray, geo: np.ndarray, dx: float, dy: float, dz: float) -> tuple[float, float, float]:
    """Sky radiance seen from the camera toward unit direction ``d`` (no sun disk)."""
    el = math.asin(min(max(dz, -1.0), 1.0))
    v = skyview_v(el, geo[G_HORIZON])
    az = _azimuth_from_sun(dx, dy, geo)
    return _bilinear3(skyview, v * (skyview.shape[0] - 1), az / math.pi * (skyview.shape[1] - 1), 0)


@njit_inlined
def sun_disk_rgb(trans_rgb: np.ndarray, geo: np.ndarray, atm: np.ndarray, dx: float, dy: float,
                 dz: float) -> tuple[float, float, float]:
    """Radiance of the sun's disk toward unit direction ``d`` from the camera (zero off the disk, or where the
    planet hides it): irradiance / solid angle, through the atmosphere, with a linear limb darkening law
    ``1 - u (1 - cos)`` normalised to keep the irradiance (``u = geo[G_LIMB]``)."""
    if geo[G_DISK] <= 0.0:
        return 0.0, 0.0, 0.0
    cos_gamma = dx * geo[G_SX] + dy * geo[G_SY] + dz * geo[G_SZ]
    alpha = geo[G_SUN_RADIUS]
    cos_alpha = math.cos(alpha)
    if cos_gamma < cos_alpha:
        return 0.0, 0.0, 0.0
    px = geo[G_CX]
    py = geo[G_CY]
    pz = geo[G_CZ] + geo[G_OFFSET]
    r = math.sqrt(px * px + py * py + pz * pz)
    mu = (px * dx + py * dy + pz * dz) / r
    if distance_to_ground(r, mu, geo[G_RB]) >= 0.0:
        return 0.0, 0.0, 0.0
    gamma = math.acos(min(cos_gamma, 1.0))
    s = min(gamma / alpha, 1.0)
    u = geo[G_LIMB]
    limb = (1.0 - u * (1.0 - math.sqrt(max(1.0 - s * s, 0.0)))) / (1.0 - u / 3.0)
    solid = 2.0 * math.pi * (1.0 - cos_alpha)
    k = geo[G_E0] * limb / solid
    x_r, x_mu = _trans_coords(r, mu, atm[A_RB], atm[A_RT])
    tr, tg, tb = _bilinear3(trans_rgb, x_r * (trans_rgb.shape[0] - 1), x_mu * (trans_rgb.shape[1] - 1), 0)
    return k * tr, k * tg, k * tb


@njit_inlined
def aerial_rgb(ap: np.ndarray, geo: np.ndarray, dx: float, dy: float, dz: float,
               distance: float) -> tuple[float, float, float, float, float, float]:
    """(transmittance rgb, in-scattered radiance rgb) from the camera along unit direction ``d`` to ``distance``
    metres (clamped to the table's range): composite a sample's radiance ``L`` as ``T L + L_in``."""
    n_dist = ap.shape[0] - 1
    n_el = ap.shape[1]
    n_az = ap.shape[2]
    el = math.asin(min(max(dz, -1.0), 1.0))
    fi = min(max(ap_v(el) * (n_el - 1), 0.0), n_el - 1.0)
    fm = min(max(_azimuth_from_sun(dx, dy, geo) / math.pi * (n_az - 1), 0.0), n_az - 1.0)
    fk = min(max(math.sqrt(max(distance, 0.0) / geo[G_AP_MAX]) * n_dist, 0.0), float(n_dist))
    i = min(int(fi), n_el - 2)
    m = min(int(fm), n_az - 2)
    k = min(int(fk), n_dist - 1)
    a = fi - i
    b = fm - m
    c = fk - k
    lo = ap[k]
    hi = ap[k + 1]
    return ((1 - c) * _lerp2(lo, i, a, m, b, 0) + c * _lerp2(hi, i, a, m, b, 0),
            (1 - c) * _lerp2(lo, i, a, m, b, 1) + c * _lerp2(hi, i, a, m, b, 1),
            (1 - c) * _lerp2(lo, i, a, m, b, 2) + c * _lerp2(hi, i, a, m, b, 2),
            (1 - c) * _lerp2(lo, i, a, m, b, 3) + c * _lerp2(hi, i, a, m, b, 3),
            (1 - c) * _lerp2(lo, i, a, m, b, 4) + c * _lerp2(hi, i, a, m, b, 4),
            (1 - c) * _lerp2(lo, i, a, m, b, 5) + c * _lerp2(hi, i, a, m, b, 5))


@njit_inlined
def sun_rgb(trans_rgb: np.ndarray, geo: np.ndarray, atm: np.ndarray, px: float, py: float,
            pz: float) -> tuple[float, float, float]:
    """Irradiance of the sun (RGB, on a surface facing it) at scene point ``p``, after the atmosphere and the
    planet's shadow."""
    qx = px
    qy = py
    qz = pz + geo[G_OFFSET]
    r = math.sqrt(qx * qx + qy * qy + qz * qz)
    mu_s = (qx * geo[G_SX] + qy * geo[G_SY] + qz * geo[G_SZ]) / r
    frac = sun_fraction(r, mu_s, atm[A_RB], atm[A_SUN_RADIUS]) * geo[G_E0]
    x_r, x_mu = _trans_coords(r, mu_s, atm[A_RB], atm[A_RT])
    tr, tg, tb = _bilinear3(trans_rgb, x_r * (trans_rgb.shape[0] - 1), x_mu * (trans_rgb.shape[1] - 1), 0)
    return frac * tr, frac * tg, frac * tb


@njit_inlined
def skylight_rgb(skylight: np.ndarray, geo: np.ndarray, z: float, field: int) -> tuple[float, float, float]:
    """One skylight field (``SKY_*``) at height ``z`` of the scene, linear between the table's heights."""
    n_z = skylight.shape[0]
    f = math.sqrt(min(max(z / geo[G_SKYLIGHT_ZMAX], 0.0), 1.0)) * (n_z - 1)
    i = min(int(f), n_z - 2)
    a = f - i
    return ((1 - a) * skylight[i, field, 0] + a * skylight[i + 1, field, 0],
            (1 - a) * skylight[i, field, 1] + a * skylight[i + 1, field, 1],
            (1 - a) * skylight[i, field, 2] + a * skylight[i + 1, field, 2])


# ----------------------------------------------------------------------------------------------------------------
# whole-array versions of the lookups (the NumPy seam of sky.py)


@njit(cache=True, parallel=True, fastmath=True)
def sky_rgb_many(skyview: np.ndarray, trans_rgb: np.ndarray, geo: np.ndarray, atm: np.ndarray,
                 directions: np.ndarray, disk: bool) -> np.ndarray:
    n = directions.shape[0]
    out = np.empty((n, 3), dtype=np.float32)
    for q in prange(n):
        dx = directions[q, 0]
        dy = directions[q, 1]
        dz = directions[q, 2]
        r, g, b = sky_rgb(skyview, geo, dx, dy, dz)
        if disk:
            sr, sg, sb = sun_disk_rgb(trans_rgb, geo, atm, dx, dy, dz)
            r += sr
            g += sg
            b += sb
        out[q, 0] = r
        out[q, 1] = g
        out[q, 2] = b
    return out


@njit(cache=True, parallel=True, fastmath=True)
def aerial_rgb_many(ap: np.ndarray, geo: np.ndarray, directions: np.ndarray, distances: np.ndarray) -> np.ndarray:
    n = directions.shape[0]
    out = np.empty((n, 6), dtype=np.float32)
    for q in prange(n):
        v = aerial_rgb(ap, geo, directions[q, 0], directions[q, 1], directions[q, 2], distances[q])
        for c in range(6):
            out[q, c] = v[c]
    return out


@njit(cache=True, parallel=True, fastmath=True)
def sun_rgb_many(trans_rgb: np.ndarray, geo: np.ndarray, atm: np.ndarray, points: np.ndarray) -> np.ndarray:
    n = points.shape[0]
    out = np.empty((n, 3), dtype=np.float32)
    for q in prange(n):
        r, g, b = sun_rgb(trans_rgb, geo, atm, points[q, 0], points[q, 1], points[q, 2])
        out[q, 0] = r
        out[q, 1] = g
        out[q, 2] = b
    return out
