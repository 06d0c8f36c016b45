"""Per-frame particle caches that artists' tools read: PLY, NumPy .npz, and one time-sampled USD points file.

A frame's particles travel as an *attribute dict*, name -> NumPy array, one entry per particle:

* ``position``: float32 (n, 3), x, y, z in metres, z up (the simulation's frame);
* ``level``: uint8 (n,), recursion level of the particle's copy, 1-based;
* ``copy_id``: int32 (n,), the copy of the primitive the particle belongs to (its index in the genealogy);
* ``age``: float32 (n,), seconds since the particle's copy started, (t - t0) * dt;
* ``cloud_water``: float32 (n,), cloud water mixing ratio in kg/kg; optional (present when the primitive has it).

``age`` is the copy's age, shared by all its particles: how long the copy has been growing on the simulation's
clock (t the frame's step, t0 the step the copy was selected, dt the atmosphere's step ``dt_s``). It is not the
primitive's own clock s = A (t - t0), which runs A times faster, nor the birth time of the single particle.

``step_attributes`` assembles the dict from a ``CloudStep``; ``write_ply`` / ``write_npz`` store one frame
per file, ``write_usd_points`` a whole animation in one file. Every writer is atomic: it writes a hidden temp
file beside the target and renames it over the target only once complete, so a crash or error leaves the earlier
file (or none) and no temp. Every writer and reader checks the dict (``check_attributes``) and raises a
ValueError naming the offending attribute.
"""

from __future__ import annotations

import math
import os
import zipfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import plyfile

from cumuliform.atomic import atomic_output, atomic_path
from cumuliform.cloudstep import CloudStep
from cumuliform.export.base import Frame, Output
from cumuliform.validation import as_real, is_finite_real

__all__ = ["ATTRIBUTES", "REQUIRED_ATTRIBUTES", "NpzOutput", "PlyOutput", "UsdOutput", "check_attributes",
           "read_npz", "read_ply", "read_usd_points", "step_attributes", "stitch_usd_frames", "write_npz", "write_ply",
           "write_usd_points"]

ATTRIBUTES: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "position": (np.dtype(np.float32), (3,)),
    "level": (np.dtype(np.uint8), ()),
    "copy_id": (np.dtype(np.int32), ()),
    "age": (np.dtype(np.float32), ()),
    "cloud_water": (np.dtype(np.float32), ()),
}
"""Every attribute a cache may hold, in file order: name -> (dtype, shape of one particle's value)."""

REQUIRED_ATTRIBUTES = ("position", "level", "copy_id", "age")
"""Attributes every cache holds; the others (``cloud_water``) are optional."""

PLY_PROPERTIES: dict[str, tuple[str, str]] = {
    "x": ("position", "<f4"), "y": ("position", "<f4"), "z": ("position", "<f4"),
    "level": ("level", "u1"), "copy_id": ("copy_id", "<i4"), "age": ("age", "<f4"),
    "cloud_water": ("cloud_water", "<f4"),
}
"""PLY vertex properties: name -> (attribute, little-endian type). PLY types: float, uchar, int, float, float."""

USD_SUFFIXES = (".usd", ".usda", ".usdc")
DEFAULT_WIDTH_M = 50.0
"""Default USD point width: the primitive's particle spacing (PrimitiveParams.spacing_m)."""


def check_attributes(attributes: Mapping[str, Any]) -> int:
    """The number of particles of an attribute dict; ValueError naming the attribute for anything wrong.

    Checked: the required attributes are present and no unknown ones; each is a NumPy array of exactly its
    dtype (no silent casts: a float64 ``age`` is refused) and shape (n, 3) or (n,); all have the same n.
    """
    if not isinstance(attributes, Mapping):
        raise ValueError(f"particle attributes must be a mapping of name -> array, got {type(attributes).__name__}")
    unknown = [name for name in attributes if name not in ATTRIBUTES]
    if unknown:
        raise ValueError(f"unknown particle attribute {unknown[0]!r}: expected names among {list(ATTRIBUTES)}")
    for name in REQUIRED_ATTRIBUTES:
        if name not in attributes:
            raise ValueError(f"particle attribute {name!r} is missing (required: {list(REQUIRED_ATTRIBUTES)})")
    n = None
    for name, (dtype, tail) in ATTRIBUTES.items():
        if name not in attributes:
            continue
        value = attributes[name]
        if not isinstance(value, np.ndarray):
            raise ValueError(f"particle attribute {name!r} must be a NumPy array, got {type(value).__name__}")
        if value.dtype != dtype:
            raise ValueError(f"particle attribute {name!r} must have dtype {dtype}, got {value.dtype}")
        if value.ndim != 1 + len(tail) or value.shape[1:] != tail:
            expected = "(n, 3)" if tail else "(n,)"
            raise ValueError(f"particle attribute {name!r} must have shape {expected}, got {value.shape}")
        if n is None:
            n = value.shape[0]
        elif value.shape[0] != n:
            raise ValueError(f"particle attribute {name!r} has {value.shape[0]} particles, but 'position' has {n}")
    assert n is not None
    return int(n)


def step_attributes(cloud: CloudStep) -> dict[str, np.ndarray]:
    """The attribute dict of one ``CloudStep``: position, level, copy id, age, and cloud water when the primitive
    carries it. The arrays are the step's own (``position`` may live in reused buffers): write them before the next
    step is evaluated."""
    attributes = {"position": cloud.positions, "level": cloud.level, "copy_id": cloud.copy_id, "age": cloud.age}
    if cloud.has("cloud_water"):
        attributes["cloud_water"] = cloud.cloud_water
    check_attributes(attributes)
    return attributes


# ---------------------------------------------------------------------------------------------------------- PLY


def write_ply(path: str | os.PathLike[str], attributes: Mapping[str, np.ndarray],
              comments: Iterable[str] = ()) -> Path:
    """Write one frame as a binary little-endian PLY (one ``vertex`` element), atomically; returns the path.

    Vertex properties, in order: ``float x, y, z; uchar level; int copy_id; float age`` and, when present,
    ``float cloud_water`` (25 bytes per particle, 21 without cloud water, plus a header of a few hundred bytes).
    ``comments``: extra header comment lines (ASCII, one line each), after the file's own.
    """
    n = check_attributes(attributes)
    names = [p for p, (attr, _) in PLY_PROPERTIES.items() if attr in attributes]
    vertex = np.empty(n, dtype=[(p, PLY_PROPERTIES[p][1]) for p in names])
    for axis, p in enumerate("xyz"):
        vertex[p] = attributes["position"][:, axis]
    for p in names[3:]:
        vertex[p] = attributes[PLY_PROPERTIES[p][0]]
    header = ["cumuliform particle cache", "units: metres, z up; age: seconds since the copy started",
              *(["cloud_water: kg/kg"] if "cloud_water" in attributes else []), *comments]
    for line in header:
        if not line.isascii() or "\n" in line or "\r" in line:
            raise ValueError(f"PLY comment {line!r} must be one line of ASCII text")
    data = plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], text=False, byte_order="<",
                           comments=header)
    with atomic_output(path) as f:
        data.write(f)
    return Path(path)


def read_ply(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The attribute dict of a PLY written by ``write_ply`` (or any PLY whose vertex element has its properties
    with the same types, in either byte order); ValueError for a file without them."""
    data = plyfile.PlyData.read(os.fspath(path), mmap=False)
    if "vertex" not in data:
        raise ValueError(f"{path}: PLY file has no 'vertex' element")
    vertex = data["vertex"].data
    present = vertex.dtype.names or ()
    for p in present:
        if p not in PLY_PROPERTIES:
            raise ValueError(f"{path}: unknown PLY vertex property {p!r}")
    out: dict[str, np.ndarray] = {}
    for p in present:
        want = np.dtype(PLY_PROPERTIES[p][1])
        got = vertex.dtype[p]
        if (got.kind, got.itemsize) != (want.kind, want.itemsize):
            raise ValueError(f"{path}: PLY vertex property {p!r} has type {got}, expected {want.newbyteorder('=')}")
    missing = [p for p in "xyz" if p not in present]
    if missing:
        raise ValueError(f"{path}: PLY vertex element lacks property {missing[0]!r} (particle attribute 'position')")
    out["position"] = np.column_stack([vertex[p].astype(np.float32) for p in "xyz"]).reshape(-1, 3)
    for p in present:
        attr, _ = PLY_PROPERTIES[p]
        if attr != "position":
            out[attr] = vertex[p].astype(ATTRIBUTES[attr][0])
    check_attributes(out)
    return out


# ---------------------------------------------------------------------------------------------------------- NPZ


def write_npz(path: str | os.PathLike[str], attributes: Mapping[str, np.ndarray], compressed: bool = False) -> Path:
    """Write one frame as a NumPy ``.npz`` (one array per attribute, under its name), atomically; returns the path.

    Uncompressed by default (fast, about 25 bytes per particle plus a few hundred bytes of zip headers);
    ``compressed=True`` uses zip deflate: smaller, slower to write. The path is used as given. The archive is
    what ``np.savez`` writes (one ``NAME.npy`` member per attribute), except that every member is dated
    1980-01-01 instead of now, so the same frame always has the same bytes (resumed and distributed runs
    compare checksums).
    """
    check_attributes(attributes)
    method = zipfile.ZIP_DEFLATED if compressed else zipfile.ZIP_STORED
    with atomic_output(path) as f, zipfile.ZipFile(f, "w", compression=method, allowZip64=True) as archive:
        for name in ATTRIBUTES:
            if name in attributes:
                member = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                member.compress_type = method
                with archive.open(member, "w", force_zip64=True) as stream:
                    np.lib.format.write_array(stream, np.asanyarray(attributes[name]), allow_pickle=False)
    return Path(path)


def read_npz(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The attribute dict of an ``.npz`` written by ``write_npz`` (loaded into memory; no pickles)."""
    with np.load(os.fspath(path), allow_pickle=False) as archive:
        out = {name: archive[name] for name in archive.files}
    check_attributes(out)
    return out


# ---------------------------------------------------------------------------------------------------------- USD


def _pxr():
    try:
        from pxr import Sdf, Usd, UsdGeom, Vt
    except ImportError as error:  # pragma: no cover - usd-core is a dependency
        raise ImportError("USD export needs the 'usd-core' package (pip install usd-core)") from error
    return Sdf, Usd, UsdGeom, Vt


_USD_PRIMVARS = {"level": "IntArray", "copy_id": "IntArray", "age": "FloatArray", "cloud_water": "FloatArray"}
"""USD primvar types. ``level`` is stored as int[] (not uchar[]): DCC importers read int primvars everywhere."""


def write_usd_points(path: str | os.PathLike[str], frames_attributes: Iterable[tuple[float, Mapping[str, np.ndarray]]],
                     fps: float = 24.0, width_m: float = DEFAULT_WIDTH_M,
                     prim_path: str = "/Cloud/Particles") -> Path:
    """Write an animation as ONE time-sampled USD file of a ``UsdGeom.Points`` prim, atomically; returns the path.

    ``frames_attributes``: (time code, attribute dict) pairs, time codes strictly increasing (e.g. the step, or the
    output frame number); every frame has the same attributes, and may hold any number of particles. Per time
    sample: ``points`` (positions), ``extent``, and the vertex primvars ``level`` (int), ``copy_id`` (int), ``age``
    (float) and ``cloud_water`` (float) when present. ``widths``: one constant value, ``width_m`` metres (default
    the primitive's particle spacing). Stage: up axis Z, metersPerUnit 1, timeCodesPerSecond = framesPerSecond =
    ``fps``, start/end time codes the first and last frame; the default prim is the points' top-level parent.

    The format follows the suffix: ``.usdc`` / ``.usd`` binary crate, ``.usda`` text. The stage is built in memory
    and exported once at the end to a hidden temp file with the same suffix beside ``path``, then renamed over it;
    an error on any frame leaves no file. Memory use is about the whole animation's data.
    """
    Sdf, Usd, UsdGeom, Vt = _pxr()
    target = Path(path)
    if target.suffix not in USD_SUFFIXES:
        raise ValueError(f"USD file {target} must end in one of {USD_SUFFIXES}")
    fps = as_real("fps", fps, 1e-6, 1e6)
    width_m = as_real("width_m", width_m, 0.0, math.inf)
    valid = isinstance(prim_path, str) and bool(Sdf.Path.IsValidPathString(prim_path))  # a result with a reason
    prim = Sdf.Path(prim_path) if valid else None
    if prim is None or not prim.IsAbsolutePath() or not prim.IsPrimPath():
        raise ValueError(f"prim_path must be an absolute prim path, like '/Cloud/Particles', got {prim_path!r}")

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    for ancestor in prim.GetPrefixes()[:-1]:
        UsdGeom.Xform.Define(stage, ancestor)
    stage.SetDefaultPrim(stage.GetPrimAtPath(prim.GetPrefixes()[0]))
    points = UsdGeom.Points.Define(stage, prim)
    points.CreateWidthsAttr(Vt.FloatArray([width_m]))
    points.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    primvars_api = UsdGeom.PrimvarsAPI(points)
    points_attr, extent_attr = points.CreatePointsAttr(), points.CreateExtentAttr()

    names: set[str] | None = None
    primvars = {}
    times: list[float] = []
    for index, item in enumerate(frames_attributes):
        try:
            time, attributes = item
        except (TypeError, ValueError):
            raise ValueError(f"frame {index}: expected a (time_code, attributes) pair, got {type(item).__name__}")
        if not is_finite_real(time):
            raise ValueError(f"frame {index}: time code must be a finite real number, got {time!r}")
        time = float(time)
        if times and time <= times[-1]:
            raise ValueError(f"frame {index}: time codes must increase, got {time!r} after {times[-1]!r}")
        check_attributes(attributes)
        if names is None:
            names = set(attributes)
            for name, type_name in _USD_PRIMVARS.items():
                if name in names:
                    primvars[name] = primvars_api.CreatePrimvar(name, getattr(Sdf.ValueTypeNames, type_name),
                                                                UsdGeom.Tokens.vertex)
        elif set(attributes) != names:
            raise ValueError(f"frame {index}: attributes {sorted(attributes)} differ from the first frame's "
                             f"{sorted(names)} (every time sample must carry the same primvars)")
        position = np.ascontiguousarray(attributes["position"])
        points_attr.Set(Vt.Vec3fArray.FromNumpy(position), time)
        if len(position):
            half = np.float32(width_m / 2)
            low, high = position.min(axis=0) - half, position.max(axis=0) + half
        else:
            low = high = np.zeros(3, np.float32)
        extent_attr.Set(Vt.Vec3fArray.FromNumpy(np.stack([low, high]).astype(np.float32)), time)
        for name, primvar in primvars.items():
            values = attributes[name]
            array = (Vt.IntArray.FromNumpy(values.astype(np.int32)) if _USD_PRIMVARS[name] == "IntArray"
                     else Vt.FloatArray.FromNumpy(np.ascontiguousarray(values)))
            primvar.Set(array, time)
        times.append(time)
    if not times:
        raise ValueError("write_usd_points needs at least one frame")
    stage.SetStartTimeCode(times[0])
    stage.SetEndTimeCode(times[-1])
    with atomic_path(target) as temp:
        _export(stage.GetRootLayer(), temp)
    return target


def _export(layer: Any, temp: Path) -> None:
    """Write the layer to ``temp`` (format by suffix)."""
    if not layer.Export(str(temp)):
        raise OSError(f"USD could not write {temp}")


def read_usd_points(path: str | os.PathLike[str],
                    prim_path: str | None = None) -> list[tuple[float, dict[str, np.ndarray]]]:
    """The (time code, attribute dict) frames of a USD file written by ``write_usd_points``.

    ``prim_path``: the points prim; default: the first ``UsdGeom.Points`` prim of the stage. ``level`` comes back
    as uint8 (stored as int).
    """
    Sdf, Usd, UsdGeom, Vt = _pxr()
    stage = Usd.Stage.Open(os.fspath(path))
    if stage is None:  # pragma: no cover - Open raises for unreadable files
        raise ValueError(f"{path}: not a USD stage")
    if prim_path is None:
        prim = next((p for p in stage.Traverse() if p.IsA(UsdGeom.Points)), None)
        if prim is None:
            raise ValueError(f"{path}: no UsdGeom.Points prim")
    else:
        prim = stage.GetPrimAtPath(prim_path)
        if not prim or not prim.IsA(UsdGeom.Points):
            raise ValueError(f"{path}: no UsdGeom.Points prim at {prim_path}")
    points = UsdGeom.Points(prim)
    primvars_api = UsdGeom.PrimvarsAPI(points)
    primvars = {name: primvars_api.GetPrimvar(name) for name in _USD_PRIMVARS if primvars_api.HasPrimvar(name)}
    frames = []
    for time in points.GetPointsAttr().GetTimeSamples():
        position = np.asarray(points.GetPointsAttr().Get(time), dtype=np.float32).reshape(-1, 3)
        attributes = {"position": np.ascontiguousarray(position)}
        for name, primvar in primvars.items():
            values = primvar.Get(time)
            attributes[name] = np.asarray(values if values is not None else [], dtype=ATTRIBUTES[name][0])
        check_attributes(attributes)
        frames.append((float(time), attributes))
    return frames


def stitch_usd_frames(path: str | os.PathLike[str], frame_files: Iterable[str | os.PathLike[str]],
                      fps: float = 24.0, prim_path: str = "/Cloud",
                      decorate: Callable[[Any], None] | None = None) -> Path:
    """One USD stage at ``path`` (``.usda``) that plays the one-frame USD files ``frame_files`` (written by
    ``write_usd_points``, ascending time codes) as value clips (``UsdUtils.StitchClips``): readers see one
    time-sampled ``Points`` prim, and only the frame being read is loaded. Beside it: ``NAME.topology.usda`` (the
    prims) and ``NAME.manifest.usda`` (which attributes are animated). Up axis Z, metres,
    timeCodesPerSecond = framesPerSecond = ``fps``; the default prim is ``prim_path``'s top prim. ``decorate``:
    called with the ``Usd.Stage`` before it is saved, to author more prims in it (``cumuliform.export.stage``).
    The three files are written under a temp folder and moved into place, the stage last, so a killed run never
    leaves a stage pointing at missing layers."""
    import shutil
    import tempfile

    from pxr import Sdf, Usd, UsdGeom, UsdUtils

    target = Path(path)
    if target.suffix != ".usda":
        raise ValueError(f"USD stage {target} must end in .usda")
    files = [Path(f) for f in frame_files]
    if not files:
        raise ValueError("stitch_usd_frames needs at least one frame file")
    with tempfile.TemporaryDirectory(prefix=".usd-stitch-", dir=target.parent) as temp:
        staged = Path(temp) / target.name
        layer = Sdf.Layer.CreateNew(str(staged))
        relative = [os.path.relpath(f, target.parent) for f in files]
        cwd = os.getcwd()
        os.chdir(target.parent)  # StitchClips records the clip paths relative to the stage as given
        try:
            ok = UsdUtils.StitchClips(layer, relative, Sdf.Path(prim_path))
        finally:
            os.chdir(cwd)
        if not ok:
            raise OSError(f"USD could not stitch {len(files)} frame files into {target}")
        stage = Usd.Stage.Open(layer)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.SetTimeCodesPerSecond(fps)
        stage.SetFramesPerSecond(fps)
        stage.SetDefaultPrim(stage.GetPrimAtPath(Sdf.Path(prim_path).GetPrefixes()[0]))
        if decorate is not None:
            decorate(stage)
        layer.Save()
        produced = sorted(Path(temp).iterdir(), key=lambda f: f.name == target.name)  # the stage last
        for file in produced:
            shutil.move(str(file), target.parent / file.name)
    return target


# ---------------------------------------------------------------------------------------------------- as outputs


class PlyOutput(Output):
    """A frame's particles for point renderers and simulators (Houdini, Blender's point clouds, Meshlab)."""

    name = "ply"
    help = "binary PLY particle cache per frame, exports/particles_NNNNN.ply"
    bytes_per_particle = 46  # the attribute arrays (21 B) and PLY's structured table (25 B)
    file_bytes_per_particle = 25

    def files(self, step: int) -> list[str]:
        return [f"exports/particles_{step:05d}.ply"]

    def write(self, frame: Frame, folder: Path) -> None:
        step = frame.cloud.step
        write_ply(folder / self.files(step)[0], step_attributes(frame.cloud),
                  comments=(f"cumuliform scene {frame.scene_name}, step {step}",))


class NpzOutput(Output):
    """A frame's particles as NumPy arrays, for scripts."""

    name = "npz"
    help = "NumPy particle cache per frame, exports/particles_NNNNN.npz"
    bytes_per_particle = 21
    file_bytes_per_particle = 25

    def files(self, step: int) -> list[str]:
        return [f"exports/particles_{step:05d}.npz"]

    def write(self, frame: Frame, folder: Path) -> None:
        write_npz(folder / self.files(frame.cloud.step)[0], step_attributes(frame.cloud))


class UsdOutput(Output):
    """The run as one USD stage (Houdini Solaris, Omniverse, usdview, Blender): the OpenVDB sequence as a volume
    with a time-sampled file path, the particles, the sun, the sky and the camera (``cumuliform.export.stage``).
    A one-frame USD points file is written with each frame; the stage, at the end, plays them as value clips. It
    needs the OpenVDB sequence and its scene.json: choosing usd chooses vdb too."""

    name = "usd"
    help = ("USD stage exports/scene.usda: the OpenVDB sequence as a UsdVol volume (vdb is written too), the "
            "particles (exports/usd/particles_NNNNN.usdc per frame), sun, sky and camera")
    bytes_per_particle = 37  # the attribute arrays and USD's own copy of them
    file_bytes_per_particle = 16
    STAGE = "exports/scene.usda"
    needs = ("vdb",)

    def files(self, step: int) -> list[str]:
        return [f"exports/usd/particles_{step:05d}.usdc"]

    def write(self, frame: Frame, folder: Path) -> None:
        cloud = frame.cloud
        write_usd_points(folder / self.files(cloud.step)[0], [(float(cloud.step), step_attributes(cloud))],
                         width_m=cloud.spacing_m)

    def run_files(self) -> list[str]:
        return [self.STAGE, self.STAGE.replace(".usda", ".topology.usda"), self.STAGE.replace(".usda", ".manifest.usda")]

    def finish(self, steps: Iterable[int], folder: Path, fps: int) -> None:
        from cumuliform.export.dcc import SCENE_FILE
        from cumuliform.export.stage import write_stage

        write_stage(folder / self.STAGE, folder / SCENE_FILE, [folder / self.files(step)[0] for step in steps])
