"""Compiled SPH passes of the DFSPH solver (Bender & Koschier 2015/2017) with moist thermodynamics.

Each pass loops over a particle's neighbours through the voxel runs of ``neighbours.neighbour_run`` and writes
only that particle's own entries, so ``prange`` needs no synchronisation. Kernel: cubic spline with compact
support radius ``h`` (twice the particle spacing, as in SPlisHSPlasH).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .neighbours import RUNS, neighbour_run, voxel_coords

CHUNK = 256
"""Particles per parallel chunk in kernels that sum: each chunk sums serially and the chunk sums are added in
order, so convergence decisions, and hence the whole primitive, do not depend on the thread count."""
from .thermo import (DRY_LAPSE, GRAVITY, VIRTUAL_FACTOR, environment_humidity, environment_temperature, pressure_at,
                     saturation_adjustment, saturation_mixing_ratio)


@njit(cache=True, fastmath=True, inline="always")
def kernel(r: float, h: float) -> float:
    q = r / h
    k = 8.0 / (math.pi * h * h * h)
    if q <= 0.5:
        return k * (6.0 * q * q * (q - 1.0) + 1.0)
    if q <= 1.0:
        return k * 2.0 * (1.0 - q) ** 3
    return 0.0


@njit(cache=True, fastmath=True, inline="always")
def kernel_gradient_factor(r: float, h: float) -> float:
    """grad W(r) = factor * r_vec: the scalar to multiply the separation vector with."""
    q = r / h
    if r < 1e-9 or q > 1.0:
        return 0.0
    l = 48.0 / (math.pi * h * h * h)
    if q <= 0.5:
        return l * q * (3.0 * q - 2.0) / (r * h)
    return -l * (1.0 - q) ** 2 / (r * h)


@njit(cache=True, fastmath=True, inline="always")
def _compression_error(drho, density, dt, rest_density, divergence_mode) -> float:
    """The error a DFSPH solve drives to zero (see ``pressure_stiffness``)."""
    if divergence_mode:
        return max(drho, 0.0) * dt if density >= 0.9 * rest_density else 0.0
    return max(density + dt * drho - rest_density, 0.0)


@njit(cache=True, fastmath=True, parallel=True)
def density_and_factor(x, y, z, vx, vy, vz, cell_of, nx, ny, nz, cell_start, mass, h, dt, rest_density,
                       factor_limit, density, factor, stiffness) -> tuple[float, float]:
    """Density rho_i = sum_j m W_ij, the DFSPH factor alpha_i = rho_i / (|sum m gradW|^2 + sum |m gradW|^2),
    and, in the same neighbour loop, the first divergence-solve stiffness (returns its summed and largest error).

    alpha is capped at ``factor_limit``: two nearly coincident particles have an almost vanishing kernel gradient,
    so the raw factor explodes and one pressure iteration would shoot them apart at hundreds of m/s.
    """
    h2 = np.float32(h * h)
    n = x.shape[0]
    chunks = (n + CHUNK - 1) // CHUNK
    totals = np.zeros(chunks)
    worsts = np.zeros(chunks)
    for c in prange(chunks):
        for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            xi = x[i]; yi = y[i]; zi = z[i]
            cx, cy, cz = voxel_coords(cell_of[i], nx, ny)
            vxi = vx[i]; vyi = vy[i]; vzi = vz[i]
            rho = mass * kernel(0.0, h)
            gx = gy = gz = 0.0
            g2 = 0.0
            drho = 0.0
            for k in range(RUNS):
                lo, hi = neighbour_run(k, cx, cy, cz, nx, ny, nz, cell_start)
                for j in range(lo, hi):
                    dx = xi - x[j]; dy = yi - y[j]; dz = zi - z[j]
                    r2 = dx * dx + dy * dy + dz * dz
                    if r2 >= h2 or j == i:
                        continue
                    r = math.sqrt(r2)
                    rho += mass * kernel(r, h)
                    f = mass * kernel_gradient_factor(r, h)
                    gx += f * dx; gy += f * dy; gz += f * dz
                    g2 += f * f * r2
                    drho += f * ((vxi - vx[j]) * dx + (vyi - vy[j]) * dy + (vzi - vz[j]) * dz)
            density[i] = rho
            denom = gx * gx + gy * gy + gz * gz + g2
            alpha = min(rho / denom, factor_limit) if denom > 0.0 else 0.0
            factor[i] = alpha
            err = _compression_error(drho, rho, dt, rest_density, True)
            stiffness[i] = err / (dt * dt) * alpha
            totals[c] += err
            worsts[c] = max(worsts[c], err)
    return totals.sum(), worsts.max()


@njit(cache=True, fastmath=True, parallel=True)
def pressure_stiffness(x, y, z, vx, vy, vz, cell_of, nx, ny, nz, cell_start, mass, h, dt, rest_density,
                       density, factor, divergence_mode, stiffness) -> tuple[float, float]:
    """Predict each particle's compression and set its stiffness kappa; returns the summed and the largest error.

    Density mode: error = max(rho + dt D rho/Dt - rho0, 0), kappa = error / dt^2 alpha (free surface: only
    compression is corrected). Divergence mode: error = max(D rho/Dt, 0) dt for particles with a full
    neighbourhood (rho >= 0.9 rho0), kappa = error / dt^2 alpha.
    """
    h2 = np.float32(h * h)
    n = x.shape[0]
    chunks = (n + CHUNK - 1) // CHUNK
    totals = np.zeros(chunks)
    worsts = np.zeros(chunks)
    for c in prange(chunks):
        for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            xi = x[i]; yi = y[i]; zi = z[i]
            cx, cy, cz = voxel_coords(cell_of[i], nx, ny)
            vxi = vx[i]; vyi = vy[i]; vzi = vz[i]
            drho = 0.0
            for k in range(RUNS):
                lo, hi = neighbour_run(k, cx, cy, cz, nx, ny, nz, cell_start)
                for j in range(lo, hi):
                    dx = xi - x[j]; dy = yi - y[j]; dz = zi - z[j]
                    r2 = dx * dx + dy * dy + dz * dz
                    if r2 >= h2 or j == i:
                        continue
                    f = mass * kernel_gradient_factor(math.sqrt(r2), h)
                    drho += f * ((vxi - vx[j]) * dx + (vyi - vy[j]) * dy + (vzi - vz[j]) * dz)
            err = _compression_error(drho, density[i], dt, rest_density, divergence_mode)
            stiffness[i] = err / (dt * dt) * factor[i]
            totals[c] += err
            worsts[c] = max(worsts[c], err)
    return totals.sum(), worsts.max()


@njit(cache=True, fastmath=True, parallel=True)
def apply_pressure(x, y, z, vx, vy, vz, cell_of, nx, ny, nz, cell_start, mass, h, dt, density, stiffness):
    """v_i -= dt sum_j m (kappa_i / rho_i + kappa_j / rho_j) grad W_ij (symmetric, momentum conserving)."""
    h2 = np.float32(h * h)
    for i in prange(x.shape[0]):
        xi = x[i]; yi = y[i]; zi = z[i]
        cx, cy, cz = voxel_coords(cell_of[i], nx, ny)
        ki = stiffness[i] / density[i]
        ax = ay = az = 0.0
        for k in range(RUNS):
            lo, hi = neighbour_run(k, cx, cy, cz, nx, ny, nz, cell_start)
            for j in range(lo, hi):
                dx = xi - x[j]; dy = yi - y[j]; dz = zi - z[j]
                r2 = dx * dx + dy * dy + dz * dz
                if r2 >= h2 or j == i:
                    continue
                s = ki + stiffness[j] / density[j]
                if s == 0.0:
                    continue
                f = mass * s * kernel_gradient_factor(math.sqrt(r2), h)
                ax += f * dx; ay += f * dy; az += f * dz
        vx[i] -= dt * ax
        vy[i] -= dt * ay
        vz[i] -= dt * az


@njit(cache=True, fastmath=True, parallel=True)
def non_pressure_rates(x, y, z, vx, vy, vz, temperature, vapour, cloud, cell_of, nx, ny, nz, cell_start,
                       mass, h, rest_density, density, viscosity, diffusivity, entrainment, drag,
                       knot_heights, knot_temperatures, knot_humidities, surface_pressure, scale_height,
                       ax, ay, az, dtemp, dvapour, dcloud):
    """Accelerations and rates of change of T, q_v, q_c from everything but pressure.

    - viscosity and heat/moisture diffusion between particles: the SPH Laplacian of Monaghan / Cleary;
      heat diffuses as the dry static temperature T + Gamma z, so mixing does not heat air just by moving it;
    - entrainment: the kernel volume a surface particle lacks (1 - rho/rho0) is environment air, which it
      mixes with at ``entrainment`` per second and which drags it at ``drag`` per second;
    - buoyancy g (T_v - T_ve) / T_ve minus the weight of cloud water (Boussinesq: gravity and the environment's
      hydrostatic pressure cancel, so a neutral parcel feels nothing).
    """
    h2 = np.float32(h * h)
    eps = 0.01 * h2
    for i in prange(x.shape[0]):
        xi = x[i]; yi = y[i]; zi = z[i]
        cx, cy, cz = voxel_coords(cell_of[i], nx, ny)
        vxi = vx[i]; vyi = vy[i]; vzi = vz[i]
        si = temperature[i] + DRY_LAPSE * z[i]
        lvx = lvy = lvz = 0.0
        lt = lqv = lqc = 0.0
        for k in range(RUNS):
            lo, hi = neighbour_run(k, cx, cy, cz, nx, ny, nz, cell_start)
            for j in range(lo, hi):
                dx = xi - x[j]; dy = yi - y[j]; dz = zi - z[j]
                r2 = dx * dx + dy * dy + dz * dz
                if r2 >= h2 or j == i:
                    continue
                volume_gradient = mass / density[j] * kernel_gradient_factor(math.sqrt(r2), h)
                # r . grad W / (r^2 + eps): negative, the Laplacian weight.
                w = volume_gradient * r2 / (r2 + eps)
                vdotr = ((vxi - vx[j]) * dx + (vyi - vy[j]) * dy + (vzi - vz[j]) * dz) / (r2 + eps)
                f = volume_gradient * vdotr
                lvx += f * dx; lvy += f * dy; lvz += f * dz
                sj = temperature[j] + DRY_LAPSE * z[j]
                lt += (si - sj) * w
                lqv += (vapour[i] - vapour[j]) * w
                lqc += (cloud[i] - cloud[j]) * w
        te = environment_temperature(z[i], knot_heights, knot_temperatures)
        p = pressure_at(z[i], surface_pressure, scale_height)
        qe = environment_humidity(z[i], knot_heights, knot_humidities) * saturation_mixing_ratio(te, p)
        exposure = min(max(1.0 - density[i] / rest_density, 0.0), 1.0)
        mix = entrainment * exposure
        tv = temperature[i] * (1.0 + VIRTUAL_FACTOR * vapour[i])
        tve = te * (1.0 + VIRTUAL_FACTOR * qe)
        buoyancy = GRAVITY * ((tv - tve) / tve - cloud[i])
        slow = drag * exposure
        ax[i] = 10.0 * viscosity * lvx - slow * vx[i]
        ay[i] = 10.0 * viscosity * lvy - slow * vy[i]
        az[i] = 10.0 * viscosity * lvz - slow * vz[i] + buoyancy
        dtemp[i] = 2.0 * diffusivity * lt + mix * (te - temperature[i])
        dvapour[i] = 2.0 * diffusivity * lqv + mix * (qe - vapour[i])
        dcloud[i] = 2.0 * diffusivity * lqc - mix * cloud[i]


@njit(cache=True, fastmath=True, parallel=True)
def advance(x, y, z, vx, vy, vz, temperature, vapour, cloud, dt, ground, surface_pressure, scale_height) -> float:
    """Move particles, cool them adiabatically by the height they gained (-Gamma u_z dt), condense or evaporate.

    Returns the largest speed, for the next CFL step. Particles cannot go below ``ground`` (a free-slip floor).
    """
    vmax = 0.0
    for i in prange(x.shape[0]):
        x[i] += dt * vx[i]
        y[i] += dt * vy[i]
        z_old = z[i]
        z_new = z_old + dt * vz[i]
        if z_new < ground:
            z_new = ground
            vz[i] = max(vz[i], 0.0)
        z[i] = z_new
        t = temperature[i] - DRY_LAPSE * (z_new - z_old)
        p = pressure_at(z_new, surface_pressure, scale_height)
        t, qv, qc = saturation_adjustment(t, vapour[i], cloud[i], p)
        temperature[i] = t
        vapour[i] = qv
        cloud[i] = qc
        vmax = max(vmax, math.sqrt(vx[i] * vx[i] + vy[i] * vy[i] + vz[i] * vz[i]))
    return vmax


@njit(cache=True, fastmath=True, parallel=True)
def integrate_rates(vx, vy, vz, temperature, vapour, cloud, ax, ay, az, dtemp, dvapour, dcloud, dt):
    """Explicit Euler for the non-pressure rates; mixing ratios stay non-negative."""
    for i in prange(vx.shape[0]):
        vx[i] += dt * ax[i]
        vy[i] += dt * ay[i]
        vz[i] += dt * az[i]
        temperature[i] += dt * dtemp[i]
        vapour[i] = max(vapour[i] + dt * dvapour[i], 0.0)
        cloud[i] = max(cloud[i] + dt * dcloud[i], 0.0)


@njit(cache=True, parallel=True)
def permute(values, order, scratch):
    """values[:] = values[order], through a caller-owned scratch buffer (no allocation)."""
    n = order.shape[0]
    for k in prange(n):
        scratch[k] = values[order[k]]
    for k in prange(n):
        values[k] = scratch[k]


@njit(cache=True, parallel=True)
def compression(density, rest_density) -> tuple[float, float]:
    """Mean and largest relative compression max(rho / rho0 - 1, 0) over particles (no temporaries)."""
    n = density.shape[0]
    chunks = (n + CHUNK - 1) // CHUNK
    totals = np.zeros(chunks)
    worst = 0.0
    for c in prange(chunks):
        for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            excess = max(density[i] / rest_density - 1.0, 0.0)
            totals[c] += excess
            worst = max(worst, excess)
    return totals.sum() / max(n, 1), worst


@njit(cache=True, parallel=True)
def record_frame(ident, x, y, z, cloud, temperature, positions, cloud_water, temperatures):
    """Scatter the live particles into one stored frame, by particle number."""
    for k in prange(ident.shape[0]):
        i = ident[k]
        positions[i, 0] = x[k]
        positions[i, 1] = y[k]
        positions[i, 2] = z[k]
        cloud_water[i] = cloud[k]
        temperatures[i] = temperature[k]
