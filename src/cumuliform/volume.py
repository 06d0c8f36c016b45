"""From particles to a density grid: the stage between the simulation's ``CloudStep`` and the pictures and files.

``splat`` deposits particle weights onto a ``GridSpec`` (``cumuliform.grid``) by trilinear (cloud-in-cell)
weighting; a step's weights (``CloudStep.weights``) make the splatted density the cloud-water mixing ratio (kg/kg)
averaged over each voxel; ``animation_grid`` picks one grid for a whole animation, so the picture does not jump
from frame to frame; ``step_density`` does the splat for one step.

Public API::

    grid = animation_grid(steps, finest_voxel_m=50.0, fallback=(lo, hi))   # fixed bounds for an animation
    result = step_density(step, grid, threads=2)                            # SplatResult(density, deposited, lost)
    density = splat(positions, weights, grid, threads=2)                     # float32 (nz, ny, nx), weight per m^3

Kernel facts from docs (DESIGN.md, "Kernels"): one private grid per thread and a parallel reduction, because a
parallel splat without synchronisation loses updates (Numba has no CPU atomic add); the thread count is an
argument of the cached kernels, because ``numba.get_num_threads()`` inside a ``cache=True`` function disables the
cache. The private grids add 64-bit fixed-point integers, not floats: integer sums do not depend on their order,
so a frame has the same bytes on any machine, with any number of threads or private grids (a frame rendered by
a Dask worker equals the serial run's, and a run resumed elsewhere matches the frames it kept).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import NamedTuple

import numba
import numpy as np
from numba import njit, prange

from cumuliform.cloudstep import CloudStep
from cumuliform.grid import DEFAULT_MARGIN_VOXELS, DEFAULT_MAX_VOXELS, GridSpec

__all__ = [
    "SPLAT_GRID_BYTES", "SplatResult", "SplatWorkspace", "animation_grid", "sample_steps", "splat",
    "splat_bytes", "splat_with_loss", "step_density", "weighted_mean",
]

ANIMATION_SAMPLES = 8
"""Steps ``animation_grid`` evaluates (the last one always among them)."""

ANIMATION_PAD = 0.02
"""Extra room ``animation_grid`` adds on every side, as a fraction of the largest horizontal/vertical extent,
for particles of steps it did not sample."""


# --- the splat --------------------------------------------------------------------------------------------------


class SplatResult(NamedTuple):
    """A splatted grid and where the weight went: ``deposited + lost == sum(weights)`` (float64 sums).

    density:   float32 (nz, ny, nx): deposited weight per cubic metre (weight units / m^3).
    deposited: total weight that landed in the grid, ``== density.sum(dtype=float64) * voxel_volume`` up to the
               float32 rounding of the grid.
    lost:      total weight outside the grid (particles outside, and the outside parts of particles at the edge).
    """

    density: np.ndarray
    deposited: float
    lost: float


SPLAT_GRID_BYTES = 8
"""Bytes per voxel of each private grid (int64 fixed point)."""

FIXED_POINT_BITS = 61
"""Every splat scales its weights by a power of two that brings their absolute sum under 2**61: no voxel's int64
sum can overflow, and the quantum is 2**-61 of the frame's total weight (float32 keeps 2**-24 of a voxel)."""


class SplatWorkspace:
    """The private grids of ``threads`` threads for grids of ``n_voxels`` voxels, kept zero between splats (the
    reduction zeroes what it has read), so that a sequence of frames touches warm memory instead of asking the
    system for fresh zeroed pages every time (measured: the first touch of fresh grids cost as much as the splat
    itself). Holds ``threads x n_voxels x SPLAT_GRID_BYTES`` bytes; not for use by two splats at once."""

    def __init__(self, threads: int, n_voxels: int) -> None:
        self.grids = np.zeros((int(threads), int(n_voxels)), np.int64)

    @property
    def threads(self) -> int:
        return int(self.grids.shape[0])

    @property
    def n_voxels(self) -> int:
        return int(self.grids.shape[1])


def splat_with_loss(positions: np.ndarray, weights: np.ndarray, grid: GridSpec, threads: int | None = None,
                    out: np.ndarray | None = None, workspace: SplatWorkspace | None = None) -> SplatResult:
    """Trilinear (cloud-in-cell) deposition of particle weights onto the voxel centres of ``grid``.

    Each particle gives its weight to its 8 surrounding voxel centres in proportion to (1 - |dx|) (1 - |dy|)
    (1 - |dz|), distances in voxels: as if it were a cube of one voxel, each voxel receiving the part of the cube
    it overlaps. A particle exactly at a voxel centre deposits all of its weight there. The parts of that cube
    outside the grid are lost: a particle whose cube lies more than half a voxel inside every face deposits
    everything, one whose cube straddles a face deposits only onto the corners inside, one whose cube misses the
    grid (or with a non-finite coordinate) deposits nothing. ``lost`` reports those parts, so callers (and tests)
    can check conservation; ``GridSpec.from_bounds``'s margin keeps it at zero for the particles it was given.

    positions: (n, 3) world x, y, z in metres (cast to float32, like ``CloudStep.positions``).
    weights:   (n,) the quantity to deposit (cast to float32).
    threads:   private grids and parallel chunks; None: the workspace's count, else ``numba.get_num_threads()``.
               The density does not depend on it, nor on how many threads Numba runs, bytewise: each deposit is
               rounded to a fixed-point integer (``FIXED_POINT_BITS``) and integer sums have no order.
    out:       an optional float32 array of grid.shape (or grid.n_voxels) to write the density into (fully
               overwritten; it need not be zero).
    workspace: optional reusable private grids (``SplatWorkspace(threads, grid.n_voxels)``); without one they are
               allocated for this call (``threads`` grids of 8 bytes per voxel, besides the output).
    The arithmetic of each particle is float64; grids accumulate int64; the two totals are float64 (their last
    bits depend on ``threads``).
    """
    positions = np.ascontiguousarray(positions, dtype=np.float32)
    weights = np.ascontiguousarray(weights, dtype=np.float32).reshape(-1)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must have shape (n, 3), not {positions.shape}")
    if weights.shape[0] != positions.shape[0]:
        raise ValueError(f"weights has {weights.shape[0]} values for {positions.shape[0]} positions")
    scale = _fixed_point_scale(weights)
    if threads is None:
        threads = workspace.threads if workspace is not None else numba.get_num_threads()
    threads = int(threads)
    if threads < 1:
        raise ValueError(f"threads = {threads} is invalid: expected an integer >= 1")
    if workspace is None:
        workspace = SplatWorkspace(threads, grid.n_voxels)
    elif workspace.threads != threads or workspace.n_voxels != grid.n_voxels:
        raise ValueError(f"the workspace holds {workspace.threads} grids of {workspace.n_voxels} voxels, not "
                         f"{threads} of {grid.n_voxels}")
    if out is None:
        out = np.empty(grid.shape, np.float32)
    elif out.dtype != np.float32 or out.size != grid.n_voxels or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous float32 array of {grid.n_voxels} values (shape {grid.shape})")
    nz, ny, nx = grid.shape
    deposited = np.zeros(threads, np.float64)
    lost = np.zeros(threads, np.float64)
    ox, oy, oz = grid.origin.tolist()
    _splat_private(positions, weights, scale, ox, oy, oz, 1.0 / grid.voxel_size, nx, ny, nz, workspace.grids,
                   deposited, lost)
    _reduce_private(workspace.grids, 1.0 / (scale * grid.voxel_volume), out.reshape(-1))
    return SplatResult(out.reshape(grid.shape), float(deposited.sum()), float(lost.sum()))


def splat(positions: np.ndarray, weights: np.ndarray, grid: GridSpec, threads: int | None = None,
          out: np.ndarray | None = None, workspace: SplatWorkspace | None = None) -> np.ndarray:
    """The density of ``splat_with_loss``: float32 (nz, ny, nx), weight per cubic metre."""
    return splat_with_loss(positions, weights, grid, threads, out, workspace).density


def weighted_mean(positions: np.ndarray, weights: np.ndarray, values: np.ndarray, grid: GridSpec,
                  threads: int | None = None, workspace: SplatWorkspace | None = None,
                  total: np.ndarray | None = None) -> np.ndarray:
    """Per voxel, the weight-averaged value of the particles splatted there, 0 where no weight fell: e.g. the
    mean recursion level or temperature of a voxel's cloud, for extra grids beside the density. ``total``: the
    splat of ``weights`` when the caller already has it (several means of one frame share it)."""
    if total is None:
        total = splat(positions, weights, grid, threads, workspace=workspace)
    product = splat(positions, (weights * values).astype(np.float32), grid, threads, workspace=workspace)
    return np.divide(product, total, out=np.zeros_like(total), where=total > 0)


def _fixed_point_scale(weights: np.ndarray) -> float:
    """The power of two that maps the weights to fixed point: their absolute sum times it is below
    2**FIXED_POINT_BITS (so also every voxel's sum, plus at most half a unit of rounding per deposit)."""
    total = _absolute_sum(weights)
    if not math.isfinite(total):
        raise ValueError("weights must be finite numbers")
    return math.ldexp(1.0, FIXED_POINT_BITS - math.frexp(total)[1]) if total > 0 else 1.0


@njit(cache=True)
def _absolute_sum(values):
    """float64 sum of |values|, in order: no temporary array (a frame's weights are 4 bytes per particle), and the
    same total on every machine (a parallel sum would depend on the thread count)."""
    total = 0.0
    for v in values:
        total += abs(np.float64(v))
    return total


@njit(cache=True, inline="always")
def _fixed(value):
    return np.int64(math.floor(value + 0.5))


@njit(cache=True, parallel=True)
def _splat_private(positions, weights, scale, ox, oy, oz, inv_size, nx, ny, nz, grids, deposited, lost):
    """Chunk t of the particles -> the flat int64 grid ``grids[t]`` (weights times ``scale``, rounded): no two
    threads ever write one grid, so no update is lost. Adds the weights deposited and lost by chunk t to
    ``deposited[t]`` and ``lost[t]``. Not fastmath:
    reassociating the coordinate arithmetic would move particles that sit exactly on a voxel centre or face off
    it (and the result away from the NumPy reference); the kernel is bound by memory, not arithmetic."""
    threads = grids.shape[0]
    n = positions.shape[0]
    chunk = (n + threads - 1) // threads
    for t in prange(threads):
        grid = grids[t]
        kept = 0.0
        gone = 0.0
        for p in range(t * chunk, min(n, (t + 1) * chunk)):
            w = np.float64(weights[p])
            # position in voxel units relative to the first voxel centre
            ux = (np.float64(positions[p, 0]) - ox) * inv_size - 0.5
            uy = (np.float64(positions[p, 1]) - oy) * inv_size - 0.5
            uz = (np.float64(positions[p, 2]) - oz) * inv_size - 0.5
            # the cube overlaps the grid iff -1 < u < n on every axis; written so that NaN fails
            if not (ux > -1.0 and ux < nx and uy > -1.0 and uy < ny and uz > -1.0 and uz < nz):
                gone += w
                continue
            fx = math.floor(ux)
            fy = math.floor(uy)
            fz = math.floor(uz)
            ix = int(fx)
            iy = int(fy)
            iz = int(fz)
            tx = ux - fx
            ty = uy - fy
            tz = uz - fz
            # per-axis weights of the lower and upper corner, 0 where the corner is outside (its index is then
            # clamped to a real voxel that receives + 0.0, which changes nothing: no branches in the 8 adds)
            x0 = 1.0 - tx if ix >= 0 else 0.0
            x1 = tx if ix + 1 < nx else 0.0
            y0 = 1.0 - ty if iy >= 0 else 0.0
            y1 = ty if iy + 1 < ny else 0.0
            z0 = 1.0 - tz if iz >= 0 else 0.0
            z1 = tz if iz + 1 < nz else 0.0
            ia = max(ix, 0)
            ib = min(ix + 1, nx - 1)
            ja = max(iy, 0) * nx
            jb = min(iy + 1, ny - 1) * nx
            ka = max(iz, 0) * nx * ny
            kb = min(iz + 1, nz - 1) * nx * ny
            wz0 = w * scale * z0
            wz1 = w * scale * z1
            grid[ka + ja + ia] += _fixed(wz0 * y0 * x0)
            grid[ka + ja + ib] += _fixed(wz0 * y0 * x1)
            grid[ka + jb + ia] += _fixed(wz0 * y1 * x0)
            grid[ka + jb + ib] += _fixed(wz0 * y1 * x1)
            grid[kb + ja + ia] += _fixed(wz1 * y0 * x0)
            grid[kb + ja + ib] += _fixed(wz1 * y0 * x1)
            grid[kb + jb + ia] += _fixed(wz1 * y1 * x0)
            grid[kb + jb + ib] += _fixed(wz1 * y1 * x1)
            inside = w * (x0 + x1) * (y0 + y1) * (z0 + z1)
            kept += inside
            gone += w - inside
        deposited[t] += kept
        lost[t] += gone


_REDUCE_BLOCK = 1 << 14
"""Voxels per block of the reduction: long runs to stream, and enough blocks to share among threads."""


@njit(cache=True, parallel=True)
def _reduce_private(grids, scale, out):
    """out = float32(sum of the private grids * scale), zeroing the grids for the next splat; in parallel over
    blocks of voxels. ``scale`` is float64: 1 / (fixed-point scale x voxel volume)."""
    threads, n = grids.shape
    block = min(_REDUCE_BLOCK, max(1, (n + threads - 1) // threads))
    for b in prange((n + block - 1) // block):
        start = b * block
        stop = min(n, start + block)
        for i in range(start, stop):
            total = grids[0, i]
            grids[0, i] = 0
            for g in range(1, threads):
                total += grids[g, i]
                grids[g, i] = 0
            out[i] = np.float32(np.float64(total) * scale)


# --- frames and animations --------------------------------------------------------------------------------------


def step_density(step: CloudStep, grid: GridSpec, threads: int | None = None,
                 workspace: SplatWorkspace | None = None, out: np.ndarray | None = None,
                 ceiling: float | None = None) -> SplatResult:
    """The cloud-water mixing ratio (kg/kg, voxel averages) of ``step`` on ``grid``, with the weight lost outside it.

    ``result.density`` is float32 (nz, ny, nx); ``result.deposited + result.lost`` is the step's total weight
    (kg/kg m^3, ``CloudStep.weights``). ``workspace``: private grids reused across steps. ``out``: a float32 grid to
    overwrite instead of a new one. ``ceiling``: clip the density there (overlapping copies add their water, and
    where many overlap the sum would exceed what any ascent condenses); the totals are those before clipping.
    """
    result = splat_with_loss(step.positions, step.weights, grid, threads, out, workspace)
    if ceiling is not None:
        np.minimum(result.density, np.float32(ceiling), out=result.density)
    return result


def sample_steps(steps: Sequence[int], samples: int = ANIMATION_SAMPLES) -> list[int]:
    """Up to ``samples`` of ``steps``, evenly spread, sorted, always including the last (largest) one."""
    if samples < 1:
        raise ValueError(f"samples = {samples} is invalid: expected an integer >= 1")
    unique = np.unique(np.asarray(list(steps), np.int64))
    if unique.size == 0:
        raise ValueError("no steps to sample")
    if unique.size <= samples:
        return unique.tolist()
    picks = np.round(np.linspace(unique.size - 1, 0, samples)).astype(np.int64)  # from the last one back
    return unique[np.unique(picks)].tolist()


def animation_grid(steps: Iterable[CloudStep], finest_voxel_m: float, fallback: tuple[np.ndarray, np.ndarray],
                   max_voxels: int = DEFAULT_MAX_VOXELS, margin_voxels: int = DEFAULT_MARGIN_VOXELS) -> GridSpec:
    """One grid for every frame of an animation, so the picture does not jump or change resolution.

    ``steps``: a few steps of the animation (``sample_steps``), the last among them; each is used before the next
    is drawn, so they may share buffers. The box: their cloudy particles (weight > 0), from the ground (z = 0) up,
    grown by ``ANIMATION_PAD`` of its largest side on every side but the ground, then ``from_bounds``
    (``margin_voxels`` more voxels). Copies are never removed, their particles only get born and they keep their
    size, so the clouds of the last steps are the widest; earlier samples and the padding cover sources that
    wander. No cloud in any of them (e.g. steps before the first condensation): the ``fallback`` box (lo, hi).
    ``finest_voxel_m``: the mapped particles' spacing; voxels finer than it would turn each particle into a spike
    (a speckled cloud): the particles carry no detail below their spacing, so the grid need not either.
    """
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for step in steps:
        _grow_to_cloudy(step.positions, step.weights, lo, hi)
    if not np.isfinite(lo).all():
        lo, hi = (np.array(corner, np.float64) for corner in fallback)
    lo[2] = min(lo[2], 0.0)
    pad = ANIMATION_PAD * float((hi - lo).max())
    lo, hi = lo - pad * np.array([1, 1, 0]), hi + pad
    grid = GridSpec.from_bounds(lo, hi, max_voxels=max_voxels, margin_voxels=margin_voxels)
    if grid.voxel_size < finest_voxel_m:
        grid = GridSpec.from_bounds(lo, hi, voxel_size=finest_voxel_m, max_voxels=max_voxels,
                                    margin_voxels=margin_voxels)
    return grid


@njit(cache=True)
def _grow_to_cloudy(positions, weights, lo, hi):
    """Widen the box (lo, hi) to the particles of weight > 0, in one pass without a masked copy (the preview
    finds the box again after every mapping change)."""
    for i in range(weights.shape[0]):
        if weights[i] > 0:
            for axis in range(3):
                v = positions[i, axis]
                lo[axis] = min(lo[axis], v)
                hi[axis] = max(hi[axis], v)


def splat_bytes(voxels: int, threads: int) -> int:
    """Memory of one frame's splat: the private grids of ``threads`` threads."""
    return SPLAT_GRID_BYTES * voxels * threads
