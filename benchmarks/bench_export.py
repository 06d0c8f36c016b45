"""Benchmark: export time and bytes per frame for the last step of a preset (fig5: about 4.5 million particles).

Prints one JSON object: for OpenVDB the frame's density on the animation grid, float and half, uncompressed and
zip, without and with the vel grid (and what computing the velocity costs: the particles' field, the three
water-weighted means, the padding around the cloud); for PLY, npz and USD the frame's particle cache; and the
run's USD stage (volume, points, sun, sky, camera) for a few frames. Every timing is the best of ``--repeat``
runs, in this process, one after another.

Run: python benchmarks/bench_export.py [--preset fig5] [--repeat 3] [--step S] > benchmarks/export_fig5_result.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
from pathlib import Path

import numba
import numpy as np

from cumuliform import default_primitive
from cumuliform.export.particles import step_attributes, write_npz, write_ply, write_usd_points
from cumuliform.export.registry import choose_outputs
from cumuliform.export.vdb import VELOCITY_PAD_MAX_VOXELS, pad_velocity, write_vdb
from cumuliform.frames import simulation_grid
from cumuliform.hybrid import HybridSimulation
from cumuliform.run import RunOptions, run_scene
from cumuliform.scene import load_scene
from cumuliform.volume import SplatWorkspace, splat, step_density, weighted_mean
from timing import best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="fig5")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--step", type=int, help="the step to export (default: the last)")
    args = parser.parse_args()
    scene = load_scene(args.preset)
    sim = HybridSimulation.build(scene, primitive=default_primitive())
    step = sim.steps if args.step is None else args.step
    grid = simulation_grid(sim, [step], scene.render.max_voxels)
    cloud = sim.step(step)
    density = step_density(cloud, grid, ceiling=sim.max_cloud_water()).density
    attributes = step_attributes(cloud)
    rows: dict[str, dict] = {}

    # the velocity: the particles' field (two neighbouring steps evaluated and matched), the means, the padding
    field_s = best(lambda: sim.mapper._velocity(cloud, None), args.repeat)
    velocity = cloud.velocity
    workspace = SplatWorkspace(numba.get_num_threads(), grid.n_voxels)
    total = splat(cloud.positions, cloud.weights, grid, workspace=workspace)  # a frame has it from its density

    def mean_velocity() -> np.ndarray:  # as a run's frame computes it (FrameEvaluation.mean)
        return np.stack([weighted_mean(cloud.positions, cloud.weights, np.ascontiguousarray(velocity[:, a]), grid,
                                       workspace=workspace, total=total) for a in range(3)], axis=-1)

    mean_s = best(mean_velocity, args.repeat)
    mean = mean_velocity()
    speed = float(np.linalg.norm(mean, axis=-1).max())
    reach = min(VELOCITY_PAD_MAX_VOXELS, max(1, math.ceil(speed * cloud.dt_s / grid.voxel_size)))
    vel = pad_velocity(mean, density, reach)
    pad_s = best(lambda: pad_velocity(mean, density, reach), args.repeat)
    rows["velocity"] = {"field_seconds": round(field_s, 3), "three_means_seconds": round(mean_s, 3),
                        "pad_seconds": round(pad_s, 3), "pad_voxels": reach, "max_speed_m_s": round(speed, 2),
                        "vel_active_voxels": int(np.count_nonzero(np.any(vel != 0, axis=-1)))}

    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder)
        for half in (False, True):
            for zipped in (False, True):
                for with_vel in (False, True):
                    name = f"vdb_{'half' if half else 'float'}{'_zip' if zipped else ''}{'_vel' if with_vel else ''}"
                    grids = {"density": density, **({"vel": vel} if with_vel else {})}
                    path = out / f"{name}.vdb"
                    seconds = best(lambda: write_vdb(path, grids, grid=grid, half=half,
                                                     compression="zip" if zipped else "none"), args.repeat)
                    rows[name] = {"seconds": round(seconds, 3), "bytes": path.stat().st_size}
        particle_jobs = {
            "ply": (out / "p.ply", lambda p: write_ply(p, attributes)),
            "npz": (out / "p.npz", lambda p: write_npz(p, attributes)),
            "usd_one_frame": (out / "p.usdc", lambda p: write_usd_points(p, [(float(step), attributes)])),
        }
        for name, (path, write) in particle_jobs.items():
            rows[name] = {"seconds": round(best(lambda: write(path), args.repeat), 3), "bytes": path.stat().st_size}
            rows[name]["bytes_per_particle"] = round(rows[name]["bytes"] / cloud.n_particles, 2)

        # the USD stage of a short run's last frames: what finish() adds after the frames (stitching, volume, view)
        stage_steps = 4
        params = dataclasses.replace(scene.render, start_step=step - stage_steps + 1, end_step=step, every_steps=1,
                                     width=160, height=90)
        run = out / "run"
        outputs = tuple(choose_outputs(["usd"], {"grids": ("density", "velocity")}))
        run_scene(scene, run, RunOptions(render=params, outputs=outputs, gif=False), simulation=sim)
        usd_stage = next(o for o in outputs if o.name == "usd")
        frames = list(range(step - stage_steps + 1, step + 1))
        stage_s = best(lambda: usd_stage.finish(frames, run, params.fps), args.repeat)
        rows["usd_stage"] = {"frames": stage_steps, "seconds": round(stage_s, 3),
                             "bytes": sum((run / f).stat().st_size for f in usd_stage.run_files())}
    active = int(np.count_nonzero(density))
    for name, row in rows.items():
        if name.startswith("vdb_"):
            row["bytes_per_active_voxel"] = round(row["bytes"] / max(active, 1), 2)
    print(json.dumps({"benchmark": "export", "preset": args.preset, "step": step, "particles": cloud.n_particles,
                      "grid_shape_zyx": list(grid.shape), "voxel_size_m": round(float(grid.voxel_size), 2),
                      "active_voxels": active, "repeat": args.repeat, "exports": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
