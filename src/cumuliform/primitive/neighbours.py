"""Neighbour search on a uniform voxel grid (paper section 6.2): O(N) per step, no neighbour lists.

Voxels are 1/REACH of the search radius. Particles are sorted by voxel each step (x fastest), so the
(2 REACH + 1)^3 voxels around a particle form RUNS contiguous runs of the sorted arrays. Kernels loop over
those runs directly; storing neighbour lists would cost ~160 bytes per particle, twice the paper's whole
per-particle budget.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
from numba import njit, prange

REACH = 1
"""Voxels per search radius. Half-radius voxels (2) test 42 % fewer candidate pairs but were 1.6x slower here:
the sparse cloud leaves most of their 25 runs per particle empty (benchmarks/RESULTS.md)."""
RUNS = (2 * REACH + 1) ** 2
"""Contiguous runs of sorted particles that cover a particle's neighbourhood."""


@dataclass
class VoxelGrid:
    """Voxel index of every (sorted) particle and where each voxel's run of particles starts."""

    origin: np.ndarray  # (3,) float64
    cell_size: float
    dims: np.ndarray  # (3,) int64: nx, ny, nz
    cell_of: np.ndarray  # (n,) int32, voxel of each particle (in input order until the caller permutes it)
    cell_start: np.ndarray  # (nx*ny*nz + 1,) int32


@njit(cache=True)
def _grid_shape(x: np.ndarray, y: np.ndarray, z: np.ndarray, cell_size: float, origin: np.ndarray,
                dims: np.ndarray) -> None:
    """Bounding box corner and voxel counts, written into caller arrays (no Python objects per step)."""
    lo = np.array([np.inf, np.inf, np.inf])
    hi = np.array([-np.inf, -np.inf, -np.inf])
    for i in range(x.shape[0]):
        lo[0] = min(lo[0], x[i]); hi[0] = max(hi[0], x[i])
        lo[1] = min(lo[1], y[i]); hi[1] = max(hi[1], y[i])
        lo[2] = min(lo[2], z[i]); hi[2] = max(hi[2], z[i])
    for a in range(3):
        origin[a] = lo[a]
        dims[a] = int(math.floor((hi[a] - lo[a]) / cell_size)) + 1


@njit(cache=True, parallel=True)
def _voxel_ids(x, y, z, ox, oy, oz, inv_cell, nx, ny, nz, out):
    for i in prange(x.shape[0]):
        cx = min(int((x[i] - ox) * inv_cell), nx - 1)
        cy = min(int((y[i] - oy) * inv_cell), ny - 1)
        cz = min(int((z[i] - oz) * inv_cell), nz - 1)
        out[i] = (cz * ny + cy) * nx + cx


@njit(cache=True)
def _counting_sort(cell_of: np.ndarray, n_cells: int, cell_start: np.ndarray, order: np.ndarray) -> None:
    """Stable counting sort: order[k] is the particle placed k-th; cell_start gets the run boundaries.

    cell_start itself serves as the fill cursor (then shifted back by one voxel), so the sort needs no memory
    beyond its 4 bytes per voxel.
    """
    cell_start[:] = 0
    for i in range(cell_of.shape[0]):
        cell_start[cell_of[i] + 1] += 1
    for c in range(n_cells):
        cell_start[c + 1] += cell_start[c]
    for i in range(cell_of.shape[0]):
        c = cell_of[i]
        order[cell_start[c]] = i
        cell_start[c] += 1
    for c in range(n_cells, 0, -1):
        cell_start[c] = cell_start[c - 1]
    cell_start[0] = 0


def build_grid(x: np.ndarray, y: np.ndarray, z: np.ndarray, radius: float, cell_of: np.ndarray,
               order: np.ndarray) -> VoxelGrid:
    """Voxelise the particles' bounding box; fill ``order`` with the voxel-sorted permutation.

    ``cell_of`` and ``order`` are caller-owned int32 buffers of length n (reused every step). The caller
    permutes its particle arrays, ``cell_of`` included, by ``order``; then ``cell_of`` is non-decreasing and
    the grid's runs address the sorted arrays.
    """
    cell_size = radius / REACH
    origin = np.empty(3, np.float64)
    dims = np.empty(3, np.int64)
    _grid_shape(x, y, z, cell_size, origin, dims)
    n_cells = int(dims[0] * dims[1] * dims[2])
    cell_start = np.empty(n_cells + 1, np.int32)
    _voxel_ids(x, y, z, origin[0], origin[1], origin[2], 1.0 / cell_size, dims[0], dims[1], dims[2], cell_of)
    _counting_sort(cell_of, n_cells, cell_start, order)
    return VoxelGrid(origin, cell_size, dims, cell_of, cell_start)


@njit(cache=True, inline="always")
def voxel_coords(cell: int, nx: int, ny: int) -> tuple[int, int, int]:
    """(cx, cy, cz) of a voxel index; computed once per particle, not once per run (integer division is slow)."""
    return cell % nx, (cell // nx) % ny, cell // (nx * ny)


@njit(cache=True, inline="always")
def neighbour_run(k: int, cx: int, cy: int, cz: int, nx: int, ny: int, nz: int,
                  cell_start: np.ndarray) -> tuple[int, int]:
    """Sorted-index range [lo, hi) of the k-th (0..RUNS-1) row of voxels around voxel (cx, cy, cz)."""
    width = 2 * REACH + 1
    ry = cy + k % width - REACH
    rz = cz + k // width - REACH
    if ry < 0 or ry >= ny or rz < 0 or rz >= nz:
        return 0, 0
    row = (rz * ny + ry) * nx
    return cell_start[row + max(cx - REACH, 0)], cell_start[row + min(cx + REACH, nx - 1) + 1]


@njit(cache=True, parallel=True)
def _count_grid(x, y, z, radius, cell_of, nx, ny, nz, cell_start, counts):
    r2 = radius * radius
    for i in prange(x.shape[0]):
        c = 0
        cx, cy, cz = voxel_coords(cell_of[i], nx, ny)
        for k in range(RUNS):
            lo, hi = neighbour_run(k, cx, cy, cz, nx, ny, nz, cell_start)
            for j in range(lo, hi):
                d2 = (x[i] - x[j]) ** 2 + (y[i] - y[j]) ** 2 + (z[i] - z[j]) ** 2
                if j != i and d2 < r2:
                    c += 1
        counts[i] = c


def neighbour_pairs(points: np.ndarray, radius: float) -> set[tuple[int, int]]:
    """All pairs (i, j), i != j, closer than ``radius``, found through the voxel grid (for tests and tools)."""
    n = points.shape[0]
    x, y, z = (np.ascontiguousarray(points[:, a], np.float32) for a in range(3))
    cell_of, order = np.empty(n, np.int32), np.empty(n, np.int32)
    grid = build_grid(x, y, z, radius, cell_of, order)
    xs, ys, zs, cells = x[order], y[order], z[order], cell_of[order]
    r2 = np.float32(radius) ** 2
    pairs = set()
    nx, ny, nz = (int(d) for d in grid.dims)
    for i in range(n):
        cx, cy, cz = voxel_coords(int(cells[i]), nx, ny)
        for k in range(RUNS):
            lo, hi = neighbour_run(k, cx, cy, cz, nx, ny, nz, grid.cell_start)
            for j in range(lo, hi):
                d2 = (xs[i] - xs[j]) ** 2 + (ys[i] - ys[j]) ** 2 + (zs[i] - zs[j]) ** 2
                if j != i and d2 < r2:
                    pairs.add((int(order[i]), int(order[j])))
    return pairs


def neighbour_counts(points: np.ndarray, radius: float) -> np.ndarray:
    """Number of neighbours within ``radius`` of each point, in the input order, via the compiled grid kernel."""
    n = points.shape[0]
    x, y, z = (np.ascontiguousarray(points[:, a], np.float32) for a in range(3))
    cell_of, order = np.empty(n, np.int32), np.empty(n, np.int32)
    grid = build_grid(x, y, z, radius, cell_of, order)
    counts = np.empty(n, np.int64)
    nx, ny, nz = (int(d) for d in grid.dims)
    _count_grid(x[order], y[order], z[order], np.float32(radius), cell_of[order], nx, ny, nz, grid.cell_start,
                counts)
    out = np.empty(n, np.int64)
    out[order] = counts
    return out


def brute_force_pairs(points: np.ndarray, radius: float) -> set[tuple[int, int]]:
    """The reference: every pair tested, in the same float32 arithmetic as the grid kernels."""
    p = points.astype(np.float32)
    d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(axis=2)
    i, j = np.nonzero((d2 < np.float32(radius) ** 2) & ~np.eye(len(p), dtype=bool))
    return set(zip(i.tolist(), j.tolist()))
