"""Benchmark: splat and render the last step of fig5 (about 4.5 million particles), and Mitsuba at equal error.

Prints one JSON object. Goals (issue 4, 2-core machine): splat + render under 2 s per frame at 1280x720, and at
least 10x faster than Mitsuba at equal error. The equal-error comparison runs in single scattering (the mode in
which cumuliform's renderer is validated against Mitsuba, tests/test_render_mitsuba.py) at a reduced resolution
(--mitsuba-resolution, default 160x90) so that a Mitsuba reference fits in minutes here: the reference is two
independent renders, both errors are measured against the noise-free reference (noise removed in quadrature),
and Mitsuba is timed at doubling sample counts until its error falls to cumuliform's.

    python benchmarks/bench_render.py                  # --no-mitsuba to time cumuliform only
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numba
import numpy as np

from cumuliform import default_primitive
from cumuliform.hybrid import HybridSimulation
from cumuliform.render import Camera, RenderSettings, render
from cumuliform.scene import load_scene
from cumuliform.volume import FrameBuffers, animation_grid, cloud_water_ceiling, frame_density


def best_of(repeat: int, work) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeat):
        started = time.perf_counter()
        result = work()
        times.append(time.perf_counter() - started)
    return min(times), result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="fig5")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-mitsuba", action="store_true")
    parser.add_argument("--mitsuba-resolution", default="160x90")
    parser.add_argument("--reference-spp", type=int, default=256)
    args = parser.parse_args()
    scene = load_scene(args.preset)
    sim = HybridSimulation.build(scene, primitive=default_primitive())
    step = sim.steps
    grid = animation_grid(sim, [step], max_voxels=scene.render.max_voxels)
    buffers = FrameBuffers.for_simulation(sim)
    density = np.empty(grid.shape, np.float32)
    ceiling = cloud_water_ceiling(sim)
    threads = numba.get_num_threads()

    def splat():
        return frame_density(sim, step, grid, threads, buffers, out=density, ceiling=ceiling)

    splat()  # compile / warm the buffers
    splat_s, _ = best_of(args.repeat, splat)
    params = scene.render
    sun, sky, ground = params.lights()
    camera = Camera.view(grid, "side", width=1280, height=720)
    settings = params.settings(threads)
    render(density, grid, camera.with_size(64, 36), sun, sky, ground, "physical", settings)
    render_s, _ = best_of(args.repeat, lambda: render(density, grid, camera, sun, sky, ground, "physical", settings))
    paper_s, _ = best_of(args.repeat, lambda: render(density, grid, camera, sun, sky, ground, "paper", settings))
    result = {
        "benchmark": "render", "preset": args.preset, "step": step,
        "cloud_particles": sim.mapper.count(step), "grid_shape_zyx": list(grid.shape),
        "voxel_size_m": float(grid.voxel_size), "threads": threads, "resolution": [1280, 720],
        "splat_s": round(splat_s, 4), "render_physical_s": round(render_s, 4), "render_paper_s": round(paper_s, 4),
        "splat_plus_render_s": round(splat_s + render_s, 4),
        "goals": {"splat_plus_render_under_2_s": splat_s + render_s < 2.0},
    }
    if not args.no_mitsuba:
        result["mitsuba"] = equal_error(density, grid, camera, sun, args)
        result["goals"]["at_least_10x_faster_than_mitsuba"] = result["mitsuba"]["speedup"] >= 10.0
    print(json.dumps(result, indent=2))
    return 0


def equal_error(density, grid, camera, sun, args) -> dict:
    """Mitsuba's time to reach cumuliform's error, both measured against the noise-free reference.

    The reference is two independent Mitsuba renders (``error_vs_reference``): their difference measures its own
    noise, which is removed in quadrature (``corrected``), so a noisy reference does not inflate either error.
    """
    from cumuliform.render.mitsuba_reference import choose_variant, error_vs_reference, render_mitsuba

    width, height = (int(v) for v in args.mitsuba_resolution.split("x"))
    small = camera.with_size(width, height)
    single = RenderSettings(multiple_scattering=False, threads=numba.get_num_threads())
    exposure = 16.0  # single scattering without sky is dim (as in tests/test_render_mitsuba.py)
    variant = choose_variant()

    def mitsuba(spp: int, seed: int) -> np.ndarray:
        return render_mitsuba(density, grid, small, sun, single, max_depth=2, spp=spp, seed=seed, variant=variant)

    started = time.perf_counter()
    halves = (mitsuba(args.reference_spp, 1), mitsuba(args.reference_spp, 2))
    reference_s = time.perf_counter() - started
    ours_s, ours = best_of(args.repeat, lambda: render(density, grid, small, sun, None, None, "physical", single))
    ours_error = error_vs_reference(ours, halves, exposure)
    target = ours_error["corrected"]
    ladder = []
    spp = 1
    while spp <= args.reference_spp:
        started = time.perf_counter()
        image = mitsuba(spp, 100 + spp)
        seconds = time.perf_counter() - started
        error = error_vs_reference(image, halves, exposure)["corrected"]
        ladder.append({"spp": spp, "seconds": round(seconds, 3), "corrected_relative_rmse": round(error, 4)})
        if error <= target:
            break
        spp *= 2
    reached = next((row for row in ladder if row["corrected_relative_rmse"] <= target), None)
    mitsuba_s = reached["seconds"] if reached else ladder[-1]["seconds"]
    return {"variant": variant, "resolution": [width, height], "reference_spp": 2 * args.reference_spp,
            "reference_s": round(reference_s, 2), "reference_noise": round(ours_error["noise"], 4),
            "cumuliform_s": round(ours_s, 4), "cumuliform_error": {k: round(v, 4) for k, v in ours_error.items()},
            "ladder": ladder, "mitsuba_s_at_equal_error": round(mitsuba_s, 3),
            "reached_equal_error": reached is not None,
            "speedup": round(mitsuba_s / ours_s, 1), "speedup_is_a_lower_bound": reached is None}


if __name__ == "__main__":
    sys.exit(main())
