"""Benchmark: export time and bytes per frame for the last step of a preset (fig5: about 4.5 million particles).

Prints one JSON object: for OpenVDB (float, half) the density of the frame on the animation grid; for PLY, npz
and USD the frame's particle cache. Run: python benchmarks/bench_export.py [--preset fig5]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cumuliform import default_primitive
from cumuliform.export.particles import step_attributes, write_npz, write_ply, write_usd_points
from cumuliform.export.vdb import write_vdb
from cumuliform.frames import simulation_grid
from cumuliform.hybrid import HybridSimulation
from cumuliform.scene import load_scene
from cumuliform.volume import step_density


def timed(work) -> float:
    started = time.perf_counter()
    work()
    return time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="fig5")
    args = parser.parse_args()
    scene = load_scene(args.preset)
    sim = HybridSimulation.build(scene, primitive=default_primitive())
    step = sim.steps
    grid = simulation_grid(sim, [step], scene.render.max_voxels)
    cloud = sim.step(step)
    density = step_density(cloud, grid, ceiling=sim.max_cloud_water()).density
    attributes = step_attributes(cloud)
    rows = {}
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder)
        jobs = {
            "vdb_float": (out / "d.vdb", lambda p: write_vdb(p, {"density": density}, grid=grid)),
            "vdb_half": (out / "h.vdb", lambda p: write_vdb(p, {"density": density}, grid=grid, half=True)),
            "ply": (out / "p.ply", lambda p: write_ply(p, attributes)),
            "npz": (out / "p.npz", lambda p: write_npz(p, attributes)),
            "usd_one_frame": (out / "p.usdc", lambda p: write_usd_points(p, [(float(step), attributes)])),
        }
        for name, (path, write) in jobs.items():
            seconds = timed(lambda: write(path))
            rows[name] = {"seconds": round(seconds, 3), "bytes": path.stat().st_size}
    particles = cloud.n_particles
    for name in ("ply", "npz", "usd_one_frame"):
        rows[name]["bytes_per_particle"] = round(rows[name]["bytes"] / particles, 2)
    active = int(np.count_nonzero(density))
    for name in ("vdb_float", "vdb_half"):
        rows[name]["bytes_per_active_voxel"] = round(rows[name]["bytes"] / max(active, 1), 2)
    print(json.dumps({"benchmark": "export", "preset": args.preset, "step": step, "particles": particles,
                      "grid_shape_zyx": list(grid.shape), "active_voxels": active, "exports": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
