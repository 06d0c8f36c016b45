"""One USD stage per run: the OpenVDB sequence as a volume, the particles, the sun, the sky and the camera.

``write_stage`` builds ``exports/scene.usda`` from the run's ``exports/scene.json`` (``cumuliform.export.dcc``) and
its one-frame USD points files:

* ``/Cloud`` (the default prim, an Xform) plays the points files as value clips (``UsdUtils.StitchClips``; beside
  the stage, ``scene.topology.usda`` holds the prims and ``scene.manifest.usda`` the animated attributes), so
  ``/Cloud/Particles`` is one time-sampled ``UsdGeom.Points`` of which a reader loads only the frame it shows.
* ``/Cloud/Volume``, a ``UsdVol.Volume`` with one ``UsdVol.OpenVDBAsset`` field per grid (``field:density``, and
  ``field:level``, ``field:temperature``, ``field:vel`` when exported): ``filePath`` holds one time sample per
  frame, the frame's .vdb file relative to the stage; ``fieldName`` the grid's name; ``fieldDataType`` float or
  half (float3 / half3 for ``vel``, whose ``vectorDataRoleHint`` is Vector); ``fieldClass`` fogVolume
  (``vel``: unknown). Its extent is the animation's grid.
* ``/Cloud/Sun``, a ``UsdLux.DistantLight`` shining along -``direction`` of the scene's sun (``intensity`` its
  strength, the irradiance perpendicular to its rays; ``color`` its colour; ``angle`` 0.53 degrees, the sun's
  disk), and ``/Cloud/Sky``, a ``UsdLux.DomeLight`` of the sky's uniform radiance.
* ``/Cloud/Camera``, a ``UsdGeom.Camera`` with the picture's view: its vertical field of view is
  ``2 atan(verticalAperture / (2 focalLength))``, its apertures have the picture's aspect; time-sampled when the
  view changes from frame to frame.

Time codes are simulation steps, as the points' and the .vdb files' numbers; ``timeCodesPerSecond`` and
``framesPerSecond`` are the video's fps, so one step plays as one frame (the video's pace when every step was
rendered; with ``every_steps`` N the stage holds each frame for N time codes). Metres (``metersPerUnit`` 1), z up.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdVol

from cumuliform.export.dcc import read_scene_file
from cumuliform.export.particles import stitch_usd_frames

__all__ = ["SUN_ANGLE_DEG", "camera_rows", "sun_rows", "write_stage"]

SUN_ANGLE_DEG = 0.53
"""The sun's angular diameter: the distant light's ``angle``."""

FIELD_APERTURE = 24.0
"""The camera's vertical aperture (USD's lens units; only its ratio to the focal length matters here)."""


def _look_at_rows(position: np.ndarray, forward: np.ndarray, up: np.ndarray) -> list[list[float]]:
    """A USD (row-vector) transform whose -z axis looks along ``forward`` with +y toward ``up``, at ``position``."""
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    return [[*right, 0.0], [*true_up, 0.0], [*(-forward), 0.0], [*position, 1.0]]


def camera_rows(camera: dict[str, Any]) -> list[list[float]]:
    """The USD transform of a scene.json camera (USD and Blender cameras look along their local -z, +y up)."""
    position = np.asarray(camera["position"], np.float64)
    return _look_at_rows(position, np.asarray(camera["target"], np.float64) - position,
                         np.asarray(camera["up"], np.float64))


def sun_rows(direction: Iterable[float]) -> list[list[float]]:
    """The USD transform of a distant light whose light travels along -``direction`` (toward the ground)."""
    d = np.asarray(list(direction), np.float64)
    d /= np.linalg.norm(d)
    up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.999 else np.array([0.0, 1.0, 0.0])
    return _look_at_rows(np.zeros(3), -d, up)


def write_stage(path: str | os.PathLike[str], scene_file: str | os.PathLike[str],
                points_files: Iterable[str | os.PathLike[str]]) -> Path:
    """Write the run's stage at ``path`` (``.usda``, beside ``scene_file``) from its scene.json and its one-frame
    points files (one per frame of scene.json, in order), atomically as ``stitch_usd_frames`` writes."""
    target = Path(path)
    scene = read_scene_file(scene_file)
    if target.parent.resolve() != Path(scene_file).parent.resolve():
        raise ValueError(f"the stage {target} must sit beside its scene file {scene_file}")
    files = list(points_files)
    if len(files) != len(scene["frames"]):
        raise ValueError(f"{len(files)} points files for the {len(scene['frames'])} frames of {scene_file}")
    steps = [int(frame["step"]) for frame in scene["frames"]]

    def decorate(stage: Usd.Stage) -> None:
        stage.GetRootLayer().customLayerData = {"cumuliform:scene": str(scene["scene"]),
                                                "cumuliform:dt_s": float(scene["dt_s"])}
        _volume(stage, scene, steps)
        _lights(stage, scene)
        _camera(stage, scene, steps)

    return stitch_usd_frames(target, files, fps=float(scene["fps"]), prim_path="/Cloud", decorate=decorate)


def _volume(stage: Usd.Stage, scene: dict[str, Any], steps: list[int]) -> None:
    volume = UsdVol.Volume.Define(stage, "/Cloud/Volume")
    grid = scene["grid"]
    lo = np.asarray(grid["origin"], np.float64)
    hi = lo + float(grid["voxel_size"]) * np.asarray(grid["shape_xyz"], np.float64)
    volume.CreateExtentAttr([Gf.Vec3f(*lo), Gf.Vec3f(*hi)])
    half = bool(scene["half"])
    for name in scene["grids"]:
        field = UsdVol.OpenVDBAsset.Define(stage, f"/Cloud/Volume/{name}")
        field.CreateFieldNameAttr(name)
        vector = name == "vel"
        field.CreateFieldDataTypeAttr(("half" if half else "float") + ("3" if vector else ""))
        field.CreateFieldClassAttr("unknown" if vector else "fogVolume")
        if vector:
            field.CreateVectorDataRoleHintAttr("Vector")
        file_path = field.CreateFilePathAttr()
        for step, frame in zip(steps, scene["frames"]):
            file_path.Set(Sdf.AssetPath(f"./{frame['file']}"), step)
        volume.CreateFieldRelationship(name, field.GetPath())


def _lights(stage: Usd.Stage, scene: dict[str, Any]) -> None:
    sun = scene["frames"][0]["sun"]
    light = UsdLux.DistantLight.Define(stage, "/Cloud/Sun")
    light.CreateIntensityAttr(float(sun["strength"]))
    light.CreateColorAttr(Gf.Vec3f(*sun["colour"]))
    light.CreateAngleAttr(SUN_ANGLE_DEG)
    light.AddTransformOp().Set(Gf.Matrix4d(sun_rows(sun["direction"])))
    sky = UsdLux.DomeLight.Define(stage, "/Cloud/Sky")
    sky.CreateIntensityAttr(float(scene["sky"]["strength"]))
    sky.CreateColorAttr(Gf.Vec3f(*scene["sky"]["colour"]))


def _camera(stage: Usd.Stage, scene: dict[str, Any], steps: list[int]) -> None:
    camera = UsdGeom.Camera.Define(stage, "/Cloud/Camera")
    views = [frame["camera"] for frame in scene["frames"]]
    first = views[0]
    aspect = first["width"] / first["height"]
    camera.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    camera.CreateVerticalApertureAttr(FIELD_APERTURE)
    camera.CreateHorizontalApertureAttr(FIELD_APERTURE * aspect)
    extent = np.asarray(scene["grid"]["shape_xyz"], np.float64) * float(scene["grid"]["voxel_size"])
    camera.CreateClippingRangeAttr(Gf.Vec2f(1.0, float(100 * np.linalg.norm(extent))))
    focal, transform = camera.CreateFocalLengthAttr(), camera.AddTransformOp()
    animated = any(view != first for view in views)
    samples = zip(steps, views) if animated else [(Usd.TimeCode.Default(), first)]
    for time, view in samples:
        focal.Set(0.5 * FIELD_APERTURE / math.tan(math.radians(view["fov_deg"]) / 2), time)
        transform.Set(Gf.Matrix4d(camera_rows(view)), time)
