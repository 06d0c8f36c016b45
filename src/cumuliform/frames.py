"""One frame's work, the unit a run spreads over processes and machines: particles, splat, render, files.

A ``FrameJob`` holds all that a frame needs (the simulation with its primitive, the animation's grid, the render
settings, the export options); it is pickled once per worker, and ``write`` makes the chosen files of one step in
a folder. It needs nothing else from the process that planned the run, so any process can compute any frame in
any order with the same bytes: the splat's sums have no order (``cumuliform.volume``), the renderer's pixels do not
depend on the thread count, and the PNG, OpenVDB, PLY and npz writers put no dates or random ids in their files.
"""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numba
import numpy as np

from cumuliform.export import write_exr, write_png
from cumuliform.export.particles import particle_attributes, write_npz, write_ply
from cumuliform.export.vdb import write_vdb
from cumuliform.hybrid import HybridSimulation
from cumuliform.render import render, tonemap
from cumuliform.render.params import RenderParams
from cumuliform.volume import (FrameBuffers, GridSpec, frame_density, particle_weights, splat, weighted_mean)

FRAME_FORMAT_VERSION = 4
"""Bumped when a change to simulation or rendering changes the pictures, so old frames are not reused."""

FRAME_KINDS = ("png", "exr", "vdb", "ply", "npz")
"""Files a frame can have: the picture (PNG, and OpenEXR with --exr), OpenVDB density, PLY and npz particles."""

VDB_GRIDS = ("density", "level", "temperature")
"""Grids an OpenVDB export may hold: cloud water (kg/kg), and the cloud-water-weighted mean recursion level and
temperature (K) of each voxel."""


def frame_file(kind: str, step: int) -> str:
    """The file of ``kind`` for ``step``, relative to the output folder: frames/frame_00430.png|exr,
    exports/density_00430.vdb, exports/particles_00430.ply|npz."""
    if kind in ("png", "exr"):
        return f"frames/frame_{step:05d}.{kind}"
    if kind == "vdb":
        return f"exports/density_{step:05d}.vdb"
    if kind in ("ply", "npz"):
        return f"exports/particles_{step:05d}.{kind}"
    raise ValueError(f"unknown frame file kind {kind!r}: expected one of {', '.join(FRAME_KINDS)}")


@dataclass
class FrameJob:
    sim: HybridSimulation
    grid: GridSpec
    params: RenderParams
    ceiling: float
    """Cloud water ceiling of the density grid (``cloud_water_ceiling``)."""
    run_id: str
    """The run's fingerprint: with the step it names each OpenVDB file (its UUID), the same in every rerun."""
    half_vdb: bool = False
    vdb_grids: tuple[str, ...] = ("density",)
    _buffers: FrameBuffers | None = field(default=None, repr=False, compare=False)
    _density: np.ndarray | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        unknown = [g for g in self.vdb_grids if g not in VDB_GRIDS]
        if unknown or "density" not in self.vdb_grids:
            raise ValueError(f"vdb grids {list(self.vdb_grids)!r}: expected density plus any of "
                             f"{', '.join(VDB_GRIDS[1:])}")

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_buffers"] = state["_density"] = None  # per-process memory, made again where the job lands
        return state

    def options(self, kind: str) -> str:
        """The settings besides scene and [render] that change a file of ``kind`` (for the manifest)."""
        if kind == "vdb":
            return f"grids={','.join(self.vdb_grids)};half={self.half_vdb}"
        return ""

    def write(self, step: int, kinds: list[str], folder: Path) -> dict[str, float]:
        """Write the ``kinds`` of files of ``step`` under ``folder`` (at ``frame_file`` paths, atomically); returns
        seconds spent on "splat", "render" and "exports". Uses ``numba.get_num_threads()`` threads."""
        threads = numba.get_num_threads()
        if self._buffers is None:  # reused frame after frame: no fresh pages to fault in per frame
            self._buffers = FrameBuffers.for_simulation(self.sim)
            self._density = np.empty(self.grid.shape, np.float32)
        buffers, sim, params = self._buffers, self.sim, self.params
        timings = {"splat": 0.0, "render": 0.0, "exports": 0.0}
        density = None
        if {"png", "exr", "vdb"} & set(kinds):
            started = time.perf_counter()
            density = frame_density(sim, step, self.grid, threads, buffers, out=self._density,
                                    ceiling=self.ceiling).density
            timings["splat"] = time.perf_counter() - started
        if {"png", "exr"} & set(kinds):
            started = time.perf_counter()
            hdr = self._render(density, step, threads)
            timings["render"] = time.perf_counter() - started
            if "png" in kinds:
                write_png(folder / frame_file("png", step), tonemap(hdr, params.exposure))
            if "exr" in kinds:
                write_exr(folder / frame_file("exr", step), hdr)
        started = time.perf_counter()
        if "vdb" in kinds:
            write_vdb(folder / frame_file("vdb", step), self._vdb_grids(step, density, threads), transform=self.grid,
                      half=self.half_vdb, metadata={"scene": sim.scene.name, "step": int(step)},
                      file_uuid=uuid.uuid5(uuid.NAMESPACE_URL, f"cumuliform:{self.run_id}:{step}"))
        if "ply" in kinds or "npz" in kinds:
            frame = sim.cloud_particles(step, out=buffers.positions)
            attributes = particle_attributes(sim, frame, sim.mapper.cloud_water(frame, out=buffers.water))
            if "ply" in kinds:
                write_ply(folder / frame_file("ply", step), attributes,
                          comments=(f"cumuliform scene {sim.scene.name}, step {step}",))
            if "npz" in kinds:
                write_npz(folder / frame_file("npz", step), attributes)
        timings["exports"] = time.perf_counter() - started
        return timings

    def _render(self, density: np.ndarray, step: int, threads: int) -> np.ndarray:
        """Linear HDR RGB of one frame, by the builtin renderer or by Mitsuba 3 (path traced, seeded by the step)."""
        params = self.params
        camera = params.camera(self.grid)
        sun, sky, ground = params.lights()
        settings = params.settings(threads)
        if params.renderer == "mitsuba":
            from cumuliform.render.mitsuba_reference import render_mitsuba

            return render_mitsuba(density, self.grid, camera, sun, settings, max_depth=params.mitsuba_max_depth,
                                  spp=params.mitsuba_spp, seed=step, sky=sky, ground=ground)
        return render(density, self.grid, camera, sun, sky, ground, params.shading, settings)

    def _vdb_grids(self, step: int, density: np.ndarray, threads: int) -> dict[str, np.ndarray]:
        grids = {"density": density}
        if len(self.vdb_grids) > 1:
            sim, grid = self.sim, self.grid
            frame = sim.cloud_particles(step, out=self._buffers.positions)
            weights = particle_weights(sim, frame)
            total = splat(frame.positions, weights, grid, threads)  # the weights' splat, shared by the extra grids
            if "level" in self.vdb_grids:
                grids["level"] = weighted_mean(frame.positions, weights, frame.level.astype(np.float32), grid,
                                               threads, total=total)
            if "temperature" in self.vdb_grids:
                grids["temperature"] = weighted_mean(frame.positions, weights, sim.mapper.temperature(frame), grid,
                                                     threads, total=total)
        return grids
