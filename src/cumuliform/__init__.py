"""cumuliform: large-scale animations of growing cumulus clouds by recursive mapping of a cloud primitive.

Public API (more stages arrive with the hybrid simulation):

    from cumuliform import PrimitiveParams, default_primitive, simulate_primitive, read_primitive
    primitive = default_primitive()            # paper Figure 2: 16,401 particles, 154 frames, cached
    positions = primitive.frame_positions(80)  # (Nf(80), 3) float32, metres, z up
"""

__version__ = "0.1.0"

from cumuliform._threading import THREADING_LAYER, choose_threading_layer

choose_threading_layer()  # before any kernel runs: Numba fixes its layer at the first parallel launch

from cumuliform.primitive.cache import cached_primitive
from cumuliform.primitive.fileformat import PrimitiveFileError, read_primitive, write_primitive
from cumuliform.primitive.params import PrimitiveParams, Sounding
from cumuliform.primitive.primitive_set import PrimitiveSet
from cumuliform.primitive.simulate import simulate_primitive


def default_primitive() -> PrimitiveSet:
    """The default primitive set (paper Figure 2), built on first use and cached in the user's cache directory."""
    return cached_primitive()[0]


__all__ = [
    "THREADING_LAYER", "PrimitiveFileError", "PrimitiveParams", "PrimitiveSet", "Sounding", "cached_primitive", "default_primitive",
    "read_primitive", "simulate_primitive", "write_primitive",
]
