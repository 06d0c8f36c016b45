"""The renderers a run can use, by name: each turns a density grid, a camera and the lights into linear radiance.

``RENDERERS`` is the one place they are listed; ``[render] renderer`` and ``--renderer`` choose among them, and
the run's memory estimate takes each one's own need.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cumuliform.grid import GridSpec
from cumuliform.render.camera import Camera
from cumuliform.render.params import RenderParams
from cumuliform.render.renderer import MS_BYTES_PER_PATH
from cumuliform.render.sky_params import Lights

__all__ = ["RENDERERS", "Lights", "Renderer"]


@dataclass(frozen=True)
class Renderer:
    name: str
    render: Callable[[np.ndarray, GridSpec, Camera, Lights, RenderParams, int, int], np.ndarray]
    """render(density, grid, camera, lights, params, threads, seed) -> (height, width, 3) float32 radiance."""
    bytes_per_pixel: int
    """Scratch memory per pixel and per voxel (measured with tracemalloc for the builtin renderer: rays, linear
    and tone-mapped images; optical depths towards the sun and up, a reordered density; under the physical sky 24
    bytes a pixel more for the haze and sun tints; the multiple scattering's filter keeps its window's weights and
    sums on up to one cell a pixel: its plane's second regressor added 22 bytes a pixel at 320 x 180, whose cells
    are 2 x 2 pixels, and filtering the second order apart from the rest 6 more)."""
    bytes_per_voxel: int
    bytes_per_path: int
    """Per path of the builtin path tracer (``renderer.MS_BYTES_PER_PATH``; 0 where the renderer traces none)."""

    def memory(self, pixels: int, voxels: int, paths: int) -> int:
        return self.bytes_per_pixel * pixels + self.bytes_per_voxel * voxels + self.bytes_per_path * paths


def _builtin(density, grid, camera, lights, params, threads, seed) -> np.ndarray:
    from cumuliform.render.renderer import render

    sun, sky, ground = lights
    return render(density, grid, camera, sun, sky, ground, params.shading, params.settings(threads))


def _mitsuba(density, grid, camera, lights, params, threads, seed) -> np.ndarray:
    from cumuliform.render.mitsuba_reference import render_mitsuba

    sun, sky, ground = lights
    return render_mitsuba(density, grid, camera, sun, params.settings(threads), max_depth=params.mitsuba_max_depth,
                          spp=params.mitsuba_spp, seed=seed, sky=sky, ground=ground)


RENDERERS: dict[str, Renderer] = {
    "builtin": Renderer("builtin", _builtin, 220, 12, MS_BYTES_PER_PATH),
    # Mitsuba's own memory is its own; ours is the same scratch, less the path tracer's
    "mitsuba": Renderer("mitsuba", _mitsuba, 220, 12, 0),
}
