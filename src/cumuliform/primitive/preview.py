"""Quick pictures of a primitive set: a strip of six frames (like paper Figure 2) and its growth curves.

A projected density splat, not the real renderer: cloud water is summed along the line of sight into a
side view, so the flat base, the rising top and the widening are easy to judge by eye.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cumuliform.atomic import save_figure
from cumuliform.primitive.primitive_set import PrimitiveSet, growth_curves

SKY = np.array([0.42, 0.62, 0.86])
PLUME = np.array([0.62, 0.70, 0.80])


def strip_frames(primitive: PrimitiveSet, count: int = 6) -> list[int]:
    """``count`` frames spread over the animation, the last frame always included."""
    return [int(round(f)) for f in np.linspace(primitive.n_frames / count, primitive.n_frames - 1, count)]


def _gaussian_blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Separable Gaussian blur: each particle becomes a soft blob about one particle spacing wide."""
    radius = max(1, int(3 * sigma_px))
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_px) ** 2)
    taps /= taps.sum()
    image = np.apply_along_axis(np.convolve, 0, image, taps, mode="same")
    return np.apply_along_axis(np.convolve, 1, image, taps, mode="same")


def side_view(primitive: PrimitiveSet, frame: int, extent: tuple[float, float, float, float],
              pixels: tuple[int, int] = (200, 160), spacing_m: float = 50.0) -> np.ndarray:
    """RGB image (rows top to bottom = high to low) of frame ``frame`` seen along +y.

    Cloud water summed along the line of sight and blurred by the particle spacing is an optical depth: white
    where it is thick (1 - exp(-tau)), a faint grey-blue where only clear (sub-cloud) air particles are, sky
    elsewhere. The optical-depth scale is fixed per primitive so frames compare.
    """
    xmin, xmax, zmin, zmax = extent
    pos = primitive.frame_positions(frame)
    water = primitive.frame_cloud_water(frame)
    ranges = [[zmin, zmax], [xmin, xmax]]
    sigma = 0.5 * spacing_m / ((xmax - xmin) / pixels[1])
    cloud, _, _ = np.histogram2d(pos[:, 2], pos[:, 0], bins=pixels, range=ranges, weights=water)
    air, _, _ = np.histogram2d(pos[:, 2], pos[:, 0], bins=pixels, range=ranges)
    cloud, air = _gaussian_blur(cloud, sigma), _gaussian_blur(air, sigma)
    reference = _optical_reference(primitive, extent, pixels)
    cloud_alpha = 1.0 - np.exp(-2.5 * cloud / reference)
    air_alpha = 0.45 * (1.0 - np.exp(-air / max(air.max(), 1e-9) * 4.0))
    image = SKY * (1 - air_alpha[..., None]) + PLUME * air_alpha[..., None]
    image = image * (1 - cloud_alpha[..., None]) + cloud_alpha[..., None]
    return image[::-1]


def _optical_reference(primitive: PrimitiveSet, extent, pixels) -> float:
    """Cloud water per pixel that counts as optical depth ~1: a high percentile of the last frame's columns."""
    pos = primitive.frame_positions(primitive.n_frames - 1)
    water = primitive.frame_cloud_water(primitive.n_frames - 1)
    xmin, xmax, zmin, zmax = extent
    cloud, _, _ = np.histogram2d(pos[:, 2], pos[:, 0], bins=pixels, range=[[zmin, zmax], [xmin, xmax]],
                                 weights=water)
    positive = cloud[cloud > 0]
    return float(np.percentile(positive, 90)) if positive.size else 1.0


def save_strip(primitive: PrimitiveSet, path: str | os.PathLike[str]) -> Path:
    """Six side views in one PNG, each labelled with its frame and particle count; returns the path."""
    from matplotlib.figure import Figure

    frames = strip_frames(primitive)
    final = primitive.frame_positions(primitive.n_frames - 1)
    half_width = float(np.nanmax(np.abs(final[:, 0]))) * 1.1
    top = float(np.nanmax(final[:, 2])) * 1.05
    extent = (-half_width, half_width, 0.0, top)
    # A flat cloud (a humilis, an anvil) gets two rows of wider panels, so it is not a sliver.
    rows = 1 if top >= 0.6 * 2 * half_width else 2
    columns = -(-len(frames) // rows)
    panel = 13.2 / columns
    fig = Figure(figsize=(13.2, max(3.2, rows * (panel * top / (2 * half_width) + 1.0) + 0.6)))
    spacing = float(primitive.params.get("spacing_m", 50.0))
    pixels = (max(48, round(240 * top / (2 * half_width))), 240)  # square pixels
    for k, frame in enumerate(frames):
        ax = fig.add_subplot(rows, columns, k + 1)
        ax.imshow(side_view(primitive, frame, extent, pixels, spacing), extent=(extent[0] / 1e3, extent[1] / 1e3,
                  extent[2] / 1e3, extent[3] / 1e3), aspect="equal", interpolation="bilinear")
        ax.set_title(f"frame {frame}\n{primitive.count(frame):,} particles", fontsize=9)
        ax.set_xlabel("x (km)", fontsize=8)
        if k % columns == 0:
            ax.set_ylabel("height (km)", fontsize=8)
        ax.tick_params(labelsize=7)
    sounding = primitive.params.get("sounding", {}).get("name")
    fig.suptitle("3D cloud primitive set (side view; white: cloud water, grey: clear rising air)"
                 + (f"\nsounding: {sounding}" if sounding else ""), fontsize=10)
    return save_figure(fig, path, dpi=110)


def save_growth_plot(primitive: PrimitiveSet, path: str | os.PathLike[str]) -> Path:
    """Nf(s) and the cloud's top, base and width over frames, as a PNG; returns the path."""
    from matplotlib.figure import Figure

    curves = growth_curves(primitive)
    frames = np.arange(primitive.n_frames)
    fig = Figure(figsize=(9, 3.4))
    ax = fig.add_subplot(1, 2, 1)
    ax.plot(frames, curves["particles"], color="k")
    ax.set_xlabel("frame s")
    ax.set_ylabel("particles Nf(s)")
    ax.set_title("particles existing at each frame")
    ax = fig.add_subplot(1, 2, 2)
    ax.plot(frames, curves["cloud_top_m"] / 1e3, label="cloud top")
    ax.plot(frames, curves["cloud_base_m"] / 1e3, label="cloud base (1st percentile)")
    ax.plot(frames, curves["cloud_width_m"] / 1e3, label="cloud width", linestyle="--")
    ax.set_xlabel("frame s")
    ax.set_ylabel("km")
    ax.legend(fontsize=8)
    ax.set_title("growth of the cloud")
    fig.tight_layout()
    return save_figure(fig, path)


def save_species_sheet(primitives: dict[str, PrimitiveSet], path: str | os.PathLike[str]) -> Path:
    """The last frame of each species side by side on one kilometre scale, so their sizes compare at a glance
    (a humilis is a pancake next to a cumulonimbus); returns the path."""
    from matplotlib.figure import Figure

    finals = {name: p.frame_positions(p.n_frames - 1) for name, p in primitives.items()}
    top = max(float(np.nanmax(f[:, 2])) for f in finals.values()) * 1.05
    halves = {name: max(float(np.nanmax(np.abs(f[:, 0]))) * 1.1, 0.15 * top) for name, f in finals.items()}
    widths = [2 * halves[name] for name in primitives]
    fig = Figure(figsize=(13.2, 4.2))
    grid = fig.add_gridspec(1, len(primitives), width_ratios=widths)
    for k, (name, primitive) in enumerate(primitives.items()):
        extent = (-halves[name], halves[name], 0.0, top)
        pixels = (240, max(24, round(240 * widths[k] / top)))
        spacing = float(primitive.params.get("spacing_m", 50.0))
        ax = fig.add_subplot(grid[0, k])
        ax.imshow(side_view(primitive, primitive.n_frames - 1, extent, pixels, spacing),
                  extent=tuple(v / 1e3 for v in extent), aspect="equal", interpolation="bilinear")
        ax.set_title(f"{name}\n{primitive.n_particles:,} particles", fontsize=9)
        ax.set_xlabel("x (km)", fontsize=8)
        if k == 0:
            ax.set_ylabel("height (km)", fontsize=8)
        else:
            ax.set_yticklabels([])
        ax.tick_params(labelsize=7)
    fig.suptitle("cloud species: the last frame of each primitive set, side view, one scale", fontsize=10)
    fig.subplots_adjust(top=0.83)
    return save_figure(fig, path, dpi=110)
