"""Benchmark: evaluate the cloud particles of every step of a preset, against NumPy copying the same bytes.

Prints one JSON object. Goals (issue 3, 2-core machine, --preset fig5): all 612 steps in at most 2x the time NumPy
takes to copy the same number of bytes and under 5 s (the paper: 559 s); peak memory at most 16 bytes per cloud
particle of the largest step plus a stated fixed overhead, independent of the number of steps.

    python benchmarks/bench_hybrid.py --preset fig5
    python benchmarks/bench_hybrid.py --preset fig5 --scale 10     # ten times the vapour: ~45 M particles
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import sys
import time
import tracemalloc

import numpy as np

from cumuliform.hybrid import HybridSimulation
from cumuliform.scene import load_scene


def evaluate_all(sim: HybridSimulation, buffers) -> tuple[float, int]:
    started = time.perf_counter()
    total = 0
    for t in range(sim.steps + 1):
        total += sim.step(t, buffers).n_particles
    return time.perf_counter() - started, total


def copy_reference(counts: np.ndarray, buffer: np.ndarray) -> float:
    """NumPy copying, step by step, as many float32 xyz values as the mapping writes (same sizes, same calls)."""
    source = np.random.default_rng(0).random(buffer.size, dtype=np.float32)
    started = time.perf_counter()
    for n in counts:
        np.copyto(buffer[: 3 * n], source[: 3 * n])
    return time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="fig5")
    parser.add_argument("--scale", type=float, default=1.0, help="multiply the vapour particles per cell")
    parser.add_argument("--repeat", type=int, default=3, help="best of this many timings of each")
    args = parser.parse_args()
    scene = load_scene(args.preset)
    if args.scale != 1.0:
        a = scene.atmosphere
        scene = dataclasses.replace(scene, atmosphere=dataclasses.replace(
            a, Wp_min=a.Wp_min * args.scale, Wp_max=a.Wp_max * args.scale))
    tracemalloc.start()
    sim = HybridSimulation.build(scene)
    fixed_traced, _ = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    counts = sim.genealogy.cloud_counts.sum(axis=1)
    largest = int(counts.max())
    sim.step(sim.steps)  # load the compiled kernel before timing
    buffers = sim.step_buffers()
    # timed untraced: tracemalloc hooks every allocation, and the per-step Python (small per-copy arrays) ran
    # 1.3-1.7x slower under it than without (the copy reference was always timed untraced)
    times = [evaluate_all(sim, buffers)[0] for _ in range(args.repeat)]
    del buffers
    tracemalloc.start()  # the memory of evaluating: the reused buffers and whatever a step allocates
    before_eval, _ = tracemalloc.get_traced_memory()
    buffers = sim.step_buffers()
    traced_s, total = evaluate_all(sim, buffers)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    per_particle = (peak - before_eval) / largest
    buffer = buffers.get("positions", 3)
    reference = min(copy_reference(counts, buffer) for _ in range(args.repeat))
    best = min(times)
    result = {
        "benchmark": "hybrid",
        "preset": args.preset,
        "scale": args.scale,
        "steps": sim.steps,
        "cloud_particles_last_step": int(counts[-1]),
        "cloud_particles_largest_step": largest,
        "cloud_particles_all_steps": total,
        "bytes_written": total * 12,
        "evaluate_all_steps_s": round(best, 3),
        "evaluate_all_steps_s_runs": [round(t, 3) for t in times],
        "evaluate_all_steps_under_tracemalloc_s": round(traced_s, 3),
        "numpy_copy_same_bytes_s": round(reference, 3),
        "ratio_to_copy": round(best / reference, 2),
        "forward_pass_s": {k: round(v, 4) for k, v in sim.timings_s.items()},
        "evaluation_peak_bytes": peak - before_eval,
        "bytes_per_particle_of_largest_step": round(per_particle, 2),
        "fixed_overhead_traced_bytes": fixed_traced,
        "fixed_overhead_primitive_file_bytes": int(sum(p.positions.nbytes for p in sim.primitives)),
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "goals": {"at_most_2x_copy": best <= 2 * reference, "under_5_s": best < 5.0,
                  "at_most_16_bytes_per_particle": per_particle <= 16.0},
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
