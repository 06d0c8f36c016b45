"""Where voxels are: the one grid type of cumuliform, at the bottom of the import graph.

A ``GridSpec`` is a box of cubic voxels in the world frame (metres, x y z with z up, the ground at z = 0). The
density splat, the renderers, the OpenVDB writer and the tests all place their arrays with it.

Conventions (every stage relies on them):

* Arrays are indexed ``[z, y, x]``: ``GridSpec.shape`` is ``(nz, ny, nx)``, but ``GridSpec.origin`` is a world
  point ``(x, y, z)``: the min corner of voxel ``[0, 0, 0]``.
* Voxel ``[k, j, i]`` is the cube ``origin + ([i, j, k], [i, j, k] + 1) * voxel_size``; its value belongs to its
  centre ``origin + ([i, j, k] + 0.5) * voxel_size``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["DEFAULT_MARGIN_VOXELS", "DEFAULT_MAX_VOXELS", "GridSpec"]

DEFAULT_MAX_VOXELS = 256 * 256 * 128
"""Voxel budget of ``GridSpec.from_bounds`` (8.4 M voxels, 34 MB of float32): what the renderer's measured
timings (DESIGN.md) were taken on."""

DEFAULT_MARGIN_VOXELS = 2
"""Empty voxels ``from_bounds`` keeps around the bounds on every side: a particle's trilinear footprint reaches
half a voxel beyond it, and a renderer's filter a little further."""

_AXES = {"x": 0, "y": 1, "z": 2}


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
