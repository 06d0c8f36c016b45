"""The [render] table of a scene: which steps become frames, the image, the shading and the lights.

Plain numbers only (scene files hold them); ``lights`` and ``settings`` build the renderer's objects. Where the
camera is, is the [camera] table's (``cumuliform.render.camera.CameraParams``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from cumuliform.render.lights import Ground, Sky, Sun, sun_direction
from cumuliform.render.renderer import RenderSettings
from cumuliform.declare import Declared, key, rule

LEAD_IN_STEPS = 20
"""With start_step = -1 an animation starts this many steps before the first condensation (empty sky before)."""

MAX_IMAGE_SIDE = 16384
"""Widest and tallest image: libx264 refuses frames over 16384 pixels on a side ("invalid width x height"); an odd
side is padded to the next even one (export/video.py), and 16383 pads to 16384."""

MAX_PIXELS = 2**26
"""Most pixels an image may have (8192 x 8192): the builtin renderer needs 136 bytes of scratch a pixel, 9 GiB."""

MAX_MITSUBA_SAMPLES = 2**32
"""Most Monte Carlo samples (spp x pixels) in one Mitsuba frame: Dr.Jit's 32-bit wavefront limit. Beyond it Mitsuba
splits the frame into passes, and its memory use explodes (mitsuba-renderer/mitsuba3 issue 1353)."""

MAX_VOXELS = 2**30
"""Largest voxel budget: 4 GiB a float32 grid, and 8 GiB more per thread for the splat's private grids."""


@dataclass(frozen=True)
class RenderParams(Declared, table="render"):
    """What `cumuliform run` renders and how."""

    width: int = key(960, "Image width (libx264 encodes at most 16384 pixels a side; an odd side is padded by "
                          "one).", unit="pixels", low=16, high=MAX_IMAGE_SIDE)
    height: int = key(540, "Image height.", unit="pixels", low=16, high=MAX_IMAGE_SIDE)
    every_steps: int = key(4, "Render every N-th step of the simulation.", unit="steps", low=1)
    start_step: int = key(-1, "First rendered step; -1: 20 steps before the first condensation (nothing to see "
                              "before it).", unit="steps", low=-1)
    end_step: int = key(-1, "Last rendered step; -1: the scene's last step.", unit="steps", low=-1)
    frames: tuple[int, ...] = key((), "Exactly these steps instead of start_step, end_step and every_steps (e.g. the "
                                      "paper's frames).", unit="steps", low=0, noun="steps")
    shading: Literal["physical", "paper"] = key(
        "physical", '"physical": single scattering, two-lobe phase, path-traced multiple scattering, sky and ground '
                    'light; "paper": the paper\'s emission-absorption with primary scattering (docs/rendering.md).')
    renderer: Literal["builtin", "mitsuba"] = key(
        "builtin", '"builtin": cumuliform\'s fast renderer (about a second a frame); "mitsuba": Mitsuba 3 path '
                   "tracing with full multiple scattering, sky and ground, for final-quality frames (minutes a "
                   "frame).")
    mitsuba_spp: int = key(64, "Samples per pixel of the mitsuba renderer.", low=1,
                           high=MAX_MITSUBA_SAMPLES // (16 * 16))
    mitsuba_max_depth: int = key(64, "Longest light path of the mitsuba renderer (2: single scattering); after "
                                     "1024 bounces at albedo 0.99 a path keeps 3e-5 of its light.", low=2, high=1024)
    exposure: float = key(2.0, "Exposure multiplier before the tone map (0 would make every frame black).",
                          low=0.0, high=1000.0, low_open=True)
    sun_elevation_deg: float = key(40.0, "Sun height above the horizon.", unit="degrees", low=-90.0, high=90.0)
    sun_azimuth_deg: float = key(240.0, "Sun direction, clockwise from +y (north); 90 = +x, east. The default "
                                        "lights the side view from the left and a little behind the camera, so "
                                        "light and shade model the clouds (lit from behind the camera they look "
                                        "flat).", unit="degrees", low=-360.0, high=360.0)
    sun_strength: float = key(math.pi, "Sun irradiance scale (pi: a white surface facing the sun has radiance "
                                       "about 1); with [sky] model = \"physical\", the sun above the atmosphere, "
                                       "which also lights the sky.", low=0.0, high=1000.0)
    sky_strength: float = key(0.3, "Sky radiance scale of [sky] model = \"uniform\" (pale blue; 0.3 gives a "
                                   "bright afternoon sky at the default exposure).", low=0.0, high=1000.0)
    ground: bool = key(True, "Draw a ground plane (z = 0) with the clouds' shadows.")
    vapour: bool = key(False, "Draw the water-vapour particles (light, small) and the condensation particles "
                              "(brighter), seen through the clouds in front of them, as the paper's Figure 5 does.")
    octaves: int = key(8, "Octaves of the multiple-scattering approximation (1: single scattering; RenderSettings "
                          "takes 1..16).", low=1, high=16)
    max_voxels: int = key(8_000_000, "Voxel budget of the density grid (its resolution follows from the "
                                     "animation's bounds; at most 2^30: 4 GiB a grid, 8 GiB more a thread for the "
                                     "splat).", unit="voxels", low=1000, high=MAX_VOXELS)
    fps: int = key(24, "Frames per second of the video (the MP4 writer takes 1..1000; the GIF plays at most 12).",
                   unit="frames/s", low=1, high=1000)

    @rule("start_step", "start_step <= end_step when both are given.")
    def _steps_in_order(self) -> str | None:
        if self.start_step >= 0 and self.end_step >= 0 and self.start_step > self.end_step:
            return f"<= end_step = {self.end_step} (or -1)"
        return None

    @rule("width", f"width x height <= {MAX_PIXELS} pixels (8192 x 8192; 136 bytes of render scratch a pixel).")
    def _pixels(self) -> str | None:
        pixels = self.width * self.height
        if pixels <= MAX_PIXELS:
            return None
        return (f"width x height <= {MAX_PIXELS:,} pixels ({self.width} x {self.height} = {pixels:,}, about "
                f"{136 * pixels / 2**30:,.0f} GiB of render scratch a frame)")

    @rule("mitsuba_spp", f'renderer "mitsuba": mitsuba_spp x width x height <= 2^32 = {MAX_MITSUBA_SAMPLES} '
                         "samples a frame (Dr.Jit's wavefront limit).")
    def _mitsuba_samples(self) -> str | None:
        samples = self.mitsuba_spp * self.width * self.height
        if self.renderer != "mitsuba" or samples <= MAX_MITSUBA_SAMPLES:
            return None
        return (f"mitsuba_spp x width x height <= 2^32 samples a frame, Dr.Jit's wavefront limit "
                f"({self.mitsuba_spp} x {self.width} x {self.height} = {samples:,})")

    @rule("sun_strength", "sun_strength + sky_strength > 0: with no light every frame is black.")
    def _some_light(self) -> str | None:
        if self.sun_strength + self.sky_strength > 0:
            return None
        return "> 0 when sky_strength = 0 (with no light every frame would be black)"

    def steps(self, last_step: int, first_condensation_step: int) -> list[int]:
        """The simulation steps that become frames, ascending, always ending at the last one asked for."""
        if self.frames:
            return sorted({min(step, last_step) for step in self.frames})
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

    def lights(self) -> tuple[Sun, Sky, Ground | None]:
        """The uniform model's lights (``[sky] model = "uniform"``; ``sky_params.SceneLights`` builds a scene's)."""
        sun = Sun(direction=sun_direction(self.sun_elevation_deg, self.sun_azimuth_deg), strength=self.sun_strength)
        return sun, Sky(strength=self.sky_strength), Ground() if self.ground else None

    def settings(self, threads: int | None = None) -> RenderSettings:
        return RenderSettings(octaves=self.octaves, multiple_scattering=self.octaves > 1, threads=threads)
