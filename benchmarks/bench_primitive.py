"""Benchmark: build the default primitive set (paper Figure 2) and time SPlisHSPlasH in the same run.

Prints one JSON object. Goals (issue 2, 2-core machine): default primitive under 20 s (the paper: 458.2 s on a
Pentium 4); at least half of SPlisHSPlasH's particle-steps per second; peak simulation memory (beyond the stored
frames) at most 88 bytes per particle + 4 bytes per voxel, everything traced included. Compare timings only
within one run: the machines are shared.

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
import numpy as np

from cumuliform.primitive.simulate import PrimitiveSimulation, simulate_primitive


def warm_up() -> None:
    """Load (or compile) every kernel before measuring: a first call's compilation allocates Python objects that
    tracemalloc would count, and a tiny emission run never compresses enough to reach the pressure kernels."""
    simulate_primitive(PrimitiveParams(particles=300, frames=5))
    sim = PrimitiveSimulation(PrimitiveParams(particles=1000), emit=False)
    g = (np.arange(10) - 4.5) * sim.params.spacing_m * 0.85
    block = np.stack(np.meshgrid(g, g, g + 1000.0, indexing="ij"), axis=-1).reshape(-1, 3)
    te, qe = sim.environment(block[:, 2])
    sim.place(block, te, qe)
    sim.step(1.0)


def measure_cumuliform(particles: int, frames: int) -> dict:
    """Time the default primitive and trace its peak memory beyond the stored frames."""
    warm_up()
    params = PrimitiveParams(particles=particles, frames=frames)
    tracemalloc.start()
    started = time.perf_counter()
    primitive = simulate_primitive(params)
    wall = time.perf_counter() - started
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    stored = sum(a.nbytes for a in (primitive.positions, primitive.cloud_water, primitive.temperature,
                                    primitive.birth_frame))
    stats = primitive.stats
    state = peak - stored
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
        "stored_frames_bytes": stored,
        "peak_state_bytes": state,
        "particle_buffer_bytes_per_particle":
            PrimitiveSimulation(PrimitiveParams(particles=1), emit=False).particles.bytes_per_particle(),
        "max_voxels": stats["max_voxels"],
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
                        "memory_within_88_per_particle_plus_4_per_voxel":
                            ours["peak_state_bytes"] <= ours["memory_budget_bytes"]}}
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
