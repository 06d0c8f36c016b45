"""Benchmark: Numba's threading layers on cumuliform's frame kernels (why ``_threading.py`` picks ``workqueue``).

Each layer runs in its own process (Numba fixes its layer at the first parallel launch): the last step of a
preset is evaluated, splatted and rendered (builtin renderer, the preset's [render] settings at 1280x720), best of
``--repeat``; the layers alternate over ``--rounds`` rounds so that the machine's load falls on all of them alike.
Prints one JSON object. Run: python benchmarks/bench_threading.py [--preset fig5]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

WORKER = r"""
import dataclasses, json, sys, time
import numba
from cumuliform import default_primitive
from cumuliform.export.registry import choose_outputs
from cumuliform.frames import FrameJob
from cumuliform.hybrid import HybridSimulation
from cumuliform.scene import load_scene

preset, repeat = sys.argv[1], int(sys.argv[2])
scene = load_scene(preset)
sim = HybridSimulation.build(scene, primitive=default_primitive())
params = dataclasses.replace(scene.render, width=1280, height=720)
job = FrameJob.for_steps(sim, [sim.steps], params, tuple(choose_outputs([])), "bench")
import tempfile
with tempfile.TemporaryDirectory() as folder:
    job.write(sim.steps, ["png"], __import__("pathlib").Path(folder))  # compile / load the kernels
    best = {}
    for _ in range(repeat):
        spent = job.write(sim.steps, ["png"], __import__("pathlib").Path(folder))
        for part, seconds in spent.items():
            best[part] = min(best.get(part, seconds), seconds)
print(json.dumps({"layer": numba.threading_layer(), "threads": numba.get_num_threads(), **best}))
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="fig5")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--layers", default="workqueue,omp")
    args = parser.parse_args()
    results: dict[str, dict[str, float]] = {}
    for _ in range(args.rounds):
        for layer in args.layers.split(","):
            env = {**os.environ, "NUMBA_THREADING_LAYER": layer}
            done = subprocess.run([sys.executable, "-c", WORKER, args.preset, str(args.repeat)], env=env,
                                  capture_output=True, text=True, check=True)
            row = json.loads(done.stdout.strip().splitlines()[-1])
            held = results.setdefault(layer, {})
            for part in ("splat", "render", "exports"):
                held[part] = round(min(held.get(part, row[part]), row[part]), 4)
            held["threads"] = row["threads"]
    reference = results[args.layers.split(",")[0]]
    report = {"benchmark": "threading", "preset": args.preset, "layers": results,
              "frame_s": {layer: round(r["splat"] + r["render"], 4) for layer, r in results.items()},
              "relative_to_" + args.layers.split(",")[0]: {
                  layer: round((r["splat"] + r["render"]) / (reference["splat"] + reference["render"]), 3)
                  for layer, r in results.items()}}
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
