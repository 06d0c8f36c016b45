"""Benchmark: the renderer's accuracy against Mitsuba 3 next to its time, and fig5's splat + render at 1280x720.

Prints one JSON object. Goals (issue 12, 2-core machine):

* accuracy: the default ``physical`` shading within +-5 % of the mean radiance and at most 10 % relative RMSE of
  Mitsuba 3 ``volpath`` multiple scattering (max_depth 512, no Russian roulette, albedo 0.99), linear radiance
  over the cloud's pixels (opacity > 5 %), the reference's own noise removed in quadrature, on three thick clouds
  (``make_volumes``) seen from the side, toward the sun and from below (``views``), sun only (no sky, no ground);
* speed: splat + render of fig5's last step at 1280x720 under 2 s (the default frame is timed in turn with a
  fixed reference march, ``against_reference``: the ratio says how fast the frame is on this shared machine
  whatever its load at the moment); at least 20x faster than Mitsuba's
  ``llvm_ad_rgb`` at equal error (Mitsuba's sample count interpolated to our error: an unbiased renderer's error
  against the noise-free reference is its noise, which falls as 1/sqrt(spp));
* anti-aliasing: at 160x90 the default image within 5 % relative RMSE of a 4x4 supersampled one, at no more than
  1.5x the cost of one ray per pixel.

Mitsuba references are two independent halves (seeds 1 and 2) cached as .npy under ``--cache`` keyed by scene,
view, size, spp and depth: each is computed once (minutes per half here).

    python benchmarks/bench_render.py --cache /work/scratch/light/refs          # everything
    python benchmarks/bench_render.py --only timing                              # fig5 timing only
    python benchmarks/bench_render.py --only decomposition --cache DIR           # error = noise + bias, per view
    python benchmarks/bench_render.py --only accuracy --reference-spp validation=128,primitive=32,fig6=0 \
        --seeds 4 --no-equal-error --cache DIR    # fig6 against the exact path tracer only; four seeds' mean
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numba
import numpy as np

from dataclasses import replace

from cumuliform.render import Camera, RenderSettings, Sky, Sun, render
from cumuliform.render.camera import content_bounds
from cumuliform.render.sky_params import SceneLights
from cumuliform.grid import GridSpec
from timing import best_of

SUN_SIDE = (-0.5, -0.4, 0.75)
"""Toward the sun for the side and below views: from the camera's left, in front of the cloud, 49 degrees up."""
SUN_TOWARD = (0.3, 0.85, 0.42)
"""Toward the sun for the silver-lining view: behind the cloud, 25 degrees up (scattering angle 33 degrees)."""
VIEWS = ("side", "toward_sun", "below")
MAX_DEPTH = 512


def make_volumes() -> dict[str, tuple[np.ndarray, GridSpec]]:
    """The benchmark's clouds, (density (nz, ny, nx) kg/kg, grid), each cropped to its non-zero voxels plus one:

    * ``validation``: ``cumuliform.testing.ValidationScene`` (64^3 voxels of 10 m, up to 0.12 /m);
    * ``primitive``: the default primitive's last frame, its particles splatted on a grid of the primitive's
      particle spacing (50 m) with weights water x spacing^3 (``volume.particle_weights`` for R = 1): about
      0.9 x 0.9 x 2.6 km, up to 0.3 /m;
    * ``fig6``: the fig6 preset's last step (``frame_density`` on ``animation_grid``, the cloud-water ceiling
      applied): about 3.5 x 3.3 x 4 km of 59 m voxels, up to 0.25 /m.

    The only place that builds volumes from the simulation's API (which is changing)."""
    from cumuliform import default_primitive
    from cumuliform.hybrid import HybridSimulation
    from cumuliform.testing import ValidationScene
    from cumuliform.scene import load_scene
    from cumuliform.frames import simulation_grid
    from cumuliform.volume import splat, step_density

    v = ValidationScene()
    out = {"validation": (v.density, v.grid)}
    primitive = default_primitive()
    last = primitive.n_frames - 1
    positions, water = primitive.frame_positions(last), primitive.frame_cloud_water(last)
    spacing = float(primitive.params["spacing_m"])
    cloudy = water > 0
    grid = GridSpec.from_bounds(positions[cloudy].min(0), positions[cloudy].max(0), voxel_size=spacing)
    out["primitive"] = _crop(splat(positions, (water * spacing**3).astype(np.float32), grid), grid)
    sim = HybridSimulation.build(load_scene("fig6"))
    grid = simulation_grid(sim, [sim.steps], sim.scene.render.max_voxels)
    out["fig6"] = _crop(step_density(sim.step(sim.steps), grid, ceiling=sim.max_cloud_water()).density, grid)
    return out


def _crop(density: np.ndarray, grid: GridSpec) -> tuple[np.ndarray, GridSpec]:
    """The box of the non-zero voxels plus one voxel on every side (empty space only slows Mitsuba down)."""
    nz = np.nonzero(density)
    lo = [max(0, int(a.min()) - 1) for a in nz]
    hi = [min(n, int(a.max()) + 2) for a, n in zip(nz, density.shape)]
    d = np.ascontiguousarray(density[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
    origin = np.asarray(grid.origin) + grid.voxel_size * np.array([lo[2], lo[1], lo[0]])
    return d, GridSpec(origin=tuple(origin), voxel_size=grid.voxel_size, shape=d.shape)


def views(density: np.ndarray, grid: GridSpec, pixels: int = 6400) -> dict[str, tuple[Camera, Sun]]:
    """(camera, sun) per view, about ``pixels`` pixels with the cloud's proportions: ``side`` and ``toward_sun``
    from -y (fov 30, ``Camera.view``), the sun from the front left or behind; ``below`` from the ground under the
    cloud, the field of view 0.8 of ``Camera.view``'s (a closer framing of the base)."""
    lo, hi = content_bounds(density, np.asarray(grid.origin), grid.voxel_size)
    ext = hi - lo
    out = {}
    for name in VIEWS:
        aspect = min(max(ext[0] / (ext[1] if name == "below" else ext[2]), 0.5), 2.0)
        h = int(round(math.sqrt(pixels / aspect)))
        w = int(round(aspect * h))
        if name == "below":
            cam = Camera.view(grid, "below", width=w, height=h, density=density)
            half = math.atan(math.tan(math.radians(cam.fov_deg) / 2) * 0.8)
            cam = Camera(cam.position, cam.target, cam.up, math.degrees(2 * half), w, h)
        else:
            cam = Camera.view(grid, "side", width=w, height=h, density=density, fov_deg=30.0)
        sun = Sun(direction=SUN_TOWARD if name == "toward_sun" else SUN_SIDE, colour=(1, 1, 1), strength=math.pi)
        out[name] = (cam, sun)
    return out


def reference_halves(cache: Path, scene: str, view: str, density: np.ndarray, grid: GridSpec, camera: Camera,
                     sun: Sun, spp: int, variant: str) -> tuple[np.ndarray, np.ndarray]:
    """Mitsuba's two halves (seeds 1, 2) of ``spp`` samples each, from the cache or rendered and cached."""
    from cumuliform.render.mitsuba_reference import render_mitsuba

    return _cached_halves(cache / f"{scene}_{view}_{camera.width}x{camera.height}_spp{spp}_d{MAX_DEPTH}", lambda seed:
                          render_mitsuba(density, grid, camera, sun, RenderSettings(), max_depth=MAX_DEPTH, spp=spp,
                                         seed=seed, variant=variant, rr_depth=MAX_DEPTH))


def exact_halves(cache: Path, scene: str, view: str, density: np.ndarray, grid: GridSpec, camera: Camera,
                 sun: Sun) -> tuple[np.ndarray, np.ndarray]:
    """cumuliform's own exact path tracer (no delta-M, 1,024 unfiltered and unpooled paths per pixel, a 4 x 4
    march), two halves (seeds 1, 2): a second reference, tens of seconds a half where Mitsuba needs minutes to an
    hour. Unbiased: the pooling of the paths' tails (``ms_pool``) would share its bias with the default image."""
    return _cached_halves(cache / f"{scene}_{view}_{camera.width}x{camera.height}_exact1024", lambda seed: render(
        density, grid, camera, sun, None, None, settings=RenderSettings(
            ms_delta_m=False, ms_pool=False, ms_samples=1024, ms_paths=10**9, ms_filter=0.0, antialias=False,
            supersample=4, seed=seed)))


def _cached_halves(stem: Path, half: Callable[[int], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``half(seed)`` for seeds 1 and 2, each cached as ``{stem}_s{seed}.npy`` (rendered once)."""
    halves = []
    for seed in (1, 2):
        path = stem.parent / f"{stem.name}_s{seed}.npy"
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            np.save(path, half(seed))
        halves.append(np.load(path))
    return halves[0], halves[1]


def cloud_mask(density: np.ndarray, grid: GridSpec, camera: Camera, threshold: float = 0.05) -> np.ndarray:
    """Pixels whose opacity (4x4 rays, the march's transmittance) exceeds ``threshold``."""
    t = render(density, grid, camera, None, Sky(colour=(1, 1, 1), strength=1.0), None,
               settings=RenderSettings(albedo=0.0, supersample=4, min_transmittance=0.0))
    return (1.0 - t[..., 0]) > threshold


def accuracy(args, variant: str) -> list[dict]:
    """Per view, the default shading and the octaves against Mitsuba's two halves (none where the scene's
    ``--reference-spp`` is 0: its Mitsuba renders cost an hour and are too noisy to measure per pixel) and against
    the exact path tracer's; the default also over ``--seeds`` seeds (the mean of their errors: one seed's figure
    moves by about half a point)."""
    from cumuliform.render.mitsuba_reference import render_mitsuba
    from cumuliform.testing import cloud_error

    rows = []
    volumes = make_volumes()
    for scene, (density, grid) in volumes.items():
        if args.scenes and scene not in args.scenes:
            continue
        spp = args.reference_spp.get(scene, 64)
        for view, (camera, sun) in views(density, grid).items():
            if spp and args.cached_only and not all(
                    (Path(args.cache) / f"{scene}_{view}_{camera.width}x{camera.height}_spp{spp}_d{MAX_DEPTH}_s{s}.npy")
                    .exists() for s in (1, 2)):
                continue
            exact = exact_halves(Path(args.cache), scene, view, density, grid, camera, sun)
            halves = reference_halves(Path(args.cache), scene, view, density, grid, camera, sun, spp, variant) \
                if spp else None
            mask = cloud_mask(density, grid, camera)
            row = {"scene": scene, "view": view, "size": [camera.width, camera.height],
                   "reference_spp": 2 * spp, "cloud_pixels": int(mask.sum())}
            images = {}
            for label, settings in (("path", RenderSettings()), ("octaves", RenderSettings(ms_model="octaves"))):
                render(density, grid, camera.with_size(8, 8), sun, None, None, settings=settings)
                seconds, image = best_of(args.repeat, lambda: render(density, grid, camera, sun, None, None,
                                                                     settings=settings))
                images[label] = image
                row[label] = {"seconds": round(seconds, 3)}
                if halves is not None:
                    row[label] |= {k: round(v, 4) for k, v in cloud_error(image, halves, mask).items()}
                row[label]["against_exact"] = {k: round(v, 4) for k, v in cloud_error(image, exact, mask).items()
                                               if k in ("mean_ratio", "corrected", "noise")}
            if args.seeds > 1:
                errors = [cloud_error(images["path"] if seed == 0 else render(
                    density, grid, camera, sun, None, None, settings=RenderSettings(seed=seed)), exact, mask)
                    for seed in range(args.seeds)]
                row["path"]["against_exact_seeds"] = {
                    "seeds": args.seeds, **{k: round(float(np.mean([e[k] for e in errors])), 4)
                                            for k in ("mean_ratio", "corrected")}}
            if args.pictures:
                side_by_side(Path(args.pictures) / f"ms_vs_mitsuba_{scene}_{view}.png", view,
                             halves if halves is not None else exact,
                             f"Mitsuba 2x{spp}" if halves is not None else "exact path tracer 2x1024",
                             images["path"], images["octaves"])
            if args.equal_error and halves is not None:
                row["mitsuba"] = equal_error(density, grid, camera, sun, halves, mask, spp, variant,
                                             row["path"], render_mitsuba)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
    return rows


def decomposition(args) -> list[dict]:
    """Per view, the default image's error against the exact path tracer split into its own noise (two seeds'
    difference) and what stays when seeds are averaged (bias: the filter's, the estimator's), with the filter
    and without it: which of the two a change has to lower."""
    from cumuliform.testing import cloud_error

    rows = []
    for scene, (density, grid) in make_volumes().items():
        if args.scenes and scene not in args.scenes:
            continue
        for view, (camera, sun) in views(density, grid).items():
            exact = exact_halves(Path(args.cache), scene, view, density, grid, camera, sun)
            mask = cloud_mask(density, grid, camera)
            mean = float((0.5 * (exact[0] + exact[1]))[mask].mean())
            row = {"scene": scene, "view": view}
            for label, settings in (("default", RenderSettings()), ("unfiltered", RenderSettings(ms_filter=0.0))):
                images = [render(density, grid, camera, sun, None, None, settings=settings.replace(seed=seed))
                          for seed in (0, 1)]
                own = math.sqrt(float(np.mean((images[0] - images[1])[mask] ** 2)) / 2.0) / mean
                pair = cloud_error(0.5 * (images[0] + images[1]), exact, mask)["corrected"]
                row[label] = {"corrected": round(cloud_error(images[0], exact, mask)["corrected"], 4),
                              "own_noise": round(own, 4),
                              "bias": round(math.sqrt(max(pair**2 - own**2 / 2.0, 0.0)), 4)}
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
    return rows


def side_by_side(path: Path, view: str, halves: tuple[np.ndarray, np.ndarray], label: str, default: np.ndarray,
                 octaves: np.ndarray) -> None:
    """The reference, the default shading and the octaves next to each other (exposure 4, enlarged 2x)."""
    from PIL import Image, ImageDraw, ImageFont

    from cumuliform.render import tonemap

    height, width = default.shape[:2]
    tiles = [Image.fromarray(tonemap(x, 4.0)).resize((2 * width, 2 * height), Image.NEAREST)
             for x in (0.5 * (halves[0] + halves[1]), default, octaves)]
    width, height = tiles[0].size
    font = ImageFont.load_default()
    title = f"{view}: {label}"  # on two lines where a narrow tile would let it run into the next title
    titles = [[title] if font.getlength(title) <= width - 4 else [f"{view}:", label], ["default"], ["octaves"]]
    header = 14 * max(len(lines) for lines in titles)
    canvas = Image.new("RGB", (3 * width + 20, height + header), (30, 30, 30))
    draw = ImageDraw.Draw(canvas)
    for i, (tile, lines) in enumerate(zip(tiles, titles)):
        canvas.paste(tile, (i * (width + 10), header))
        for row, text in enumerate(lines):
            draw.text((i * (width + 10) + 2, 1 + 14 * row), text, font=font, fill=(230, 230, 230))
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path, optimize=True)


def equal_error(density, grid, camera, sun, halves, mask, spp, variant, ours, render_mitsuba) -> dict:
    """Mitsuba's time to reach our error. Its error at n spp against the noise-free reference is its noise,
    ``noise_half * sqrt(spp / n)`` (``noise_half``: one half's, from the two halves); n is solved for, and its time
    interpolated linearly between two timed renders (``--timing-spp`` samples and a quarter of them)."""
    a, b = (np.asarray(x, np.float64)[mask] for x in halves)
    mean = 0.5 * (a + b).mean()
    noise_half = math.sqrt(np.mean((a - b) ** 2) / 2.0) / mean
    target = max(ours["corrected"], 1e-3)
    n_equal = spp * (noise_half / target) ** 2
    timed = {}
    for n in (4, 16):
        started = time.perf_counter()
        render_mitsuba(density, grid, camera, sun, RenderSettings(), max_depth=MAX_DEPTH, spp=n, seed=7,
                       variant=variant, rr_depth=MAX_DEPTH)
        timed[n] = time.perf_counter() - started
    per_spp = (timed[16] - timed[4]) / 12.0
    seconds = max(timed[4] + per_spp * (n_equal - 4), 0.0)
    return {"variant": variant, "noise_per_half": round(noise_half, 4), "spp_at_equal_error": round(n_equal, 1),
            "timed_s": {str(k): round(v, 2) for k, v in timed.items()}, "seconds_at_equal_error": round(seconds, 1),
            "speedup": round(seconds / ours["seconds"], 1)}


def antialiasing(repeat: int) -> dict:
    """fig5's last step at 160x90 (the uniform sky and the ground): the default against 4x4 supersampling, and the
    march's cost with and without the adaptive pass (octave shading, so that the path tracer's cost does not hide
    it)."""
    scene, grid, frame_density = _fig5(numba.get_num_threads())
    density = frame_density()
    camera = Camera.view(grid, "side", width=160, height=90)
    sun, sky, ground = SceneLights(replace(scene.sky, model="uniform"), scene.render)(camera)
    out = {}
    for label, base in (("path", RenderSettings()), ("octaves", RenderSettings(ms_model="octaves"))):
        render(density, grid, camera, sun, sky, ground, settings=base)
        one_s, one = best_of(repeat, lambda: render(density, grid, camera, sun, sky, ground,
                                                    settings=base.replace(antialias=False)))
        aa_s, aa = best_of(repeat, lambda: render(density, grid, camera, sun, sky, ground, settings=base))
        ss_s, ss = best_of(1, lambda: render(density, grid, camera, sun, sky, ground,
                                             settings=base.replace(supersample=4)))
        rel = lambda x: float(np.sqrt(np.mean((x - ss) ** 2)) / ss.mean())  # noqa: E731
        out[label] = {"one_ray_s": round(one_s, 4), "default_s": round(aa_s, 4), "supersample_4_s": round(ss_s, 4),
                      "cost_ratio": round(aa_s / one_s, 3), "error_one_ray": round(rel(one), 4),
                      "error_default": round(rel(aa), 4)}
    return out


def _fig5(threads: int):
    """(scene, grid, frame_density): fig5 and its animation's grid as a run builds them, and a function that
    evaluates its last step and splats it (``frames.FrameEvaluation``'s work for a frame's density)."""
    from cumuliform.frames import simulation_grid
    from cumuliform.hybrid import HybridSimulation
    from cumuliform.scene import load_scene
    from cumuliform.volume import SplatWorkspace, splat_with_loss

    scene = load_scene("fig5")
    sim = HybridSimulation.build(scene)
    step = sim.steps
    grid = simulation_grid(sim, [step], scene.render.max_voxels)
    buffers = sim.step_buffers()
    workspace = SplatWorkspace(threads, grid.n_voxels)
    out = np.empty(grid.shape, np.float32)
    ceiling = np.float32(sim.max_cloud_water())

    def frame_density() -> np.ndarray:
        cloud = sim.step(step, buffers)
        splat = splat_with_loss(cloud.positions, cloud.weights, grid, threads, out, workspace).density
        return np.minimum(splat, ceiling, out=splat)

    frame_density.particles = sim.mapper.count(step)  # type: ignore[attr-defined]
    return scene, grid, frame_density


@numba.njit(cache=True, fastmath=True, parallel=True)
def _reference_march(field: np.ndarray, width: int, height: int, steps: int) -> float:
    """The floor of a ray march with no cloud in it: per pixel of a width x height image, ``steps`` trilinear
    reads of ``field`` along a straight ray and an exp each (what every march sample does, without the cloud's
    logic). Timed in the same run as the frame, it says how fast this shared machine is at the moment."""
    n = field.shape[0]
    total = 0.0
    for p in numba.prange(width * height):
        x0 = (p % width) * (n - 2.0) / width
        y0 = (p // width) * (n - 2.0) / height
        t = 1.0
        for i in range(steps):
            z = i * (n - 2.0) / steps
            x = (x0 + 0.37 * z) % (n - 2.0)
            y = (y0 + 0.21 * z) % (n - 2.0)
            ix, iy, iz = int(x), int(y), int(z)
            fx, fy, fz = x - ix, y - iy, z - iz
            c00 = field[iz, iy, ix] * (1 - fx) + field[iz, iy, ix + 1] * fx
            c01 = field[iz, iy + 1, ix] * (1 - fx) + field[iz, iy + 1, ix + 1] * fx
            c10 = field[iz + 1, iy, ix] * (1 - fx) + field[iz + 1, iy, ix + 1] * fx
            c11 = field[iz + 1, iy + 1, ix] * (1 - fx) + field[iz + 1, iy + 1, ix + 1] * fx
            t *= math.exp(-1e-3 * ((c00 * (1 - fy) + c01 * fy) * (1 - fz) + (c10 * (1 - fy) + c11 * fy) * fz))
        total += t
    return total


REFERENCE_STEPS = 24
"""Samples per ray of the same-run reference march (0.3-0.5 s at 1280 x 720 on this 2-core machine)."""


def against_reference(repeat: int, work: Callable[[], object]) -> dict:
    """``work`` and the reference march in turn, ``repeat`` times: the best of each (seconds) and the median of
    their ratios pair by pair (a load that comes and goes slows both of a pair alike)."""
    field = np.random.default_rng(0).random((128, 128, 128), dtype=np.float32)
    _reference_march(field, 16, 9, 4)  # compiled first
    pairs = [(best_of(1, work)[0], best_of(1, lambda: _reference_march(field, 1280, 720, REFERENCE_STEPS))[0])
             for _ in range(repeat)]
    return {"best_s": round(min(p[0] for p in pairs), 4), "reference_march_best_s": round(min(p[1] for p in pairs), 4),
            "over_reference_median": round(float(np.median([p[0] / p[1] for p in pairs])), 3)}


def timing(repeat: int) -> dict:
    """Splat + render of fig5's last step at 1280x720, the scene's side view and sun, default settings, under the
    physical sky (the default) and the uniform one in the same run; the sky's tables (built once per run) apart."""
    threads = numba.get_num_threads()
    scene, grid, frame_density = _fig5(threads)
    frame_density()
    splat_s, density = best_of(repeat, frame_density)
    camera = scene.camera.camera(grid, 1280, 720)
    started = time.perf_counter()
    physical = SceneLights(scene.sky, scene.render)(camera)
    lights_s = time.perf_counter() - started
    uniform = SceneLights(replace(scene.sky, model="uniform"), scene.render)(camera)
    out = {"step": scene.steps, "cloud_particles": frame_density.particles, "grid_shape_zyx": list(grid.shape),
           "voxel_size_m": float(grid.voxel_size), "threads": threads, "load_average_1min": os.getloadavg()[0],
           "splat_s": round(splat_s, 4), "sky_tables_once_per_run_s": round(lights_s, 4)}
    for label, lights, shading, settings in (
            ("path_physical_sky", physical, "physical", RenderSettings()),
            ("path_uniform_sky", uniform, "physical", RenderSettings()),
            ("octaves_physical_sky", physical, "physical", RenderSettings(ms_model="octaves")),
            ("octaves_uniform_sky", uniform, "physical", RenderSettings(ms_model="octaves")),
            ("paper_uniform_sky", uniform, "paper", RenderSettings())):
        render(density, grid, camera.with_size(64, 36), *lights, shading, settings)

        def frame() -> np.ndarray:
            return render(density, grid, camera, *lights, shading, settings)

        if label == "path_physical_sky":  # the goal's frame, in turn with the reference march
            paired = against_reference(repeat, frame)
            out["render_path_physical_sky_against_reference"] = paired
            seconds = paired["best_s"]
        else:
            seconds = best_of(repeat, frame)[0]
        out[f"render_{label}_s"] = round(seconds, 4)
    out["splat_plus_render_s"] = round(splat_s + out["render_path_physical_sky_s"], 4)
    out["splat_plus_render_uniform_sky_s"] = round(splat_s + out["render_path_uniform_sky_s"], 4)
    out["after_load_average_1min"] = os.getloadavg()[0]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", default=os.path.expanduser("~/.cache/cumuliform/mitsuba-references"))
    parser.add_argument("--only", choices=("timing", "accuracy", "antialiasing", "decomposition"), default=None)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-equal-error", dest="equal_error", action="store_false")
    parser.add_argument("--cached-only", action="store_true", help="skip views whose Mitsuba halves are not cached")
    parser.add_argument("--pictures", default="", help="folder for side-by-side pictures of every view")
    parser.add_argument("--scenes", default="", help="comma-separated subset of validation,primitive,fig6")
    parser.add_argument("--reference-spp", default="validation=128,primitive=64,fig6=32",
                        help="Mitsuba's samples per half per scene, e.g. validation=128,primitive=64,fig6=32 (0: "
                             "against the exact path tracer only)")
    parser.add_argument("--seeds", type=int, default=1, help="accuracy: the default's error also averaged over "
                                                              "this many seeds, against the exact path tracer")
    args = parser.parse_args()
    args.reference_spp = {k: int(v) for k, v in (item.split("=") for item in args.reference_spp.split(","))}
    args.scenes = [name for name in args.scenes.split(",") if name]
    from cumuliform.render.mitsuba_reference import choose_variant

    result: dict = {"benchmark": "render", "threads": numba.get_num_threads()}
    if args.only in (None, "timing"):
        result["fig5_1280x720"] = timing(args.repeat)
    if args.only in (None, "antialiasing"):
        result["antialiasing_fig5_160x90"] = antialiasing(args.repeat)
    if args.only == "decomposition":  # not part of a full run: it measures where the error is, not a goal
        result["decomposition"] = decomposition(args)
    if args.only in (None, "accuracy"):
        variant = choose_variant()
        rows = accuracy(args, variant)
        result["accuracy"] = rows
        # Mitsuba where the view has its reference, else the exact path tracer
        paths = [r["path"] if "corrected" in r["path"] else r["path"]["against_exact"] for r in rows]
        # and against the exact path tracer (four seeds' mean where measured): where Mitsuba's halves are noisier
        # than our error (fig6 toward the sun and from below) they pass anything
        exact = [r["path"].get("against_exact_seeds", r["path"]["against_exact"]) for r in rows]
        result["goals"] = {
            "mean_within_5_percent": all(abs(p["mean_ratio"] - 1) <= 0.05 for p in paths),
            "rmse_at_most_10_percent": all(p["corrected"] <= 0.10 for p in paths),
            "rmse_at_most_10_percent_against_exact": all(p["corrected"] <= 0.10 for p in exact),
        }
        if args.equal_error and all("mitsuba" in r for r in rows):
            result["goals"]["at_least_20x_faster_than_mitsuba"] = all(r["mitsuba"]["speedup"] >= 20 for r in rows)
    if "fig5_1280x720" in result:
        result.setdefault("goals", {})["splat_plus_render_under_2_s"] = \
            result["fig5_1280x720"]["splat_plus_render_s"] < 2.0
    if "antialiasing_fig5_160x90" in result:
        aa = result["antialiasing_fig5_160x90"]["octaves"]
        result.setdefault("goals", {})["antialiasing_within_5_percent_at_1_5x"] = \
            aa["error_default"] <= 0.05 and aa["cost_ratio"] <= 1.5
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
