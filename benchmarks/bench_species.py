"""Benchmark: simulate every cloud species, measure its last frame's shape, and check it against its targets.

Prints one JSON object: per species its size (particles, frames, spacing), simulation time, solver steps and
worst compression, the shape (depth D, max width W, D / W, anvil ratio, base, top), the parcel levels of its
sounding, and the targets it misses; the default primitive (paper Figure 2) is timed in the same run as the
reference, so times compare on a shared machine. Exit status 1 if a species misses a target.
The congestus and cumulonimbus are too slow for the test suite: this is where their full shape is held.

    python benchmarks/bench_species.py                           # all species + the default as reference
    python benchmarks/bench_species.py --species cumulonimbus --pictures out/species --seed 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from cumuliform.primitive.parcel import source_parcel
from cumuliform.primitive.preview import save_strip
from cumuliform.primitive.shape import cloud_shape
from cumuliform.primitive.simulate import simulate_primitive
from cumuliform.primitive.species import species, species_names, species_params


def measure(name: str | None, seed: int | None, pictures: Path | None) -> dict:
    params = species_params(name, seed=seed)
    started = time.perf_counter()
    primitive = simulate_primitive(params)
    wall = time.perf_counter() - started
    last = primitive.n_frames - 1
    shape = cloud_shape(primitive.frame_positions(last), primitive.frame_cloud_water(last))
    result = {
        "particles": params.particles, "frames": params.frames, "spacing_m": params.spacing_m,
        "wall_s": round(wall, 2), "solver_steps": primitive.stats["steps"],
        "source_speed_m_s": round(primitive.stats["source_speed_m_s"], 2),
        "density_error_max": round(primitive.stats["density_error_max"], 4),
        **{key: None if shape[key] is None else round(shape[key], 3)
           for key in ("depth_m", "max_width_m", "aspect", "anvil_ratio", "mid_width_m", "base_m", "top_m")},
        "parcel": source_parcel(params).summary(),
    }
    if name is not None:
        result["misses"] = species(name).misses(shape)
    if pictures is not None:
        save_strip(primitive, pictures / f"{name or 'default'}_strip.png")
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--species", nargs="*", default=list(species_names()), choices=species_names())
    parser.add_argument("--seed", type=int, help="another seed than each species' own (robustness)")
    parser.add_argument("--pictures", type=Path, help="save each species' primitive_strip.png here")
    parser.add_argument("--no-reference", action="store_true", help="skip timing the default primitive")
    args = parser.parse_args()
    if args.pictures:
        args.pictures.mkdir(parents=True, exist_ok=True)
    simulate_primitive(dataclasses.replace(species_params(None), particles=300, frames=5))  # compile first
    report = {"species": {name: measure(name, args.seed, args.pictures) for name in args.species}}
    if not args.no_reference:
        report["reference_default_primitive"] = measure(None, None, args.pictures)
    print(json.dumps(report, indent=1))
    return 1 if any(entry["misses"] for entry in report["species"].values()) else 0


if __name__ == "__main__":
    sys.exit(main())
