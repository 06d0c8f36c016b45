"""Run the primitive's physical simulation: emit warm moist air at a ground source and let it rise as a cumulus.

The driver owns the particle buffers (allocated once, at the final particle count) and calls the compiled
passes of ``sph`` in DFSPH order; it records every frame into a ``PrimitiveSet``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import sph
from .neighbours import build_grid
from .params import PrimitiveParams
from .primitive_set import PrimitiveSet

Progress = Callable[[int, int, int], None]
"""progress(frames_done, frames_total, particles_now)."""

SOLVER_VERSION = 1
"""Bumped whenever a change to the solver changes its output, so cached primitive sets are rebuilt."""
REST_DENSITY = 1.0
FACTOR_LIMIT = 4.0
"""Cap on the DFSPH factor, in units of a full lattice neighbourhood's factor (see sph.density_and_factor)."""
_PERSISTENT = ("x", "y", "z", "vx", "vy", "vz", "temperature", "vapour", "cloud")


@dataclass
class _Particles:
    """Structure-of-arrays buffers at full capacity; the first ``n`` entries are live."""

    n: int
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    vz: np.ndarray
    temperature: np.ndarray
    vapour: np.ndarray
    cloud: np.ndarray
    ident: np.ndarray  # int32: the particle's number in birth order
    # scratch, rewritten every step
    density: np.ndarray
    factor: np.ndarray
    stiffness: np.ndarray
    ax: np.ndarray
    ay: np.ndarray
    az: np.ndarray
    dtemp: np.ndarray
    dvapour: np.ndarray
    dcloud: np.ndarray
    cell_of: np.ndarray
    order: np.ndarray  # the voxel sort's permutation: shares dcloud's memory, free at the start of a step

    @classmethod
    def allocate(cls, capacity: int) -> "_Particles":
        """80 bytes per particle in all, within the paper's 88 (11 doubles) for a solver with more state."""
        floats = {name: np.zeros(capacity, np.float32) for name in (
            *_PERSISTENT, "density", "factor", "stiffness", "ax", "ay", "az", "dtemp", "dvapour", "dcloud")}
        ints = {name: np.zeros(capacity, np.int32) for name in ("ident", "cell_of")}
        return cls(n=0, **floats, **ints, order=floats["dcloud"].view(np.int32))

    def bytes_per_particle(self) -> int:
        """Bytes of buffer memory per particle of capacity (views of another buffer count once)."""
        return sum(a.itemsize for a in vars(self).values() if isinstance(a, np.ndarray) and a.base is None)

    def live(self, name: str) -> np.ndarray:
        return getattr(self, name)[: self.n]


def disk_lattice(radius: float, spacing: float) -> np.ndarray:
    """Horizontal offsets (k, 2) of one emitted layer: a square lattice of the particle spacing inside a disk."""
    r = radius / spacing
    m = int(math.floor(r))
    i, j = np.meshgrid(np.arange(-m, m + 1), np.arange(-m, m + 1), indexing="ij")
    inside = i * i + j * j <= r * r + 1e-9
    return np.stack([i[inside], j[inside]], axis=1).astype(np.float64) * spacing


def disk_lattice_size(radius: float, spacing: float) -> int:
    """len(disk_lattice(radius, spacing)), counted without building arrays (the schedule asks thousands of times)."""
    r2 = (radius / spacing) ** 2 + 1e-9
    m = int(math.floor(math.sqrt(r2)))
    return sum(2 * int(math.floor(math.sqrt(r2 - i * i))) + 1 for i in range(-m, m + 1))


@dataclass(frozen=True)
class SourceLayer:
    time_s: float
    radius_m: float
    count: int
    speed_m_s: float


def emission_schedule(params: PrimitiveParams) -> list[SourceLayer]:
    """Layers emitted by the source for ``source_duration_s`` (default: all but the last frame), through a disk
    whose radius grows linearly from ``source_radius_start_m`` to ``source_radius_m`` (the cloud's root widens
    as it matures).

    Layers leave one particle spacing apart at one inflow speed, found by bisection so that the last layer is
    emitted by the end of the emission; that layer is cut so the final frame holds exactly ``params.particles``.
    """
    span = params.source_duration_s or (params.frames - 1) * params.frame_dt_s

    def layers_at(speed: float) -> list[SourceLayer]:
        interval = params.spacing_m / speed
        layers, total, k = [], 0, 0
        while total < params.particles and k * interval <= span + 1e-9:
            fraction = k * interval / span
            radius = params.source_radius_start_m + (params.source_radius_m - params.source_radius_start_m) * fraction
            size = disk_lattice_size(radius, params.spacing_m)
            layers.append(SourceLayer(k * interval, radius, min(size, params.particles - total), speed))
            total += size
            k += 1
        return layers if total >= params.particles else []

    slow, fast = 1e-3, params.spacing_m * params.particles / span  # one particle per layer: surely enough
    for _ in range(60):
        middle = 0.5 * (slow + fast)
        if layers_at(middle):
            fast = middle
        else:
            slow = middle
    return layers_at(fast)


def _lattice_distances(spacing: float, h: float) -> np.ndarray:
    m = int(math.ceil(h / spacing))
    g = np.arange(-m, m + 1) * spacing
    return np.sqrt(g[:, None, None] ** 2 + g[None, :, None] ** 2 + g[None, None, :] ** 2).ravel()


def lattice_mass(spacing: float, h: float) -> float:
    """Particle mass giving rest density 1 inside a cubic lattice of the particle spacing."""
    return REST_DENSITY / sum(sph.kernel(float(d), h) for d in _lattice_distances(spacing, h))


def lattice_factor(spacing: float, h: float, mass: float) -> float:
    """The DFSPH factor alpha of a particle inside a full cubic lattice (its sum of gradients vanishes)."""
    squares = sum((mass * sph.kernel_gradient_factor(float(d), h) * d) ** 2 for d in _lattice_distances(spacing, h))
    return REST_DENSITY / squares


class PrimitiveSimulation:
    """The DFSPH simulation of one growing cumulus; ``run()`` returns its PrimitiveSet."""

    def __init__(self, params: PrimitiveParams, emit: bool = True):
        """``emit=False`` starts with no source, for experiments that ``place`` particles themselves."""
        self.params = params
        self.h = 2.0 * params.spacing_m
        self.mass = lattice_mass(params.spacing_m, self.h)
        self.factor_limit = FACTOR_LIMIT * lattice_factor(params.spacing_m, self.h, self.mass)
        self.knot_heights, self.knot_temperatures = params.sounding.knots()
        self.knot_humidities = params.sounding.humidity_knots()
        self.rng = np.random.default_rng(params.seed)
        self.schedule = emission_schedule(params) if emit else []
        self.particles = _Particles.allocate(params.particles)
        self.next_layer = 0
        self.time = 0.0
        self.vmax = self.schedule[0].speed_m_s if emit else 0.0
        self.steps = 0
        self.particle_steps = 0
        self.neighbour_passes = 0  # particle loops over neighbours, summed over steps (cost model for benchmarks)
        self.max_voxels = 0
        self.iterations = {"divergence": 0, "density": 0}
        self.compression = {"sum_of_means": 0.0, "worst_mean": 0.0, "worst": 0.0}  # over steps, see below

    # -- environment -------------------------------------------------------------------------------------
    def environment(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Environment temperature and vapour mixing ratio at heights z (for sources, tests and plots)."""
        return self.params.sounding.environment(z)

    # -- emission ----------------------------------------------------------------------------------------
    def _emit_due(self) -> None:
        p = self.params
        t_src, q_src = p.source_air()
        while self.next_layer < len(self.schedule) and self.schedule[self.next_layer].time_s <= self.time + 1e-6:
            layer = self.schedule[self.next_layer]
            parts = self.particles
            offsets = disk_lattice(layer.radius_m, p.spacing_m)
            if layer.count < len(offsets):
                offsets = offsets[self.rng.choice(len(offsets), layer.count, replace=False)]
            k = layer.count
            jitter = self.rng.uniform(-0.05, 0.05, (k, 3)) * p.spacing_m
            # A layer due inside the last step starts where it would have got to by now.
            z0 = p.source_height_m + layer.speed_m_s * (self.time - layer.time_s)
            sl = slice(parts.n, parts.n + k)
            parts.x[sl] = offsets[:, 0] + jitter[:, 0]
            parts.y[sl] = offsets[:, 1] + jitter[:, 1]
            parts.z[sl] = z0 + jitter[:, 2]
            parts.vx[sl] = 0.0
            parts.vy[sl] = 0.0
            parts.vz[sl] = layer.speed_m_s
            parts.temperature[sl] = t_src + self.rng.normal(0.0, p.source_noise_K, k)
            if p.source_core_excess_K:
                rim = np.hypot(offsets[:, 0], offsets[:, 1]) / layer.radius_m
                parts.temperature[sl] += p.source_core_excess_K * np.clip(1.0 - rim ** 2, 0.0, 1.0)
            parts.vapour[sl] = q_src
            parts.cloud[sl] = 0.0
            parts.ident[sl] = np.arange(parts.n, parts.n + k)
            parts.n += k
            self.next_layer += 1

    def place(self, positions: np.ndarray, temperature: np.ndarray, vapour: np.ndarray,
              velocities: np.ndarray | None = None) -> None:
        """Add particles by hand (a bubble, a block at rest); cloud water starts at zero."""
        P = self.particles
        k = len(positions)
        if P.n + k > len(P.x):
            raise ValueError(f"placing {k} particles exceeds the capacity of {len(P.x)} (params.particles)")
        sl = slice(P.n, P.n + k)
        P.x[sl], P.y[sl], P.z[sl] = positions[:, 0], positions[:, 1], positions[:, 2]
        v = np.zeros((k, 3)) if velocities is None else velocities
        P.vx[sl], P.vy[sl], P.vz[sl] = v[:, 0], v[:, 1], v[:, 2]
        P.temperature[sl] = temperature
        P.vapour[sl] = vapour
        P.cloud[sl] = 0.0
        P.ident[sl] = np.arange(P.n, P.n + k)
        P.n += k
        self.vmax = max(self.vmax, float(np.abs(v).max(initial=0.0)))

    # -- one solver step ---------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        p, P = self.params, self.particles
        n = P.n
        grid = build_grid(P.live("x"), P.live("y"), P.live("z"), self.h, P.live("cell_of"), P.live("order"))
        order = P.live("order")
        scratch = P.live("stiffness")  # free until the density pass; reused bitwise for the int32 ids
        for name in _PERSISTENT:
            sph.permute(P.live(name), order, scratch)
        sph.permute(P.live("ident"), order, scratch.view(np.int32))
        sph.permute(P.live("cell_of"), order, scratch.view(np.int32))
        nx, ny, nz = (int(d) for d in grid.dims)
        self.max_voxels = max(self.max_voxels, nx * ny * nz)
        self.neighbour_passes += 2  # density (with the first divergence check) and non-pressure passes
        pos = (P.live("x"), P.live("y"), P.live("z"))
        vel = (P.live("vx"), P.live("vy"), P.live("vz"))
        nb = (P.live("cell_of"), nx, ny, nz, grid.cell_start)
        density, factor, stiffness = P.live("density"), P.live("factor"), P.live("stiffness")
        first = sph.density_and_factor(*pos, *vel, *nb, self.mass, self.h, dt, REST_DENSITY, self.factor_limit,
                                       density, factor, stiffness)
        self._record_density_error(density)
        self.iterations["divergence"] += self._solve(pos, vel, nb, dt, True, p.max_divergence_error, first)
        thermo = (P.live("temperature"), P.live("vapour"), P.live("cloud"))
        rates = tuple(P.live(name) for name in ("ax", "ay", "az", "dtemp", "dvapour", "dcloud"))
        s = p.sounding
        sph.non_pressure_rates(*pos, *vel, *thermo, *nb, self.mass, self.h, REST_DENSITY, density,
                               p.viscosity_m2_s, p.thermal_diffusivity_m2_s, p.entrainment_per_s,
                               p.surface_drag_per_s, self.knot_heights, self.knot_temperatures,
                               self.knot_humidities, s.surface_pressure_Pa, s.scale_height_m, *rates)
        sph.integrate_rates(*vel, *thermo, *rates, dt)
        self.iterations["density"] += self._solve(pos, vel, nb, dt, False, p.max_density_error)
        self.vmax = sph.advance(*pos, *vel, *thermo, dt, 0.5 * p.spacing_m, s.surface_pressure_Pa, s.scale_height_m)
        self.steps += 1
        self.particle_steps += n

    def _solve(self, pos, vel, nb, dt: float, divergence: bool, tolerance: float,
               first: tuple[float, float] | None = None) -> int:
        """Iterate a DFSPH pressure solve until the predicted relative compression is below ``tolerance`` on
        average and below ``max_density_error_peak`` at every particle.

        The peak bound matters for a cloud: most particles sit at the free surface with nothing to correct,
        so a mean-only criterion (SPlisHSPlasH's, made for liquids under gravity) lets a few particles where
        the updraft meets the cap compress by 30 % and then kicks them out at tens of m/s.
        ``first``: the errors of a stiffness pass already done (fused into the density pass).
        """
        P = self.particles
        density, factor, stiffness = P.live("density"), P.live("factor"), P.live("stiffness")
        for iteration in range(self.params.max_iterations):
            if iteration == 0 and first is not None:
                total, worst = first
            else:
                total, worst = sph.pressure_stiffness(*pos, *vel, *nb, self.mass, self.h, dt, REST_DENSITY, density,
                                                      factor, divergence, stiffness)
                self.neighbour_passes += 1
            if total / (P.n * REST_DENSITY) <= tolerance and worst <= self.params.max_density_error_peak:
                return iteration
            sph.apply_pressure(*pos, *vel, *nb, self.mass, self.h, dt, density, stiffness)
            self.neighbour_passes += 1
        return self.params.max_iterations

    def _record_density_error(self, density: np.ndarray) -> None:
        """Compression actually reached after the last move: (rho - rho0) / rho0, mean and max over particles."""
        mean, worst = sph.compression(density, REST_DENSITY)
        c = self.compression
        c["sum_of_means"] += mean
        c["worst_mean"] = max(c["worst_mean"], mean)
        c["worst"] = max(c["worst"], worst)

    def _next_dt(self, until: float) -> float:
        """CFL step, shortened so the steps to the next frame are equal: a sliver of a step left before a frame
        boundary would make DFSPH correct old compression within microseconds, i.e. at enormous speed."""
        p = self.params
        dt = min(p.cfl * p.spacing_m / max(self.vmax, 1e-6), p.max_dt_s)
        remaining = until - self.time
        return remaining / math.ceil(remaining / dt - 1e-9)

    def advance_to(self, until: float) -> None:
        """Step (CFL-limited, equal substeps) until simulated time ``until``, emitting layers as they fall due."""
        self._emit_due()
        while until - self.time > 1e-6:
            dt = self._next_dt(until)
            if self.particles.n:
                self.step(dt)
            self.time += dt
            self._emit_due()

    # -- the whole run -----------------------------------------------------------------------------------
    def run(self, progress: Progress | None = None) -> PrimitiveSet:
        p = self.params
        F, N = p.frames, p.particles
        positions = np.full((F, N, 3), np.nan, np.float32)
        cloud_water = np.full((F, N), np.nan, np.float32)
        temperature = np.full((F, N), np.nan, np.float32)
        birth = np.zeros(N, np.int32)
        recorded = 0
        started = time.perf_counter()
        for frame in range(F):
            self.advance_to(frame * p.frame_dt_s)
            P = self.particles
            sph.record_frame(P.live("ident"), P.live("x"), P.live("y"), P.live("z"), P.live("cloud"),
                             P.live("temperature"), positions[frame], cloud_water[frame], temperature[frame])
            birth[recorded:P.n] = frame
            recorded = P.n
            if progress is not None:
                progress(frame + 1, F, P.n)
        wall = time.perf_counter() - started
        stats = {
            "solver": "DFSPH",
            "steps": self.steps,
            "wall_s": wall,
            "particle_steps": self.particle_steps,
            "neighbour_passes": self.neighbour_passes,
            "max_voxels": self.max_voxels,
            "divergence_iterations": self.iterations["divergence"],
            "density_iterations": self.iterations["density"],
            "density_error_mean": self.compression["sum_of_means"] / max(self.steps, 1),
            "density_error_mean_worst_step": self.compression["worst_mean"],
            "density_error_max": self.compression["worst"],
            "source_speed_m_s": self.schedule[0].speed_m_s if self.schedule else 0.0,
            "particle_mass": self.mass,
            "support_radius_m": self.h,
        }
        return PrimitiveSet(positions=positions, cloud_water=cloud_water, temperature=temperature,
                            birth_frame=birth, frame_dt_s=p.frame_dt_s, params=p.to_dict(), stats=stats)


def simulate_primitive(params: PrimitiveParams | None = None, progress: Progress | None = None) -> PrimitiveSet:
    """Build a primitive set from its parameters (the defaults give the paper's Figure 2 primitive)."""
    return PrimitiveSimulation(params or PrimitiveParams()).run(progress)
