"""Pictures of the clear-sky model for docs/rendering.md: ``python -m cumuliform.render.sky_figures OUT_DIR``.

* ``sky_strip.png``: the sky from the ground at sun elevations 60, 20, 5, 0 and -2 degrees, as fisheyes (zenith in
  the centre, horizon on the rim, the sun toward the bottom) and as panoramas of the horizon (all azimuths,
  elevations -10 to +50 degrees, the sun in the middle). Each panel is exposed for its own mean luminance (the
  factor is printed under it): the skies span three orders of magnitude.
* ``sky_aerial_perspective.png``: grey boxes (albedo 0.5) at 1, 2, 4, 8, 15 and 30 km, each scaled to subtend the
  same angle, on a textured ground, seen from 100 m; top without, bottom with aerial perspective.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from cumuliform.render.lights import sun_direction
from cumuliform.render.sky import Atmosphere, GroundTexture, SkySettings, SkyView, xyz_from_rgb
from cumuliform.render.tonemap import tonemap

ELEVATIONS = (60.0, 20.0, 5.0, 0.0, -2.0)


def _exposure(hdr: np.ndarray) -> float:
    """Exposure that maps the image's mean luminance to 0.18 (the tone map's mid grey)."""
    mean_y = float(np.mean(xyz_from_rgb(hdr, 1.0)[..., 1]))
    return 0.18 / max(mean_y, 1e-12)


def fisheye(view: SkyView, size: int) -> np.ndarray:
    """Equidistant fisheye of the upper hemisphere, the sun's azimuth at the bottom; black outside the circle."""
    c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    x, y = np.meshgrid(c, -c)
    rho = np.hypot(x, y)
    zenith_angle = rho * 0.5 * math.pi
    sun = view.sun_direction
    h = np.array([sun[0], sun[1], 0.0])
    h = h / np.linalg.norm(h) if np.linalg.norm(h) > 0 else np.array([0.0, 1.0, 0.0])
    side = np.array([-h[1], h[0], 0.0])
    phi = np.arctan2(x, -y)  # 0 at the bottom of the picture
    s = np.sin(zenith_angle)
    d = (s * np.cos(phi))[..., None] * h + (s * np.sin(phi))[..., None] * side
    d[..., 2] = np.cos(zenith_angle)
    image = view.radiance(d)
    image[rho > 1.0] = 0.0
    return image


def panorama(view: SkyView, width: int, height: int) -> np.ndarray:
    """Azimuths -180..180 degrees from the sun (sun in the middle), elevations -10..50 degrees."""
    az = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * math.pi
    el = np.radians(50.0 - (np.arange(height) + 0.5) / height * 60.0)
    a, e = np.meshgrid(az, el)
    sun = view.sun_direction
    base = math.atan2(sun[0], sun[1])
    d = np.stack([np.cos(e) * np.sin(a + base), np.cos(e) * np.cos(a + base), np.sin(e)], axis=-1)
    return view.radiance(d)


def sky_strip(path: Path, atmosphere: Atmosphere) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(15, 7.2), dpi=100)
    notes = []
    for k, el in enumerate(ELEVATIONS):
        view = atmosphere.view((0.0, 0.0, 2.0), sun_direction(el, 180.0))
        fish = fisheye(view, 300)
        pano = panorama(view, 600, 150)
        ex = _exposure(pano)
        ax = fig.add_axes((k / 5 + 0.005, 0.36, 0.19, 0.6))
        ax.imshow(tonemap(fish, exposure=ex))
        ax.set_title(f"sun {el:g} deg (exposure {ex:.3g})", fontsize=10)
        ax.axis("off")
        ax = fig.add_axes((k / 5 + 0.005, 0.05, 0.19, 0.28))
        ax.imshow(tonemap(pano, exposure=ex), aspect="auto", extent=(-180, 180, -10, 50))
        ax.axhline(0.0, color="w", lw=0.3, alpha=0.5)
        ax.tick_params(labelsize=7)
        ax.set_xticks([-180, -90, 0, 90, 180])
        notes.append(f"sun {el:g}: zenith {view.radiance([0.0, 0.0, 1.0], sun_disk=False).round(4).tolist()}, "
                     f"sun irradiance {view.sun_irradiance([0.0, 0.0, 0.0]).round(4).tolist()}")
    fig.text(0.5, 0.005, "fisheye: zenith at the centre, sun toward the bottom; panorama: azimuth from the sun "
             "(deg) x elevation -10..50 deg", ha="center", fontsize=9)
    fig.savefig(path)
    plt.close(fig)
    return notes


def _boxes(distances: tuple[float, ...], half_angle: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Axis-aligned boxes (lo, hi) standing on the ground at the given distances, spread over +-half_angle in
    azimuth, each 0.035 x distance wide and deep and 0.05 x distance tall."""
    out = []
    for k, dist in enumerate(distances):
        az = -half_angle + 2 * half_angle * k / (len(distances) - 1)
        cx, cy = dist * math.sin(az), dist * math.cos(az)
        w = 0.035 * dist
        out.append((np.array([cx - w / 2, cy - w / 2, 0.0]), np.array([cx + w / 2, cy + w / 2, 0.05 * dist])))
    return out


def aerial_perspective_picture(path: Path, atmosphere: Atmosphere, width: int = 960, height: int = 300) -> None:
    """Boxes at 1-30 km without (top) and with (bottom) aerial perspective; the camera 100 m up looks north."""
    camera = np.array([0.0, 0.0, 100.0])
    sun = sun_direction(20.0, 120.0)
    view = atmosphere.view(camera, sun)
    fov = math.radians(70.0)
    tan_h = math.tan(fov / 2)
    u = ((np.arange(width) + 0.5) / width * 2 - 1) * tan_h
    v = (1 - (np.arange(height) + 0.5) / height * 2) * tan_h * height / width - 0.05
    uu, vv = np.meshgrid(u, v)
    d = np.stack([uu, np.ones_like(uu), vv], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    t_hit = np.full(uu.shape, np.inf)
    normal = np.zeros(d.shape)
    ground = d[..., 2] < 0
    t_ground = np.where(ground, -camera[2] / np.where(ground, d[..., 2], -1.0), np.inf)
    t_hit = np.minimum(t_hit, t_ground)
    normal[t_ground < np.inf] = (0.0, 0.0, 1.0)
    inv = 1.0 / np.where(np.abs(d) > 1e-12, d, 1e-12)
    box_mask = np.zeros(uu.shape, dtype=bool)
    for lo, hi in _boxes((1000.0, 2000.0, 4000.0, 8000.0, 15000.0, 30000.0), math.radians(28.0)):
        t0 = (lo - camera) * inv
        t1 = (hi - camera) * inv
        near = np.minimum(t0, t1)
        t_in = near.max(axis=-1)
        t_out = np.maximum(t0, t1).min(axis=-1)
        hit = (t_in <= t_out) & (t_in > 0) & (t_in < t_hit)
        axis = near.argmax(axis=-1)
        n = np.zeros(d.shape)
        np.put_along_axis(n, axis[..., None], -np.sign(np.take_along_axis(d, axis[..., None], -1)), axis=-1)
        t_hit = np.where(hit, t_in, t_hit)
        normal = np.where(hit[..., None], n, normal)
        box_mask = (box_mask & ~(t_ground < t_hit)) | hit
    surface = np.isfinite(t_hit)
    p = camera + np.where(surface, t_hit, 0.0)[..., None] * d
    texture = GroundTexture(scale=3000.0, contrast=0.6, seed=2)
    albedo = np.where(box_mask[..., None], 0.5, texture.albedo_at(p[..., 0], p[..., 1]))
    e_sun = view.sun_irradiance(p).astype(np.float64)
    sky = view.skylight(np.maximum(p[..., 2], 0.0))
    cos_sun = np.clip(normal @ sun, 0.0, None)
    facing_up = 0.5 * (1.0 + normal[..., 2])[..., None]  # the share of the sky a tilted face sees
    # sun, sky from above, and from below the lower hemisphere's mean radiance (atmosphere and planet ground)
    radiance = albedo / math.pi * (e_sun * cos_sun[..., None] + sky.irradiance * facing_up
                                   + math.pi * sky.lower * (1.0 - facing_up))
    background = view.radiance(d)
    plain = np.where(surface[..., None], radiance, background)
    trans, inscatter = view.aerial_perspective(d, np.where(surface, t_hit, 0.0))
    hazy = np.where(surface[..., None], trans * radiance + inscatter, background)
    image = np.concatenate([plain, np.full((4, width, 3), 1.0), hazy], axis=0)
    from PIL import Image

    Image.fromarray(tonemap(image, exposure=2.0)).save(path)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0] if args else "docs/images")
    out.mkdir(parents=True, exist_ok=True)
    atmosphere = Atmosphere(SkySettings())
    for line in sky_strip(out / "sky_strip.png", atmosphere):
        print(line)
    aerial_perspective_picture(out / "sky_aerial_perspective.png", atmosphere)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
