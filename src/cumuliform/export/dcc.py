"""What a DCC needs beside the volumes to rebuild a run's scene: every frame's view, and one scene file per run.

Each OpenVDB frame carries its view in its file metadata (``frame_metadata``: the step and its time, the grid, the
camera, the sun and sky, the exposure and the cloud's optical constants), written with the frame wherever it is
computed. At the end of the run the VDB output gathers them into ``exports/scene.json`` (``scene_description``),
which the Blender add-on (``cumuliform.blender``) and the USD stage (``cumuliform.export.stage``) read instead of
computing a camera of their own. The add-on reads it inside Blender, without cumuliform, so the format is plain
JSON, documented here and in docs/openvdb.md:

``format`` ("cumuliform scene"), ``version`` (1), ``scene`` (its name), ``units`` ("metres"), ``up_axis`` ("Z"),
``fps`` (the video's frames per second), ``dt_s`` (simulated seconds per step), ``grids`` (the grid names of every
frame, ``density`` first), ``half``, ``velocity`` (``{"grid": "vel", "unit": "m/s"}`` or null), ``grid``
(``origin``: world x, y, z of voxel [0, 0, 0]'s min corner; ``voxel_size``; ``shape_xyz``: voxels per axis),
``sky`` (``colour``, ``strength``: its uniform radiance), ``ground`` (``albedo``, or null), ``exposure``,
``material`` (``density_grid``, ``extinction_per_qc``: 1/m of extinction per kg/kg of cloud water, ``albedo``,
``phase_g``: the mean cosine of the renderer's two-lobe phase function, for renderers with one lobe), and
``frames``: one entry per frame of the video, in order, with ``frame`` (1, 2, ...: the video's frame number),
``step``, ``time_s``, ``file`` (the frame's OpenVDB file, relative to scene.json), ``camera`` (``position``,
``target``, ``up``, ``fov_deg``: the vertical field of view, ``width``, ``height``: the picture's pixels) and
``sun`` (``direction``: a unit vector toward the sun, ``colour``, ``strength``: irradiance perpendicular to its
rays, so a white surface facing it has radiance strength / pi).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

from cumuliform.export.base import Frame
from cumuliform.render.sky import SkyView

__all__ = ["SCENE_FILE", "SCENE_FORMAT", "SCENE_VERSION", "frame_metadata", "read_scene_file", "scene_description"]

SCENE_FILE = "exports/scene.json"
SCENE_FORMAT = "cumuliform scene"
SCENE_VERSION = 1

_CAMERA_KEYS = ("position", "target", "up", "fov_deg", "width", "height")
_SUN_KEYS = ("direction", "colour", "strength")


def _vec(values: Any) -> tuple[float, float, float]:
    return tuple(float(v) for v in values)  # type: ignore[return-value]


def frame_metadata(frame: Frame) -> dict[str, Any]:
    """A frame's view as OpenVDB file metadata (plain numbers, strings and 3-vectors)."""
    cloud, camera, grid = frame.cloud, frame.camera, frame.grid
    sun, sky, ground = frame.lights
    if isinstance(sky, SkyView):  # the physical sky as DCCs' plain lights: its sun and mean skylight at the cloud
        lo, hi = grid.bounds()
        centre = (lo + hi) / 2
        sun, sky = sky.sun(centre), sky.uniform_sky(float(centre[2]))
    settings = frame.render.settings()
    meta: dict[str, Any] = {
        "scene": frame.scene_name, "step": int(cloud.step), "time_s": float(cloud.time_s), "dt_s": float(cloud.dt_s),
        "grid_origin": _vec(grid.origin), "grid_voxel_size": float(grid.voxel_size),
        "grid_shape_xyz": tuple(int(n) for n in grid.shape[::-1]),
        "camera_position": _vec(camera.position), "camera_target": _vec(camera.target), "camera_up": _vec(camera.up),
        "camera_fov_deg": float(camera.fov_deg), "camera_width": int(camera.width), "camera_height": int(camera.height),
        "sun_direction": _vec(sun.direction), "sun_colour": _vec(sun.colour), "sun_strength": float(sun.strength),
        "sky_colour": _vec(sky.colour), "sky_strength": float(sky.strength),
        "exposure": float(frame.render.exposure),
        "extinction_per_qc": float(settings.extinction_per_qc), "albedo": float(settings.albedo),
        "phase_g": float((1 - settings.back_weight) * settings.g_forward + settings.back_weight * settings.g_back),
    }
    if ground is not None:
        meta["ground_albedo"] = _vec(ground.albedo)
    return meta


def scene_description(frames: Sequence[tuple[int, str, Mapping[str, Any]]], fps: int, grids: Sequence[str],
                      half: bool) -> dict[str, Any]:
    """The run's scene.json from its frames: (step, file relative to the output folder, that file's metadata)."""
    if not frames:
        raise ValueError("a scene description needs at least one frame")
    first = frames[0][2]
    for step, file, meta in frames:
        if meta.get("step") != step:
            raise ValueError(f"{file}: its metadata says step {meta.get('step')!r}, expected {step} (a file of "
                             "another run? rerun with --overwrite)")
    base = os.path.dirname(SCENE_FILE)
    return {
        "format": SCENE_FORMAT, "version": SCENE_VERSION, "scene": first["scene"], "units": "metres", "up_axis": "Z",
        "fps": int(fps), "dt_s": first["dt_s"], "grids": list(grids), "half": bool(half),
        "velocity": {"grid": "vel", "unit": "m/s"} if "vel" in grids else None,
        "grid": {"origin": list(first["grid_origin"]), "voxel_size": first["grid_voxel_size"],
                 "shape_xyz": list(first["grid_shape_xyz"])},
        "sky": {"colour": list(first["sky_colour"]), "strength": first["sky_strength"]},
        "ground": {"albedo": list(first["ground_albedo"])} if "ground_albedo" in first else None,
        "exposure": first["exposure"],
        "material": {"density_grid": "density", "extinction_per_qc": first["extinction_per_qc"],
                     "albedo": first["albedo"], "phase_g": first["phase_g"]},
        "frames": [{"frame": k + 1, "step": step, "time_s": meta["time_s"],
                    "file": os.path.relpath(file, base).replace(os.sep, "/"),
                    "camera": {key: _json(meta[f"camera_{key}"]) for key in _CAMERA_KEYS},
                    "sun": {key: _json(meta[f"sun_{key}"]) for key in _SUN_KEYS}}
                   for k, (step, file, meta) in enumerate(frames)],
    }


def _json(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def read_scene_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A run's scene.json, checked for its format and version (ValueError naming the file otherwise)."""
    try:
        scene = json.loads(open(path, encoding="utf-8").read())
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: not a readable cumuliform scene file ({error})") from None
    if not isinstance(scene, dict) or scene.get("format") != SCENE_FORMAT:
        raise ValueError(f"{path}: not a cumuliform scene file (format {SCENE_FORMAT!r} expected)")
    if scene.get("version") != SCENE_VERSION:
        raise ValueError(f"{path}: scene file version {scene.get('version')!r}, this cumuliform reads "
                         f"{SCENE_VERSION}")
    if not scene.get("frames"):
        raise ValueError(f"{path}: the scene file lists no frames")
    return scene
