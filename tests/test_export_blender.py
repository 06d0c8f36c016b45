"""An exported OpenVDB frame opens in Blender (Debian's, headless) and renders a non-empty picture with Cycles."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cumuliform.export.vdb import write_vdb
from cumuliform.grid import GridSpec

BLENDER = shutil.which("blender")
SCRIPT = Path(__file__).parent / "blender" / "render_vdb.py"

if BLENDER is None:
    if os.environ.get("CI"):
        raise RuntimeError("CI must have Blender (Debian's blender package; .ci/run installs it)")
    pytest.skip("Blender is not installed (apt-get install blender)", allow_module_level=True)


def test_blender_imports_and_renders_an_exported_frame(tmp_path):
    n = 48
    z, y, x = np.mgrid[0:n, 0:n, 0:n]
    blob = np.exp(-((x - 24) ** 2 + (y - 24) ** 2 + (z - 20) ** 2) / (2 * 8.0 ** 2))
    density = (2e-3 * blob * (blob > 0.05)).astype(np.float32)
    grid = GridSpec(origin=(-1200.0, -1200.0, 500.0), voxel_size=50.0, shape=density.shape)
    vdb = write_vdb(tmp_path / "cloud_0001.vdb", {"density": density}, grid=grid) and tmp_path / "cloud_0001.vdb"
    out = tmp_path / "render.png"
    run = subprocess.run([BLENDER, "-b", "--factory-startup", "--python", str(SCRIPT), "--", str(vdb), str(out)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    line = next(l for l in run.stdout.splitlines() if l.startswith("CUMULIFORM_JSON "))
    found = json.loads(line.split(" ", 1)[1])
    assert "density" in found["grids"]
    # Blender places the volume where the file says, in world metres, z up: its box (whole 8^3 leaf nodes of
    # voxel centres) holds the active voxels' centres and ends within one leaf of them
    active = np.argwhere(density > 0)[:, ::-1]  # (i, j, k) = (x, y, z) indices
    lo_active = grid.origin + (active.min(axis=0) + 0.5) * grid.voxel_size
    hi_active = grid.origin + (active.max(axis=0) + 0.5) * grid.voxel_size
    leaf = 8 * grid.voxel_size
    assert np.all(np.asarray(found["lo"]) <= lo_active + 1e-3) and np.all(np.asarray(found["lo"]) > lo_active - leaf)
    assert np.all(np.asarray(found["hi"]) >= hi_active - 1e-3) and np.all(np.asarray(found["hi"]) < hi_active + leaf)
    image = np.asarray(Image.open(out).convert("L"), np.float64)
    assert image.shape == (60, 80)
    assert image.max() > 20 and image.std() > 3  # the lit cloud against the black world
