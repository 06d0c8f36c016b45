"""The cloud particles of one step: the one value the simulation hands to the volume, render and export stages.

A ``CloudStep`` holds the particles' positions and, per copy of the primitive, its level, size R and start
step; every per-particle field (cloud water, splat weights, level, copy id, age, temperature) is computed the first
time a stage asks for it and then kept, so a frame written as a picture, an OpenVDB volume and a particle cache
evaluates each field once. Fields that need the simulation (cloud water, temperature: interpolated from the
primitive) come as callables the simulation side supplies; the stages below never see the simulation itself.

Memory: positions take 12 bytes per particle and each field 4 (12 for vectors). ``StepBuffers`` keeps those
arrays from one step to the next, sized for the busiest step, so an animation allocates nothing per particle.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

__all__ = ["CloudStep", "FieldSource", "StepBuffers", "FIELD_BYTES"]

FieldSource = Callable[["CloudStep", "np.ndarray | None"], np.ndarray]
"""fn(step, out) -> the field of every particle of ``step`` (written into ``out`` when given)."""

FIELD_BYTES = {"positions": 12, "cloud_water": 4, "weights": 4, "temperature": 4, "level": 1, "copy_id": 4,
               "age": 4, "velocity": 12}
"""Bytes per particle of each array a step may hold."""


class StepBuffers:
    """Flat arrays reused from step to step, one per field, each sized for ``max_particles`` (made on first use)."""

    def __init__(self, max_particles: int) -> None:
        self.max_particles = int(max_particles)
        self._arrays: dict[str, np.ndarray] = {}

    def get(self, name: str, per_particle: int = 1, dtype: type = np.float32) -> np.ndarray:
        array = self._arrays.get(name)
        if array is None:
            array = self._arrays[name] = np.empty(per_particle * self.max_particles, dtype)
        return array

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self._arrays.values())


@dataclass(eq=False)
class CloudStep:
    """Cloud particles at step ``step``: positions, copy by copy, and their fields on request.

    The particles of copy ``copies[c]`` are ``positions[offsets[c]:offsets[c + 1]]``. Per-copy arrays are indexed
    like ``copies``. ``positions`` and the fields may live in reused ``StepBuffers``: a step's arrays are valid
    until the next step is evaluated into the same buffers.
    """

    step: int
    dt_s: float
    """The simulation's step length: the step is at time ``step * dt_s``."""
    positions: np.ndarray
    """(n, 3) float32, metres, z up."""
    copies: np.ndarray
    """(k,) int64: the copies present (their ids in the genealogy), in output order."""
    offsets: np.ndarray
    """(k + 1,) int64."""
    copy_level: np.ndarray
    """(k,) int8: recursion level of each copy, 1-based."""
    copy_size: np.ndarray
    """(k,) float32: R of eq. (16), each copy's scale."""
    copy_t0: np.ndarray
    """(k,) int32: the step each copy was selected (its growth began)."""
    copy_spacing: np.ndarray
    """(k,) the particle spacing of each copy's primitive (m): an unscaled particle stands for spacing^3 of air."""
    sources: Mapping[str, FieldSource] = field(default_factory=dict, repr=False)
    """How to compute the fields that need the simulation: "cloud_water" (kg/kg), "temperature" (K), "velocity"
    (m/s)."""
    buffers: StepBuffers | None = field(default=None, repr=False)
    _fields: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    @property
    def n_particles(self) -> int:
        return int(self.positions.shape[0])

    @property
    def time_s(self) -> float:
        return self.step * self.dt_s

    def has(self, name: str) -> bool:
        """Whether the field can be computed (``cloud_water`` and ``temperature`` need the primitive to carry it)."""
        return name in self.sources or name in _DERIVED

    def field(self, name: str) -> np.ndarray:
        """The per-particle field ``name``, computed on first use and kept."""
        value = self._fields.get(name)
        if value is None:
            if name in self.sources:
                value = self.sources[name](self, self._buffer(name))
            elif name in _DERIVED:
                value = _DERIVED[name](self)
            else:
                raise ValueError(f"this step has no per-particle field {name!r} (it has: "
                                 f"{', '.join(sorted({*self.sources, *_DERIVED}))})")
            self._fields[name] = value
        return value

    @property
    def cloud_water(self) -> np.ndarray:
        """(n,) float32: cloud-water mixing ratio, kg/kg."""
        return self.field("cloud_water")

    @property
    def temperature(self) -> np.ndarray:
        """(n,) float32: temperature, K."""
        return self.field("temperature")

    @property
    def velocity(self) -> np.ndarray:
        """(n, 3) float32: velocity, m/s (from the neighbouring steps' positions; the simulation side says how)."""
        return self.field("velocity")

    @property
    def weights(self) -> np.ndarray:
        """(n,) float32: cloud water x the volume of air each particle stands for, (R spacing)^3 (kg/kg m^3).
        Splatted and divided by the voxel volume this gives the voxel-averaged cloud-water mixing ratio: a copy
        scaled by R is the same cloud R times smaller, its particles one per (R spacing)^3."""
        return self.field("weights")

    @property
    def level(self) -> np.ndarray:
        """(n,) uint8: recursion level of each particle's copy."""
        return self.field("level")

    @property
    def copy_id(self) -> np.ndarray:
        """(n,) int32: the copy each particle belongs to."""
        return self.field("copy_id")

    @property
    def age(self) -> np.ndarray:
        """(n,) float32: seconds since the particle's copy began growing, (t - t0) dt (the simulation's clock, not
        the primitive's faster one)."""
        return self.field("age")

    def copy_volumes(self) -> np.ndarray:
        """(k,) float64: m^3 of air each particle of each copy stands for, (R spacing)^3."""
        return (self.copy_size.astype(np.float64) * np.asarray(self.copy_spacing, np.float64)) ** 3

    @property
    def spacing_m(self) -> float:
        """The typical spacing of neighbouring particles (m): the median over the copies of R x spacing."""
        spacing = self.copy_size.astype(np.float64) * np.asarray(self.copy_spacing, np.float64)
        return float(np.median(spacing)) if spacing.size else 0.0

    def count_per_level(self, levels: int) -> np.ndarray:
        counts = np.zeros(levels, np.int64)
        np.add.at(counts, self.copy_level.astype(np.int64) - 1, np.diff(self.offsets))
        return counts

    def _buffer(self, name: str) -> np.ndarray | None:
        """A reused float32 array for a field source: one value a particle, three for a vector (velocity)."""
        return None if self.buffers is None else self.buffers.get(name, FIELD_BYTES.get(name, 4) // 4)


def _per_copy(values: np.ndarray, step: CloudStep, dtype: type) -> np.ndarray:
    return np.repeat(values.astype(dtype), np.diff(step.offsets))


def _weights(step: CloudStep) -> np.ndarray:
    water = step.cloud_water
    out = np.empty(step.n_particles, np.float32) if step.buffers is None else step.buffers.get("weights")
    out = out[: step.n_particles]
    _scale_runs(water, step.offsets, step.copy_volumes(), out)
    return out


_DERIVED: dict[str, Callable[[CloudStep], np.ndarray]] = {
    "weights": _weights,
    "level": lambda s: _per_copy(s.copy_level, s, np.uint8),
    "copy_id": lambda s: _per_copy(s.copies, s, np.int32),
    "age": lambda s: _per_copy(((s.step - s.copy_t0.astype(np.float64)) * s.dt_s), s, np.float32),
}
"""Fields a step computes from its own per-copy arrays."""


@njit(cache=True, parallel=True)
def _scale_runs(values, offsets, factors, out):
    """out[offsets[c]:offsets[c + 1]] = values[...] * factors[c]: one factor per copy, without repeating it per
    particle."""
    for c in prange(factors.shape[0]):
        f = factors[c]
        for i in range(offsets[c], offsets[c + 1]):
            out[i] = np.float32(values[i] * f)
