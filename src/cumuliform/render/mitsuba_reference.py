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

For final frames (``render_mitsuba(..., sky=, ground=)``) the sky is a ``constant`` emitter (a uniform ``Sky``) or,
for the physical sky (a ``sky.SkyView``), an ``envmap`` of the sky's radiance seen from the camera (without the
sun disk: the sun stays the ``directional`` emitter, its irradiance the atmosphere's at the grid's mid height),
and the ground a diffuse rectangle whose reflectance is the albedo or the ground texture (a repeating
``bitmap``). Mitsuba has no haze between the camera and the scene (no aerial perspective) and no sun disk.

Variant (``choose_variant``, once per process): ``cuda_ad_rgb`` where an NVIDIA driver is installed and a child
process renders with it (minutes for the thick clouds' clean references, where 2 CPU cores take hours); else
``llvm_ad_rgb`` when ``DRJIT_LIBLLVM_PATH`` names an LLVM 16+ library that a child process can load and render with
(LLVM 15 aborts inside Mitsuba, which would kill the caller); else ``scalar_rgb``.
"""

from __future__ import annotations

import ctypes.util
import functools
import os
import re
import subprocess
import sys

import numpy as np

from cumuliform.render.camera import Camera
from cumuliform.render.lights import Ground, Sky, Sun
from cumuliform.render.renderer import RenderSettings, grid_frame
from cumuliform.render.sky import SkyView

__all__ = ["choose_variant", "mitsuba_scene", "render_mitsuba", "sky_envmap", "ENVMAP_WIDTH"]

ENVMAP_WIDTH = 1024
"""Width of the physical sky's latitude-longitude map (pixels of 0.35 degrees; the height is half)."""


def sky_envmap(view: SkyView, width: int = ENVMAP_WIDTH) -> np.ndarray:
    """The sky's radiance without the sun disk as Mitsuba's ``envmap`` reads it, float32 (width / 2, width, 3),
    for ``to_world = rotate(x, 90 degrees)``: Mitsuba's envmap looks up local direction
    (sin t sin p, cos t, sin t cos p) at pixel u = 1/2 - p / 2 pi, v = t / pi (measured: +y at the top row, +z at
    u = 1/2, +x at u = 1/4), and the rotation takes local (x, y, z) to world (x, -z, y): z up."""
    height = width // 2
    theta = np.pi * (np.arange(height) + 0.5) / height
    phi = 2.0 * np.pi * (0.5 - (np.arange(width) + 0.5) / width)
    st = np.sin(theta)[:, None]
    world = np.stack([st * np.sin(phi)[None, :], -st * np.cos(phi)[None, :],
                      np.broadcast_to(np.cos(theta)[:, None], (height, width))], axis=-1)
    return np.ascontiguousarray(view.radiance(world, sun_disk=False), dtype=np.float32)

_PROBE = """
import sys
import mitsuba as mi
mi.set_variant(sys.argv[1])
scene = mi.load_dict({"type": "scene", "integrator": {"type": "path"},
    "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 4, "height": 4}},
    "light": {"type": "constant"}})
print(float(mi.render(scene, spp=1).numpy().mean()) >= 0)
"""


def _renders_with(variant: str) -> bool:
    """Whether a child process renders a tiny scene with ``variant`` (a broken backend aborts the child, not us)."""
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE, variant], capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0 and done.stdout.strip().endswith("True")


def _has_nvidia_driver() -> bool:
    """An NVIDIA kernel driver (Linux) or CUDA's driver library (elsewhere): where a CUDA probe is worth starting."""
    if sys.platform.startswith("linux"):
        return os.path.exists("/proc/driver/nvidia/version")
    return ctypes.util.find_library("nvcuda" if sys.platform == "win32" else "cuda") is not None


@functools.cache
def choose_variant() -> str:
    """The fastest variant known to work here (see the module docstring): ``"cuda_ad_rgb"``, ``"llvm_ad_rgb"`` or
    ``"scalar_rgb"``. Chosen once per process: each probe starts a Python that imports Mitsuba."""
    if _has_nvidia_driver() and _renders_with("cuda_ad_rgb"):
        return "cuda_ad_rgb"
    path = os.environ.get("DRJIT_LIBLLVM_PATH", "")
    match = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", os.path.basename(path))
    if path and os.path.exists(path) and match is not None and int(match.group(1)) >= 16 \
            and _renders_with("llvm_ad_rgb"):
        return "llvm_ad_rgb"
    return "scalar_rgb"


def mitsuba_scene(
    density: np.ndarray,
    grid: object,
    camera: Camera,
    sun: Sun,
    settings: RenderSettings | None = None,
    max_depth: int = 2,
    spp: int = 256,
    seed: int = 0,
    sky: Sky | SkyView | None = None,
    ground: Ground | None = None,
    rr_depth: int | None = None,
) -> dict:
    """The Mitsuba scene dictionary (call after ``mitsuba.set_variant``). ``sky`` adds a constant environment
    emitter (a ``Sky``) or the physical sky's environment map (a ``SkyView``, which also colours the sun) and
    ``ground`` a diffuse plane at z = 0 (for final frames; the validation uses neither).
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
    irradiance = np.asarray(sun.irradiance, dtype=np.float64)
    if isinstance(sky, SkyView):
        extras["sky"] = {"type": "envmap", "bitmap": mi.Bitmap(sky_envmap(sky)),
                         "to_world": T().rotate([1.0, 0.0, 0.0], 90.0)}
        e0 = float(sky.atmosphere.settings.sun_irradiance)
        irradiance = irradiance * sky.sun_irradiance(centre).astype(np.float64) / max(e0, 1e-30)
    elif sky is not None:
        extras["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": np.asarray(sky.radiance).tolist()}}
    if ground is not None:
        reach = 50.0 * float(extent.max())
        reflectance: dict = {"type": "rgb", "value": np.asarray(ground.albedo).tolist()}
        texture = ground.texture
        if texture is not None:
            # the rectangle's uv spans [centre - reach, centre + reach]; the tile repeats every texture.scale metres
            # from the world origin, its row 0 at the tile's min y (Mitsuba's v runs down the image)
            tiles = 2.0 * reach / texture.scale
            u0 = (centre[0] - reach) / texture.scale
            v0 = (centre[1] - reach) / texture.scale
            to_uv = mi.ScalarTransform3f().translate([u0, v0]).scale([tiles, tiles])
            reflectance = {"type": "bitmap", "bitmap": mi.Bitmap(np.array(texture.tile)), "raw": True,
                           "wrap_mode": "repeat", "filter_type": "bilinear", "to_uv": to_uv}
        extras["ground"] = {
            "type": "rectangle",
            "to_world": T().translate([float(centre[0]), float(centre[1]), 0.0]).scale([reach, reach, 1.0]),
            "bsdf": {"type": "diffuse", "reflectance": reflectance},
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
            "irradiance": {"type": "rgb", "value": irradiance.tolist()},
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
    sky: Sky | SkyView | None = None,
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
