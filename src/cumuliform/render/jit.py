"""The compilation of the functions that the renderer's kernels call once per ray, march sample or path vertex.

A call from one compiled function to another that takes arrays costs Numba's reference counting on them
(increments and decrements through its runtime, where its own pruning pass leaves them). The march's camera rays
paid about 400 ns each for it on fig5's frame at 1280 x 720 (a ray that misses the grid: 12 ns without the call);
the march toward the sun and the path tracer's flights pay it per sample and per vertex. ``njit_inlined``
compiles such a function to be inlined by LLVM into its callers (``forceinline``, a ``jit`` option of Numba's
reference from 0.62 on, the version pyproject.toml requires) and without that reference counting (``_nrt=False``,
which Numba offers for functions that create no arrays; it refuses to compile one that allocates). Every
function so compiled only reads arrays its caller holds and returns scalars, never an array. Measured in turn on
fig5's frame (docs/rendering.md section 8, best of 5, three rounds): the march 1.10-1.35 s -> 0.62-0.77 s, the
path tracer 0.83-0.86 s -> 0.69-0.71 s, the same images.
"""

from __future__ import annotations

from numba import njit

__all__ = ["njit_inlined"]

njit_inlined = njit(cache=True, fastmath=True, forceinline=True, _nrt=False)
"""Decorator: ``njit(cache=True, fastmath=True)``, inlined into its callers, without reference counting."""
