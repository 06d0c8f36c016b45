"""A scene being tuned: the file's tables with the page's changes, the Scene the loader builds from them, and every
stage of its preview kept until one of that stage's inputs changes.

The page's changes are written into the tables the file gave (``tomllib``'s reading of it) and the whole file is
read again by ``cumuliform.scene.parse_scene``: the same checks, the same one-line errors, and keys left out of the
file keep following their defaults (``[map] seed`` follows ``[scene] seed`` until it is set). A change that the
loader refuses, or that the simulation refuses (``MappingError``), leaves the last good scene on screen and its
error in ``error``.

The stages, each cached with the inputs it was made from (``STAGES``, in order)::

    density map   [map] (and its picture)
    primitive     [primitive]                      (the disk cache; kept across every change the page can make)
    vapour        density map, [atmosphere], [scene] seed and steps
    genealogy     vapour, primitive, [mapping]     (and with it the counts-over-steps plot)
    grid          genealogy, the animation's steps, the voxel budget
    splat         grid, the step
    sky           [sky], the sun and the other [render] keys of the picture (the sky model's tables)
    render        splat, sky, [camera], the [render] keys the picture depends on (shading, ...), preview size
    tone map      render, exposure

so a sun change re-renders the cached density, an exposure change only tone-maps again, a mapping change rebuilds
the genealogy but not the vapour, and a map change re-simulates. The vapour and genealogy stages are
``HybridSimulation.build``'s forward pass cut in two (same random streams); a test holds them to the same bytes.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import io
import json
import re
import tempfile
import threading
import time
import tomllib
from collections import OrderedDict
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numba
import numpy as np
from PIL import Image

from cumuliform._threading import KERNEL_LOCK
from cumuliform.atomic import atomic_output
from cumuliform.cloudstep import StepBuffers
from cumuliform.declare import keys_of
from cumuliform.frames import simulation_grid
from cumuliform.grid import GridSpec
from cumuliform.hybrid import HybridSimulation, load_primitives, map_copies, raise_vapour
from cumuliform.mapping import CloudMapper
from cumuliform.outputs import MANIFEST_NAME
from cumuliform.render import render, tonemap
from cumuliform.render.params import RenderParams
from cumuliform.render.camera import Camera
from cumuliform.render.sky_params import Lights, SceneLights
from cumuliform.report import save_counts_plot
from cumuliform.scene import Scene, SceneError, load_scene, parse_scene, preset_names, preset_path, preset_text
from cumuliform.scene._toml import toml_key, toml_value
from cumuliform.scene.schema import table_items
from cumuliform.scene.writing import scene_to_toml
from cumuliform.volume import SplatWorkspace, sample_steps, step_density

__all__ = ["PREVIEW_MAX_VOXELS", "PREVIEW_SETTINGS", "PREVIEW_WIDTH", "STAGES", "PreviewSession", "SessionError",
           "new_workdir", "preview_params", "preview_size", "render_preview"]

STAGES = ("density map", "primitive", "vapour", "genealogy", "grid", "splat", "sky", "render", "tone map")

PREVIEW_WIDTH = 480
"""Widest side of the preview picture."""

PREVIEW_MAX_VOXELS = 2_000_000
"""The preview's voxel budget: the scene's own, up to this. The renderer's costs per voxel (the sun's optical
depths, the march's steps) dominate a small picture: fig7a's animation grid (5.6 million voxels of 35 m)
rendered its last step in 0.84 s at 480 x 270, the same grid coarsened to 2 million voxels (50 m) in 0.70 s."""

PREVIEW_SETTINGS = {"ms_paths": 50_000, "step_voxels": 1.0, "antialias": False}
"""What the preview trades for speed, against a frame's defaults (docs/preview.md): 50,000 multiple-scattering
paths instead of a frame's 400,000 (its time budget, about 1.5 s on thick clouds whatever the picture's size;
fig7a's last step at 480 x 270 kept its mean radiance, ratio 1.000, with 8.7 % relative RMSE of noise against
the budget of then, 200,000), camera-ray steps of a voxel instead of half (0.2 % RMSE) and no adaptive
anti-aliasing (5-7 % at the clouds' edges). fig7a's last step: 0.70 s with the defaults of then, 0.43 s with the
paths cut, 0.31 s with all."""

FRAME_CACHE = 96
"""Rendered preview frames kept (PNG, about 100 kB each), so scrubbing back over a frame shows it at once."""

HDR_FREE_KEYS = ("exposure", "fps", "every_steps", "start_step", "end_step", "max_voxels")
"""[render] keys the linear picture of one step does not depend on (exposure: the tone map; the others: which steps
an animation has, the grid)."""


class SessionError(ValueError):
    """A request the preview refuses (a step outside the scene, a map of the wrong size, a file that exists)."""


def preview_params(scene_render: RenderParams, longest: int = PREVIEW_WIDTH) -> RenderParams:
    """A scene's [render] at the preview's size, with the builtin renderer and the preview's voxel budget."""
    width, height = preview_size(scene_render.width, scene_render.height, longest)
    return dataclasses.replace(scene_render, width=width, height=height, renderer="builtin",
                               max_voxels=min(scene_render.max_voxels, PREVIEW_MAX_VOXELS))


def render_preview(density: np.ndarray, grid: GridSpec, camera: Camera, lights: Lights,
                   params: RenderParams) -> np.ndarray:
    """The preview's linear picture: the builtin renderer with ``PREVIEW_SETTINGS``."""
    settings = dataclasses.replace(params.settings(numba.get_num_threads()), **PREVIEW_SETTINGS)
    return render(density, grid, camera, *lights, params.shading, settings)


def preview_size(width: int, height: int, longest: int = PREVIEW_WIDTH) -> tuple[int, int]:
    """The preview picture's (width, height): the scene's aspect, its longest side ``longest`` or the scene's own
    if that is smaller (a preview never has more pixels than the animation), each side at least 16."""
    scale = min(1.0, longest / max(width, height))
    return max(16, round(width * scale)), max(16, round(height * scale))


class _Stages:
    """Each stage's value, the inputs it was made from and a version that grows when it is remade."""

    def __init__(self) -> None:
        self._inputs: dict[str, Any] = {}
        self._values: dict[str, Any] = {}
        self._versions: dict[str, int] = {}
        self.rebuilt: dict[str, float] = {}

    def get(self, name: str, inputs: Any, make: Callable[[], Any]) -> Any:
        if name not in self._values or self._inputs[name] != inputs:
            started = time.perf_counter()
            value = make()  # a failure keeps the old value and inputs: the next request tries again
            self._values[name], self._inputs[name] = value, inputs
            self._versions[name] = self._versions.get(name, 0) + 1
            self.rebuilt[name] = self.rebuilt.get(name, 0.0) + time.perf_counter() - started
        return self._values[name]

    def version(self, name: str) -> int:
        return self._versions.get(name, 0)

    def take_rebuilt(self) -> dict[str, float]:
        """The stages remade since the last call, with their seconds, in pipeline order."""
        rebuilt, self.rebuilt = self.rebuilt, {}
        return {name: rebuilt[name] for name in STAGES if name in rebuilt}


def _toml_text(data: dict[str, Any]) -> str:
    """A scene file of these tables (values as TOML reads them, or as JSON brings them from the page)."""
    lines = []
    for table, values in data.items():
        lines.append(f"[{toml_key(table)}]")
        lines += [f"{toml_key(key)} = {toml_value(value)}" for key, value in values.items()]
    return "\n".join(lines) + "\n"


def _png(pixels: np.ndarray) -> bytes:
    out = io.BytesIO()
    Image.fromarray(pixels).save(out, format="PNG", compress_level=1)
    return out.getvalue()


class PreviewSession:
    """One scene on the preview page. Thread-safe: one request computes at a time, kernels under ``KERNEL_LOCK``."""

    def __init__(self, text: str, *, file: str, name: str, source: Path | None, workdir: Path,
                 preset: bool = False, preview_width: int = PREVIEW_WIDTH,
                 progress: Callable[[str, int, int], None] | None = None) -> None:
        self.file, self.default_name, self.source, self.preset = file, name, source, preset
        self.workdir = Path(workdir)
        self.preview_width = preview_width
        self._data: dict[str, Any] = tomllib.loads(text)
        self._original_map = copy.deepcopy(self._data.get("map", {}))
        self._lock = threading.RLock()
        self._stages = _Stages()
        self._frames: OrderedDict[Any, bytes] = OrderedDict()
        self._progress = progress
        self._last_picture: str | None = None
        self._counts: tuple[int, bytes] | None = None
        self._counts_lock = threading.Lock()
        self._buffers: tuple[CloudMapper, StepBuffers] | None = None
        self.scene = parse_scene(text, file=file, name=name, source=source)
        with KERNEL_LOCK:
            self.sim = self._simulation(self.scene)
        self.error: SceneError | str | None = None
        self.last_rebuilt: dict[str, float] = self._stages.take_rebuilt()

    @classmethod
    def open(cls, preset_or_path: str, workdir: Path, **options: Any) -> PreviewSession:
        """A preset by name or a scene file by path, as ``load_scene`` finds it (its SceneError for a bad one)."""
        load_scene(preset_or_path)  # the loader's own errors for a missing, unreadable or bad file
        if preset_or_path in preset_names():
            return cls(preset_text(preset_or_path), file=f"{preset_or_path}.toml", name=preset_or_path,
                       source=preset_path(preset_or_path), workdir=workdir, preset=True, **options)
        path = Path(preset_or_path)
        return cls(path.read_bytes().decode("utf-8-sig"), file=preset_or_path, name=path.stem or "scene",
                   source=path.absolute(), workdir=workdir, **options)

    # --- the simulation, stage by stage ---

    def _simulation(self, scene: Scene) -> HybridSimulation:
        stages = self._stages
        density = stages.get("density map", (scene.map, scene.image_path()), scene.density_map)
        primitives, library = stages.get("primitive", (scene.primitive, scene.mapping.species),
                                         lambda: load_primitives(scene, progress=self._progress))
        record = stages.get("vapour", (stages.version("density map"), scene.atmosphere, scene.wind, scene.seed,
                                       scene.steps),
                            lambda: raise_vapour(scene, density))
        genealogy = stages.get("genealogy", (stages.version("vapour"), stages.version("primitive"), scene.mapping),
                               lambda: map_copies(scene, record, library, density))
        previous: HybridSimulation | None = getattr(self, "sim", None)
        if previous is not None and previous.genealogy is genealogy:  # the steps' particles stay as they were
            return dataclasses.replace(previous, scene=scene)
        return HybridSimulation(scene, density, primitives, record, genealogy,
                                CloudMapper(genealogy, record, library), {})

    # --- changes from the page ---

    def apply(self, changes: Iterable[tuple[str, str, Any]]) -> dict[str, Any]:
        """Set ``[table] key = value`` for each change (None: leave the key out, back to its default), read the
        scene again and rebuild what the change invalidates; returns ``state()``."""
        with self._lock:
            data = copy.deepcopy(self._data)
            for table, key, value in changes:
                values = data.setdefault(str(table), {})
                if value is None:
                    values.pop(str(key), None)
                else:
                    values[str(key)] = value
                if (table, key) == ("map", "kind"):
                    self._follow_map_kind(values)
            self._data = data
            try:
                scene = parse_scene(_toml_text(data), file=self.file, name=self.default_name, source=self.source)
                with KERNEL_LOCK:
                    self.sim = self._simulation(scene)
            except SceneError as error:
                self.error = error
            except ValueError as error:  # what the simulation refuses (MappingError: too many cloud particles)
                self.error = f"{self.file}: {error}"
            else:
                self.scene, self.error = scene, None
            self.last_rebuilt = self._stages.take_rebuilt()
            return self.state()

    def _follow_map_kind(self, values: dict[str, Any]) -> None:
        """A map kind other than "image" drops the picture (the loader refuses one there); "image" takes back the
        last picture painted or loaded, if the file names none."""
        if values.get("kind") == "image":
            if "image" not in values and self._last_picture is not None:
                values["image"] = self._last_picture
        elif "image" in values:
            self._last_picture = values.pop("image")

    def paint_map(self, picture: np.ndarray) -> dict[str, Any]:
        """A painted map, (ny, nx) values in [0, 1] in picture order (row 0 the far, max-y edge): saved as a 16-bit
        PNG and set as the scene's ``[map] kind = "image"``."""
        picture = np.asarray(picture, dtype=np.float64)
        if picture.ndim != 2 or not np.isfinite(picture).all():
            raise SessionError(f"a painted map must be a finite 2D array, got shape {picture.shape}")
        pixels = np.rint(np.clip(picture, 0.0, 1.0) * 65535).astype(np.uint16)
        data = _png_16(pixels)
        return self._use_picture(data, ".png", (picture.shape[1], picture.shape[0]))

    def load_picture(self, data: bytes, filename: str) -> dict[str, Any]:
        """A picture loaded in the page becomes the map, resampled to the map's current resolution."""
        suffix = Path(filename).suffix.lower()
        if not re.fullmatch(r"\.[a-z0-9]{1,5}", suffix):
            suffix = ".png"
        shape = self.sim.density.shape
        return self._use_picture(data, suffix, (shape[1], shape[0]))

    def _use_picture(self, data: bytes, suffix: str, resolution: tuple[int, int]) -> dict[str, Any]:
        path = self.workdir / f"map-{hashlib.sha256(data).hexdigest()[:12]}{suffix}"
        path.write_bytes(data)
        self._last_picture = str(path)
        return self.apply([("map", "kind", "image"), ("map", "image", str(path)),
                           ("map", "resolution", f"{resolution[0]}x{resolution[1]}")])

    def reset_map(self) -> dict[str, Any]:
        """The file's own [map] table back."""
        with self._lock:
            self._data["map"] = copy.deepcopy(self._original_map)
            return self.apply([])

    # --- what the page shows ---

    def animation_steps(self) -> list[int]:
        """The steps `cumuliform run` renders for the scene on screen."""
        return self.scene.render.steps(self.sim.steps, self.sim.record.first_condensation_step)

    def frame(self, step: int) -> tuple[bytes, dict[str, float]]:
        """The preview picture of ``step`` (PNG) and the stages remade for it, with their seconds."""
        with self._lock:
            sim = self.sim
            if not (isinstance(step, int) and 0 <= step <= sim.steps):
                raise SessionError(f"step {step!r}: expected a step of the scene, 0 to {sim.steps}")
            params = preview_params(self.scene.render, self.preview_width)
            steps = params.steps(sim.steps, sim.record.first_condensation_step)
            stages = self._stages
            hdr_inputs = dataclasses.replace(params, **{k: keys_of(RenderParams)[k].default for k in HDR_FREE_KEYS})
            with KERNEL_LOCK:
                grid, workspace, out = stages.get(
                    "grid", (stages.version("genealogy"), tuple(sample_steps(steps)), params.max_voxels),
                    lambda: self._grid(sim, steps, params.max_voxels))
                cached = (stages.version("grid"), hdr_inputs, self.scene.camera, self.scene.sky, params.exposure, step)
                if cached in self._frames:
                    self._frames.move_to_end(cached)
                    return self._frames[cached], stages.take_rebuilt()
                if self._buffers is None or self._buffers[0] is not sim.mapper:
                    self._buffers = (sim.mapper, sim.step_buffers())
                density = stages.get("splat", (stages.version("grid"), step), lambda: step_density(
                    sim.step(step, self._buffers[1]), grid, numba.get_num_threads(), workspace, out,
                    ceiling=sim.max_cloud_water()).density)
                camera = self.scene.camera.camera(grid, params.width, params.height, step)
                lights = stages.get("sky", (self.scene.sky, hdr_inputs), lambda: SceneLights.of_scene(
                    self.scene, params))
                hdr = stages.get(
                    "render", (stages.version("splat"), stages.version("sky"), hdr_inputs, self.scene.camera),
                    lambda: render_preview(density, grid, camera, lights(camera), params))
                png = stages.get("tone map", (stages.version("render"), params.exposure),
                                 lambda: _png(tonemap(hdr, params.exposure)))
            self._frames[cached] = png
            while len(self._frames) > FRAME_CACHE:
                self._frames.popitem(last=False)
            return png, stages.take_rebuilt()

    @staticmethod
    def _grid(sim: HybridSimulation, steps: list[int], max_voxels: int) -> tuple[Any, SplatWorkspace, np.ndarray]:
        grid = simulation_grid(sim, steps, max_voxels)
        return grid, SplatWorkspace(numba.get_num_threads(), grid.n_voxels), np.empty(grid.shape, np.float32)

    def counts_png(self) -> bytes:
        """The counts-over-steps plot of the scene on screen (``report.save_counts_plot``), remade when the genealogy
        is. Drawn outside the session's lock (half a second of matplotlib), so frames keep coming meanwhile."""
        with self._lock:
            sim, version = self.sim, self._stages.version("genealogy")
            if self._counts is not None and self._counts[0] == version:
                return self._counts[1]
        with self._counts_lock:
            path = save_counts_plot(sim, self.workdir / f"counts-{version}.png")
            png = path.read_bytes()
            path.unlink()
        with self._lock:
            self._counts = (version, png)
        return png

    def map_picture(self) -> np.ndarray:
        """The density map in picture order (row 0 the far, max-y edge), float32: what the page paints on."""
        with self._lock:
            return np.ascontiguousarray(np.flipud(self.sim.density), dtype=np.float32)

    def values(self) -> dict[str, Any]:
        """Every key of the scene on screen, as its file writes it: {"table.key": value} (None where not set)."""
        return {f"{table}.{k.name}": k.file_value(getattr(values, k.name))
                for table, values in table_items(self.scene) for k in keys_of(type(values)).values()}

    def state(self) -> dict[str, Any]:
        """What the page shows besides the pictures (JSON-ready)."""
        with self._lock:
            sim, scene = self.sim, self.scene
            error = self.error
            counts = sim.step_counts()["cloud_particles_per_level"].sum(axis=1)
            return {
                "name": scene.name, "file": self.file, "steps": sim.steps, "values": self.values(),
                "error": None if error is None else str(error),
                "error_key": f"{error.table}.{error.key}" if isinstance(error, SceneError) and error.key else None,
                "rebuilt": self.last_rebuilt,
                "cloud_particles": [int(n) for n in counts],
                "first_condensation_step": int(sim.record.first_condensation_step),
                "animation_steps": self.animation_steps(),
                "map_shape": list(sim.density.shape), "map_version": self._stages.version("density map"),
                "counts_version": self._stages.version("genealogy"),
                "preview_size": list(preview_size(scene.render.width, scene.render.height, self.preview_width)),
                "renderer": scene.render.renderer,
            }

    # --- saving ---

    def save_default(self) -> Path:
        """Where "Save scene" offers to write: NAME-tuned.toml beside the scene's file, or here for a preset."""
        folder = Path.cwd() if self.preset or self.source is None else self.source.parent
        return folder / f"{self.scene.name}-tuned.toml"

    def save(self, path: str | Path, overwrite: bool = False) -> list[Path]:
        """Write the scene on screen as a complete scene file (``scene_to_toml``), an image map's picture beside it
        as ``NAME_map.SUFFIX``; check that the file loads back as that scene; returns the files written."""
        with self._lock:
            target = Path(path).expanduser()
            if target.suffix != ".toml":
                raise SessionError(f"{target}: expected a scene file name ending in .toml")
            if target.exists() and not overwrite:
                raise SessionError(f"{target} exists (tick overwrite to replace it)")
            if not target.parent.is_dir():
                raise SessionError(f"{target.parent}: no such folder")
            scene, picture = self.saved_scene(target)
            files = [target]
            if picture is not None:
                beside = target.with_name(scene.map.image)
                if picture.resolve() != beside.resolve():
                    with atomic_output(beside) as f:
                        f.write(picture.read_bytes())
                files.append(beside)
            with atomic_output(target) as f:
                f.write(scene_to_toml(scene).encode())
            if load_scene(target) != scene:
                raise SessionError(f"{target}: written, but it does not load back as the scene on screen")
            return files

    def saved_scene(self, target: Path) -> tuple[Scene, Path | None]:
        """The scene on screen as a file at ``target`` holds it (an image map's picture renamed to sit beside it),
        and the picture to copy there. SessionError while the page shows an error: a file must hold what is seen."""
        if self.error is not None:
            raise SessionError(f"the page shows an error; fix it first ({self.error})")
        scene, picture = self.scene, self.scene.image_path()
        if picture is not None:
            scene = dataclasses.replace(scene, map=dataclasses.replace(
                scene.map, image=f"{target.stem}_map{picture.suffix}"))
        return scene, picture

    def save_for_run(self, folder: Path, overwrite: bool = False) -> tuple[Path, Scene]:
        """The scene on screen as ``folder/scene.toml`` (with its picture), for ``cumuliform run`` into ``folder``;
        refuses a folder holding another scene's run unless ``overwrite`` (its scene.toml would be lost)."""
        with self._lock:
            target = folder / "scene.toml"
            scene, _ = self.saved_scene(target)
            manifest = folder / MANIFEST_NAME
            if manifest.is_file() and not overwrite:
                try:
                    made_from = json.loads(manifest.read_text())["made_from"]["scene"]
                except (OSError, ValueError, KeyError, TypeError):
                    made_from = None
                if made_from != json.loads(json.dumps(scene.to_dict())):
                    raise SessionError(f"{folder} holds the output of another run; tick overwrite to replace it, "
                                       "or choose another folder")
            folder.mkdir(parents=True, exist_ok=True)
            self.save(target, overwrite=True)
            return target, scene


def _png_16(pixels: np.ndarray) -> bytes:
    """A 16-bit greyscale PNG of uint16 pixels (``noise.map_from_image`` reads it at full precision)."""
    out = io.BytesIO()
    Image.fromarray(pixels).save(out, format="PNG")  # uint16: mode "I;16"
    return out.getvalue()


def new_workdir() -> tempfile.TemporaryDirectory:
    """The session's scratch folder (painted maps, the counts plot), removed when the preview stops."""
    return tempfile.TemporaryDirectory(prefix="cumuliform-preview-")

