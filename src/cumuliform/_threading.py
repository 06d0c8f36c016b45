"""Which of Numba's threading layers cumuliform's parallel kernels run on, chosen on purpose.

Left to itself, Numba takes TBB wherever a ``libtbb12`` is installed (Debian's ``blender`` and ``python3-openvdb``
packages bring one). Kernels launched from threads other than the main one (Dask worker threads, the preview's
server) then leave TBB spinning in ``tbb::finalize`` at interpreter exit, for minutes (Numba issue 10556).
cumuliform takes the ``workqueue`` layer instead: it ships with every Numba wheel, needs no system library, exits
at once, and ran fig5's splat and render within 5-8 % of ``omp`` here (benchmarks/RESULTS.md). It does not
allow two threads to run parallel kernels at the same moment, so every caller that may run on several threads
takes ``KERNEL_LOCK`` first. A user who sets ``NUMBA_THREADING_LAYER`` keeps their choice.
"""

from __future__ import annotations

import os
import threading

import numba

THREADING_LAYER = "workqueue"
"""The layer cumuliform asks Numba for (unless ``NUMBA_THREADING_LAYER`` is set)."""

KERNEL_LOCK = threading.Lock()
"""Held while a thread runs parallel kernels: the workqueue layer runs one parallel region per process at a time."""


def choose_threading_layer() -> str:
    """Ask Numba for ``THREADING_LAYER`` unless the user chose one; returns the layer asked for."""
    chosen = os.environ.get("NUMBA_THREADING_LAYER", "").strip()
    if chosen:
        return chosen
    numba.config.THREADING_LAYER = THREADING_LAYER
    return THREADING_LAYER
