"""Volume rendering of cloud-water grids (SPEC section 5; paper section 6.3): cameras, lights, two shadings.

Public API::

    from cumuliform.render import Camera, Sun, Sky, Ground, RenderSettings, render, tonemap

    camera = Camera.view(grid, "side", width=1280, height=720, density=density)   # or "above", "below"
    hdr = render(density, grid, camera, Sun(), Sky(), Ground())                    # float32 (720, 1280, 3)
    png = tonemap(hdr, exposure=1.0)                                               # uint8 sRGB

``density`` is the (nz, ny, nx) cloud-water mixing ratio in kg/kg on a regular grid with cubic voxels (``grid``:
``cumuliform.grid.GridSpec``), world z up, ground at z = 0.
The model, its parameters and its validation against Mitsuba 3 are in docs/rendering.md.
"""

from cumuliform.render.camera import VIEWS, Camera, content_bounds
from cumuliform.render.lights import Ground, Sky, Sun, sun_direction
from cumuliform.render.phase import henyey_greenstein, isotropic, two_lobe_hg
from cumuliform.render.renderer import (
    EXTINCTION_PER_QC, SHADINGS, RenderSettings, grid_frame, render, sun_optical_depth,
)
from cumuliform.render.tonemap import tonemap, tonemap_float

__all__ = [
    "Camera", "VIEWS", "content_bounds", "Sun", "Sky", "Ground", "sun_direction", "RenderSettings", "render",
    "sun_optical_depth", "grid_frame", "SHADINGS", "EXTINCTION_PER_QC", "tonemap", "tonemap_float",
    "henyey_greenstein", "two_lobe_hg", "isotropic",
]
