"""Render timing on a cloud-like 256 x 256 x 128 grid at 1280 x 720: ``python -m cumuliform.render.benchmark``.

Prints one JSON object: per view and shading the wall time of ``render`` (best of ``--repeat`` after a warm-up
that compiles the kernels) and of its stages, the thread count, and the content of the grid. The grid is
``synthetic_cumulus_field``: a field of cumulus clouds with flat bases, cauliflower tops and 1/f noise, 50 m voxels
(12.8 x 12.8 x 6.4 km), a stand-in for a splatted frame of the hybrid simulation.
"""

from __future__ import annotations

import argparse
import json
import time

import numba
import numpy as np

from cumuliform.render import kernels
from cumuliform.render.camera import Camera
from cumuliform.render.lights import Ground, Sky, Sun
from cumuliform.render.renderer import RenderSettings, _sweep, render

__all__ = ["synthetic_cumulus_field", "main"]


class _Grid:
    def __init__(self, origin: np.ndarray, voxel_size: float, shape: tuple[int, int, int]) -> None:
        self.origin = origin
        self.voxel_size = voxel_size
        self.shape = shape


def synthetic_cumulus_field(shape: tuple[int, int, int] = (128, 256, 256), voxel_size: float = 50.0,
                            clouds: int = 28, seed: int = 0) -> tuple[np.ndarray, _Grid]:
    """(density (nz, ny, nx) float32 in kg/kg, grid) of a cumulus field: each cloud is a union of 3-6 spheres
    above a flat base at 1.0-1.2 km, q_c up to about 2 g/kg growing with height above the base, eroded by 1/f
    noise at its edges."""
    rng = np.random.default_rng(seed)
    nz, ny, nx = shape
    h = voxel_size
    # 1/f noise, periodic, unit variance
    k = [np.fft.fftfreq(n) for n in shape]
    kz, ky, kx = np.meshgrid(*k, indexing="ij", sparse=True)
    kk = np.sqrt(kz**2 + ky**2 + kx**2)
    kk[0, 0, 0] = 1.0
    spectrum = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / kk**1.4
    spectrum[0, 0, 0] = 0.0
    noise = np.fft.ifftn(spectrum).real.astype(np.float32)
    noise /= noise.std()
    z = (np.arange(nz, dtype=np.float32) + 0.5) * h
    y = (np.arange(ny, dtype=np.float32) + 0.5) * h
    x = (np.arange(nx, dtype=np.float32) + 0.5) * h
    shape_field = np.full(shape, -1.0, dtype=np.float32)  # 1 - (r / R)^2 of the nearest sphere; < 0 outside
    base = np.full(shape[1:], np.inf, dtype=np.float32)
    for _ in range(clouds):
        cx, cy = rng.uniform(0.1, 0.9) * nx * h, rng.uniform(0.1, 0.9) * ny * h
        zb = rng.uniform(1000.0, 1200.0)
        width = rng.uniform(400.0, 1300.0)
        tall = rng.uniform(0.6, 2.5) * width
        for _ in range(int(rng.integers(3, 7))):
            r = width * rng.uniform(0.45, 0.8)
            sx = cx + rng.uniform(-0.6, 0.6) * width
            sy = cy + rng.uniform(-0.6, 0.6) * width
            sz = zb + rng.uniform(0.3, 1.0) * tall - 0.3 * r
            i0, i1 = max(int((sx - r) / h), 0), min(int((sx + r) / h) + 1, nx)
            j0, j1 = max(int((sy - r) / h), 0), min(int((sy + r) / h) + 1, ny)
            k0, k1 = max(int((zb - h) / h), 0), min(int((sz + r) / h) + 1, nz)
            if i0 >= i1 or j0 >= j1 or k0 >= k1:
                continue
            dz = (z[k0:k1, None, None] - sz) / r
            dy = (y[None, j0:j1, None] - sy) / r
            dx = (x[None, None, i0:i1] - sx) / r
            f = 1.0 - (dx * dx + dy * dy + dz * dz)
            np.maximum(shape_field[k0:k1, j0:j1, i0:i1], f, out=shape_field[k0:k1, j0:j1, i0:i1])
            base[j0:j1, i0:i1] = np.minimum(base[j0:j1, i0:i1], zb)
    above = np.clip((z[:, None, None] - base[None]) / 1500.0, 0.0, 1.0)
    density = 2.0e-3 * np.clip(shape_field + 0.15 * noise, 0.0, 0.3) / 0.3 * (0.3 + 0.7 * above)
    density[z[:, None, None] < base[None]] = 0.0
    density = density.astype(np.float32)
    return density, _Grid(np.zeros(3), h, shape)


def _best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=720)
    args = parser.parse_args(argv)
    numba.set_num_threads(args.threads)
    t = time.perf_counter()
    density, grid = synthetic_cumulus_field()
    t_make = time.perf_counter() - t
    sun, sky, ground = Sun(), Sky(), Ground()
    settings = RenderSettings(threads=args.threads)
    result: dict[str, object] = {
        "grid": list(density.shape), "voxel_size_m": grid.voxel_size, "threads": args.threads,
        "image": [args.width, args.height], "occupied_fraction": float((density > 0).mean()),
        "max_qc_kg_per_kg": float(density.max()), "make_grid_s": round(t_make, 3), "renders_s": {},
    }
    # stages
    k = settings.extinction_per_qc
    render(density, grid, Camera.view(grid, "side", 64, 36, density=density), sun, sky, ground)  # compile
    result["sweep_sun_s"] = round(_best(lambda: _sweep(density, k, grid.voxel_size, sun.direction), args.repeat), 4)
    result["columns_s"] = round(
        _best(lambda: kernels.column_optical_depth(density, k, grid.voxel_size), args.repeat), 4)
    result["occupancy_s"] = round(_best(lambda: kernels.occupancy(density, kernels.BRICK), args.repeat), 4)
    renders: dict[str, float] = {}
    for view in ("side", "above", "below"):
        camera = Camera.view(grid, view, args.width, args.height, density=density)
        for shading in ("physical", "paper"):
            renders[f"{view}/{shading}"] = round(_best(
                lambda: render(density, grid, camera, sun, sky, ground, shading=shading, settings=settings),
                args.repeat), 3)
    result["renders_s"] = renders
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
