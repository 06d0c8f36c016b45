"""Benchmark: build the default primitive set (paper Figure 2) and time SPlisHSPlasH in the same run.

Prints one JSON object. Goals (issue 2, 2-core machine): default primitive under 20 s (the paper: 458.2 s on a
Pentium 4); at least half of SPlisHSPlasH's particle-steps per second; peak simulation memory (beyond the stored
frames) at most 88 bytes per particle + 4 bytes per voxel, plus a fixed overhead that does not grow with the
particle count (stated in the output). Compare timings only within one run: the machines are shared.

    python benchmarks/bench_primitive.py                 # default primitive + peer (first run installs the peer)
    python benchmarks/bench_primitive.py --no-peer       # cumuliform only
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import tracemalloc

from cumuliform.primitive.params import PrimitiveParams
from cumuliform.primitive.simulate import simulate_primitive


def _traced_run(params: PrimitiveParams) -> tuple[float, int, dict]:
    """Wall seconds, traced peak bytes beyond the stored frames, and the solver's stats."""
    tracemalloc.start()
    started = time.perf_counter()
    primitive = simulate_primitive(params)
    wall = time.perf_counter() - started
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    stored = sum(a.nbytes for a in (primitive.positions, primitive.cloud_water, primitive.temperature,
                                    primitive.birth_frame))
    return wall, peak - stored, primitive.stats | {"stored_frames_bytes": stored}


def measure_cumuliform(particles: int, frames: int) -> dict:
    """Time the default primitive; measure memory per particle as the slope between it and a quarter-size run,
    so the fixed cost of the interpreter and compiled-kernel dispatchers is stated apart."""
    simulate_primitive(PrimitiveParams(particles=300, frames=5))  # compile (or load cached kernels) first
    wall, state, stats = _traced_run(PrimitiveParams(particles=particles, frames=frames))
    small_n = particles // 4
    _, small_state, small_stats = _traced_run(PrimitiveParams(particles=small_n, frames=frames))
    per_particle = ((state - 4 * stats["max_voxels"]) - (small_state - 4 * small_stats["max_voxels"])) / (
        particles - small_n)
    fixed = state - 4 * stats["max_voxels"] - per_particle * particles
    return {
        "particles": particles,
        "frames": frames,
        "solver_steps": stats["steps"],
        "wall_s": round(wall, 3),
        "particle_steps": stats["particle_steps"],
        "particle_steps_per_s": round(stats["particle_steps"] / wall),
        "neighbour_passes_per_step": round(stats["neighbour_passes"] / stats["steps"], 2),
        "pressure_iterations_per_step": round((stats["divergence_iterations"] + stats["density_iterations"])
                                              / stats["steps"], 2),
        "density_error_mean": stats["density_error_mean"],
        "density_error_max": stats["density_error_max"],
        "peak_state_bytes": state,
        "stored_frames_bytes": stats["stored_frames_bytes"],
        "max_voxels": stats["max_voxels"],
        "bytes_per_particle": round(per_particle, 2),
        "fixed_overhead_bytes": round(fixed),
        "memory_budget_bytes": 88 * particles + 4 * stats["max_voxels"],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=16_401)
    parser.add_argument("--frames", type=int, default=154)
    parser.add_argument("--peer-steps", type=int, default=300)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-peer", action="store_true")
    args = parser.parse_args()
    ours = measure_cumuliform(args.particles, args.frames)
    result = {"benchmark": "primitive", "cumuliform": ours, "cpu_count": os.cpu_count(),
              "goals": {"wall_s_under_20": ours["wall_s"] < 20.0,
                        "memory_at_most_88_bytes_per_particle": ours["bytes_per_particle"] <= 88.0,
                        "memory_within_88_per_particle_plus_4_per_voxel_plus_fixed":
                            ours["peak_state_bytes"] <= ours["memory_budget_bytes"] + ours["fixed_overhead_bytes"]}}
    if not args.no_peer:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from splishsplash_peer import run_peer

        peer = run_peer(particles=args.particles, steps=args.peer_steps, threads=args.threads)
        result["peer"] = peer
        ratio = ours["particle_steps_per_s"] / peer["particle_steps_per_s"]
        result["particle_steps_ratio_vs_peer"] = round(ratio, 3)
        result["goals"]["at_least_half_of_peer"] = ratio >= 0.5
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
