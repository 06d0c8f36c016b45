"""What a hybrid run reports: statistics as JSON-ready dicts and pictures of the counts over steps."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from cumuliform.atomic import save_figure
from cumuliform.cloudstep import CloudStep
from cumuliform.hybrid import HybridSimulation
from cumuliform.primitive.primitive_set import CLOUDY


def run_stats(sim: HybridSimulation) -> dict[str, Any]:
    """The numbers of a run at its last step, next to the paper's Table 1 values when the scene has them."""
    counts = sim.step_counts()
    last = sim.steps
    per_level = counts["cloud_particles_per_level"][last]
    stats: dict[str, Any] = {
        "preset": sim.scene.name,
        "figure": sim.scene.figure,
        "steps": sim.steps,
        "cloud_particles": int(per_level.sum()),
        "cloud_particles_per_level": [int(v) for v in per_level],
        "copies_per_level": [int(v) for v in counts["copies_per_level"][last]],
        "condensation_particles": int(counts["condensation_particles"][last]),
        "vapour_particles": int(sim.record.n_particles),
        "first_condensation_step": int(sim.record.first_condensation_step),
        "max_level_reached": int(counts["max_level"][last]),
        "timings_s": dict(sim.timings_s),
    }
    paper = sim.scene.paper
    if paper is not None and paper.cloud_particles:
        stats["paper_cloud_particles"] = paper.cloud_particles
        stats["ratio_to_paper"] = stats["cloud_particles"] / paper.cloud_particles
    return stats


def save_counts_plot(sim: HybridSimulation, path: str | os.PathLike[str]) -> Path:
    """Cloud particles per recursion level over the steps (stacked), with condensation particles and copies."""
    from matplotlib.figure import Figure

    counts = sim.step_counts()
    steps = np.arange(sim.steps + 1)
    per_level = counts["cloud_particles_per_level"]
    used = max(1, int(counts["max_level"].max()))
    fig = Figure(figsize=(10, 3.8))
    ax = fig.add_subplot(1, 2, 1)
    ax.stackplot(steps, per_level[:, :used].T / 1e6, labels=[f"level {L}" for L in range(1, used + 1)])
    paper = sim.scene.paper
    if paper is not None and paper.cloud_particles:
        ax.axhline(paper.cloud_particles / 1e6, color="k", linestyle="--", linewidth=1,
                   label=f"paper, Table 1: {paper.cloud_particles:,}")
    ax.set_xlabel("step t")
    ax.set_ylabel("cloud particles (millions)")
    ax.set_title(f"{sim.scene.name}: cloud particles per recursion level")
    ax.legend(fontsize=8, loc="upper left")
    ax = fig.add_subplot(1, 2, 2)
    ax.plot(steps, counts["condensation_particles"], color="k", label="condensation particles Nv(t)")
    for L in range(used):
        ax.plot(steps, counts["copies_per_level"][:, L], label=f"copies, level {L + 1}")
    ax.set_xlabel("step t")
    ax.set_ylabel("count")
    ax.set_yscale("symlog")
    ax.set_title("sources")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    return save_figure(fig, path)


def level1_ancestors(genealogy) -> np.ndarray:
    """For every copy, the level-1 copy its family grows from (itself for level 1)."""
    ancestor = np.arange(genealogy.n_copies)
    deeper = genealogy.level > 1
    ancestor[deeper] = genealogy.parent[deeper]
    for _ in range(int(genealogy.level.max(initial=1)) - 2):  # copies come after their parents: climb level by level
        up = genealogy.level[ancestor] > 1
        ancestor[up] = genealogy.parent[ancestor[up]]
    return ancestor


def copy_bases(cloud: CloudStep, percentile: float = 1.0) -> np.ndarray:
    """(k,) the cloud base of each copy of a step: the ``percentile`` of its cloudy particles' heights (NaN for a
    copy without cloud)."""
    cloudy = cloud.cloud_water > CLOUDY
    copy_index = np.repeat(np.arange(cloud.copies.size), np.diff(cloud.offsets))[cloudy]
    z = cloud.positions[cloudy, 2].astype(np.float64)
    order = np.lexsort((z, copy_index))
    copy_index, z = copy_index[order], z[order]
    starts = np.searchsorted(copy_index, np.arange(cloud.copies.size))
    ends = np.searchsorted(copy_index, np.arange(cloud.copies.size), side="right")
    bases = np.full(cloud.copies.size, np.nan)
    for k in np.flatnonzero(ends > starts):
        bases[k] = np.percentile(z[starts[k]:ends[k]], percentile)
    return bases


def base_report(sim: HybridSimulation, t: int) -> dict[str, Any]:
    """How the clouds of step t sit on the condensation level (docs/reproduction.md, issue 11's measures): each
    level-1 copy's base against the height where its source condensed, the spread of those bases, the share of a
    copy's cloud water more than 100 m below its family's level-1 base (the worst copy), particles below ground."""
    g, record = sim.genealogy, sim.record
    cloud = sim.step(t)
    bases = copy_bases(cloud)
    level1 = (cloud.copy_level == 1) & np.isfinite(bases)
    condensed = record.condensation_height[record.condensation_order[g.parent[cloud.copies[level1]]]]
    family_base = np.full(g.n_copies, np.nan)
    family_base[cloud.copies] = bases
    ancestor = level1_ancestors(g)[cloud.copies]
    floor = family_base[ancestor] - 100.0
    per_particle_floor = np.repeat(floor, np.diff(cloud.offsets))
    weights = cloud.weights.astype(np.float64)
    low = np.where(cloud.positions[:, 2] < per_particle_floor, weights, 0.0)
    copy_index = np.repeat(np.arange(cloud.copies.size), np.diff(cloud.offsets))
    mass = np.bincount(copy_index, weights=weights, minlength=cloud.copies.size)
    below = np.bincount(copy_index, weights=low, minlength=cloud.copies.size)
    share = np.divide(below, mass, out=np.zeros(mass.shape), where=mass > 0)
    offset = bases[level1] - condensed
    return {
        "step": t, "level1_copies": int(level1.sum()),
        "level1_base_minus_condensation_m": {"max_abs": float(np.abs(offset).max(initial=0.0)),
                                             "mean": float(offset.mean()) if offset.size else 0.0},
        "level1_base_std_m": float(bases[level1].std()) if level1.any() else 0.0,
        "level1_base_mean_m": float(bases[level1].mean()) if level1.any() else float("nan"),
        "worst_share_of_water_100m_below_family_base": float(share.max(initial=0.0)),
        "particles_below_ground": int((cloud.positions[:, 2] < 0).sum()),
    }


def field_shape(sim: HybridSimulation, t: int, voxel_m: float | None = None, max_voxels: int = 16_000_000,
                threshold_kg_kg: float = 1e-5) -> dict[str, Any]:
    """The cloud field of step t seen as a meteorologist would: its clouds are the connected cloudy areas of the
    view from above (a column with any voxel over ``threshold_kg_kg``), and for each its area, perimeter, depth
    and width. Reports the cover (share of the ground under cloud), the number and sizes of the clouds, their
    depth / width, the anvil ratio of the deepest (width in the top quarter of its depth over width at mid-depth)
    and the area-perimeter fractal dimension D of the outlines (P ~ A^(D/2); Lovejoy 1982 measured 1.35 for
    real cloud and rain areas from 1 to 10^6 km^2). The grid: ``voxel_m`` metres (default: the mapped particles'
    spacing), coarser where ``max_voxels`` needs it."""
    from scipy import ndimage

    from cumuliform.grid import GridSpec
    from cumuliform.volume import step_density

    cloud = sim.step(t)
    cloudy = cloud.positions[cloud.cloud_water > threshold_kg_kg]
    result: dict[str, Any] = {"step": t, "clouds": 0, "cover": 0.0}
    if len(cloudy) == 0:
        return result
    lo, hi = cloudy.min(axis=0), cloudy.max(axis=0)
    size = voxel_m or sim.mapped_particle_spacing()
    fitting = GridSpec.from_bounds(lo, hi, max_voxels=max_voxels).voxel_size  # the finest the budget allows
    grid = GridSpec.from_bounds(lo, hi, voxel_size=max(size, fitting), max_voxels=max_voxels)
    density = step_density(cloud, grid).density
    mask3 = density > threshold_kg_kg
    footprint = mask3.any(axis=0)
    labels, count = ndimage.label(footprint)
    area_px = np.bincount(labels.ravel(), minlength=count + 1)[1:]
    h = grid.voxel_size
    perimeters = np.zeros(count)
    padded = np.pad(labels, 1)
    for axis in (0, 1):
        a = np.moveaxis(padded, axis, 0)
        left, right = a[:-1], a[1:]
        boundary = left != right
        for side in (left[boundary], right[boundary]):
            perimeters += np.bincount(side, minlength=count + 1)[1:]
    areas = area_px * h * h
    perimeters *= h
    z = grid.voxel_centres("z")
    widths = 2.0 * np.sqrt(areas / np.pi)
    column_label = np.broadcast_to(labels, mask3.shape)
    levels = np.nonzero(mask3)
    which = column_label[levels] - 1
    zk = z[levels[0]]
    top = np.full(count, -np.inf)
    bottom = np.full(count, np.inf)
    np.maximum.at(top, which, zk)
    np.minimum.at(bottom, which, zk)
    depths = top - bottom + h
    big = area_px >= 10  # outlines of fewer than 10 pixels are mostly pixel noise
    dimension = float("nan")
    if big.sum() >= 5:
        slope = np.polyfit(np.log(areas[big]), np.log(perimeters[big]), 1)[0]
        dimension = 2.0 * slope
    deepest = int(np.argmax(depths))
    anvil = _anvil_ratio(mask3[:, labels == deepest + 1], z, bottom[deepest], top[deepest], h)
    ground_lo, ground_hi = sim.footprint()
    result.update({
        "clouds": int(count), "cover": float(footprint.sum() * h * h / np.prod((ground_hi - ground_lo)[:2])),
        "voxel_m": float(h),
        "cloud_area_km2": {"median": float(np.median(areas) / 1e6), "max": float(areas.max() / 1e6),
                           "quartiles": [float(q / 1e6) for q in np.percentile(areas, [25, 75])]},
        "depth_over_width": {"median": float(np.median(depths[big] / widths[big])) if big.any() else float("nan")},
        "deepest_cloud": {"depth_m": float(depths[deepest]), "width_m": float(widths[deepest]),
                          "anvil_ratio": anvil},
        "fractal_dimension": dimension, "clouds_fitted": int(big.sum()),
    })
    return result


def _anvil_ratio(columns: np.ndarray, z: np.ndarray, bottom: float, top: float, h: float) -> float:
    """Width of one cloud's top quarter over its width at mid-depth: its cloudy columns (nz, k) counted per layer,
    widths as the diameters of discs of the same area."""
    depth = top - bottom
    def width(low: float, high: float) -> float:
        rows = (z >= low) & (z <= high)
        return 2.0 * np.sqrt(columns[rows].any(axis=0).sum() * h * h / np.pi)
    mid = width(bottom + 0.45 * depth, bottom + 0.55 * depth)
    return float(width(bottom + 0.75 * depth, top) / mid) if mid > 0 else float("nan")
