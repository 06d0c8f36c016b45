"""The [sky] table of a scene: the sky, the sun's light through the atmosphere and the ground.

``SkyParams`` holds plain numbers (scene files hold them); ``SceneLights`` turns them, the [render] table's sun and
a camera into the renderers' lights, building the physical sky's tables once per camera altitude and sun.
"""

from __future__ import annotations

import errno
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from cumuliform.declare import Declared, key, rule
from cumuliform.render.camera import Camera
from cumuliform.render.lights import Ground, Sky, Sun, sun_direction
from cumuliform.render.params import RenderParams
from cumuliform.render.renderer import view_fits
from cumuliform.render.sky import Atmosphere, GroundTexture, SkySettings, SkyView

__all__ = ["SkyParams", "SceneLights", "Lights"]

Lights = tuple[Sun, Sky | SkyView | None, Ground | None]
"""(sun, sky, ground) as ``render`` takes them."""

DEFAULT_AEROSOL_OPTICAL_DEPTH = 0.1
"""A clear continental day: about 40 km of visibility at the ground (``SkySettings``)."""


@dataclass(frozen=True)
class SkyParams(Declared, table="sky"):
    """The sky, the sun's light through the atmosphere and the ground under the clouds.

    "physical" (default): a clear sky of air, haze and ozone (Hillaire 2020, docs/rendering.md section 10) gives
    the background and the sun disk, the sun's colour at every height (red at sunrise and sunset, when
    [render] sun_elevation_deg is low), the skylight on the clouds and the ground, and the haze that makes distant
    clouds fade toward the horizon; [render] sun_strength is the sun above the atmosphere and sky_strength is not
    used. "uniform": one sky colour from everywhere ([render] sky_strength) and a slightly warm sun, the look of
    scenes made before this table (the same pictures, byte for byte). The ground's albedo and texture apply to
    both.
    """

    model: Literal["physical", "uniform"] = key(
        "physical", '"physical": the clear-sky model (background, sun colour, skylight, haze); "uniform": one sky '
                    "colour, as before this table.")
    aerosol_optical_depth: float | None = key(
        None, "Haze: the aerosols' vertical optical depth at 550 nm (0.02 very clean air, 0.1 a clear day, 0.3-0.5 "
              "hazy); not set: 0.1, or what turbidity gives.", low=0.0, high=5.0,
        default_doc="0.1 (or from turbidity)")
    turbidity: float | None = key(None, "Haze as a turbidity instead (Preetham et al. 1999: 2 a clear day, AOD 0.10; "
                                        "3 AOD 0.20; 6 hazy, AOD 0.50).", low=1.0, high=10.0)
    ground_altitude_m: float = key(0.0, "Height of the scene's ground (z = 0) above sea level: less air above "
                                        "high ground.", unit="m", low=-500.0, high=10_000.0)
    ground_albedo: tuple[float, ...] = key((0.13, 0.15, 0.11), "Ground albedo: red, green, blue (a dull "
                                                               "grassland); the atmosphere's ground beyond the "
                                                               "scene has their mean.", low=0.0, high=1.0,
                                           noun="albedos")
    ground_texture: Literal["none", "noise", "image"] = key(
        "none", '"none": a flat ground of ground_albedo; "noise": 1/f noise around it (fields and woods); '
                '"image": the picture ground_image, tiled.')
    ground_image: str | None = key(None, 'The picture of ground_texture = "image": its sRGB colours are the albedo, '
                                         "row 0 at +y; a relative path starts at the scene file's folder.")
    texture_scale_m: float = key(2000.0, "Width of one tile of the ground texture.", unit="m", low=1.0, high=1e7)
    texture_contrast: float = key(0.5, 'Contrast of the "noise" texture: the albedo varies by up to this fraction.',
                                  low=0.0, high=1.0)
    sun_disk: bool = key(True, 'Draw the sun\'s disk ("physical").')
    aerial_perspective: bool = key(True, 'Haze between the camera and the clouds and the ground ("physical"): '
                                         "distant clouds fade toward the sky's colour.")

    @rule("turbidity", "At most one of turbidity and aerosol_optical_depth.")
    def _one_haze(self) -> str | None:
        if self.turbidity is not None and self.aerosol_optical_depth is not None:
            return "not set together with aerosol_optical_depth (both give the haze)"
        return None

    @rule("ground_albedo", "ground_albedo has 3 values: red, green, blue.")
    def _rgb(self) -> str | None:
        n = len(self.ground_albedo)
        return None if n == 3 else f"3 albedos (red, green, blue), not {n}"

    @rule("ground_image", 'ground_image is set exactly when ground_texture = "image".')
    def _image(self) -> str | None:
        if self.ground_texture == "image" and self.ground_image is None:
            return 'a path to a picture (ground_texture = "image" reads one)'
        if self.ground_texture != "image" and self.ground_image is not None:
            return f'not set with ground_texture = "{self.ground_texture}" (set ground_texture = "image" to use it)'
        return None

    def settings(self, render: RenderParams) -> SkySettings:
        """The atmosphere's settings: this table's haze and ground, the sun above the atmosphere of ``render``."""
        common = dict(sun_irradiance=render.sun_strength, ground_altitude=self.ground_altitude_m,
                      ground_albedo=float(np.mean(self.ground_albedo)), sun_disk=self.sun_disk,
                      aerial_perspective=self.aerial_perspective)
        if self.turbidity is not None:
            return SkySettings.from_turbidity(self.turbidity, **common)
        aod = DEFAULT_AEROSOL_OPTICAL_DEPTH if self.aerosol_optical_depth is None else self.aerosol_optical_depth
        return SkySettings(aerosol_optical_depth=aod, **common)

    def ground(self, folder: Path | None = None) -> Ground:
        """The ground plane; ``folder``: where a relative ground_image starts (default: the working folder)."""
        if self.ground_texture == "none":
            return Ground(albedo=self.ground_albedo)
        if self.ground_texture == "noise":
            texture = GroundTexture(albedo=self.ground_albedo, scale=self.texture_scale_m,
                                    contrast=self.texture_contrast)
        else:
            path = Path(str(self.ground_image)).expanduser()
            if not path.is_absolute() and folder is not None:
                path = folder / path
            if not path.is_file():  # an OSError naming the file: the command line's one-line error
                raise FileNotFoundError(errno.ENOENT, "no such picture ([sky] ground_image)", str(path))
            try:
                texture = GroundTexture(scale=self.texture_scale_m, image=str(path))
            except ValueError:
                raise OSError(errno.EINVAL, "not a readable picture ([sky] ground_image)", str(path)) from None
        return Ground(albedo=self.ground_albedo, texture=texture)


class SceneLights:
    """A scene's lights for any camera: ``lights(camera) -> (sun, sky, ground)``.

    The physical sky's tables depend on the camera's altitude and the sun (``Atmosphere.view``, about 0.35 s):
    they are built on the first call and again only for a camera too far from where they were built
    (``renderer.view_fits``), so a still camera, or one flying level, builds them once per run. The atmosphere's
    own tables (0.3-0.5 s) are built once. Picklable (tables included): a run ships them to its workers."""

    def __init__(self, sky: SkyParams, render: RenderParams, folder: Path | None = None) -> None:
        self.sky = sky
        self.render = render
        direction = sun_direction(render.sun_elevation_deg, render.sun_azimuth_deg)
        self.ground = sky.ground(folder) if render.ground else None
        if sky.model == "uniform":
            sun, uniform, _ = render.lights()
            self.sun, self._uniform = sun, uniform
            self.atmosphere = None
        else:
            self.sun = Sun(direction=direction, colour=(1.0, 1.0, 1.0), strength=render.sun_strength)
            self._uniform = None
            self.atmosphere = Atmosphere(sky.settings(render))
        self._view: SkyView | None = None

    @classmethod
    def of_scene(cls, scene: Any, render: RenderParams) -> "SceneLights":
        """``scene``'s sky under ``render``'s sun; a ground picture is found beside the scene file."""
        return cls(scene.sky, render, scene.source.parent if scene.source is not None else None)

    def __call__(self, camera: Camera) -> Lights:
        if self.atmosphere is None:
            return self.sun, self._uniform, self.ground
        if self._view is None or not view_fits(self._view, camera.position):
            self._view = self.atmosphere.view(camera.position, self.sun.direction)
        return self.sun, self._view, self.ground
