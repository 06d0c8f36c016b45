"""The [render] table of a scene: which steps become frames, the image, the view, the shading and the lights.

Plain numbers only (scene files hold them); ``camera``, ``lights`` and ``settings`` build the renderer's objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from cumuliform.render.camera import Camera
from cumuliform.render.lights import Ground, Sky, Sun, sun_direction
from cumuliform.render.renderer import RenderSettings
from cumuliform.validation import check

VIEW_CHOICES = ("side", "above", "below")
SHADING_CHOICES = ("physical", "paper")
RENDERER_CHOICES = ("builtin", "mitsuba")
LEAD_IN_STEPS = 20
"""With start_step = -1 an animation starts this many steps before the first condensation (empty sky before)."""


@dataclass(frozen=True)
class RenderParams:
    """What `cumuliform run` renders and how."""

    width: int = 960
    """Image width in pixels."""
    height: int = 540
    """Image height in pixels."""
    every_steps: int = 4
    """Render every N-th step of the simulation."""
    start_step: int = -1
    """First rendered step; -1: 20 steps before the first condensation (nothing to see before it)."""
    end_step: int = -1
    """Last rendered step; -1: the scene's last step."""
    view: Literal["side", "above", "below"] = "side"
    """Camera: from the side, from above, or from the ground looking up (paper Figure 9)."""
    shading: Literal["physical", "paper"] = "physical"
    """"physical": single scattering, two-lobe phase, multiple-scattering octaves, sky; "paper": the paper's
    emission-absorption with primary scattering (docs/rendering.md)."""
    renderer: Literal["builtin", "mitsuba"] = "builtin"
    """"builtin": cumuliform's fast renderer (about a second a frame); "mitsuba": Mitsuba 3 path tracing with
    full multiple scattering, sky and ground, for final-quality frames (minutes a frame)."""
    mitsuba_spp: int = 64
    """Samples per pixel of the mitsuba renderer."""
    mitsuba_max_depth: int = 64
    """Longest light path of the mitsuba renderer (2: single scattering)."""
    exposure: float = 2.0
    """Exposure multiplier before the tone map."""
    sun_elevation_deg: float = 40.0
    """Sun height above the horizon (degrees)."""
    sun_azimuth_deg: float = 200.0
    """Sun direction (degrees clockwise from +y, north; 90 = +x, east)."""
    sun_strength: float = math.pi
    """Sun irradiance scale (pi: a white surface facing the sun has radiance about 1)."""
    sky_strength: float = 0.3
    """Sky radiance scale (pale blue; 0.3 gives a bright afternoon sky at the default exposure)."""
    ground: bool = True
    """Draw a ground plane (z = 0) with the clouds' shadows."""
    octaves: int = 8
    """Octaves of the multiple-scattering approximation (1: single scattering)."""
    max_voxels: int = 8_000_000
    """Voxel budget of the density grid (its resolution follows from the animation's bounds)."""
    fps: int = 24
    """Frames per second of the video."""

    def __post_init__(self) -> None:
        for name, low in (("width", 16), ("height", 16), ("every_steps", 1), ("octaves", 1), ("fps", 1),
                          ("max_voxels", 1000), ("mitsuba_spp", 1), ("mitsuba_max_depth", 2)):
            value = getattr(self, name)
            check(isinstance(value, int) and value >= low, "render", name, value, f"a whole number >= {low}")
        for name in ("start_step", "end_step"):
            value = getattr(self, name)
            check(isinstance(value, int) and value >= -1, "render", name, value, "a step >= 0, or -1")
        check(self.view in VIEW_CHOICES, "render", "view", self.view, f"one of {VIEW_CHOICES}")
        check(self.shading in SHADING_CHOICES, "render", "shading", self.shading, f"one of {SHADING_CHOICES}")
        check(self.renderer in RENDERER_CHOICES, "render", "renderer", self.renderer, f"one of {RENDERER_CHOICES}")
        for name in ("exposure", "sun_strength", "sky_strength"):
            value = getattr(self, name)
            check(math.isfinite(value) and value >= 0, "render", name, value, "a finite number >= 0")
        check(-90 <= self.sun_elevation_deg <= 90, "render", "sun_elevation_deg", self.sun_elevation_deg,
              "in [-90, 90] degrees")
        check(-360 <= self.sun_azimuth_deg <= 360, "render", "sun_azimuth_deg", self.sun_azimuth_deg,
              "in [-360, 360] degrees")

    def steps(self, last_step: int, first_condensation_step: int) -> list[int]:
        """The simulation steps that become frames, ascending, always ending at the last one asked for."""
        end = last_step if self.end_step < 0 else min(self.end_step, last_step)
        if self.start_step >= 0:
            start = self.start_step
        else:
            start = max(0, first_condensation_step - LEAD_IN_STEPS) if first_condensation_step >= 0 else 0
        start = min(start, end)
        steps = list(range(start, end + 1, self.every_steps))
        if steps[-1] != end:
            steps.append(end)
        return steps

    def camera(self, grid: object) -> Camera:
        return Camera.view(grid, self.view, width=self.width, height=self.height)

    def lights(self) -> tuple[Sun, Sky, Ground | None]:
        sun = Sun(direction=sun_direction(self.sun_elevation_deg, self.sun_azimuth_deg), strength=self.sun_strength)
        return sun, Sky(strength=self.sky_strength), Ground() if self.ground else None

    def settings(self, threads: int | None = None) -> RenderSettings:
        return RenderSettings(octaves=self.octaves, multiple_scattering=self.octaves > 1, threads=threads)
