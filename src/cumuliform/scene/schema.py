"""The tables of a scene: ``MapSpec``, ``PaperReference`` and ``Scene``, which holds them with the stage modules'
``AtmosphereParams``, ``MappingParams``, ``PrimitiveParams`` and ``RenderParams``. Each is declared once
(``cumuliform.declare``): its keys, defaults, meanings, units and allowed values, and its rules.

``Scene``'s own rules are the checks across tables, so they run on every construction, a
``dataclasses.replace(scene, render=...)`` included. Besides the rules between keys (dt, list lengths, steps and
frame ranges inside the scene), they refuse what the scene alone shows to be absurd before anything is computed:

* sizes: the vapour particles the map may create (``atmosphere.generate``'s own bound), the vapour record's memory,
  the pixels of the whole animation, and (``RenderParams``, ``PrimitiveParams``) an image, a Mitsuba frame's
  samples, the voxel budget and the primitive set;
* empty results: no level-1 copy possible, or no vapour particle condensing within the scene's steps;
* a rise that runs away: vapour particles beyond 100 km, or heights that overflow.

The last two replay the two extreme vapour particles (starting at Pvz_min and at Pvz_max) with
``atmosphere.euler_step``, the run's own arithmetic. Until a particle condenses its state is an affine function of
its start height (eq. 5-9 on the dry branch are linear), so no particle of the run condenses before both extremes
have been tested: the earliest condensation step is exact, a bound the run cannot beat. After condensation the
replay is a sanity check, not a bound (the extremes are the particles that rise longest and from highest).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from cumuliform import noise
from cumuliform.atmosphere import MAX_HEIGHT_M, MAX_PARTICLES, AtmosphereParams, euler_step, initial_temperature
from cumuliform.atmosphere import simulate as simulate_atmosphere
from cumuliform.declare import Declared, key, keys_of, rule, table, tables_of
from cumuliform.mapping import MappingParams
from cumuliform.primitive.params import PrimitiveParams
from cumuliform.render.camera import CameraParams
from cumuliform.render.params import RenderParams
from cumuliform.render.sky_params import SkyParams
from cumuliform.wind import WindProfile

__all__ = ["DEFAULT_RESOLUTION", "MAP_KINDS", "MAX_PIXEL_FRAMES", "MAX_RECORD_BYTES", "MAX_STEPS", "MapSpec",
           "PRIMITIVE_KEYS", "PaperReference", "Scene", "TABLES", "picture_size"]

MAX_STEPS = 100_000
"""Most hybrid-simulation steps a scene may ask for (the paper runs 488-612; 100,000 steps are 11 days)."""

DEFAULT_RESOLUTION = (128, 128)
"""(nx, ny) of a noise map whose resolution is not given."""

MIN_SIGMA = 0.02
"""Narrowest "centre" bump: at 0.02 exp(-d^2 / 2 sigma^2) stays above 1e-272 on every cell (d^2 <= 0.5), so the bump
is positive everywhere and not flat, with or without noise. Narrower bumps underflow to 0 towards the corners, and
below about 0.018 / side on an even-sided map on every cell: no map at all, a failure of the run."""

MAX_RECORD_BYTES = 2**36
"""Largest vapour record (64 GiB): 84 bytes a vapour particle plus 40 a particle a checkpoint of 16 steps."""

MAX_PIXEL_FRAMES = 2**36
"""Most pixels of a whole animation (frames x width x height, 6.9e10): over a day of rendering at the builtin
renderer's 2 microseconds a pixel, and up to 200 GB of PNG frames."""

RENDER_SECONDS_PER_PIXEL = 2e-6
"""The builtin renderer's time a pixel ("about a second a frame" of 960 x 540), to state an animation's cost."""

_CHECKPOINT_EVERY: int = inspect.signature(simulate_atmosphere).parameters["checkpoint_every"].default

_RESOLUTION_TEXT = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def _parse_resolution(value: Any) -> tuple[int, int]:
    """A scene file's resolution, "300x125" or [300, 125], as (nx, ny)."""
    if isinstance(value, str):
        match = _RESOLUTION_TEXT.match(value)
        if match:
            return int(match[1]), int(match[2])
    elif isinstance(value, list) and len(value) == 2 and all(type(side) is int for side in value):
        return value[0], value[1]
    raise ValueError('expected "NXxNY" such as "300x125" (nx = 300 cells along x, ny = 125 along y) or [nx, ny]')


def _format_resolution(value: tuple[int, int]) -> str:
    return f"{value[0]}x{value[1]}"


def picture_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of a picture from its header, without decoding it; None if it cannot be read."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as image:
                return image.size
    except (OSError, ValueError, Image.DecompressionBombError):
        return None


@dataclass(frozen=True)
class MapSpec(Declared, table="map"):
    """The 2D density map fNoise(ix, iy) in [0, 1] (SPEC section 2): more density, more vapour, bigger clouds.

    Made by 1/f^beta noise, a centre-high bump, or from a painted picture.
    """

    kind: Literal["fbm", "centre", "image"] = key(
        "fbm", '"fbm": 1/f^beta noise by the FFT method; "centre": a smooth bump high at the centre (figure 6), '
               'optionally mixed with noise; "image": a painted picture, brighter is denser.')
    resolution: tuple[int, int] | None = key(
        None, 'Ground cells along x and y: "300x125" is nx = 300, ny = 125 (a map of shape (125, 300)); '
              '[300, 125] also works. Given for "image", the picture is resampled to it.',
        unit="cells", low=noise.MIN_SIDE, toml_type='string "NXxNY" or [nx, ny]',
        default_doc=f'`"{DEFAULT_RESOLUTION[0]}x{DEFAULT_RESOLUTION[1]}"`; kind "image": the picture\'s size',
        parse=_parse_resolution, format=_format_resolution)
    beta: float = key(3.0, 'Spectral exponent of the noise, power falling as f^-beta (the paper uses 2.7, 3.0, '
                           '3.3); "fbm" and "centre".', low=noise.BETA_RANGE[0], high=noise.BETA_RANGE[1])
    seed: int = key(0, 'Seed of the noise ("fbm", and "centre" with noise_amplitude > 0).', low=0, inherit="seed")
    image: str | None = key(None, 'Picture for kind = "image" (PNG, JPEG, TIFF, ...), relative to the scene file\'s '
                                  "folder; its top edge is the far (max y) side. Only with kind = \"image\".",
                            nonempty=True)
    sigma: float = key(0.2, 'Width of the "centre" bump, as a fraction of the map\'s side (narrower than 0.02 it '
                            "underflows to zero towards the corners).", low=MIN_SIGMA, high=1000.0)
    noise_amplitude: float = key(0.0, 'Share of 1/f^beta noise mixed into the "centre" bump (0: exactly symmetric, '
                                      "1: noise only).", low=0.0, high=1.0)

    @rule("resolution", f"nx x ny <= {noise.MAX_CELLS} cells (8192 x 8192).")
    def _cells(self) -> str | None:
        if self.resolution is None or self.resolution[0] * self.resolution[1] <= noise.MAX_CELLS:
            return None
        nx, ny = self.resolution
        return f"at most {noise.MAX_CELLS:,} cells in all ({nx} x {ny} = {nx * ny:,})"

    @rule("image", 'Given exactly when kind = "image".')
    def _image_with_its_kind(self) -> str | None:
        if self.kind == "image" and self.image is None:
            return 'a path to a picture (kind = "image" reads one)'
        if self.kind != "image" and self.image is not None:
            return f'no image with kind = "{self.kind}" (set kind = "image" to read a picture)'
        return None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.resolution is None and self.kind != "image":
            object.__setattr__(self, "resolution", DEFAULT_RESOLUTION)

    @property
    def shape(self) -> tuple[int, int] | None:
        """The NumPy shape (ny, nx) of the map, or None for an image map at the picture's own size."""
        if self.resolution is None:
            return None
        nx, ny = self.resolution
        return ny, nx


MAP_KINDS: tuple[str, ...] = keys_of(MapSpec)["kind"].choices


@dataclass(frozen=True)
class PaperReference(Declared, table="paper"):
    """What the paper reports for this scene, for tests and benchmarks to compare against (presets fill it in).

    Table 1 and the figure's captions.
    """

    cloud_particles: int | None = key(None, "Table 1: total cloud particles at the last step.", unit="particles",
                                      low=0)
    time_s: float | None = key(None, "Table 1: total simulation time on the paper's Pentium 4 3.8 GHz, excluding "
                                     "the primitive.", unit="s", low=0.0, low_open=True)
    frames_shown: tuple[int, ...] = key((), "Steps of the frames the paper's figure shows.", unit="steps", low=0,
                                        noun="steps")


@functools.lru_cache(maxsize=256)
def _rise(atmosphere: AtmosphereParams, steps: int) -> tuple[int, int]:
    """(first step at which a vapour particle condenses, first step at which one is above MAX_HEIGHT_M or no longer
    finite), each -1 if none by ``steps``: the particles starting at Pvz_min and Pvz_max, replayed as the run does."""
    z = np.array([atmosphere.Pvz_min_m, atmosphere.Pvz_max_m])
    tv = initial_temperature(atmosphere, z)
    uz = np.zeros(2)
    condensed = -1
    with np.errstate(all="ignore"):
        for step in range(steps + 1):
            if step:
                z, uz, tv = euler_step(atmosphere, z, uz, tv)
            if not (np.isfinite(z).all() and np.isfinite(tv).all() and z.max() <= MAX_HEIGHT_M):
                return condensed, step
            if condensed < 0 and (tv < atmosphere.Tdp_C).any():
                condensed = step
    return condensed, -1


PRIMITIVE_KEYS: tuple[str, ...] = tuple(keys_of(PrimitiveParams))
"""The primitive parameters a scene may set; the primitive's physical constants stay at their defaults."""


@dataclass(frozen=True)
class Scene(Declared, table="scene"):
    """What the scene is, how long it runs, and its master seed.

    In code: one hybrid simulation, its tables (map, atmosphere, mapping, primitive, render, paper), step count and
    master seed. Every construction checks every key of every table and the rules across them.
    """

    name: str = key("scene", "Short name, used to name outputs.", nonempty=True,
                    default_doc="the file's name, without .toml")
    description: str = key("", "One line saying what the scene shows.")
    figure: int | None = key(None, "The paper's figure this scene reproduces (leave out for a scene of your own).",
                             low=1)
    steps: int = key(500, "Steps of the hybrid simulation (eq. 7), each [atmosphere] dt_s long (the paper runs "
                          "488-612; 100,000 steps of 10 s are 11 days).", unit="steps", low=1, high=MAX_STEPS,
                     noun="a whole number of steps")
    seed: int = key(0, "Master seed: seeds the vapour generation, and [map] seed and [mapping] seed when they are "
                       "not given.", low=0)
    map: MapSpec = table(MapSpec)
    atmosphere: AtmosphereParams = table(AtmosphereParams)
    mapping: MappingParams = table(MappingParams)
    primitive: PrimitiveParams = table(PrimitiveParams)
    render: RenderParams = table(RenderParams)
    paper: PaperReference = table(PaperReference)
    wind: WindProfile = table(WindProfile)
    camera: CameraParams = table(CameraParams)
    sky: SkyParams = table(SkyParams)
    source: Path | None = field(default=None, compare=False, repr=False)
    """The file this scene was read from (None when built in code); relative image paths start at its folder."""

    def __post_init__(self) -> None:
        if self.source is not None:
            object.__setattr__(self, "source", Path(self.source))
        super().__post_init__()

    # --- rules across tables, in the order they are checked ---

    @rule("primitive", "A scene sets only [primitive] particles, frames and seed; the primitive's physical "
                       "constants keep their defaults.")
    def _primitive_physics(self) -> str | None:
        default = PrimitiveParams()
        changed = [f.name for f in dataclasses.fields(PrimitiveParams)
                   if f.name not in PRIMITIVE_KEYS and getattr(self.primitive, f.name) != getattr(default, f.name)]
        return None if not changed else (
            f"only particles, frames and seed changed from the defaults (a scene keeps the primitive's physics; "
            f"{changed[0]} differs)")

    @rule("dt_s", "[atmosphere] dt_s equals the primitive's frame_dt_s: the paper's two clocks share one dt.",
          table="atmosphere")
    def _one_clock(self) -> str | None:
        if self.atmosphere.dt_s == self.primitive.frame_dt_s:
            return None
        return (f"the primitive's frame_dt_s = {self.primitive.frame_dt_s!r} (the stochastic simulation's dt equals "
                "the primitive's)")

    @rule("image", f"The picture has at most {noise.MAX_CELLS} pixels (8192 x 8192); when the scene is read it "
                   "must also exist, be readable and have more than one shade.", table="map")
    def _picture(self) -> str | None:
        size = self._picture_size()
        if size is None or size[0] * size[1] <= noise.MAX_CELLS:
            return None
        width, height = size
        return f"a picture of at most {noise.MAX_CELLS:,} pixels ({width}x{height} = {width * height:,})"

    @rule("Wp_max", f"ceil(Wp_max) x map cells <= {MAX_PARTICLES} vapour particles (the bound "
                    "atmosphere.generate applies).", table="atmosphere")
    def _vapour_count(self) -> str | None:
        cells = self.map_cells()
        if cells is None or math.ceil(self.atmosphere.Wp_max) * cells <= MAX_PARTICLES:
            return None
        return (f"ceil(Wp_max) x map cells <= {MAX_PARTICLES:,} vapour particles (up to "
                f"{math.ceil(self.atmosphere.Wp_max) * cells:,} on {cells:,} cells)")

    @rule("selection_ratio", "M[1] x ceil(Wp_max) x map cells >= 1: otherwise eq. (13) selects no level-1 copy "
                             "and the scene has no clouds.", table="mapping")
    def _some_copies(self) -> str | None:
        cells = self.map_cells()
        if cells is None:
            return None
        most = math.ceil(self.atmosphere.Wp_max) * cells
        if self.mapping.selection_ratio[0] * most >= 1:
            return None
        return (f"M[1] x the most vapour particles >= 1 (M[1] = {self.mapping.selection_ratio[0]!r} of at most "
                f"{most:,} selects no level-1 copy: no clouds)")

    @rule("selection_ratio", "At most max_level values, one per level.", table="mapping")
    def _ratio_levels(self) -> str | None:
        count, levels = len(self.mapping.selection_ratio), self.mapping.max_level
        return None if count <= levels else (
            f"at most max_level = {levels} values, one per level (the last {count - levels} would never be used)")

    @rule("window_steps", "At most max_level - 1 values (one per level from 2), and one when max_level = 1.",
          table="mapping")
    def _window_levels(self) -> str | None:
        count, most = len(self.mapping.window_steps), max(1, self.mapping.max_level - 1)
        return None if count <= most else (
            f"at most {most} value{'s' if most > 1 else ''} with max_level = {self.mapping.max_level} (one per level "
            f"from 2; the last {count - most} would never be used)")

    @rule("steps", "Some vapour particle condenses by the last step (the earliest condensation step follows from "
                   "[atmosphere] alone).")
    def _condenses(self) -> str | None:
        condensed, _ = _rise(self.atmosphere, self.steps)
        if condensed >= 0:
            return None
        later, _ = _rise(self.atmosphere, MAX_STEPS)
        if later >= 0:
            return (f">= {later}: with these [atmosphere] values no vapour particle condenses before step {later}, "
                    "so fewer steps have no clouds")
        return (f"a scene whose vapour condenses: with these [atmosphere] values no particle reaches the dew point "
                f"Tdp_C = {self.atmosphere.Tdp_C!r} within {MAX_STEPS:,} steps")

    @rule("steps", f"Vapour particles stay below {MAX_HEIGHT_M / 1000:g} km (the edge of space) and finite to the "
                   "last step: condensed particles keep accelerating while the moist lapse rate is below the "
                   "environment's.")
    def _stays_in_the_sky(self) -> str | None:
        _, escape = _rise(self.atmosphere, self.steps)
        if escape < 0:
            return None
        return (f"<= {escape - 1} with these [atmosphere] values: by step {escape} vapour particles rise beyond "
                f"{MAX_HEIGHT_M / 1000:g} km (the edge of space), and their clouds with them")

    @rule("steps", f"The vapour record (84 bytes a particle, and 40 a condensed particle every "
                   f"{_CHECKPOINT_EVERY} steps) stays under {MAX_RECORD_BYTES / 2**30:g} GiB, counting Wp_max "
                   "particles a cell.")
    def _record_fits(self) -> str | None:
        size = self.record_bytes()
        if size is None or size <= MAX_RECORD_BYTES:
            return None
        return (f"fewer steps, or fewer vapour particles: the vapour record would take up to {size / 2**30:,.0f} "
                f"GiB (over {MAX_RECORD_BYTES / 2**30:g} GiB)")

    @rule("frames", "[render] frames <= [scene] steps.", table="render")
    def _frames_in_scene(self) -> str | None:
        late = [step for step in self.render.frames if step > self.steps]
        return None if not late else f"steps <= [scene] steps = {self.steps} ({late[0]} is not)"

    @rule("start_step", "[render] start_step <= [scene] steps.", table="render")
    def _start_in_scene(self) -> str | None:
        return None if self.render.start_step <= self.steps else f"<= [scene] steps = {self.steps}, or -1"

    @rule("end_step", "[render] end_step <= [scene] steps.", table="render")
    def _end_in_scene(self) -> str | None:
        return None if self.render.end_step <= self.steps else f"<= [scene] steps = {self.steps}, or -1"

    @rule("frames_shown", "[paper] frames_shown are steps of the scene (<= [scene] steps).", table="paper")
    def _shown_in_scene(self) -> str | None:
        shown = self.paper.frames_shown
        return None if not shown or max(shown) <= self.steps else f"steps <= [scene] steps = {self.steps}"

    @rule("every_steps", f"frames x width x height <= 2^36 = {MAX_PIXEL_FRAMES} pixels in all (counting frames "
                         "from step 0 when start_step = -1).", table="render")
    def _animation_size(self) -> str | None:
        frames = len(self.render.steps(self.steps, -1))
        pixels = frames * self.render.width * self.render.height
        if pixels <= MAX_PIXEL_FRAMES:
            return None
        hours = pixels * RENDER_SECONDS_PER_PIXEL / 3600
        return (f"frames x width x height <= 2^36 pixels in all ({frames:,} frames of {self.render.width}x"
                f"{self.render.height} = {pixels:,}, about {hours:,.0f} hours of rendering)")

    # --- what the scene determines ---

    def image_path(self) -> Path | None:
        """The density-map picture, resolved against the scene file's folder (None unless kind = "image")."""
        if self.map.image is None:
            return None
        path = Path(self.map.image).expanduser()
        if path.is_absolute():
            return path
        base = self.source.parent if self.source is not None else Path.cwd()
        return base / path

    def _picture_size(self) -> tuple[int, int] | None:
        path = self.image_path()
        return None if path is None or not path.is_file() else picture_size(path)

    def map_cells(self) -> int | None:
        """Ground cells of the density map (None: an image map whose picture cannot be read)."""
        if self.map.resolution is not None:
            return self.map.resolution[0] * self.map.resolution[1]
        size = self._picture_size()
        return None if size is None else size[0] * size[1]

    def record_bytes(self) -> int | None:
        """Upper bound of the vapour record's bytes: Wp_max particles a cell, every one condensed."""
        cells = self.map_cells()
        if cells is None:
            return None
        particles = math.ceil(self.atmosphere.Wp_max * cells)
        return particles * (84 + 40 * (self.steps // _CHECKPOINT_EVERY + 1))

    def density_map(self) -> np.ndarray:
        """The density map fNoise: float64 of shape (ny, nx), indexed map[iy, ix], values in [0, 1]."""
        spec = self.map
        if spec.kind == "fbm":
            return noise.fbm_noise(spec.shape, spec.beta, spec.seed)
        if spec.kind == "centre":
            return noise.centre_high_map(spec.shape, sigma=spec.sigma, noise_amplitude=spec.noise_amplitude,
                                         beta=spec.beta, seed=spec.seed)
        path = self.image_path()
        assert path is not None
        return noise.map_from_image(path, spec.shape)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The scene as the nested tables of its TOML file (plain values: lists, no None), e.g. for JSON stats."""
        out = {}
        for name, values in table_items(self):
            keys = keys_of(type(values)).values()
            out[name] = {k.name: k.file_value(getattr(values, k.name)) for k in keys
                         if getattr(values, k.name) is not None}
        return out


TABLES: tuple[str, ...] = (Scene.TABLE, *tables_of(Scene))
"""The tables a scene file may have, in the order ``scene_to_toml`` writes them."""


def table_items(scene: Scene) -> list[tuple[str, Any]]:
    """(table name, the declared object holding its keys) for every table of a scene, in file order."""
    return [(Scene.TABLE, scene), *((name, getattr(scene, name)) for name in tables_of(Scene))]


def table_classes() -> dict[str, type]:
    """Table name -> declared class, in file order."""
    return {Scene.TABLE: Scene, **tables_of(Scene)}
