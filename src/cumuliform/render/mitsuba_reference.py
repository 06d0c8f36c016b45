"""The same cloud, camera and sun as a Mitsuba 3 scene: the reference that validates ``render``.

Mitsuba is optional (``pip install mitsuba``; the ``test`` extra has it); it is imported only when these functions
run. The scene (Mitsuba's scenes are plain dictionaries):

* integrator ``volpath`` with ``max_depth`` (2: single scattering; 64: multiple scattering);
* sensor ``perspective`` with ``fov_axis = "y"`` and ``to_world = look_at(position, target, up)``: the pixel
  convention of ``cumuliform.render.Camera``; an ``hdrfilm`` with a ``box`` pixel filter, linear RGB;
* the sun as a ``directional`` emitter: ``direction`` = the light's direction of travel = ``-Sun.direction``,
  ``irradiance`` = ``Sun.colour * Sun.strength``;
* the cloud as a ``cube`` with a ``null`` BSDF bounding a ``heterogeneous`` medium: ``sigma_t`` is a
  ``gridvolume`` over the grid's box (``to_world = translate(origin) scale(extent)``) holding the (nz, ny, nx)
  array as is (Mitsuba's ``VolumeGrid`` indexes [z][y][x] in its local frame, and the scene stays in cumuliform's
  z-up world frame: no axis swap), ``scale = extinction_per_qc``, ``albedo`` as in the settings, phase
  ``blendphase(weight = back_weight, hg(g_forward), hg(g_back))``;
* no sky, no ground (a ``constant`` emitter would add sky single scattering that the renderer's ambient
  approximation does not model exactly).

Variant: ``llvm_ad_rgb`` only when ``DRJIT_LIBLLVM_PATH`` names an LLVM 16+ library that a child process can load
and render with (LLVM 15 aborts inside Mitsuba, which would kill the caller), else ``scalar_rgb``.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys

import numpy as np

from cumuliform.render.camera import Camera
from cumuliform.render.lights import Ground, Sky, Sun
from cumuliform.render.renderer import RenderSettings, grid_frame

__all__ = ["choose_variant", "mitsuba_scene", "render_mitsuba", "ValidationScene", "error_vs_reference", "cloud_error"]

_PROBE = """
import mitsuba as mi
mi.set_variant("llvm_ad_rgb")
scene = mi.load_dict({"type": "scene", "integrator": {"type": "path"},
    "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 4, "height": 4}},
    "light": {"type": "constant"}})
print(float(mi.render(scene, spp=1).numpy().mean()) >= 0)
"""


def choose_variant() -> str:
    """``"llvm_ad_rgb"`` where it is known to work here (see the module docstring), else ``"scalar_rgb"``."""
    path = os.environ.get("DRJIT_LIBLLVM_PATH", "")
    match = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", os.path.basename(path))
    if not path or not os.path.exists(path) or match is None or int(match.group(1)) < 16:
        return "scalar_rgb"
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired):
        return "scalar_rgb"
    return "llvm_ad_rgb" if done.returncode == 0 and done.stdout.strip().endswith("True") else "scalar_rgb"


def mitsuba_scene(
    density: np.ndarray,
    grid: object,
    camera: Camera,
    sun: Sun,
    settings: RenderSettings | None = None,
    max_depth: int = 2,
    spp: int = 256,
    seed: int = 0,
    sky: Sky | None = None,
    ground: Ground | None = None,
    rr_depth: int | None = None,
) -> dict:
    """The Mitsuba scene dictionary (call after ``mitsuba.set_variant``). ``sky`` adds a constant environment
    emitter and ``ground`` a diffuse plane at z = 0 (for final frames; the validation uses neither).
    ``rr_depth``: the path depth from which Mitsuba plays Russian roulette; None: ``max_depth`` (no roulette,
    which in dense media would trade bias-free paths for fireflies)."""
    import mitsuba as mi

    settings = settings or RenderSettings()
    d = np.ascontiguousarray(density, dtype=np.float32)
    origin, h = grid_frame(grid, d.shape)
    nz, ny, nx = d.shape
    extent = h * np.array([nx, ny, nz], dtype=np.float64)
    centre = origin + 0.5 * extent
    T = mi.ScalarTransform4f
    phase = {
        "type": "blendphase",
        "weight": settings.back_weight,
        "phase1": {"type": "hg", "g": settings.g_forward},
        "phase2": {"type": "hg", "g": settings.g_back},
    }
    medium = {
        "type": "heterogeneous",
        "sigma_t": {
            "type": "gridvolume",
            "grid": mi.VolumeGrid(d[..., None]),
            "filter_type": "trilinear",
            "wrap_mode": "clamp",
            "to_world": T().translate(origin.tolist()).scale(extent.tolist()),
        },
        "scale": settings.extinction_per_qc,
        "albedo": settings.albedo,
        "phase": phase,
    }

    extras: dict = {}
    if sky is not None:
        extras["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": np.asarray(sky.radiance).tolist()}}
    if ground is not None:
        reach = 50.0 * float(extent.max())
        extras["ground"] = {
            "type": "rectangle",
            "to_world": T().translate([float(centre[0]), float(centre[1]), 0.0]).scale([reach, reach, 1.0]),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": np.asarray(ground.albedo).tolist()}},
        }
    return extras | {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": int(max_depth),
                       "rr_depth": int(max_depth if rr_depth is None else rr_depth)},
        "sensor": {
            "type": "perspective",
            "fov": camera.fov_deg,
            "fov_axis": "y",
            "near_clip": 1.0,
            "far_clip": 1e7,  # metres: the default 1e4 would cut the ground plane off at 10 km
            "to_world": T().look_at(origin=camera.position.tolist(), target=camera.target.tolist(),
                                    up=camera.up.tolist()),
            "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
        },
        "sun": {
            "type": "directional",
            "direction": (-np.asarray(sun.direction)).tolist(),
            "irradiance": {"type": "rgb", "value": np.asarray(sun.irradiance).tolist()},
        },
        "cloud": {
            "type": "cube",
            "to_world": T().translate(centre.tolist()).scale((0.5 * extent).tolist()),
            "bsdf": {"type": "null"},
            "interior": medium,
        },
    }


def render_mitsuba(
    density: np.ndarray,
    grid: object,
    camera: Camera,
    sun: Sun,
    settings: RenderSettings | None = None,
    max_depth: int = 2,
    spp: int = 256,
    seed: int = 0,
    variant: str | None = None,
    sky: Sky | None = None,
    ground: Ground | None = None,
    rr_depth: int | None = None,
) -> np.ndarray:
    """Linear RGB float32 (height, width, 3) rendered by Mitsuba 3 (see the module docstring)."""
    import mitsuba as mi

    mi.set_variant(variant or choose_variant())
    scene = mi.load_dict(mitsuba_scene(density, grid, camera, sun, settings, max_depth, spp, seed, sky, ground,
                                       rr_depth))
    image = mi.render(scene, spp=int(spp), seed=int(seed))
    return np.array(image, dtype=np.float32)[..., :3]


class ValidationScene:
    """The synthetic cloud of the Mitsuba comparison (tests/test_render_mitsuba.py, docs/rendering.md).

    A 64^3 grid of 10 m voxels (origin (0, 0, 600) m) holding four smooth blobs of different sizes and peak q_c
    (0.6 .. 1.2 g/kg) joined by their maximum: a body, a tower toward +x and +z, a lobe toward -y and +z and a
    small dense lobe toward +y and -z, so that a flipped or swapped axis shows. Profile q0 (1 - r^4)^2 inside a
    blob's radius: flat-topped, so that the medium's majorant (what Mitsuba's delta tracking pays for) stays
    close to its typical extinction. The sun is oblique, from -x, -y, above.
    """

    BLOBS = ((28, 32, 24, 17, 1.0e-3), (44, 30, 36, 12, 0.8e-3), (24, 22, 42, 9, 0.6e-3), (40, 44, 20, 8, 1.2e-3))
    """(x, y, z) centre and radius in voxels, peak q_c in kg/kg."""

    def __init__(self, n: int = 64, voxel_size: float = 10.0) -> None:
        z, y, x = np.meshgrid(*(np.arange(n) + 0.5 for _ in range(3)), indexing="ij")
        density = np.zeros((n, n, n), dtype=np.float32)
        f = n / 64.0
        for cx, cy, cz, r, q in self.BLOBS:
            rr = np.sqrt((x - f * cx) ** 2 + (y - f * cy) ** 2 + (z - f * cz) ** 2) / (f * r)
            density = np.maximum(density, (q * np.clip(1.0 - rr**4, 0.0, None) ** 2).astype(np.float32))
        self.density = density
        self.origin = np.array([0.0, 0.0, 600.0])
        self.voxel_size = float(voxel_size * 64.0 / n)
        self.shape = density.shape
        self.sun = Sun(direction=(-0.5, -0.4, 0.75), colour=(1.0, 1.0, 1.0), strength=np.pi)

    def camera(self, view: str, width: int = 128, height: int = 128) -> Camera:
        """Close framings of the cloud: ``"side"`` (from -y), ``"above"`` (looking down), ``"below"`` (from the
        ground, looking up)."""
        extent = self.voxel_size * np.array(self.shape[::-1], dtype=np.float64)
        centre = self.origin + np.array([0.5, 0.5, 0.47]) * extent
        if view == "side":
            return Camera(centre + (0.0, -1000.0, 0.0), centre, (0.0, 0.0, 1.0), 30.0, width, height)
        if view == "above":
            return Camera(centre + (0.0, 0.0, 1000.0), centre, (0.0, 1.0, 0.0), 30.0, width, height)
        if view == "below":
            eye = np.array([centre[0], centre[1], 2.0])
            return Camera(eye, eye + (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), 50.0, width, height)
        raise ValueError(f"view must be 'side', 'above' or 'below', got {view!r}")


def error_vs_reference(image: np.ndarray, halves: tuple[np.ndarray, np.ndarray], exposure: float,
                       block: int = 4) -> dict[str, float]:
    """Relative RMSE of ``image`` (linear HDR) against a Monte Carlo reference given as two independent renders
    (``halves``, same spp each), after the same ``tonemap_float(exposure)``.

    Relative RMSE = RMSE / mean of the reference, over all pixels and channels of the tone-mapped [0, 1] values.
    Returned (all relative):

    * ``raw``: against the mean of the halves, noise included;
    * ``noise``: the reference's own noise, sqrt(mean((A - B)^2) / 4) (the mean of two independent renders has
      a quarter of the variance of their difference);
    * ``corrected``: sqrt(raw^2 - noise^2): the error against the noise-free reference (noise and error add in
      quadrature because the reference's noise is independent of ``image``);
    * ``binned``, ``binned_noise``: raw error and noise after averaging ``block`` x ``block`` pixels in HDR (before
      the tone map): the plain relative RMSE at a resolution where the reference is clean.
    """
    from cumuliform.render.tonemap import tonemap_float

    a, b = (np.asarray(x, dtype=np.float64) for x in halves)
    ref = 0.5 * (a + b)
    tm = lambda x: tonemap_float(x, exposure).astype(np.float64)  # noqa: E731
    t_img, t_ref, t_a, t_b = tm(image), tm(ref), tm(a), tm(b)
    mean = float(t_ref.mean())
    raw2 = float(np.mean((t_img - t_ref) ** 2))
    noise2 = float(np.mean((t_a - t_b) ** 2)) / 4.0

    def binned(x: np.ndarray) -> np.ndarray:
        h, w = x.shape[0] // block, x.shape[1] // block
        return x[: h * block, : w * block].reshape(h, block, w, block, -1).mean(axis=(1, 3))

    b_img, b_ref, b_a, b_b = (tm(binned(np.asarray(x, dtype=np.float64))) for x in (image, ref, a, b))
    b_mean = float(b_ref.mean())
    return {
        "raw": math.sqrt(raw2) / mean,
        "noise": math.sqrt(noise2) / mean,
        "corrected": math.sqrt(max(raw2 - noise2, 0.0)) / mean,
        "binned": math.sqrt(float(np.mean((b_img - b_ref) ** 2))) / b_mean,
        "binned_noise": math.sqrt(float(np.mean((b_a - b_b) ** 2)) / 4.0) / b_mean,
    }


def cloud_error(image: np.ndarray, halves: tuple[np.ndarray, np.ndarray], mask: np.ndarray,
                block: int = 2) -> dict[str, float]:
    """Error of ``image`` against a two-half Monte Carlo reference in linear radiance over the pixels of ``mask``
    (the cloud's): the measure of the multiple-scattering goal (docs/rendering.md section 7).

    * ``mean_ratio``: mean of ``image`` over the mask / the reference's;
    * ``raw``, ``noise``, ``corrected``: relative RMSE (RMSE / the reference's mean, all channels), the
      reference's own noise sqrt(mean((A - B)^2) / 4), and sqrt(raw^2 - noise^2), the error against the
      noise-free reference;
    * ``binned``, ``binned_noise``, ``binned_corrected``: the same after averaging ``block`` x ``block`` pixels
      (a block counts when any of its pixels is in the mask).
    """
    def measure(img: np.ndarray, a: np.ndarray, b: np.ndarray, m: np.ndarray) -> tuple[float, float, float, float]:
        img, a, b = (np.asarray(x, dtype=np.float64)[m] for x in (img, a, b))
        ref = 0.5 * (a + b)
        mean = float(ref.mean())
        raw2 = float(np.mean((img - ref) ** 2))
        noise2 = float(np.mean((a - b) ** 2)) / 4.0
        return float(img.mean()) / mean, math.sqrt(raw2) / mean, math.sqrt(noise2) / mean, \
            math.sqrt(max(raw2 - noise2, 0.0)) / mean

    def binned(x: np.ndarray) -> np.ndarray:
        h, w = x.shape[0] // block, x.shape[1] // block
        return np.asarray(x, dtype=np.float64)[: h * block, : w * block].reshape(h, block, w, block, -1).mean(
            axis=(1, 3))

    mask = np.asarray(mask, dtype=bool)
    ratio, raw, noise, corrected = measure(image, halves[0], halves[1], mask)
    h, w = mask.shape[0] // block, mask.shape[1] // block
    bmask = mask[: h * block, : w * block].reshape(h, block, w, block).any(axis=(1, 3))
    _, braw, bnoise, bcorrected = measure(binned(image), binned(halves[0]), binned(halves[1]), bmask)
    return {"mean_ratio": ratio, "raw": raw, "noise": noise, "corrected": corrected, "binned": braw,
            "binned_noise": bnoise, "binned_corrected": bcorrected}
