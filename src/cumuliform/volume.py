"""From particles to a density grid: the stage between the hybrid simulation and the pictures.

A ``GridSpec`` says where the voxels are; ``splat`` deposits particle weights onto it by trilinear (cloud-in-cell)
weighting; ``particle_weights`` says how much cloud water each particle stands for, so that the splatted density is
the cloud-water mixing ratio (kg/kg) averaged over each voxel; ``animation_grid`` picks one grid for a whole
animation, so the picture does not jump from frame to frame; ``frame_density`` does all of it for one step.

Conventions (the renderer and the exporters rely on them):

* World coordinates are metres, (x, y, z) with z up and the ground at z = 0, as in ``CloudFrame.positions``.
* Arrays are indexed ``[z, y, x]``: ``GridSpec.shape`` is ``(nz, ny, nx)``, but ``GridSpec.origin`` is a world
  point ``(x, y, z)``: the min corner of voxel ``[0, 0, 0]``.
* Voxel ``[k, j, i]`` is the cube ``origin + ([i, j, k], [i, j, k] + 1) * voxel_size``; its value belongs to its
  centre ``origin + ([i, j, k] + 0.5) * voxel_size``.

Public API::

    grid = GridSpec.from_bounds(lo, hi)                     # voxel size chosen to fit DEFAULT_MAX_VOXELS
    grid = animation_grid(sim, range(sim.steps + 1))        # fixed bounds for an animation
    result = frame_density(sim, step, grid, threads=2)      # SplatResult(density, deposited, lost)
    density = splat(positions, weights, grid, threads=2)    # float32 (nz, ny, nx), weight per m^3

Kernel facts from docs (DESIGN.md, "Kernels"): one private grid per thread and a parallel reduction, because a
parallel splat without synchronisation loses updates (Numba has no CPU atomic add); the thread count is an
argument of the cached kernels, because ``numba.get_num_threads()`` inside a ``cache=True`` function disables the
cache. The private grids add 64-bit fixed-point integers, not floats: integer sums do not depend on their order,
so a frame has the same bytes on any machine, with any number of threads or private grids (a frame rendered by
a Dask worker equals the serial run's, and a run resumed elsewhere matches the frames it kept).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numba
import numpy as np
from numba import njit, prange

from cumuliform.mapping import CloudFrame
from cumuliform.primitive.params import PrimitiveParams

if TYPE_CHECKING:  # the simulation is only read here; importing it for real would tie volume to its build chain
    from cumuliform.hybrid import HybridSimulation

__all__ = [
    "DEFAULT_MARGIN_VOXELS", "DEFAULT_MAX_VOXELS", "FrameBuffers", "GridSpec", "SplatResult", "animation_grid",
    "SplatWorkspace", "frame_density", "particle_volumes", "particle_weights", "sample_steps", "splat",
    "splat_with_loss",
]

DEFAULT_MAX_VOXELS = 256 * 256 * 128
"""Voxel budget of ``GridSpec.from_bounds`` (8.4 M voxels, 34 MB of float32): what the renderer's measured
timings (DESIGN.md) were taken on."""

DEFAULT_MARGIN_VOXELS = 2
"""Empty voxels ``from_bounds`` keeps around the bounds on every side: a particle's trilinear footprint reaches
half a voxel beyond it, and a renderer's filter a little further."""

ANIMATION_SAMPLES = 8
"""Steps ``animation_grid`` evaluates (the last one always among them)."""

ANIMATION_PAD = 0.02
"""Extra room ``animation_grid`` adds on every side, as a fraction of the largest horizontal/vertical extent,
for particles of steps it did not sample."""

_AXES = {"x": 0, "y": 1, "z": 2}


# --- the grid ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class GridSpec:
    """A box of cubic voxels in world space.

    origin:     (3,) float64, world (x, y, z) of the min corner, metres.
    voxel_size: edge of a voxel, metres.
    shape:      (nz, ny, nx): array order, so ``density[k, j, i]`` is the voxel at x index i, y index j, z index k.
    """

    origin: np.ndarray
    voxel_size: float
    shape: tuple[int, int, int]

    def __post_init__(self) -> None:
        origin = np.array(self.origin, dtype=np.float64).reshape(-1)
        if origin.shape != (3,) or not np.isfinite(origin).all():
            raise ValueError(f"grid origin {self.origin!r} is invalid: expected three finite numbers (x, y, z)")
        origin.setflags(write=False)  # frozen means frozen: nobody moves a shared grid under another's feet
        object.__setattr__(self, "origin", origin)
        size = float(self.voxel_size)
        if not (math.isfinite(size) and size > 0):
            raise ValueError(f"grid voxel_size {self.voxel_size!r} is invalid: expected a finite number > 0 metres")
        object.__setattr__(self, "voxel_size", size)
        shape = tuple(int(n) for n in self.shape)
        if len(shape) != 3 or min(shape) < 1 or any(n != s for n, s in zip(shape, self.shape)):
            raise ValueError(f"grid shape {self.shape!r} is invalid: expected (nz, ny, nx), three integers >= 1")
        object.__setattr__(self, "shape", shape)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GridSpec):
            return NotImplemented
        return (self.shape == other.shape and self.voxel_size == other.voxel_size
                and bool(np.array_equal(self.origin, other.origin)))

    def __hash__(self) -> int:
        return hash((tuple(self.origin.tolist()), self.voxel_size, self.shape))

    def __repr__(self) -> str:
        x, y, z = self.origin.tolist()
        return f"GridSpec(origin=({x:g}, {y:g}, {z:g}), voxel_size={self.voxel_size:g}, shape={self.shape})"

    @property
    def n_voxels(self) -> int:
        nz, ny, nx = self.shape
        return nz * ny * nx

    @property
    def voxel_volume(self) -> float:
        """m^3 of one voxel: the splat divides deposited weight by it."""
        return self.voxel_size ** 3

    @property
    def counts_xyz(self) -> np.ndarray:
        """(nx, ny, nz): voxels along the world axes, to go with ``origin``."""
        return np.array(self.shape[::-1], dtype=np.int64)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi): world (x, y, z) of the min and max corners of the box, metres."""
        return self.origin.copy(), self.origin + self.counts_xyz * self.voxel_size

    def voxel_centres(self, axis: str | int) -> np.ndarray:
        """World coordinates (metres, float64) of the voxel centres along ``axis``: "x", "y", "z" or the world
        axis number 0, 1, 2 (x, y, z, as in ``origin``; not the array axis)."""
        a = _AXES[axis] if isinstance(axis, str) else int(axis)
        if a not in (0, 1, 2):
            raise ValueError(f"axis {axis!r} is invalid: expected 'x', 'y', 'z' or 0, 1, 2")
        return self.origin[a] + (np.arange(self.counts_xyz[a]) + 0.5) * self.voxel_size

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Which (n, 3) world points lie in the box (half-open: lo <= p < hi)."""
        lo, hi = self.bounds()
        p = np.asarray(points, np.float64).reshape(-1, 3)
        return np.all((p >= lo) & (p < hi), axis=1)

    @classmethod
    def from_bounds(cls, lo: Sequence[float] | np.ndarray, hi: Sequence[float] | np.ndarray,
                    voxel_size: float | None = None, max_voxels: int = DEFAULT_MAX_VOXELS,
                    margin_voxels: int = DEFAULT_MARGIN_VOXELS) -> "GridSpec":
        """The grid around the world box [lo, hi] (x, y, z, metres) with ``margin_voxels`` empty voxels beyond it
        on every side, centred on the box.

        ``voxel_size`` None: the smallest voxel (to 1e-6 relative) whose grid has at most ``max_voxels`` voxels,
        so the budget is used almost fully whatever the box's proportions. Given: that size, and a ValueError if
        the grid would exceed the budget (a budget is a promise about memory and render time).
        """
        lo = np.asarray(lo, np.float64).reshape(-1)
        hi = np.asarray(hi, np.float64).reshape(-1)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError(f"bounds {lo!r}, {hi!r} are invalid: expected two finite points (x, y, z)")
        if (hi < lo).any():
            raise ValueError(f"bounds are invalid: hi {hi.tolist()} is below lo {lo.tolist()} on some axis")
        margin = int(margin_voxels)
        if margin < 0:
            raise ValueError(f"margin_voxels = {margin_voxels!r} is invalid: expected an integer >= 0")
        if voxel_size is not None and not (math.isfinite(voxel_size) and voxel_size > 0):
            raise ValueError(f"voxel_size = {voxel_size!r} is invalid: expected a finite number > 0 metres")
        extent = hi - lo

        def counts(size: float) -> np.ndarray:
            # at least one voxel for a flat or empty box; + 2 margins
            return np.maximum(np.ceil(extent / size - 1e-9), 1).astype(np.int64) + 2 * margin

        smallest = (1 + 2 * margin) ** 3
        if max_voxels < smallest:
            raise ValueError(f"max_voxels = {max_voxels} is too small: a grid with a margin of {margin} voxels "
                             f"needs at least {smallest}")
        if voxel_size is None:
            voxel_size = _smallest_fitting(float(extent.max()), lambda size: _product(counts(size)) <= max_voxels)
        n = counts(float(voxel_size))
        if _product(n) > max_voxels:
            raise ValueError(f"voxel_size = {voxel_size} m gives {_product(n):,} voxels "
                             f"{tuple(n[::-1].tolist())}, over the budget of {max_voxels:,}")
        origin = (lo + hi) / 2 - n * float(voxel_size) / 2
        return cls(origin, float(voxel_size), (int(n[2]), int(n[1]), int(n[0])))


def _product(counts: np.ndarray) -> int:
    """Voxels of a grid, in Python integers (tiny trial voxels would overflow int64)."""
    return math.prod(int(n) for n in counts)


def _smallest_fitting(largest: float, fits: Callable[[float], bool]) -> float:
    """Smallest voxel size (to 1e-6 relative) that ``fits`` the budget, for a box whose longest side is
    ``largest``: a bisection, since the voxel count only falls as the voxel grows (a closed form misses by the
    ceil() of each axis and the margins)."""
    if largest <= 0:
        return 1.0  # a point: any size contains it; one metre is as good as any
    low = largest * 1e-9  # a billion voxels along one side: over any budget
    high = largest  # one voxel per side plus the margins: fits (the caller checked the budget allows that)
    while high / low - 1 > 1e-6:
        middle = math.sqrt(low * high)
        if fits(middle):
            high = middle
        else:
            low = middle
    return high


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

    positions: (n, 3) world x, y, z in metres (cast to float32, like ``CloudFrame.positions``).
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


# --- what a particle weighs -------------------------------------------------------------------------------------


def _spacing_m(sim: HybridSimulation) -> float:
    """The primitive's particle spacing: from its stored parameters, else the default it was built with."""
    return float(sim.primitive.params.get("spacing_m", PrimitiveParams().spacing_m))


def particle_volumes(sim: HybridSimulation, frame: CloudFrame) -> np.ndarray:
    """(k,) float64: the volume of air (m^3) each particle of each copy of ``frame`` stands for: R^3 spacing^3.

    A primitive particle stands for spacing^3 of air (the SPH lattice it was emitted on); a copy scaled by R is
    the same cloud R times smaller in every direction, so its particles stand for R^3 as much.
    """
    spacing = _spacing_m(sim)
    size = frame.genealogy.size[frame.copies].astype(np.float64)
    return (size * spacing) ** 3


def particle_weights(sim: HybridSimulation, frame: CloudFrame, water: np.ndarray | None = None,
                     out: np.ndarray | None = None) -> np.ndarray:
    """Each particle's weight for the density grid: cloud water (kg/kg) x the volume it stands for (m^3).

    weight = q_c R^3 spacing^3, in kg/kg m^3, float32. Splatted and divided by the voxel volume this gives the
    cloud-water mixing ratio (kg/kg) averaged over each voxel: the particles of a copy fill space at one per
    (R spacing)^3, so in a voxel filled with particles of water q the weights sum to q times the voxel's volume.
    (A mixing ratio, not a mass density: multiply by the air density, about 1 kg/m^3 at cloud base and 0.6 at
    6 km, for kg/m^3; renderers take extinction per unit of it.)

    water: the frame's cloud water (``sim.mapper.cloud_water(frame)``), computed if None.
    out:   an optional float32 buffer of at least len(frame.positions) values for the result; it may be
           ``water`` itself (scaled in place, so a whole animation allocates nothing per particle).
    """
    total = len(frame.positions)
    if water is None:
        water = sim.mapper.cloud_water(frame)
    water = np.asarray(water)
    if water.dtype != np.float32 or water.ndim != 1 or water.size != total:
        raise ValueError(f"water must be a float32 array of the frame's {total} particles")
    if out is None:
        out = np.empty(total, np.float32)
    elif out.dtype != np.float32 or out.ndim != 1 or out.size < total:
        raise ValueError(f"out must be a flat float32 buffer of at least {total} values")
    out = out[:total]
    _scale_runs(water, frame.offsets, particle_volumes(sim, frame), out)
    return out


@njit(cache=True, parallel=True)
def _scale_runs(values, offsets, factors, out):
    """out[offsets[c]:offsets[c + 1]] = values[...] * factors[c]: one factor per copy, without repeating it per
    particle (``out`` may be ``values``)."""
    for c in prange(factors.shape[0]):
        f = factors[c]
        for i in range(offsets[c], offsets[c + 1]):
            out[i] = np.float32(values[i] * f)


# --- frames and animations --------------------------------------------------------------------------------------


@dataclass
class FrameBuffers:
    """Reusable memory for evaluating frame after frame: flat float32 buffers for one frame's positions (3 per
    particle) and water/weights (1 per particle), sized for the busiest step, and the splat's private grids
    (made on first use): an animation then allocates nothing per particle and touches warm grid memory."""

    positions: np.ndarray
    water: np.ndarray
    workspace: SplatWorkspace | None = None

    @classmethod
    def for_simulation(cls, sim: HybridSimulation) -> "FrameBuffers":
        n = sim.mapper.max_count()
        return cls(np.empty(3 * n, np.float32), np.empty(n, np.float32))

    def workspace_for(self, threads: int, n_voxels: int) -> SplatWorkspace:
        """The private grids for this thread count and grid size, replacing held ones that do not fit."""
        held = self.workspace
        if held is None or held.threads != threads or held.n_voxels != n_voxels:
            self.workspace = None  # release the old grids before allocating new ones
            self.workspace = SplatWorkspace(threads, n_voxels)
        return self.workspace


def _frame_weights(sim: HybridSimulation, step: int,
                   buffers: FrameBuffers | None) -> tuple[CloudFrame, np.ndarray]:
    """The cloud particles of ``step`` and their weights (written over the water buffer when one is given)."""
    frame = sim.mapper.cloud_particles(step, out=None if buffers is None else buffers.positions)
    water = sim.mapper.cloud_water(frame, out=None if buffers is None else buffers.water)
    return frame, particle_weights(sim, frame, water, out=water)


def frame_density(sim: HybridSimulation, step: int, grid: GridSpec, threads: int | None = None,
                  buffers: FrameBuffers | None = None, out: np.ndarray | None = None,
                  ceiling: float | None = None) -> SplatResult:
    """The cloud-water mixing ratio (kg/kg, voxel averages) of ``step`` on ``grid``, with the weight lost outside it.

    ``result.density`` is float32 (nz, ny, nx); ``result.deposited + result.lost`` is the step's total weight
    (kg/kg m^3, see ``particle_weights``). ``buffers``: reuse a ``FrameBuffers`` across steps. ``out``: a float32
    grid to overwrite instead of a new one. ``ceiling``: clip the density there (``cloud_water_ceiling``); the
    deposited and lost totals are those of the splat, before clipping.
    """
    threads = numba.get_num_threads() if threads is None else int(threads)
    frame, weights = _frame_weights(sim, step, buffers)
    workspace = None if buffers is None else buffers.workspace_for(threads, grid.n_voxels)
    result = splat_with_loss(frame.positions, weights, grid, threads, out, workspace)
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


def animation_grid(sim: HybridSimulation, steps: Sequence[int] | None = None,
                   max_voxels: int = DEFAULT_MAX_VOXELS, samples: int = ANIMATION_SAMPLES,
                   margin_voxels: int = DEFAULT_MARGIN_VOXELS) -> GridSpec:
    """One grid for every frame of an animation over ``steps`` (None: 0..sim.steps), so the picture does not
    jump or change resolution from frame to frame.

    The box: the cloudy particles (weight > 0) of ``samples`` evenly spread steps, the last always among them,
    from the ground (z = 0) up, grown by ``ANIMATION_PAD`` of its largest side on every side but the ground, then
    ``from_bounds`` (``margin_voxels`` more voxels). Sampling keeps this cheap (one frame each, not hundreds):
    copies are never removed, their particles only get born and they keep their size, so the clouds of the last
    steps are the widest; earlier samples and the padding cover sources that wander. No cloud in any sample
    (e.g. steps before the first condensation): the density map's footprint, up to the primitive's top.
    """
    chosen = sample_steps(range(sim.steps + 1) if steps is None else steps, samples)
    most = max(sim.mapper.count(step) for step in chosen)
    buffers = FrameBuffers(np.empty(3 * most, np.float32), np.empty(most, np.float32))
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for step in chosen:
        frame, weights = _frame_weights(sim, step, buffers)
        cloudy = frame.positions[weights > 0]
        if len(cloudy):
            lo = np.minimum(lo, cloudy.min(axis=0))
            hi = np.maximum(hi, cloudy.max(axis=0))
    if not np.isfinite(lo).all():
        lo, hi = _fallback_box(sim)
    lo[2] = min(lo[2], 0.0)
    pad = ANIMATION_PAD * float((hi - lo).max())
    lo, hi = lo - pad * np.array([1, 1, 0]), hi + pad
    grid = GridSpec.from_bounds(lo, hi, max_voxels=max_voxels, margin_voxels=margin_voxels)
    finest = mapped_particle_spacing(sim)
    if grid.voxel_size < finest:
        # Voxels finer than the mapped particles' spacing turn each particle into a spike (a speckled cloud):
        # the particles carry no detail below their spacing, so the grid need not either.
        grid = GridSpec.from_bounds(lo, hi, voxel_size=finest, max_voxels=max_voxels, margin_voxels=margin_voxels)
    return grid


def mapped_particle_spacing(sim: HybridSimulation) -> float:
    """The typical distance between neighbouring cloud particles: the primitive's spacing times the median copy
    size R (copies scale the primitive by R)."""
    sizes = sim.genealogy.size
    return _spacing_m(sim) * (float(np.median(sizes)) if sizes.size else 1.0)


def cloud_water_ceiling(sim: HybridSimulation) -> float:
    """The most cloud water (kg/kg) a voxel may hold: the primitive's largest. Overlapping copies add their water,
    and where many overlap the sum would reach tens of g/kg, more condensate than any parcel's ascent makes."""
    water = sim.primitive.cloud_water
    return float(np.nanmax(water[-1])) if water.size else 0.0


def _fallback_box(sim: HybridSimulation) -> tuple[np.ndarray, np.ndarray]:
    """The density map's ground footprint, from the ground to the top of the primitive's last frame."""
    ny, nx = sim.density.shape
    cell = sim.scene.atmosphere.cell_size_m
    last = np.asarray(sim.primitive.positions[-1, :, 2])
    top = float(np.nanmax(last)) if np.isfinite(last).any() else 1000.0
    return np.array([0.0, 0.0, 0.0]), np.array([nx * cell, ny * cell, max(top, 1.0)])
