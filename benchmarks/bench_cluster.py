"""Benchmark: frames per minute of a render-bound run, serial and on 1 and 2 local Dask workers.

Prints one JSON object. Goals (issue 6, 2-core machine): 2 local workers render at least 1.7x the frames per
minute of 1 worker, and the Dask path with 1 worker is less than 10 % slower than the plain serial path with one
thread. Every configuration renders the same frames of the same simulation (built once here), each into its own
folder; their files are checked to be byte-identical. The configurations run in turn, ``--repeat`` rounds, and
each keeps its best round (the machine is shared: a round can be slowed by other work). Frames per minute are given two ways: over the whole frame
phase (cluster start and the shipping of the simulation included, fixed costs a longer run spreads thinner), and
steady (those fixed costs left out). The serial run with all cores is shown for reference.

    python benchmarks/bench_cluster.py                 # fig5, 32 frames at 1280x720, 2 rounds
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

from cumuliform import default_primitive
from cumuliform.cluster import ClusterOptions, available_cores
from cumuliform.hybrid import HybridSimulation
from cumuliform.run import RunOptions, run_scene
from cumuliform.scene import load_scene


def files_of(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted((folder / "frames").glob("*.png"))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="fig5")
    parser.add_argument("--frames", type=int, default=32, help="frames to render per configuration")
    parser.add_argument("--repeat", type=int, default=2, help="rounds over all configurations")
    parser.add_argument("--resolution", default="1280x720")
    args = parser.parse_args()
    scene = load_scene(args.preset)
    sim = HybridSimulation.build(scene, primitive=default_primitive())
    width, height = (int(v) for v in args.resolution.split("x"))
    every = 2
    params = dataclasses.replace(scene.render, width=width, height=height, every_steps=every,
                                 start_step=sim.steps - every * (args.frames - 1), end_step=sim.steps)
    configurations = {
        "serial_1_thread": RunOptions(params, gif=False, threads=1),
        "dask_1_worker": RunOptions(params, gif=False, cluster=ClusterOptions(workers=1, threads_per_worker=1)),
        "dask_2_workers": RunOptions(params, gif=False, cluster=ClusterOptions(workers=2, threads_per_worker=1)),
        "serial_all_cores": RunOptions(params, gif=False, threads=available_cores()),
    }
    results: dict[str, dict] = {}
    pictures: dict[str, dict[str, bytes]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-cluster-") as temp:
        warm = dataclasses.replace(params, start_step=sim.steps, width=64, height=36)
        run_scene(scene, Path(temp) / "warm", RunOptions(warm, gif=False, threads=1), simulation=sim)  # compile
        for round_ in range(args.repeat):
            for name, options in configurations.items():
                out = Path(temp) / f"{name}_{round_}"
                stats = run_scene(scene, out, options, simulation=sim).stats["render"]
                if name in results and results[name]["frames_wall_s"] <= stats["frames_wall_s"]:
                    continue
                fixed = stats["cluster_start_s"] + stats["ship_job_s"]
                results[name] = {
                    "round": round_,
                    "frames": stats["rendered_now"],
                    "frames_wall_s": round(stats["frames_wall_s"], 3),
                    "cluster_start_s": round(stats["cluster_start_s"], 3),
                    "ship_job_s": round(stats["ship_job_s"], 3),
                    "frames_per_minute": round(stats["frames_per_minute"], 2),
                    "steady_frames_per_minute": round(60.0 * stats["rendered_now"]
                                                      / (stats["frames_wall_s"] - fixed), 2),
                }
                pictures[name] = files_of(out)
    reference = pictures["serial_1_thread"]
    one, two, serial = results["dask_1_worker"], results["dask_2_workers"], results["serial_1_thread"]
    report = {
        "benchmark": "cluster", "preset": args.preset, "resolution": [width, height], "frames": args.frames,
        "cores": available_cores(), "configurations": results,
        "identical_bytes": all(p == reference for p in pictures.values()),
        "speedup_2_vs_1_worker": round(two["frames_per_minute"] / one["frames_per_minute"], 3),
        "speedup_2_vs_1_worker_steady": round(two["steady_frames_per_minute"] / one["steady_frames_per_minute"], 3),
        "dask_overhead_vs_serial": round(serial["frames_per_minute"] / one["frames_per_minute"] - 1, 4),
        "dask_overhead_vs_serial_steady": round(serial["frames_per_minute"] / one["steady_frames_per_minute"] - 1, 4),
        "goals": {"speedup_2_vs_1_worker": ">= 1.7", "dask_overhead_vs_serial": "< 0.10"},
    }
    json.dump(report, sys.stdout, indent=2)
    print()
    return 0 if report["identical_bytes"] else 1


if __name__ == "__main__":
    sys.exit(main())
