"""Benchmark: the clear-sky model's table builds and per-frame lookups at 1280x720 (render/sky.py).

Prints one JSON object (seconds, best of ``--repeat`` after a warm-up that compiles): the sun- and camera-free
tables (``Atmosphere``), the per-view tables (``Atmosphere.view``: sky view, aerial perspective, skylight), and per
frame: the background for every pixel, the aerial perspective for every pixel (NumPy API), the same two lookups
per pixel inside one @njit kernel (what the ray-marcher pays), and the table-free march of every 16th pixel's ray.
Reference in the same run: an @njit kernel that only normalises each pixel's direction and takes its asin and
atan2 (the floor of any direction lookup). Run: python benchmarks/bench_sky.py [--threads N]

``--pictures DIR`` instead renders the clouds under the sky for docs/rendering.md section 10 into
``DIR/sky_clouds.png`` (each scene's last step, 640 x 360 panels, default render settings) and prints each
panel's render time: fig7a from the side at sun elevations 40, 10 and 2 degrees (the preset's azimuth, the sun
behind the camera), the same 40-degree frame under the uniform sky (the look before the [sky] table), fig7a
toward a 6-degree sun, and fig1 from the ground at eye height (40 degrees). Each panel is exposed so that its
brightest cloud is a bright grey (1 / the 99th percentile of luminance; printed in the panel).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from functools import partial
from pathlib import Path

import numba
import numpy as np
from numba import njit, prange

from cumuliform.render import sky_kernels as K
from cumuliform.render.lights import sun_direction
from cumuliform.render.sky import Atmosphere, SkySettings
from timing import best

warm_best = partial(best, warm_up=True)
"""Kernels compile on their first run: time the runs after it."""

WIDTH, HEIGHT = 1280, 720


@njit(cache=True, parallel=True, fastmath=True)
def _reference(directions: np.ndarray) -> float:
    acc = np.zeros(directions.shape[0])
    for q in prange(directions.shape[0]):
        x, y, z = directions[q, 0], directions[q, 1], directions[q, 2]
        n = math.sqrt(x * x + y * y + z * z)
        acc[q] = math.asin(z / n) + math.atan2(y, x)
    return acc.sum()


@njit(cache=True, parallel=True, fastmath=True)
def _per_pixel(t_skyview: np.ndarray, t_ap: np.ndarray, geo: np.ndarray, directions: np.ndarray,
               distances: np.ndarray, out: np.ndarray) -> None:
    for q in prange(directions.shape[0]):
        dx, dy, dz = directions[q, 0], directions[q, 1], directions[q, 2]
        r, g, b = K.sky_rgb(t_skyview, geo, dx, dy, dz)
        tr, tg, tb, lr, lg, lb = K.aerial_rgb(t_ap, geo, dx, dy, dz, distances[q])
        out[q, 0] = tr * r + lr
        out[q, 1] = tg * g + lg
        out[q, 2] = tb * b + lb


PANELS = (  # (scene, view, sun elevation, sun azimuth or None for the preset's, sky model, label)
    ("fig7a", "side", 40.0, None, "physical", "fig7a, sun 40 deg"),
    ("fig7a", "side", 10.0, None, "physical", "fig7a, sun 10 deg"),
    ("fig7a", "side", 2.0, None, "physical", "fig7a, sun 2 deg"),
    ("fig7a", "side", 40.0, None, "uniform", "fig7a, sun 40 deg, uniform sky (before)"),
    ("fig7a", "side", 6.0, 15.0, "physical", "fig7a, toward a 6 deg sun"),
    ("fig1", "ground", 40.0, None, "physical", "fig1 from the ground, sun 40 deg"),
)


def pictures(folder: Path, width: int = 640, height: int = 360) -> None:
    """docs/images/sky_clouds.png: see the module docstring."""
    from dataclasses import replace

    from PIL import Image, ImageDraw

    from cumuliform.frames import simulation_grid
    from cumuliform.hybrid import HybridSimulation
    from cumuliform.render import render, tonemap
    from cumuliform.render.sky_params import SceneLights
    from cumuliform.scene import load_scene
    from cumuliform.volume import step_density

    frames = {}
    tiles = []
    for name, view, elevation, azimuth, model, label in PANELS:
        if name not in frames:
            scene = load_scene(name)
            sim = HybridSimulation.build(scene)
            grid = simulation_grid(sim, [sim.steps], scene.render.max_voxels)
            frames[name] = (scene, grid, step_density(sim.step(sim.steps), grid, ceiling=sim.max_cloud_water()).density)
        scene, grid, density = frames[name]
        camera = replace(scene.camera, view=view).camera(grid, width, height)
        params = replace(scene.render, sun_elevation_deg=elevation,
                         sun_azimuth_deg=scene.render.sun_azimuth_deg if azimuth is None else azimuth)
        lights = SceneLights(replace(scene.sky, model=model), params)(camera)
        started = time.perf_counter()
        hdr = render(density, grid, camera, *lights, settings=params.settings())
        seconds = time.perf_counter() - started
        luminance = hdr @ np.array([0.2126, 0.7152, 0.0722])
        exposure = 1.0 / max(float(np.percentile(luminance, 99)), 1e-9)
        tile = Image.fromarray(tonemap(hdr, exposure))
        ImageDraw.Draw(tile).text((6, 4), f"{label}; exposure {exposure:.1f}", fill=(255, 255, 255))
        tiles.append(tile)
        print(json.dumps({"panel": label, "render_s": round(seconds, 3), "exposure": round(exposure, 2)}))
    sheet = Image.new("RGB", (3 * width, 2 * height))
    for i, tile in enumerate(tiles):
        sheet.paste(tile, ((i % 3) * width, (i // 3) * height))
    folder.mkdir(parents=True, exist_ok=True)
    sheet.save(folder / "sky_clouds.png", optimize=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--pictures", type=Path, default=None, help="render docs/rendering.md's cloud pictures here")
    args = parser.parse_args()
    if args.threads:
        numba.set_num_threads(args.threads)
    if args.pictures is not None:
        pictures(args.pictures)
        return 0
    camera = np.array([0.0, -12_000.0, 1500.0])
    sun = sun_direction(20.0, 200.0)
    atm = Atmosphere(SkySettings())
    view = atm.view(camera, sun)
    fov = math.radians(45.0)
    u = ((np.arange(WIDTH) + 0.5) / WIDTH * 2 - 1) * math.tan(fov / 2) * WIDTH / HEIGHT
    v = (1 - (np.arange(HEIGHT) + 0.5) / HEIGHT * 2) * math.tan(fov / 2)
    uu, vv = np.meshgrid(u, v)
    d = np.stack([uu, np.ones_like(uu), vv - 0.1], axis=-1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    dist = np.random.default_rng(0).uniform(0.0, 40_000.0, d.shape[0])
    out = np.empty((d.shape[0], 3), dtype=np.float32)
    t = view.tables
    r = args.repeat
    sub = slice(None, None, 16)
    origins = np.broadcast_to(camera, d[sub].shape)
    results = {
        "threads": numba.get_num_threads(),
        "pixels": WIDTH * HEIGHT,
        "atmosphere_build_s": warm_best(lambda: Atmosphere(SkySettings()), r),
        "view_build_s": warm_best(lambda: atm.view(camera, sun), r),
        "skyview_table_s": warm_best(lambda: K.skyview_table(t.geo, atm.atm, atm.coef, atm.tsun, atm.psi,
                                                        atm.ground_sky, atm.rgb_weights, 128, 96, 40), r),
        "aerial_table_s": warm_best(lambda: K.aerial_perspective_table(t.geo, atm.atm, atm.coef, atm.tsun, atm.psi,
                                                                  atm.rgb_weights, 32, 64, 48, 2), r),
        "skylight_table_s": warm_best(lambda: K.skylight_table(t.geo, atm.atm, atm.coef, atm.tsun, atm.psi,
                                                          atm.ground_sky, atm.rgb_weights, 16, 12, 12, 32), r),
        "background_numpy_api_s": warm_best(lambda: view.radiance(d), r),
        "aerial_numpy_api_s": warm_best(lambda: view.aerial_perspective(d, dist), r),
        "sky_and_aerial_per_pixel_njit_s": warm_best(lambda: _per_pixel(t.skyview, t.ap, t.geo, d, dist, out), r),
        "reference_direction_floor_njit_s": warm_best(lambda: _reference(d), r),
        "rays_march_every_16th_pixel_s": warm_best(lambda: atm.rays(origins, d[sub], dist[sub], sun), 1),
    }
    results["per_pixel_over_reference"] = (results["sky_and_aerial_per_pixel_njit_s"]
                                           / results["reference_direction_floor_njit_s"])
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
