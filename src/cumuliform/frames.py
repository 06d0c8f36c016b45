"""One frame's work, the unit a run spreads over processes and machines: one step, one splat, one picture, files.

A ``FrameJob`` holds all that a frame needs (the simulation with its primitive, the animation's grid, the render
settings with the camera and lights built once, the chosen outputs); it is pickled once per worker, and ``write``
makes the chosen outputs' files of one step in a folder. For one frame the step's particles are evaluated once,
its weights splatted once and its picture rendered once, whatever the outputs (``FrameEvaluation``). It needs
nothing else from the process that planned the run, so any process can compute any frame in any order with the
same bytes: the splat's sums have no order (``cumuliform.volume``), the renderer's pixels do not depend on the
thread count, and the writers put no dates or random ids in their files.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numba
import numpy as np

from cumuliform.cloudstep import CloudStep, StepBuffers
from cumuliform.export.base import FrameSizes, Output
from cumuliform.grid import GridSpec
from cumuliform.hybrid import HybridSimulation
from cumuliform.render import tonemap
from cumuliform.render.registry import RENDERERS
from cumuliform.render.camera import Camera, CameraParams
from cumuliform.render.params import RenderParams
from cumuliform.render.sky_params import SceneLights
from cumuliform.render.points import draw_particles, transmittance_to_points
from cumuliform.volume import SplatWorkspace, animation_grid, sample_steps, splat_with_loss, weighted_mean

FRAME_FORMAT_VERSION = 5
"""Bumped when a change to simulation or rendering changes the pictures, so old frames are not reused."""

VAPOUR_COLOUR = np.array([0.62, 0.66, 0.74], np.float32)
CONDENSATION_COLOUR = np.array([1.0, 1.0, 1.0], np.float32)
"""Linear radiance of the drawn particles: vapour a light blue-grey under the white of sunlit cloud (radiance about
1), condensation particles as bright as it (the paper draws them "lighter white than the cloud particles")."""
VAPOUR_OPACITY = 0.8
VAPOUR_RADIUS_PX = 1.3
"""Disc radius at 960 pixels across, in proportion at other widths."""

DENSITY_GRIDS = 2
"""Grids of 4 bytes per voxel a frame holds: the weights' splat and the density capped from it."""


def simulation_grid(sim: HybridSimulation, steps: list[int], max_voxels: int) -> GridSpec:
    """The one grid of an animation of ``sim`` over ``steps`` (``volume.animation_grid`` on a few of them)."""
    buffers = sim.step_buffers()
    return animation_grid((sim.step(t, buffers) for t in sample_steps(steps)), sim.mapped_particle_spacing(),
                          sim.footprint(), max_voxels=max_voxels)


class FrameEvaluation:
    """One frame's shared work, each part done on first request: the density grid, the picture. Implements
    ``cumuliform.export.base.Frame`` for the outputs; ``timings`` says where the time went."""

    def __init__(self, job: FrameJob, cloud: CloudStep, threads: int, workspace: SplatWorkspace,
                 grids: tuple[np.ndarray, np.ndarray]) -> None:
        self.job = job
        self.cloud = cloud
        self.grid = job.grid
        self.scene_name = job.sim.scene.name
        self.run_id = job.run_id
        self.camera = job.camera(cloud.step)
        self.lights = job.lights(self.camera)
        self.render = job.params
        self.threads = threads
        self._workspace = workspace
        self._grids = grids
        self._splat: np.ndarray | None = None
        self._density: np.ndarray | None = None
        self._hdr: np.ndarray | None = None
        self.timings = {"splat": 0.0, "render": 0.0}

    def weight_splat(self) -> np.ndarray:
        if self._splat is None:
            started = time.perf_counter()
            self._splat = splat_with_loss(self.cloud.positions, self.cloud.weights, self.grid, self.threads,
                                          self._grids[0], self._workspace).density
            self.timings["splat"] += time.perf_counter() - started
        return self._splat

    def density(self) -> np.ndarray:
        if self._density is None:
            self._density = np.minimum(self.weight_splat(), np.float32(self.job.ceiling), out=self._grids[1])
        return self._density

    def mean(self, values: np.ndarray) -> np.ndarray:
        return weighted_mean(self.cloud.positions, self.cloud.weights, values, self.grid, self.threads,
                             self._workspace, total=self.weight_splat())

    def hdr(self) -> np.ndarray:
        if self._hdr is None:
            density = self.density()
            started = time.perf_counter()
            job = self.job
            self._hdr = RENDERERS[job.params.renderer].render(density, self.grid, self.camera, self.lights,
                                                              job.params, self.threads, self.cloud.step)
            if job.params.vapour:
                self._draw_vapour(self.camera, density)
            self.timings["render"] += time.perf_counter() - started
        return self._hdr

    def rgb8(self) -> np.ndarray:
        return tonemap(self.hdr(), self.job.params.exposure)

    def _draw_vapour(self, camera: Camera, density: np.ndarray) -> None:
        """The step's vapour particles (light) and condensation particles (brighter) over the picture."""
        positions, condensed = self.job.sim.vapour_particles(self.cloud.step)
        seen = transmittance_to_points(density, self.grid, camera.position, positions,
                                       self.job.params.settings().extinction_per_qc)
        radius = VAPOUR_RADIUS_PX * camera.width / 960.0
        for which, colour in ((~condensed, VAPOUR_COLOUR), (condensed, CONDENSATION_COLOUR)):
            draw_particles(self._hdr, camera, positions[which], colour, VAPOUR_OPACITY, radius, seen[which])


@dataclass
class FrameJob:
    sim: HybridSimulation
    grid: GridSpec
    params: RenderParams
    outputs: tuple[Output, ...]
    run_id: str
    """The run's fingerprint: with the step it names each OpenVDB file (its UUID), the same in every rerun."""
    ceiling: float
    """The most cloud water a voxel may hold (``HybridSimulation.max_cloud_water``)."""
    camera_params: CameraParams = field(default_factory=CameraParams)
    lights: SceneLights = field(init=False)
    """The lights for a camera (the scene's [sky] with the [render] sun; the sky's tables built once for a still
    camera)."""
    _still: Camera | None = field(default=None, init=False, repr=False)
    _buffers: StepBuffers | None = field(default=None, repr=False, compare=False)
    _workspace: SplatWorkspace | None = field(default=None, repr=False, compare=False)
    _grids: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        scene = self.sim.scene
        self.lights = SceneLights.of_scene(scene, self.params)
        if not self.camera_params.moves:  # built once: one camera for the whole animation
            self._still = self.camera_params.camera(self.grid, self.params.width, self.params.height)
            self.lights(self._still)

    def camera(self, step: int) -> Camera:
        """The camera of ``step`` (the same every step unless the [camera] table has a path)."""
        if self._still is not None:
            return self._still
        return self.camera_params.camera(self.grid, self.params.width, self.params.height, step)

    @classmethod
    def for_steps(cls, sim: HybridSimulation, steps: list[int], params: RenderParams, outputs: tuple[Output, ...],
                  run_id: str, camera: CameraParams | None = None) -> FrameJob:
        """The job of an animation of ``sim`` over ``steps``: its grid, and the cloud-water ceiling of its
        primitive; ``camera``: the scene's (default: the simulation's scene's)."""
        grid = simulation_grid(sim, steps, params.max_voxels)
        return cls(sim, grid, params, tuple(outputs), run_id, sim.max_cloud_water(),
                   camera if camera is not None else sim.scene.camera)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_buffers"] = state["_workspace"] = state["_grids"] = None  # per-process memory, made where it lands
        return state

    def output(self, name: str) -> Output:
        return next(o for o in self.outputs if o.name == name)

    def files(self, step: int, names: list[str]) -> list[str]:
        return [file for name in names for file in self.output(name).files(step)]

    def sizes(self) -> FrameSizes:
        return FrameSizes(self.sim.max_particles(), self.grid.n_voxels, self.params.width * self.params.height)

    def write(self, step: int, names: list[str], folder: Path) -> dict[str, float]:
        """Write the files of the outputs called ``names`` for ``step`` under ``folder`` (atomically); returns
        seconds spent on "splat", "render" and "exports". Uses ``numba.get_num_threads()`` threads."""
        threads = numba.get_num_threads()
        if self._buffers is None:  # reused frame after frame: no fresh pages to fault in per frame
            self._buffers = self.sim.step_buffers()
            self._grids = (np.empty(self.grid.shape, np.float32), np.empty(self.grid.shape, np.float32))
        if self._workspace is None or self._workspace.threads != threads:
            self._workspace = None  # release the old grids before allocating new ones
            self._workspace = SplatWorkspace(threads, self.grid.n_voxels)
        started = time.perf_counter()
        frame = FrameEvaluation(self, self.sim.step(step, self._buffers), threads, self._workspace, self._grids)
        for name in names:
            self.output(name).write(frame, folder)
        total = time.perf_counter() - started
        return {**frame.timings, "exports": total - sum(frame.timings.values())}
