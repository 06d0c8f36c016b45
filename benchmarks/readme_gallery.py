"""The README's preset gallery (docs/images/presets_gallery.png): fig1, fig6, fig8 and fig9 at their last step,
640 x 360 each, rendered as ``cumuliform run`` renders a frame (each preset's camera, sky, exposure and default
render settings), two by two. Prints each panel's render time as JSON lines.

    python benchmarks/readme_gallery.py [--out docs/images/presets_gallery.png]

The README's other rendered pictures come from its quick start: ``cumuliform run fig7a --out out/fig7a`` writes
``contact_sheet.png`` (docs/images/fig7a_contact_sheet.png) and ``frames/frame_00500.png``
(docs/images/fig7a_frame_500.png).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numba
import numpy as np
from PIL import Image

from cumuliform.frames import FrameEvaluation, FrameJob
from cumuliform.hybrid import HybridSimulation
from cumuliform.scene import load_scene
from cumuliform.volume import SplatWorkspace

PRESETS = ("fig1", "fig6", "fig8", "fig9")
"""Left to right, top to bottom: a field from the air, a congestus tower, cumulonimbus with anvils, a
fair-weather sky from the ground."""


def last_frame(name: str, width: int, height: int) -> tuple[np.ndarray, dict[str, float]]:
    """(8-bit RGB, seconds spent on "splat" and "render") of preset ``name``'s last step."""
    scene = load_scene(name)
    sim = HybridSimulation.build(scene)
    job = FrameJob.for_steps(sim, [sim.steps], replace(scene.render, width=width, height=height), (), "gallery")
    threads = numba.get_num_threads()
    grids = (np.empty(job.grid.shape, np.float32), np.empty(job.grid.shape, np.float32))
    frame = FrameEvaluation(job, sim.step(sim.steps), threads, SplatWorkspace(threads, job.grid.n_voxels), grids)
    rgb = frame.rgb8()
    return rgb, frame.timings


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/images/presets_gallery.png")
    parser.add_argument("--size", default="640x360", help="one panel's WxH")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    sheet = Image.new("RGB", (2 * width, 2 * height))
    for i, name in enumerate(PRESETS):
        rgb, timings = last_frame(name, width, height)
        sheet.paste(Image.fromarray(rgb), ((i % 2) * width, (i // 2) * height))
        print(json.dumps({"preset": name, **{k: round(v, 3) for k, v in timings.items()}}))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out, optimize=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
