"""Recursive mapping of the primitive set (SPEC section 4, paper section 5.2): genealogy (12)-(16), frames (10)-(11).

One cheap forward pass (``build_genealogy``) decides everything random: for every copy of the primitive its
level, its source (a condensation particle for level 1, a particle of a parent copy for level L >= 2), its start
step t0, speed A and size R. After that the cloud particles of any step are a pure function of the genealogy,
the primitive set and the vapour record (``CloudMapper.cloud_particles``): steps can be evaluated in any order,
alone, or in other processes, with the same bytes.

Clocks: t counts hybrid-simulation steps; s = A (t - t0) is the primitive's frame (the two share dt). A copy at
fractional s interpolates linearly between the primitive's frames floor(s) and floor(s) + 1 and has the
Nf(floor(s)) particles born by then; past the primitive's last frame it holds that frame (the cloud stays, and
keeps moving with its source).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numba import njit, prange

from cumuliform.atmosphere import VapourRecord
from cumuliform.cloudstep import CloudStep, StepBuffers
from cumuliform.declare import Declared, key, rule
from cumuliform.primitive.params import PrimitiveParams
from cumuliform.primitive.primitive_set import CLOUDY, PrimitiveSet
from cumuliform.primitive.species import species_names
from cumuliform.wind import WindProfile

MAX_SIZE_SCALE = 100.0
"""Largest R0: a copy over the densest cell is at most 100 times the primitive (a 100 km cloud)."""

MAX_SPEED_SCALE = 1000.0
"""Largest A0: a copy plays the primitive at most 1001 times as fast (it is then full-grown in one step)."""

MAX_WINDOW_STEPS = 1_000_000
"""Longest selection window or level delay, in steps (a scene has at most 100,000 steps)."""


SPECIES_NAMES = Literal[("figure2", *species_names())]  # type: ignore[valid-type]
"""The primitives a scene may name: the paper's Figure 2 primitive, and the library of cumuliform.primitive.species."""


@dataclass(frozen=True)
class MappingParams(Declared, table="mapping"):
    """Every constant of equations (10)-(16) and the selection windows.

    Lists indexed by level (``selection_ratio``, ``window_steps``) give level 1 first; when a list is shorter than
    ``max_level`` its last value holds for the remaining levels.
    """

    max_level: int = key(4, "Scene limit of Lmax: the deepest recursion level (the paper uses 4 or 5).", low=1,
                         high=16)
    selection_ratio: tuple[float, ...] = key((0.3,), "M[L] in [0, 1] for L = 1, 2, ... (eq. 13).", low=0.0,
                                             high=1.0, min_items=1, noun="ratios")
    first_window_steps: int = key(100, "te[1] - ts[1]: how long level-1 sources are selected after the first "
                                       "condensation.", unit="steps", low=0, high=MAX_WINDOW_STEPS,
                                  noun="a whole number of steps")
    level_delay_steps: int = key(50, "chi: ts[L] = ts[L-1] + chi dt for L >= 2.", unit="steps", low=0,
                                 high=MAX_WINDOW_STEPS, noun="a whole number of steps")
    window_steps: tuple[int, ...] = key((60,), 'te[L] - ts[L] for L = 2, 3, ... (the paper\'s "te = ts + 60 dt"; '
                                               "figure 8 uses 40..60).", unit="steps", low=0,
                                        high=MAX_WINDOW_STEPS, min_items=1, noun="whole numbers of steps")
    size_scale: float = key(1.5, "R0 of eq. (16): a copy above a cell of density f is scaled by R = R0 f (0 would "
                                 "shrink every copy to a point; 100 makes 100 km clouds).",
                            low=0.0, high=MAX_SIZE_SCALE, low_open=True)
    speed_scale: float = key(2.0, "A0 of eq. (16): a copy above a cell of density f plays the primitive "
                                  "A = 1 + A0 f times as fast.", low=0.0, high=MAX_SPEED_SCALE)
    min_size: float = key(0.1, "Smallest R of a copy that is made: a selected source whose R falls below it is "
                               "counted but makes no copy (at 0.1 the default primitive's cloud is 90 m wide and "
                               "250 m deep, about one voxel of a field's grid).", low=0.0, high=MAX_SIZE_SCALE)
    species: tuple[Literal[SPECIES_NAMES], ...] = key(  # type: ignore[valid-type]
        ("figure2",), 'The cloud species the copies play: one name, or several, picked per copy by the map value under '
                      'its source (denser air, deeper clouds; see species_thresholds). "figure2" is the paper\'s '
                      "primitive (its [primitive] particles, frames and seed); the others are "
                      "`cumuliform primitive --species NAME`.", min_items=1)
    species_thresholds: tuple[float, ...] = key((), "With several species: the map values at which the next one "
                                                    "takes over, ascending (one fewer than the species; a copy over "
                                                    "a cell of density f plays the first species whose threshold "
                                                    "exceeds f, else the last).", low=0.0, high=1.0,
                                                noun="map values")
    lifetime_s: float = key(0.0, "How long a copy lives before it begins to dissipate, from its selection (0: clouds "
                                 "never decay, as in the paper). A copy's children dissipate with it at the latest.",
                            unit="s", low=0.0, high=1e7)
    lifetime_spread: float = key(0.3, "Each copy's lifetime varies by up to this fraction either way (seeded), so "
                                      "a field does not dissolve all at once.", low=0.0, high=1.0)
    dissipation_s: float = key(600.0, "How long a dissipating copy takes to evaporate: its cloud water falls by the "
                                      "same amount everywhere, so the thin edges go first and the cloud shrinks to "
                                      "its core before it is gone.", unit="s", low=0.0, low_open=True, high=1e7)
    count_rule: Literal["primitives", "literal"] = key(
        "primitives", 'How eq. (13) counts level-(L-1) cloud particles for L >= 2: "literal" uses Nc[L-1](t) as '
                      'printed, which multiplies counts by thousands per level; "primitives" (default) counts them '
                      "in whole primitives, Nc[L-1](t) / Nf(last frame), which reproduces the paper's Table 1 "
                      "(docs/reproduction.md).")
    seed: int = key(0, "Seed of the random source selection (eq. 15).", low=0, inherit="seed")

    @rule("species_thresholds", "One threshold fewer than species, ascending.")
    def _thresholds(self) -> str | None:
        need = len(self.species) - 1
        if len(self.species_thresholds) != need:
            return f"{need} map value{'s' if need != 1 else ''} for {len(self.species)} species"
        if any(b <= a for a, b in zip(self.species_thresholds, self.species_thresholds[1:])):
            return "ascending map values"
        return None

    def species_of(self, density: np.ndarray) -> np.ndarray:
        """The species index (into ``species``) of copies over cells of map values ``density``."""
        return np.searchsorted(np.asarray(self.species_thresholds), np.asarray(density), side="right").astype(np.int8)

    @rule("selection_ratio", "M[1] > 0: level 1 is mapped onto condensation particles, every other level onto "
                             "copies, so with M[1] = 0 there are no clouds.")
    def _level_one_selects(self) -> str | None:
        return None if self.selection_ratio[0] > 0 else (
            "M[1] > 0 (with M[1] = 0 no level-1 copy is mapped, so there are no clouds at all)")

    def ratio(self, level: int) -> float:
        """M[level]."""
        return self.selection_ratio[min(level, len(self.selection_ratio)) - 1]

    def window(self, level: int) -> int:
        """te[level] - ts[level], in steps."""
        if level == 1:
            return self.first_window_steps
        return self.window_steps[min(level - 1, len(self.window_steps)) - 1]


class MappingError(ValueError):
    """A scene whose mapping cannot be evaluated (e.g. the literal count rule exploding past the particle cap)."""


MAX_CLOUD_PARTICLES = 400_000_000
"""Refuse genealogies whose last step would hold more cloud particles than this (about 5 GB of float32
positions): the literal reading of eq. (13) reaches it within two levels."""


ANCHOR_SUBSTEPS = 32
"""Cloud bases tabulated per frame of the primitive. A copy between frames interpolates positions and water; its
base (a percentile of the interpolated cloudy heights) moves by up to 130 m between frames (new layers condense at
the base every 13 s in the default primitive) and jumps wherever one low particle's water crosses the cloudy
threshold. Measured on the default primitive against the exact base at 20,000 random s: the table at 32 per frame
is within 9 m at the 99th percentile and 33 m at worst once the cloud has about 1,000 particles."""

YOUNG_FRAMES = 40
"""Below this frame the anchor is computed exactly for each copy: a young cloud's base is its lowest few
particles, and the table misses their jumps by up to 94 m. Young copies hold few particles, so this is cheap."""


def _interpolated_bases(primitive: PrimitiveSet) -> tuple[np.ndarray, np.ndarray]:
    """(s, base): the base (1st percentile of the cloudy heights) of the primitive interpolated as copies
    interpolate it, at s = k / ANCHOR_SUBSTEPS; NaN where there is no cloud."""
    s = np.arange((primitive.n_frames - 1) * ANCHOR_SUBSTEPS + 1) / ANCHOR_SUBSTEPS
    return s, _bases_kernel(np.ascontiguousarray(primitive.positions[:, :, 2]),
                            np.ascontiguousarray(primitive.cloud_water), primitive.counts(), s, CLOUDY)


@njit(cache=True, parallel=True)
def _bases_kernel(heights, water, counts, samples, cloudy):
    frames = heights.shape[0]
    bases = np.full(samples.size, np.nan)
    for k in prange(samples.size):
        f0 = min(int(samples[k]), frames - 1)
        f1 = min(f0 + 1, frames - 1)
        w = np.float32(samples[k] - f0)
        n = counts[f0]
        z = np.empty(n)
        m = 0
        for i in range(n):
            if water[f0, i] + w * (water[f1, i] - water[f0, i]) > cloudy:
                z[m] = heights[f0, i] + w * (heights[f1, i] - heights[f0, i])
                m += 1
        if m:
            bases[k] = _percentile(z[:m], 1.0)
    return bases


@njit(cache=True, inline="always")
def _percentile(values, q):
    """``np.percentile(values, q)`` for finite values and 0 <= q < 100, the same bits, sorting ``values`` in place:
    Numba's own ``np.percentile`` took 25-30 s of the bases kernel's 32 s of compilation (now 10 s)."""
    n = values.size
    if n == 1:
        return values[0]
    values.sort()
    rank = 1 + (n - 1) * (q / 100.0)
    below = math.floor(rank)
    t = rank - below
    k = int(below - 1)
    return values[k] * (1 - t) + values[k + 1] * t


def _source_candidates(primitive: PrimitiveSet, frame: int) -> np.ndarray:
    """The particles of a frame that may carry a deeper copy: cloudy, and not in the 1 % under the cloud base (a
    child stands on its source, so one there would hang its own cloud below its family's)."""
    water = primitive.frame_cloud_water(frame)
    heights = primitive.frame_positions(frame)[:, 2]
    cloudy = water > CLOUDY
    if not cloudy.any():
        return np.zeros(0, np.int32)
    base = np.percentile(heights[cloudy], 1)
    return np.flatnonzero(cloudy & (heights >= base)).astype(np.int32)


def cloud_base_per_frame(base: np.ndarray) -> np.ndarray:
    """The cloud base at every entry: its own where there is cloud, else the nearest later one's (the cloud the
    copy is about to grow), else the last known; 0 for a primitive that never makes cloud."""
    base = np.asarray(base, np.float64)
    known = np.flatnonzero(np.isfinite(base))
    if known.size == 0:
        return np.zeros(base.size)
    later = np.searchsorted(known, np.arange(base.size))
    return base[known[np.minimum(later, known.size - 1)]]


@dataclass(frozen=True)
class PrimitiveFrames:
    """The primitive as the mapping sees it: positions relative to its anchor, counts per frame.

    The anchor is the centre of the primitive's cloud base at each moment (x, y of its source on the ground, z the
    1st percentile of its cloudy particles' heights, tabulated at ``ANCHOR_FRACTIONS`` of every frame as a copy
    between frames interpolates them; before the first cloud, the base of the cloud about to grow), so a copy's
    cloud base sits on its source at every step: level-1 copies stand on the condensation level, which keeps the
    field's bases flat while the clouds grow upward.
    """

    positions: np.ndarray  # (F, N, 3) float32, metres, relative to the source on the ground (memory-mapped)
    counts: np.ndarray  # (F,) int64: Nf(s)
    anchor: np.ndarray  # (K,) float64: the cloud base's height at fractional frames anchor_s (its x, y: 0, 0)
    anchor_s: np.ndarray  # (K,) ascending
    young: tuple[np.ndarray, np.ndarray]  # heights and water of the frames below YOUNG_FRAMES + 1, for exact bases
    cloudy: tuple[np.ndarray, ...] = ()  # per frame, int32 indices of the cloud particles that may carry copies
    cloud_water: np.ndarray | None = None  # (F, N) float32 kg/kg (memory-mapped), for rendering density
    temperature: np.ndarray | None = None  # (F, N) float32 K (memory-mapped), for an exported temperature grid
    spacing_m: float = PrimitiveParams().spacing_m  # the lattice the particles were emitted on
    frame_dt_s: float = PrimitiveParams().frame_dt_s
    rise: np.ndarray | None = None
    """(F, N) float32: each particle's height above the cloud base integrated over the frames since its birth
    (m x frames): what a linear wind shear turns into the particle's drift ahead of the base (``lean``)."""
    depth_m: float = 0.0
    """Height of the last frame's cloud from base to top: the layer over which a copy's shear is taken."""

    @classmethod
    def from_primitive(cls, primitive: PrimitiveSet) -> "PrimitiveFrames":
        samples, bases = _interpolated_bases(primitive)
        anchor = cloud_base_per_frame(bases)
        cloudy = tuple(_source_candidates(primitive, f) for f in range(primitive.n_frames))
        spacing = float(primitive.params.get("spacing_m", PrimitiveParams().spacing_m))
        end = min(YOUNG_FRAMES + 1, primitive.n_frames)
        young = (np.ascontiguousarray(primitive.positions[:end, :, 2]),
                 np.ascontiguousarray(primitive.cloud_water[:end]))
        frames = cls(primitive.positions, primitive.counts(), anchor, samples, young, cloudy, primitive.cloud_water,
                     primitive.temperature, spacing, float(primitive.frame_dt_s))
        last = primitive.n_frames - 1
        above = primitive.positions[:, :, 2] - frames.anchor_at(np.arange(primitive.n_frames))[:, 2:3]
        above = np.nan_to_num(above, nan=0.0)  # not yet born: no drift yet
        rise = np.zeros_like(above, dtype=np.float32)
        rise[1:] = np.cumsum(0.5 * (above[1:] + above[:-1]), axis=0)  # trapezoids, one frame wide
        cloudy_top = primitive.frame_cloud_water(last) > CLOUDY
        top = float(primitive.frame_positions(last)[cloudy_top, 2].max()) if cloudy_top.any() else 0.0
        return dataclasses.replace(frames, rise=rise, depth_m=max(top - float(frames.anchor_at([last])[0, 2]), 0.0))

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_particles(self) -> int:
        return int(self.counts[-1])

    def frame_of(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(f0, f1, w) for fractional frames s: interpolate f0 -> f1 by w; held at the last frame past the end."""
        s = np.clip(np.asarray(s, np.float64), 0.0, self.n_frames - 1)
        f0 = np.floor(s).astype(np.int64)
        f1 = np.minimum(f0 + 1, self.n_frames - 1)
        return f0, f1, (s - f0).astype(np.float32)

    def count_at(self, s: np.ndarray) -> np.ndarray:
        """Nf at fractional frames s (the particles born by floor(s))."""
        return self.counts[self.frame_of(s)[0]]

    def anchor_at(self, s: np.ndarray) -> np.ndarray:
        """(k, 3) anchors at fractional frames s (held at the last frame past the end)."""
        s = np.clip(np.asarray(s, np.float64), 0.0, self.n_frames - 1)
        out = np.zeros((s.size, 3))
        out[:, 2] = np.interp(s, self.anchor_s, self.anchor)
        young = s < min(YOUNG_FRAMES, self.n_frames - 1)
        if young.any():
            exact = _bases_kernel(*self.young, self.counts, s[young], CLOUDY)
            out[young, 2] = np.where(np.isnan(exact), out[young, 2], exact)
        return out

    def particle_positions(self, particles: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Anchored positions (k, 3) of primitive particles ``particles`` at fractional frames ``s`` (one each)."""
        f0, f1, w = self.frame_of(s)
        p0 = self.positions[f0, particles]
        p1 = self.positions[f1, particles]
        return p0 + w[:, None] * (p1 - p0) - self.anchor_at(s)

    def rise_at(self, particles: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(k,) ``rise`` of primitive particles ``particles`` at fractional frames ``s``; a copy past the last frame
        holds it, shape and lean alike (its air is no longer simulated: a cloud that kept every parcel it ever
        lifted would smear out downwind without end)."""
        f0, f1, w = self.frame_of(s)
        r0, r1 = self.rise[f0, particles], self.rise[f1, particles]
        return r0 + w * (r1 - r0)

    def lean(self, wind: WindProfile, size: np.ndarray, speed: np.ndarray, base_z: np.ndarray) -> np.ndarray:
        """(k, 2) per copy: how far (m) a particle drifts ahead of its copy's base per unit of ``rise``. A particle
        h above the base drifts at the wind's difference across h, shear x h, so over its life it drifts shear x
        integral of h dt: the copy's heights are R times the primitive's and its clock A times faster (dt = frame
        dt / A). The shear is the copy's mean between its base and its top (exact for a linear profile)."""
        size = np.asarray(size, np.float64)
        if wind.calm:
            return np.zeros((size.size, 2))
        base_z = np.asarray(base_z, np.float64)
        shear = wind.shear(base_z, base_z + size * self.depth_m)
        return shear * (size * self.frame_dt_s / np.asarray(speed, np.float64))[:, None]

    def cloudy_count_at(self, s: np.ndarray) -> np.ndarray:
        """Cloudy particles at fractional frames s (those of frame floor(s))."""
        return np.array([c.size for c in self.cloudy], np.int64)[self.frame_of(s)[0]]


class PrimitiveLibrary:
    """The primitives a scene's copies play (one per species), and per-copy lookups into them: every function takes
    each copy's species index beside its other per-copy arrays. One primitive: the paper's single set."""

    def __init__(self, frames: PrimitiveFrames | tuple[PrimitiveFrames, ...] | list[PrimitiveFrames]) -> None:
        self.frames = (frames,) if isinstance(frames, PrimitiveFrames) else tuple(frames)
        if not self.frames:
            raise ValueError("a scene needs at least one primitive")
        dts = {f.frame_dt_s for f in self.frames}
        if len(dts) != 1:
            raise ValueError(f"the primitives' frame dts differ ({sorted(dts)} s): the copies share one clock")
        self.frame_dt_s = self.frames[0].frame_dt_s
        self._peaks: list[np.ndarray | None] = [None] * len(self.frames)

    def __len__(self) -> int:
        return len(self.frames)

    def kernel_arrays(self) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """Every species' positions and rise, so one kernel launch maps the copies of all: tuples, which the kernel
        indexes by species; not Numba's typed lists, which compile their own methods in every process (3.9 s of each
        run's start, and of each Dask worker's)."""
        return tuple(np.asarray(f.positions) for f in self.frames), tuple(np.asarray(f.rise) for f in self.frames)

    def groups(self, species: np.ndarray):
        """(species index, its primitive, the positions in ``species`` of its copies) for every species present."""
        species = np.asarray(species)
        if len(self.frames) == 1:
            yield 0, self.frames[0], slice(None)
            return
        for k, frames in enumerate(self.frames):
            where = np.flatnonzero(species == k)
            if where.size:
                yield k, frames, where

    def _per_copy(self, species: np.ndarray, width: int, fn, *arrays: np.ndarray) -> np.ndarray:
        """fn(primitive, *arrays[i][its copies]) for each species, gathered back in copy order."""
        species = np.asarray(species)
        out = np.zeros((species.size, width)) if width else np.zeros(species.size)
        for _, frames, where in self.groups(species):
            out[where] = fn(frames, *(np.asarray(a)[where] for a in arrays))
        return out

    def frame_of(self, species: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = np.asarray(s, np.float64)
        f0, f1, w = np.zeros(s.size, np.int64), np.zeros(s.size, np.int64), np.zeros(s.size, np.float32)
        for _, frames, where in self.groups(species):
            f0[where], f1[where], w[where] = frames.frame_of(s[where])
        return f0, f1, w

    def count_at(self, species: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self._per_copy(species, 0, lambda f, s: f.count_at(s), s).astype(np.int64)

    def frames_at(self, species: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, ...]:
        """(f0, f1, w, counts, anchors) of copies at fractional frames s, in one pass over the species: what a
        step's kernel needs."""
        s = np.asarray(s, np.float64)
        f0, f1 = np.zeros(s.size, np.int64), np.zeros(s.size, np.int64)
        w, counts, anchors = np.zeros(s.size, np.float32), np.zeros(s.size, np.int64), np.zeros((s.size, 3))
        for _, frames, where in self.groups(species):
            sub = s[where]
            f0[where], f1[where], w[where] = frames.frame_of(sub)
            counts[where] = frames.counts[f0[where]]
            anchors[where] = frames.anchor_at(sub)
        return f0, f1, w, counts, anchors

    def cloudy_count_at(self, species: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self._per_copy(species, 0, lambda f, s: f.cloudy_count_at(s), s).astype(np.int64)

    def n_particles(self, species: np.ndarray) -> np.ndarray:
        """Nf(last frame) of each copy's primitive: what a whole primitive counts (eq. 13's "primitives" rule)."""
        return np.array([f.n_particles for f in self.frames], np.int64)[np.asarray(species, np.int64)]

    def spacing(self, species: np.ndarray) -> np.ndarray:
        return np.array([f.spacing_m for f in self.frames])[np.asarray(species, np.int64)]

    def anchor_at(self, species: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self._per_copy(species, 3, lambda f, s: f.anchor_at(s), s)

    def particle_positions(self, species: np.ndarray, particles: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self._per_copy(species, 3, lambda f, p, s: f.particle_positions(p, s), particles, s)

    def rise_at(self, species: np.ndarray, particles: np.ndarray, s: np.ndarray) -> np.ndarray:
        return self._per_copy(species, 0, lambda f, p, s: f.rise_at(p, s), particles, s)

    def lean(self, wind: WindProfile, species: np.ndarray, size: np.ndarray, speed: np.ndarray,
             base_z: np.ndarray) -> np.ndarray:
        return self._per_copy(species, 2, lambda f, r, a, z: f.lean(wind, r, a, z), size, speed, base_z)

    def most_water(self, k: int) -> np.ndarray:
        """(F,) the most cloud water of each frame of primitive ``k`` (0 for frames without)."""
        if self._peaks[k] is None:
            water = self.frames[k].cloud_water
            self._peaks[k] = np.array([np.nanmax(water[f], initial=0.0) for f in range(water.shape[0])],
                                      np.float32)
        return self._peaks[k]


def as_library(primitives: PrimitiveLibrary | PrimitiveFrames) -> PrimitiveLibrary:
    """A library as is; one primitive as the library of one species."""
    return primitives if isinstance(primitives, PrimitiveLibrary) else PrimitiveLibrary(primitives)


@dataclass(frozen=True)
class Genealogy:
    """Every mapped copy, in order of selection (so parents precede children); arrays indexed by copy id."""

    level: np.ndarray  # (C,) int8, 1-based
    parent: np.ndarray  # (C,) int32: level 1: the condensation rank of the source; else the parent copy id
    parent_particle: np.ndarray  # (C,) int32: the parent copy's primitive particle (-1 for level 1)
    t0: np.ndarray  # (C,) int32: selection step
    speed: np.ndarray  # (C,) float32: A of eq. (16)
    size: np.ndarray  # (C,) float32: R of eq. (16)
    decay: np.ndarray  # (C,) float64: the step at which the copy begins to dissipate (inf: never)
    species: np.ndarray  # (C,) int8: which primitive of the scene's library the copy plays
    cell: np.ndarray  # (C, 2) int32: ground cell (ix, iy) under the source at selection
    n_steps: int
    first_condensation_step: int
    max_level_reached: np.ndarray  # (n_steps + 1,) int8: Lmax at each step
    cloud_counts: np.ndarray  # (n_steps + 1, levels) int64: Nc[L](t)
    copy_counts: np.ndarray  # (n_steps + 1, levels) int64: copies of level L selected by t
    skipped: np.ndarray  # (levels,) int64: sources selected whose copy would be smaller than min_size
    dissipation_steps: float = math.inf  # steps a dissipating copy takes to evaporate

    @property
    def n_copies(self) -> int:
        return int(self.level.size)

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.level, self.parent, self.parent_particle, self.t0, self.speed,
                                      self.size, self.decay, self.species, self.cell, self.max_level_reached,
                                      self.cloud_counts,
                                      self.copy_counts, self.skipped))

    def dissipated(self, t: float, copies: np.ndarray | None = None) -> np.ndarray:
        """How far each copy has evaporated at step t: 0 alive, 1 gone."""
        decay = self.decay if copies is None else self.decay[copies]
        with np.errstate(invalid="ignore"):
            done = (t - decay) / self.dissipation_steps
        return np.clip(np.nan_to_num(done, nan=0.0, neginf=0.0), 0.0, 1.0)


def source_positions(t: int, copies: np.ndarray, genealogy: Genealogy, record: VapourRecord,
                     library: PrimitiveLibrary | PrimitiveFrames) -> np.ndarray:
    """Positions (k, 3) at step t of the sources of ``copies`` (eq. 12), float64.

    Level 1: the condensation particle's path, replayed from the vapour record. Level L >= 2: the parent copy's
    particle, i.e. the parent's own source plus R_parent times that primitive particle at the parent's s (eq. 10).
    """
    library = as_library(library)
    copies = np.asarray(copies, np.int64)
    out = np.empty((copies.size, 3))
    first = genealogy.level[copies] == 1
    if first.any():
        out[first] = record.cloud_base_positions(t, record.condensation_order[genealogy.parent[copies[first]]])
    deeper = ~first
    if deeper.any():
        children = copies[deeper]
        out[deeper] = particle_of_copy(t, genealogy.parent[children].astype(np.int64),
                                       genealogy.parent_particle[children], genealogy, record, library)
    return out


def particle_of_copy(t: int, copies: np.ndarray, particles: np.ndarray, genealogy: Genealogy, record: VapourRecord,
                     library: PrimitiveLibrary | PrimitiveFrames) -> np.ndarray:
    """Positions (k, 3) at step t of primitive particle ``particles[i]`` of copy ``copies[i]`` (eq. 10), as the
    mapping kernel places it."""
    library = as_library(library)
    s = genealogy.speed[copies] * (t - genealogy.t0[copies])
    species = genealogy.species[copies]
    offset = library.particle_positions(species, particles, s)
    sources = source_positions(t, copies, genealogy, record, library)
    size = genealogy.size[copies].astype(np.float64)
    anchor_z = library.anchor_at(species, s)[:, 2]
    vertical = np.where(offset[:, 2] < 0, below_base_scale(size, sources[:, 2], anchor_z), size)
    placed = sources + offset * np.stack([size, size, vertical], axis=1)
    if not record.wind.calm:
        lean = library.lean(record.wind, species, size, genealogy.speed[copies], sources[:, 2])
        placed[:, :2] += lean * library.rise_at(species, particles, s)[:, None]
    return placed


def below_base_scale(size: np.ndarray, source_z: np.ndarray, anchor_z: np.ndarray) -> np.ndarray:
    """The vertical scale of a copy's clear column below its cloud base: R, or less where R would reach below the
    ground (the primitive's column ends at its own ground, ``anchor_z`` below its base: it then ends at ours)."""
    size = np.asarray(size, np.float64)
    room = np.maximum(np.asarray(source_z, np.float64), 0.0)
    anchor_z = np.asarray(anchor_z, np.float64)
    limit = np.divide(room, anchor_z, out=np.full(size.shape, np.inf), where=anchor_z > 0)
    return np.minimum(size, limit)


_COLUMNS = {"level": np.int8, "parent": np.int32, "parent_particle": np.int32, "t0": np.int32,
            "speed": np.float32, "size": np.float32, "decay": np.float64, "species": np.int8}


class _Copies:
    """The genealogy's columns while the forward pass appends to them (arrays rebuilt only after a change)."""

    def __init__(self) -> None:
        self._lists: dict[str, list] = {name: [] for name in (*_COLUMNS, "cell")}
        self._arrays: dict[str, np.ndarray] | None = None

    def add(self, **columns: np.ndarray) -> None:
        for name, values in columns.items():
            self._lists[name].extend(np.asarray(values).tolist())
        self._arrays = None

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        if self._arrays is None:
            self._arrays = {name: np.asarray(self._lists[name], dtype) for name, dtype in _COLUMNS.items()}
            self._arrays["cell"] = np.asarray(self._lists["cell"], np.int32).reshape(-1, 2)
        return self._arrays

    def genealogy(self, n_steps: int, first_condensation_step: int, max_level_reached: np.ndarray,
                  cloud_counts: np.ndarray, copy_counts: np.ndarray, skipped: np.ndarray,
                  dissipation_steps: float) -> Genealogy:
        return Genealogy(**self.arrays, n_steps=n_steps, first_condensation_step=first_condensation_step,
                         max_level_reached=max_level_reached, cloud_counts=cloud_counts, copy_counts=copy_counts,
                         skipped=skipped, dissipation_steps=dissipation_steps)


def build_genealogy(params: MappingParams, record: VapourRecord, primitives: PrimitiveLibrary | PrimitiveFrames,
                    density: np.ndarray, cell_size_m: float, progress: Callable[[int, int], None] | None = None,
                    seed: np.random.SeedSequence | int | None = None) -> Genealogy:
    """The forward pass of the paper's pseudocode (lines 9-37), recording every copy it maps.

    At each step t, for each level L <= Lmax whose window [ts[L], te[L]] holds t, new sources are selected until
    G[L](t) of eq. (13) have been (floor of it): level 1 among the Nv(t) condensation particles, level L among the
    Nc[L-1](t) cloud particles of level L - 1 (uniformly, eq. 15). Lmax grows when level-Lmax particles appear.
    ``seed`` overrides ``params.seed`` (a scene derives it from its master seed). ``primitives``: one per species of
    ``params.species``, in its order.
    """
    library = as_library(primitives)
    if len(library) != len(params.species):
        raise ValueError(f"{len(params.species)} species need as many primitives, not {len(library)}")
    rng = np.random.default_rng(params.seed if seed is None else seed)
    lives = np.random.default_rng(np.random.SeedSequence([params.seed, LIFETIME_STREAM]))  # its own stream
    dt = record.params.dt_s
    dissipation = params.dissipation_s / dt
    n_steps, levels = record.n_steps, params.max_level
    ny, nx = density.shape
    ts1 = record.first_condensation_step
    copies = _Copies()
    selected = np.zeros(levels + 1, np.int64)
    skipped = np.zeros(levels, np.int64)
    cloud_counts = np.zeros((n_steps + 1, levels), np.int64)
    copy_counts = np.zeros((n_steps + 1, levels), np.int64)
    max_level_reached = np.zeros(n_steps + 1, np.int8)
    lmax = 1

    def particles_now(t: int) -> np.ndarray:
        """Nf(A (t - t0)) of every copy selected so far (those selected at t have their frame-0 particles), 0 for
        the copies that have evaporated."""
        a = copies.arrays
        gone = (t - a["decay"]) >= dissipation
        return np.where(gone, 0, library.count_at(a["species"], a["speed"] * (t - a["t0"])))

    for t in range(n_steps + 1):
        counts = particles_now(t)
        for level in range(1, lmax + 1):
            start = ts1 + (level - 1) * params.level_delay_steps
            if ts1 < 0 or not start <= t <= start + params.window(level):
                continue
            if level == 1:
                pool = int(record.n_condensed[t])
                target = math.floor(params.ratio(1) * pool)
            else:
                a = copies.arrays
                candidates = np.flatnonzero((a["level"] == level - 1) & (a["decay"] > t))  # not dissipating
                pool = int(counts[candidates].sum())
                whole = counts[candidates] / library.n_particles(a["species"][candidates])  # in primitives
                scale = float(whole.sum()) if params.count_rule == "primitives" else pool
                target = math.floor(params.ratio(level) * scale)
            new = target - selected[level]
            if new <= 0 or pool == 0:
                continue
            if level == 1:
                parents, parent_particles = rng.integers(0, pool, new), np.full(new, -1)
                sources = record.cloud_base_positions(t, record.condensation_order[parents])
            else:
                # a cloud particle of a parent: a copy with probability in proportion to its cloudy particles,
                # then one of those (the clear column under a cloud is not where clouds build)
                a = copies.arrays
                parent_s = a["speed"][candidates] * (t - a["t0"][candidates])
                parent_species = a["species"][candidates]
                cloudy = library.cloudy_count_at(parent_species, parent_s)
                if cloudy.sum() == 0:
                    continue
                cumulative = np.cumsum(cloudy)
                which = np.searchsorted(cumulative, rng.integers(0, cumulative[-1], new), side="right")
                parents = candidates[which]
                frames = library.frame_of(parent_species[which], parent_s[which])[0]
                pools = [library.frames[k].cloudy[f] for k, f in zip(parent_species[which], frames)]
                parent_particles = np.array([pool_[rng.integers(0, pool_.size)] for pool_ in pools], np.int64)
                genealogy = copies.genealogy(n_steps, ts1, max_level_reached, cloud_counts, copy_counts, skipped,
                                             dissipation)
                sources = particle_of_copy(t, parents, parent_particles, genealogy, record, library)
            ix = np.clip(np.floor(sources[:, 0] / cell_size_m).astype(np.int64), 0, nx - 1)
            iy = np.clip(np.floor(sources[:, 1] / cell_size_m).astype(np.int64), 0, ny - 1)
            f = density[iy, ix]
            size = params.size_scale * f
            made = size >= params.min_size
            decay = np.full(int(made.sum()), np.inf)
            if params.lifetime_s > 0:
                spread = 1.0 + params.lifetime_spread * lives.uniform(-1.0, 1.0, decay.size)
                decay = t + params.lifetime_s * spread / dt
                if level > 1:  # a child dissipates with its parent at the latest
                    decay = np.minimum(decay, copies.arrays["decay"][parents[made]])
            copies.add(level=np.full(made.sum(), level), parent=parents[made], parent_particle=parent_particles[made],
                       t0=np.full(made.sum(), t), speed=1.0 + params.speed_scale * f[made], size=size[made],
                       decay=decay, species=params.species_of(f[made]), cell=np.stack([ix, iy], axis=1)[made])
            selected[level] += new
            skipped[level - 1] += new - made.sum()
            counts = particles_now(t)
        level_of = copies.arrays["level"]
        cloud_counts[t] = np.bincount(level_of - 1, weights=counts, minlength=levels)[:levels] if counts.size else 0
        copy_counts[t] = selected[1:] - skipped
        if lmax < levels and cloud_counts[t, lmax - 1] > 0:
            lmax += 1
        max_level_reached[t] = lmax
        if cloud_counts[t].sum() > MAX_CLOUD_PARTICLES:
            raise MappingError(
                f"the mapping would exceed {MAX_CLOUD_PARTICLES:,} cloud particles at step {t} "
                f"(count_rule = {params.count_rule!r}); lower selection_ratio or max_level")
        if progress is not None:
            progress(t + 1, n_steps + 1)
    return copies.genealogy(n_steps, ts1, max_level_reached, cloud_counts, copy_counts, skipped, dissipation)


LIFETIME_STREAM = 7
"""The random stream of the copies' lifetimes, apart from the selection's, so a lifetime leaves the selection as
it was."""

_BLOCK = 48
"""Floats per inner block of the mapping kernel (16 particles): a whole number of xyz triples and of SIMD lanes."""


@njit(cache=True, parallel=True, fastmath=True)
def _map_copies(positions_of, species, f0, f1, w, counts, offsets, sources, sizes, anchors, below, rises_of, lean,
                out):
    """out[offsets[c] + i] = source_c + R_c (lerp(P[f0_c, i], P[f1_c, i], w_c) - anchor_c) for i < counts[c], P the
    positions of copy c's species (``positions_of[species[c]]``: all species in one launch, so the threads share
    the copies of every species),
    except that heights below the copy's source are scaled by below_c instead of R_c (``below_base_scale``).

    Written as out = S + ca P[f0] + cb P[f1] over flat runs of floats, where S is the copy's xyz constant tiled
    over a block of 16 particles: a fixed-length inner loop without the stride-3 pattern, which the compiler
    vectorises (a plain xyz loop ran at a third of NumPy's copy speed, this one at about its speed). A copy held
    at a frame (w = 0: every copy past the primitive's end) reads one frame, not two. Copies whose clear column
    would reach below the ground squeeze its heights in the same pass (a branch-free select on the z lanes);
    copies in a sheared wind take a second pass over their x, y: + lean_c lerp(rise[f0_c, i], rise[f1_c, i], w_c).
    """
    for c in prange(counts.shape[0]):
        n3 = 3 * counts[c]
        positions = positions_of[species[c]]
        a = positions[f0[c]].reshape(-1)
        b = positions[f1[c]].reshape(-1)
        r = sizes[c]
        ca = np.float32(r * (1.0 - w[c]))
        cb = np.float32(r * w[c])
        z0 = np.float32(sources[c, 2])
        pattern = np.empty(_BLOCK, np.float32)
        squeeze = np.zeros(_BLOCK, np.float32)  # on the z lanes: (below / R - 1), applied under the source only
        for j in range(0, _BLOCK, 3):
            for axis in range(3):
                pattern[j + axis] = sources[c, axis] - r * anchors[c, axis]
            if below[c] < r:
                squeeze[j + 2] = np.float32(below[c] / r - 1.0)
        o = out[3 * offsets[c]: 3 * offsets[c] + n3]
        full = n3 - n3 % _BLOCK
        if below[c] < r and cb == 0.0:  # the squeeze in the same pass, branch-free: o += s min(o - z0, 0)
            for base in range(0, full, _BLOCK):
                for j in range(_BLOCK):
                    v = pattern[j] + ca * a[base + j]
                    o[base + j] = v + squeeze[j] * min(v - z0, np.float32(0.0))
        elif below[c] < r:
            for base in range(0, full, _BLOCK):
                for j in range(_BLOCK):
                    v = pattern[j] + ca * a[base + j] + cb * b[base + j]
                    o[base + j] = v + squeeze[j] * min(v - z0, np.float32(0.0))
        elif cb == 0.0:
            for base in range(0, full, _BLOCK):
                for j in range(_BLOCK):
                    o[base + j] = pattern[j] + ca * a[base + j]
        else:
            for base in range(0, full, _BLOCK):
                for j in range(_BLOCK):
                    o[base + j] = pattern[j] + ca * a[base + j] + cb * b[base + j]
        for k in range(full, n3):
            v = pattern[k - full] + ca * a[k] + cb * b[k]
            o[k] = v + squeeze[k - full] * min(v - z0, np.float32(0.0))
        lx = lean[c, 0]
        ly = lean[c, 1]
        if lx != 0.0 or ly != 0.0:
            rise = rises_of[species[c]]
            ra = rise[f0[c]]
            rb = rise[f1[c]]
            wc = np.float32(w[c])
            for i in range(counts[c]):
                drift = ra[i] + wc * (rb[i] - ra[i])
                o[3 * i] += lx * drift
                o[3 * i + 1] += ly * drift


@njit(cache=True, parallel=True, fastmath=True)
def _copy_field(field, f0, f1, w, counts, offsets, sink, out):
    """out[offsets[c] + i] = lerp(q[f0_c, i], q[f1_c, i], w_c), less sink_c where sink_c > 0 (never below 0): a
    per-particle primitive field, copy by copy."""
    for c in prange(counts.shape[0]):
        a = field[f0[c]]
        b = field[f1[c]]
        wc = np.float32(w[c])
        o = out[offsets[c]: offsets[c] + counts[c]]
        for i in range(counts[c]):
            o[i] = a[i] + wc * (b[i] - a[i])
        if sink[c] > 0:
            for i in range(counts[c]):
                o[i] = max(o[i] - sink[c], np.float32(0.0))


class CloudMapper:
    """Evaluates the cloud particles of any step from a genealogy (eq. 10-11); holds no per-step state."""

    def __init__(self, genealogy: Genealogy, record: VapourRecord,
                 primitives: PrimitiveLibrary | PrimitiveFrames) -> None:
        self.genealogy = genealogy
        self.record = record
        self.library = as_library(primitives)

    def count(self, t: int) -> int:
        return int(self.genealogy.cloud_counts[t].sum())

    def max_count(self) -> int:
        return int(self.genealogy.cloud_counts.sum(axis=1).max(initial=0))

    def buffers(self) -> StepBuffers:
        """Reusable arrays for evaluating step after step, sized for the busiest one."""
        return StepBuffers(self.max_count())

    def step(self, t: int, buffers: StepBuffers | None = None) -> CloudStep:
        """Cloud particles at step t (eq. 10-11), with their fields on request. ``buffers``: reused across steps,
        so evaluating a whole animation allocates nothing per particle. Each species' copies are mapped by one
        call of the kernel on its own primitive, into their places of the one output."""
        g, library = self.genealogy, self.library
        if not 0 <= t <= g.n_steps:
            raise ValueError(f"step {t} is outside the simulation's steps 0..{g.n_steps}")
        copies = np.flatnonzero(g.t0 <= t)
        copies = copies[g.dissipated(t, copies) < 1.0]  # evaporated copies are gone
        species = g.species[copies]
        s = g.speed[copies] * (t - g.t0[copies])
        f0, f1, w, counts, anchors = library.frames_at(species, s)
        offsets = np.zeros(copies.size + 1, np.int64)
        np.cumsum(counts, out=offsets[1:])
        total = int(offsets[-1])
        if buffers is None:
            out = np.empty(3 * total, np.float32)
        elif buffers.max_particles < total:
            raise ValueError(f"step {t} has {total:,} particles, more than its buffers hold "
                             f"({buffers.max_particles:,})")
        else:
            out = buffers.get("positions", 3)
        sources = source_positions(t, copies, g, self.record, library)
        size = g.size[copies]
        below = below_base_scale(size, sources[:, 2], anchors[:, 2]).astype(np.float32)
        lean = library.lean(self.record.wind, species, size, g.speed[copies], sources[:, 2]).astype(np.float32)
        positions_of, rises_of = library.kernel_arrays()
        _map_copies(positions_of, species, f0, f1, w, counts, offsets, sources, size, anchors, below, rises_of,
                    lean, out)
        fields = {name: self._field_source(name, name == "cloud_water") for name in ("cloud_water", "temperature")
                  if all(getattr(frames, name) is not None for frames in library.frames)}
        fields["velocity"] = self._velocity
        return CloudStep(t, library.frame_dt_s, out[: 3 * total].reshape(total, 3), copies, offsets,
                         g.level[copies], size, g.t0[copies], library.spacing(species), fields, buffers)

    def _field_source(self, name: str, evaporates: bool):
        """A per-particle primitive field (cloud water, temperature), interpolated in s like the positions. A
        dissipating copy's cloud water falls by the same amount everywhere, up to the frame's most at the end, so
        its thin edges clear first and the cloud shrinks to its core."""
        def compute(step: CloudStep, out: np.ndarray | None) -> np.ndarray:
            g, library = self.genealogy, self.library
            species = g.species[step.copies]
            s = g.speed[step.copies] * (step.step - g.t0[step.copies])
            f0, f1, w = library.frame_of(species, s)
            if out is None:
                out = np.empty(step.n_particles, np.float32)
            gone = g.dissipated(step.step, step.copies) if evaporates else np.zeros(step.copies.size)
            counts = np.diff(step.offsets)
            for k, frames, mine in library.groups(species):
                sink = (gone[mine] * library.most_water(k)[f0[mine]]).astype(np.float32)
                _copy_field(getattr(frames, name), f0[mine], f1[mine], w[mine], counts[mine], step.offsets[mine],
                            sink, out)
            return out[: step.n_particles]
        return compute

    def _velocity(self, step: CloudStep, out: np.ndarray | None) -> np.ndarray:
        """(n, 3) float32 m/s: each particle's velocity, the difference of its positions at the neighbouring steps
        as ``step`` evaluates them (wind, growth, the anchor, the squeeze under the base: whatever moves it).

        Central, (x(t+1) - x(t-1)) / (2 dt), where the particle exists at both neighbours; one-sided where it does
        not: a particle born since t - 1 (its copy was selected at t, or the primitive emitted it since) takes
        (x(t+1) - x(t)) / dt; one at the last step, or whose copy is gone at t + 1, (x(t) - x(t-1)) / dt. A
        particle with neither neighbour (born at the last step) has velocity 0. Memory: the two neighbours'
        positions, one at a time, and this step's particles' positions there (12 bytes a particle each)."""
        n, t = step.n_particles, step.step
        velocity = np.empty((n, 3), np.float32) if out is None else out[: 3 * n].reshape(n, 3)
        velocity.fill(0.0)
        found = {d: self._same_particles(step, self.step(t + d)) for d in (-1, 1)
                 if 0 <= t + d <= self.genealogy.n_steps}
        none = (np.zeros(n, bool), None)
        (had, before), (has, after) = found.get(-1, none), found.get(1, none)
        for where, late, early, span in ((had & has, after, before, 2.0), (has & ~had, after, step.positions, 1.0),
                                         (had & ~has, step.positions, before, 1.0)):
            if where.any():
                velocity[where] = np.subtract(late[where], early[where], dtype=np.float64) / (span * step.dt_s)
        return velocity

    @staticmethod
    def _same_particles(step: CloudStep, other: CloudStep) -> tuple[np.ndarray, np.ndarray]:
        """(present, positions): whether each particle of ``step`` exists in ``other`` (the same copy, the same
        primitive particle: copies keep their particles, numbered in order of birth), and its (n, 3) float32
        position there (0 where absent)."""
        present = np.zeros(step.n_particles, bool)
        positions = np.zeros((step.n_particles, 3), np.float32)
        if other.copies.size == 0:
            return present, positions
        order = np.argsort(other.copies, kind="stable")
        index = order[np.minimum(np.searchsorted(other.copies, step.copies, sorter=order), other.copies.size - 1)]
        counts, other_counts = np.diff(step.offsets), np.diff(other.offsets)
        for c in np.flatnonzero(other.copies[index] == step.copies):
            k = min(int(counts[c]), int(other_counts[index[c]]))
            start, other_start = int(step.offsets[c]), int(other.offsets[index[c]])
            present[start:start + k] = True
            positions[start:start + k] = other.positions[other_start:other_start + k]
        return present, positions
