"""Particles drawn into a rendered frame: the water-vapour and condensation particles of the paper's Figure 5.

The paper draws its vapour particles rising under the clouds, lighter than the cloud, and its condensation
particles where they reached the dew point. Here each particle is a small soft disc composited over the rendered
image, seen through the cloud in front of it: the disc's opacity is multiplied by the transmittance of the density
grid between the camera and the particle, so a particle behind a thick cloud is hidden and one in front of it
shows. Deterministic: the same bytes for any thread count (each pixel sums its discs in particle order).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from cumuliform.grid import GridSpec
from cumuliform.render.camera import Camera

__all__ = ["draw_particles", "transmittance_to_points"]


def transmittance_to_points(density: np.ndarray, grid: GridSpec, origin: np.ndarray, points: np.ndarray,
                            extinction_per_qc: float, step_voxels: float = 0.5) -> np.ndarray:
    """(n,) transmittance exp(-integral of sigma_t) along the segment from ``origin`` to each point, through the
    grid's density (trilinear, ``step_voxels`` voxels a sample); 1 outside the grid."""
    points = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    out = np.empty(points.shape[0])
    _transmittance(np.ascontiguousarray(density, np.float32), grid.origin, grid.voxel_size,
                   np.asarray(origin, np.float64), points, float(extinction_per_qc), float(step_voxels), out)
    return out


def draw_particles(image: np.ndarray, camera: Camera, points: np.ndarray, colour: np.ndarray, opacity: float,
                   radius_px: float, transmittance: np.ndarray) -> np.ndarray:
    """Composite soft discs of ``colour`` (linear RGB) at ``points`` over ``image`` (h, w, 3) float32, in place:
    each pixel becomes (1 - a) pixel + a colour with a = opacity x the disc's falloff x the point's transmittance.
    Points behind the camera or off the frame are skipped."""
    forward, right, up = camera.basis()
    tan_half = math.tan(math.radians(camera.fov_deg) / 2.0)
    points = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    _discs(image, camera.position.astype(np.float64), forward, right, up, tan_half, points,
           np.asarray(colour, np.float32), np.float32(opacity), float(radius_px),
           np.ascontiguousarray(transmittance, np.float64))
    return image


@njit(cache=True, inline="always")
def _sample(density, ox, oy, oz, inv_h, x, y, z):
    nz, ny, nx = density.shape
    u = (x - ox) * inv_h - 0.5
    v = (y - oy) * inv_h - 0.5
    w = (z - oz) * inv_h - 0.5
    if not (u > -1.0 and u < nx and v > -1.0 and v < ny and w > -1.0 and w < nz):
        return 0.0
    i, j, k = int(math.floor(u)), int(math.floor(v)), int(math.floor(w))
    fu, fv, fw = u - i, v - j, w - k
    total = 0.0
    for dk in range(2):
        kk = k + dk
        if kk < 0 or kk >= nz:
            continue
        wk = fw if dk else 1.0 - fw
        for dj in range(2):
            jj = j + dj
            if jj < 0 or jj >= ny:
                continue
            wj = fv if dj else 1.0 - fv
            for di in range(2):
                ii = i + di
                if ii < 0 or ii >= nx:
                    continue
                total += (fu if di else 1.0 - fu) * wj * wk * density[kk, jj, ii]
    return total


@njit(cache=True, parallel=True)
def _transmittance(density, origin, h, start, points, k, step_voxels, out):
    ox, oy, oz = origin[0], origin[1], origin[2]
    inv_h = 1.0 / h
    step = step_voxels * h
    for p in prange(points.shape[0]):
        dx = points[p, 0] - start[0]
        dy = points[p, 1] - start[1]
        dz = points[p, 2] - start[2]
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        n = max(1, int(math.ceil(length / step)))
        ds = length / n
        tau = 0.0
        for s in range(n):
            f = (s + 0.5) / n
            tau += _sample(density, ox, oy, oz, inv_h, start[0] + f * dx, start[1] + f * dy, start[2] + f * dz)
        out[p] = math.exp(-k * tau * ds)


@njit(cache=True, parallel=True)
def _discs(image, eye, forward, right, up, tan_half, points, colour, opacity, radius, transmittance):
    """Rows in parallel; each pixel of a row takes the discs that cover it in particle order (deterministic)."""
    height, width = image.shape[0], image.shape[1]
    aspect = width / height
    n = points.shape[0]
    cols = np.empty(n)
    rows = np.empty(n)
    for p in range(n):
        dx = points[p, 0] - eye[0]
        dy = points[p, 1] - eye[1]
        dz = points[p, 2] - eye[2]
        depth = dx * forward[0] + dy * forward[1] + dz * forward[2]
        if depth <= 0.0:
            cols[p] = -1e9
            rows[p] = -1e9
            continue
        x = (dx * right[0] + dy * right[1] + dz * right[2]) / (depth * tan_half * aspect)
        y = (dx * up[0] + dy * up[1] + dz * up[2]) / (depth * tan_half)
        cols[p] = (x + 1.0) * 0.5 * width - 0.5
        rows[p] = (1.0 - y) * 0.5 * height - 0.5
    reach = int(math.ceil(2.0 * radius))
    for r in prange(height):
        for p in range(n):
            if abs(rows[p] - r) > reach or transmittance[p] <= 0.0:
                continue
            c0 = max(0, int(cols[p]) - reach)
            c1 = min(width - 1, int(cols[p]) + reach)
            for c in range(c0, c1 + 1):
                d2 = ((c - cols[p]) ** 2 + (r - rows[p]) ** 2) / (radius * radius)
                a = opacity * math.exp(-d2) * transmittance[p]
                if a < 1e-4:
                    continue
                for ch in range(3):
                    image[r, c, ch] = np.float32((1.0 - a) * image[r, c, ch] + a * colour[ch])
