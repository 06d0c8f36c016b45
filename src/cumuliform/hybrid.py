"""The hybrid simulation of a scene: density map, primitive, rising vapour, genealogy; then any step on its own.

``HybridSimulation.build`` runs everything random once (cheap); ``step(t)`` then evaluates one step from the
recorded genealogy as a ``CloudStep``, the value the volume, render and export stages take, so steps can be
computed in any order or in parallel.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cumuliform.atmosphere import VapourRecord, simulate
from cumuliform.cloudstep import CloudStep, StepBuffers
from cumuliform.mapping import CloudMapper, Genealogy, PrimitiveFrames, PrimitiveLibrary, build_genealogy
from cumuliform.primitive.cache import cached_primitive
from cumuliform.primitive.params import PrimitiveParams
from cumuliform.primitive.primitive_set import PrimitiveSet
from cumuliform.primitive.species import species_params
from cumuliform.scene import Scene

Phase = Callable[[str, int, int], None]
"""progress(phase, done, total) for the phases "primitive", "atmosphere" and "genealogy"."""

ATMOSPHERE_STREAM, MAPPING_STREAM = 1, 2
"""Independent random streams spawned from the scene's master seed."""


@dataclass
class HybridSimulation:
    scene: Scene
    density: np.ndarray
    primitives: tuple[PrimitiveSet, ...]
    """One per species of ``scene.mapping.species``, in its order."""
    record: VapourRecord
    genealogy: Genealogy
    mapper: CloudMapper
    timings_s: dict[str, float] = field(default_factory=dict)

    @classmethod
    def build(cls, scene: Scene, primitive: PrimitiveSet | None = None,
              progress: Phase | None = None) -> "HybridSimulation":
        """Run the cheap forward pass of ``scene``. ``primitive``: a primitive set to use instead of the scene's
        cached "figure2" one (its frame dt must equal the atmosphere's dt: the two clocks share it); the other
        species come from the cache (simulated on first use). The stages (``load_primitives``, ``raise_vapour``,
        ``map_copies``) can be run apart, e.g. to redo only what a change invalidates."""
        timings: dict[str, float] = {}
        started = time.perf_counter()
        density = scene.density_map()
        timings["density_map"] = time.perf_counter() - started
        started = time.perf_counter()
        primitives, library = load_primitives(scene, primitive, progress)
        timings["primitive"] = time.perf_counter() - started
        started = time.perf_counter()
        record = raise_vapour(scene, density)
        timings["atmosphere"] = time.perf_counter() - started
        started = time.perf_counter()
        genealogy = map_copies(scene, record, library, density, progress)
        timings["genealogy"] = time.perf_counter() - started
        return cls(scene, density, primitives, record, genealogy, CloudMapper(genealogy, record, library), timings)

    @property
    def steps(self) -> int:
        return self.scene.steps

    def step(self, t: int, buffers: StepBuffers | None = None) -> CloudStep:
        """Cloud particles at step t, with their fields on request; ``buffers`` (``step_buffers()``) are reused
        from step to step."""
        return self.mapper.step(t, buffers)

    def step_buffers(self) -> StepBuffers:
        return self.mapper.buffers()

    def max_particles(self) -> int:
        """Cloud particles of the busiest step."""
        return self.mapper.max_count()

    @property
    def nbytes(self) -> int:
        """What the simulation holds: vapour record, genealogy, the primitives' frames (memory-mapped)."""
        frames = sum(p.positions.nbytes + p.cloud_water.nbytes + p.temperature.nbytes for p in self.primitives)
        return int(self.record.nbytes + self.genealogy.nbytes + frames)

    def mapped_particle_spacing(self) -> float:
        """The typical distance between neighbouring cloud particles: the median over a species' copies of their
        primitive's spacing times their size R (copies scale their primitive by R), for the coarsest species (a
        grid finer than a species' particles would speckle its clouds)."""
        g = self.genealogy
        spacing = self.mapper.library.spacing(g.species) * g.size
        if not g.size.size:
            return float(self.mapper.library.spacing(np.zeros(1, np.int8))[0])
        return max(float(np.median(spacing[g.species == k])) for k in np.unique(g.species))

    def max_cloud_water(self) -> float:
        """The primitives' largest cloud water (kg/kg): the most a voxel may hold where copies overlap."""
        return max((float(np.nanmax(p.cloud_water[-1])) if p.cloud_water.size else 0.0) for p in self.primitives)

    def footprint(self) -> tuple[np.ndarray, np.ndarray]:
        """World (lo, hi) of the density map's ground, from the ground to the top of the primitives' last frames."""
        ny, nx = self.density.shape
        cell = self.scene.atmosphere.cell_size_m
        tops = [np.asarray(p.positions[-1, :, 2]) for p in self.primitives]
        top = max((float(np.nanmax(z)) for z in tops if np.isfinite(z).any()), default=1000.0)
        return np.array([0.0, 0.0, 0.0]), np.array([nx * cell, ny * cell, max(top, 1.0)])

    def vapour_particles(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n, 3) of all water-vapour particles at step t, and which of them have condensed."""
        positions = self.record.positions(t)
        condensed = (self.record.condensed_step >= 0) & (self.record.condensed_step <= t)
        return positions, condensed

    def step_counts(self) -> dict[str, np.ndarray]:
        """Per step 0..steps: condensation and vapour particles, cloud particles and copies per level, Lmax."""
        g = self.genealogy
        return {"condensation_particles": self.record.n_condensed, "vapour_particles": self.record.n_vapour,
                "cloud_particles_per_level": g.cloud_counts, "copies_per_level": g.copy_counts,
                "max_level": g.max_level_reached}


def load_primitives(scene: Scene, primitive: PrimitiveSet | None = None,
                    progress: Phase | None = None) -> tuple[tuple[PrimitiveSet, ...], PrimitiveLibrary]:
    """The primitive of every species of the scene (``primitive``: the "figure2" one, if given), from the cache, and
    the library the mapping plays them from."""
    primitives = tuple(primitive if name == "figure2" and primitive is not None else
                       cached_primitive(species_parameters(scene, name), _phase(progress, "primitive"))[0]
                       for name in scene.mapping.species)
    for name, each in zip(scene.mapping.species, primitives):
        if abs(each.frame_dt_s - scene.atmosphere.dt_s) > 1e-9:
            raise ValueError(f"the {name} primitive's frame dt ({each.frame_dt_s} s) differs from the "
                             f"atmosphere's dt_s ({scene.atmosphere.dt_s} s): the paper's two clocks share one dt")
    return primitives, PrimitiveLibrary([PrimitiveFrames.from_primitive(each) for each in primitives])


def raise_vapour(scene: Scene, density: np.ndarray) -> VapourRecord:
    """The vapour particles' rise (eq. 3-9) on the scene's own random stream."""
    seeds = np.random.SeedSequence(scene.seed)
    return simulate(scene.atmosphere, density, scene.steps,
                    np.random.SeedSequence(seeds.entropy, spawn_key=(ATMOSPHERE_STREAM,)), wind=scene.wind)


def map_copies(scene: Scene, record: VapourRecord, library: PrimitiveLibrary, density: np.ndarray,
               progress: Phase | None = None) -> Genealogy:
    """The genealogy of every copy (eq. 10-16) on the scene's own random stream."""
    seeds = np.random.SeedSequence(scene.seed)
    return build_genealogy(scene.mapping, record, library, density, scene.atmosphere.cell_size_m,
                           _phase(progress, "genealogy"),
                           seed=np.random.SeedSequence(seeds.entropy, spawn_key=(MAPPING_STREAM, scene.mapping.seed)))


def species_parameters(scene: Scene, name: str) -> PrimitiveParams:
    """The parameters of the primitive a scene's species ``name`` plays: the scene's own [primitive] for the paper's
    "figure2", else the species library's (with the scene's [primitive] seed)."""
    if name == "figure2":
        return scene.primitive
    return species_params(name, seed=scene.primitive.seed)


def _phase(progress: Phase | None, name: str) -> Callable[..., None] | None:
    if progress is None:
        return None
    return lambda done, total, *rest: progress(name, done, total)
