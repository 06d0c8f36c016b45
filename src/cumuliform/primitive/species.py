"""A library of cloud species: each a textbook sounding plus source settings, simulated by the primitive's solver.

The shape of a cumulus is set by its environment: where the air saturates (the base), how far the saturated
air stays buoyant (the top, under an inversion or the tropopause) and how wide the rising root is. Each
species below takes its sounding from a published case and its source (the warm moist air the ground
emits) and simulation size from what makes the solver reproduce the species' look; docs/reproduction.md
section 1 gives the reasons and `tests/test_primitive_species.py` / `benchmarks/bench_species.py` the checks.

A scene refers to a species by name: ``species_params("congestus", particles, frames, seed)`` is its
PrimitiveParams (None for the default primitive; particles, frames and seed replaced where given), cached like
any other parameter set (``cache.cached_primitive``). A new species is one builder function and one line in
``_BUILDERS``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .params import PrimitiveParams, Sounding
from .parcel import source_parcel
from .primitive_set import PrimitiveSet
from .shape import cloud_shape
from .thermo import CP_DRY, GRAVITY, pressure_at, saturation_mixing_ratio


@dataclass(frozen=True)
class Species:
    """A named primitive: what it should look like, where its sounding comes from, its parameters, and the
    shape its last frame must have (``shape.cloud_shape`` measures: D / max W within ``aspect``, at least
    ``min_depth_m`` deep, an anvil ratio of at least ``min_anvil_ratio``)."""

    name: str
    looks: str
    reference: str
    params: PrimitiveParams
    aspect: tuple[float, float] = (0.0, math.inf)
    min_depth_m: float = 0.0
    min_anvil_ratio: float = 0.0

    def misses(self, shape: dict) -> list[str]:
        """The targets a measured shape misses, in words (empty: it is this species)."""
        low, high = self.aspect
        found = []
        if shape["aspect"] is None or not low <= shape["aspect"] <= high:
            found.append(f"D / max W = {shape['aspect']} outside [{low:g}, {high:g}]")
        if (shape["depth_m"] or 0.0) < self.min_depth_m:
            found.append(f"depth {shape['depth_m']} m below {self.min_depth_m:g} m")
        if self.min_anvil_ratio and (shape["anvil_ratio"] or 0.0) < self.min_anvil_ratio:
            found.append(f"anvil ratio {shape['anvil_ratio']} below {self.min_anvil_ratio:g}")
        return found


def _source_humidity(sounding: Sounding, height_m: float, excess_K: float) -> float:
    """Relative humidity of boundary-layer air warmed by ``excess_K``: it keeps the environment's vapour."""
    te, qe = sounding.environment(np.array([height_m]))
    qs = saturation_mixing_ratio(float(te[0]) + excess_K,
                                 pressure_at(height_m, sounding.surface_pressure_Pa, sounding.scale_height_m))
    return round(float(qe[0]) / qs, 4)


def _params(sounding: Sounding, source_height_m: float, source_excess_K: float, **settings) -> PrimitiveParams:
    return PrimitiveParams(sounding=sounding, source_height_m=source_height_m, source_excess_K=source_excess_K,
                           source_relative_humidity=_source_humidity(sounding, source_height_m, source_excess_K),
                           **settings)


def _humilis() -> Species:
    sounding = Sounding.from_potential_temperature(
        "fair-weather convective boundary layer under a subsidence inversion (after Stull 1988)",
        heights_m=(0.0, 1000.0, 1300.0, 1500.0, 4000.0),
        theta_K=(300.0, 300.0, 300.6, 308.5, 324.0),
        vapour_g_kg=(14.0, 13.6, 11.5, 5.0, 3.0))
    return Species(
        "humilis", "fair-weather cumulus: a flat base and a flat top under the inversion, much wider than deep",
        "A well-mixed boundary layer (constant theta, nearly constant vapour) to 1 km, a shallow cloud layer to "
        "1.3 km capped by an 8 K subsidence inversion at 1.3-1.5 km and a dry, stable free troposphere above: "
        "the convective boundary layer of Stull (1988), An Introduction to Boundary Layer Meteorology, ch. 11 "
        "(knots ours).",
        _params(sounding, 50.0, 0.5, particles=16_000, frames=154, spacing_m=50.0,
                source_radius_start_m=500.0, source_radius_m=850.0, source_core_excess_K=0.5),
        aspect=(0.0, 0.5))


def _mediocris() -> Species:
    sounding = Sounding.from_potential_temperature(
        "BOMEX trade-wind cumulus (Siebesma et al. 2003)",
        heights_m=(0.0, 520.0, 1480.0, 2000.0, 3000.0),
        theta_K=(298.7, 298.7, 302.4, 308.2, 311.85),
        vapour_g_kg=(17.0, 16.3, 10.7, 4.2, 3.0),
        surface_pressure_Pa=101_500.0)
    return Species(
        "mediocris", "trade-wind cumulus about as deep as wide, its top flattened by the trade inversion",
        "BOMEX, the Barbados Oceanographic and Meteorological Experiment's undisturbed trade-wind sounding as "
        "specified for the LES intercomparison of Siebesma et al. (2003), J. Atmos. Sci. 60, 1201-1219: "
        "a mixed layer to 520 m, a conditionally unstable cloud layer to 1480 m, the trade inversion to 2 km "
        "(theta_l and q_t knots exactly as published).",
        _params(sounding, 50.0, 0.5, particles=16_000, frames=154, spacing_m=50.0,
                source_radius_start_m=400.0, source_radius_m=700.0),
        aspect=(0.5, 1.0))


def _congestus() -> Species:
    sounding = Sounding.from_potential_temperature(
        "continental summer afternoon with a mid-level stable layer",
        heights_m=(0.0, 1200.0, 4500.0, 5500.0, 10_000.0, 12_000.0),
        theta_K=(303.0, 303.0, 314.0, 327.0, 345.0, 353.0),
        vapour_g_kg=(14.0, 13.5, 2.5, 1.5, 0.2, 0.05))
    return Species(
        "congestus", "towering cumulus: a tall cauliflower tower one and a half times as deep as wide",
        "A hot continental afternoon: a 1.2 km mixed layer, a 6.7 K/km conditionally unstable troposphere "
        "and a stable layer at 4.5-5.5 km, near the 0 C level, the cap on which Johnson et al. (1999), "
        "J. Climate 12, 2397-2418, found tropical congestus tops to cluster; dry air aloft (knots ours).",
        _params(sounding, 80.0, 1.0, particles=20_000, frames=154, spacing_m=80.0,
                source_radius_start_m=500.0, source_radius_m=1000.0, source_core_excess_K=1.0),
        aspect=(1.0, 2.0))


def _weisman_klemp(vapour_cap_g_kg: float = 14.0) -> Sounding:
    """Weisman & Klemp's (1982) analytic severe-storm sounding at 1 km knots, with a 1 km mixed layer."""
    tropopause, theta_0, theta_tr, t_tr = 12_000.0, 300.0, 343.0, 213.0
    z = np.arange(0.0, tropopause + 1.0, 1000.0)
    theta = theta_0 + (theta_tr - theta_0) * (z / tropopause) ** 1.25
    theta[1] = theta_0  # the mixed layer: the source's air stays buoyant up to its condensation level
    above = np.array([14_000.0, 16_000.0])
    theta = np.concatenate([theta, theta_tr * np.exp(GRAVITY * (above - tropopause) / (CP_DRY * t_tr))])
    z = np.concatenate([z, above])
    relative = np.where(z <= tropopause, 1.0 - 0.75 * (np.minimum(z, tropopause) / tropopause) ** 1.25, 0.25)
    # WK give humidity as relative humidity capped at a mixing ratio; find the vapour from a first pass.
    first = Sounding.from_potential_temperature("", tuple(z), tuple(theta), tuple(np.full(len(z), 1.0)))
    te, _ = first.environment(z)
    qs = np.array([saturation_mixing_ratio(t, pressure_at(h, first.surface_pressure_Pa, first.scale_height_m))
                   for t, h in zip(te, z)])
    vapour = np.minimum(relative * qs * 1000.0, vapour_cap_g_kg)
    return Sounding.from_potential_temperature(
        f"Weisman-Klemp severe-storm sounding, q_v0 = {vapour_cap_g_kg:g} g/kg (Weisman & Klemp 1982)",
        tuple(z), tuple(theta), tuple(vapour))


def _cumulonimbus() -> Species:
    return Species(
        "cumulonimbus", "a thunderstorm: a tower to the tropopause under a flat anvil spreading far beyond it",
        "The analytic sounding of Weisman & Klemp (1982), Mon. Wea. Rev. 110, 504-520: theta = 300 + 43 "
        "(z / 12 km)^1.25 K to the 12 km tropopause (213 K), isothermal above; relative humidity 1 - 0.75 "
        "(z / 12 km)^1.25, 25 % above, with vapour capped at 14 g/kg. Ours: a well-mixed lowest kilometre.",
        _params(_weisman_klemp(), 250.0, 1.5, particles=20_000, frames=240, spacing_m=250.0,
                source_radius_start_m=1500.0, source_radius_m=2200.0),
        min_depth_m=6000.0, min_anvil_ratio=2.5)


_BUILDERS = {"humilis": _humilis, "mediocris": _mediocris, "congestus": _congestus, "cumulonimbus": _cumulonimbus}


def species_names() -> tuple[str, ...]:
    return tuple(_BUILDERS)


def species(name: str) -> Species:
    """The named species; an unknown name is a one-line error listing the known ones."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown cloud species {name!r}: expected one of {', '.join(_BUILDERS)}")
    return _BUILDERS[name]()


def species_params(name: str | None, particles: int | None = None, frames: int | None = None,
                   seed: int | None = None) -> PrimitiveParams:
    """The parameters of the named species (None: the default primitive, paper Figure 2), with its particle
    count, frame count or seed replaced where given."""
    params = PrimitiveParams() if name is None else species(name).params
    changes = {key: value for key, value in (("particles", particles), ("frames", frames), ("seed", seed))
               if value is not None}
    return dataclasses.replace(params, **changes)


def describe_primitive(primitive: PrimitiveSet) -> dict:
    """What a cloud spotter would note about a primitive set: its sounding's layers, the parcel theory of its
    source's air and the shape of its last frame's cloud (JSON-ready; written to primitive_stats.json)."""
    params = PrimitiveParams.from_dict(primitive.params)
    sounding = params.sounding
    last = primitive.n_frames - 1
    return {
        "sounding": {"name": sounding.name, "tropopause_m": sounding.tropopause_m(),
                     "inversions_m": [list(layer) for layer in sounding.inversions()]},
        "parcel": source_parcel(params).summary(),
        "shape": cloud_shape(primitive.frame_positions(last), primitive.frame_cloud_water(last)),
    }
